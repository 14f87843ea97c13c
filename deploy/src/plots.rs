//! PNG plots in the paper's form: the robot's trajectory on the workspace grid (Figs. 8a–16a),
//! x and y against time with the min–max band over several starts (Figs. 11, 15, 16b), the
//! instantaneous outflow with and without the robot (Figs. 8c–13c), and mean ± std bars
//! (Figs. 10, 14).

use crate::{DeployError, Episode, EvalPlan, Policy, Row};
use pedreg_sim::{Action, GRID_MAX_X, GRID_MAX_Y, grid_pos};
use plotters::prelude::*;
use std::path::Path;

fn plot_err(path: &Path) -> impl Fn(String) -> DeployError + '_ {
    move |message| DeployError::Plot {
        path: path.to_owned(),
        message,
    }
}

macro_rules! tryp {
    ($e:expr, $path:expr) => {
        $e.map_err(|e| plot_err($path)(e.to_string()))?
    };
}

/// A coordinate in metres.
type Metres = plotters::coord::types::RangedCoordf32;

/// A chart of the workspace x ∈ [0, 4], y ∈ [0, 8] in metres with one grey line per 0.2 m cell,
/// what the trajectory and the decision maps draw on.
fn workspace_chart<'a, 'b>(
    root: &'a DrawingArea<BitMapBackend<'b>, plotters::coord::Shift>,
    path: &Path,
    title: &str,
) -> Result<ChartContext<'a, BitMapBackend<'b>, Cartesian2d<Metres, Metres>>, DeployError> {
    let mut chart = tryp!(
        ChartBuilder::on(root)
            .caption(title, ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(44)
            .build_cartesian_2d(-0.2f32..4.2f32, -0.2f32..8.2f32),
        path
    );
    tryp!(
        chart
            .configure_mesh()
            .x_labels(5)
            .y_labels(9)
            .x_desc("x (m)")
            .y_desc("y (m)")
            .light_line_style(RGBColor(225, 225, 225))
            .draw(),
        path
    );
    for i in 0..=GRID_MAX_X {
        let x = grid_pos(i);
        tryp!(
            chart.draw_series(LineSeries::new(
                [(x, 0.0), (x, 8.0)],
                RGBColor(200, 200, 200)
            )),
            path
        );
    }
    for j in 0..=GRID_MAX_Y {
        let y = grid_pos(j);
        tryp!(
            chart.draw_series(LineSeries::new(
                [(0.0, y), (4.0, y)],
                RGBColor(200, 200, 200)
            )),
            path
        );
    }
    Ok(chart)
}

/// The robot's path on the 0.2 m grid of x ∈ [0, 4], y ∈ [0, 8]: start as a red star, positions
/// as black dots joined in order.
pub fn trajectory(
    path: &Path,
    title: &str,
    start: (f32, f32),
    track: &[(f32, f32)],
) -> Result<(), DeployError> {
    let root = BitMapBackend::new(path, (520, 900)).into_drawing_area();
    tryp!(root.fill(&WHITE), path);
    let mut chart = workspace_chart(&root, path, title)?;
    let mut points = vec![start];
    points.extend_from_slice(track);
    tryp!(
        chart.draw_series(LineSeries::new(
            points.iter().copied(),
            BLACK.stroke_width(2)
        )),
        path
    );
    tryp!(
        chart.draw_series(points.iter().map(|&p| Circle::new(p, 3, BLACK.filled()))),
        path
    );
    tryp!(
        chart.draw_series([TriangleMarker::new(start, 10, RED.filled())]),
        path
    );
    if let Some(&end) = track.last() {
        tryp!(
            chart.draw_series([Circle::new(end, 7, BLUE.stroke_width(3))]),
            path
        );
    }
    tryp!(root.present(), path);
    Ok(())
}

/// Each visited grid cell `(cell, usual move, its share)` coloured by how often its usual move
/// was made (pale: a quarter, as often as chance; dark blue: always), with a stroke from its
/// centre in that move's direction (`deploy eval --decisions`).
pub fn usual_moves(
    path: &Path,
    title: &str,
    cells: &[((i32, i32), usize, f64)],
) -> Result<(), DeployError> {
    let root = BitMapBackend::new(path, (520, 900)).into_drawing_area();
    tryp!(root.fill(&WHITE), path);
    let mut chart = workspace_chart(&root, path, title)?;
    for &((gx, gy), usual, share) in cells {
        let (x, y) = (grid_pos(gx), grid_pos(gy));
        // 0.25 → pale yellow, 1 → dark blue.
        let t = ((share - 0.25) / 0.75).clamp(0.0, 1.0);
        let mix = |a: f64, b: f64| (a + (b - a) * t).round() as u8;
        let colour = RGBColor(mix(255.0, 20.0), mix(235.0, 60.0), mix(160.0, 160.0));
        tryp!(
            chart.draw_series([Rectangle::new(
                [(x - 0.1, y - 0.1), (x + 0.1, y + 0.1)],
                colour.filled(),
            )]),
            path
        );
        let (dx, dy) = Action::ALL[usual].delta();
        let tip = (x + 0.09 * dx as f32, y + 0.09 * dy as f32);
        tryp!(
            chart.draw_series(LineSeries::new([(x, y), tip], RED.stroke_width(2))),
            path
        );
    }
    tryp!(root.present(), path);
    Ok(())
}

/// x and y of the robot against time: the mean over `tracks` as a blue line and the min–max
/// band over them shaded, one panel each.
pub fn position_band(
    path: &Path,
    title: &str,
    tracks: &[Vec<(f32, f32)>],
) -> Result<(), DeployError> {
    let root = BitMapBackend::new(path, (900, 640)).into_drawing_area();
    tryp!(root.fill(&WHITE), path);
    let (top, bottom) = root.split_vertically(320);
    let len = tracks.iter().map(Vec::len).min().unwrap_or(0);
    for (area, axis, max) in [(&top, 0usize, 4.0f32), (&bottom, 1, 8.0)] {
        let name = if axis == 0 { "x" } else { "y" };
        let mut chart = tryp!(
            ChartBuilder::on(area)
                .caption(format!("{title}: {name}"), ("sans-serif", 18))
                .margin(10)
                .x_label_area_size(34)
                .y_label_area_size(44)
                .build_cartesian_2d(0f32..len.max(1) as f32, 0f32..max),
            path
        );
        tryp!(
            chart
                .configure_mesh()
                .x_desc("t (s)")
                .y_desc(format!("{name} (m)"))
                .draw(),
            path
        );
        let at = |t: usize| {
            tracks
                .iter()
                .map(move |tr| if axis == 0 { tr[t].0 } else { tr[t].1 })
        };
        let lo: Vec<(f32, f32)> = (0..len)
            .map(|t| (t as f32 + 1.0, at(t).fold(f32::MAX, f32::min)))
            .collect();
        let hi: Vec<(f32, f32)> = (0..len)
            .map(|t| (t as f32 + 1.0, at(t).fold(f32::MIN, f32::max)))
            .collect();
        let mean: Vec<(f32, f32)> = (0..len)
            .map(|t| (t as f32 + 1.0, at(t).sum::<f32>() / tracks.len() as f32))
            .collect();
        let mut band = hi.clone();
        band.extend(lo.iter().rev());
        if !band.is_empty() {
            tryp!(
                chart.draw_series([Polygon::new(
                    band,
                    RGBColor(160, 190, 235).mix(0.6).filled()
                )]),
                path
            );
        }
        tryp!(
            chart.draw_series(LineSeries::new(mean, BLUE.stroke_width(2))),
            path
        );
    }
    tryp!(root.present(), path);
    Ok(())
}

/// The instantaneous outflow q_t with the robot (black) and without (red).
pub fn outflow(
    path: &Path,
    title: &str,
    with_robot: &[f32],
    without: &[f32],
) -> Result<(), DeployError> {
    let root = BitMapBackend::new(path, (900, 380)).into_drawing_area();
    tryp!(root.fill(&WHITE), path);
    let len = with_robot.len().max(without.len()).max(1);
    let top = with_robot
        .iter()
        .chain(without)
        .fold(1.0f32, |a, &b| a.max(b))
        * 1.1;
    let mut chart = tryp!(
        ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(34)
            .y_label_area_size(44)
            .build_cartesian_2d(0f32..len as f32, 0f32..top),
        path
    );
    tryp!(
        chart
            .configure_mesh()
            .x_desc("t (s)")
            .y_desc("q_t (pedestrians/s)")
            .draw(),
        path
    );
    let series = |v: &[f32]| {
        v.iter()
            .enumerate()
            .map(|(t, &q)| (t as f32 + 1.0, q))
            .collect::<Vec<_>>()
    };
    tryp!(
        chart
            .draw_series(LineSeries::new(series(without), RED.stroke_width(2)))
            .map(|s| s
                .label("without robot")
                .legend(|(x, y)| PathElement::new([(x, y), (x + 18, y)], RED))),
        path
    );
    tryp!(
        chart
            .draw_series(LineSeries::new(series(with_robot), BLACK.stroke_width(2)))
            .map(|s| s
                .label("with robot")
                .legend(|(x, y)| PathElement::new([(x, y), (x + 18, y)], BLACK))),
        path
    );
    tryp!(
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw(),
        path
    );
    tryp!(root.present(), path);
    Ok(())
}

/// Mean ± std bars, one per (label, mean, std).
pub fn bars(path: &Path, title: &str, bars: &[(String, f64, f64)]) -> Result<(), DeployError> {
    let root = BitMapBackend::new(path, (960, 480)).into_drawing_area();
    tryp!(root.fill(&WHITE), path);
    let top = bars.iter().fold(1.0f64, |a, b| a.max(b.1 + b.2)) * 1.1;
    let n = bars.len().max(1);
    let mut chart = tryp!(
        ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(90)
            .y_label_area_size(60)
            .build_cartesian_2d((0..n).into_segmented(), 0f64..top),
        path
    );
    let labels: Vec<String> = bars.iter().map(|b| b.0.clone()).collect();
    tryp!(
        chart
            .configure_mesh()
            .disable_x_mesh()
            .y_desc("accumulated outflow")
            .x_labels(n)
            .x_label_formatter(&|v| match v {
                SegmentValue::CenterOf(i) => labels.get(*i).cloned().unwrap_or_default(),
                _ => String::new(),
            })
            .x_label_style(("sans-serif", 11))
            .draw(),
        path
    );
    tryp!(
        chart.draw_series(bars.iter().enumerate().map(|(i, b)| {
            let mut r = Rectangle::new(
                [
                    (SegmentValue::Exact(i), 0.0),
                    (SegmentValue::Exact(i + 1), b.1),
                ],
                RGBColor(90, 120, 200).filled(),
            );
            r.set_margin(0, 0, 12, 12);
            r
        })),
        path
    );
    tryp!(
        chart.draw_series(bars.iter().enumerate().map(|(i, b)| {
            PathElement::new(
                [
                    (SegmentValue::CenterOf(i), b.1 - b.2),
                    (SegmentValue::CenterOf(i), b.1 + b.2),
                ],
                BLACK.stroke_width(3),
            )
        })),
        path
    );
    tryp!(root.present(), path);
    Ok(())
}

/// `text` as a file-name part: lower-case ASCII letters and digits joined by single dashes.
pub(crate) fn slug(text: &str) -> String {
    let s: String = text
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_lowercase()
            } else {
                '-'
            }
        })
        .collect();
    s.split('-')
        .filter(|p| !p.is_empty())
        .collect::<Vec<_>>()
        .join("-")
}

