//! HRI maps from `sim hri-map` (the paper's HRI characteristics): reading them, and the oracle
//! baseline's position, the best fixed position of the map of each case's ratio (case 3: of its
//! own map, or of its two ratios' maps weighted by how long each holds), and the maps the pilot
//! baseline routes by.

use crate::{Case, DeployError};
use pedreg_sim::{HriRow, Ratio};
use std::collections::HashMap;
use std::path::Path;

/// What an HRI map was made for: one ratio (`sim hri-map --ratio 2:1`), case 3's scenario
/// (`--ratio case3`), or, unnamed, any case.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MapScope {
    Any,
    Ratio(Ratio),
    Case3,
}

impl MapScope {
    /// Whether a map of this scope holds the positions' values at `ratio`.
    fn serves(self, ratio: Ratio) -> bool {
        match self {
            MapScope::Any => true,
            MapScope::Ratio(r) => r == ratio,
            MapScope::Case3 => false,
        }
    }
}

impl std::str::FromStr for MapScope {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s == "case3" {
            return Ok(Self::Case3);
        }
        s.parse().map(Self::Ratio).map_err(|e| {
            format!("{e}; or `case3` for a map of case 3's scenario (sim hri-map --ratio case3)")
        })
    }
}

/// One position of an HRI map: the mean accumulated outflow with the robot fixed at (x, y).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HriPoint {
    pub scope: MapScope,
    pub x: f32,
    pub y: f32,
    pub mean: f64,
}

/// Reads an HRI map written by `sim hri-map` (rows of [`HriRow`]); the no-robot baseline row is
/// left out. `scope` says what the file was made for.
pub fn read_hri_map(path: &Path, scope: MapScope) -> Result<Vec<HriPoint>, DeployError> {
    let text = std::fs::read_to_string(path).map_err(|e| DeployError::io(path, e))?;
    let bad = |why: String| DeployError::Eval(format!("HRI map {}: {why}", path.display()));
    let points: Vec<HriPoint> = HriRow::parse_map(&text)
        .map_err(bad)?
        .into_iter()
        .filter_map(|row| {
            let (x, y) = row.position()?;
            Some(HriPoint {
                scope,
                x,
                y,
                mean: row.mean,
            })
        })
        .collect();
    if points.is_empty() {
        return Err(bad("has a header but no rows".into()));
    }
    Ok(points)
}

/// The oracle's position for a case: the fixed position with the highest mean accumulated
/// outflow in the HRI map of its ratio. For case 3, of case 3's own map if there is one, else of
/// its two ratios' maps weighted by how long each holds (positions must be in both).
pub fn oracle_position(points: &[HriPoint], case: Case) -> Result<(f32, f32), DeployError> {
    let scores = case_scores(points, case)?;
    best_position(scores.into_iter()).ok_or_else(|| no_map(case))
}

/// A map's positions with their scores: (x, y, mean accumulated outflow).
pub type Scores = Vec<(f32, f32, f64)>;

/// The maps the pilot routes by, one per phase of the case (x, y, mean accumulated outflow):
/// each ratio's map, or for case 3 without both of its ratios' maps, case 3's own as one phase.
pub fn phase_scores(points: &[HriPoint], case: Case) -> Result<Vec<Scores>, DeployError> {
    let phases: Vec<Scores> = case
        .ratios()
        .iter()
        .map(|(ratio, _)| {
            points
                .iter()
                .filter(|p| p.scope.serves(*ratio))
                .map(|p| (p.x, p.y, p.mean))
                .collect()
        })
        .collect();
    if phases.iter().all(|p| !p.is_empty()) {
        return Ok(phases);
    }
    let own: Vec<_> = points
        .iter()
        .filter(|p| case == Case::Three && p.scope == MapScope::Case3)
        .map(|p| (p.x, p.y, p.mean))
        .collect();
    if own.is_empty() {
        return Err(no_map(case));
    }
    Ok(vec![own])
}

/// The positions the oracle ranks for a case, each with its score (x, y, mean accumulated
/// outflow, or for case 3 without its own map the time-weighted mean of its two ratios' maps).
fn case_scores(points: &[HriPoint], case: Case) -> Result<Scores, DeployError> {
    if case == Case::Three {
        let own: Vec<_> = points
            .iter()
            .filter(|p| p.scope == MapScope::Case3)
            .map(|p| (p.x, p.y, p.mean))
            .collect();
        if !own.is_empty() {
            return Ok(own);
        }
    }
    let mut score: HashMap<(i64, i64), (f32, f32, f64, usize)> = HashMap::new();
    let ratios = case.ratios();
    for (ratio, seconds) in &ratios {
        for p in points.iter().filter(|p| p.scope.serves(*ratio)) {
            let key = ((p.x * 1000.0).round() as i64, (p.y * 1000.0).round() as i64);
            let entry = score.entry(key).or_insert((p.x, p.y, 0.0, 0));
            entry.2 += p.mean * f64::from(*seconds) / 400.0;
            entry.3 += 1;
        }
    }
    let covered: Vec<_> = score
        .values()
        .filter(|(_, _, _, n)| *n >= ratios.len())
        .map(|&(x, y, mean, _)| (x, y, mean))
        .collect();
    if covered.is_empty() {
        return Err(no_map(case));
    }
    Ok(covered)
}

fn no_map(case: Case) -> DeployError {
    let names: Vec<String> = case.ratios().iter().map(|(r, _)| r.to_string()).collect();
    DeployError::Eval(format!(
        "no HRI map covers {case} (ratio {}); pass `--hri-map RATIO=FILE` from `sim hri-map`",
        names.join(" and ")
    ))
}

