//! Unit and property tests of the store: linking and frame dedup, eviction, validation,
//! sampling distributions, the rate limiter, snapshots.

use std::collections::VecDeque;
use std::time::Duration;

use pedreg_proto::v1::{EpisodeReport, Frame, Position, Transition};
use proptest::prelude::*;

use crate::{
    FrameShape, Inserted, OnMismatch, Prioritized, ReplayConfig, ReplayError, ReplayStore, Returns,
};

const SIZE: u32 = 8;
const FB: usize = 3 * 8 * 8;

fn config(capacity: usize) -> ReplayConfig {
    ReplayConfig {
        capacity,
        min_size_to_sample: 1,
        frame: FrameShape {
            channels: 3,
            size: SIZE,
        },
        insert_timeout: Duration::from_millis(50),
        sample_timeout: Duration::from_millis(50),
        max_actors: 4,
        max_envs_per_actor: 4,
        ..ReplayConfig::default()
    }
}

/// A frame whose every byte identifies (actor, env, episode, step) of the frame x_step.
fn frame_of(actor: u32, env: u32, episode: u64, step: u32) -> Frame {
    let tag = (actor * 61 + env * 31 + episode as u32 * 17 + step * 7) as u8;
    let mut data = vec![0u8; FB];
    for (i, d) in data.iter_mut().enumerate() {
        *d = tag.wrapping_add((i % 5) as u8);
    }
    Frame {
        channels: 3,
        height: SIZE,
        width: SIZE,
        data,
    }
}

fn tr(actor: u32, env: u32, episode: u64, step: u32, done: bool) -> Transition {
    Transition {
        actor_id: actor,
        env_id: env,
        episode,
        step,
        observation: (step == 0).then(|| frame_of(actor, env, episode, 0)),
        action: step % 4,
        reward: step as f32 * 0.5,
        next_observation: Some(frame_of(actor, env, episode, step + 1)),
        done,
        weights_version: u64::from(step),
        epsilon: 0.1,
        // Actor 1 stands for a piloted actor whose pilot took every second move.
        demonstration: actor == 1 && step.is_multiple_of(2),
    }
}

fn episode(store: &ReplayStore, actor: u32, env: u32, episode: u64, steps: u32) {
    for s in 0..steps {
        store
            .insert(tr(actor, env, episode, s, s + 1 == steps))
            .unwrap();
    }
}

#[test]
fn transitions_link_frames_once_and_episodes_do_not_share_frames() {
    let store = ReplayStore::with_seed(config(100), 1).unwrap();
    episode(&store, 0, 0, 0, 5);
    assert_eq!(store.frames_stored(), 6, "5 transitions reference 6 frames");
    episode(&store, 0, 0, 1, 5);
    assert_eq!(
        store.frames_stored(),
        12,
        "the new episode's x_0 is its own frame, not the terminal frame of the last"
    );
    store.check_consistency().unwrap();
    // Each transition's x_t is the previous transition's x_{t+1}, and across the boundary the
    // first transition of episode 1 starts from its own x_0.
    for key in 0..10u64 {
        let b = store.get(key).unwrap();
        let (ep, step) = (key / 5, (key % 5) as u32);
        assert_eq!(b.observations, frame_of(0, 0, ep, step).data, "key {key}");
        assert_eq!(b.next_observations, frame_of(0, 0, ep, step + 1).data);
        assert_eq!(b.actions, vec![step % 4]);
        assert_eq!(b.dones, vec![step == 4]);
    }
    // After `done` the episode is closed: a continuation is refused.
    let err = store.insert(tr(0, 0, 1, 5, false)).unwrap_err();
    assert!(
        matches!(err, ReplayError::Invalid { field: "step", .. }),
        "{err}"
    );
}

