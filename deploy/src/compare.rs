//! Two configurations' seeds side by side, as Agarwal et al. (2021) compare methods: for every
//! case and start each one's interquartile mean over its seeds, the difference (candidate −
//! baseline) with its 95% bootstrap interval and the probability of improvement; then the same
//! over every case and start where a position regulates, the cells as strata.

use crate::DeployError;
use crate::seeds::{
    Measure, ReportRow, SeedScore, column_label, plot_error, report, row_chart, write_text,
};
use crate::stats::{Estimate, iqm_difference, probability_of_improvement, stratified_iqm};
use plotters::prelude::*;
use std::fmt::Write as _;
use std::path::Path;

/// Bootstrap replicates per interval.
const REPLICATES: usize = 5000;

/// One row: a case and start, or every regulating one together (`case` 0, `start` "all").
#[derive(Debug, Clone, PartialEq)]
pub struct ComparisonRow {
    pub case: u32,
    pub start: String,
    pub measure: Measure,
    pub baseline: Estimate,
    pub candidate: Estimate,
    /// candidate − baseline.
    pub difference: Estimate,
    /// The chance that a candidate seed beats a baseline seed.
    pub improvement: f64,
}

/// The rows for every case and start both configurations were evaluated on, then the
/// aggregate over those measured as % of the oracle's gain.
pub fn compare(baseline: &[SeedScore], candidate: &[SeedScore]) -> Vec<ComparisonRow> {
    let (a, b) = (report(baseline), report(candidate));
    let values = |r: &ReportRow| vec![r.per_seed.iter().map(|(_, v)| *v).collect::<Vec<f64>>()];
    let mut rows = Vec::new();
    let (mut strata_a, mut strata_b) = (Vec::new(), Vec::new());
    for ra in &a {
        let Some(rb) = b
            .iter()
            .find(|r| r.case == ra.case && r.start == ra.start && r.measure == ra.measure)
        else {
            continue;
        };
        let (va, vb) = (values(ra), values(rb));
        let seed = u64::from(ra.case) * 1000 + rows.len() as u64;
        if let (Some(difference), Some(improvement)) = (
            iqm_difference(&va, &vb, REPLICATES, seed),
            probability_of_improvement(&va, &vb),
        ) {
            rows.push(ComparisonRow {
                case: ra.case,
                start: ra.start.clone(),
                measure: ra.measure,
                baseline: ra.estimate,
                candidate: rb.estimate,
                difference,
                improvement,
            });
        }
        if ra.measure == Measure::PercentOfOracle {
            strata_a.extend(va);
            strata_b.extend(vb);
        }
    }
    let all = (
        stratified_iqm(&strata_a, REPLICATES, 1),
        stratified_iqm(&strata_b, REPLICATES, 2),
        iqm_difference(&strata_a, &strata_b, REPLICATES, 3),
        probability_of_improvement(&strata_a, &strata_b),
    );
    if let (Some(baseline), Some(candidate), Some(difference), Some(improvement)) = all {
        rows.push(ComparisonRow {
            case: 0,
            start: "all".into(),
            measure: Measure::PercentOfOracle,
            baseline,
            candidate,
            difference,
            improvement,
        });
    }
    rows
}

fn cell(r: &ComparisonRow) -> String {
    match r.case {
        0 => "every case and start".into(),
        case => format!("case {case} {}", r.start),
    }
}

/// The comparison as a Markdown table.
pub fn markdown(rows: &[ComparisonRow], names: (&str, &str)) -> String {
    let mut out = format!(
        "| case and start | {} | {} | difference | 95% interval | P(improvement) |\n| --- | ---: | ---: | ---: | --- | ---: |\n",
        names.0, names.1
    );
    for r in rows {
        let unit = match r.measure {
            Measure::PercentOfOracle => "% of the oracle",
            Measure::Gain => "% gain (none regulates)",
        };
        let e = |e: &Estimate| format!("{:.1} [{:.1}, {:.1}]", e.iqm, e.low, e.high);
        let _ = writeln!(
            out,
            "| {} ({unit}) | {} | {} | {:+.1} | [{:+.1}, {:+.1}] | {:.2} |",
            cell(r),
            e(&r.baseline),
            e(&r.candidate),
            r.difference.iqm,
            r.difference.low,
            r.difference.high,
            r.improvement
        );
    }
    out
}

/// Writes comparison.md, comparison.csv and comparison.png into `out`.
pub fn write_comparison(
    out: &Path,
    rows: &[ComparisonRow],
    names: (&str, &str),
) -> Result<(), DeployError> {
    std::fs::create_dir_all(out).map_err(|e| DeployError::io(out, e))?;
    let write = |name: &str, text: &str| write_text(out, name, text);
    let md = format!(
        "# {} against {}\n\nInterquartile mean over each configuration's seeds with its 95% stratified bootstrap interval; the difference ({0} − {1}) with the interval of the difference when both configurations' seeds are resampled; the probability that a seed of {0} beats a seed of {1} (Agarwal et al. 2021). The last row pools every case and start where a position regulates, each a stratum.\n\n{}",
        names.1,
        names.0,
        markdown(rows, names)
    );
    write("comparison.md", &md)?;
    let mut csv = String::from(
        "case,start,measure,baseline_iqm,baseline_low,baseline_high,candidate_iqm,candidate_low,candidate_high,difference,difference_low,difference_high,probability_of_improvement\n",
    );
    for r in rows {
        let _ = write!(
            csv,
            "{},\"{}\",{}",
            r.case,
            r.start.replace('"', "\"\""),
            r.measure.csv_name()
        );
        for e in [&r.baseline, &r.candidate, &r.difference] {
            let _ = write!(csv, ",{:.3},{:.3},{:.3}", e.iqm, e.low, e.high);
        }
        let _ = writeln!(csv, ",{:.3}", r.improvement);
    }
    write("comparison.csv", &csv)?;
    plot(&out.join("comparison.png"), rows, names)
}

