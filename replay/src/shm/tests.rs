//! The shared-memory path end to end within one process.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use pedreg_proto::v1::insert_request::Item;
use pedreg_proto::v1::{Frame, InsertRequest, Transition};

use super::*;
use crate::{FrameShape, ReplayConfig, ReplayStore};

/// A store of 16-pixel frames and an ingest on a service of this process and test of its own.
struct Fixture {
    store: Arc<ReplayStore>,
    ingest: ShmIngest,
    name: String,
}

fn fixture(test: &str, capacity: usize, threads: usize) -> Fixture {
    let store = Arc::new(
        ReplayStore::new(ReplayConfig {
            capacity,
            min_size_to_sample: 1,
            frame: FrameShape {
                channels: 3,
                size: 16,
            },
            max_actors: 64,
            ..ReplayConfig::default()
        })
        .unwrap(),
    );
    let name = format!("pedreg-test/{}/{test}", std::process::id());
    let ingest = ShmIngest::start_with_threads(store.clone(), &name, threads).unwrap();
    Fixture {
        store,
        ingest,
        name,
    }
}

fn frame(v: u8) -> Frame {
    Frame {
        channels: 3,
        height: 16,
        width: 16,
        data: vec![v; 3 * 16 * 16],
    }
}

#[test]
fn in_process_round_trip_is_lossless_and_validates() {
    let Fixture {
        store,
        ingest,
        name,
    } = fixture("unit", 1000, ShmIngest::default_threads());
    let mut sink = ShmSink::connect(&name, 0).unwrap();
    for step in 0..300u32 {
        let t = Transition {
            step,
            observation: (step == 0).then(|| frame(0)),
            next_observation: Some(frame(step as u8)),
            ..Default::default()
        };
        sink.send(InsertRequest {
            item: Some(Item::Transition(t)),
        })
        .unwrap();
    }
    let bad = Transition {
        action: 9,
        observation: Some(frame(0)),
        next_observation: Some(frame(1)),
        env_id: 1,
        ..Default::default()
    };
    sink.send(InsertRequest {
        item: Some(Item::Transition(bad)),
    })
    .unwrap();
    let start = Instant::now();
    while store.stats().inserted_total < 300 || store.stats().rejected_total < 1 {
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "{:?}",
            store.stats()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    assert_eq!(store.stats().inserted_total, 300);
    assert_eq!(ingest.counters().rejected.load(Ordering::Relaxed), 1);
    store.check_consistency().unwrap();
    ingest.stop();
}

fn transition(actor: u32, step: u32) -> InsertRequest {
    InsertRequest {
        item: Some(Item::Transition(Transition {
            actor_id: actor,
            step,
            observation: (step == 0).then(|| frame(0)),
            next_observation: Some(frame((step % 200) as u8 + 1)),
            ..Default::default()
        })),
    }
}

/// Producers that send fewer items than the queue holds and go away at once: without the
/// handshake and flush, iceoryx2 dropped the items of those the ingest had not attached to
/// yet (e.g. 140 of 150 arrived here).
#[test]
fn short_lived_publishers_lose_nothing() {
    let Fixture {
        store,
        ingest,
        name,
    } = fixture("short", 10_000, ShmIngest::default_threads());
    let mut sent = 0u64;
    for actor in 0..30u32 {
        let mut sink = ShmSink::connect(&name, actor).unwrap();
        for step in 0..5u32 {
            sink.send(transition(actor, step)).unwrap();
            sent += 1;
        }
        if actor % 2 == 0 {
            sink.flush().unwrap();
            assert_eq!(sink.unconfirmed(), 0);
            // Confirmed means stored: no waiting needed.
            assert_eq!(store.stats().inserted_total, sent);
        }
        // Odd actors rely on the flush when the sink is dropped.
    }
    assert_eq!(store.stats().inserted_total, sent);
    assert_eq!(ingest.counters().transitions.load(Ordering::Relaxed), sent);
    store.check_consistency().unwrap();
    ingest.stop();
}

/// Many items through the parallel preparation: order per publisher (the store refuses a
/// step whose predecessor it has not linked) and exact counts, with one and with four threads.
#[test]
fn parallel_preparation_keeps_order_and_counts() {
    for threads in [1, 4] {
        let Fixture {
            store,
            ingest,
            name,
        } = fixture(&format!("par{threads}"), 10_000, threads);
        let senders: Vec<_> = (0..2u32)
            .map(|actor| {
                let name = name.clone();
                std::thread::spawn(move || {
                    let mut sink = ShmSink::connect(&name, actor).unwrap();
                    for step in 0..1000u32 {
                        sink.send(transition(actor, step)).unwrap();
                    }
                    sink.flush().unwrap();
                })
            })
            .collect();
        for s in senders {
            s.join().unwrap();
        }
        let st = store.stats();
        assert_eq!(
            (st.inserted_total, st.rejected_total),
            (2000, 0),
            "{threads} threads"
        );
        store.check_consistency().unwrap();
        ingest.stop();
    }
    assert!(
        ShmIngest::start_with_threads(
            Arc::new(ReplayStore::new(ReplayConfig::default()).unwrap()),
            "pedreg-test/zero",
            0
        )
        .is_err()
    );
}

/// A transition sent from borrowed frames (the actor's path, no protobuf) arrives as sent.
#[test]
fn a_transition_from_borrowed_frames_arrives_as_sent() {
    let Fixture {
        store,
        ingest,
        name,
    } = fixture("borrowed", 100, 1);
    let mut sink = ShmSink::connect(&name, 0).unwrap();
    let (x0, x1) = (frame(3), frame(4));
    let meta = TransitionMeta {
        action: 2,
        reward: 0.5,
        done: true,
        weights_version: 7,
        demonstration: true,
        ..Default::default()
    };
    sink.send_transition(&meta, Some(FrameRef::from(&x0)), Some(FrameRef::from(&x1)))
        .unwrap();
    sink.flush().unwrap();
    let b = store.get(0).unwrap();
    assert_eq!((b.observations, b.next_observations), (x0.data, x1.data));
    assert_eq!(
        (
            b.actions[0],
            b.rewards[0],
            b.dones[0],
            b.weights_versions[0],
            b.demonstrations[0]
        ),
        (2, 0.5, true, 7, true)
    );
    ingest.stop();
}

/// While the rate limiter holds the inserts back, every publisher gets its turn. The ingest used
/// to fill each batch from the first-connected publisher's full queue, so that a second
/// flooding publisher got nothing stored until the first one paused ([100, 0] here).
#[test]
fn a_throttled_ingest_stores_every_publisher_in_turn() {
    let store = Arc::new(
        ReplayStore::new(ReplayConfig {
            capacity: 10_000,
            // One insert per sampled transition, once 10 are stored: the sampling below lets
            // the inserts through one at a time.
            samples_per_insert: Some(1.0),
            spi_tolerance: 1.0,
            min_size_to_sample: 10,
            sample_timeout: Duration::from_millis(100),
            frame: FrameShape {
                channels: 3,
                size: 16,
            },
            ..ReplayConfig::default()
        })
        .unwrap(),
    );
    let name = format!("pedreg-test/{}/fair", std::process::id());
    let ingest = ShmIngest::start_with_threads(store.clone(), &name, 1).unwrap();
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let sent: Arc<[AtomicU64; 2]> = Arc::new([AtomicU64::new(0), AtomicU64::new(0)]);
    // Both connected before either floods: a sync waits its turn behind the throttled inserts.
    let sinks: Vec<_> = (0..2u32)
        .map(|actor| (actor, ShmSink::connect(&name, actor).unwrap()))
        .collect();
    let senders: Vec<_> = sinks
        .into_iter()
        .map(|(actor, mut sink)| {
            let (stop, sent) = (stop.clone(), sent.clone());
            std::thread::spawn(move || {
                let mut step = 0u32;
                while !stop.load(Ordering::Relaxed) {
                    let meta = TransitionMeta {
                        actor_id: actor,
                        step,
                        // The tag the store keeps and gives back.
                        weights_version: u64::from(actor) + 1,
                        ..Default::default()
                    };
                    let x = frame((step % 200) as u8 + 1);
                    let x0 = (step == 0).then(|| frame(0));
                    sink.send_transition(&meta, x0.as_ref().map(FrameRef::from), Some((&x).into()))
                        .unwrap();
                    sent[actor as usize].fetch_add(1, Ordering::Relaxed);
                    step += 1;
                }
            })
        })
        .collect();
    // Nothing is sampled until both queues are full (the limiter stops the inserts at about a
    // dozen), so that from here on each publisher has more queued than the next 100 inserts
    // take from it, however the threads are scheduled.
    let start = Instant::now();
    while sent
        .iter()
        .any(|n| n.load(Ordering::Relaxed) < QUEUE as u64)
    {
        assert!(start.elapsed() < Duration::from_secs(60), "{sent:?}");
        std::thread::sleep(Duration::from_millis(5));
    }
    let first = store.stats().inserted_total;
    while store.stats().inserted_total < first + 100 {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "{:?}",
            store.stats()
        );
        let _ = store.sample(1);
    }
    let mut per_actor = [0u32; 2];
    for key in first..first + 100 {
        let tag = store.get(key).unwrap().weights_versions[0];
        per_actor[tag as usize - 1] += 1;
    }
    stop.store(true, Ordering::Relaxed);
    while !senders.iter().all(|s| s.is_finished()) {
        let _ = store.sample(1);
    }
    for s in senders {
        s.join().unwrap();
    }
    // The ingest may hold one round of a single publisher's items (at most 16) when sampling
    // starts; every later round alternates.
    assert!(
        per_actor.iter().all(|&n| n >= 40),
        "of 100 inserts with both queues full, {per_actor:?} per publisher"
    );
    store.check_consistency().unwrap();
    ingest.stop();
}