#[test]
fn interleaved_environments_link_independently() {
    let store = ReplayStore::with_seed(config(100), 1).unwrap();
    for s in 0..4 {
        for (a, e) in [(0, 0), (0, 1), (1, 0)] {
            store.insert(tr(a, e, 0, s, false)).unwrap();
        }
    }
    assert_eq!(store.frames_stored(), 15);
    for key in 0..12u64 {
        let (s, which) = ((key / 3) as u32, key % 3);
        let (a, e) = [(0, 0), (0, 1), (1, 0)][which as usize];
        let b = store.get(key).unwrap();
        assert_eq!(b.observations, frame_of(a, e, 0, s).data);
        assert_eq!(b.next_observations, frame_of(a, e, 0, s + 1).data);
    }
    store.check_consistency().unwrap();
}

#[test]
fn a_session_resending_what_it_stored_is_stored_once() {
    let store = ReplayStore::with_seed(config(100), 1).unwrap();
    let report = |episode| EpisodeReport {
        actor_id: 0,
        env_id: 1,
        episode,
        accumulated_outflow: 10.0,
        ..Default::default()
    };
    let stored = |t| store.insert_in(Some(7), t).unwrap();
    // Episode 0 of (0, 1): steps 0-2, then a reconnect resends steps 1-2 and goes on to 3-4.
    for s in 0..3 {
        assert_eq!(stored(tr(0, 1, 0, s, false)), Inserted::Stored);
    }
    for s in 1..3 {
        assert_eq!(
            stored(tr(0, 1, 0, s, false)),
            Inserted::Duplicate,
            "step {s}"
        );
    }
    for s in 3..5 {
        assert_eq!(stored(tr(0, 1, 0, s, s == 4)), Inserted::Stored);
    }
    assert_eq!(
        store.report_episode_in(Some(7), report(0)).unwrap(),
        Inserted::Stored
    );
    // A resend across the episode's end: its last step and report, then the next episode.
    assert_eq!(stored(tr(0, 1, 0, 4, true)), Inserted::Duplicate);
    assert_eq!(
        store.report_episode_in(Some(7), report(0)).unwrap(),
        Inserted::Duplicate
    );
    assert_eq!(stored(tr(0, 1, 1, 0, false)), Inserted::Stored);
    // Another environment, and the same ids from a new session (a restarted actor, which
    // counts its episodes from 0 again), are new items.
    assert_eq!(stored(tr(0, 0, 0, 0, false)), Inserted::Stored);
    assert_eq!(
        store.insert_in(Some(8), tr(0, 1, 0, 0, false)).unwrap(),
        Inserted::Stored
    );
    assert_eq!(
        store.report_episode_in(Some(8), report(0)).unwrap(),
        Inserted::Stored
    );
    // Without a session nothing is taken for a resend: step 0 twice opens the episode twice.
    store.insert(tr(0, 1, 0, 0, false)).unwrap();
    store.insert(tr(0, 1, 0, 0, false)).unwrap();
    let stats = store.stats();
    assert_eq!(
        (
            stats.inserted_total,
            stats.duplicates_total,
            stats.episodes_total
        ),
        (10, 4, 2)
    );
    assert_eq!(stats.actors[0].transitions, 10);
    store.check_consistency().unwrap();
    // What was stored, in order (weights_version is the step in these transitions).
    let steps: Vec<u64> = (0..10)
        .map(|k| store.get(k).unwrap().weights_versions[0])
        .collect();
    assert_eq!(steps, [0, 1, 2, 3, 4, 0, 0, 0, 0, 0]);
}

#[test]
fn eviction_is_fifo_and_frees_frames() {
    let store = ReplayStore::with_seed(config(5), 1).unwrap();
    episode(&store, 0, 0, 0, 8);
    let st = store.stats();
    assert_eq!((st.size, st.inserted_total, st.evicted_total), (5, 8, 3));
    for key in 0..3 {
        assert!(store.get(key).is_none(), "key {key} was evicted first");
    }
    for key in 3..8 {
        let b = store.get(key).unwrap();
        assert_eq!(b.observations, frame_of(0, 0, 0, key as u32).data);
    }
    assert_eq!(
        store.frames_stored(),
        6,
        "evicted transitions' frames are freed"
    );
    store.check_consistency().unwrap();
}

