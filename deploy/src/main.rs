//! `deploy`: the robot side of pedreg.
//!
//! - `deploy run`: weights from the learner (or a file), one decision per image from the
//!   simulator, a PNG directory or a PNG stream; or the learner's planner RPC.
//! - `deploy eval`: the paper's evaluation with baselines; a table (Markdown, CSV) and plots.
//! - `deploy bench`: decision latency (PNG decode + network) per backend.
//! - `deploy frames`: renders simulator frames to PNG files (a stand-in camera feed).

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand, ValueEnum};
use pedreg_deploy::{
    BackendKind, Baseline, Brain, Case, EvalConfig, FeedConfig, HriMapSource, ImageSource,
    NetConfig, Planner, PolicySource, RunConfig, SimSource, decode_png, encode_png, random_weights,
};
use pedreg_sim::{Calibration, Env, Ratio, RobotMode, Scenario, SimConfig};
use std::path::PathBuf;
use std::time::{Duration, Instant};

#[derive(Parser, Debug)]
#[command(
    name = "deploy",
    version,
    about = "The robot side of pedreg: plan, evaluate, benchmark"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
    #[command(flatten)]
    log: pedreg_cli::LogArgs,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Plan online: one image in, one of up/down/left/right out, with Q-values.
    Run(RunArgs),
    /// The paper's evaluation (cases 1-3) for policies and baselines: table and plots.
    Eval(EvalArgs),
    /// Decision latency (image decoding included) of each backend on one core.
    Bench(BenchArgs),
    /// Writes simulator frames as PNG files, the format `run --source png-dir` reads.
    Frames(FramesArgs),
    /// The report over training seeds (scripts/seeds.sh): per case and start, the interquartile
    /// mean of the seeds' % of the oracle's gain with its 95% stratified bootstrap interval, and
    /// each seed's minutes to 90% of the oracle during training.
    SeedsReport(SeedsReportArgs),
    /// Two configurations' seeds side by side: per case and start each one's IQM, the
    /// difference with its 95% bootstrap interval and the probability of improvement, and the
    /// same over every case and start together.
    SeedsCompare(SeedsCompareArgs),
    /// One policy's evaluations on other crowds (deploy eval at other --seed values, the same
    /// policy, baselines, maps and starts) pooled into one results.csv and results.md, as if one
    /// evaluation had played all their runs: what seeds-report and seeds-compare then read.
    PoolResults(PoolResultsArgs),
}

#[derive(Args, Debug)]
struct PoolResultsArgs {
    /// The evaluations: results.csv files or the folders deploy eval wrote them in.
    #[arg(required = true, num_args = 1..)]
    evaluations: Vec<PathBuf>,
    /// Where the pooled results.csv and results.md go.
    #[arg(long)]
    out: PathBuf,
}

fn pool_results(a: PoolResultsArgs) -> Result<()> {
    let mut evaluations = Vec::new();
    for path in &a.evaluations {
        let csv = if path.is_dir() {
            path.join("results.csv")
        } else {
            path.clone()
        };
        evaluations.push((
            csv.display().to_string(),
            pedreg_deploy::read_results_csv(&csv)?,
        ));
    }
    let rows = pedreg_deploy::pool(&evaluations)?;
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    let sources: Vec<String> = evaluations
        .iter()
        .map(|(name, _)| format!("`{name}`"))
        .collect();
    let table = pedreg_deploy::table_markdown(&rows);
    let markdown = format!("Pooled from {}.\n\n{table}", sources.join(", "));
    for (name, text) in [
        ("results.csv", pedreg_deploy::table_csv(&rows)),
        ("results.md", markdown),
    ] {
        let path = a.out.join(name);
        std::fs::write(&path, text).with_context(|| format!("cannot write {}", path.display()))?;
    }
    print!("{table}");
    eprintln!(
        "{} evaluations pooled into {}",
        evaluations.len(),
        a.out.display()
    );
    Ok(())
}

