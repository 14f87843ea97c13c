//! HRI maps from `sim hri-map` (the paper's HRI characteristics): reading them, and the oracle
//! baseline's position, the best fixed position of the map of each case's ratio.

use crate::{Case, DeployError};
use pedreg_sim::Ratio;
use std::collections::HashMap;
use std::path::Path;

/// One row of an HRI-map CSV: the mean accumulated outflow with the robot fixed at (x, y).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HriPoint {
    pub ratio: Option<Ratio>,
    pub x: f32,
    pub y: f32,
    pub mean: f64,
}

/// Reads an HRI map written by `sim hri-map`: a CSV with a header naming at least `x`, `y` and a
/// mean accumulated outflow column (`mean_accumulated_outflow`, `accumulated_outflow_mean`,
/// `mean` or `accumulated_outflow`), optionally `ratio` (as `1:3`). `ratio` is used for files
/// without a ratio column.
pub fn read_hri_map(path: &Path, ratio: Option<Ratio>) -> Result<Vec<HriPoint>, DeployError> {
    let text = std::fs::read_to_string(path).map_err(|e| DeployError::io(path, e))?;
    let bad = |why: String| DeployError::Eval(format!("HRI map {}: {why}", path.display()));
    let mut lines = text
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.starts_with('#'));
    let header: Vec<String> = lines
        .next()
        .ok_or_else(|| bad("is empty".into()))?
        .split(',')
        .map(|h| h.trim().to_ascii_lowercase())
        .collect();
    let column = |names: &[&str]| {
        names
            .iter()
            .find_map(|n| header.iter().position(|h| h == n))
    };
    let x = column(&["x", "x_m", "robot_x"])
        .ok_or_else(|| bad(format!("no `x` column in {header:?}")))?;
    let y = column(&["y", "y_m", "robot_y"])
        .ok_or_else(|| bad(format!("no `y` column in {header:?}")))?;
    let mean = column(&[
        "mean_accumulated_outflow",
        "accumulated_outflow_mean",
        "mean",
        "accumulated_outflow",
    ])
    .ok_or_else(|| bad(format!("no mean accumulated outflow column in {header:?}")))?;
    let ratio_col = column(&["ratio"]);
    let mut points = Vec::new();
    for (n, line) in lines.enumerate() {
        let cells: Vec<&str> = line.split(',').map(str::trim).collect();
        // `sim hri-map` writes its no-robot baseline as a row at x = y = "none".
        if cells.get(x) == Some(&"none") || cells.get(y) == Some(&"none") {
            continue;
        }
        let get = |i: usize| {
            cells
                .get(i)
                .copied()
                .ok_or_else(|| bad(format!("row {} has {} cells", n + 2, cells.len())))
        };
        let num = |i: usize| -> Result<f64, DeployError> {
            get(i)?
                .parse()
                .map_err(|_| bad(format!("row {}: {:?} is not a number", n + 2, cells[i])))
        };
        let row_ratio = match ratio_col {
            Some(i) => Some(
                get(i)?
                    .parse::<Ratio>()
                    .map_err(|e| bad(format!("row {}: {e}", n + 2)))?,
            ),
            None => ratio,
        };
        points.push(HriPoint {
            ratio: row_ratio,
            x: num(x)? as f32,
            y: num(y)? as f32,
            mean: num(mean)?,
        });
    }
    if points.is_empty() {
        return Err(bad("has a header but no rows".into()));
    }
    Ok(points)
}

/// The oracle's position for a case: the fixed position with the highest mean accumulated
/// outflow in the HRI map of its ratio; for case 3, of the two ratios weighted by how long each
/// holds (positions must be in both maps).
pub fn oracle_position(points: &[HriPoint], case: Case) -> Result<(f32, f32), DeployError> {
    let mut score: HashMap<(i64, i64), (f32, f32, f64, usize)> = HashMap::new();
    let ratios = case.ratios();
    for (ratio, seconds) in &ratios {
        for p in points
            .iter()
            .filter(|p| p.ratio.is_none_or(|r| r == *ratio))
        {
            let key = ((p.x * 1000.0).round() as i64, (p.y * 1000.0).round() as i64);
            let entry = score.entry(key).or_insert((p.x, p.y, 0.0, 0));
            entry.2 += p.mean * f64::from(*seconds) / 400.0;
            entry.3 += 1;
        }
    }
    score
        .values()
        .filter(|(_, _, _, n)| *n >= ratios.len())
        .max_by(|a, b| a.2.total_cmp(&b.2).then(b.0.total_cmp(&a.0)).then(b.1.total_cmp(&a.1)))
        .map(|(x, y, _, _)| (*x, *y))
        .ok_or_else(|| {
            let names: Vec<String> = ratios.iter().map(|(r, _)| r.to_string()).collect();
            DeployError::Eval(format!(
                "no HRI map covers {case} (ratio {}); pass `--hri-map RATIO=FILE` from `sim hri-map`",
                names.join(" and ")
            ))
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hri_maps_are_read_and_the_oracle_takes_the_best_position() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("map.csv");
        std::fs::write(&path, "ratio,x,y,runs,mean_accumulated_outflow,std\n1:3,0.2,0.4,5,100.0,1\n1:3,3.0,3.2,5,130.5,2\n2:1,1.0,5.0,5,90,1\n5:1,1.0,5.0,5,80,1\n1:11,1.0,5.0,5,80,1\n5:1,2.0,5.0,5,85,1\n").unwrap();
        let points = read_hri_map(&path, None).unwrap();
        assert_eq!(points.len(), 6);
        assert_eq!(oracle_position(&points, Case::One).unwrap(), (3.0, 3.2));
        assert_eq!(oracle_position(&points, Case::Two).unwrap(), (1.0, 5.0));
        // Case 3 needs both of its ratios at a position: only (1, 5) has them.
        assert_eq!(oracle_position(&points, Case::Three).unwrap(), (1.0, 5.0));
        std::fs::write(
            &path,
            "x,y,runs,mean,sd,raw_mean,values\nnone,none,2,4,0,4,4 4\n0.2,0.4,2,5,0,5,5 5\n",
        )
        .unwrap();
        let one = read_hri_map(&path, Some(Ratio { a: 1, b: 3 })).unwrap();
        assert!(
            oracle_position(&one, Case::Two)
                .unwrap_err()
                .to_string()
                .contains("2:1")
        );
        std::fs::write(&path, "a,b\n1,2\n").unwrap();
        assert!(
            read_hri_map(&path, None)
                .unwrap_err()
                .to_string()
                .contains("no `x` column")
        );
    }
}
