//! A sum tree and a min tree over a fixed number of leaves, for proportional prioritized sampling.

/// Sum and minimum over leaves `0..capacity`; empty leaves hold 0 (sum) and +inf (min).
#[derive(Debug, Clone)]
pub(crate) struct SumTree {
    size: usize,
    sum: Vec<f64>,
    min: Vec<f64>,
}

impl SumTree {
    pub(crate) fn new(capacity: usize) -> Self {
        let size = capacity.max(1).next_power_of_two();
        Self {
            size,
            sum: vec![0.0; 2 * size],
            min: vec![f64::INFINITY; 2 * size],
        }
    }

    /// Sets leaf `i` to `value` (> 0), or clears it with `None`.
    pub(crate) fn set(&mut self, i: usize, value: Option<f64>) {
        let mut idx = i + self.size;
        self.sum[idx] = value.unwrap_or(0.0);
        self.min[idx] = value.unwrap_or(f64::INFINITY);
        while idx > 1 {
            idx /= 2;
            self.sum[idx] = self.sum[2 * idx] + self.sum[2 * idx + 1];
            self.min[idx] = self.min[2 * idx].min(self.min[2 * idx + 1]);
        }
    }

    pub(crate) fn get(&self, i: usize) -> f64 {
        self.sum[i + self.size]
    }

    pub(crate) fn total(&self) -> f64 {
        self.sum[1]
    }

    /// Smallest non-empty leaf value (+inf when empty).
    pub(crate) fn min(&self) -> f64 {
        self.min[1]
    }

    /// The leaf whose cumulative interval holds `u` in `[0, total)`; never an empty leaf while
    /// any leaf is non-empty (rounding at the edges falls onto the nearest non-empty side).
    pub(crate) fn find(&self, mut u: f64) -> usize {
        let mut idx = 1;
        while idx < self.size {
            let left = 2 * idx;
            let go_left = (u < self.sum[left] && self.sum[left] > 0.0) || self.sum[left + 1] <= 0.0;
            if go_left {
                idx = left;
            } else {
                u -= self.sum[left];
                idx = left + 1;
            }
        }
        idx - self.size
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sums_mins_and_finds() {
        let mut t = SumTree::new(5);
        for (i, v) in [1.0, 2.0, 3.0, 4.0].into_iter().enumerate() {
            t.set(i, Some(v));
        }
        assert_eq!(t.total(), 10.0);
        assert_eq!(t.min(), 1.0);
        assert_eq!(t.find(0.5), 0);
        assert_eq!(t.find(1.5), 1);
        assert_eq!(t.find(3.0), 2);
        assert_eq!(t.find(9.99), 3);
        assert_eq!(
            t.find(10.5),
            3,
            "past the end lands on the last non-empty leaf"
        );
        t.set(0, None);
        assert_eq!(t.total(), 9.0);
        assert_eq!(t.min(), 2.0);
        assert_eq!(t.find(0.0), 1);
        assert_eq!(t.get(3), 4.0);
    }
}
