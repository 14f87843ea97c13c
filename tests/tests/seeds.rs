//! `scripts/seeds.sh` end to end, as a study runs it: one seed with a one-minute budget is
//! trained (the learner stops itself and evaluates its final weights), evaluated by `deploy
//! eval` and reported; run again, the study resumes without training anything; with other
//! settings it refuses to mix them into the same study; `scripts/two-crowds.sh` replays it on
//! other crowds and pools both (`deploy pool-results`). Debug binaries, case 2 only, one run per
//! start, 150 s episodes (the oracle gains 5% by then, against about 1% at 60 s): what is tested
//! is the script's pipeline, not the policy.

use pedreg_tests::{binary, free_port, workspace_root};
use std::path::Path;
use std::process::{Command, Output};

/// The learner's own evaluation: case 2, one run per start, 150 s episodes; and weight
/// averaging from the first update, so that the final evaluation plays θ's average.
const SMALL_EVALUATION: [&str; 5] = [
    "evaluation.cases=[2]",
    "evaluation.runs=1",
    "evaluation.seconds=150",
    "train.average_from=1",
    "train.average_every=20",
];

/// `scripts/seeds.sh NAME 1 MINUTES` with small evaluations, its studies under `studies`, its
/// seed `first` (PEDREG_FIRST_SEED).
fn seeds(bin: &Path, studies: &Path, minutes: &str, first: &str) -> Output {
    let port = free_port();
    // Part of the study's recorded configuration, so the same in every run of one test.
    let shm = format!(
        "replay_source.shm_service=pedreg-seeds-test-{}",
        std::process::id()
    );
    Command::new("timeout")
        // A guard only.
        .args(["900", "scripts/seeds.sh", "study", "1", minutes])
        .args(["--prometheus", "", "--set", &shm])
        .args(SMALL_EVALUATION.iter().flat_map(|key| ["--set", key]))
        .current_dir(workspace_root())
        .env("PEDREG_BIN", bin)
        .env("PEDREG_SEEDS_DIR", studies)
        .env("PEDREG_LISTEN", format!("127.0.0.1:{port}"))
        .env("PEDREG_EVAL_CASES", "2")
        .env("PEDREG_EVAL_RUNS", "1")
        .env("PEDREG_BOUNDARY_STARTS", "0")
        .env("PEDREG_EVAL_SECONDS", "150")
        .env("PEDREG_FIRST_SEED", first)
        .env("RUST_LOG", "warn")
        .output()
        .expect("scripts/seeds.sh runs")
}

fn text(output: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    )
}

fn checkpoints(seed: &Path) -> usize {
    std::fs::read_dir(seed.join("checkpoints"))
        .map(|dir| dir.count())
        .unwrap_or(0)
}