#[test]
fn byte_cap_is_never_exceeded() {
    // Incompressible frames, so the byte cap binds before the transition cap.
    let mut c = config(10_000);
    c.frame.size = 64;
    c.max_bytes = 1 << 20;
    let store = ReplayStore::with_seed(c, 1).unwrap();
    let fb = 3 * 64 * 64;
    let noise = |seed: u32| {
        let mut x = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
        let data = (0..fb)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 17;
                x ^= x << 5;
                x as u8
            })
            .collect();
        Frame {
            channels: 3,
            height: 64,
            width: 64,
            data,
        }
    };
    for s in 0..200u32 {
        store
            .insert(Transition {
                step: s,
                observation: (s == 0).then(|| noise(1_000_000)),
                next_observation: Some(noise(s)),
                ..Default::default()
            })
            .unwrap();
        let st = store.stats();
        assert!(
            st.bytes <= st.byte_capacity,
            "{} > {}",
            st.bytes,
            st.byte_capacity
        );
    }
    let st = store.stats();
    assert!(st.evicted_total > 0 && st.size < 200, "{st:?}");
    store.check_consistency().unwrap();
}

#[test]
fn every_bad_field_is_rejected_named_and_counted() {
    let store = ReplayStore::with_seed(config(100), 1).unwrap();
    let bad_shape = Frame {
        channels: 3,
        height: 9,
        width: 9,
        data: vec![0; 3 * 81],
    };
    let short = Frame {
        data: vec![0; FB - 1],
        ..frame_of(0, 0, 0, 0)
    };
    let cases: Vec<(&str, Transition)> = vec![
        (
            "actor_id",
            Transition {
                actor_id: 4,
                ..tr(0, 0, 0, 0, false)
            },
        ),
        (
            "env_id",
            Transition {
                env_id: 9,
                ..tr(0, 0, 0, 0, false)
            },
        ),
        (
            "action",
            Transition {
                action: 4,
                ..tr(0, 0, 0, 0, false)
            },
        ),
        (
            "reward",
            Transition {
                reward: f32::NAN,
                ..tr(0, 0, 0, 0, false)
            },
        ),
        (
            "reward",
            Transition {
                reward: f32::INFINITY,
                ..tr(0, 0, 0, 0, false)
            },
        ),
        (
            "epsilon",
            Transition {
                epsilon: 1.5,
                ..tr(0, 0, 0, 0, false)
            },
        ),
        (
            "observation",
            Transition {
                observation: None,
                ..tr(0, 0, 0, 0, false)
            },
        ),
        (
            "observation",
            Transition {
                observation: Some(bad_shape.clone()),
                ..tr(0, 0, 0, 0, false)
            },
        ),
        (
            "observation",
            Transition {
                observation: Some(short.clone()),
                ..tr(0, 0, 0, 0, false)
            },
        ),
        (
            "observation",
            Transition {
                observation: Some(frame_of(0, 0, 0, 0)),
                ..tr(0, 0, 0, 1, false)
            },
        ),
        (
            "next_observation",
            Transition {
                next_observation: None,
                ..tr(0, 0, 0, 0, false)
            },
        ),
        (
            "next_observation",
            Transition {
                next_observation: Some(short),
                ..tr(0, 0, 0, 0, false)
            },
        ),
        ("step", tr(1, 1, 0, 3, false)),
    ];
    for (i, (field, t)) in cases.into_iter().enumerate() {
        let err = store.insert(t).unwrap_err();
        match &err {
            ReplayError::Invalid { field: f, reason } => {
                assert_eq!(f, &field, "case {i}: {err}");
                assert!(!reason.is_empty());
            }
            other => panic!("case {i}: expected Invalid({field}), got {other}"),
        }
        let status = tonic::Status::from(err);
        assert_eq!(status.code(), tonic::Code::InvalidArgument);
        assert!(status.message().contains(field), "{}", status.message());
        assert_eq!(store.stats().rejected_total, i as u64 + 1);
    }
    // A gap inside an open episode is the "previous frame never arrived" case.
    store.insert(tr(2, 2, 0, 0, false)).unwrap();
    let err = store.insert(tr(2, 2, 0, 2, false)).unwrap_err();
    assert!(err.to_string().contains("no preceding step 1"), "{err}");
    let st = store.stats();
    assert_eq!(
        (st.size, st.rejected_total),
        (1, 14),
        "nothing malformed is stored"
    );
    let bad_report = EpisodeReport {
        accumulated_outflow: f64::NAN,
        ..Default::default()
    };
    assert!(store.report_episode(bad_report).is_err());
    let nowhere = EpisodeReport {
        robot_start: Some(Position {
            x: 0.4,
            y: f32::INFINITY,
        }),
        ..Default::default()
    };
    let err = store.report_episode(nowhere).unwrap_err();
    assert!(err.to_string().contains("robot_start"), "{err}");
    assert_eq!(store.stats().rejected_total, 16);
    store.check_consistency().unwrap();
}

