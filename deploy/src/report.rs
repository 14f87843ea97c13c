//! The evaluation's results: one row per (case, policy, start) with the mean ± std accumulated
//! outflow and the gain over no robot, as Markdown and CSV, and every episode as CSV.

use crate::{Case, Episode, EvalPlan, Job, Policy};
use pedreg_sim::Pilot;

/// One line of the results table.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub case: Case,
    pub policy: String,
    /// A start label, `—` for policies that do not move, or `N boundary starts`.
    pub start: String,
    pub episodes: usize,
    pub mean: f64,
    pub std: f64,
    pub raw_exits_mean: f64,
    /// Mean over no robot's mean, minus one, in percent (when no robot was evaluated).
    pub gain_percent: Option<f64>,
}

/// How a row over the random boundary starts ends: `10 boundary starts`.
pub(crate) const BOUNDARY_STARTS: &str = " boundary starts";

/// Whether a results.csv row's policy is the no-robot baseline.
pub(crate) fn is_no_robot(policy: &str) -> bool {
    policy == Policy::NoRobot.label()
}

pub(crate) fn mean_std(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = if values.len() > 1 {
        values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (mean, var.sqrt())
}

/// Mean ± sample std of the accumulated outflow per (case, policy, start), plus one row per moving
/// policy over all random boundary starts together.
pub fn summarize(plan: &EvalPlan, episodes: &[Episode]) -> Vec<Row> {
    let mut rows = Vec::new();
    for &case in &plan.cases {
        let of = |pred: &dyn Fn(&Job) -> bool| -> Vec<&Episode> {
            episodes
                .iter()
                .filter(|e| e.job.case == case && pred(&e.job))
                .collect()
        };
        let baseline = plan
            .policies
            .iter()
            .position(|p| matches!(p, Policy::NoRobot))
            .map(|p| {
                let v: Vec<f64> = of(&|j| j.policy == p)
                    .iter()
                    .map(|e| e.accumulated_outflow)
                    .collect();
                mean_std(&v).0
            });
        let mut push = |policy: &Policy, start: String, group: Vec<&Episode>| {
            if group.is_empty() {
                return;
            }
            let values: Vec<f64> = group.iter().map(|e| e.accumulated_outflow).collect();
            let raw: Vec<f64> = group.iter().map(|e| e.raw_exits as f64).collect();
            let (mean, std) = mean_std(&values);
            rows.push(Row {
                case,
                policy: match (policy, plan.oracle.get(&case), plan.pilot.get(&case)) {
                    (Policy::Oracle, Some((x, y)), _) => format!("oracle: fixed [{x}, {y}]"),
                    (Policy::Pilot, _, Some(pilots)) => format!("pilot: {}", pilot_route(pilots)),
                    _ => policy.label(),
                },
                start,
                episodes: group.len(),
                mean,
                std,
                raw_exits_mean: mean_std(&raw).0,
                gain_percent: baseline.map(|b| (mean / b - 1.0) * 100.0),
            });
        };
        for (p, policy) in plan.policies.iter().enumerate() {
            if !policy.moves() {
                push(policy, "—".into(), of(&|j| j.policy == p));
                continue;
            }
            for (s, start) in plan.starts.iter().enumerate().filter(|(_, s)| s.named) {
                push(
                    policy,
                    start.label(),
                    of(&|j| j.policy == p && j.start == Some(s)),
                );
                let _ = start;
            }
            let boundary: Vec<usize> = plan
                .starts
                .iter()
                .enumerate()
                .filter(|(_, s)| !s.named)
                .map(|(i, _)| i)
                .collect();
            if !boundary.is_empty() {
                push(
                    policy,
                    format!("{}{BOUNDARY_STARTS}", boundary.len()),
                    of(&|j| j.policy == p && j.start.is_some_and(|s| boundary.contains(&s))),
                );
            }
        }
    }
    rows
}

/// The table in Markdown.
pub fn table_markdown(rows: &[Row]) -> String {
    let mut out = String::from(
        "| case | policy | start | episodes | accumulated outflow (mean ± std) | raw exits (mean) | gain over no robot |\n\
         | --- | --- | --- | ---: | ---: | ---: | ---: |\n",
    );
    for r in rows {
        let gain = r.gain_percent.map_or("—".into(), |g| format!("{g:+.2}%"));
        out.push_str(&format!(
            "| {} | {} | {} | {} | {:.1} ± {:.1} | {:.1} | {} |\n",
            r.case.number(),
            r.policy,
            r.start,
            r.episodes,
            r.mean,
            r.std,
            r.raw_exits_mean,
            gain
        ));
    }
    out
}

/// One line of results.csv.
#[derive(serde::Serialize)]
struct ResultRecord<'a> {
    case: u8,
    policy: &'a str,
    start: &'a str,
    episodes: usize,
    #[serde(serialize_with = "decimals3")]
    mean_accumulated_outflow: f64,
    #[serde(serialize_with = "decimals3")]
    std_accumulated_outflow: f64,
    #[serde(serialize_with = "decimals3")]
    mean_raw_exits: f64,
    /// Empty when the no-robot baseline was not evaluated.
    #[serde(serialize_with = "optional_decimals3")]
    gain_percent: Option<f64>,
}

