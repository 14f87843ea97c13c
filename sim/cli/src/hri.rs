//! `sim hri-map`: the paper's HRI characteristics (Section V-B). The robot is fixed at each grid
//! position of x ∈ [0, 3.8], y ∈ [0, 7.8]; every position runs the same seeds (common random
//! numbers, so that positions differ by the robot, not by the draw); rows are appended to a CSV as
//! positions finish, so a killed run resumes where it stopped.

use std::collections::BTreeMap;
use std::fs::{self, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use pedreg_sim::{Action, Env, HriRow, RobotMode, SimConfig, grid_pos, run_episode};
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

/// A grid cell (`None`: the no-robot baseline) and its row of the map.
type Cell = Option<(i32, i32)>;

/// The row of `cell`, its position in metres, mean and sd computed from `values`.
fn row_at(cell: Cell, values: Vec<f64>, raw_mean: f64) -> HriRow {
    HriRow::new(
        cell.map(|(gx, gy)| (grid_pos(gx), grid_pos(gy))),
        values,
        raw_mean,
    )
}

/// Writes rows (no header) to `out`, flushing after each so a kill tears at most one line.
fn write_rows<'a>(out: impl Write, rows: impl IntoIterator<Item = &'a HriRow>) -> Result<()> {
    let mut w = csv::WriterBuilder::new()
        .has_headers(false)
        .from_writer(out);
    for row in rows {
        w.serialize(row)?;
        w.flush()?;
    }
    Ok(())
}

/// Reads the rows already written, by grid cell; a torn last line from a kill, or any row that
/// does not parse or is off the grid, is ignored. Mean and sd are recomputed from the values, as
/// they were when the row was first written.
fn read_rows(path: &Path) -> Result<BTreeMap<Cell, HriRow>> {
    let mut rows = BTreeMap::new();
    if !path.exists() {
        return Ok(rows);
    }
    let f = fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    for row in csv::Reader::from_reader(f).deserialize::<HriRow>() {
        let Ok(row) = row else { continue };
        let cell = match row.position() {
            None => None,
            Some((x, y)) => match pedreg_sim::grid_cell(x, y) {
                Ok(cell) => Some(cell),
                Err(_) => continue,
            },
        };
        if row.values.is_empty() {
            continue;
        }
        rows.insert(cell, row_at(cell, row.values, row.raw_mean));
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
    let mut have = read_rows(&csv)?;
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
            writeln!(f, "{}", HriRow::HEADER.join(","))?;
            write_rows(f, have.values())?;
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
        let results: Vec<Result<(Cell, HriRow)>> = pool.install(|| {
            todo.iter()
                .par_bridge()
                .map_init(
                    || {
                        let mut env = Env::new(config).expect("validated config");
                        // A map reads the outflow only.
                        env.set_observing(false);
                        env
                    },
                    |env, &pos| {
                        let row = run_position(env, &config, &scenario, pos, runs, a.seed_base)?;
                        write_rows(&*file.lock().expect("csv lock"), [&row])?;
                        bar.inc(1);
                        Ok((pos, row))
                    },
                )
                .collect()
        });
        bar.finish();
        for r in results {
            let (cell, row) = r?;
            have.insert(cell, row);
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
    pos: Cell,
    runs: u32,
    seed_base: u64,
) -> Result<HriRow> {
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
    Ok(row_at(pos, vals, raw / f64::from(runs)))
}

fn summarise(
    out: &Path,
    ratio: &str,
    seconds: u32,
    runs: u32,
    rows: &BTreeMap<Cell, HriRow>,
) -> Result<()> {
    let Some(base) = rows.get(&None) else {
        bail!("no baseline row in {}", out.join("map.csv").display());
    };
    let bm = base.mean;
    println!(
        "ratio {ratio}, {seconds} s, {runs} runs: no-robot baseline accumulated outflow {bm:.1} (sd {:.1}, raw exits {:.1})",
        base.sd, base.raw_mean
    );
    let mut pos: Vec<(&(i32, i32), &HriRow)> = rows
        .iter()
        .filter_map(|(cell, r)| cell.as_ref().map(|c| (c, r)))
        .collect();
    pos.sort_by(|(_, a), (_, b)| b.mean.total_cmp(&a.mean));
    println!("positions: {}", pos.len());
    println!("best positions (x, y): mean (sd), gain over no robot");
    for &(&(gx, gy), r) in pos.iter().take(10) {
        println!(
            "  ({:.1}, {:.1}): {:.1} ({:.1}), {:+.2}%",
            grid_pos(gx),
            grid_pos(gy),
            r.mean,
            r.sd,
            100.0 * (r.mean / bm - 1.0)
        );
    }
    if let Some(&(&(gx, gy), w)) = pos.last() {
        println!(
            "worst position ({:.1}, {:.1}): {:.1}, {:+.2}%",
            grid_pos(gx),
            grid_pos(gy),
            w.mean,
            100.0 * (w.mean / bm - 1.0)
        );
    }
    let above5 = pos.iter().filter(|(_, r)| r.mean >= 1.05 * bm).count();
    let above0 = pos.iter().filter(|(_, r)| r.mean > bm).count();
    println!("positions beating no robot: {above0}; by at least 5%: {above5}");
    let png = out.join("heatmap.png");
    crate::heatmap::draw(
        &png,
        ratio,
        seconds,
        runs,
        bm,
        rows.iter()
            .filter_map(|(cell, r)| cell.map(|p| (p, r.mean)))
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
        let a = row_at(Some((19, 39)), vec![100.5, 101.25], 102.0);
        let b = row_at(None, vec![99.0], 99.5);
        let mut text = format!("{}\n", HriRow::HEADER.join(",")).into_bytes();
        write_rows(&mut text, [&a, &b]).unwrap();
        text.extend_from_slice(b"3.8,7.0,2,10");
        fs::write(&p, &text).unwrap();
        let rows = read_rows(&p).unwrap();
        assert_eq!(rows.len(), 2, "the torn last line is ignored");
        let a = &rows[&Some((19, 39))];
        assert_eq!(a.values, vec![100.5, 101.25]);
        assert!((a.mean - 100.875).abs() < 1e-9);
        assert!(rows.contains_key(&None));
    }

    /// Every line of a committed map (docs/hri/geodesic-v3/1-3: the baseline and 800 positions),
    /// read as a row and written again, is the same line byte for byte, and the header is the
    /// same. (A resumed run recomputes mean and sd from the rounded values, as it always has.)
    #[test]
    fn a_committed_map_is_written_back_byte_identically() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../docs/hri/geodesic-v3/1-3/map.csv"
        );
        let text = fs::read_to_string(path).unwrap();
        let rows: Vec<HriRow> = csv::Reader::from_reader(text.as_bytes())
            .deserialize()
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(rows.len(), 801);
        let mut out = format!("{}\n", HriRow::HEADER.join(",")).into_bytes();
        write_rows(&mut out, &rows).unwrap();
        assert!(String::from_utf8(out).unwrap() == text);
        // The serde field names are the header too.
        let mut with_header = csv::Writer::from_writer(Vec::new());
        for row in &rows {
            with_header.serialize(row).unwrap();
        }
        assert!(with_header.into_inner().unwrap() == text.as_bytes());
        assert_eq!(read_rows(Path::new(path)).unwrap().len(), 801);
    }
}
