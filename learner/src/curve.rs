//! The training curve, `training-curve.png`, in two panels. Top: each episode's gain over its own
//! ratio's no-robot baseline, one colour per ratio, with each ratio's moving average (raw outflows
//! mixed across ratios hide any trend: the ratios' levels differ by more than the robot's effect).
//! Bottom: the in-training evaluations, % of the oracle's gain per case (the mean of the paper's
//! two starts) over wall-clock minutes. Both are read back from `metrics.jsonl` on a resume.

use std::path::Path;

use plotters::prelude::*;

use crate::LearnerError;
use crate::watch::Baselines;

/// One reported episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodePoint {
    pub ratio: (u32, u32),
    /// Its length in decisions (seconds), which its baseline depends on.
    pub steps: u32,
    pub outflow: f64,
}

/// One case of one in-training evaluation: (minutes of training, case, % of the oracle).
pub type EvalPoint = (f64, u32, f64);

/// Episodes in a moving average.
const WINDOW: usize = 20;

/// The episodes and evaluations already in a metrics file, in order, so that the curve of a
/// resumed run starts from the first episode. A line that does not parse (the last one, cut by a
/// kill) is skipped; no file is an empty history.
pub fn read_history(path: &Path) -> Result<(Vec<EpisodePoint>, Vec<EvalPoint>), LearnerError> {
    let text = match std::fs::read_to_string(path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Default::default()),
        Err(e) => return Err(LearnerError::io(format!("reading {}", path.display()))(e)),
    };
    let (mut episodes, mut evaluations) = (Vec::new(), Vec::new());
    for v in text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
    {
        // Episodes the pilot drove say nothing of the network, and one whose ratio switched has
        // no one baseline: the curve leaves them out.
        if v["event"] == "episode" && v["piloted"] != true && v["switch"].is_null() {
            let ratio = v["ratio"]
                .as_str()
                .and_then(|r| r.split_once(':'))
                .and_then(|(a, b)| Some((a.parse().ok()?, b.parse().ok()?)))
                .unwrap_or((0, 0));
            if let Some(outflow) = v["accumulated_outflow"].as_f64() {
                episodes.push(EpisodePoint {
                    ratio,
                    steps: v["steps"].as_u64().unwrap_or(0) as u32,
                    outflow,
                });
            }
        } else if let Some(point) = pedreg_deploy::seeds::evaluation_point(&v) {
            evaluations.push(point);
        }
    }
    Ok((episodes, evaluations))
}

/// Means over the starts, one line of (minutes, %) per case, cases in order.
fn per_case(evaluations: &[EvalPoint]) -> Vec<(u32, Vec<(f64, f64)>)> {
    let means = pedreg_deploy::seeds::mean_over_starts(evaluations);
    let mut cases: Vec<u32> = means.iter().map(|e| e.1).collect();
    cases.sort_unstable();
    cases.dedup();
    cases
        .into_iter()
        .map(|case| {
            let line = means.iter().filter(|e| e.1 == case).map(|e| (e.0, e.2));
            (case, line.collect())
        })
        .collect()
}

