//! One policy's results on several evaluations' crowds (`deploy eval` at other `--seed`s) pooled
//! into one table, as if one evaluation had played all their runs: a start's score then rests on
//! 20 runs where each evaluation played 10, and on no one seed's crowds.

use crate::report::{BOUNDARY_STARTS as BOUNDARY, ResultLine, Row, is_no_robot};
use crate::{Case, DeployError};

/// What a results.csv row is pooled by: its case, its policy's label (with the oracle's position)
/// and its start, every "N boundary starts" row one start whatever its N.
type Key = (u8, String, String);

fn key(line: &ResultLine) -> Key {
    let start = if line.start.ends_with(BOUNDARY) {
        BOUNDARY.trim().to_owned()
    } else {
        line.start.clone()
    };
    (line.case, line.policy.clone(), start)
}

/// The rows of `evaluations` (each a results.csv read back, named by where it came from) pooled
/// per case, policy and start: episodes summed, means weighted by them, the standard deviation
/// that of every episode together, the boundary starts counted together, and the gain over no
/// robot recomputed from the pooled means. A case may be in some evaluations only. Refused when
/// two evaluations of a case differ in their policies or starts (another policy, map or
/// `--baselines`), or when two play the same crowds (their no-robot rows are equal: the same
/// `--seed`), which would count those runs twice.
pub fn pool(evaluations: &[(String, Vec<ResultLine>)]) -> Result<Vec<Row>, DeployError> {
    let mut cases: Vec<u8> = Vec::new();
    for (_, lines) in evaluations {
        for line in lines {
            if !cases.contains(&line.case) {
                cases.push(line.case);
            }
        }
    }
    let mut rows = Vec::new();
    for case in cases {
        let mut of_case: Vec<(&str, Vec<&ResultLine>)> = Vec::new();
        for (name, lines) in evaluations {
            let lines: Vec<&ResultLine> = lines.iter().filter(|l| l.case == case).collect();
            if !lines.is_empty() {
                of_case.push((name.as_str(), lines));
            }
        }
        check_alike(case, &of_case)?;
        let (_, first) = &of_case[0];
        let pooled: Vec<Row> = first
            .iter()
            .map(|line| {
                let group: Vec<&ResultLine> = of_case
                    .iter()
                    .filter_map(|(_, lines)| lines.iter().find(|l| key(l) == key(line)).copied())
                    .collect();
                pool_rows(&group)
            })
            .collect::<Result<_, _>>()?;
        let baseline = pooled
            .iter()
            .find(|r| is_no_robot(&r.policy))
            .map(|r| r.mean);
        rows.extend(pooled.into_iter().map(|mut r| {
            r.gain_percent = baseline.map(|b| (r.mean / b - 1.0) * 100.0);
            r
        }));
    }
    Ok(rows)
}

/// Refuses a case whose evaluations differ in their rows or play the same crowds.
fn check_alike(case: u8, of_case: &[(&str, Vec<&ResultLine>)]) -> Result<(), DeployError> {
    let keyed: Vec<(&str, Vec<Key>)> = of_case
        .iter()
        .map(|(name, lines)| {
            let mut keys: Vec<Key> = lines.iter().map(|l| key(l)).collect();
            keys.sort();
            (*name, keys)
        })
        .collect();
    for (name, keys) in &keyed {
        if keys.windows(2).any(|w| w[0] == w[1]) {
            return Err(DeployError::Eval(format!(
                "case {case}: {name} has a row twice; is it the results.csv of one deploy eval?"
            )));
        }
    }
    let (first_name, first_keys) = &keyed[0];
    for (name, these) in &keyed[1..] {
        if these != first_keys {
            let only = |a: &[Key], b: &[Key]| -> Vec<String> {
                a.iter()
                    .filter(|k| !b.contains(k))
                    .map(|(_, p, s)| format!("{p} from {s}"))
                    .collect()
            };
            return Err(DeployError::Eval(format!(
                "case {case}: {first_name} and {name} evaluated different rows ({first_name} only: {:?}; {name} only: {:?}); pool evaluations that differ only in --seed and --runs (the same policy, --baselines, --hri-map and starts)",
                only(first_keys, these),
                only(these, first_keys)
            )));
        }
    }
    let no_robot: Vec<(&str, &ResultLine)> = of_case
        .iter()
        .filter_map(|(name, lines)| Some((*name, *lines.iter().find(|l| is_no_robot(&l.policy))?)))
        .collect();
    for (i, (a, line_a)) in no_robot.iter().enumerate() {
        for (b, line_b) in &no_robot[i + 1..] {
            let same = line_a.episodes == line_b.episodes
                && line_a.mean_accumulated_outflow == line_b.mean_accumulated_outflow
                && line_a.std_accumulated_outflow == line_b.std_accumulated_outflow;
            if same {
                return Err(DeployError::Eval(format!(
                    "case {case}: {a} and {b} played the same crowds (equal no-robot rows: the same --seed?); pooling them would count those runs twice"
                )));
            }
        }
    }
    Ok(())
}

