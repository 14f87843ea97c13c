//! The merging corridor: walls as segments, the walkable area, and the static navigation field
//! (geodesic distance to the exit, computed once per geometry).

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use crate::SimParams;

/// The exit line: pedestrians crossing x = 8 leave.
pub const EXIT_X: f32 = 8.0;
/// Walls of the exit corridor run a little past the exit line so that no wall end acts on
/// pedestrians about to leave.
const WALL_END_X: f32 = 8.6;

/// Which corridor is simulated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Layout {
    /// The SPEC's merging corridor: main channel from the west, branch from the south, 4 m exit
    /// corridor.
    Merge,
    /// Validation only: a straight 4 m corridor from the west (flow A's channel and spawn box)
    /// into a door of this width (m, 0.4 m deep) centred at y = 6, x ∈ [4, 4.4], then a room up
    /// to the exit line. Flow B is not used.
    Bottleneck {
        /// Door width, m.
        width: f32,
    },
}

/// How far behind a wall's line a centre may be and still be pushed back to the wall's
/// walkable side (more than one step's travel at `max_speed`, less than half the thinnest wall).
pub const GUARD_DEPTH: f32 = 0.15;

/// A wall segment with the unit normal pointing into the walkable side.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Wall {
    /// Start point.
    pub a: (f32, f32),
    /// End point.
    pub b: (f32, f32),
    /// Unit normal into the walkable area.
    pub normal: (f32, f32),
    /// 1 / |b − a|².
    pub inv_len2: f32,
    /// Bounding box, lower corner (min x, min y).
    pub lo: (f32, f32),
    /// Bounding box, upper corner (max x, max y).
    pub hi: (f32, f32),
}

impl Wall {
    /// Closest point on the segment and the parameter t ∈ [0, 1] of the unclamped projection.
    #[inline]
    pub fn closest(&self, px: f32, py: f32) -> (f32, f32, f32) {
        let (ax, ay) = self.a;
        let (ex, ey) = (self.b.0 - ax, self.b.1 - ay);
        let t = ((px - ax) * ex + (py - ay) * ey) * self.inv_len2;
        let tc = t.clamp(0.0, 1.0);
        (ax + tc * ex, ay + tc * ey, t)
    }
}

/// The geometry of the merging corridor (SPEC §3) and its navigation field.
#[derive(Debug, Clone)]
pub struct Geometry {
    /// Entrance channel length L, m.
    pub length: f32,
    /// Wall segments.
    pub walls: Vec<Wall>,
    /// Convex wall corners, where the walkable area wraps around a wall end.
    pub corners: Vec<(f32, f32)>,
    /// The walkable area as a union of rectangles (x0, y0, x1, y1).
    pub rects: Vec<(f32, f32, f32, f32)>,
    nav: NavField,
}

impl Geometry {
    /// Builds the corridor for these parameters (uses `channel_length` and the `nav_*` fields).
    pub fn new(p: &SimParams) -> Geometry {
        let l = p.channel_length;
        let (walls, corners, rects) = layout(p.layout, l);
        let nav = NavField::new(
            &walls,
            &rects,
            l,
            p.nav_cell,
            p.nav_wall_clearance,
            p.nav_wall_penalty,
        );
        Geometry {
            length: l,
            walls,
            corners,
            rects,
            nav,
        }
    }

    /// Whether a point is inside the walkable area (closed), exit corridor included up to the
    /// wall ends.
    #[inline]
    pub fn walkable(&self, x: f32, y: f32) -> bool {
        walkable(&self.rects, x, y)
    }

    /// Distance from a point to the nearest wall (segment distance).
    pub fn wall_distance(&self, x: f32, y: f32) -> f32 {
        segment_distance(&self.walls, x, y)
    }

    /// Desired direction (unit vector) at a point, from the navigation field.
    #[inline]
    pub fn direction(&self, x: f32, y: f32) -> (f32, f32) {
        self.nav.direction(x, y)
    }

    /// Geodesic distance to the exit at a point (nearest cell), m; infinite off the walkable area.
    pub fn exit_distance(&self, x: f32, y: f32) -> f32 {
        self.nav.distance(x, y)
    }

