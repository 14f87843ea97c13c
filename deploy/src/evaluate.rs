//! `deploy eval`: the paper's evaluation from a checked [`EvalConfig`], written out as tables
//! (results.md, results.csv, episodes.csv) and plots.

use crate::{
    Case, DeployError, EvalPlan, FeedConfig, MapScope, Policy, WeightsFeed, boundary_starts,
    oracle_position, paper_starts, phase_scores, pilot_route, plots, random_weights, read_hri_map,
    read_weights, summarize, table_csv, table_markdown,
};
use pedreg_proto::NetConfig;
use pedreg_sim::{Calibration, Pilot, SimConfig};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

/// The paper's image side (its Fig. 3: 200 × 200), for an evaluation that names no size and
/// loads no network.
const PAPER_RESOLUTION: u32 = 200;

/// A baseline policy the evaluation can run besides the networks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Baseline {
    /// No robot in the scene.
    None,
    /// A robot moving at random.
    Random,
    /// The best fixed position of the HRI map (needs a map).
    Oracle,
    /// A robot driving to the HRI map's best pair of neighbouring cells by the path the map
    /// says costs least, then moving between them (needs a map): what a moving robot can get.
    Pilot,
}

/// Where a network policy's weights come from: `checkpoint:FILE`, `learner:ADDR` or
/// `untrained[:SEED]` on the command line.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PolicySource {
    Checkpoint(PathBuf),
    Learner(String),
    Untrained { seed: u64 },
}

impl std::str::FromStr for PolicySource {
    type Err = String;
    fn from_str(spec: &str) -> Result<Self, Self::Err> {
        let (kind, arg) = spec.split_once(':').unwrap_or((spec, ""));
        match kind {
            "checkpoint" => Ok(Self::Checkpoint(arg.into())),
            "learner" => Ok(Self::Learner(arg.into())),
            "untrained" if arg.is_empty() => Ok(Self::Untrained { seed: 0 }),
            "untrained" => arg
                .parse()
                .map(|seed| Self::Untrained { seed })
                .map_err(|_| "untrained:SEED needs a number".into()),
            _ => Err(format!(
                "{spec:?}: use checkpoint:FILE, learner:ADDR or untrained[:SEED]"
            )),
        }
    }
}

/// An HRI map from `sim hri-map`: `RATIO=FILE`, `case3=FILE`, or `FILE` (serving every case).
#[derive(Debug, Clone, PartialEq)]
pub struct HriMapSource {
    pub scope: MapScope,
    pub path: PathBuf,
}

impl std::str::FromStr for HriMapSource {
    type Err = String;
    fn from_str(spec: &str) -> Result<Self, Self::Err> {
        Ok(match spec.split_once('=') {
            Some((scope, path)) => Self {
                scope: scope.parse()?,
                path: path.into(),
            },
            None => Self {
                scope: MapScope::Any,
                path: spec.into(),
            },
        })
    }
}

/// Everything `deploy eval` needs, checked before any episode runs.
#[derive(Debug, Clone)]
pub struct EvalConfig {
    pub cases: Vec<Case>,
    pub baselines: Vec<Baseline>,
    /// Robots fixed at these positions, in metres.
    pub fixed: Vec<(f32, f32)>,
    pub hri_maps: Vec<HriMapSource>,
    pub policies: Vec<PolicySource>,
    /// Token and CA certificate for `learner:` policies.
    pub token: Option<String>,
    pub tls_ca: Option<Vec<u8>>,
    /// Runs per (case, policy, start), each with its own seed.
    pub runs: u32,
    /// Shorter episodes: cases 1 and 2 last this long, case 3 1.5 times as long.
    pub seconds: Option<u32>,
    /// Random boundary starts besides the paper's two.
    pub boundary_starts: usize,
    pub seed: u64,
    /// The simulator's image side; `None`: the first checkpoint or learner policy's input size
    /// (the paper's 200 px without one).
    pub resolution: Option<u32>,
    /// Every HRI map must have been made with this calibration.
    pub calibration: Calibration,
    /// Where results.md, results.csv, episodes.csv and the plots go.
    pub out: PathBuf,
    pub plots: bool,
    /// Also every decision of the network policies: decisions.csv, decision-cells.csv and (with
    /// `plots`) a map of the usual move per cell.
    pub decisions: bool,
}