/// One line of episodes.csv.
#[derive(serde::Serialize)]
struct EpisodeRecord<'a> {
    case: u8,
    policy: &'a str,
    /// The start's label, `-` for policies that do not move.
    start: &'a str,
    run: u32,
    seed: u64,
    #[serde(serialize_with = "decimals3")]
    accumulated_outflow: f64,
    raw_exits: u64,
    /// Where a moving robot ended (empty for the others).
    #[serde(serialize_with = "optional_decimals2")]
    end_x: Option<f32>,
    #[serde(serialize_with = "optional_decimals2")]
    end_y: Option<f32>,
    /// The second from which it stayed within `SETTLED_RADIUS` of its end: a late one says the
    /// way there cost the gain, an early one that the place did.
    settled_s: Option<usize>,
}

/// How near its end a robot counts as settled: the region a learned policy roams once it is
/// there (the paper's four moves have no "stay"; the shipped policy strays 0.5 m and more around
/// the merge to the end), and a third of the way between the 2:1 map's left-wall plateau and the
/// merge.
const SETTLED_RADIUS: f32 = 1.0;

/// The end of a track (one position per decision, one decision per second) and the second from
/// which every later position lies within `SETTLED_RADIUS` of it; `None` for an empty track.
fn settled(track: &[(f32, f32)]) -> Option<((f32, f32), usize)> {
    let &end = track.last()?;
    let near = |&(x, y): &(f32, f32)| (x - end.0).hypot(y - end.1) <= SETTLED_RADIUS;
    let away = track.iter().rposition(|p| !near(p)).map_or(0, |k| k + 1);
    // Position k is where the robot stands after decision k, at second k + 1.
    Some((end, away + 1))
}

fn decimals3<S: serde::Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
    s.collect_str(&format_args!("{v:.3}"))
}

fn optional_decimals3<S: serde::Serializer>(v: &Option<f64>, s: S) -> Result<S::Ok, S::Error> {
    match v {
        Some(v) => decimals3(v, s),
        None => s.serialize_str(""),
    }
}

fn optional_decimals2<S: serde::Serializer>(v: &Option<f32>, s: S) -> Result<S::Ok, S::Error> {
    match v {
        Some(v) => s.collect_str(&format_args!("{v:.2}")),
        None => s.serialize_str(""),
    }
}

/// One line of results.csv as read back (the report over seeds, the learner's evaluation).
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
pub struct ResultLine {
    pub case: u8,
    pub policy: String,
    pub start: String,
    pub episodes: usize,
    pub mean_accumulated_outflow: f64,
    pub std_accumulated_outflow: f64,
    pub mean_raw_exits: f64,
    /// `None` when the no-robot baseline was not evaluated.
    pub gain_percent: Option<f64>,
}

/// Reads a results.csv that `deploy eval` wrote.
pub fn read_results_csv(path: &std::path::Path) -> Result<Vec<ResultLine>, crate::DeployError> {
    let bad = |e: csv::Error| {
        crate::DeployError::Eval(format!(
            "{} is not a results.csv of deploy eval: {e}",
            path.display()
        ))
    };
    let mut reader = csv::Reader::from_path(path).map_err(bad)?;
    reader.deserialize().collect::<Result<_, _>>().map_err(bad)
}

/// The network's gain beside the oracle's, for one case and start of one evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct OracleShare {
    pub case: u32,
    /// As the results name it: `[0.4, 2]`, `10 boundary starts`, ...
    pub start: String,
    /// The network's gain over no robot, %.
    pub gain: f64,
    /// The oracle's gain over no robot on the same crowds, %.
    pub oracle_gain: f64,
}

impl OracleShare {
    /// The network's gain as % of the oracle's, where the oracle gains anything.
    pub fn percent_of_oracle(&self) -> Option<f64> {
        (self.oracle_gain > 0.0).then(|| 100.0 * self.gain / self.oracle_gain)
    }
}

/// Each network row of a results.csv with its case's oracle gain: what the learner's evaluation
/// and the report over seeds read. Refused when a case lacks its no-robot or oracle row.
pub fn oracle_shares(path: &std::path::Path) -> Result<Vec<OracleShare>, crate::DeployError> {
    let rows = read_results_csv(path)?;
    shares(&rows, &rows, |case| {
        format!(
            "{}: case {case} has no no-robot or oracle row; evaluate with --baselines none,oracle and --hri-map",
            path.display()
        )
    })
}