#[derive(Args, Debug)]
struct SeedsCompareArgs {
    /// The baseline's seeds: seed folders (with eval/results.csv) or `deploy eval` results.csv
    /// files (as the reports keep them: seed-N-results.csv).
    #[arg(long, num_args = 1.., required = true)]
    baseline: Vec<PathBuf>,
    /// The candidate's seeds, as --baseline.
    #[arg(long, num_args = 1.., required = true)]
    candidate: Vec<PathBuf>,
    /// Names for the two in the tables and the plot.
    #[arg(long, default_value = "baseline")]
    baseline_name: String,
    #[arg(long, default_value = "candidate")]
    candidate_name: String,
    /// Where comparison.md, comparison.csv and comparison.png go.
    #[arg(long)]
    out: PathBuf,
}

fn seeds_compare(a: SeedsCompareArgs) -> Result<()> {
    use pedreg_deploy::{compare, seeds};
    let read = |paths: &[PathBuf]| -> Result<Vec<seeds::SeedScore>> {
        let mut scores = Vec::new();
        for path in paths {
            seeds::scores_of(path, &mut scores)?;
        }
        Ok(scores)
    };
    let rows = compare::compare(&read(&a.baseline)?, &read(&a.candidate)?);
    anyhow::ensure!(
        !rows.is_empty(),
        "the two configurations share no case and start: were they evaluated on the same cases?"
    );
    let names = (a.baseline_name.as_str(), a.candidate_name.as_str());
    compare::write_comparison(&a.out, &rows, names)?;
    print!("{}", compare::markdown(&rows, names));
    eprintln!("comparison in {}", a.out.display());
    Ok(())
}

#[derive(Args, Debug)]
struct SeedsReportArgs {
    /// Seed folders, each with eval/results.csv (deploy eval with --baselines none,oracle) and
    /// the learner's metrics.jsonl.
    #[arg(required = true)]
    seeds: Vec<PathBuf>,
    /// Where report.md, report.csv, report.png and time-to-90.png go.
    #[arg(long)]
    out: PathBuf,
}

fn seeds_report(a: SeedsReportArgs) -> Result<()> {
    use pedreg_deploy::seeds;
    let (scores, runs) = seeds::read_seeds(&a.seeds)?;
    let rows = seeds::report(&scores);
    seeds::write_report(&a.out, &rows, &runs)?;
    print!("{}", seeds::markdown(&rows));
    eprintln!("report of {} seeds in {}", a.seeds.len(), a.out.display());
    Ok(())
}

#[derive(Args, Debug)]
struct RunArgs {
    /// The learner (`host:port` or URL) to fetch weights from (get, then subscribe).
    #[arg(long, env = "PEDREG_LEARNER")]
    learner: Option<String>,
    /// Robot (read-only) token for the learner.
    #[arg(long, env = "PEDREG_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// PEM CA certificate that signed a TLS learner's certificate (then host:port means https).
    #[arg(long, env = "PEDREG_TLS_CA", requires = "learner")]
    tls_ca: Option<PathBuf>,
    /// A safetensors checkpoint instead of the learner.
    #[arg(long, conflicts_with = "learner")]
    weights: Option<PathBuf>,
    /// `local`: run the network here; `remote`: ask the learner's planner RPC for each decision.
    #[arg(long, value_enum, default_value_t = PlannerKind::Local, env = "PEDREG_PLANNER")]
    planner: PlannerKind,
    /// Network backend for local planning: `pure` (no libtorch) or `tch`.
    #[arg(long, value_enum, default_value_t = BackendKind::Pure, env = "PEDREG_BACKEND")]
    backend: BackendKind,
    /// Image source: `sim`, `png-dir` (with --frames DIR) or `png-stream` (PNG files on stdin).
    #[arg(long, value_enum, default_value_t = SourceKind::Sim)]
    source: SourceKind,
    /// Directory of PNG frames, read in name order.
    #[arg(long)]
    frames: Option<PathBuf>,
    /// Keep watching the frame directory for new files.
    #[arg(long)]
    follow: bool,
    /// Simulator: inflow ratio q1:q2.
    #[arg(long, default_value = "1:3")]
    ratio: Ratio,
    /// Simulator: robot start `x,y` in metres on the 0.2 m grid.
    #[arg(long, default_value = "0.4,2", value_parser = parse_xy)]
    start: (f32, f32),
    /// Simulator: episode seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Simulator: the named calibration (see `sim run --help`).
    #[arg(long, default_value_t = Calibration::default(), env = "PEDREG_CALIBRATION")]
    calibration: Calibration,
    /// Simulator: episode length in seconds.
    #[arg(long, default_value_t = 400)]
    seconds: u32,
    /// Image side in pixels (the network's input size).
    #[arg(long, default_value_t = 200, env = "PEDREG_RESOLUTION")]
    resolution: u32,
    /// Milliseconds between decisions (1000: the paper's one per second; 0: as fast as possible).
    #[arg(long, default_value_t = 1000)]
    period_ms: u64,
    /// Stop after this many decisions (0: when the source ends).
    #[arg(long, default_value_t = 0)]
    steps: u64,
    /// Seconds to wait for the first weights from the learner (0: forever).
    #[arg(long, default_value_t = 0)]
    wait_weights: u64,
    /// Print one JSON object per decision instead of a text line.
    #[arg(long)]
    json: bool,
}