/// Pearson's chi-square statistic of observed counts against expected probabilities.
fn chi_square(counts: &[u64], probs: &[f64]) -> f64 {
    let n: u64 = counts.iter().sum();
    counts
        .iter()
        .zip(probs)
        .map(|(&c, &p)| {
            let e = p * n as f64;
            (c as f64 - e).powi(2) / e
        })
        .sum()
}

#[test]
fn uniform_sampling_is_uniform() {
    let store = ReplayStore::with_seed(config(20), 7).unwrap();
    episode(&store, 0, 0, 0, 30); // keys 10..30 stored
    let mut counts = vec![0u64; 20];
    for _ in 0..500 {
        let b = store.sample(40).unwrap();
        for k in b.keys {
            counts[(k - 10) as usize] += 1;
        }
        assert!(b.weights.iter().all(|&w| w == 1.0));
    }
    // 19 degrees of freedom: P(chi2 > 43.8) = 0.001.
    let chi2 = chi_square(&counts, &[1.0 / 20.0; 20]);
    assert!(chi2 < 43.8, "chi2 {chi2}, counts {counts:?}");
}

#[test]
fn prioritized_sampling_is_proportional_with_correct_weights() {
    let mut c = config(16);
    c.prioritized = Some(Prioritized {
        alpha: 1.0,
        beta: 0.5,
        eps: 1e-6,
    });
    let store = ReplayStore::with_seed(c, 3).unwrap();
    episode(&store, 0, 0, 0, 20); // keys 4..20, 16 stored
    let keys: Vec<u64> = (0..20).collect();
    let prios: Vec<f32> = (0..20).map(|k| (k % 5 + 1) as f32).collect();
    assert_eq!(
        store.update_priorities(&keys, &prios).unwrap(),
        16,
        "evicted keys skipped"
    );
    let p: Vec<f64> = (4..20u64).map(|k| (k % 5 + 1) as f64).collect();
    let total: f64 = p.iter().sum();
    let probs: Vec<f64> = p.iter().map(|x| x / total).collect();
    let mut counts = vec![0u64; 16];
    for _ in 0..500 {
        let b = store.sample(32).unwrap();
        for (k, w) in b.keys.iter().zip(&b.weights) {
            counts[(k - 4) as usize] += 1;
            // w_i / max w = (p_i / p_min)^-beta, p_min = 1 (+eps).
            let expect = (((k % 5 + 1) as f64 + 1e-6) / (1.0 + 1e-6)).powf(-0.5);
            assert!(
                (f64::from(*w) - expect).abs() < 1e-4,
                "key {k}: {w} vs {expect}"
            );
        }
    }
    // 15 degrees of freedom: P(chi2 > 37.7) = 0.001.
    let chi2 = chi_square(&counts, &probs);
    assert!(chi2 < 37.7, "chi2 {chi2}, counts {counts:?}");
    let err = store.update_priorities(&[5], &[f32::NAN]).unwrap_err();
    assert!(matches!(
        err,
        ReplayError::Invalid {
            field: "priorities",
            ..
        }
    ));
    assert!(store.update_priorities(&[5, 6], &[1.0]).is_err());
}