#[test]
fn the_commit_order_takes_each_publisher_in_turn() {
    assert_eq!(
        ingest::fair_order(&[7, 7, 7, 3, 3, 9]),
        vec![0, 3, 5, 1, 4, 2]
    );
    assert!(ingest::fair_order(&[]).is_empty());
}

proptest::proptest! {
    /// A permutation, each publisher's items in the order received, and no publisher's k-th
    /// item before every other publisher's (k−1)-th.
    #[test]
    fn the_commit_order_is_fair_and_keeps_each_publishers_order(
        publishers in proptest::collection::vec(0u128..4, 0..80)
    ) {
        let order = ingest::fair_order(&publishers);
        let mut sorted = order.clone();
        sorted.sort_unstable();
        proptest::prop_assert_eq!(sorted, (0..publishers.len()).collect::<Vec<_>>());
        let rank = |i: usize| publishers[..i].iter().filter(|&&p| p == publishers[i]).count();
        for pair in order.windows(2) {
            let (a, b) = (pair[0], pair[1]);
            proptest::prop_assert!(rank(a) <= rank(b), "{order:?}");
            if publishers[a] == publishers[b] {
                proptest::prop_assert!(a < b);
            }
        }
    }
}

proptest::proptest! {
    /// A transition's scalars, its two flags among them, come out of the shared-memory header as
    /// they went in.
    #[test]
    fn a_transition_header_carries_every_scalar(
        ids in proptest::prelude::any::<(u32, u32, u32, u64, u64)>(),
        action in 0u32..4,
        reward in -1e6f32..1e6,
        epsilon in 0f32..=1.0,
        flags in proptest::prelude::any::<(bool, bool)>(),
    ) {
        let (actor_id, env_id, step, episode, weights_version) = ids;
        let (done, demonstration) = flags;
        let meta = TransitionMeta {
            actor_id,
            env_id,
            episode,
            step,
            action,
            reward,
            done,
            weights_version,
            epsilon,
            demonstration,
        };
        let header = ShmHeader::transition(&meta, None, None).unwrap();
        proptest::prop_assert_eq!(header.meta(), meta);
    }
}