#[test]
fn a_study_trains_evaluates_and_reports_each_seed_then_resumes_without_retraining() {
    let learner = binary("pedreg-learner", "learner");
    binary("pedreg-actor", "actor");
    binary("pedreg-deploy", "deploy");
    let bin = learner.parent().expect("binaries' folder");
    let studies = tempfile::tempdir().expect("temp dir");
    let study = studies.path().join("study");
    let seed = study.join("seed-0");

    let first = seeds(bin, studies.path(), "1", "0");
    assert!(first.status.success(), "seeds.sh failed:\n{}", text(&first));
    // The budget is the wall time; the learner's own shutdown (final evaluation, checkpoint)
    // does not count against it.
    let trained = std::fs::read_to_string(seed.join("seconds-trained")).expect("seconds-trained");
    assert_eq!(trained.trim(), "60", "{}", text(&first));
    let probe: f64 = std::fs::read_to_string(seed.join("machine.txt"))
        .expect("machine.txt")
        .trim()
        .parse()
        .expect("the machine probe is updates/s");
    assert!(probe > 0.0, "machine probe {probe}");
    let other: f64 = std::fs::read_to_string(seed.join("machine-other.txt"))
        .expect("machine-other.txt")
        .trim()
        .parse()
        .expect("other work during the probe is a percentage");
    assert!((0.0..=100.0).contains(&other), "other work {other}%");
    // No in-training evaluation falls in one minute (every 5): the final weights' evaluation
    // is what best.json records; deploy eval played the last checkpoint's average.
    let best: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(seed.join("best.json")).expect("best.json"))
            .expect("best.json is JSON");
    let weights = best["weights"].as_str().expect("best.json names weights");
    assert!(
        Path::new(weights).is_file() || workspace_root().join(weights).is_file(),
        "{weights}"
    );
    assert!(best["updates"].as_u64().expect("updates") > 0, "{best}");
    // What the final evaluation played is θ's average, as the last checkpoint keeps it.
    let last = std::fs::read_dir(seed.join("checkpoints"))
        .expect("checkpoints")
        .map(|e| e.expect("entry").path())
        .max()
        .expect("a checkpoint");
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(last.join("state.json")).unwrap()).unwrap();
    assert!(
        state["counters"]["average_samples"].as_u64() > Some(0),
        "{state}"
    );
    let played = std::fs::read(workspace_root().join(weights))
        .or_else(|_| std::fs::read(weights))
        .expect("the evaluated weights");
    let average = std::fs::read(last.join("average.safetensors")).expect("average.safetensors");
    assert!(played == average, "the final evaluation played the average");
    // ... and says so, in best.json and in each of its metrics.jsonl records.
    assert_eq!(best["policy"], "average", "{best}");
    let metrics = std::fs::read_to_string(seed.join("metrics.jsonl")).expect("metrics.jsonl");
    let evaluations: Vec<serde_json::Value> = metrics
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["event"] == "evaluation")
        .collect();
    assert!(!evaluations.is_empty(), "no evaluation record");
    assert!(
        evaluations.iter().all(|v| v["policy"] == "average"),
        "{evaluations:?}"
    );
    let evaluated = format!("evaluating {}", last.join("average.safetensors").display());
    assert!(text(&first).contains(&evaluated), "{}", text(&first));
    let results = std::fs::read_to_string(seed.join("eval/results.csv")).expect("results.csv");
    let policy_rows = results
        .lines()
        .filter(|l| l.starts_with("2,network"))
        .count();
    assert_eq!(
        policy_rows, 2,
        "case 2 from the paper's two starts:\n{results}"
    );
    for file in ["report.md", "report.csv", "report.png", "time-to-90.png"] {
        assert!(study.join("report").join(file).is_file(), "report/{file}");
    }
    let settings = std::fs::read_to_string(study.join("README.txt")).expect("README.txt");
    assert!(
        settings.contains("PEDREG_EVAL_SECONDS: 150") && settings.contains("minutes per seed: 1"),
        "the study records its settings:\n{settings}"
    );
    let report = std::fs::read_to_string(study.join("report/report.csv")).expect("report.csv");
    assert!(report.lines().count() >= 3, "a row per start:\n{report}");
    // The report's training table gives the minute the evaluations started playing the average.
    let first_average = evaluations[0]["minutes"].as_f64().expect("minutes");
    let md = std::fs::read_to_string(study.join("report/report.md")).expect("report.md");
    let row = md
        .lines()
        .find(|l| l.starts_with("| seed-0 |") && l.matches('|').count() == 9)
        .unwrap_or_else(|| panic!("no training row for seed-0:\n{md}"));
    assert!(row.ends_with(&format!(" {first_average:.1} |")), "{row}");

    // Run again: the seed is done, only the report is rewritten.
    let saved = checkpoints(&seed);
    let again = seeds(bin, studies.path(), "1", "0");
    assert!(again.status.success(), "{}", text(&again));
    assert!(
        text(&again).contains("seed 0 already evaluated"),
        "{}",
        text(&again)
    );
    assert_eq!(checkpoints(&seed), saved, "nothing retrained");
    assert_eq!(
        std::fs::read_to_string(seed.join("seconds-trained")).unwrap(),
        trained
    );

    // Other settings under the same name are refused (another budget, or seeds from another
    // first one), and the study is left as it was.
    for (minutes, first) in [("2", "0"), ("1", "1")] {
        let other = seeds(bin, studies.path(), minutes, first);
        assert_eq!(other.status.code(), Some(2), "{}", text(&other));
        assert!(
            text(&other).contains("was started with other settings"),
            "{}",
            text(&other)
        );
    }
    assert!(!study.join("seed-1").exists(), "nothing trained");
    assert_eq!(checkpoints(&seed), saved);

    // The same weights on other crowds (evaluation seed 7), pooled with the study's evaluation
    // by scripts/two-crowds.sh: every row then has both evaluations' episodes; run again, the
    // replay is kept; the study's own crowds, or its evaluation twice, are refused.
    let two_crowds = |replay: &str| {
        Command::new("scripts/two-crowds.sh")
            .arg("study")
            .current_dir(workspace_root())
            .env("PEDREG_BIN", bin)
            .env("PEDREG_SEEDS_DIR", studies.path())
            .env("PEDREG_REPLAY_SEED", replay)
            .output()
            .expect("scripts/two-crowds.sh runs")
    };
    let both = two_crowds("7");
    assert!(both.status.success(), "{}", text(&both));
    let pooled = study.join("two-crowds");
    let table = std::fs::read_to_string(pooled.join("seed-0/eval/results.md")).expect("results.md");
    let rows: Vec<&str> = table.lines().filter(|l| l.starts_with("| 2 |")).collect();
    assert_eq!(rows.len(), 4, "no robot, the oracle, two starts:\n{table}");
    for row in rows {
        assert_eq!(row.split('|').nth(4).map(str::trim), Some("2"), "{row}");
    }
    assert!(pooled.join("report/report.md").is_file(), "{}", text(&both));
    let again = two_crowds("7");
    assert!(again.status.success(), "{}", text(&again));
    assert!(
        text(&again).contains("seed-0 already replayed on seed 7's crowds"),
        "{}",
        text(&again)
    );
    let own = two_crowds("0");
    assert!(!own.status.success(), "{}", text(&own));
    assert!(
        text(&own).contains("scored on seed 0's crowds"),
        "{}",
        text(&own)
    );
    let twice = Command::new(bin.join("deploy"))
        .args(["pool-results", "--out"])
        .arg(studies.path().join("twice"))
        .args([seed.join("eval"), seed.join("eval")])
        .output()
        .expect("deploy runs");
    assert!(!twice.status.success(), "{}", text(&twice));
    assert!(text(&twice).contains("same crowds"), "{}", text(&twice));
}