    /// Bounding box (x0, y0, x1, y1) of everything walkable.
    pub fn bounds(&self) -> (f32, f32, f32, f32) {
        (-self.length, -self.length, WALL_END_X, 8.0)
    }
}

fn wall(a: (f32, f32), b: (f32, f32), normal: (f32, f32)) -> Wall {
    let (ex, ey) = (b.0 - a.0, b.1 - a.1);
    Wall {
        a,
        b,
        normal,
        inv_len2: 1.0 / (ex * ex + ey * ey),
        lo: (a.0.min(b.0), a.1.min(b.1)),
        hi: (a.0.max(b.0), a.1.max(b.1)),
    }
}

#[inline]
fn walkable(rects: &[(f32, f32, f32, f32)], x: f32, y: f32) -> bool {
    rects
        .iter()
        .any(|&(x0, y0, x1, y1)| x >= x0 && x <= x1 && y >= y0 && y <= y1)
}

type Parts = (Vec<Wall>, Vec<(f32, f32)>, Vec<(f32, f32, f32, f32)>);

fn layout(kind: Layout, l: f32) -> Parts {
    match kind {
        Layout::Merge => (
            walls_for(l),
            vec![(0.0, 4.0), (4.0, 4.0)],
            vec![(-l, 4.0, WALL_END_X, 8.0), (0.0, -l, 4.0, 4.0)],
        ),
        Layout::Bottleneck { width } => {
            let (lo, hi) = (6.0 - width / 2.0, 6.0 + width / 2.0);
            let (d0, d1) = (4.0, 4.4);
            let walls = vec![
                wall((-l, 8.0), (d0, 8.0), (0.0, -1.0)),
                wall((-l, 4.0), (d0, 4.0), (0.0, 1.0)),
                wall((-l, 4.0), (-l, 8.0), (1.0, 0.0)),
                wall((d0, 4.0), (d0, lo), (-1.0, 0.0)),
                wall((d0, hi), (d0, 8.0), (-1.0, 0.0)),
                wall((d0, lo), (d1, lo), (0.0, 1.0)),
                wall((d0, hi), (d1, hi), (0.0, -1.0)),
                wall((d1, 4.0), (d1, lo), (1.0, 0.0)),
                wall((d1, hi), (d1, 8.0), (1.0, 0.0)),
                wall((d1, 8.0), (WALL_END_X, 8.0), (0.0, -1.0)),
                wall((d1, 4.0), (WALL_END_X, 4.0), (0.0, 1.0)),
            ];
            let corners = vec![(d0, lo), (d0, hi), (d1, lo), (d1, hi)];
            let rects = vec![
                (-l, 4.0, d0, 8.0),
                (d0, lo, d1, hi),
                (d1, 4.0, WALL_END_X, 8.0),
            ];
            (walls, corners, rects)
        }
    }
}

/// Geodesic distance to the exit on a grid, and its negative gradient as unit vectors.
#[derive(Debug, Clone)]
struct NavField {
    x0: f32,
    y0: f32,
    h: f32,
    nx: usize,
    ny: usize,
    dist: Vec<f32>,
    dir: Vec<(f32, f32)>,
}