/// Every plot of an evaluation into `out`: per case and moving policy, the trajectory and the
/// outflow against no robot from each named start and the band of boundary starts; per case, the
/// bars of every row.
pub fn write_plots(
    plan: &EvalPlan,
    episodes: &[Episode],
    rows: &[Row],
    out: &Path,
) -> Result<(), DeployError> {
    let no_robot = plan
        .policies
        .iter()
        .position(|p| matches!(p, Policy::NoRobot));
    for &case in &plan.cases {
        let c = case.number();
        let find = |p: usize, s: Option<usize>, run: u32| {
            episodes.iter().find(|e| {
                e.job.case == case && e.job.policy == p && e.job.start == s && e.job.run == run
            })
        };
        let baseline = no_robot.and_then(|p| find(p, None, 0));
        for (p, policy) in plan.policies.iter().enumerate().filter(|(_, p)| p.moves()) {
            let tag = slug(&policy.label());
            for (s, start) in plan.starts.iter().enumerate().filter(|(_, s)| s.named) {
                let Some(e) = find(p, Some(s), 0) else {
                    continue;
                };
                let where_ = slug(&start.label());
                trajectory(
                    &out.join(format!("case{c}-{tag}-start-{where_}-trajectory.png")),
                    &format!("case {c}, {}, start {}", policy.label(), start.label()),
                    (start.x, start.y),
                    &e.track,
                )?;
                if let Some(b) = baseline {
                    outflow(
                        &out.join(format!("case{c}-{tag}-start-{where_}-outflow.png")),
                        &format!(
                            "case {c}: q_t with {} from {} ({:.0}) and without robot ({:.0})",
                            policy.label(),
                            start.label(),
                            e.accumulated_outflow,
                            b.accumulated_outflow
                        ),
                        &e.outflow,
                        &b.outflow,
                    )?;
                }
            }
            let tracks: Vec<Vec<(f32, f32)>> = plan
                .starts
                .iter()
                .enumerate()
                .filter(|(_, s)| !s.named)
                .filter_map(|(s, _)| find(p, Some(s), 0).map(|e| e.track.clone()))
                .collect();
            if !tracks.is_empty() {
                position_band(
                    &out.join(format!("case{c}-{tag}-boundary-starts-xy.png")),
                    &format!(
                        "case {c}, {}, {} boundary starts",
                        policy.label(),
                        tracks.len()
                    ),
                    &tracks,
                )?;
            }
        }
        let bar_rows: Vec<(String, f64, f64)> = rows
            .iter()
            .filter(|r| r.case == case)
            .map(|r| {
                (
                    if r.start == "—" {
                        r.policy.clone()
                    } else {
                        format!("{} {}", r.policy, r.start)
                    },
                    r.mean,
                    r.std,
                )
            })
            .collect();
        bars(
            &out.join(format!("case{c}-bars.png")),
            &format!("case {c}: accumulated outflow, mean ± std"),
            &bar_rows,
        )?;
    }
    Ok(())
}
