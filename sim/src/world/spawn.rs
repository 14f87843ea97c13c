//! Entry: who enters next, where, and at what desired speed, under the injection rule.

use rand::Rng;

use super::navigation::heading;
use super::{Flow, SPAWN_A, SPAWN_B, World};
use crate::{Injection, Ratio};

impl World {
    fn next_flow(&self) -> Flow {
        let Ratio { a, b } = self.ratio;
        // A is due while its share is not ahead of the ratio (b == 0: always A).
        if a == 0 || (b > 0 && self.spawned[0] * u64::from(b) > self.spawned[1] * u64::from(a)) {
            Flow::B
        } else {
            Flow::A
        }
    }

    #[inline(never)]
    pub(super) fn spawn(&mut self) {
        let p = self.p;
        // The first `max_pedestrians` enter as a queue does; from then on the population is closed.
        if p.injection == Injection::Recirculate && self.entered >= u64::from(p.max_pedestrians) {
            while self.len() < p.max_pedestrians as usize {
                let flow = self.next_flow();
                self.place_anyway(flow);
                self.spawned[flow as usize] += 1;
                self.entered += 1;
            }
            return;
        }
        self.credit = (self.credit + f64::from(p.demand_rate * p.dt)).min(4.0);
        while self.credit >= 1.0 && self.len() < p.max_pedestrians as usize {
            let flow = self.next_flow();
            if !self.place(flow) {
                self.counters.spawn_waits += 1;
                break;
            }
            self.credit -= 1.0;
            self.spawned[flow as usize] += 1;
            self.entered += 1;
        }
    }

    /// Tries to place one pedestrian of `flow` without overlap: in the paper's spawn box, else in
    /// the entrance channel behind it (where the queue waits when the box is full).
    fn place(&mut self, flow: Flow) -> bool {
        let p = self.p;
        let r = self.rng.random_range(p.radius_min..=p.radius_max);
        let l = self.geom.length;
        let flow = self.entering(flow);
        let (bx0, by0, bx1, by1) = match flow {
            Flow::A => SPAWN_A,
            Flow::B => SPAWN_B,
        };
        let behind = match flow {
            Flow::A => (-l + p.radius_max, by0, bx0, by1),
            Flow::B => (bx0, -l + p.radius_max, bx1, by0),
        };
        let mut regions = [(bx0, by0, bx1, by1), behind];
        if behind.0 >= behind.2 || behind.1 >= behind.3 {
            regions[1] = regions[0];
        }
        for (x0, y0, x1, y1) in regions {
            for _ in 0..p.spawn_tries {
                let px = self.rng.random_range(x0..=x1);
                let py = self.rng.random_range(y0..=y1);
                if self.free(px, py, r) {
                    self.push(px, py, r, flow);
                    return true;
                }
            }
        }
        false
    }

    /// The flow a newcomer due for `flow` joins: the validation bottleneck has flow A only.
    fn entering(&self, flow: Flow) -> Flow {
        match self.p.layout {
            crate::Layout::Merge => flow,
            crate::Layout::Bottleneck { .. } => Flow::A,
        }
    }

    /// Places one pedestrian of `flow` in its spawn box at the freest of `4 · spawn_tries` points,
    /// overlapping or not (a re-entry of `Injection::Recirculate`).
    fn place_anyway(&mut self, flow: Flow) {
        let p = self.p;
        let r = self.rng.random_range(p.radius_min..=p.radius_max);
        let flow = self.entering(flow);
        let (x0, y0, x1, y1) = match flow {
            Flow::A => SPAWN_A,
            Flow::B => SPAWN_B,
        };
        let mut best = (f32::NEG_INFINITY, x0, y0);
        // More candidates than a queued spawn tries: the box is usually full, and the deeper the
        // overlap the harder the contact force kicks the newcomer out.
        for _ in 0..4 * p.spawn_tries {
            let px = self.rng.random_range(x0..=x1);
            let py = self.rng.random_range(y0..=y1);
            let gap = self.clearance(px, py, r);
            if gap > best.0 {
                best = (gap, px, py);
            }
        }
        self.push(best.1, best.2, r, flow);
    }

    /// Appends a pedestrian at (px, py) moving at the initial speed along its heading.
    fn push(&mut self, px: f32, py: f32, r: f32, flow: Flow) {
        let p = self.p;
        let v0 = self.desired_speed();
        let (ex, ey) = heading(p.navigation, &self.geom, px, py, flow);
        self.x.push(px);
        self.y.push(py);
        self.vx.push(p.initial_speed * ex);
        self.vy.push(p.initial_speed * ey);
        self.r.push(r);
        self.v0.push(v0);
        self.flow.push(flow);
    }

    /// The smallest gap between a disc of radius r at (px, py) and anyone present, m (negative:
    /// overlap; +∞ when nobody is present).
    fn clearance(&self, px: f32, py: f32, r: f32) -> f32 {
        (0..self.len())
            .map(|j| {
                let (dx, dy) = (self.x[j] - px, self.y[j] - py);
                (dx * dx + dy * dy).sqrt() - self.r[j] - r
            })
            .fold(f32::INFINITY, f32::min)
    }

    fn free(&self, px: f32, py: f32, r: f32) -> bool {
        (0..self.len()).all(|j| {
            let (dx, dy) = (self.x[j] - px, self.y[j] - py);
            let s = self.r[j] + r;
            dx * dx + dy * dy >= s * s
        })
    }

    fn desired_speed(&mut self) -> f32 {
        let p = self.p;
        if p.desired_speed_sd <= 0.0 {
            return p.desired_speed_mean;
        }
        // Box–Muller, clipped at ±3 sd.
        let u1: f32 = self.rng.random_range(f32::EPSILON..1.0);
        let u2: f32 = self.rng.random();
        let z = (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos();
        (p.desired_speed_mean + p.desired_speed_sd * z.clamp(-3.0, 3.0)).max(0.1)
    }
}
