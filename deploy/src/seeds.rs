//! The report over training seeds: for every case and start, the network's gain of each seed as a
//! percentage of the oracle's gain measured in the same evaluation (same crowds), summarised by its
//! interquartile mean with a 95% stratified bootstrap interval (`crate::stats`).
//!
//! Where the oracle itself gains less than [`REGULATING_GAIN`] there is nothing to reach, and the
//! row reports the raw gain over no robot instead (the bar there is "cost at most 1%").

use crate::DeployError;
use crate::stats::{Estimate, stratified_iqm};
use plotters::prelude::*;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// The oracle gain (%) from which a case counts as regulating.
pub const REGULATING_GAIN: f64 = 3.0;

/// Bootstrap replicates per interval.
const REPLICATES: usize = 5000;

/// One seed's evaluation of one case and start.
#[derive(Debug, Clone, PartialEq)]
pub struct SeedScore {
    /// The seed's name (its folder).
    pub seed: String,
    pub case: u32,
    /// As `deploy eval` names it: `[0.4, 2]`, `10 boundary starts`, ...
    pub start: String,
    /// The network's gain over no robot, %.
    pub gain: f64,
    /// The oracle's gain over no robot in the same evaluation, %.
    pub oracle_gain: f64,
}

/// What a report row measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Measure {
    /// The network's gain as % of the oracle's.
    PercentOfOracle,
    /// The network's gain over no robot, % (no position regulates).
    Gain,
}

impl Measure {
    /// Its name in the CSV files.
    pub fn csv_name(self) -> &'static str {
        match self {
            Measure::PercentOfOracle => "percent_of_oracle",
            Measure::Gain => "gain_percent",
        }
    }
}

/// Writes `text` to `dir/name`, an error naming the file if it cannot.
pub(crate) fn write_text(dir: &Path, name: &str, text: &str) -> Result<(), DeployError> {
    let path = dir.join(name);
    std::fs::write(&path, text).map_err(|e| DeployError::io(&path, e))
}

/// One row of the report.
#[derive(Debug, Clone, PartialEq)]
pub struct ReportRow {
    pub case: u32,
    pub start: String,
    pub measure: Measure,
    pub estimate: Estimate,
    /// Every seed's score, in seed order.
    pub per_seed: Vec<(String, f64)>,
    /// The IQM of the oracle's gain over the seeds' evaluations, %.
    pub oracle_gain: f64,
}

/// The rows, one per (case, start) in the order first seen.
pub fn report(scores: &[SeedScore]) -> Vec<ReportRow> {
    let mut keys: Vec<(u32, String)> = Vec::new();
    for s in scores {
        let key = (s.case, s.start.clone());
        if !keys.contains(&key) {
            keys.push(key);
        }
    }
    keys.into_iter()
        .filter_map(|(case, start)| {
            let mut of: Vec<&SeedScore> = scores
                .iter()
                .filter(|s| s.case == case && s.start == start)
                .collect();
            of.sort_by(|a, b| a.seed.cmp(&b.seed));
            let oracle: Vec<f64> = of.iter().map(|s| s.oracle_gain).collect();
            let oracle_gain = crate::stats::iqm(&oracle)?;
            let measure = if oracle_gain >= REGULATING_GAIN {
                Measure::PercentOfOracle
            } else {
                Measure::Gain
            };
            let per_seed: Vec<(String, f64)> = of
                .iter()
                .map(|s| {
                    let v = match measure {
                        Measure::PercentOfOracle => 100.0 * s.gain / s.oracle_gain,
                        Measure::Gain => s.gain,
                    };
                    (s.seed.clone(), v)
                })
                .collect();
            let values = vec![per_seed.iter().map(|(_, v)| *v).collect()];
            let estimate = stratified_iqm(&values, REPLICATES, u64::from(case))?;
            Some(ReportRow {
                case,
                start,
                measure,
                estimate,
                per_seed,
                oracle_gain,
            })
        })
        .collect()
}

