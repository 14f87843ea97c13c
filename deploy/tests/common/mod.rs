//! Frames for tests: images like the simulator's (pedestrian discs on channels 0 and 1, the
//! robot's square on channel 2), drawn from a seed.
#![allow(dead_code)]

use rand::{Rng, SeedableRng};

pub fn frames(size: u32, count: usize) -> Vec<Vec<u8>> {
    let s = size as usize;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(size as u64);
    (0..count)
        .map(|_| {
            let mut frame = vec![0u8; 3 * s * s];
            let disc = |frame: &mut [u8], ch: usize, cx: f32, cy: f32, r: f32| {
                for y in 0..s {
                    for x in 0..s {
                        let (dx, dy) = (x as f32 - cx, y as f32 - cy);
                        if dx * dx + dy * dy <= r * r {
                            frame[ch * s * s + y * s + x] = 255;
                        }
                    }
                }
            };
            for _ in 0..rng.random_range(5..60) {
                let ch = rng.random_range(0..2);
                let (cx, cy) = (
                    rng.random_range(0.0..s as f32),
                    rng.random_range(0.0..s as f32),
                );
                disc(&mut frame, ch, cx, cy, s as f32 * 0.035);
            }
            let (rx, ry) = (
                rng.random_range(0..s - s / 20),
                rng.random_range(0..s - s / 20),
            );
            for y in ry..ry + s / 20 {
                for x in rx..rx + s / 20 {
                    frame[2 * s * s + y * s + x] = 255;
                }
            }
            frame
        })
        .collect()
}
