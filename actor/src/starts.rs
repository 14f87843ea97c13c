//! Where a training episode's robot starts: anywhere on the robot grid, or, for a share of the
//! episodes, near one of the paper's two starts (`actor --paper-start-share`), so that the routes
//! the evaluation asks for from there are tried and demonstrated more often than the uniform
//! draw's one episode in ~34 within 0.4 m of each.

use pedreg_sim::{GRID, GRID_MAX_X, GRID_MAX_Y, PAPER_START_CELLS, grid_pos};
use rand::Rng;

/// How far from a paper start, in grid cells each way (0.4 m), a paper-start episode begins.
pub const PAPER_START_SPREAD: i32 = 2;

/// The robot's start (x, y in metres, on the grid): uniform over the grid, then, with probability
/// `paper_share`, replaced by a cell drawn uniformly within [`PAPER_START_SPREAD`] cells of one of
/// the two paper starts. At share 0 it draws only the uniform cell, so runs without the option
/// keep their crowds and starts.
pub fn draw_start(paper_share: f64, rng: &mut impl Rng) -> (f32, f32) {
    // The uniform draw as it always was (`as f32 * GRID`, not `grid_pos`), for the same reason.
    let x = rng.random_range(0..=GRID_MAX_X as u32) as f32 * GRID;
    let y = rng.random_range(0..=GRID_MAX_Y as u32) as f32 * GRID;
    if paper_share <= 0.0 || !rng.random_bool(paper_share) {
        return (x, y);
    }
    let (gx, gy) = PAPER_START_CELLS[rng.random_range(0..PAPER_START_CELLS.len())];
    let spread = -PAPER_START_SPREAD..=PAPER_START_SPREAD;
    let gx = (gx + rng.random_range(spread.clone())).clamp(0, GRID_MAX_X);
    let gy = (gy + rng.random_range(spread)).clamp(0, GRID_MAX_Y);
    (grid_pos(gx), grid_pos(gy))
}

#[cfg(test)]
mod tests {
    use super::*;
    use pedreg_sim::grid_cell;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// Which paper start a start is within the spread of, if any.
    fn near_paper_start((x, y): (f32, f32)) -> Option<usize> {
        let (gx, gy) = grid_cell(x, y).expect("a start on the grid");
        PAPER_START_CELLS.iter().position(|&(px, py)| {
            (gx - px).abs() <= PAPER_START_SPREAD && (gy - py).abs() <= PAPER_START_SPREAD
        })
    }

    #[test]
    fn no_share_draws_the_uniform_start_and_nothing_more() {
        let mut drawn = ChaCha8Rng::seed_from_u64(7);
        let mut by_hand = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..100 {
            let x = by_hand.random_range(0..=20u32) as f32 * 0.2;
            let y = by_hand.random_range(0..=40u32) as f32 * 0.2;
            assert_eq!(draw_start(0.0, &mut drawn), (x, y));
        }
        assert_eq!(drawn.random::<u64>(), by_hand.random::<u64>());
    }

    #[test]
    fn a_full_share_starts_every_episode_near_both_paper_starts() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut near = [0usize; 2];
        let mut cells = std::collections::HashSet::new();
        for _ in 0..2000 {
            let start = draw_start(1.0, &mut rng);
            let which = near_paper_start(start)
                .unwrap_or_else(|| panic!("{start:?} is near no paper start"));
            near[which] += 1;
            cells.insert(grid_cell(start.0, start.1).expect("a start on the grid"));
        }
        assert!(near.iter().all(|&n| (850..=1150).contains(&n)), "{near:?}");
        // Every cell of both 5 x 5 neighbourhoods: both lie inside the grid, clamping cuts none.
        assert_eq!(cells.len(), 50);
    }

    #[test]
    fn a_share_moves_about_that_share_of_the_starts() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let near = (0..4000)
            .filter(|_| near_paper_start(draw_start(0.25, &mut rng)).is_some())
            .count();
        // 0.25 moved, plus the uniform draws that land near one by chance (50 of 861 cells).
        let expected = 4000.0 * (0.25 + 0.75 * 50.0 / 861.0);
        assert!((near as f64 - expected).abs() < 150.0, "{near} of 4000");
    }
}