#[derive(Args, Debug)]
struct EvalArgs {
    /// A policy to evaluate: `checkpoint:FILE`, `learner:ADDR` (uses --token) or `untrained[:SEED]`.
    #[arg(long = "policy")]
    policies: Vec<PolicySource>,
    /// Token for `learner:` policies.
    #[arg(long, env = "PEDREG_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// PEM CA certificate of a TLS learner, for `learner:` policies.
    #[arg(long, env = "PEDREG_TLS_CA")]
    tls_ca: Option<PathBuf>,
    /// Baselines: any of `none` (no robot), `random`, `oracle` (needs --hri-map), comma separated.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "none,random,oracle"
    )]
    baselines: Vec<Baseline>,
    /// No baselines at all, only the policies (the learner's evaluation during training, which
    /// plays the unchanging baselines once and keeps them).
    #[arg(long, conflicts_with = "baselines")]
    no_baselines: bool,
    /// A robot fixed at `x,y` (repeatable).
    #[arg(long = "fixed", value_parser = parse_xy)]
    fixed: Vec<(f32, f32)>,
    /// An HRI map from `sim hri-map`, as `RATIO=FILE`, `case3=FILE` (case 3's own map, which
    /// then gives its oracle) or `FILE` (serving every case); repeatable.
    #[arg(long = "hri-map")]
    hri_maps: Vec<HriMapSource>,
    /// Cases to run, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2,3")]
    cases: Vec<Case>,
    /// Runs per (case, policy, start), each with its own seed.
    #[arg(long, default_value_t = 10)]
    runs: u32,
    /// Shorten episodes: cases 1 and 2 last this long, case 3 1.5 times as long.
    #[arg(long)]
    seconds: Option<u32>,
    /// Random boundary start positions besides [0.4, 2] and [3.4, 7.4].
    #[arg(long, default_value_t = 10)]
    boundary_starts: usize,
    /// Seed of the crowds and the boundary starts.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Observation side in pixels (unset: the first checkpoint's or learner's input size, else
    /// the paper's 200).
    #[arg(long, env = "PEDREG_RESOLUTION")]
    resolution: Option<u32>,
    /// The simulator's named calibration (see `sim run --help`); every --hri-map must have been
    /// made with it.
    #[arg(long, default_value_t = Calibration::default(), env = "PEDREG_CALIBRATION")]
    calibration: Calibration,
    /// Worker threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Output directory for results.md, results.csv, episodes.csv and the plots.
    #[arg(long, default_value = "eval-out")]
    out: PathBuf,
    /// No plots, only the tables.
    #[arg(long)]
    no_plots: bool,
    /// Also write every decision of the network policies along their own tracks: decisions.csv
    /// (one line per second of every network episode: cell, Q-values, move, gap),
    /// decision-cells.csv (per case, phase and cell: how often each move was made, the median
    /// gap between the best and second-best Q-value) and a map of the usual move per cell.
    #[arg(long)]
    decisions: bool,
}

#[derive(Args, Debug)]
struct BenchArgs {
    /// Backends to time, comma separated (`pure`, `tch`).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "pure,tch")]
    backends: Vec<BackendKind>,
    /// Image side in pixels.
    #[arg(long, default_value_t = 200)]
    size: u32,
    /// Decisions to time per backend.
    #[arg(long, default_value_t = 2000)]
    iters: usize,
}

