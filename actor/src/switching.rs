//! Case-3-like training episodes: a share of the episodes switch their ratio once, as the paper's
//! case 3 does (5:1, then 1:11 at 300 s), so that training sees a crowd change under the robot
//! (`actor --switch-share`).

use pedreg_sim::Ratio;
use rand::Rng;

/// The switch of an episode of `ratio` and `seconds` decisions, drawn with probability `share`:
/// at a second in the episode's middle half, to another training ratio. `None` draws nothing from
/// `rng` at share 0, so runs without switches keep their crowds and starts.
pub fn draw_switch(
    share: f64,
    seconds: u32,
    ratio: Ratio,
    rng: &mut impl Rng,
) -> Option<(u32, Ratio)> {
    // A switch needs 0 < at < seconds (`Scenario::validate`).
    if share <= 0.0 || seconds < 4 || !rng.random_bool(share) {
        return None;
    }
    let at = rng.random_range(seconds / 4..=3 * seconds / 4);
    let others: Vec<Ratio> = Ratio::TRAINING
        .into_iter()
        .filter(|&r| r != ratio)
        .collect();
    Some((at, others[rng.random_range(0..others.len())]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use pedreg_sim::Scenario;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn no_share_draws_nothing_and_leaves_the_stream_alone() {
        let ratio = Ratio::TRAINING[0];
        let mut drawn = ChaCha8Rng::seed_from_u64(7);
        let mut untouched = ChaCha8Rng::seed_from_u64(7);
        assert_eq!(draw_switch(0.0, 400, ratio, &mut drawn), None);
        assert_eq!(drawn.random::<u64>(), untouched.random::<u64>());
    }

    #[test]
    fn a_full_share_switches_every_episode_mid_way_to_every_other_ratio() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for ratio in Ratio::TRAINING {
            let mut seen = Vec::new();
            for _ in 0..200 {
                let (at, next) = draw_switch(1.0, 400, ratio, &mut rng).expect("share 1");
                assert!((100..=300).contains(&at), "switch at {at}");
                assert_ne!(next, ratio);
                let scenario = Scenario {
                    switch: Some((at, next)),
                    ..Scenario::with_ratio(ratio)
                };
                scenario.validate().expect("a valid switch");
                if !seen.contains(&next) {
                    seen.push(next);
                }
            }
            assert_eq!(seen.len(), Ratio::TRAINING.len() - 1, "{ratio}: {seen:?}");
        }
        // Too short to switch inside: no switch rather than an invalid scenario.
        assert_eq!(draw_switch(1.0, 3, Ratio::TRAINING[0], &mut rng), None);
    }

    #[test]
    fn a_share_switches_about_that_share() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let switched = (0..2000)
            .filter(|_| draw_switch(0.25, 400, Ratio::TRAINING[1], &mut rng).is_some())
            .count();
        assert!((400..=600).contains(&switched), "{switched} of 2000");
    }
}
