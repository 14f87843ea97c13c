//! Statistics over training seeds, as Agarwal et al. (2021, "Deep RL at the edge of the
//! statistical precipice") recommend for few runs: the interquartile mean (IQM) and its 95%
//! stratified bootstrap confidence interval.
//!
//! Scores come in strata (tasks: for example the starts of one case), each holding one score per
//! seed. The IQM is taken over all scores together; the bootstrap resamples the seeds within each
//! stratum independently, so every replicate keeps the strata's sizes.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The interquartile mean as rliable computes it (`scipy.stats.trim_mean(scores, 0.25)`): the
/// scores sorted, ⌊n/4⌋ cut from each end, the rest averaged (so fewer than 4 scores give their
/// plain mean). `None` for no scores.
pub fn iqm(scores: &[f64]) -> Option<f64> {
    if scores.is_empty() {
        return None;
    }
    let mut s = scores.to_vec();
    s.sort_by(f64::total_cmp);
    let cut = s.len() / 4;
    let middle = &s[cut..s.len() - cut];
    Some(middle.iter().sum::<f64>() / middle.len() as f64)
}

/// An IQM with its confidence interval.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    pub iqm: f64,
    /// The 2.5th and 97.5th percentiles of the bootstrap replicates.
    pub low: f64,
    pub high: f64,
    /// Scores behind it (seeds × strata).
    pub n: usize,
}

impl Estimate {
    /// Half the interval's width: the margin a difference must exceed.
    pub fn half_width(&self) -> f64 {
        (self.high - self.low) / 2.0
    }
}

/// The IQM of every stratum's scores together, with a 95% stratified bootstrap interval from
/// `replicates` resamples drawn from `seed` (deterministic). `None` when there are no scores.
pub fn stratified_iqm(strata: &[Vec<f64>], replicates: usize, seed: u64) -> Option<Estimate> {
    let all: Vec<f64> = strata.iter().flatten().copied().collect();
    let point = iqm(&all)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut boot = Vec::with_capacity(replicates);
    let mut sample = Vec::with_capacity(all.len());
    for _ in 0..replicates {
        resample(strata, &mut rng, &mut sample);
        boot.push(iqm(&sample).expect("non-empty"));
    }
    Some(estimate(point, boot, all.len()))
}

/// One bootstrap replicate of `strata`: each stratum's seeds drawn again with replacement, all
/// strata together.
fn resample(strata: &[Vec<f64>], rng: &mut ChaCha8Rng, sample: &mut Vec<f64>) {
    sample.clear();
    for stratum in strata.iter().filter(|s| !s.is_empty()) {
        for _ in 0..stratum.len() {
            sample.push(stratum[rng.random_range(0..stratum.len())]);
        }
    }
}

/// The difference of two configurations' IQMs, `b − a`, with the 95% interval of the
/// difference when each configuration's seeds are resampled independently within each stratum
/// (the two may have different seeds; strata are matched by position). `None` when either
/// has no scores.
pub fn iqm_difference(
    a: &[Vec<f64>],
    b: &[Vec<f64>],
    replicates: usize,
    seed: u64,
) -> Option<Estimate> {
    let pooled = |s: &[Vec<f64>]| iqm(&s.iter().flatten().copied().collect::<Vec<_>>());
    let point = pooled(b)? - pooled(a)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut sa, mut sb) = (Vec::new(), Vec::new());
    let boot: Vec<f64> = (0..replicates)
        .map(|_| {
            resample(a, &mut rng, &mut sa);
            resample(b, &mut rng, &mut sb);
            iqm(&sb).expect("non-empty") - iqm(&sa).expect("non-empty")
        })
        .collect();
    Some(estimate(point, boot, a.iter().chain(b).map(Vec::len).sum()))
}

/// `point` with the 2.5th and 97.5th percentiles of its bootstrap replicates as its interval
/// (`point` itself when there are none), from `n` scores.
fn estimate(point: f64, mut replicates: Vec<f64>, n: usize) -> Estimate {
    replicates.sort_by(f64::total_cmp);
    let pick = |q: f64| -> f64 {
        if replicates.is_empty() {
            return point;
        }
        replicates[(q * (replicates.len() - 1) as f64).round() as usize]
    };
    Estimate {
        iqm: point,
        low: pick(0.025),
        high: pick(0.975),
        n,
    }
}

