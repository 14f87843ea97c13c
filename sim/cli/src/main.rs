//! `sim`: one episode (`run`), the HRI characteristics map (`hri-map`), benchmarks (`bench`), the
//! no-robot outflow over time (`outflow`).

mod heatmap;
mod hri;
mod opts;
mod outflow;

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use pedreg_sim::{Action, Env, Kernel, RgbImage, RobotMode, Scenario, SimConfig};

use crate::opts::{PhysicsArgs, parse_robot, parse_seconds};

#[derive(Parser, Debug)]
#[command(name = "sim", version, about = "The pedreg merging-flow simulator")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Runs one episode and prints the accumulated outflow and the raw exits.
    Run(RunArgs),
    /// The HRI characteristics: the robot fixed at each grid position, several runs each.
    HriMap(hri::HriArgs),
    /// Benchmarks: agent-steps per second, seconds per episode, optionally a map's wall time.
    Bench(BenchArgs),
    /// The per-second outflow q_t without a robot, several ratios on one plot (PNG + CSV).
    Outflow(outflow::OutflowArgs),
}

#[derive(clap::Args, Debug)]
struct RunArgs {
    /// Inflow ratio A:B (flow A from the west, flow B from the south); `case3` for the switching
    /// case (5:1, then 1:11 at 300 s, 600 s).
    #[arg(long, default_value = "2:1", env = "PEDREG_RATIO")]
    ratio: String,
    /// Robot fixed at X,Y (metres, on the 0.2 m grid of x in [0, 4], y in [0, 8]).
    #[arg(long, allow_hyphen_values = true)]
    robot: Option<String>,
    /// Episode length in seconds (default 400, case3: 600).
    #[arg(long, allow_hyphen_values = true)]
    seconds: Option<String>,
    /// Seed.
    #[arg(long, default_value_t = 0, env = "PEDREG_SEED")]
    seed: u64,
    /// Write the per-second raw outflow (and present count) as CSV here.
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Write PNG snapshots into this folder.
    #[arg(long)]
    png_dir: Option<PathBuf>,
    /// Seconds between snapshots.
    #[arg(long, default_value_t = 50)]
    png_every: u32,
    #[command(flatten)]
    physics: PhysicsArgs,
}

#[derive(clap::Args, Debug)]
struct BenchArgs {
    /// Inflow ratio for the merging scenario.
    #[arg(long, default_value = "2:1")]
    ratio: String,
    /// Episodes to time (per kernel).
    #[arg(long, default_value_t = 3)]
    episodes: u32,
    /// Pair kernels to time, in turn on the same seeds (each must give the same outflows):
    /// scalar, avx2 (default: every kernel this CPU runs).
    #[arg(long, value_delimiter = ',', value_parser = parse_kernel)]
    kernels: Vec<Kernel>,
    /// Warm-up seconds before the steady-state measurement (the system fills to its cap).
    #[arg(long, default_value_t = 60)]
    warmup: u32,
    /// Also run the step-size convergence check: this many seeds of a no-robot episode at dt
    /// and at dt/2 (in parallel), comparing the mean accumulated outflow.
    #[arg(long, default_value_t = 0)]
    convergence_seeds: u32,
    /// Robot for the convergence check, X,Y (default: none).
    #[arg(long)]
    convergence_robot: Option<String>,
    #[command(flatten)]
    physics: PhysicsArgs,
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Run(a) => run(a),
        Cmd::HriMap(a) => hri::hri_map(a),
        Cmd::Bench(a) => bench(a),
        Cmd::Outflow(a) => outflow::outflow(a),
    }
}

