//! `sim outflow`: the reward q_t (the 5-second mean of exits per second) over an episode without a
//! robot, one line per ratio, as in the paper's Figs. 8(c) and 12(c); drops are congestion.

use std::fmt::Write as _;
use std::fs;
use std::path::PathBuf;

use anyhow::{Context, Result, anyhow, bail};
use pedreg_sim::{Action, Env, run_episode};
use plotters::prelude::*;

use crate::opts::{PhysicsArgs, parse_scenario, parse_seconds};

/// Flags of `sim outflow`.
#[derive(clap::Args, Debug)]
pub struct OutflowArgs {
    /// Inflow ratios A:B to compare (repeatable).
    #[arg(long = "ratio", default_values_t = ["1:3".to_string(), "2:1".to_string()])]
    ratios: Vec<String>,
    /// Episode length, s.
    #[arg(long, default_value = "400")]
    seconds: String,
    /// Seed of every episode.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// The plot (PNG); the CSV it is drawn from is written beside it.
    #[arg(long, default_value = "outflow.png")]
    out: PathBuf,
    #[command(flatten)]
    physics: PhysicsArgs,
}

pub fn outflow(a: OutflowArgs) -> Result<()> {
    let config = a.physics.config()?;
    let seconds = parse_seconds(&a.seconds)?;
    if a.ratios.is_empty() || a.ratios.len() > 6 {
        bail!("give 1 to 6 --ratio values, not {}", a.ratios.len());
    }
    let mut env = Env::new(config)?;
    let mut series = Vec::new();
    for r in &a.ratios {
        let scenario = parse_scenario(r)?.seconds(seconds);
        let result = run_episode(&mut env, a.seed, &scenario, |_, _| Action::Up)?;
        let mut mean = Vec::with_capacity(result.outflow_per_second.len());
        let mut window = std::collections::VecDeque::new();
        for &q in &result.outflow_per_second {
            window.push_back(f64::from(q));
            if window.len() > config.params.reward_window as usize {
                window.pop_front();
            }
            mean.push(window.iter().sum::<f64>() / window.len() as f64);
        }
        println!(
            "{}: accumulated outflow {:.1}, lowest 5-s mean after 60 s {:.1} /s",
            scenario.ratio_label(),
            result.accumulated_outflow,
            mean.iter().skip(60).copied().fold(f64::INFINITY, f64::min)
        );
        series.push((scenario.ratio_label(), mean));
    }
    let mut csv = String::from("second");
    for (label, _) in &series {
        write!(csv, ",q_{label}")?;
    }
    csv.push('\n');
    for t in 0..seconds as usize {
        write!(csv, "{}", t + 1)?;
        for (_, q) in &series {
            write!(csv, ",{:.2}", q.get(t).copied().unwrap_or(f64::NAN))?;
        }
        csv.push('\n');
    }
    let csv_path = a.out.with_extension("csv");
    fs::write(&csv_path, csv).with_context(|| format!("writing {}", csv_path.display()))?;
    draw(&a, &config, seconds, &series)?;
    println!("plot: {}  data: {}", a.out.display(), csv_path.display());
    Ok(())
}

fn draw(
    a: &OutflowArgs,
    config: &pedreg_sim::SimConfig,
    seconds: u32,
    series: &[(String, Vec<f64>)],
) -> Result<()> {
    let top = series
        .iter()
        .flat_map(|(_, q)| q.iter().copied())
        .fold(0.0, f64::max)
        * 1.1;
    let root = BitMapBackend::new(&a.out, (900, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e:?}"))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "no robot: q_t (mean of the last {} per-second exit counts), seed {}, calibration {}",
                config.params.reward_window, a.seed, a.physics.calibration
            ),
            ("sans-serif", 16),
        )
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(45)
        .build_cartesian_2d(0f64..f64::from(seconds), 0f64..top.max(1.0))
        .map_err(|e| anyhow!("{e:?}"))?;
    chart
        .configure_mesh()
        .x_desc("t (s)")
        .y_desc("q_t (pedestrians / s)")
        .draw()
        .map_err(|e| anyhow!("{e:?}"))?;
    let colours = [RED, BLUE, GREEN, MAGENTA, CYAN, BLACK];
    for (k, (label, q)) in series.iter().enumerate() {
        let c = colours[k % colours.len()];
        chart
            .draw_series(LineSeries::new(
                q.iter().enumerate().map(|(t, &v)| (t as f64 + 1.0, v)),
                c.stroke_width(1),
            ))
            .map_err(|e| anyhow!("{e:?}"))?
            .label(label.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| anyhow!("{e:?}"))?;
    root.present().map_err(|e| anyhow!("{e:?}"))?;
    Ok(())
}