/// Agarwal et al.'s probability of improvement: the chance that a seed of `b` scores above a seed
/// of `a` on the same stratum (ties count half), averaged over the strata both have scores in.
/// `None` when they share none.
pub fn probability_of_improvement(a: &[Vec<f64>], b: &[Vec<f64>]) -> Option<f64> {
    let per_stratum: Vec<f64> = a
        .iter()
        .zip(b)
        .filter(|(x, y)| !x.is_empty() && !y.is_empty())
        .map(|(x, y)| {
            let wins: f64 = x
                .iter()
                .flat_map(|u| {
                    y.iter()
                        .map(move |v| f64::from(u8::from(v > u)) + if v == u { 0.5 } else { 0.0 })
                })
                .sum();
            wins / (x.len() * y.len()) as f64
        })
        .collect();
    (!per_stratum.is_empty()).then(|| per_stratum.iter().sum::<f64>() / per_stratum.len() as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn iqm_drops_a_quarter_from_each_end() {
        // 8 scores: the middle four are 3, 4, 5, 6.
        let s = [100.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, -100.0];
        assert_eq!(iqm(&s), Some(3.5));
        assert_eq!(iqm(&[7.0]), Some(7.0));
        assert_eq!(iqm(&[]), None);
        // Fewer than 4: nothing is cut; 5 scores: one from each end.
        assert!((iqm(&[0.0, 1.0, 10.0]).unwrap() - 11.0 / 3.0).abs() < 1e-12);
        assert_eq!(iqm(&[0.0, 1.0, 2.0, 3.0, 100.0]), Some(2.0));
    }

    #[test]
    fn the_interval_holds_the_estimate_and_shrinks_with_agreeing_seeds() {
        let noisy = vec![vec![1.0, 9.0, 5.0, 2.0, 8.0]];
        let tight = vec![vec![5.0, 5.1, 4.9, 5.0, 5.05]];
        let a = stratified_iqm(&noisy, 2000, 1).unwrap();
        let b = stratified_iqm(&tight, 2000, 1).unwrap();
        assert!(a.low <= a.iqm && a.iqm <= a.high, "{a:?}");
        assert!(b.half_width() < a.half_width() / 10.0, "{a:?} {b:?}");
        // Same seed, same interval.
        assert_eq!(a, stratified_iqm(&noisy, 2000, 1).unwrap());
    }

    #[test]
    fn resampling_keeps_strata_apart() {
        // Two strata that never mix: every replicate holds three 0s and three 10s, so its IQM
        // is always 5 and the interval has no width. Pooled resampling would spread it.
        let strata = vec![vec![0.0; 3], vec![10.0; 3]];
        let e = stratified_iqm(&strata, 500, 3).unwrap();
        assert_eq!((e.iqm, e.low, e.high, e.n), (5.0, 5.0, 5.0, 6));
    }

    #[test]
    fn a_difference_has_an_interval_that_excludes_zero_only_when_the_seeds_separate() {
        let a = vec![vec![50.0, 55.0, 60.0], vec![40.0, 45.0, 50.0]];
        let apart = vec![vec![80.0, 85.0, 90.0], vec![70.0, 75.0, 80.0]];
        let mixed = vec![vec![45.0, 58.0, 62.0], vec![38.0, 47.0, 52.0]];
        let d = iqm_difference(&a, &apart, 2000, 1).unwrap();
        assert!((d.iqm - 30.0).abs() < 1e-9 && d.low > 0.0, "{d:?}");
        let m = iqm_difference(&a, &mixed, 2000, 1).unwrap();
        assert!(m.low < 0.0 && m.high > 0.0, "{m:?}");
        assert_eq!(iqm_difference(&a, &[vec![]], 100, 1), None);
        assert_eq!(probability_of_improvement(&a, &apart), Some(1.0));
        assert_eq!(probability_of_improvement(&apart, &a), Some(0.0));
        // Each stratum: 58 and 62 beat two and three of a's seeds, 45 (38) none: 5 of 9 pairs.
        let p = probability_of_improvement(&a, &mixed).unwrap();
        assert!((p - 5.0 / 9.0).abs() < 1e-12, "{p}");
        assert_eq!(
            probability_of_improvement(&[vec![1.0]], &[vec![1.0]]),
            Some(0.5),
            "a tie counts half"
        );
        assert_eq!(probability_of_improvement(&a, &[]), None);
    }

    proptest! {
        /// The IQM lies between the scores' extremes, and shifting every score shifts it.
        #[test]
        fn iqm_is_a_location_estimate(
            scores in proptest::collection::vec(-1e3f64..1e3, 1..40),
            shift in -100f64..100.0,
        ) {
            let m = iqm(&scores).unwrap();
            let (min, max) = scores.iter().fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
            prop_assert!(m >= min - 1e-9 && m <= max + 1e-9);
            let shifted: Vec<f64> = scores.iter().map(|v| v + shift).collect();
            prop_assert!((iqm(&shifted).unwrap() - (m + shift)).abs() < 1e-6);
        }
    }
}
