//! `sim hri-map`: the paper's HRI characteristics (Section V-B). The robot is fixed at each grid
//! position of x ∈ [0, 3.8], y ∈ [0, 7.8]; every position runs the same seeds (common random
//! numbers, so that positions differ by the robot, not by the draw); rows are appended to a CSV as
//! positions finish, so a killed run resumes where it stopped.

use std::collections::BTreeMap;
use std::fs::{self, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use pedreg_sim::{Action, Env, RobotMode, SimConfig, grid_pos, run_episode};
use rayon::prelude::*;

use crate::opts::{PhysicsArgs, parse_scenario, parse_seconds};

/// Flags of `sim hri-map`.
#[derive(clap::Args, Debug)]
pub struct HriArgs {
    /// Inflow ratio A:B.
    #[arg(long, default_value = "1:3")]
    ratio: String,
    /// Runs (seeds) per position.
    #[arg(long, default_value_t = 5, allow_hyphen_values = true)]
    runs: i64,
    /// Episode length, s.
    #[arg(long, default_value = "400", allow_hyphen_values = true)]
    seconds: String,
    /// Output folder (map.csv, meta.txt, heatmap.png).
    #[arg(long, default_value = "hri-out")]
    out: PathBuf,
    /// Use every STRIDE-th grid cell in x and y (1 = all 800 positions).
    #[arg(long, default_value_t = 1)]
    stride: u32,
    /// Seeds are SEED_BASE, SEED_BASE + 1, ...
    #[arg(long, default_value_t = 1000)]
    seed_base: u64,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Only draw the heatmap and print the summary from an existing map.csv.
    #[arg(long)]
    plot_only: bool,
    #[command(flatten)]
    physics: PhysicsArgs,
}

/// One finished position (or the baseline, `pos == None`).
#[derive(Debug, Clone)]
struct Row {
    pos: Option<(i32, i32)>,
    runs: Vec<f64>,
    raw_mean: f64,
}

impl Row {
    fn mean(&self) -> f64 {
        self.runs.iter().sum::<f64>() / self.runs.len() as f64
    }
    fn sd(&self) -> f64 {
        let m = self.mean();
        let n = self.runs.len() as f64;
        (self.runs.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n - 1.0).max(1.0)).sqrt()
    }
}

const HEADER: &str = "x,y,runs,mean,sd,raw_mean,values";

fn format_row(r: &Row) -> String {
    let (x, y) = match r.pos {
        Some((gx, gy)) => (format!("{}", grid_pos(gx)), format!("{}", grid_pos(gy))),
        None => ("none".into(), "none".into()),
    };
    let vals: Vec<String> = r.runs.iter().map(|v| format!("{v:.2}")).collect();
    format!(
        "{x},{y},{},{:.3},{:.3},{:.2},{}",
        r.runs.len(),
        r.mean(),
        r.sd(),
        r.raw_mean,
        vals.join(";")
    )
}

fn parse_row(line: &str) -> Option<Row> {
    let f: Vec<&str> = line.split(',').collect();
    if f.len() != 7 {
        return None;
    }
    let pos = if f[0] == "none" {
        None
    } else {
        let x: f32 = f[0].parse().ok()?;
        let y: f32 = f[1].parse().ok()?;
        Some(pedreg_sim::grid_cell(x, y).ok()?)
    };
    let runs: Vec<f64> = f[6]
        .split(';')
        .map(|v| v.parse().ok())
        .collect::<Option<_>>()?;
    if runs.is_empty() {
        return None;
    }
    Some(Row {
        pos,
        runs,
        raw_mean: f[5].parse().ok()?,
    })
}

/// Reads the rows already written (a torn last line from a kill is ignored).
fn read_rows(path: &Path) -> Result<Vec<Row>> {
    if !path.exists() {
        return Ok(Vec::new());
    }
    let f = fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut rows = Vec::new();
    for line in BufReader::new(f).lines() {
        let line = line?;
        if line.starts_with('x') || line.trim().is_empty() {
            continue;
        }
        if let Some(r) = parse_row(&line) {
            rows.push(r);
        }
    }
    Ok(rows)
}

