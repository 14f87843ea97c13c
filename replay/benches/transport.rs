//! Replay and transport benchmarks, each against a plain memcpy of the same bytes measured in the
//! same run. Frames are real simulator frames (`pedreg_sim::Env`, case 2, 200 px).
//!
//! `cargo bench -p pedreg-replay --bench transport` (environment: `BENCH_SHM_N`, `BENCH_GRPC_N`,
//! `BENCH_SHM_PRODUCERS` to change the sizes, `BENCH_SHM_REPS` to repeat the shared-memory pair).

use std::io::Write;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use pedreg_proto::v1::{Frame, Transition};
use pedreg_replay::{ReplayConfig, ReplayStore, Returns, ShmIngest};
use pedreg_sim::{Action, Env, RobotMode, Scenario, SimConfig};

#[path = "../tests/support/mod.rs"]
mod support;
use support::{GrpcServer, small_config};

const PRODUCER: &str = env!("CARGO_BIN_EXE_replay-test-producer");
const SIZE: u32 = 200;
const FB: usize = 3 * 200 * 200;

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// Frames of real episodes: x_0 .. x_steps of case 2 with the robot moving around.
fn sim_frames(seed: u64, steps: usize) -> Vec<Vec<u8>> {
    let mut env = Env::new(SimConfig::default()).expect("sim config");
    let scenario = Scenario::case2().robot(RobotMode::Controlled { x: 2.0, y: 2.0 });
    let mut frames = vec![env.reset(seed, &scenario).expect("reset").to_vec()];
    let actions = [Action::Up, Action::Right, Action::Down, Action::Left];
    for t in 0..steps {
        let step = env.step(actions[(t / 3) % 4]);
        frames.push(step.observation.to_vec());
    }
    frames
}

fn frame(data: &[u8]) -> Frame {
    Frame {
        channels: 3,
        height: SIZE,
        width: SIZE,
        data: data.to_vec(),
    }
}

/// Copies `n` frames (cycling through the pool) into one buffer; transitions/s.
fn memcpy_rate(frames: &[Vec<u8>], n: usize) -> f64 {
    let mut dst = vec![0u8; FB];
    let start = Instant::now();
    for i in 0..n {
        dst.copy_from_slice(&frames[i % frames.len()]);
        std::hint::black_box(&mut dst);
    }
    n as f64 / start.elapsed().as_secs_f64()
}

fn config(capacity: usize) -> ReplayConfig {
    small_config(capacity, SIZE, 16)
}

fn report(name: &str, n: usize, secs: f64, memcpy: f64) {
    let rate = n as f64 / secs;
    println!(
        "{name:<44} {rate:>10.0} transitions/s {:>8.0} MB/s   memcpy of the same bytes {memcpy:>10.0}/s ({:>6.0} MB/s)  = {:>5.1}% of memcpy",
        rate * FB as f64 / 1e6,
        memcpy * FB as f64 / 1e6,
        100.0 * rate / memcpy
    );
}

/// Waits until the store has `target` insertions; returns seconds from the first to the last.
fn time_ingest(store: &ReplayStore, target: u64, limit: Duration) -> f64 {
    let deadline = Instant::now() + limit;
    while store.stats().inserted_total == 0 {
        assert!(Instant::now() < deadline, "nothing arrived");
        std::thread::sleep(Duration::from_micros(200));
    }
    let start = Instant::now();
    while store.stats().inserted_total < target {
        assert!(
            Instant::now() < deadline,
            "only {} of {target} arrived",
            store.stats().inserted_total
        );
        std::thread::sleep(Duration::from_micros(200));
    }
    start.elapsed().as_secs_f64()
}

fn producer(
    transport: &str,
    target: &str,
    actor: u32,
    frames_file: &str,
    n: usize,
) -> std::process::Child {
    let steps = 400usize;
    let episodes = n.div_ceil(steps);
    let target_flag = if transport == "shm" {
        "--service"
    } else {
        "--endpoint"
    };
    Command::new(PRODUCER)
        .args(["--transport", transport, target_flag, target])
        .args(["--actor-id", &actor.to_string(), "--envs", "1"])
        .args([
            "--episodes",
            &episodes.to_string(),
            "--steps",
            &steps.to_string(),
        ])
        .args(["--size", &SIZE.to_string(), "--frames", frames_file])
        .stdout(Stdio::piped())
        .spawn()
        .expect("start the producer")
}

/// Batches of 32 sampled per second over 3 s (decoded to f32 too with `as_f32`), and the mean
/// number of steps their rewards cover.
fn time_sampling(store: &ReplayStore, returns: Returns, as_f32: bool) -> (f64, f64) {
    let start = Instant::now();
    let (mut batches, mut steps) = (0usize, 0u64);
    while start.elapsed() < Duration::from_secs(3) {
        let b = store.sample_returns(32, returns).unwrap();
        if as_f32 {
            std::hint::black_box(b.observations_f32());
            std::hint::black_box(b.next_observations_f32());
        }
        steps += b.steps.iter().map(|&k| u64::from(k)).sum::<u64>();
        std::hint::black_box(&b);
        batches += 1;
    }
    let rate = batches as f64 / start.elapsed().as_secs_f64();
    (rate, steps as f64 / (32 * batches) as f64)
}

fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .unwrap_or_default()
        .trim()
        .to_string()
}

fn main() {
    // Cargo passes `--bench`; no other arguments are taken.
    println!(
        "load average at start: {} ({} cores)",
        loadavg(),
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    let shm_n = env_usize("BENCH_SHM_N", 40_000);
    let grpc_n = env_usize("BENCH_GRPC_N", 10_000);
    let shm_producers = env_usize("BENCH_SHM_PRODUCERS", 2);

    let t = Instant::now();
    let mut frames = sim_frames(1, 400);
    frames.extend(sim_frames(2, 400));
    println!(
        "frames: {} real simulator frames at {SIZE} px (case 2, two episodes) in {:.1} s",
        frames.len(),
        t.elapsed().as_secs_f64()
    );
    let dir = tempfile::tempdir().unwrap();
    let frames_file = dir.path().join("frames.raw");
    {
        let mut f = std::fs::File::create(&frames_file).unwrap();
        for fr in &frames {
            f.write_all(fr).unwrap();
        }
    }
    let frames_file = frames_file.to_str().unwrap().to_string();

    // 1. Memory per stored transition on real frames.
    let store = ReplayStore::new(config(100_000)).unwrap();
    for (ep, chunk) in [&frames[..401], &frames[401..]].into_iter().enumerate() {
        for (s, next) in chunk[1..].iter().enumerate() {
            store
                .insert(Transition {
                    env_id: 0,
                    episode: ep as u64,
                    step: s as u32,
                    observation: (s == 0).then(|| frame(&chunk[0])),
                    next_observation: Some(frame(next)),
                    done: s + 1 == chunk.len() - 1,
                    ..Default::default()
                })
                .unwrap();
        }
    }
    let st = store.stats();
    println!(
        "memory: {:.0} bytes per stored transition at {SIZE} px ({} transitions, {} frames; naive storage of two raw frames: {} bytes, {:.0}x more)",
        st.mean_bytes_per_transition,
        st.size,
        store.frames_stored(),
        2 * FB,
        2.0 * FB as f64 / st.mean_bytes_per_transition
    );
    println!(
        "memory: 100 000 transitions would take {:.2} GB (naive: {:.1} GB)",
        st.mean_bytes_per_transition * 1e5 / 1e9,
        2.0 * FB as f64 * 1e5 / 1e9
    );

    let nonzero = frames
        .iter()
        .map(|f| f.iter().filter(|&&b| b != 0).count())
        .sum::<usize>() as f64
        / (frames.len() * FB) as f64;
    let blocks_nonzero = frames
        .iter()
        .map(|f| {
            f.chunks_exact(pedreg_replay::codec::BLOCK)
                .filter(|b| b.iter().any(|&x| x != 0))
                .count()
        })
        .sum::<usize>() as f64
        / (frames.len() * FB / pedreg_replay::codec::BLOCK) as f64;
    let mut values = [0usize; 256];
    for b in frames[400].iter() {
        values[*b as usize] += 1;
    }
    let distinct = values.iter().filter(|&&c| c > 0).count();
    println!(
        "frames: {:.1}% of bytes non-zero, {:.1}% of {}-byte blocks non-zero, {distinct} distinct byte values",
        100.0 * nonzero,
        100.0 * blocks_nonzero,
        pedreg_replay::codec::BLOCK
    );

    // Codec alone, per frame.
    let reps = 3;
    let start = Instant::now();
    let encoded: Vec<Vec<u8>> = (0..reps)
        .flat_map(|_| frames.iter().map(|f| pedreg_replay::codec::encode(f)))
        .collect();
    let enc_us = start.elapsed().as_secs_f64() * 1e6 / encoded.len() as f64;
    let mut out = vec![0u8; FB];
    let start = Instant::now();
    for e in &encoded {
        pedreg_replay::codec::decode(e, &mut out).unwrap();
        std::hint::black_box(&mut out);
    }
    let dec_us = start.elapsed().as_secs_f64() * 1e6 / encoded.len() as f64;
    let start = Instant::now();
    let lz: Vec<Vec<u8>> = frames
        .iter()
        .map(|f| lz4_flex::block::compress(f))
        .collect();
    let lz_us = start.elapsed().as_secs_f64() * 1e6 / frames.len() as f64;
    // Tag 0 is the fallback for frames that are not binary images.
    let binary = encoded.iter().filter(|e| e[0] != 0).count();
    println!(
        "codec: {binary} of {} frames use a binary encoding",
        encoded.len()
    );
    let start = Instant::now();
    for f in &frames {
        std::hint::black_box(f.iter().copied().find(|&b| b != 0));
    }
    println!(
        "codec: first non-zero scan {:.1} us",
        start.elapsed().as_secs_f64() * 1e6 / frames.len() as f64
    );
    let mean = |v: &[Vec<u8>]| v.iter().map(Vec::len).sum::<usize>() as f64 / v.len() as f64;
    let memcpy_us = 1e6 / memcpy_rate(&frames, 20_000);
    println!(
        "codec: pedreg codec (sparse bit masks, or zero blocks + lz4) encode {enc_us:.1} us, decode {dec_us:.1} us, {:.0} bytes/frame; plain lz4 encode {lz_us:.1} us, {:.0} bytes/frame; memcpy {memcpy_us:.1} us",
        mean(&encoded),
        mean(&lz)
    );

    // 2. Insert into the store directly (validation + compression + linking), one thread.
    let n = 20_000;
    let memcpy = memcpy_rate(&frames, n);
    let store = ReplayStore::new(config(100_000)).unwrap();
    let items: Vec<Transition> = (0..n)
        .map(|i| {
            let s = (i % 400) as u32;
            Transition {
                episode: (i / 400) as u64,
                step: s,
                observation: (s == 0).then(|| frame(&frames[i % frames.len()])),
                next_observation: Some(frame(&frames[(i + 1) % frames.len()])),
                done: s == 399,
                ..Default::default()
            }
        })
        .take(2000)
        .collect();
    let start = Instant::now();
    let mut done = 0;
    while done < n {
        for t in &items {
            store.insert(t.clone()).unwrap();
        }
        done += items.len();
    }
    report(
        "store.insert (in process, 1 thread)",
        done,
        start.elapsed().as_secs_f64(),
        memcpy,
    );

    // 3. Over shared memory from producer processes, into an ingest that prepares (validates
    // and compresses) on one thread, then on its default pool.
    let memcpy = memcpy_rate(&frames, shm_n);
    let mut thread_counts = vec![1, ShmIngest::default_threads()];
    thread_counts.dedup();
    let reps = env_usize("BENCH_SHM_REPS", 1);
    for threads in (0..reps).flat_map(|_| thread_counts.iter().copied()) {
        let store = Arc::new(ReplayStore::new(config(100_000)).unwrap());
        let service = format!("pedreg-bench/{}/{threads}", std::process::id());
        let ingest = ShmIngest::start_with_threads(store.clone(), &service, threads).unwrap();
        let per = shm_n / shm_producers;
        let children: Vec<_> = (0..shm_producers)
            .map(|a| producer("shm", &service, a as u32, &frames_file, per))
            .collect();
        let expected = (per.div_ceil(400) * 400 * shm_producers) as u64;
        let secs = time_ingest(&store, expected, Duration::from_secs(300));
        for c in children {
            let out = c.wait_with_output().unwrap();
            assert!(out.status.success());
        }
        assert_eq!(store.stats().inserted_total, expected, "every item arrived");
        report(
            &format!("iceoryx2, {shm_producers} producers -> store, {threads} prep thr"),
            expected as usize,
            secs,
            memcpy,
        );
        ingest.stop();
    }

    // 4. Over gRPC on loopback from one producer process.
    let memcpy = memcpy_rate(&frames, grpc_n);
    let store = Arc::new(ReplayStore::new(config(100_000)).unwrap());
    let server = GrpcServer::start(store.clone());
    let addr = server.addr.clone();
    let child = producer("grpc", &addr, 0, &frames_file, grpc_n);
    let expected = (grpc_n.div_ceil(400) * 400) as u64;
    let secs = time_ingest(&store, expected, Duration::from_secs(300));
    assert!(child.wait_with_output().unwrap().status.success());
    report(
        "gRPC loopback, 1 producer process -> store",
        expected as usize,
        secs,
        memcpy,
    );
    let _ = server.stop();

    // 5. Sampling batches of 32, decoded to u8 and to f32.
    let memcpy = memcpy_rate(&frames, 20_000);
    for as_f32 in [false, true] {
        let (rate, _) = time_sampling(&store, Returns::ONE_STEP, as_f32);
        println!(
            "sample batch 32 -> {:<4} {:>10.0} batches/s ({:.0} frames/s decoded; memcpy of the same 64 frames per batch: {:.0} batches/s)",
            if as_f32 { "f32" } else { "u8" },
            rate,
            64.0 * rate,
            memcpy / 64.0
        );
    }
    // 6. The same with 5-step returns (the sampler walks each transition's successors).
    for returns in [
        Returns::ONE_STEP,
        Returns {
            steps: 5,
            gamma: 0.95,
        },
    ] {
        let (rate, mean_steps) = time_sampling(&store, returns, false);
        println!(
            "sample batch 32, {}-step returns -> u8 {rate:>10.0} batches/s (mean k {mean_steps:.2})",
            returns.steps
        );
    }
    println!("load average at end: {}", loadavg());
}
