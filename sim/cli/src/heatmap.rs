//! The HRI heatmap: gain of each robot position over no robot, on the corridor's plan.

use std::path::Path;

use anyhow::{Result, anyhow};
use pedreg_sim::{Geometry, SimParams, grid_pos};
use plotters::prelude::*;

/// Draws the map: walls grey, the exit line green, each robot grid position a 0.2 m square
/// coloured by its gain over the no-robot mean (blue: loss, red: gain, white: none), and the best
/// position outlined.
pub fn draw(
    path: &Path,
    ratio: &str,
    seconds: u32,
    runs: u32,
    baseline: f64,
    cells: Vec<((i32, i32), f64)>,
) -> Result<()> {
    let (x0, x1, y0, y1) = (-3.0f32, 8.5f32, -3.0f32, 8.5f32);
    let px = 60.0;
    let (w, h) = (((x1 - x0) * px) as u32 + 120, ((y1 - y0) * px) as u32 + 90);
    let root = BitMapBackend::new(path, (w, h)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e:?}"))?;
    let title = format!(
        "HRI map {ratio}: gain of mean accumulated outflow ({runs} runs, {seconds} s) over no robot = {baseline:.0}"
    );
    let (plot, legend) = root.split_horizontally(w - 120);
    let mut chart = ChartBuilder::on(&plot)
        .caption(title, ("sans-serif", 16))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(35)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| anyhow!("{e:?}"))?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("x (m)")
        .y_desc("y (m)")
        .draw()
        .map_err(|e| anyhow!("{e:?}"))?;
    let geom = Geometry::new(&SimParams::default());
    // Walls: everything not walkable, in 0.1 m tiles.
    let mut tiles = Vec::new();
    let mut y = y0;
    while y < y1 {
        let mut x = x0;
        while x < x1 {
            if !geom.walkable(x + 0.05, y + 0.05) {
                tiles.push(Rectangle::new(
                    [(x, y), (x + 0.1, y + 0.1)],
                    RGBColor(150, 150, 150).filled(),
                ));
            }
            x += 0.1;
        }
        y += 0.1;
    }
    chart.draw_series(tiles).map_err(|e| anyhow!("{e:?}"))?;
    chart
        .draw_series(std::iter::once(PathElement::new(
            vec![(8.0, 4.0), (8.0, 8.0)],
            GREEN.stroke_width(3),
        )))
        .map_err(|e| anyhow!("{e:?}"))?;
    let gains: Vec<f64> = cells
        .iter()
        .map(|(_, m)| 100.0 * (m / baseline - 1.0))
        .collect();
    // As in the paper, the range is adjusted so that the gains stay visible: red saturates at the
    // best gain, blue at three times that loss or 15%, whichever is more (larger losses share the
    // darkest blue).
    let best = gains.iter().fold(1.0f64, |a, &g| a.max(g)).min(50.0);
    let (hi, lo) = (best, (3.0 * best).max(15.0));
    let colour = |g: f64| -> RGBColor {
        let t = if g >= 0.0 {
            (g / hi).min(1.0)
        } else {
            (g / lo).max(-1.0)
        };
        if t >= 0.0 {
            RGBColor(255, (255.0 * (1.0 - t)) as u8, (255.0 * (1.0 - t)) as u8)
        } else {
            RGBColor((255.0 * (1.0 + t)) as u8, (255.0 * (1.0 + t)) as u8, 255)
        }
    };
    let step = cells
        .iter()
        .map(|((gx, _), _)| *gx)
        .filter(|&g| g > 0)
        .min()
        .unwrap_or(1)
        .max(1);
    let half = grid_pos(step) / 2.0;
    chart
        .draw_series(cells.iter().zip(&gains).map(|(((gx, gy), _), &g)| {
            let (x, y) = (grid_pos(*gx), grid_pos(*gy));
            Rectangle::new(
                [(x - half, y - half), (x + half, y + half)],
                colour(g).filled(),
            )
        }))
        .map_err(|e| anyhow!("{e:?}"))?;
    if let Some((((gx, gy), _), g)) = cells.iter().zip(&gains).max_by(|a, b| a.1.total_cmp(b.1)) {
        let (x, y) = (grid_pos(*gx), grid_pos(*gy));
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(x - half, y - half), (x + half, y + half)],
                BLACK.stroke_width(2),
            )))
            .map_err(|e| anyhow!("{e:?}"))?;
        chart
            .draw_series(std::iter::once(Text::new(
                format!("best {:+.1}% at ({x:.1}, {y:.1})", g),
                (-2.8f32, -2.6f32),
                ("sans-serif", 16),
            )))
            .map_err(|e| anyhow!("{e:?}"))?;
    }
    // Colour bar.
    let bar_h = h as i32 - 160;
    for k in 0..bar_h {
        let u = 1.0 - 2.0 * k as f64 / bar_h as f64;
        let g = if u >= 0.0 { u * hi } else { u * lo };
        legend
            .draw(&Rectangle::new(
                [(20, 60 + k), (50, 61 + k)],
                colour(g).filled(),
            ))
            .map_err(|e| anyhow!("{e:?}"))?;
    }
    for (k, g) in [(0, hi), (bar_h / 2, 0.0), (bar_h, -lo)] {
        legend
            .draw(&Text::new(
                format!("{g:+.1}%"),
                (55, 55 + k),
                ("sans-serif", 14),
            ))
            .map_err(|e| anyhow!("{e:?}"))?;
    }
    root.present().map_err(|e| anyhow!("{e:?}"))?;
    Ok(())
}