impl EvalConfig {
    /// The plan: the policies (with the oracle's positions read from the maps and network
    /// weights loaded), the starts and the simulator. Notices go to `notes`.
    pub fn plan(&self, notes: &mut dyn Write) -> Result<EvalPlan, DeployError> {
        let mut policies = Vec::new();
        for baseline in &self.baselines {
            match baseline {
                Baseline::None => policies.push(Policy::NoRobot),
                Baseline::Random => policies.push(Policy::Random),
                Baseline::Oracle | Baseline::Pilot => {}
            }
        }
        policies.extend(self.fixed.iter().map(|&(x, y)| Policy::Fixed { x, y }));
        let mut oracle = HashMap::new();
        let mut pilot = HashMap::new();
        let wants = |b: Baseline| self.baselines.contains(&b);
        if wants(Baseline::Oracle) || wants(Baseline::Pilot) {
            let mut points = Vec::new();
            for map in &self.hri_maps {
                check_map_calibration(&map.path, self.calibration)?;
                points.extend(read_hri_map(&map.path, map.scope)?);
            }
            if points.is_empty() {
                note(
                    notes,
                    format_args!("no --hri-map given: the oracle and pilot baselines are left out"),
                )?;
            } else {
                let case3_map = points.iter().any(|p| p.scope == MapScope::Case3);
                for &case in &self.cases {
                    if wants(Baseline::Oracle) {
                        let pos = oracle_position(&points, case)?;
                        let from = match case {
                            Case::Three if case3_map => " (the case-3 map's best)",
                            Case::Three => {
                                " (the 5:1 and 1:11 maps weighted by time; no case3= map)"
                            }
                            _ => "",
                        };
                        note(
                            notes,
                            format_args!(
                                "oracle for {case}: fixed at [{}, {}]{from}",
                                pos.0, pos.1
                            ),
                        )?;
                        oracle.insert(case, pos);
                    }
                    if wants(Baseline::Pilot) {
                        let phases = phase_scores(&points, case)?;
                        let pilots = phases
                            .iter()
                            .map(|scores| Pilot::new(scores))
                            .collect::<Option<Vec<_>>>()
                            .ok_or_else(|| {
                                DeployError::Eval(format!(
                                    "the pilot for {case}: its map has no robot grid position"
                                ))
                            })?;
                        note(
                            notes,
                            format_args!("pilot for {case}: {}", pilot_route(&pilots)),
                        )?;
                        pilot.insert(case, pilots);
                    }
                }
                if wants(Baseline::Oracle) {
                    policies.push(Policy::Oracle);
                }
                if wants(Baseline::Pilot) {
                    policies.push(Policy::Pilot);
                }
            }
        }
        let mut networks = Vec::new();
        for source in &self.policies {
            networks.push(self.load_weights(source)?);
        }
        // Unless --resolution says it, the networks' input size: a checkpoint names its own.
        let resolution = self
            .resolution
            .or_else(|| {
                networks
                    .iter()
                    .flatten()
                    .map(|(_, w)| w.config().input_size)
                    .next()
            })
            .unwrap_or(PAPER_RESOLUTION);
        for (source, loaded) in self.policies.iter().zip(networks) {
            let (name, weights) = match (source, loaded) {
                (_, Some(loaded)) => loaded,
                (PolicySource::Untrained { seed }, None) => (
                    format!("untrained network (seed {seed})"),
                    random_weights(NetConfig::paper(resolution), *seed)?,
                ),
                (_, None) => unreachable!("load_weights loads every source but untrained"),
            };
            policies.push(Policy::Network {
                name,
                weights: Arc::new(weights),
            });
        }
        let mut starts = paper_starts();
        starts.extend(boundary_starts(self.boundary_starts, self.seed));
        let plan = EvalPlan {
            cases: self.cases.clone(),
            policies,
            starts,
            runs: self.runs,
            seconds: self.seconds,
            seed: self.seed,
            sim: SimConfig {
                params: self.calibration.params(),
                resolution,
            },
            oracle,
            pilot,
        };
        plan.validate()?;
        Ok(plan)
    }

