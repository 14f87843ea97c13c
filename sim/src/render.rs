//! The observation renderer (3 × res × res u8, CHW) and an RGB snapshot renderer for figures.

use crate::SimError;
use crate::geometry::{EXIT_X, Geometry};
use crate::world::Flow;

/// Side of the observed square x ∈ [0, 8], y ∈ [0, 8], m.
pub const VIEW: f32 = 8.0;

/// What the renderers draw: the pedestrians (columns) and the robot.
#[derive(Debug, Clone, Copy)]
pub struct Scene<'a> {
    /// Pedestrian x, m.
    pub x: &'a [f32],
    /// Pedestrian y, m.
    pub y: &'a [f32],
    /// Pedestrian radius, m.
    pub radius: &'a [f32],
    /// Pedestrian flow.
    pub flow: &'a [Flow],
    /// Robot centre, m.
    pub robot: Option<(f32, f32)>,
}

/// Half the side of the robot's square in the observation, m (a 0.4 m square).
pub const ROBOT_HALF_SIDE: f32 = 0.2;

/// Renders the observation into `out` (3 × res × res, CHW): channel 0 flow A, 1 flow B, 2 the
/// robot, 255 where covered, 0 elsewhere. Row 0 is y = 8 (north up), column 0 is x = 0.
pub fn render_into(frame: &Scene<'_>, resolution: u32, out: &mut [u8]) -> Result<(), SimError> {
    let res = resolution as usize;
    if !(8..=1024).contains(&resolution) {
        return Err(SimError::InvalidResolution { value: resolution });
    }
    if out.len() != 3 * res * res {
        return Err(SimError::BufferSize {
            len: out.len(),
            expected: 3 * res * res,
            resolution,
        });
    }
    render_unchecked(frame, res, out);
    Ok(())
}

pub(crate) fn render_unchecked(frame: &Scene<'_>, res: usize, out: &mut [u8]) {
    out.fill(0);
    let s = res as f32 / VIEW; // pixels per metre
    let plane = res * res;
    for i in 0..frame.x.len() {
        let (x, y, r) = (frame.x[i], frame.y[i], frame.radius[i]);
        if x + r < 0.0 || x - r > VIEW || y + r < 0.0 || y - r > VIEW {
            continue;
        }
        let ch = frame.flow[i] as usize;
        // Pixel (col, row) has centre ((col + 0.5)/s, VIEW − (row + 0.5)/s).
        let last = res as f32 - 1.0;
        let c0 = ((x - r) * s - 0.5).ceil().max(0.0) as isize;
        let c1 = ((x + r) * s - 0.5).floor().min(last) as isize;
        let r0 = ((VIEW - y - r) * s - 0.5).ceil().max(0.0) as isize;
        let r1 = ((VIEW - y + r) * s - 0.5).floor().min(last) as isize;
        let r2 = r * r;
        for row in r0..=r1 {
            let py = VIEW - (row as f32 + 0.5) / s;
            let dy2 = (py - y) * (py - y);
            let base = ch * plane + row as usize * res;
            for col in c0..=c1 {
                let px = (col as f32 + 0.5) / s;
                if (px - x) * (px - x) + dy2 <= r2 {
                    out[base + col as usize] = 255;
                }
            }
        }
    }
    if let Some((x, y)) = frame.robot {
        let h = ROBOT_HALF_SIDE;
        let c0 = (((x - h) * s).round().max(0.0)) as usize;
        let c1 = (((x + h) * s).round().min(res as f32)) as usize;
        let r0 = (((VIEW - y - h) * s).round().max(0.0)) as usize;
        let r1 = (((VIEW - y + h) * s).round().min(res as f32)) as usize;
        for row in r0..r1 {
            out[2 * plane + row * res + c0..2 * plane + row * res + c1.max(c0)].fill(255);
        }
    }
}

/// An RGB image (row-major, 3 bytes a pixel).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Pixels, RGB, row 0 at the top.
    pub data: Vec<u8>,
}