/// The (x, y) of the highest score; ties go to the smaller x, then the smaller y.
fn best_position(scored: impl Iterator<Item = (f32, f32, f64)>) -> Option<(f32, f32)> {
    scored
        .max_by(|a, b| {
            a.2.total_cmp(&b.2)
                .then(b.0.total_cmp(&a.0))
                .then(b.1.total_cmp(&a.1))
        })
        .map(|(x, y, _)| (x, y))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hri_maps_are_read_and_the_oracle_takes_the_best_position() {
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str, rows: &str| {
            let path = dir.path().join(name);
            std::fs::write(&path, format!("x,y,runs,mean,sd,raw_mean,values\n{rows}")).unwrap();
            path
        };
        let map = |name: &str, ratio: &str, rows: &str| {
            read_hri_map(&write(name, rows), ratio.parse().unwrap()).unwrap()
        };
        let mut points = map(
            "1-3.csv",
            "1:3",
            "none,none,1,90.000,0.000,9.00,90.00\n0.2,0.4,1,100.000,0.000,10.00,100.00\n3,3.2,1,130.500,0.000,13.00,130.50\n",
        );
        assert_eq!(points.len(), 2, "the baseline row is left out");
        points.extend(map("2-1.csv", "2:1", "1,5,1,90.000,0.000,9.00,90.00\n"));
        points.extend(map(
            "5-1.csv",
            "5:1",
            "1,5,1,80.000,0.000,8.00,80.00\n2,5,1,85.000,0.000,8.00,85.00\n",
        ));
        points.extend(map("1-11.csv", "1:11", "1,5,1,80.000,0.000,8.00,80.00\n"));
        assert_eq!(oracle_position(&points, Case::One).unwrap(), (3.0, 3.2));
        assert_eq!(oracle_position(&points, Case::Two).unwrap(), (1.0, 5.0));
        // Case 3 needs both of its ratios at a position: only (1, 5) has them ...
        assert_eq!(oracle_position(&points, Case::Three).unwrap(), (1.0, 5.0));
        // ... unless case 3 has its own map, which then decides, and only for case 3.
        points.extend(map(
            "case3.csv",
            "case3",
            "1,5,1,70.000,0.000,7.00,70.00\n2,4,1,95.000,0.000,9.00,95.00\n",
        ));
        assert_eq!(oracle_position(&points, Case::Three).unwrap(), (2.0, 4.0));
        assert_eq!(oracle_position(&points, Case::Two).unwrap(), (1.0, 5.0));
        // The pilot routes case 3 by its two ratios' maps, one phase each, else by its own.
        let phases = phase_scores(&points, Case::Three).unwrap();
        assert_eq!(phases.len(), 2);
        assert_eq!(phases[0], vec![(1.0, 5.0, 80.0), (2.0, 5.0, 85.0)]);
        assert_eq!(phases[1], vec![(1.0, 5.0, 80.0)]);
        let own: Vec<_> = points
            .iter()
            .copied()
            .filter(|p| p.scope != "1:11".parse().unwrap())
            .collect();
        assert_eq!(
            phase_scores(&own, Case::Three).unwrap(),
            vec![vec![(1.0, 5.0, 70.0), (2.0, 4.0, 95.0)]]
        );
        assert_eq!(phase_scores(&points, Case::One).unwrap().len(), 1);
        assert!(
            phase_scores(&own[..2], Case::Two)
                .unwrap_err()
                .to_string()
                .contains("2:1")
        );
        assert_eq!("case3".parse(), Ok(MapScope::Case3));
        assert!("case4".parse::<MapScope>().unwrap_err().contains("case3"));
        let one = map("one.csv", "1:3", "0.2,0.4,2,5.000,0.000,5.00,5.00;5.00\n");
        assert!(
            oracle_position(&one, Case::Two)
                .unwrap_err()
                .to_string()
                .contains("2:1")
        );
        let unratioed = read_hri_map(
            &write("any.csv", "0.2,0.4,1,5.000,0.000,5.00,5.00\n"),
            MapScope::Any,
        );
        assert_eq!(
            oracle_position(&unratioed.unwrap(), Case::Two).unwrap(),
            (0.2, 0.4)
        );
        let path = dir.path().join("other.csv");
        std::fs::write(&path, "a,b\n1,2\n").unwrap();
        let err = read_hri_map(&path, MapScope::Any).unwrap_err().to_string();
        assert!(err.contains("sim hri-map"), "{err}");
        let err = read_hri_map(&write("bad.csv", "0.2,0.4,1,x,0,5,5\n"), MapScope::Any)
            .unwrap_err()
            .to_string();
        assert!(err.contains("row 2"), "{err}");
    }

    /// Every map committed under docs/ reads.
    #[test]
    fn the_committed_maps_read() {
        let docs = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs");
        let mut maps = Vec::new();
        let mut dirs = vec![std::path::PathBuf::from(docs)];
        while let Some(dir) = dirs.pop() {
            for entry in std::fs::read_dir(&dir).unwrap() {
                let path = entry.unwrap().path();
                if path.is_dir() {
                    dirs.push(path);
                } else if path.file_name().is_some_and(|n| n == "map.csv") {
                    maps.push(path);
                }
            }
        }
        assert!(maps.len() >= 10, "{maps:?}");
        for map in &maps {
            let points = read_hri_map(map, MapScope::Any).unwrap_or_else(|e| panic!("{e}"));
            assert!(!points.is_empty());
        }
    }
}
