//! A broken insert stream loses nothing and doubles nothing: a [`GrpcSink`] streams through a
//! loopback proxy that cuts its first connections partway through, and the store ends up with
//! every transition and report exactly once, what was resent and already stored counted as
//! duplicates.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use pedreg_proto::v1::insert_request::Item;
use pedreg_proto::v1::{EpisodeReport, Frame, InsertRequest, Transition};
use pedreg_replay::{GrpcSink, ReplayConfig, ReplayStore};
use tokio::io::AsyncReadExt;
use tokio::net::{TcpListener, TcpStream};

mod support;
use support::{GrpcServer, small_config};

const SIZE: u32 = 32;
const ENVS: u32 = 2;
const EPISODES: u64 = 3;
const STEPS: u32 = 30;
/// Bytes of the client's side of a connection the proxy lets through before it cuts one: about
/// 13 transitions of 3 KB, past HTTP/2's preface and settings.
const CUT_AFTER: u64 = 40_000;
const CUTS: usize = 4;

fn frame(tag: u32) -> Frame {
    Frame {
        channels: 3,
        height: SIZE,
        width: SIZE,
        data: (0..3 * SIZE * SIZE).map(|i| (i + tag) as u8).collect(),
    }
}

/// Every environment's episodes, interleaved as an actor sends them; `weights_version` numbers
/// the transitions so that the stored set can be checked.
fn items() -> Vec<InsertRequest> {
    let mut items = Vec::new();
    let mut number = 0;
    for episode in 0..EPISODES {
        for step in 0..STEPS {
            for env in 0..ENVS {
                let transition = Transition {
                    actor_id: 0,
                    env_id: env,
                    episode,
                    step,
                    observation: (step == 0).then(|| frame(number)),
                    action: step % 4,
                    reward: 1.0,
                    next_observation: Some(frame(number + 1)),
                    done: step + 1 == STEPS,
                    weights_version: number.into(),
                    epsilon: 0.1,
                    demonstration: false,
                };
                number += 1;
                items.push(InsertRequest {
                    item: Some(Item::Transition(transition)),
                });
                if step + 1 == STEPS {
                    items.push(InsertRequest {
                        item: Some(Item::Episode(EpisodeReport {
                            actor_id: 0,
                            env_id: env,
                            episode,
                            ratio_a: 2,
                            ratio_b: 1,
                            accumulated_outflow: 100.0,
                            steps: STEPS,
                            ..Default::default()
                        })),
                    });
                }
            }
        }
    }
    items
}

/// Forwards connections to `upstream`; the first [`CUTS`] are closed, both ways, once the client
/// has sent [`CUT_AFTER`] bytes.
async fn cutting_proxy(listener: TcpListener, upstream: String, cuts: Arc<AtomicUsize>) {
    let mut accepted = 0;
    loop {
        let Ok((client, _)) = listener.accept().await else {
            return;
        };
        let server = TcpStream::connect(&upstream).await.expect("upstream");
        let cut = accepted < CUTS;
        accepted += 1;
        let cuts = cuts.clone();
        tokio::spawn(async move {
            let (mut from_client, mut to_client) = client.into_split();
            let (mut from_server, mut to_server) = server.into_split();
            let down = tokio::spawn(async move {
                let _ = tokio::io::copy(&mut from_server, &mut to_client).await;
            });
            if cut {
                let mut limited = (&mut from_client).take(CUT_AFTER);
                let _ = tokio::io::copy(&mut limited, &mut to_server).await;
                down.abort();
                cuts.fetch_add(1, Ordering::Relaxed);
            } else {
                let _ = tokio::io::copy(&mut from_client, &mut to_server).await;
                let _ = down.await;
            }
        });
    }
}

#[test]
fn a_sink_whose_connection_is_cut_resends_and_the_store_holds_each_item_once() {
    let _ = tracing_subscriber::fmt().with_test_writer().try_init();
    let config = ReplayConfig {
        max_envs_per_actor: ENVS,
        ..small_config(10_000, SIZE, 1)
    };
    let store = Arc::new(ReplayStore::with_seed(config, 3).unwrap());
    let server = GrpcServer::start(store.clone());
    let cuts = Arc::new(AtomicUsize::new(0));
    let summary = server.block_on(async {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let proxy = listener.local_addr().unwrap().to_string();
        tokio::spawn(cutting_proxy(listener, server.addr.clone(), cuts.clone()));
        let mut sink = GrpcSink::connect(&proxy, None, None).await.unwrap();
        for item in items() {
            sink.send(item).await.unwrap();
        }
        sink.finish().await.unwrap()
    });
    let transitions = u64::from(ENVS) * EPISODES * u64::from(STEPS);
    let reports = u64::from(ENVS) * EPISODES;
    assert_eq!(
        cuts.load(Ordering::Relaxed),
        CUTS,
        "the proxy cut every planned connection"
    );
    let stats = store.stats();
    assert_eq!(
        (
            stats.inserted_total,
            stats.episodes_total,
            stats.rejected_total
        ),
        (transitions, reports, 0),
        "{stats:?}"
    );
    // Each item was acknowledged once: as stored, or (when the stream that stored it broke
    // before its acknowledgement came back) as a duplicate on the stream that resent it.
    assert_eq!(
        summary.transitions_accepted + summary.episodes_accepted + summary.duplicates,
        transitions + reports,
        "{summary:?}"
    );
    assert!(
        summary.duplicates <= stats.duplicates_total,
        "{summary:?} {stats:?}"
    );
    let mut stored: Vec<u64> = (0..transitions)
        .map(|key| store.get(key).unwrap().weights_versions[0])
        .collect();
    stored.sort_unstable();
    assert_eq!(
        stored,
        (0..transitions).collect::<Vec<_>>(),
        "each transition once"
    );
    store.check_consistency().unwrap();
    eprintln!(
        "{CUTS} cuts: {transitions} transitions and {reports} reports stored once each, \
         {} resent items dropped as duplicates",
        stats.duplicates_total
    );
    server.stop().unwrap();
}