#[derive(Args, Debug)]
struct FramesArgs {
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value = "1:3")]
    ratio: Ratio,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 20)]
    count: u32,
    #[arg(long, default_value_t = 200)]
    resolution: u32,
    /// A fixed robot at `x,y` in the frames.
    #[arg(long, value_parser = parse_xy)]
    robot: Option<(f32, f32)>,
}

/// `--planner`: where decisions are made.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum PlannerKind {
    /// The network runs here.
    Local,
    /// The learner's planner RPC, one call per decision.
    Remote,
}

/// `--source`: where images come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum SourceKind {
    Sim,
    PngDir,
    PngStream,
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    cli.log.init();
    pedreg_cli::run("deploy", || match cli.command {
        Command::Run(a) => run(a),
        Command::Eval(a) => eval(a),
        Command::Bench(a) => bench(a),
        Command::Frames(a) => frames(a),
        Command::SeedsReport(a) => seeds_report(a),
        Command::SeedsCompare(a) => seeds_compare(a),
        Command::PoolResults(a) => pool_results(a),
    })
}

fn parse_xy(text: &str) -> Result<(f32, f32), String> {
    let (x, y) = text
        .split_once(',')
        .ok_or_else(|| format!("position {text:?} must be `x,y` in metres, e.g. 0.4,2"))?;
    let parse = |v: &str| {
        v.trim()
            .parse::<f32>()
            .map_err(|_| format!("{v:?} in position {text:?} is not a number"))
    };
    Ok((parse(x)?, parse(y)?))
}

// ------------------------------------------------------------------------------------------
// deploy run

fn run(a: RunArgs) -> Result<()> {
    let tls_ca = a
        .tls_ca
        .as_deref()
        .map(pedreg_proto::client::read_ca_pem)
        .transpose()?;
    let feed = a
        .learner
        .as_ref()
        .map(|addr| FeedConfig::new(addr.clone(), a.token.clone()).with_tls_ca(tls_ca));
    let brain = match (a.planner, &a.weights, feed) {
        (PlannerKind::Remote, _, Some(feed)) => Brain::Remote(feed),
        (PlannerKind::Remote, _, None) => bail!("--planner remote needs --learner ADDR"),
        (PlannerKind::Local, Some(path), _) => Brain::File {
            backend: a.backend,
            path: path.clone(),
        },
        (PlannerKind::Local, None, Some(feed)) => Brain::Learner {
            backend: a.backend,
            feed,
            wait: (a.wait_weights > 0).then(|| Duration::from_secs(a.wait_weights)),
        },
        (PlannerKind::Local, None, None) => {
            bail!("give --learner ADDR or --weights FILE (or --planner remote --learner ADDR)")
        }
    };
    let source = match a.source {
        SourceKind::Sim => ImageSource::Sim(SimSource {
            ratio: a.ratio,
            start: a.start,
            seed: a.seed,
            calibration: a.calibration,
            seconds: a.seconds,
        }),
        SourceKind::PngDir => ImageSource::PngDir {
            dir: a.frames.context("--source png-dir needs --frames DIR")?,
            follow: a.follow,
        },
        SourceKind::PngStream => ImageSource::PngStream,
    };
    let config = RunConfig {
        brain,
        source,
        resolution: a.resolution,
        period: Duration::from_millis(a.period_ms),
        steps: a.steps,
        json: a.json,
    };
    pedreg_deploy::run(
        &config,
        &mut std::io::stdout().lock(),
        &mut std::io::stderr(),
    )?;
    Ok(())
}

// ------------------------------------------------------------------------------------------
// deploy eval

fn eval(a: EvalArgs) -> Result<()> {
    let config = EvalConfig {
        cases: a.cases,
        baselines: if a.no_baselines {
            Vec::new()
        } else {
            a.baselines
        },
        fixed: a.fixed,
        hri_maps: a.hri_maps,
        policies: a.policies,
        token: a.token,
        tls_ca: a
            .tls_ca
            .as_deref()
            .map(pedreg_proto::client::read_ca_pem)
            .transpose()?,
        runs: a.runs,
        seconds: a.seconds,
        boundary_starts: a.boundary_starts,
        seed: a.seed,
        resolution: a.resolution,
        calibration: a.calibration,
        out: a.out,
        plots: !a.no_plots,
        decisions: a.decisions,
    };
    let plan = config.plan(&mut std::io::stderr())?;
    if a.threads > 0 {
        rayon::ThreadPoolBuilder::new()
            .num_threads(a.threads)
            .build_global()?;
    }
    let jobs = plan.jobs().len() as u64;
    let bar = indicatif::ProgressBar::new(jobs);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:40}] {pos}/{len} episodes, eta {eta}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    let started = Instant::now();
    let episodes = plan.run(|| bar.inc(1))?;
    bar.finish();
    eprintln!(
        "{jobs} episodes in {:.1} s",
        started.elapsed().as_secs_f64()
    );
    let md = config.write_results(&plan, &episodes)?;
    print!("{md}");
    eprintln!("wrote {}", config.out.display());
    Ok(())
}