pub fn hri_map(a: HriArgs) -> Result<()> {
    let config = a.physics.config()?;
    let seconds = parse_seconds(&a.seconds)?;
    if !(1..=1000).contains(&a.runs) {
        bail!("invalid --runs {}: must be in 1..=1000", a.runs);
    }
    if !(1..=20).contains(&a.stride) {
        bail!("invalid --stride {}: must be in 1..=20", a.stride);
    }
    let runs = a.runs as u32;
    let scenario = parse_scenario(&a.ratio)?.seconds(seconds);
    scenario.validate()?;
    fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let csv = a.out.join("map.csv");
    let meta_path = a.out.join("meta.txt");
    let meta = format!(
        "calibration {}{}\nratio {}\nseconds {}\nruns {}\nseed_base {}\nstride {}\nresolution {}\nparams {:?}\n",
        a.physics.calibration,
        if a.physics.set.is_empty() {
            String::new()
        } else {
            format!(" with --set {}", a.physics.set.join(" --set "))
        },
        scenario.ratio_label(),
        seconds,
        runs,
        a.seed_base,
        a.stride,
        config.resolution,
        config.params
    );
    if a.plot_only {
        // Drawing only: the rows are what they are.
    } else if meta_path.exists() {
        let old = fs::read_to_string(&meta_path)?;
        if old != meta {
            bail!(
                "{} was written with other settings; use another --out or delete it.\nthere:\n{old}\nnow:\n{meta}",
                meta_path.display()
            );
        }
    } else {
        fs::write(&meta_path, &meta)?;
    }
    let done = read_rows(&csv)?;
    let mut have: BTreeMap<Option<(i32, i32)>, Row> = BTreeMap::new();
    for r in done {
        have.insert(r.pos, r);
    }
    let mut todo: Vec<Option<(i32, i32)>> = vec![None];
    for gy in 0..40 {
        for gx in 0..20 {
            if gx % a.stride as i32 == 0 && gy % a.stride as i32 == 0 {
                todo.push(Some((gx, gy)));
            }
        }
    }
    let total = todo.len();
    todo.retain(|p| !have.contains_key(p));
    // Coarse first (the baseline, every 4th cell, every 2nd, then the rest), taken in this order
    // by the workers: a map cut off halfway is a complete coarser map, not a band.
    let level = |p: &Option<(i32, i32)>| match p {
        None => 0,
        Some((x, y)) if x % 4 == 0 && y % 4 == 0 => 1,
        Some((x, y)) if x % 2 == 0 && y % 2 == 0 => 2,
        Some(_) => 3,
    };
    todo.sort_by_key(|p| (level(p), *p));
    if !a.plot_only && !todo.is_empty() {
        // The file is rewritten from the complete rows (dropping a torn line), then appended to.
        {
            let mut f = fs::File::create(&csv)?;
            writeln!(f, "{HEADER}")?;
            for r in have.values() {
                writeln!(f, "{}", format_row(r))?;
            }
        }
        let file = Mutex::new(OpenOptions::new().append(true).open(&csv)?);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(a.threads.unwrap_or(0))
            .build()?;
        let bar = ProgressBar::new(total as u64);
        bar.set_style(
            ProgressStyle::with_template(
                "{elapsed_precise} [{bar:40}] {pos}/{len} positions  eta {eta}  {msg}",
            )?
            .progress_chars("=> "),
        );
        bar.set_position((total - todo.len()) as u64);
        let start = Instant::now();
        let results: Vec<Result<Row>> = pool.install(|| {
            todo.iter()
                .par_bridge()
                .map_init(
                    || Env::new(config).expect("validated config"),
                    |env, &pos| {
                        let row = run_position(env, &config, &scenario, pos, runs, a.seed_base)?;
                        {
                            let mut f = file.lock().expect("csv lock");
                            writeln!(f, "{}", format_row(&row))?;
                            f.flush()?;
                        }
                        bar.inc(1);
                        Ok(row)
                    },
                )
                .collect()
        });
        bar.finish();
        for r in results {
            let r = r?;
            have.insert(r.pos, r);
        }
        println!(
            "ran {} positions x {runs} runs in {:.1} s wall ({} threads)",
            todo.len(),
            start.elapsed().as_secs_f64(),
            pool.current_num_threads()
        );
    }
    summarise(&a.out, &scenario.ratio_label(), seconds, runs, &have)
}