/// Renders a figure in the paper's Fig. 3 look: white floor, grey walls, red flow A, blue flow
/// B, a black robot square, the exit line in green. `view` is (x0, y0, x1, y1) in metres.
pub fn render_rgb(
    frame: &Scene<'_>,
    geom: &Geometry,
    view: (f32, f32, f32, f32),
    px_per_m: f32,
) -> RgbImage {
    let (x0, y0, x1, y1) = view;
    let w = (((x1 - x0) * px_per_m).round() as u32).max(1);
    let h = (((y1 - y0) * px_per_m).round() as u32).max(1);
    let mut data = vec![0u8; (w * h * 3) as usize];
    let at = |col: u32, row: u32| {
        (
            x0 + (col as f32 + 0.5) / px_per_m,
            y1 - (row as f32 + 0.5) / px_per_m,
        )
    };
    for row in 0..h {
        for col in 0..w {
            let (x, y) = at(col, row);
            let c = if geom.walkable(x, y) {
                if (x - EXIT_X).abs() < 0.5 / px_per_m.min(20.0) * 2.0 {
                    [0, 160, 0]
                } else {
                    [255, 255, 255]
                }
            } else {
                [150, 150, 150]
            };
            let k = ((row * w + col) * 3) as usize;
            data[k..k + 3].copy_from_slice(&c);
        }
    }
    let put = |x: f32, y: f32, c: [u8; 3], data: &mut Vec<u8>| {
        let col = ((x - x0) * px_per_m).floor();
        let row = ((y1 - y) * px_per_m).floor();
        if col >= 0.0 && row >= 0.0 && (col as u32) < w && (row as u32) < h {
            let k = ((row as u32 * w + col as u32) * 3) as usize;
            data[k..k + 3].copy_from_slice(&c);
        }
    };
    let step = 0.5 / px_per_m;
    for i in 0..frame.x.len() {
        let (cx, cy, r) = (frame.x[i], frame.y[i], frame.radius[i]);
        let color = match frame.flow[i] {
            Flow::A => [220, 30, 30],
            Flow::B => [30, 60, 220],
        };
        let n = (2.0 * r / step).ceil() as i32;
        for a in -n..=n {
            for b in -n..=n {
                let (dx, dy) = (a as f32 * step, b as f32 * step);
                let d2 = dx * dx + dy * dy;
                if d2 <= r * r {
                    // A darker rim so touching discs stay distinguishable.
                    let c = if d2 > (r - 1.2 / px_per_m).max(0.0).powi(2) {
                        [color[0] / 2, color[1] / 2, color[2] / 2]
                    } else {
                        color
                    };
                    put(cx + dx, cy + dy, c, &mut data);
                }
            }
        }
    }
    if let Some((rx, ry)) = frame.robot {
        let n = (2.0 * ROBOT_HALF_SIDE / step).ceil() as i32;
        for a in -n..=n {
            for b in -n..=n {
                let (dx, dy) = (a as f32 * step / 2.0, b as f32 * step / 2.0);
                if dx.abs() <= ROBOT_HALF_SIDE && dy.abs() <= ROBOT_HALF_SIDE {
                    put(rx + dx, ry + dy, [0, 0, 0], &mut data);
                }
            }
        }
    }
    RgbImage {
        width: w,
        height: h,
        data,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn discs_and_robot_land_on_their_channels() {
        let x = [2.0, 6.0, -3.0];
        let y = [6.0, 2.0, 6.0];
        let radius = [0.3, 0.3, 0.3];
        let flow = [Flow::A, Flow::B, Flow::A];
        let f = Scene {
            x: &x,
            y: &y,
            radius: &radius,
            flow: &flow,
            robot: Some((1.0, 1.0)),
        };
        let res = 200usize;
        let mut out = vec![0u8; 3 * res * res];
        render_into(&f, 200, &mut out).unwrap();
        let px = |ch: usize, x: f32, y: f32| {
            let col = (x / 8.0 * res as f32) as usize;
            let row = ((8.0 - y) / 8.0 * res as f32) as usize;
            out[ch * res * res + row * res + col]
        };
        assert_eq!(px(0, 2.0, 6.0), 255);
        assert_eq!(px(1, 2.0, 6.0), 0);
        assert_eq!(px(1, 6.0, 2.0), 255);
        assert_eq!(px(2, 1.0, 1.0), 255);
        assert_eq!(px(2, 1.3, 1.0), 0);
        // A disc of radius 0.3 m covers about π (7.5 px)² ≈ 177 pixels.
        let a: usize = out[..res * res].iter().filter(|&&v| v == 255).count();
        assert!((150..=200).contains(&a), "{a}");
        // The robot is a 0.4 m square: 10 × 10 pixels.
        let rb: usize = out[2 * res * res..].iter().filter(|&&v| v == 255).count();
        assert_eq!(rb, 100);
        let mut small = vec![0u8; 3 * 84 * 84];
        render_into(&f, 84, &mut small).unwrap();
        assert!(render_into(&f, 84, &mut out).is_err());
        assert!(render_into(&f, 0, &mut out).is_err());
    }
}
