//! A small test producer for the replay's end-to-end test and benchmarks: one "actor" that
//! sends synthetic episodes (frames of filled discs) over shared memory or gRPC, optionally with
//! malformed items, and prints what it sent as one line on stdout.

use std::time::Duration;

use anyhow::Context;
use clap::{Parser, ValueEnum};
use pedreg_proto::v1::insert_request::Item;
use pedreg_proto::v1::{EpisodeReport, Frame, InsertRequest, Transition};
use pedreg_replay::{DEFAULT_SHM_SERVICE, GrpcSink, ReplayError, ShmSink};

#[derive(ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
enum Transport {
    Shm,
    Grpc,
}

#[derive(Parser, Debug)]
struct Args {
    #[arg(long, value_enum)]
    transport: Transport,
    /// gRPC endpoint (host:port).
    #[arg(long, default_value = "127.0.0.1:50052")]
    endpoint: String,
    #[arg(long)]
    token: Option<String>,
    /// iceoryx2 service name.
    #[arg(long, default_value = DEFAULT_SHM_SERVICE)]
    service: String,
    #[arg(long, default_value_t = 0)]
    actor_id: u32,
    #[arg(long, default_value_t = 2)]
    envs: u32,
    /// Episodes per environment.
    #[arg(long, default_value_t = 2)]
    episodes: u64,
    #[arg(long, default_value_t = 10)]
    steps: u32,
    /// Frame side in pixels.
    #[arg(long, default_value_t = 64)]
    size: u32,
    /// Malformed items to send (each is rejected by the service).
    #[arg(long, default_value_t = 0)]
    malformed: u32,
    /// Raw CHW frames of `--size` back to back, cycled instead of synthetic discs.
    #[arg(long)]
    frames: Option<std::path::PathBuf>,
    /// Pause between items, to give a test time to kill this process mid-stream.
    #[arg(long, default_value_t = 0)]
    pause_ms: u64,
}

/// Filled discs on black, the shape of the simulator's images.
fn discs(size: u32, seed: u64) -> Frame {
    let s = size as i64;
    let mut data = vec![0u8; 3 * (s * s) as usize];
    let r = (s / 25).max(1);
    let mut x = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
    for p in 0..40u64 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        let ch = (p % 3) as i64;
        let cx = (x % s as u64) as i64;
        let cy = ((x >> 20) % s as u64) as i64;
        for y in (cy - r).max(0)..(cy + r + 1).min(s) {
            for xx in (cx - r).max(0)..(cx + r + 1).min(s) {
                if (xx - cx).pow(2) + (y - cy).pow(2) <= r * r {
                    data[(ch * s * s + y * s + xx) as usize] = 255;
                }
            }
        }
    }
    Frame {
        channels: 3,
        height: size,
        width: size,
        data,
    }
}

/// Where frames come from: synthetic discs, or a pool read from a file and cycled.
struct Frames {
    size: u32,
    pool: Vec<Frame>,
}

impl Frames {
    fn get(&self, seed: u64, index: u64) -> Frame {
        if self.pool.is_empty() {
            discs(self.size, seed)
        } else {
            self.pool[(index % self.pool.len() as u64) as usize].clone()
        }
    }
}

/// The valid items, in sending order (environments interleaved step by step), generated lazily
/// so that long runs need no memory.
fn items<'a>(a: &'a Args, frames: &'a Frames) -> impl Iterator<Item = InsertRequest> + 'a {
    (0..a.episodes).flat_map(move |ep| {
        let steps = (0..a.steps).flat_map(move |step| {
            (0..a.envs).map(move |env| {
                let seed = (u64::from(a.actor_id) << 40) ^ (u64::from(env) << 32) ^ (ep << 16);
                let index = ep * u64::from(a.steps + 1) + u64::from(step);
                InsertRequest {
                    item: Some(Item::Transition(Transition {
                        actor_id: a.actor_id,
                        env_id: env,
                        episode: ep,
                        step,
                        observation: (step == 0).then(|| frames.get(seed, index)),
                        action: step % 4,
                        reward: 0.25 * step as f32,
                        next_observation: Some(frames.get(seed + u64::from(step) + 1, index + 1)),
                        done: step + 1 == a.steps,
                        weights_version: ep,
                        epsilon: 1.0,
                        demonstration: false,
                    })),
                }
            })
        });
        let reports = (0..a.envs).map(move |env| InsertRequest {
            item: Some(Item::Episode(EpisodeReport {
                actor_id: a.actor_id,
                env_id: env,
                episode: ep,
                ratio_a: 1,
                ratio_b: 1,
                accumulated_outflow: 10.0,
                raw_exits: 10,
                steps: a.steps,
                epsilon: 1.0,
                weights_version: ep,
                seed: ep,
                ..Default::default()
            })),
        });
        steps.chain(reports)
    })
}