#[test]
fn rate_limiter_blocks_with_a_clear_timeout_and_counts_blocked_time() {
    let mut c = config(1000);
    c.samples_per_insert = Some(1.0);
    c.spi_tolerance = 8.0;
    c.min_size_to_sample = 10;
    let store = ReplayStore::with_seed(c, 1).unwrap();
    // Samples wait for min_size_to_sample.
    let err = store.sample(4).unwrap_err();
    assert!(
        matches!(err, ReplayError::Timeout { what: "sample", .. }),
        "{err}"
    );
    assert_eq!(
        tonic::Status::from(err).code(),
        tonic::Code::DeadlineExceeded
    );
    // Inserts run ahead by at most the tolerance, then time out.
    let mut inserted = 0;
    let err = loop {
        match store.insert(tr(0, 0, 0, inserted, false)) {
            Ok(()) => inserted += 1,
            Err(e) => break e,
        }
        assert!(inserted < 100, "the limiter never blocked inserts");
    };
    assert!(
        matches!(err, ReplayError::Timeout { what: "insert", .. }),
        "{err}"
    );
    assert!(err.to_string().contains("samples_per_insert"), "{err}");
    assert_eq!(
        inserted, 19,
        "10 to fill, then the centre 10 plus tolerance 8 allows 9 more"
    );
    // Sampling makes room; a blocked insert on another thread is released by it.
    std::thread::scope(|s| {
        // The insert timeout is 50 ms; the sample comes 10 ms into the wait.
        let h = s.spawn(|| store.insert(tr(0, 0, 0, inserted, false)));
        std::thread::sleep(Duration::from_millis(10));
        store.sample(8).unwrap();
        h.join().unwrap().unwrap();
    });
    let st = store.stats();
    assert!(
        st.insert_blocked_seconds > 0.04 && st.sample_blocked_seconds > 0.04,
        "{st:?}"
    );
    store.check_consistency().unwrap();
}

#[test]
fn batch_decodes_to_f32() {
    let store = ReplayStore::with_seed(config(10), 1).unwrap();
    episode(&store, 0, 0, 0, 3);
    let b = store.sample(4).unwrap();
    let f = b.observations_f32();
    assert_eq!(f.len(), 4 * FB);
    assert!(
        f.iter()
            .zip(&b.observations)
            .all(|(x, &u)| (x * 255.0 - f32::from(u)).abs() < 1e-3)
    );
}