/// `oracle_shares` for the network rows of `network` (a results.csv played without baselines)
/// against the no-robot and oracle rows of `baselines`, an earlier results.csv on the same crowds
/// (the same seed, runs and episode length): the crowd of (case, run) is the same for every policy.
pub fn oracle_shares_against(
    baselines: &std::path::Path,
    network: &std::path::Path,
) -> Result<Vec<OracleShare>, crate::DeployError> {
    shares(
        &read_results_csv(baselines)?,
        &read_results_csv(network)?,
        |case| {
            format!(
                "{}: case {case} has no no-robot or oracle row to compare {} with",
                baselines.display(),
                network.display()
            )
        },
    )
}

/// The network rows of `network`, each with its gain over the no-robot row of `baselines` and
/// the oracle's gain there; `missing` says what is wrong when a case lacks either row.
fn shares(
    baselines: &[ResultLine],
    network: &[ResultLine],
    missing: impl Fn(u8) -> String,
) -> Result<Vec<OracleShare>, crate::DeployError> {
    let find = |case: u8, policy: &dyn Fn(&str) -> bool| {
        baselines
            .iter()
            .find(|r| r.case == case && policy(&r.policy))
    };
    network
        .iter()
        .filter(|r| r.policy.starts_with("network"))
        .map(|r| {
            let none = find(r.case, &is_no_robot);
            let oracle = find(r.case, &|p| p.starts_with("oracle")).and_then(|o| o.gain_percent);
            match (none, oracle) {
                (Some(none), Some(oracle_gain)) => Ok(OracleShare {
                    case: u32::from(r.case),
                    start: r.start.clone(),
                    // The formula of the table's gain column (`(mean / b - 1.0) * 100.0`).
                    gain: (r.mean_accumulated_outflow / none.mean_accumulated_outflow - 1.0)
                        * 100.0,
                    oracle_gain,
                }),
                _ => Err(crate::DeployError::Eval(missing(r.case))),
            }
        })
        .collect()
}

/// Records as CSV text with a header line (fields quoted where CSV needs it).
fn to_csv<T: serde::Serialize>(records: impl IntoIterator<Item = T>) -> String {
    let mut w = csv::Writer::from_writer(Vec::new());
    for record in records {
        w.serialize(record)
            .expect("serialising into memory cannot fail");
    }
    String::from_utf8(w.into_inner().expect("writing into memory cannot fail"))
        .expect("the records are text")
}

/// Every episode as CSV (one header line): case, policy, start, run, seed, the outcome and, for
/// moving robots, where the robot ended and from which second it stayed there.
pub fn episodes_csv(plan: &EvalPlan, episodes: &[Episode]) -> String {
    let labels: Vec<(String, String)> = episodes
        .iter()
        .map(|e| {
            let start = e.job.start.map_or("-".into(), |s| plan.starts[s].label());
            (plan.policies[e.job.policy].label(), start)
        })
        .collect();
    to_csv(episodes.iter().zip(&labels).map(|(e, (policy, start))| {
        let moving = plan.policies[e.job.policy].moves();
        let settled = settled(&e.track).filter(|_| moving);
        EpisodeRecord {
            case: e.job.case.number(),
            policy,
            start,
            run: e.job.run,
            seed: e.job.seed,
            accumulated_outflow: e.accumulated_outflow,
            raw_exits: e.raw_exits,
            end_x: settled.map(|((x, _), _)| x),
            end_y: settled.map(|((_, y), _)| y),
            settled_s: settled.map(|(_, s)| s),
        }
    }))
}

/// The table as CSV (one header line).
pub fn table_csv(rows: &[Row]) -> String {
    to_csv(rows.iter().map(|r| ResultRecord {
        case: r.case.number(),
        policy: &r.policy,
        start: &r.start,
        episodes: r.episodes,
        mean_accumulated_outflow: r.mean,
        std_accumulated_outflow: r.std,
        mean_raw_exits: r.raw_exits_mean,
        gain_percent: r.gain_percent,
    }))
}