#[derive(PartialEq)]
struct Item(f64, usize);
impl Eq for Item {}
impl PartialOrd for Item {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Item {
    fn cmp(&self, o: &Self) -> Ordering {
        o.0.total_cmp(&self.0).then(o.1.cmp(&self.1))
    }
}

impl NavField {
    fn new(
        probe: &[Wall],
        rects: &[(f32, f32, f32, f32)],
        l: f32,
        h: f32,
        clearance: f32,
        penalty: f32,
    ) -> NavField {
        let x0 = -l;
        let y0 = -l;
        let nx = ((WALL_END_X - x0) / h).ceil() as usize;
        let ny = ((8.0 - y0) / h).ceil() as usize;
        let centre = |i: usize, j: usize| (x0 + (i as f32 + 0.5) * h, y0 + (j as f32 + 0.5) * h);
        let mut ok = vec![false; nx * ny];
        let mut cost = vec![1.0f64; nx * ny];
        for j in 0..ny {
            for i in 0..nx {
                let (cx, cy) = centre(i, j);
                ok[j * nx + i] = walkable(rects, cx, cy);
                if clearance > 0.0 && penalty > 0.0 {
                    let d = segment_distance(probe, cx, cy);
                    if d < clearance {
                        cost[j * nx + i] = 1.0 + f64::from(penalty * (clearance - d) / clearance);
                    }
                }
            }
        }
        // Dijkstra with a 16-neighbour stencil (angle error below 4 degrees).
        let mut dist = vec![f64::INFINITY; nx * ny];
        let mut heap = BinaryHeap::new();
        for j in 0..ny {
            for i in 0..nx {
                let (cx, _) = centre(i, j);
                if ok[j * nx + i] && cx >= EXIT_X {
                    dist[j * nx + i] = 0.0;
                    heap.push(Item(0.0, j * nx + i));
                }
            }
        }
        const STENCIL: [(i32, i32); 16] = [
            (1, 0),
            (-1, 0),
            (0, 1),
            (0, -1),
            (1, 1),
            (1, -1),
            (-1, 1),
            (-1, -1),
            (1, 2),
            (2, 1),
            (-1, 2),
            (-2, 1),
            (1, -2),
            (2, -1),
            (-1, -2),
            (-2, -1),
        ];
        let at = |i: i32, j: i32| -> Option<usize> {
            (i >= 0 && j >= 0 && (i as usize) < nx && (j as usize) < ny)
                .then(|| j as usize * nx + i as usize)
                .filter(|&k| ok[k])
        };
        while let Some(Item(d, k)) = heap.pop() {
            if d > dist[k] {
                continue;
            }
            let (i, j) = ((k % nx) as i32, (k / nx) as i32);
            for (di, dj) in STENCIL {
                let Some(n) = at(i + di, j + dj) else {
                    continue;
                };
                // Long moves must not cut a wall corner: the cells they pass must be walkable.
                if di.abs() + dj.abs() >= 2 {
                    let (si, sj) = (di.signum(), dj.signum());
                    let pass = if di.abs() == 2 {
                        [at(i + si, j), at(i + si, j + sj)]
                    } else if dj.abs() == 2 {
                        [at(i, j + sj), at(i + si, j + sj)]
                    } else {
                        [at(i + si, j), at(i, j + sj)]
                    };
                    if pass.iter().any(Option::is_none) {
                        continue;
                    }
                }
                let len = f64::from(h) * f64::from(di * di + dj * dj).sqrt();
                let nd = d + len * 0.5 * (cost[k] + cost[n]);
                if nd < dist[n] {
                    dist[n] = nd;
                    heap.push(Item(nd, n));
                }
            }
        }
        // Direction: negative gradient by differences over walkable neighbours.
        let mut dir = vec![(0.0f32, 0.0f32); nx * ny];
        for j in 0..ny {
            for i in 0..nx {
                let k = j * nx + i;
                if !ok[k] {
                    continue;
                }
                let (cx, _) = centre(i, j);
                if cx >= EXIT_X {
                    dir[k] = (1.0, 0.0);
                    continue;
                }
                let g = |a: Option<usize>, b: Option<usize>| -> f64 {
                    match (a, b) {
                        (Some(a), Some(b)) => (dist[a] - dist[b]) / 2.0,
                        (Some(a), None) => dist[a] - dist[k],
                        (None, Some(b)) => dist[k] - dist[b],
                        (None, None) => 0.0,
                    }
                };
                let (ii, jj) = (i as i32, j as i32);
                let gx = g(at(ii + 1, jj), at(ii - 1, jj));
                let gy = g(at(ii, jj + 1), at(ii, jj - 1));
                let n = (gx * gx + gy * gy).sqrt();
                dir[k] = if n > 1e-12 && n.is_finite() {
                    ((-gx / n) as f32, (-gy / n) as f32)
                } else {
                    (1.0, 0.0)
                };
            }
        }
        NavField {
            x0,
            y0,
            h,
            nx,
            ny,
            dist: dist.into_iter().map(|d| d as f32).collect(),
            dir,
        }
    }