fn run(a: RunArgs) -> Result<()> {
    let config = a.physics.config()?;
    let mut scenario = opts::parse_scenario(&a.ratio)?;
    if let Some(s) = &a.seconds {
        scenario = scenario.seconds(parse_seconds(s)?);
    }
    if let Some(r) = &a.robot {
        let (x, y) = parse_robot(r)?;
        scenario = scenario.robot(RobotMode::Fixed { x, y });
    }
    scenario.validate()?;
    let mut env = Env::new(config)?;
    if let Some(d) = &a.png_dir {
        fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    let start = Instant::now();
    env.reset(a.seed, &scenario)?;
    let mut rows = Vec::new();
    let mut present_sum = 0u64;
    loop {
        let step = env.step(Action::Up);
        let info = step.info;
        let done = step.done;
        rows.push((info.t, info.exits, step.reward, info.present));
        present_sum += u64::from(info.present);
        if let Some(d) = &a.png_dir
            && a.png_every > 0
            && (info.t % a.png_every == 0 || done)
        {
            let l = env.params().channel_length.min(8.0);
            let img = env.snapshot((-l, -l, 8.5, 8.0), 40.0);
            write_png(&d.join(format!("t{:04}.png", info.t)), &img)?;
        }
        if done {
            break;
        }
    }
    let wall = start.elapsed().as_secs_f64();
    let info = env.info();
    let c = env.counters();
    println!(
        "ratio {}  seconds {}  seed {}  robot {:?}",
        scenario.ratio_label(),
        scenario.seconds,
        a.seed,
        scenario.robot
    );
    println!("accumulated outflow {:.1}", info.accumulated_outflow);
    println!("raw exits {}", info.raw_exits_total);
    println!(
        "mean present {:.1}  entered {}  present at end {}",
        present_sum as f64 / f64::from(info.t),
        info.entered_total,
        info.present
    );
    println!(
        "guards: wall {} robot {}  speed clamps {}  non-finite {}  spawn waits {}",
        c.wall_guards, c.robot_guards, c.speed_clamps, c.nonfinite, c.spawn_waits
    );
    println!(
        "wall time {:.2} s  ({:.2} M agent-steps/s)",
        wall,
        c.agent_steps as f64 / wall / 1e6
    );
    if let Some(p) = &a.csv {
        let mut f = fs::File::create(p).with_context(|| format!("creating {}", p.display()))?;
        writeln!(f, "second,exits,reward,present")?;
        for (t, e, r, n) in rows {
            writeln!(f, "{t},{e},{r},{n}")?;
        }
    }
    Ok(())
}

fn parse_kernel(s: &str) -> Result<Kernel, String> {
    Kernel::from_name(s).ok_or_else(|| {
        let names: Vec<&str> = Kernel::ALL.iter().map(|k| k.name()).collect();
        format!("unknown kernel {s:?}: expected one of {}", names.join(", "))
    })
}

fn bench(a: BenchArgs) -> Result<()> {
    let config = a.physics.config()?;
    let scenario = opts::parse_scenario(&a.ratio)?;
    let kernels = if a.kernels.is_empty() {
        Kernel::ALL.into_iter().filter(|k| k.available()).collect()
    } else {
        a.kernels.clone()
    };
    let mut env = Env::new(config)?;
    // Steady state at the cap: warm up, then time 100 s of simulation without rendering cost
    // separated out (rendering is one frame per decision, as in training).
    let mut steady = Vec::new();
    for &kernel in &kernels {
        env.set_kernel(kernel)?;
        env.reset(1, &scenario.seconds(a.warmup + 100))?;
        for _ in 0..a.warmup {
            env.step(Action::Up);
        }
        let c0 = env.counters();
        let t0 = Instant::now();
        let mut present = 0u64;
        for _ in 0..100 {
            present += u64::from(env.step(Action::Up).info.present);
        }
        let dt = t0.elapsed().as_secs_f64();
        let agent_steps = env.counters().agent_steps - c0.agent_steps;
        steady.push((present as f64 / 100.0, agent_steps, dt));
        println!(
            "{} kernel, 100 s at the cap: {:.2} M agent-steps/s",
            kernel.name(),
            agent_steps as f64 / dt / 1e6
        );
    }
    // Whole episodes, the kernels in turn on each seed, so that a noisy machine slows them alike.
    let mut times = vec![Vec::new(); kernels.len()];
    for s in 0..a.episodes {
        let mut outflows = Vec::new();
        for (k, &kernel) in kernels.iter().enumerate() {
            env.set_kernel(kernel)?;
            let t0 = Instant::now();
            let r = pedreg_sim::run_episode(&mut env, u64::from(s), &scenario, |_, _| Action::Up)?;
            let e = t0.elapsed().as_secs_f64();
            times[k].push(e);
            println!(
                "{} kernel, episode seed {s}: {e:.3} s for {} s simulated, accumulated outflow {:.1}, raw exits {}, {:.2} M agent-steps/s",
                kernel.name(),
                scenario.seconds,
                r.accumulated_outflow,
                r.raw_exits,
                env.counters().agent_steps as f64 / e / 1e6
            );
            outflows.push((r.accumulated_outflow.to_bits(), r.raw_exits));
        }
        if outflows.windows(2).any(|w| w[0] != w[1]) {
            anyhow::bail!("the kernels gave different results on seed {s}: {outflows:?}");
        }
    }
    let mean = |t: &[f64]| t.iter().sum::<f64>() / t.len().max(1) as f64;
    let rate = |k: usize| steady[k].1 as f64 / steady[k].2 / 1e6;
    if kernels.len() > 1 {
        println!(
            "kernel  M agent-steps/s (at the cap)  s per {} s episode  speed vs {}",
            scenario.seconds,
            kernels[0].name()
        );
        for (k, kernel) in kernels.iter().enumerate() {
            let speed = if times[k].is_empty() {
                rate(k) / rate(0)
            } else {
                mean(&times[0]) / mean(&times[k])
            };
            let episode = if times[k].is_empty() {
                "-".to_string()
            } else {
                format!("{:.3}", mean(&times[k]))
            };
            println!(
                "{:7} {:>26.2}  {episode:>20}  {speed:>9.2}x",
                kernel.name(),
                rate(k)
            );
        }
    }
    // The headline figures (what ../shared/checks read): the simulator's default kernel.
    let main = kernels
        .iter()
        .position(|&k| k == Kernel::fastest())
        .unwrap_or(0);
    let (present, agent_steps, dt) = steady[main];
    let name = kernels[main].name();
    println!(
        "steady state: mean present {present:.1}, {:.2} M agent-steps/s on one core ({agent_steps} agent-steps in {dt:.3} s, incl. 100 rendered frames, {name} kernel)",
        rate(main)
    );
    if !times[main].is_empty() {
        println!(
            "mean seconds per {} s episode (one core, one rendered frame per decision, {name} kernel): {:.3}",
            scenario.seconds,
            mean(&times[main])
        );
    }
    if a.convergence_seeds > 0 {
        convergence(
            &config,
            &scenario,
            a.convergence_seeds,
            a.convergence_robot.as_deref(),
        )?;
    }
    Ok(())
}

/// Mean accumulated outflow at dt and dt/2 over the same seeds.
fn convergence(
    config: &SimConfig,
    scenario: &Scenario,
    seeds: u32,
    robot: Option<&str>,
) -> Result<()> {
    use rayon::prelude::*;
    let scenario = match robot {
        Some(r) => {
            let (x, y) = parse_robot(r)?;
            scenario.robot(RobotMode::Fixed { x, y })
        }
        None => *scenario,
    };
    let mut fine = *config;
    fine.params.dt = config.params.dt / 2.0;
    fine.validate()?;
    let jobs: Vec<(usize, u64)> = (0..2)
        .flat_map(|k| (0..seeds).map(move |s| (k, u64::from(s))))
        .collect();
    let out: Vec<(usize, f64)> = jobs
        .par_iter()
        .map(|&(k, s)| -> Result<(usize, f64)> {
            let c = if k == 0 { *config } else { fine };
            let mut env = Env::new(c)?;
            let r = pedreg_sim::run_episode(&mut env, 500 + s, &scenario, |_, _| Action::Up)?;
            Ok((k, r.accumulated_outflow))
        })
        .collect::<Result<_>>()?;
    let stats = |k: usize| {
        let v: Vec<f64> = out.iter().filter(|o| o.0 == k).map(|o| o.1).collect();
        let m = v.iter().sum::<f64>() / v.len() as f64;
        let sd = (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() as f64 - 1.0).max(1.0))
            .sqrt();
        (m, sd)
    };
    let (m0, s0) = stats(0);
    let (m1, s1) = stats(1);
    println!(
        "convergence ({} {} s, robot {:?}, {seeds} seeds): dt {} -> mean accumulated outflow {m0:.1} (sd {s0:.1}); dt {} -> {m1:.1} (sd {s1:.1}); change {:+.2}%",
        scenario.ratio_label(),
        scenario.seconds,
        scenario.robot,
        config.params.dt,
        fine.params.dt,
        100.0 * (m1 / m0 - 1.0)
    );
    Ok(())
}

pub(crate) fn write_png(path: &Path, img: &RgbImage) -> Result<()> {
    let f = fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(f), img.width, img.height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header()?;
    w.write_image_data(&img.data)?;
    Ok(())
}