#[test]
fn n_step_returns_sum_each_episode_and_stop_at_its_end_or_its_newest_step() {
    let store = ReplayStore::with_seed(config(100), 5).unwrap();
    // (actor, env, episode, step, done) in insertion order, which is key order. Environment
    // (0, 0) ends its episode; (0, 1) is still running; (1, 0) starts a new episode without
    // ending the old one. They interleave as a fleet's do.
    let mut stored = Vec::new();
    for s in 0..6 {
        stored.push((0, 0, 0, s, s == 5));
        if s < 4 {
            stored.push((0, 1, 0, s, false));
        }
        if s < 2 {
            stored.push((1, 0, 0, s, false));
        } else if s < 5 {
            stored.push((1, 0, 1, s - 2, false));
        }
    }
    for &(a, e, ep, st, done) in &stored {
        store.insert(tr(a, e, ep, st, done)).unwrap();
    }
    let returns = Returns {
        steps: 3,
        gamma: 0.5,
    };
    let batch = store.sample_returns(2000, returns).unwrap();
    let mut seen = vec![false; stored.len()];
    for i in 0..batch.len() {
        let key = batch.keys[i] as usize;
        seen[key] = true;
        // The model: follow the same environment's next step of the same episode.
        let (a, e, ep, t, _) = stored[key];
        let (mut k, mut reward, mut done) = (0, 0.0f32, false);
        while k < 3 && !done {
            let Some(&(.., d)) = stored[key..]
                .iter()
                .find(|x| (x.0, x.1, x.2, x.3) == (a, e, ep, t + k))
            else {
                break;
            };
            reward += 0.5f32.powi(k as i32) * (t + k) as f32 * 0.5;
            (k, done) = (k + 1, d);
        }
        assert_eq!(batch.steps[i], k, "transition {:?}", stored[key]);
        assert_eq!(batch.rewards[i], reward, "transition {:?}", stored[key]);
        assert_eq!(batch.dones[i], done, "transition {:?}", stored[key]);
        assert_eq!(batch.actions[i], t % 4, "u_t is the first step's");
        assert_eq!(
            batch.demonstrations[i],
            a == 1 && t.is_multiple_of(2),
            "whether the pilot chose u_t, as u_t is the first step's"
        );
        assert_eq!(
            &batch.observations[i * FB..(i + 1) * FB],
            &frame_of(a, e, ep, t).data[..]
        );
        assert_eq!(
            &batch.next_observations[i * FB..(i + 1) * FB],
            &frame_of(a, e, ep, t + k).data[..],
            "x_(t+k) of {:?}",
            stored[key]
        );
    }
    assert!(seen.iter().all(|&s| s), "every transition was sampled");
    // Spot checks of the model: 3 steps inside an episode, fewer at its end, at the newest
    // arrived step, and where a new episode began.
    let steps_of =
        |key: usize| batch.steps[batch.keys.iter().position(|&k| k == key as u64).unwrap()];
    let key_of = |x: (u32, u32, u64, u32)| {
        stored
            .iter()
            .position(|s| (s.0, s.1, s.2, s.3) == x)
            .unwrap()
    };
    assert_eq!(steps_of(key_of((0, 0, 0, 0))), 3);
    assert_eq!(steps_of(key_of((0, 0, 0, 4))), 2);
    assert_eq!(steps_of(key_of((0, 1, 0, 2))), 2);
    assert_eq!(steps_of(key_of((1, 0, 0, 1))), 1);

    for bad in [
        Returns {
            steps: 0,
            gamma: 0.5,
        },
        Returns {
            steps: 65,
            gamma: 0.5,
        },
        Returns {
            steps: 3,
            gamma: f32::NAN,
        },
        Returns {
            steps: 3,
            gamma: 1.5,
        },
    ] {
        let err = store.sample_returns(4, bad).unwrap_err();
        assert!(matches!(err, ReplayError::BadRequest(_)), "{bad:?}: {err}");
    }
}

fn filled(capacity: usize, prioritized: bool) -> ReplayStore {
    let mut c = config(capacity);
    c.samples_per_insert = Some(2.0);
    c.spi_tolerance = 1000.0;
    if prioritized {
        c.prioritized = Some(Prioritized::default());
    }
    let store = ReplayStore::with_seed(c, 11).unwrap();
    episode(&store, 0, 0, 0, 12);
    episode(&store, 1, 2, 0, 5);
    store.insert(tr(2, 1, 3, 0, false)).unwrap(); // an open episode (cursor)
    store.insert(tr(2, 1, 3, 1, false)).unwrap();
    store
        .report_episode(EpisodeReport {
            actor_id: 1,
            accumulated_outflow: 12.5,
            ..Default::default()
        })
        .unwrap();
    let _ = store.insert(tr(0, 0, 0, 40, false)); // one rejected
    if prioritized {
        let keys: Vec<u64> = (0..20).collect();
        let pr: Vec<f32> = (0..20).map(|k| k as f32 * 0.3).collect();
        store.update_priorities(&keys, &pr).unwrap();
    }
    store.sample(5).unwrap();
    store
}

#[test]
fn snapshot_round_trip_is_bit_exact() {
    for prioritized in [false, true] {
        let store = filled(15, prioritized);
        let dir = tempfile::tempdir().unwrap();
        let info = store.write_snapshot(dir.path()).unwrap();
        assert_eq!(info.transitions, 15);
        let restored =
            ReplayStore::load_snapshot(dir.path(), store.config(), OnMismatch::Refuse).unwrap();
        restored.check_consistency().unwrap();
        let dir2 = tempfile::tempdir().unwrap();
        let info2 = restored.write_snapshot(dir2.path()).unwrap();
        assert!(
            std::fs::read(&info.path).unwrap() == std::fs::read(&info2.path).unwrap(),
            "a restored store writes the identical snapshot (prioritized: {prioritized})"
        );
        let (a, b) = (store.stats(), restored.stats());
        assert_eq!(a.inserted_total, b.inserted_total);
        assert_eq!(a.sampled_total, b.sampled_total);
        assert_eq!(a.rejected_total, b.rejected_total);
        assert_eq!(a.bytes, b.bytes);
        assert_eq!(a.actors, b.actors);
        // Same sampler state, same contents: the next batches are identical.
        assert_eq!(store.sample(8).unwrap(), restored.sample(8).unwrap());
        // The open episode continues after the restore.
        restored.insert(tr(2, 1, 3, 2, false)).unwrap();
        assert_eq!(restored.drain_episode_reports().len(), 1);
    }
}