    #[inline]
    fn direction(&self, x: f32, y: f32) -> (f32, f32) {
        // Bilinear interpolation between cell centres; cells off the walkable area hold zero.
        let fx = ((x - self.x0) / self.h - 0.5).clamp(0.0, (self.nx - 1) as f32);
        let fy = ((y - self.y0) / self.h - 0.5).clamp(0.0, (self.ny - 1) as f32);
        let i = (fx as usize).min(self.nx - 2);
        let j = (fy as usize).min(self.ny - 2);
        let (tx, ty) = (fx - i as f32, fy - j as f32);
        let k = j * self.nx + i;
        let d00 = self.dir[k];
        let d10 = self.dir[k + 1];
        let d01 = self.dir[k + self.nx];
        let d11 = self.dir[k + self.nx + 1];
        let w00 = (1.0 - tx) * (1.0 - ty);
        let w10 = tx * (1.0 - ty);
        let w01 = (1.0 - tx) * ty;
        let w11 = tx * ty;
        let ex = w00 * d00.0 + w10 * d10.0 + w01 * d01.0 + w11 * d11.0;
        let ey = w00 * d00.1 + w10 * d10.1 + w01 * d01.1 + w11 * d11.1;
        let n = (ex * ex + ey * ey).sqrt();
        if n > 1e-6 {
            (ex / n, ey / n)
        } else {
            (1.0, 0.0)
        }
    }

    fn distance(&self, x: f32, y: f32) -> f32 {
        let i = ((x - self.x0) / self.h).floor();
        let j = ((y - self.y0) / self.h).floor();
        if i < 0.0 || j < 0.0 || i as usize >= self.nx || j as usize >= self.ny {
            return f32::INFINITY;
        }
        self.dist[j as usize * self.nx + i as usize]
    }
}

fn walls_for(l: f32) -> Vec<Wall> {
    vec![
        // Main channel and exit corridor, top.
        wall((-l, 8.0), (WALL_END_X, 8.0), (0.0, -1.0)),
        // Main channel bottom, west of the branch.
        wall((-l, 4.0), (0.0, 4.0), (0.0, 1.0)),
        // Exit corridor bottom.
        wall((4.0, 4.0), (WALL_END_X, 4.0), (0.0, 1.0)),
        // Main channel far end.
        wall((-l, 4.0), (-l, 8.0), (1.0, 0.0)),
        // Branch left and right.
        wall((0.0, -l), (0.0, 4.0), (1.0, 0.0)),
        wall((4.0, -l), (4.0, 4.0), (-1.0, 0.0)),
        // Branch far end.
        wall((0.0, -l), (4.0, -l), (0.0, 1.0)),
    ]
}

fn segment_distance(walls: &[Wall], x: f32, y: f32) -> f32 {
    walls
        .iter()
        .map(|w| {
            let (cx, cy, _) = w.closest(x, y);
            ((x - cx).powi(2) + (y - cy).powi(2)).sqrt()
        })
        .fold(f32::INFINITY, f32::min)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn walkable_area() {
        let g = Geometry::new(&SimParams::default());
        assert!(g.walkable(-5.0, 6.0));
        assert!(g.walkable(2.0, -5.0));
        assert!(g.walkable(6.0, 6.0));
        assert!(!g.walkable(-1.0, 3.0));
        assert!(!g.walkable(5.0, 3.0));
        assert!(!g.walkable(2.0, 9.0));
    }

    #[test]
    fn field_points_to_the_exit() {
        let g = Geometry::new(&SimParams::default());
        // Flow A heads east, flow B heads north, the corridor east.
        let (ex, ey) = g.direction(-5.0, 6.0);
        assert!(ex > 0.95 && ey.abs() < 0.3, "{ex} {ey}");
        let (ex, ey) = g.direction(2.0, -5.0);
        assert!(ey > 0.9, "{ex} {ey}");
        let (ex, ey) = g.direction(6.0, 6.0);
        assert!(ex > 0.99, "{ex} {ey}");
        // Distance decreases toward the exit.
        assert!(g.exit_distance(-5.0, 6.0) > g.exit_distance(0.0, 6.0));
        assert!(g.exit_distance(2.0, -5.0) > g.exit_distance(2.0, 2.0));
        let d = g.exit_distance(0.0, 6.0);
        assert!((d - 8.0).abs() < 0.3, "{d}");
    }
}