/// One row from the same row of several evaluations (the gain is set by the caller).
fn pool_rows(group: &[&ResultLine]) -> Result<Row, DeployError> {
    let first = group[0];
    let n: usize = group.iter().map(|l| l.episodes).sum();
    let weighted = |f: &dyn Fn(&ResultLine) -> f64| {
        group.iter().map(|l| l.episodes as f64 * f(l)).sum::<f64>() / n as f64
    };
    let mean = weighted(&|l| l.mean_accumulated_outflow);
    // Every episode's squared distance to the pooled mean: its own group's spread plus the
    // distance of the group's mean.
    let squares: f64 = group
        .iter()
        .map(|l| {
            let k = l.episodes as f64;
            (k - 1.0).max(0.0) * l.std_accumulated_outflow.powi(2)
                + k * (l.mean_accumulated_outflow - mean).powi(2)
        })
        .sum();
    let start = if first.start.ends_with(BOUNDARY) {
        let starts: usize = group
            .iter()
            .map(|l| {
                l.start
                    .trim_end_matches(BOUNDARY)
                    .parse::<usize>()
                    .map_err(|_| {
                        DeployError::Eval(format!(
                            "case {}: start {:?} is not \"N boundary starts\"",
                            l.case, l.start
                        ))
                    })
            })
            .sum::<Result<_, _>>()?;
        format!("{starts}{BOUNDARY}")
    } else {
        first.start.clone()
    };
    Ok(Row {
        case: first.case.to_string().parse::<Case>()?,
        policy: first.policy.clone(),
        start,
        episodes: n,
        mean,
        std: if n > 1 {
            (squares / (n as f64 - 1.0)).sqrt()
        } else {
            0.0
        },
        raw_exits_mean: weighted(&|l| l.mean_raw_exits),
        gain_percent: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::mean_std;

    fn line(case: u8, policy: &str, start: &str, values: &[f64]) -> ResultLine {
        let (mean, std) = mean_std(values);
        ResultLine {
            case,
            policy: policy.into(),
            start: start.into(),
            episodes: values.len(),
            mean_accumulated_outflow: mean,
            std_accumulated_outflow: std,
            mean_raw_exits: mean + 30.0,
            gain_percent: None,
        }
    }

    /// One case's evaluation: no robot, the oracle at [2.4, 3.4], the network from a paper start
    /// and from `boundary` boundary starts, each with its own outflows.
    fn evaluation(
        none: &[f64],
        oracle: &[f64],
        network: &[f64],
        boundary: usize,
    ) -> Vec<ResultLine> {
        vec![
            line(1, "no robot", "—", none),
            line(1, "oracle: fixed [2.4, 3.4]", "—", oracle),
            line(1, "network average", "[0.4, 2]", network),
            line(
                1,
                "network average",
                &format!("{boundary} boundary starts"),
                network,
            ),
        ]
    }

    #[test]
    fn pooled_rows_are_those_of_every_episode_together() {
        let (none_a, none_b) = ([5700.0, 5760.0, 5690.0], [5810.0, 5650.0]);
        let (oracle_a, oracle_b) = ([6150.0, 6190.0, 6120.0], [6230.0, 6080.0]);
        let (net_a, net_b) = ([6100.0, 6010.0, 6160.0], [6200.0, 6000.0]);
        let rows = pool(&[
            ("a".into(), evaluation(&none_a, &oracle_a, &net_a, 10)),
            ("b".into(), evaluation(&none_b, &oracle_b, &net_b, 4)),
        ])
        .unwrap();
        let all = |a: &[f64], b: &[f64]| mean_std(&[a, b].concat());
        let (none, _) = all(&none_a, &none_b);
        for (row, (a, b)) in rows.iter().zip([
            (&none_a, &none_b),
            (&oracle_a, &oracle_b),
            (&net_a, &net_b),
            (&net_a, &net_b),
        ]) {
            let (mean, std) = all(a, b);
            assert_eq!(row.episodes, 5);
            assert!((row.mean - mean).abs() < 1e-9, "{row:?}");
            assert!((row.std - std).abs() < 1e-9, "{row:?}");
            assert!((row.raw_exits_mean - (mean + 30.0)).abs() < 1e-9);
            let gain = row.gain_percent.unwrap();
            assert!((gain - (mean / none - 1.0) * 100.0).abs() < 1e-9);
        }
        assert_eq!(rows[0].gain_percent, Some(0.0));
        assert_eq!(rows[2].start, "[0.4, 2]");
        assert_eq!(rows[3].start, "14 boundary starts");
    }

    #[test]
    fn a_case_in_one_evaluation_only_passes_through() {
        let mut other = evaluation(&[5000.0, 5100.0], &[5400.0], &[5300.0], 10);
        for l in &mut other {
            l.case = 2;
        }
        let one = evaluation(&[5700.0, 5760.0], &[6150.0], &[6100.0], 10);
        let rows = pool(&[("a".into(), one.clone()), ("b".into(), other)]).unwrap();
        assert_eq!(rows.len(), 8);
        assert_eq!(rows[2].mean, one[2].mean_accumulated_outflow);
        assert_eq!(rows[7].case, Case::Two);
        let gain = (5300.0 / 5050.0 - 1.0) * 100.0;
        assert!((rows[6].gain_percent.unwrap() - gain).abs() < 1e-9);
    }

    #[test]
    fn evaluations_of_other_maps_or_the_same_crowds_are_refused() {
        let a = evaluation(&[5700.0, 5760.0], &[6150.0, 6190.0], &[6100.0, 6010.0], 10);
        let mut moved = evaluation(&[5810.0, 5650.0], &[6230.0, 6080.0], &[6200.0, 6000.0], 10);
        moved[1].policy = "oracle: fixed [2.6, 3.2]".into();
        let err = pool(&[("a".into(), a.clone()), ("b".into(), moved)]).unwrap_err();
        assert!(
            err.to_string().contains("oracle: fixed [2.6, 3.2]"),
            "{err}"
        );
        let again = pool(&[("a".into(), a.clone()), ("again".into(), a)]).unwrap_err();
        assert!(again.to_string().contains("same crowds"), "{again}");
    }
}