/// The pairs a phase-by-phase pilot moves between, as tables and notes print them: "between
/// [x, y] and [x, y]", then ", then [x, y] and [x, y]" per later phase.
pub fn pilot_route(pilots: &[Pilot]) -> String {
    let pairs: Vec<String> = pilots
        .iter()
        .map(|p| {
            let [(ax, ay), (bx, by)] = p.pair;
            format!("[{ax}, {ay}] and [{bx}, {by}]")
        })
        .collect();
    format!("between {}", pairs.join(", then "))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_track_settles_where_it_stays_within_the_radius_of_its_end() {
        assert_eq!(settled(&[]), None);
        // Two seconds on the way, then within 1 m of the end from second 3 on.
        let track = [(0.4, 0.8), (0.4, 1.4), (0.6, 2.6), (1.4, 2.6), (0.6, 2.6)];
        assert_eq!(settled(&track), Some(((0.6, 2.6), 3)));
        // Leaving and coming back counts from the return.
        let track = [(0.6, 2.6), (1.8, 2.6), (0.6, 2.6)];
        assert_eq!(settled(&track), Some(((0.6, 2.6), 3)));
        assert_eq!(settled(&[(1.0, 1.0); 4]), Some(((1.0, 1.0), 1)));
    }

    #[test]
    fn episodes_csv_leaves_the_end_empty_for_robots_that_do_not_move() {
        let record = |end: Option<((f32, f32), usize)>| EpisodeRecord {
            case: 1,
            policy: "p",
            start: "-",
            run: 0,
            seed: 7,
            accumulated_outflow: 1.0,
            raw_exits: 2,
            end_x: end.map(|((x, _), _)| x),
            end_y: end.map(|((_, y), _)| y),
            settled_s: end.map(|(_, s)| s),
        };
        assert_eq!(
            to_csv([record(settled(&[(0.4, 2.0), (2.6, 3.2)])), record(None)]),
            "case,policy,start,run,seed,accumulated_outflow,raw_exits,end_x,end_y,settled_s\n\
             1,p,-,0,7,1.000,2,2.60,3.20,2\n\
             1,p,-,0,7,1.000,2,,,\n"
        );
    }

    #[test]
    fn summary_statistics_and_gain() {
        assert_eq!(mean_std(&[1.0, 3.0]), (2.0, 2.0f64.sqrt()));
        assert_eq!(mean_std(&[5.0]), (5.0, 0.0));
    }

    #[test]
    fn network_rows_are_compared_with_an_earlier_evaluations_baselines() {
        let dir = tempfile::tempdir().unwrap();
        let head = "case,policy,start,episodes,mean_accumulated_outflow,std_accumulated_outflow,mean_raw_exits,gain_percent\n";
        let baselines = dir.path().join("first.csv");
        std::fs::write(
            &baselines,
            format!("{head}1,no robot,—,2,5000.0,1.0,5000.0,0.0\n1,\"oracle: fixed [2.4, 3.4]\",—,2,5500.0,1.0,5500.0,10.0\n1,network main,\"[0.4, 2]\",2,5100.0,1.0,5100.0,2.0\n"),
        )
        .unwrap();
        let network = dir.path().join("later.csv");
        std::fs::write(
            &network,
            format!("{head}1,network main,\"[0.4, 2]\",2,5250.0,1.0,5250.0,\n2,network main,\"[0.4, 2]\",2,5250.0,1.0,5250.0,\n"),
        )
        .unwrap();
        let e = oracle_shares_against(&baselines, &network)
            .unwrap_err()
            .to_string();
        assert!(e.contains("case 2 has no no-robot or oracle row"), "{e}");
        std::fs::write(
            &network,
            format!("{head}1,network main,\"[0.4, 2]\",2,5250.0,1.0,5250.0,\n"),
        )
        .unwrap();
        let shares = oracle_shares_against(&baselines, &network).unwrap();
        assert_eq!(shares.len(), 1);
        assert!((shares[0].gain - 5.0).abs() < 1e-9, "{:?}", shares[0]);
        let percent = shares[0].percent_of_oracle().unwrap();
        assert!((percent - 50.0).abs() < 1e-9, "{percent}");
    }

    #[test]
    fn results_csv_reads_back_what_it_wrote() {
        let rows = [Row {
            case: Case::One,
            policy: "network main".into(),
            start: "[0.4, 2]".into(),
            episodes: 10,
            mean: 6000.125,
            std: 40.0,
            raw_exits_mean: 6020.0,
            gain_percent: Some(4.675),
        }];
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("results.csv");
        std::fs::write(&path, table_csv(&rows)).unwrap();
        let back = read_results_csv(&path).unwrap();
        assert_eq!((back[0].case, back[0].start.as_str()), (1, "[0.4, 2]"));
        assert_eq!(back[0].gain_percent, Some(4.675));
        std::fs::write(&path, "a,b\n1,2\n").unwrap();
        assert!(read_results_csv(&path).is_err());
    }

    #[test]
    fn results_csv_has_its_header_and_quotes_labels_with_commas() {
        let row = Row {
            case: Case::Two,
            policy: "fixed [0.4, 2]".into(),
            start: "—".into(),
            episodes: 3,
            mean: 1.0,
            std: 0.5,
            raw_exits_mean: 2.25,
            gain_percent: None,
        };
        assert_eq!(
            table_csv(&[row]),
            "case,policy,start,episodes,mean_accumulated_outflow,std_accumulated_outflow,mean_raw_exits,gain_percent\n\
             2,\"fixed [0.4, 2]\",—,3,1.000,0.500,2.250,\n"
        );
    }
}