/// The report as a Markdown table.
pub fn markdown(rows: &[ReportRow]) -> String {
    let mut out = String::from(
        "| case | start | measure | IQM over seeds | 95% interval | seeds | per seed | oracle gain |\n\
         | --- | --- | --- | ---: | --- | ---: | --- | ---: |\n",
    );
    for r in rows {
        let (measure, unit) = match r.measure {
            Measure::PercentOfOracle => ("% of the oracle's gain", "%"),
            Measure::Gain => ("gain over no robot (no position regulates)", "%"),
        };
        let per_seed: Vec<String> = r.per_seed.iter().map(|(_, v)| format!("{v:.1}")).collect();
        let _ = writeln!(
            out,
            "| {} | {} | {measure} | {:.1}{unit} | [{:.1}, {:.1}] | {} | {} | {:+.2}% |",
            r.case,
            r.start,
            r.estimate.iqm,
            r.estimate.low,
            r.estimate.high,
            r.per_seed.len(),
            per_seed.join(", "),
            r.oracle_gain
        );
    }
    out
}

/// The share of the oracle's gain that counts as reached.
pub const REACHED: f64 = 90.0;

/// Other work on the cores during the machine probe, in % of them, above which the probe is
/// flagged: the probe's own thread is not counted, and an idle host reads 0–3%.
pub const PROBE_DISTURBED: f64 = 10.0;

/// One seed's in-training evaluations: (minutes, case, % of the oracle, mean over the starts).
pub type Curve = Vec<(f64, u32, f64)>;

/// What one seed's training did: the figures that tell a configuration's effect from the
/// machine's, since a study's seeds train for equal wall time on a host whose speed varies.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Training {
    /// Updates and episodes at the last update record of `metrics.jsonl`.
    pub updates: Option<u64>,
    pub episodes: Option<u64>,
    /// Wall seconds trained (`seconds-trained`, written by `scripts/seeds.sh`).
    pub seconds: Option<f64>,
    /// The machine's speed just before the seed trained, in updates/s of `learner bench --sizes
    /// 84 --threads 1` (`machine.txt`, written by `scripts/seeds.sh`).
    pub probe: Option<f64>,
    /// The share of the cores, in %, that other work kept busy during the probe
    /// (`machine-other.txt`): above [`PROBE_DISTURBED`] the probe read the host slower than it is.
    pub probe_other: Option<f64>,
    /// The minute of the first in-training evaluation that played θ's running mean rather than
    /// θ (`"policy": "average"`, from `train.average_from` updates on); `None` when none did, or
    /// the records predate the field.
    pub average_from: Option<f64>,
}

/// One seed's training: its name (its folder), its in-training evaluations and what it did.
#[derive(Debug, Clone, PartialEq)]
pub struct SeedRun {
    pub name: String,
    pub curve: Curve,
    pub training: Training,
}

/// Every seed's final scores, and each seed's training.
pub type Seeds = (Vec<SeedScore>, Vec<SeedRun>);

/// Reads every seed folder: `eval/results.csv` (its final evaluation), `metrics.jsonl` (its
/// evaluations and updates during training), `seconds-trained` and `machine.txt` if present.
pub fn read_seeds(dirs: &[PathBuf]) -> Result<Seeds, DeployError> {
    let mut scores = Vec::new();
    let mut runs = Vec::new();
    for dir in dirs {
        let name = scores_of(dir, &mut scores)?;
        runs.push(read_run(dir, name));
    }
    Ok((scores, runs))
}

/// Adds the scores of one seed to `scores`, and returns the seed's name: `path` is a seed
/// folder (its `eval/results.csv`, named after the folder) or a `deploy eval` results.csv
/// itself (named after the file, as the reports keep them: `seed-0-results.csv`).
pub fn scores_of(path: &Path, scores: &mut Vec<SeedScore>) -> Result<String, DeployError> {
    let (csv, name) = if path.is_file() {
        (path.to_owned(), path.file_stem())
    } else {
        (path.join("eval").join("results.csv"), path.file_name())
    };
    let seed = name.map_or_else(
        || path.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    );
    for share in crate::oracle_shares(&csv)? {
        scores.push(SeedScore {
            seed: seed.clone(),
            case: share.case,
            start: share.start,
            gain: share.gain,
            oracle_gain: share.oracle_gain,
        });
    }
    Ok(seed)
}