/// Draws both panels; episodes whose baseline is not known yet are left out of the top one.
pub fn draw_training_curve(
    path: &Path,
    episodes: &[EpisodePoint],
    evaluations: &[EvalPoint],
    baselines: &Baselines,
) -> Result<(), LearnerError> {
    let draw = || -> Result<(), Box<dyn std::error::Error + Send + Sync>> {
        let root = BitMapBackend::new(path, (900, 800)).into_drawing_area();
        root.fill(&WHITE)?;
        let (top, bottom) = root.split_vertically(480);
        let mut ratios: Vec<(u32, u32)> = episodes.iter().map(|e| e.ratio).collect();
        ratios.sort_unstable();
        ratios.dedup();
        let gains: Vec<(usize, (u32, u32), f64)> = episodes
            .iter()
            .enumerate()
            .filter_map(|(i, e)| {
                let base = baselines.get((e.ratio.0, e.ratio.1, e.steps))?;
                (base > 0.0).then(|| (i, e.ratio, 100.0 * (e.outflow / base - 1.0)))
            })
            .collect();
        let (lo, hi) = gains
            .iter()
            .fold((-10.0f64, 10.0f64), |(l, h), g| (l.min(g.2), h.max(g.2)));
        let mut chart = ChartBuilder::on(&top)
            .caption(
                "Each episode's gain over its ratio's no-robot baseline",
                ("sans-serif", 20),
            )
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d(0..episodes.len().max(1), lo..hi)?;
        chart
            .configure_mesh()
            .x_desc("episode")
            .y_desc("gain over no robot, %")
            .draw()?;
        for (k, &ratio) in ratios.iter().enumerate() {
            let color = Palette99::pick(k).to_rgba();
            let of: Vec<(usize, f64)> = gains
                .iter()
                .filter(|g| g.1 == ratio)
                .map(|g| (g.0, g.2))
                .collect();
            chart.draw_series(
                of.iter()
                    .map(|&(i, g)| Circle::new((i, g), 2, color.mix(0.35).filled())),
            )?;
            let average: Vec<(usize, f64)> = (0..of.len())
                .map(|j| {
                    let from = (j + 1).saturating_sub(WINDOW);
                    let slice = &of[from..=j];
                    (
                        of[j].0,
                        slice.iter().map(|p| p.1).sum::<f64>() / slice.len() as f64,
                    )
                })
                .collect();
            chart
                .draw_series(LineSeries::new(average, color.stroke_width(2)))?
                .label(format!("{}:{}", ratio.0, ratio.1))
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], color));
        }
        if !ratios.is_empty() {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()?;
        }
        let cases = per_case(evaluations);
        let end = evaluations.iter().map(|e| e.0).fold(1.0f64, f64::max);
        let (lo, hi) = evaluations
            .iter()
            .fold((0.0f64, 100.0f64), |(l, h), e| (l.min(e.2), h.max(e.2)));
        let mut chart = ChartBuilder::on(&bottom)
            .caption(
                "Evaluation: % of the oracle's gain (mean of the two starts)",
                ("sans-serif", 20),
            )
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..end, (lo - 5.0)..(hi + 5.0))?;
        chart
            .configure_mesh()
            .x_desc("minutes of training")
            .y_desc("% of the oracle")
            .draw()?;
        for (k, (case, points)) in cases.iter().enumerate() {
            let color = Palette99::pick(k + 10).to_rgba();
            chart
                .draw_series(LineSeries::new(points.clone(), color.stroke_width(2)))?
                .label(format!("case {case}"))
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], color));
        }
        chart.draw_series([PathElement::new(
            [(0.0, 90.0), (end, 90.0)],
            GREEN.stroke_width(1),
        )])?;
        if !cases.is_empty() {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()?;
        }
        root.present()?;
        Ok(())
    };
    draw().map_err(|e| LearnerError::Io {
        context: format!("drawing {}", path.display()),
        source: std::io::Error::other(e),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::{JsonLines, episode_record};
    use pedreg_proto::v1::EpisodeReport;
    use std::io::Write as _;

    #[test]
    fn the_history_reads_back_and_skips_a_cut_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.jsonl");
        assert_eq!(
            read_history(&path).unwrap(),
            Default::default(),
            "no file yet"
        );
        let mut lines = JsonLines::open(&path).unwrap();
        for outflow in [8100.5, 8900.0] {
            let report = EpisodeReport {
                ratio_a: 2,
                ratio_b: 1,
                steps: 400,
                accumulated_outflow: outflow,
                ..Default::default()
            };
            lines.write(&episode_record(&report)).unwrap();
        }
        let switched = EpisodeReport {
            ratio_a: 2,
            ratio_b: 1,
            steps: 400,
            accumulated_outflow: 9500.0,
            switch_at: 200,
            switch_a: 1,
            switch_b: 11,
            ..Default::default()
        };
        lines.write(&episode_record(&switched)).unwrap();
        lines
            .write(&serde_json::json!({"event": "evaluation", "minutes": 5.0, "case": 2, "percent_of_oracle": 40.0}))
            .unwrap();
        drop(lines);
        let mut file = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .unwrap();
        file.write_all(br#"{"event":"episode","accumulated_outf"#)
            .unwrap();
        let (episodes, evaluations) = read_history(&path).unwrap();
        assert_eq!(
            episodes
                .iter()
                .map(|e| (e.ratio, e.steps, e.outflow))
                .collect::<Vec<_>>(),
            [((2, 1), 400, 8100.5), ((2, 1), 400, 8900.0)]
        );
        assert_eq!(evaluations, [(5.0, 2, 40.0)]);
    }

    #[test]
    fn both_panels_are_drawn() {
        let dir = tempfile::tempdir().unwrap();
        let baselines = Baselines::known(&[((2, 1, 400), 5000.0), ((1, 3, 400), 5200.0)]);
        let episodes: Vec<EpisodePoint> = (0..120)
            .map(|i| EpisodePoint {
                ratio: if i % 2 == 0 { (2, 1) } else { (1, 3) },
                steps: 400,
                outflow: 5000.0 + f64::from(i) * 3.0,
            })
            .collect();
        let evaluations = [
            (5.0, 1, 20.0),
            (5.0, 1, 30.0),
            (10.0, 1, 60.0),
            (5.0, 2, 50.0),
        ];
        assert_eq!(
            per_case(&evaluations)[0],
            (1, vec![(5.0, 25.0), (10.0, 60.0)])
        );
        let png = dir.path().join("curve.png");
        draw_training_curve(&png, &episodes, &evaluations, &baselines).unwrap();
        assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");
    }
}