/// Both configurations' IQMs with their intervals, side by side for every row.
fn plot(path: &Path, rows: &[ComparisonRow], names: (&str, &str)) -> Result<(), DeployError> {
    let err = plot_error(path);
    let root = BitMapBackend::new(path, (1100, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let labels: Vec<String> = rows
        .iter()
        .map(|r| match r.case {
            0 => "all".into(),
            case => column_label(case, &r.start),
        })
        .collect();
    let values = rows.iter().flat_map(|r| {
        [
            r.baseline.low,
            r.candidate.low,
            r.baseline.high,
            r.candidate.high,
        ]
    });
    let caption = format!(
        "{} (blue) against {} (red): IQM and 95% interval",
        names.1, names.0
    );
    let mut chart =
        row_chart(&root, &caption, &labels, values, "% of the oracle's gain").map_err(&err)?;
    for (i, r) in rows.iter().enumerate() {
        for (offset, e, color) in [(-0.12, &r.baseline, RED), (0.12, &r.candidate, BLUE)] {
            let x = i as f64 + offset;
            chart
                .draw_series([PathElement::new(
                    [(x, e.low), (x, e.high)],
                    color.stroke_width(2),
                )])
                .map_err(|e| err(e.to_string()))?;
            chart
                .draw_series([Circle::new((x, e.iqm), 5, color.filled())])
                .map_err(|e| err(e.to_string()))?;
        }
    }
    chart
        .draw_series([PathElement::new(
            [
                (-0.5, crate::seeds::REACHED),
                (rows.len() as f64 - 0.5, crate::seeds::REACHED),
            ],
            GREEN.stroke_width(1),
        )])
        .map_err(|e| err(e.to_string()))?;
    root.present().map_err(|e| err(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scores(seeds: &[(&str, [f64; 2])]) -> Vec<SeedScore> {
        seeds
            .iter()
            .flat_map(|(seed, gains)| {
                ["[0.4, 2]", "[3.4, 7.4]"]
                    .iter()
                    .zip(gains)
                    .map(|(start, gain)| SeedScore {
                        seed: seed.to_string(),
                        case: 2,
                        start: start.to_string(),
                        gain: *gain,
                        oracle_gain: 10.0,
                    })
            })
            .collect()
    }

    #[test]
    fn a_candidate_whose_every_seed_beats_the_baseline_wins_on_every_row() {
        let baseline = scores(&[
            ("seed-0", [5.0, 4.0]),
            ("seed-1", [6.0, 5.0]),
            ("seed-2", [5.5, 3.0]),
        ]);
        let candidate = scores(&[
            ("seed-0", [9.0, 8.5]),
            ("seed-1", [9.5, 9.0]),
            ("seed-2", [8.0, 8.0]),
        ]);
        let rows = compare(&baseline, &candidate);
        assert_eq!(rows.len(), 3, "two starts and the aggregate");
        for r in &rows {
            assert!(r.difference.low > 0.0, "{r:?}");
            assert_eq!(r.improvement, 1.0);
        }
        let all = rows.last().unwrap();
        assert_eq!(
            (all.case, all.start.as_str(), all.baseline.n),
            (0, "all", 6)
        );
        // IQM of the candidate's six % of the oracle, 80 80 85 90 90 95: the middle four.
        assert!((all.candidate.iqm - 86.25).abs() < 1e-9, "{all:?}");
        let dir = tempfile::tempdir().unwrap();
        write_comparison(dir.path(), &rows, ("baseline", "candidate")).unwrap();
        let md = std::fs::read_to_string(dir.path().join("comparison.md")).unwrap();
        assert!(
            md.contains("| every case and start (% of the oracle) |"),
            "{md}"
        );
        assert!(md.contains("the difference (candidate − baseline)"), "{md}");
        assert!(
            md.contains("a seed of candidate beats a seed of baseline"),
            "{md}"
        );
        assert!(dir.path().join("comparison.png").is_file());
        assert_eq!(
            std::fs::read_to_string(dir.path().join("comparison.csv"))
                .unwrap()
                .lines()
                .count(),
            4
        );
    }

    #[test]
    fn rows_only_one_side_has_are_left_out() {
        let baseline = scores(&[("seed-0", [5.0, 4.0])]);
        let mut candidate = scores(&[("seed-0", [6.0, 5.0])]);
        candidate.retain(|s| s.start == "[0.4, 2]");
        let rows = compare(&baseline, &candidate);
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0].start, "[0.4, 2]");
        assert!((rows[0].difference.iqm - 10.0).abs() < 1e-9);
    }
}