// ------------------------------------------------------------------------------------------
// deploy bench

fn bench(a: BenchArgs) -> Result<()> {
    // Real frames: a no-robot episode and one with a robot, rendered and PNG-encoded.
    let mut env = Env::new(SimConfig {
        resolution: a.size,
        ..Default::default()
    })?;
    let scenario = Scenario::case2()
        .robot(RobotMode::Fixed { x: 3.0, y: 3.0 })
        .seconds(60);
    env.reset(1, &scenario)?;
    let mut pngs = Vec::new();
    for t in 0..60 {
        let step = env.step(pedreg_sim::Action::Up);
        if t % 3 == 2 {
            pngs.push(encode_png(step.observation, a.size)?);
        }
    }
    let blob = random_weights(NetConfig::paper(a.size), 1)?.to_safetensors();
    println!(
        "decision latency at {} px: PNG decode + Q-values + argmax, batch 1, one thread, {} decisions, {} distinct frames (mean PNG {} bytes)",
        a.size,
        a.iters,
        pngs.len(),
        pngs.iter().map(Vec::len).sum::<usize>() / pngs.len()
    );
    #[cfg(feature = "tch")]
    {
        tch::set_num_threads(1);
        tch::set_num_interop_threads(1);
    }
    for kind in a.backends {
        let name = kind.name();
        if !BackendKind::available().contains(&kind) {
            println!("{name}: not in this build (built without the `tch` feature)");
            continue;
        }
        let mut planner = Planner::from_safetensors(kind, &blob, None, 0)?;
        let mut decode = Vec::with_capacity(a.iters);
        let mut total = Vec::with_capacity(a.iters);
        for i in 0..(a.iters + 50) {
            let png = &pngs[i % pngs.len()];
            let t0 = Instant::now();
            let image = decode_png(png, "bench", a.size)?;
            let t1 = Instant::now();
            let d = planner.decide(&image)?;
            let t2 = Instant::now();
            std::hint::black_box(d);
            if i >= 50 {
                decode.push((t1 - t0).as_secs_f64() * 1e3);
                total.push((t2 - t0).as_secs_f64() * 1e3);
            }
        }
        let pct = |v: &mut Vec<f64>, p: f64| {
            v.sort_by(f64::total_cmp);
            v[((v.len() as f64 - 1.0) * p).round() as usize]
        };
        println!(
            "{name}: decision median {:.3} ms, p99 {:.3} ms (PNG decode median {:.3} ms)",
            pct(&mut total, 0.5),
            pct(&mut total, 0.99),
            pct(&mut decode, 0.5)
        );
    }
    Ok(())
}

// ------------------------------------------------------------------------------------------
// deploy frames

fn frames(a: FramesArgs) -> Result<()> {
    let mode = match a.robot {
        Some((x, y)) => RobotMode::Fixed { x, y },
        None => RobotMode::Absent,
    };
    let scenario = Scenario::with_ratio(a.ratio)
        .robot(mode)
        .seconds(a.count.max(1));
    let mut env = Env::new(SimConfig {
        resolution: a.resolution,
        ..Default::default()
    })?;
    env.reset(a.seed, &scenario)?;
    std::fs::create_dir_all(&a.out)?;
    for t in 0..a.count {
        let step = env.step(pedreg_sim::Action::Up);
        std::fs::write(
            a.out.join(format!("frame-{t:05}.png")),
            encode_png(step.observation, a.resolution)?,
        )?;
    }
    eprintln!("wrote {} frames to {}", a.count, a.out.display());
    Ok(())
}