/// One in-training evaluation event of a learner's metrics.jsonl as (minutes, case, % of the
/// oracle); `None` for any other line.
pub fn evaluation_point(v: &serde_json::Value) -> Option<(f64, u32, f64)> {
    if v["event"] != "evaluation" {
        return None;
    }
    Some((
        v["minutes"].as_f64()?,
        u32::try_from(v["case"].as_u64()?).ok()?,
        v["percent_of_oracle"].as_f64()?,
    ))
}

/// Evaluation points averaged over the starts of each (minutes, case), in order of appearance.
pub fn mean_over_starts(points: &[(f64, u32, f64)]) -> Curve {
    let mut sums: Vec<(f64, u32, f64, usize)> = Vec::new();
    for &(minutes, case, pct) in points {
        match sums.iter_mut().find(|p| p.0 == minutes && p.1 == case) {
            Some(p) => {
                p.2 += pct;
                p.3 += 1;
            }
            None => sums.push((minutes, case, pct, 1)),
        }
    }
    sums.into_iter()
        .map(|(m, c, sum, n)| (m, c, sum / n as f64))
        .collect()
}

/// A seed folder's training: the evaluations in its metrics.jsonl averaged over the starts of
/// each case (none when the file is missing or evaluation was off), and its last update record.
fn read_run(dir: &Path, name: String) -> SeedRun {
    let text = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap_or_default();
    let mut points = Vec::new();
    let mut training = Training::default();
    for v in text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
    {
        if let Some(point) = evaluation_point(&v) {
            if v["policy"] == "average" && training.average_from.is_none() {
                training.average_from = Some(point.0);
            }
            points.push(point);
        } else if v["event"] == "update" {
            training.updates = v["updates"].as_u64();
            training.episodes = v["episodes"].as_u64();
        }
    }
    let number = |file: &str| -> Option<f64> {
        std::fs::read_to_string(dir.join(file))
            .ok()?
            .trim()
            .parse()
            .ok()
    };
    training.seconds = number("seconds-trained");
    training.probe = number("machine.txt");
    training.probe_other = number("machine-other.txt");
    SeedRun {
        name,
        curve: mean_over_starts(&points),
        training,
    }
}

/// The first minute at which a seed's curve reaches [`REACHED`] for a case.
pub fn time_to_reach(curve: &Curve, case: u32) -> Option<f64> {
    curve
        .iter()
        .filter(|p| p.1 == case && p.2 >= REACHED)
        .map(|p| p.0)
        .reduce(f64::min)
}

/// Writes report.md, report.csv, report.png (IQM and interval per row) and
/// time-to-90.png (each seed's evaluations during training) into `out`.
pub fn write_report(out: &Path, rows: &[ReportRow], runs: &[SeedRun]) -> Result<(), DeployError> {
    std::fs::create_dir_all(out).map_err(|e| DeployError::io(out, e))?;
    let mut md = format!(
        "# Report over {} seeds\n\nInterquartile mean over seeds with its 95% stratified bootstrap interval (Agarwal et al. 2021).\n\n",
        runs.len()
    );
    md.push_str(&markdown(rows));
    let mut cases: Vec<u32> = rows.iter().map(|r| r.case).collect();
    cases.sort_unstable();
    cases.dedup();
    md.push_str("\n## Minutes to 90% of the oracle during training (mean of the paper's two starts)\n\n| seed |");
    for c in &cases {
        let _ = write!(md, " case {c} |");
    }
    md.push_str("\n| --- |");
    md.push_str(&" ---: |".repeat(cases.len()));
    md.push('\n');
    for run in runs {
        let _ = write!(md, "| {} |", run.name);
        for &c in &cases {
            match time_to_reach(&run.curve, c) {
                Some(m) => {
                    let _ = write!(md, " {m:.1} |");
                }
                None => md.push_str(" not reached |"),
            }
        }
        md.push('\n');
    }
    md.push_str(
        "\n`time-to-90.png`: each seed's evaluations during training; a dashed line where its \
         evaluations start playing the average, in the seed's colour, black where several seeds \
         start at the same minute.\n",
    );
    md.push_str(&training_table(runs));
    let write = |name: &str, text: &str| write_text(out, name, text);
    write("report.md", &md)?;
    let mut csv = String::from("case,start,measure,iqm,low,high,seeds,oracle_gain_percent\n");
    for r in rows {
        let _ = writeln!(
            csv,
            "{},\"{}\",{},{:.3},{:.3},{:.3},{},{:.3}",
            r.case,
            r.start.replace('"', "\"\""),
            r.measure.csv_name(),
            r.estimate.iqm,
            r.estimate.low,
            r.estimate.high,
            r.per_seed.len(),
            r.oracle_gain
        );
    }
    write("report.csv", &csv)?;
    plot_rows(&out.join("report.png"), rows)?;
    plot_curves(&out.join("time-to-90.png"), runs, &cases)
}