#[test]
fn half_written_or_corrupt_snapshots_are_never_loaded() {
    let store = filled(15, false);
    let dir = tempfile::tempdir().unwrap();
    let first = store.write_snapshot(dir.path()).unwrap();
    store.insert(tr(3, 3, 0, 0, false)).unwrap();
    let second = store.write_snapshot(dir.path()).unwrap();
    assert_eq!(second.generation, first.generation + 1);
    // A newer file without its completion marker (killed mid-write) is ignored.
    std::fs::write(dir.path().join("snapshot-0000000009.bin"), b"partial").unwrap();
    let r = ReplayStore::load_snapshot(dir.path(), store.config(), OnMismatch::Refuse).unwrap();
    assert_eq!(r.stats().inserted_total, store.stats().inserted_total);
    // A flipped byte in the newest: its marker no longer matches and the older one is loaded.
    let mut bytes = std::fs::read(&second.path).unwrap();
    bytes[100] ^= 0xff;
    std::fs::write(&second.path, &bytes).unwrap();
    let r = ReplayStore::load_snapshot(dir.path(), store.config(), OnMismatch::Refuse).unwrap();
    assert_eq!(r.stats().inserted_total, store.stats().inserted_total - 1);
    // Nothing complete at all.
    let empty = tempfile::tempdir().unwrap();
    let err =
        ReplayStore::load_snapshot(empty.path(), store.config(), OnMismatch::Refuse).unwrap_err();
    assert!(matches!(err, ReplayError::NoSnapshot(_)), "{err}");
    // Old generations are pruned.
    store.write_snapshot(dir.path()).unwrap();
    let complete = crate::snapshot::generations(dir.path()).unwrap();
    assert_eq!(complete.len(), crate::snapshot::SNAPSHOTS_KEPT);
}

#[test]
fn a_mismatched_config_is_refused_or_adapted_without_deadlock() {
    let store = filled(15, true);
    let dir = tempfile::tempdir().unwrap();
    store.write_snapshot(dir.path()).unwrap();
    let mut other = store.config();
    other.capacity = 6;
    other.samples_per_insert = Some(16.0);
    other.spi_tolerance = 4.0;
    other.min_size_to_sample = 2;
    let err =
        ReplayStore::load_snapshot(dir.path(), other.clone(), OnMismatch::Refuse).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, ReplayError::ConfigMismatch { .. }));
    assert!(
        msg.contains("capacity") && msg.contains("samples_per_insert"),
        "{msg}"
    );
    let adapted = ReplayStore::load_snapshot(dir.path(), other.clone(), OnMismatch::Adapt).unwrap();
    adapted.check_consistency().unwrap();
    assert_eq!(adapted.stats().size, 6);
    // Both directions move: a sample and an insert succeed right away.
    adapted.sample(2).unwrap();
    adapted.insert(tr(3, 0, 0, 0, false)).unwrap();
    adapted.sample(2).unwrap();
    // The newest six keys survive, prioritized sampling still works.
    let b = adapted.sample(32).unwrap();
    let newest = adapted.stats().inserted_total;
    assert!(b.keys.iter().all(|&k| k + 6 >= newest), "{:?}", b.keys);
    // A different frame shape is never adapted.
    other.frame.size = 16;
    let err = ReplayStore::load_snapshot(dir.path(), other, OnMismatch::Adapt).unwrap_err();
    assert!(err.to_string().contains("frame"), "{err}");
}