    /// A checkpoint's or a learner's weights with the policy's name; `None` for an untrained
    /// network, made once the resolution is known.
    fn load_weights(
        &self,
        source: &PolicySource,
    ) -> Result<Option<(String, crate::Weights)>, DeployError> {
        Ok(match source {
            PolicySource::Checkpoint(path) => {
                let blob = std::fs::read(path).map_err(|e| DeployError::io(path, e))?;
                let stem = path.file_stem().map_or_else(
                    || path.display().to_string(),
                    |s| s.to_string_lossy().into_owned(),
                );
                Some((format!("network {stem}"), read_weights(&blob, None)?))
            }
            PolicySource::Learner(addr) => {
                let feed = FeedConfig::new(addr.clone(), self.token.clone())
                    .with_tls_ca(self.tls_ca.clone());
                let (weights, version) = fetch_once(feed)?;
                Some((format!("network learner v{version}"), weights))
            }
            PolicySource::Untrained { .. } => None,
        })
    }

    /// Writes results.md, results.csv, episodes.csv, (unless turned off) the plots and (when
    /// asked) the decisions; returns the Markdown table.
    pub fn write_results(
        &self,
        plan: &EvalPlan,
        episodes: &[crate::Episode],
    ) -> Result<String, DeployError> {
        let out = &self.out;
        std::fs::create_dir_all(out).map_err(|e| DeployError::io(out, e))?;
        let write = |name: &str, text: &str| crate::seeds::write_text(out, name, text);
        let rows = summarize(plan, episodes);
        let md = format!(
            "Simulator calibration: {}\n\n{}",
            self.calibration,
            table_markdown(&rows)
        );
        write("results.md", &md)?;
        write("results.csv", &table_csv(&rows))?;
        write("episodes.csv", &crate::episodes_csv(plan, episodes))?;
        if self.plots {
            plots::write_plots(plan, episodes, &rows, out)?;
        }
        if self.decisions {
            crate::decisions::write_decisions(plan, episodes, out, self.plots)?;
        }
        Ok(md)
    }
}

fn note(notes: &mut dyn Write, text: std::fmt::Arguments<'_>) -> Result<(), DeployError> {
    writeln!(notes, "{text}").map_err(DeployError::Output)
}

/// The newest weights of a learner, waiting at most a minute.
fn fetch_once(feed: FeedConfig) -> Result<(crate::Weights, u64), DeployError> {
    let addr = feed.addr.clone();
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(DeployError::Runtime)?;
    runtime.block_on(async {
        let mut feed = WeightsFeed::spawn(feed);
        let got = tokio::time::timeout(Duration::from_secs(60), feed.wait_for_version(0))
            .await
            .map_err(|_| DeployError::NoWeights {
                addr,
                seconds: 60,
                feed: format!("{:?}", feed.status()),
            })?;
        Ok((read_weights(&got.blob, got.network.as_ref())?, got.version))
    })
}