fn run_position(
    env: &mut Env,
    _config: &SimConfig,
    scenario: &pedreg_sim::Scenario,
    pos: Option<(i32, i32)>,
    runs: u32,
    seed_base: u64,
) -> Result<Row> {
    let robot = match pos {
        None => RobotMode::Absent,
        Some((gx, gy)) => RobotMode::Fixed {
            x: grid_pos(gx),
            y: grid_pos(gy),
        },
    };
    let s = scenario.robot(robot);
    let mut vals = Vec::with_capacity(runs as usize);
    let mut raw = 0.0;
    for k in 0..runs {
        let r = run_episode(env, seed_base + u64::from(k), &s, |_, _| Action::Up)?;
        vals.push(r.accumulated_outflow);
        raw += r.raw_exits as f64;
    }
    Ok(Row {
        pos,
        runs: vals,
        raw_mean: raw / f64::from(runs),
    })
}

fn summarise(
    out: &Path,
    ratio: &str,
    seconds: u32,
    runs: u32,
    rows: &BTreeMap<Option<(i32, i32)>, Row>,
) -> Result<()> {
    let Some(base) = rows.get(&None) else {
        bail!("no baseline row in {}", out.join("map.csv").display());
    };
    let bm = base.mean();
    println!(
        "ratio {ratio}, {seconds} s, {runs} runs: no-robot baseline accumulated outflow {bm:.1} (sd {:.1}, raw exits {:.1})",
        base.sd(),
        base.raw_mean
    );
    let mut pos: Vec<&Row> = rows.values().filter(|r| r.pos.is_some()).collect();
    pos.sort_by(|a, b| b.mean().total_cmp(&a.mean()));
    println!("positions: {}", pos.len());
    println!("best positions (x, y): mean (sd), gain over no robot");
    for r in pos.iter().take(10) {
        let (gx, gy) = r.pos.expect("position rows");
        println!(
            "  ({:.1}, {:.1}): {:.1} ({:.1}), {:+.2}%",
            grid_pos(gx),
            grid_pos(gy),
            r.mean(),
            r.sd(),
            100.0 * (r.mean() / bm - 1.0)
        );
    }
    if let Some(w) = pos.last() {
        let (gx, gy) = w.pos.expect("position rows");
        println!(
            "worst position ({:.1}, {:.1}): {:.1}, {:+.2}%",
            grid_pos(gx),
            grid_pos(gy),
            w.mean(),
            100.0 * (w.mean() / bm - 1.0)
        );
    }
    let above5 = pos.iter().filter(|r| r.mean() >= 1.05 * bm).count();
    let above0 = pos.iter().filter(|r| r.mean() > bm).count();
    println!("positions beating no robot: {above0}; by at least 5%: {above5}");
    let png = out.join("heatmap.png");
    crate::heatmap::draw(
        &png,
        ratio,
        seconds,
        runs,
        bm,
        rows.values()
            .filter_map(|r| r.pos.map(|p| (p, r.mean())))
            .collect(),
    )?;
    println!("heatmap: {}", png.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_round_trip_and_a_torn_line_is_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("map.csv");
        let a = Row {
            pos: Some((19, 39)),
            runs: vec![100.5, 101.25],
            raw_mean: 102.0,
        };
        let b = Row {
            pos: None,
            runs: vec![99.0],
            raw_mean: 99.5,
        };
        let text = format!(
            "{HEADER}\n{}\n{}\n3.8,7.0,2,10",
            format_row(&a),
            format_row(&b)
        );
        fs::write(&p, text).unwrap();
        let rows = read_rows(&p).unwrap();
        assert_eq!(rows.len(), 2, "the torn last line is ignored");
        assert_eq!(rows[0].pos, Some((19, 39)));
        assert_eq!(rows[0].runs, vec![100.5, 101.25]);
        assert!((rows[0].mean() - 100.875).abs() < 1e-9);
        assert_eq!(rows[1].pos, None);
    }
}