/// What each seed's training did, beside the machine's speed before it (a dash where a figure
/// was not recorded: studies before the probe have no `machine.txt`, those before 2026-12-23 no
/// `machine-other.txt`).
fn training_table(runs: &[SeedRun]) -> String {
    let mut md = String::from(
        "\n## Training (the host's speed varies: compare seeds and studies at their updates too)\n\n\
         | seed | minutes | updates | updates/s | episodes | machine probe, updates/s (one thread, 84 px) | other work during the probe, % of the cores | evaluations play the average from minute |\n\
         | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n",
    );
    let disturbed = |t: &Training| t.probe_other.is_some_and(|o| o > PROBE_DISTURBED);
    let or_dash = |v: Option<String>| v.unwrap_or_else(|| "–".into());
    for run in runs {
        let t = &run.training;
        let rate = t
            .updates
            .zip(t.seconds)
            .filter(|&(_, s)| s > 0.0)
            .map(|(u, s)| format!("{:.1}", u as f64 / s));
        let flag = if disturbed(t) { " (disturbed)" } else { "" };
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {}{flag} | {} | {} |",
            run.name,
            or_dash(t.seconds.map(|s| format!("{:.1}", s / 60.0))),
            or_dash(t.updates.map(|u| u.to_string())),
            or_dash(rate),
            or_dash(t.episodes.map(|e| e.to_string())),
            or_dash(t.probe.map(|p| format!("{p:.1}"))),
            or_dash(t.probe_other.map(|o| format!("{o:.0}"))),
            or_dash(t.average_from.map(|m| format!("{m:.1}"))),
        );
    }
    if runs.iter().any(|r| disturbed(&r.training)) {
        let _ = writeln!(
            md,
            "\nA probe marked disturbed ran while other work kept more than {PROBE_DISTURBED:.0}% of the \
             cores busy: it reads the host slower than it is, so do not compare that seed's \
             updates with it."
        );
    }
    md
}

pub(crate) fn plot_error(path: &Path) -> impl Fn(String) -> DeployError + '_ {
    move |message| DeployError::Plot {
        path: path.to_owned(),
        message,
    }
}

/// A report row's name under a plot's axis, short so that ten fit: `2: [0.4, 2]`,
/// `2: 10 boundary`.
pub(crate) fn column_label(case: u32, start: &str) -> String {
    format!(
        "{case}: {}",
        start.replace(crate::report::BOUNDARY_STARTS, " boundary")
    )
}

/// A chart with one column per row of a report (`labels` under the axis), its y range covering
/// `values` and 0–100%, the mesh drawn.
pub(crate) fn row_chart<'a, 'b>(
    root: &'a DrawingArea<BitMapBackend<'b>, plotters::coord::Shift>,
    caption: &str,
    labels: &[String],
    values: impl Iterator<Item = f64>,
    y_desc: &str,
) -> Result<
    ChartContext<
        'a,
        BitMapBackend<'b>,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
    String,