/// A malformed transition: a good one with one bad field, cycling through the kinds.
fn malformed(a: &Args, i: u32) -> InsertRequest {
    let mut t = Transition {
        actor_id: a.actor_id,
        env_id: 0,
        episode: 0,
        step: 0,
        observation: Some(discs(a.size, 1)),
        next_observation: Some(discs(a.size, 2)),
        epsilon: 1.0,
        ..Default::default()
    };
    match i % 4 {
        0 => t.action = 7,
        1 => t.reward = f32::NAN,
        2 => t.next_observation = Some(discs(a.size + 1, 3)),
        _ => {
            // A step whose previous frame never arrived.
            t.step = 5;
            t.episode = 999;
            t.observation = None;
        }
    }
    InsertRequest {
        item: Some(Item::Transition(t)),
    }
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let fb = 3 * (args.size as usize).pow(2);
    let pool = match &args.frames {
        Some(path) => {
            let bytes =
                std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
            anyhow::ensure!(
                !bytes.is_empty() && bytes.len() % fb == 0,
                "{} holds {} bytes, not a whole number of {fb}-byte frames",
                path.display(),
                bytes.len()
            );
            bytes
                .chunks_exact(fb)
                .map(|c| Frame {
                    channels: 3,
                    height: args.size,
                    width: args.size,
                    data: c.to_vec(),
                })
                .collect()
        }
        None => Vec::new(),
    };
    let frames = Frames {
        size: args.size,
        pool,
    };
    let total = u64::from(args.envs) * args.episodes * (u64::from(args.steps) + 1);
    let transitions = (u64::from(args.envs) * args.episodes * u64::from(args.steps)) as usize;
    let episodes = (u64::from(args.envs) * args.episodes) as usize;
    let items = items(&args, &frames);
    let started = std::time::Instant::now();
    let pause = Duration::from_millis(args.pause_ms);
    match args.transport {
        Transport::Shm => {
            let mut sink = ShmSink::connect(&args.service, args.actor_id)?;
            let mut bad = 0;
            let every = if args.malformed > 0 {
                (total as usize / args.malformed as usize).max(1)
            } else {
                usize::MAX
            };
            for (i, item) in items.into_iter().enumerate() {
                if i % every == 0 && bad < args.malformed {
                    sink.send(malformed(&args, bad))?;
                    bad += 1;
                }
                sink.send(item)
                    .with_context(|| format!("actor {}: shared-memory send {i}", args.actor_id))?;
                if !pause.is_zero() {
                    std::thread::sleep(pause);
                }
            }
            while bad < args.malformed {
                sink.send(malformed(&args, bad))?;
                bad += 1;
            }
            // Returns once the replay has handled every item: nothing is left in flight when
            // this process exits.
            sink.flush().context("shared-memory flush")?;
        }
        Transport::Grpc => {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()?;
            rt.block_on(async {
                let mut sink = GrpcSink::connect(&args.endpoint, args.token.clone(), None).await?;
                for item in items {
                    sink.send(item).await.context("gRPC send")?;
                    if !pause.is_zero() {
                        tokio::time::sleep(pause).await;
                    }
                }
                let summary = sink.finish().await?;
                anyhow::ensure!(
                    summary.transitions_accepted as usize == transitions
                        && summary.episodes_accepted as usize == episodes,
                    "service accepted {summary:?}, {transitions} transitions and {episodes} episodes were sent"
                );
                // A malformed item ends its stream with INVALID_ARGUMENT: one stream each.
                for i in 0..args.malformed {
                    let mut sink = GrpcSink::connect(&args.endpoint, args.token.clone(), None).await?;
                    let sent = sink.send(malformed(&args, i)).await;
                    let result = match sent {
                        Ok(()) => sink.finish().await.map(|_| ()),
                        Err(e) => Err(e),
                    };
                    match result {
                        Err(ReplayError::Remote {
                            code: tonic::Code::InvalidArgument,
                            message,
                        }) =>
                        {
                            eprintln!("rejected as expected: {message}");
                        }
                        other => anyhow::bail!("malformed item {i} was not rejected: {other:?}"),
                    }
                }
                anyhow::Ok(())
            })?;
        }
    }
    println!(
        "producer actor={} transitions={transitions} episodes={episodes} malformed={} elapsed_s={:.3}",
        args.actor_id,
        args.malformed,
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