/// Refuses an HRI map made with another calibration than the evaluation's: its oracle would be
/// another simulator's. The map's `meta.txt` names it; maps older than the names have none and
/// were made with `geodesic-v3`. A map made with `--set` overrides is another simulator too.
pub fn check_map_calibration(map: &Path, calibration: Calibration) -> Result<(), DeployError> {
    let meta = map.with_file_name("meta.txt");
    let Ok(text) = std::fs::read_to_string(&meta) else {
        return Ok(());
    };
    let made_with = pedreg_sim::HriRow::meta_value(&text, "calibration")
        .unwrap_or(Calibration::GeodesicV3.name());
    if made_with != calibration.name() {
        return Err(DeployError::Eval(format!(
            "--hri-map {} was made with calibration {made_with} ({}), but this evaluation runs {calibration}; pass --calibration {made_with} or a map of {calibration}",
            map.display(),
            meta.display()
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_map_of_another_calibration_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let map = dir.path().join("map.csv");
        // No meta.txt: nothing to check against.
        check_map_calibration(&map, Calibration::ClosedV2).unwrap();
        // A map from before the names: geodesic-v3.
        std::fs::write(dir.path().join("meta.txt"), "ratio 2:1\nseconds 400\n").unwrap();
        check_map_calibration(&map, Calibration::GeodesicV3).unwrap();
        let e = check_map_calibration(&map, Calibration::ClosedV2)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("geodesic-v3") && e.contains("--calibration geodesic-v3"),
            "{e}"
        );
        std::fs::write(
            dir.path().join("meta.txt"),
            "calibration closed-v2 with --set v0=3\nratio 2:1\n",
        )
        .unwrap();
        let e = check_map_calibration(&map, Calibration::ClosedV2)
            .unwrap_err()
            .to_string();
        assert!(e.contains("closed-v2 with --set v0=3"), "{e}");
        std::fs::write(
            dir.path().join("meta.txt"),
            "calibration closed-v2\nratio 2:1\n",
        )
        .unwrap();
        check_map_calibration(&map, Calibration::ClosedV2).unwrap();
        assert!(check_map_calibration(&map, Calibration::GeodesicV3).is_err());
    }

    /// An evaluation of only this checkpoint and an untrained network, no baselines.
    fn config(checkpoint: &Path, resolution: Option<u32>) -> EvalConfig {
        EvalConfig {
            cases: vec![Case::Two],
            baselines: Vec::new(),
            fixed: Vec::new(),
            hri_maps: Vec::new(),
            policies: vec![
                PolicySource::Checkpoint(checkpoint.to_owned()),
                PolicySource::Untrained { seed: 1 },
            ],
            token: None,
            tls_ca: None,
            runs: 1,
            seconds: None,
            boundary_starts: 0,
            seed: 0,
            resolution,
            calibration: Calibration::default(),
            out: PathBuf::from("unused"),
            plots: false,
            decisions: false,
        }
    }

    #[test]
    fn the_resolution_follows_the_checkpoint_unless_given() {
        let dir = tempfile::tempdir().unwrap();
        let ckpt = dir.path().join("net.safetensors");
        std::fs::write(
            &ckpt,
            random_weights(NetConfig::paper(64), 7)
                .unwrap()
                .to_safetensors(),
        )
        .unwrap();
        let plan = config(&ckpt, None).plan(&mut Vec::new()).unwrap();
        assert_eq!(plan.sim.resolution, 64);
        // The untrained network is made at the checkpoint's size, so both can play.
        for policy in &plan.policies {
            let Policy::Network { weights, .. } = policy else {
                panic!("only networks were asked for")
            };
            assert_eq!(weights.config().input_size, 64);
        }
        let e = config(&ckpt, Some(84))
            .plan(&mut Vec::new())
            .unwrap_err()
            .to_string();
        assert!(e.contains("64 px") && e.contains("--resolution 64"), "{e}");
        let mut untrained = config(&ckpt, None);
        untrained.policies.remove(0);
        let plan = untrained.plan(&mut Vec::new()).unwrap();
        assert_eq!(plan.sim.resolution, PAPER_RESOLUTION);
    }

    #[test]
    fn policy_and_map_specs_parse() {
        assert_eq!(
            "untrained:3".parse::<PolicySource>(),
            Ok(PolicySource::Untrained { seed: 3 })
        );
        assert_eq!(
            "checkpoint:a/b.safetensors".parse::<PolicySource>(),
            Ok(PolicySource::Checkpoint("a/b.safetensors".into()))
        );
        assert!("bogus".parse::<PolicySource>().is_err());
        let map: HriMapSource = "2:1=m.csv".parse().unwrap();
        assert_eq!(map.path, PathBuf::from("m.csv"));
        assert_eq!(
            map.scope,
            MapScope::Ratio(pedreg_sim::Ratio::new(2, 1).unwrap())
        );
        let case3: HriMapSource = "case3=c.csv".parse().unwrap();
        assert_eq!(case3.scope, MapScope::Case3);
        assert_eq!(
            "m.csv".parse::<HriMapSource>().unwrap().scope,
            MapScope::Any
        );
        assert!("3:=m.csv".parse::<HriMapSource>().is_err());
    }
}