> {
    let (lo, hi) = values.fold((0.0f64, 100.0f64), |(a, b), v| (a.min(v), b.max(v)));
    let columns = labels.len() as f64;
    let mut chart = ChartBuilder::on(root)
        .caption(caption, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(60)
        .y_label_area_size(60)
        .build_cartesian_2d(-0.5f64..columns - 0.5, (lo - 5.0)..(hi + 5.0))
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_labels(labels.len().max(1))
        .x_label_formatter(&|x| labels.get(x.round() as usize).cloned().unwrap_or_default())
        .x_desc("case: start")
        .y_desc(y_desc)
        .draw()
        .map_err(|e| e.to_string())?;
    Ok(chart)
}

/// The IQM of each row as a point with its interval, every seed as a small dot.
fn plot_rows(path: &Path, rows: &[ReportRow]) -> Result<(), DeployError> {
    let err = plot_error(path);
    let root = BitMapBackend::new(path, (900, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let values = rows.iter().flat_map(|r| {
        [r.estimate.low, r.estimate.high]
            .into_iter()
            .chain(r.per_seed.iter().map(|p| p.1))
    });
    let labels: Vec<String> = rows
        .iter()
        .map(|r| column_label(r.case, &r.start))
        .collect();
    let mut chart = row_chart(
        &root,
        "Each case and start: IQM over seeds, 95% interval, seeds",
        &labels,
        values,
        "% of the oracle's gain (or gain %, where none regulates)",
    )
    .map_err(&err)?;
    for (i, r) in rows.iter().enumerate() {
        let x = i as f64;
        chart
            .draw_series([PathElement::new(
                [(x, r.estimate.low), (x, r.estimate.high)],
                BLACK.stroke_width(2),
            )])
            .map_err(|e| err(e.to_string()))?;
        chart
            .draw_series([Circle::new((x, r.estimate.iqm), 6, BLUE.filled())])
            .map_err(|e| err(e.to_string()))?;
        chart
            .draw_series(
                r.per_seed
                    .iter()
                    .map(|(_, v)| Circle::new((x + 0.15, *v), 3, RED.filled())),
            )
            .map_err(|e| err(e.to_string()))?;
    }
    chart
        .draw_series([PathElement::new(
            [(-0.5, REACHED), (rows.len() as f64 - 0.5, REACHED)],
            GREEN.stroke_width(1),
        )])
        .map_err(|e| err(e.to_string()))?;
    root.present().map_err(|e| err(e.to_string()))
}

/// The minutes at which seeds' evaluations start playing the average, each once, with the one
/// seed (its index) whose minute it is, or `None` where several seeds share it (to the tenth
/// of a minute the report prints): their lines would coincide and show only the last colour.
fn average_lines(runs: &[SeedRun]) -> Vec<(f64, Option<usize>)> {
    let mut lines: Vec<(f64, Option<usize>)> = Vec::new();
    let tenths = |m: f64| (m * 10.0).round();
    for (i, run) in runs.iter().enumerate() {
        let Some(m) = run.training.average_from else {
            continue;
        };
        match lines.iter_mut().find(|(at, _)| tenths(*at) == tenths(m)) {
            Some(line) => line.1 = None,
            None => lines.push((m, Some(i))),
        }
    }
    lines
}

/// Each seed's % of the oracle (mean of the starts) against wall-clock minutes, one panel per
/// case, the seeds named in each panel's legend; a dashed line where the evaluations start
/// playing the average, in the seed's colour, or black where several seeds start at the same
/// minute.
fn plot_curves(path: &Path, runs: &[SeedRun], cases: &[u32]) -> Result<(), DeployError> {
    let err = plot_error(path);
    let root = BitMapBackend::new(path, (400 * cases.len().max(1) as u32, 400)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let panels = root.split_evenly((1, cases.len().max(1)));
    let end = runs
        .iter()
        .flat_map(|r| r.curve.iter().map(|p| p.0))
        .fold(1.0f64, f64::max);
    for (panel, &case) in panels.iter().zip(cases) {
        let mut chart = ChartBuilder::on(panel)
            .caption(
                format!("case {case} (dashed: the average from here)"),
                ("sans-serif", 16),
            )
            .margin(10)
            .x_label_area_size(36)
            .y_label_area_size(44)
            .build_cartesian_2d(0.0..end, -50.0f64..120.0)
            .map_err(|e| err(e.to_string()))?;
        chart
            .configure_mesh()
            .x_desc("minutes")
            .y_desc("% of the oracle")
            .draw()
            .map_err(|e| err(e.to_string()))?;
        for (i, run) in runs.iter().enumerate() {
            let color = Palette99::pick(i).to_rgba();
            let points: Vec<(f64, f64)> = run
                .curve
                .iter()
                .filter(|p| p.1 == case)
                .map(|p| (p.0, p.2))
                .collect();
            chart
                .draw_series(LineSeries::new(points, color.stroke_width(2)))
                .map_err(|e| err(e.to_string()))?
                .label(&run.name)
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 18, y)], color.stroke_width(2))
                });
        }
        for (m, shared) in average_lines(runs) {
            let color = match shared {
                Some(i) => Palette99::pick(i).to_rgba(),
                None => BLACK.to_rgba(),
            };
            chart
                .draw_series(DashedLineSeries::new(
                    [(m, -50.0), (m, 120.0)],
                    4,
                    4,
                    color.stroke_width(1),
                ))
                .map_err(|e| err(e.to_string()))?;
        }
        chart
            .draw_series([PathElement::new(
                [(0.0, REACHED), (end, REACHED)],
                GREEN.stroke_width(1),
            )])
            .map_err(|e| err(e.to_string()))?;
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| err(e.to_string()))?;
    }
    root.present().map_err(|e| err(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn score(seed: &str, case: u32, start: &str, gain: f64, oracle_gain: f64) -> SeedScore {
        SeedScore {
            seed: seed.into(),
            case,
            start: start.into(),
            gain,
            oracle_gain,
        }
    }

    #[test]
    fn rows_are_percent_of_oracle_where_a_position_regulates_and_raw_gain_elsewhere() {
        let scores = [
            score("seed-0", 2, "[0.4, 2]", 9.0, 10.0),
            score("seed-1", 2, "[0.4, 2]", 10.0, 10.0),
            score("seed-2", 2, "[0.4, 2]", 8.0, 10.0),
            score("seed-0", 1, "[0.4, 2]", -0.5, 1.0),
            score("seed-1", 1, "[0.4, 2]", -1.5, 1.0),
        ];
        let rows = report(&scores);
        assert_eq!(rows.len(), 2);
        let case2 = &rows[0];
        assert_eq!((case2.case, case2.measure), (2, Measure::PercentOfOracle));
        assert_eq!(
            case2.per_seed.iter().map(|(_, v)| *v).collect::<Vec<_>>(),
            [90.0, 100.0, 80.0]
        );
        assert!(case2.estimate.low >= 80.0 && case2.estimate.high <= 100.0);
        assert!((case2.estimate.iqm - 90.0).abs() < 1e-9);
        let case1 = &rows[1];
        assert_eq!(case1.measure, Measure::Gain);
        assert!((case1.estimate.iqm + 1.0).abs() < 1e-9);
        let table = markdown(&rows);
        assert!(
            table.contains("| 2 | [0.4, 2] | % of the oracle's gain | 90.0% |"),
            "{table}"
        );
        assert!(table.contains("no position regulates"), "{table}");
    }

    #[test]
    fn seeds_averaging_at_one_minute_share_one_black_line() {
        let run = |m: Option<f64>| SeedRun {
            name: String::new(),
            curve: Vec::new(),
            training: Training {
                average_from: m,
                ..Training::default()
            },
        };
        // Minutes as the records give them: a few seconds apart, the same to the tenth.
        let runs = [
            run(Some(20.0)),
            run(Some(25.0)),
            run(None),
            run(Some(20.02)),
        ];
        assert_eq!(average_lines(&runs), [(20.0, None), (25.0, Some(1))]);
        assert!(average_lines(&[run(None)]).is_empty());
    }

    #[test]
    fn the_time_to_reach_is_the_first_evaluation_at_90_percent() {
        let curve: Curve = vec![
            (5.0, 2, 40.0),
            (10.0, 2, 91.0),
            (15.0, 2, 85.0),
            (10.0, 1, 50.0),
        ];
        assert_eq!(time_to_reach(&curve, 2), Some(10.0));
        assert_eq!(time_to_reach(&curve, 1), None);
    }

    #[test]
    fn a_report_is_written_from_seed_folders() {
        let dir = tempfile::tempdir().unwrap();
        let mut dirs = Vec::new();
        for (i, gain) in [8.0, 9.0, 10.0].iter().enumerate() {
            let seed = dir.path().join(format!("seed-{i}"));
            std::fs::create_dir_all(seed.join("eval")).unwrap();
            std::fs::write(
                seed.join("eval/results.csv"),
                format!(
                    "case,policy,start,episodes,mean_accumulated_outflow,std_accumulated_outflow,mean_raw_exits,gain_percent\n\
                     2,no robot,—,10,5734.0,50.0,5760.0,0.000\n\
                     2,\"oracle: fixed [2.4, 3.2]\",—,10,6300.0,40.0,6320.0,10.000\n\
                     2,network main,\"[0.4, 2]\",10,{mean},40.0,6220.0,{gain}\n",
                    mean = 5734.0 * (1.0 + gain / 100.0)
                ),
            )
            .unwrap();
            std::fs::write(
                seed.join("metrics.jsonl"),
                format!(
                    "{{\"event\":\"update\",\"updates\":100,\"episodes\":2}}\n\
                     {{\"event\":\"evaluation\",\"minutes\":5.0,\"case\":2,\"start\":\"[0.4, 2]\",\"percent_of_oracle\":95.0,\"policy\":\"theta\"}}\n\
                     {{\"event\":\"evaluation\",\"minutes\":10.0,\"case\":2,\"start\":\"[0.4, 2]\",\"percent_of_oracle\":93.0{}}}\n\
                     {{\"event\":\"update\",\"updates\":{},\"episodes\":{}}}\n",
                    // Seed 1 never averaged; seed 2's records predate the field.
                    [",\"policy\":\"average\"", ",\"policy\":\"theta\"", ""][i],
                    600 * (i + 1),
                    10 + i
                ),
            )
            .unwrap();
            std::fs::write(seed.join("seconds-trained"), "60\n").unwrap();
            if i == 0 {
                std::fs::write(seed.join("machine.txt"), "36.74\n").unwrap();
                std::fs::write(seed.join("machine-other.txt"), "48\n").unwrap();
            }
            dirs.push(seed);
        }
        let (scores, runs) = read_seeds(&dirs).unwrap();
        assert_eq!(
            runs[1].training,
            Training {
                updates: Some(1200),
                episodes: Some(11),
                seconds: Some(60.0),
                probe: None,
                probe_other: None,
                average_from: None,
            }
        );
        assert_eq!(runs[0].training.average_from, Some(10.0));
        assert_eq!(runs[2].training.average_from, None);
        let rows = report(&scores);
        assert_eq!(rows.len(), 1);
        assert!((rows[0].estimate.iqm - 90.0).abs() < 1e-9);
        let out = dir.path().join("report");
        write_report(&out, &rows, &runs).unwrap();
        let md = std::fs::read_to_string(out.join("report.md")).unwrap();
        assert!(md.contains("| seed-0 | 5.0 |"), "{md}");
        // The last update record counts, and the rate is per second trained.
        assert!(
            md.contains("| seed-0 | 1.0 | 600 | 10.0 | 10 | 36.7 (disturbed) | 48 | 10.0 |"),
            "{md}"
        );
        assert!(
            md.contains("| seed-1 | 1.0 | 1200 | 20.0 | 11 | – | – | – |"),
            "{md}"
        );
        assert!(md.contains("more than 10% of the cores busy"), "{md}");
        for f in ["report.csv", "report.png", "time-to-90.png"] {
            assert!(out.join(f).is_file(), "{f}");
        }
        // A seed folder without an evaluation says what is missing.
        let empty = dir.path().join("seed-9");
        std::fs::create_dir_all(&empty).unwrap();
        assert!(
            read_seeds(&[empty])
                .unwrap_err()
                .to_string()
                .contains("results.csv")
        );
    }
}