#[test]
fn compresses_rendered_frames_well() {
    // Filled discs on black, like the simulator's renderer: far under 15 KB per transition.
    let mut c = config(200);
    c.frame.size = 200;
    let store = ReplayStore::with_seed(c, 1).unwrap();
    let discs = |step: u32| {
        let mut data = vec![0u8; 3 * 200 * 200];
        for p in 0..60u32 {
            let ch = (p % 2) as usize;
            let cx = ((p * 37 + step * 3) % 190) as i32 + 5;
            let cy = ((p * 53 + step) % 190) as i32 + 5;
            for y in cy - 7..=cy + 7 {
                for x in cx - 7..=cx + 7 {
                    if (x - cx).pow(2) + (y - cy).pow(2) <= 49
                        && (0..200).contains(&x)
                        && (0..200).contains(&y)
                    {
                        data[ch * 40_000 + y as usize * 200 + x as usize] = 255;
                    }
                }
            }
        }
        Frame {
            channels: 3,
            height: 200,
            width: 200,
            data,
        }
    };
    for s in 0..100 {
        store
            .insert(Transition {
                step: s,
                observation: (s == 0).then(|| discs(0)),
                next_observation: Some(discs(s + 1)),
                ..Default::default()
            })
            .unwrap();
    }
    let st = store.stats();
    assert!(st.mean_bytes_per_transition < 15_000.0, "{st:?}");
}

/// One model step for the property test.
#[derive(Debug, Clone)]
enum Op {
    Step(u32),
    End(u32),
    Sample,
}

fn op() -> impl Strategy<Value = Op> {
    prop_oneof![
        6 => (0..3u32).prop_map(Op::Step),
        1 => (0..3u32).prop_map(Op::End),
        1 => Just(Op::Sample),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    /// The store against a plain VecDeque model: FIFO contents, frames by content, counts.
    #[test]
    fn store_matches_a_vecdeque_model(ops in prop::collection::vec(op(), 1..120), cap in 1usize..12) {
        let store = ReplayStore::with_seed(config(cap), 5).unwrap();
        let mut model: VecDeque<(u64, Vec<u8>, Vec<u8>, bool)> = VecDeque::new();
        let mut next_step = [0u32; 3];
        let mut episode_no = [0u64; 3];
        let mut key = 0u64;
        for op in ops {
            match op {
                Op::Step(env) | Op::End(env) => {
                    let e = env as usize;
                    let done = matches!(op, Op::End(_));
                    let t = tr(0, env, episode_no[e], next_step[e], done);
                    let obs = frame_of(0, env, episode_no[e], next_step[e]).data;
                    let next = t.next_observation.clone().unwrap().data;
                    store.insert(t).unwrap();
                    model.push_back((key, obs, next, done));
                    key += 1;
                    if model.len() > cap { model.pop_front(); }
                    if done { next_step[e] = 0; episode_no[e] += 1; } else { next_step[e] += 1; }
                }
                Op::Sample => {
                    if model.is_empty() {
                        prop_assert!(store.sample(3).is_err());
                    } else {
                        let b = store.sample(3).unwrap();
                        for (i, k) in b.keys.iter().enumerate() {
                            let m = model.iter().find(|m| m.0 == *k);
                            prop_assert!(m.is_some(), "sampled key {} not in the model", k);
                            let m = m.unwrap();
                            prop_assert_eq!(&b.observations[i * FB..(i + 1) * FB], &m.1[..]);
                            prop_assert_eq!(&b.next_observations[i * FB..(i + 1) * FB], &m.2[..]);
                            prop_assert_eq!(b.dones[i], m.3);
                        }
                    }
                }
            }
            let st = store.stats();
            prop_assert_eq!(st.size as usize, model.len());
            prop_assert_eq!(st.inserted_total, key);
            prop_assert!(store.check_consistency().is_ok(), "{:?}", store.check_consistency());
        }
        for m in &model {
            let b = store.get(m.0).unwrap();
            prop_assert_eq!(&b.observations, &m.1);
            prop_assert_eq!(&b.next_observations, &m.2);
        }
    }
}
