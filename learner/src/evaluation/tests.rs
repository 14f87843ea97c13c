use super::*;

const RESULTS: &str = "case,policy,start,episodes,mean_accumulated_outflow,std_accumulated_outflow,mean_raw_exits,gain_percent
1,\"no robot\",\"—\",2,5732.0,50.0,5760.0,0.000
1,\"oracle: fixed [2.4, 3.2]\",\"—\",2,6127.5,40.0,6150.0,6.900
1,\"network main\",\"[0.4, 2]\",2,6000.0,40.0,6020.0,4.675
1,\"network main\",\"[3.4, 7.4]\",2,5700.0,40.0,5720.0,-0.558
2,\"no robot\",\"—\",2,5734.0,50.0,5760.0,0.000
2,\"oracle: fixed [2.4, 3.2]\",\"—\",2,5734.0,50.0,5760.0,0.000
2,\"network main\",\"[0.4, 2]\",2,5700.0,40.0,5720.0,-0.593
";

#[test]
fn results_become_percent_of_the_oracle() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("results.csv");
    std::fs::write(&path, RESULTS).unwrap();
    let r = read_results(&path).unwrap();
    assert_eq!(r.len(), 3);
    assert_eq!((r[0].case, r[0].start.as_str()), (1, "[0.4, 2]"));
    // 6000 / 5732 - 1 = 4.6755% of the oracle's 6.9%.
    assert!((r[0].percent_of_oracle().unwrap() - 67.761).abs() < 0.001);
    assert_eq!(r[2].percent_of_oracle(), None, "an oracle without gain");
    assert_eq!(
        summary(&r, 1200),
        "case 1 68% / -8%, case 2 -0.6% gain of the oracle (at 1200 updates)"
    );
    let line = record(&r[0], 1200, Policy::Average, 5.0);
    assert_eq!(line["event"], "evaluation");
    assert_eq!(line["policy"], "average");
    assert_eq!(line["percent_of_oracle"], 67.8);
}

/// An evaluator every 60 s of `deploy` into `run/evaluations`, last started at `last`.
fn test_evaluator(run: &Path, deploy: PathBuf, last: Instant) -> Evaluator {
    Evaluator {
        config: EvaluationConfig {
            every_s: 60,
            ..Default::default()
        },
        calibration: "closed-v2".into(),
        deploy,
        dir: run.join("evaluations"),
        last,
        running: None,
        baselines: None,
        best: None,
    }
}

/// Polls (at `updates`) until an evaluation comes back; 30 s at most.
fn wait_for_one(evaluator: &mut Evaluator, updates: u64) -> Played {
    let start = Instant::now();
    loop {
        if let Some(played) = evaluator.poll(updates, || Some((Policy::Theta, vec![0; 4]))) {
            return played;
        }
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "no evaluation ended"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A stand-in for `deploy eval` in `dir`: writes the fixture (the network's rows only with
/// --no-baselines) and its arguments into --out a second after it starts.
fn fake_deploy(dir: &Path) -> PathBuf {
    use std::os::unix::fs::PermissionsExt;
    let deploy = dir.join("deploy");
    let network_only: String = RESULTS
        .lines()
        .filter(|l| !l.contains("no robot") && !l.contains("oracle"))
        .map(|l| format!("{l}\n"))
        .collect();
    let script = format!(
        "#!/bin/sh\nrows=all\nfor a; do case $a in --out=*) out=${{a#--out=}};; --no-baselines) rows=network;; esac; done\necho \"$@\" > \"$out/args.txt\"\nsleep 1\nif [ $rows = all ]; then cat > \"$out/results.csv\" <<'END'\n{RESULTS}END\nelse cat > \"$out/results.csv\" <<'END'\n{network_only}END\nfi\n"
    );
    std::fs::write(&deploy, script).unwrap();
    std::fs::set_permissions(&deploy, std::fs::Permissions::from_mode(0o755)).unwrap();
    deploy
}

/// An instant an evaluation every 60 s finds due.
fn due() -> Instant {
    Instant::now()
        .checked_sub(Duration::from_secs(61))
        .unwrap_or_else(Instant::now)
}

#[test]
fn a_finished_evaluation_is_dated_when_its_weights_were_taken() {
    let dir = tempfile::tempdir().unwrap();
    let due = due();
    let mut evaluator = test_evaluator(dir.path(), fake_deploy(dir.path()), due);
    let before = Instant::now();
    assert!(
        evaluator
            .poll(1200, || Some((Policy::Theta, vec![0; 4])))
            .is_none()
    );
    let started = Instant::now();
    let played = wait_for_one(&mut evaluator, 1300);
    assert_eq!((played.updates, played.results.len()), (1200, 3));
    assert!(
        before <= played.taken && played.taken <= started,
        "taken at the start"
    );
    assert!(
        played.taken.elapsed() >= Duration::from_secs(1),
        "not at the end"
    );
    // The next one plays the network alone and is read against the first one's baselines.
    evaluator.last = due;
    assert!(
        evaluator
            .poll(2400, || Some((Policy::Theta, vec![0; 4])))
            .is_none()
    );
    let later = wait_for_one(&mut evaluator, 2500);
    let second = evaluator.folder(2400).join("results.csv");
    let text = std::fs::read_to_string(second).unwrap();
    assert!(
        !text.contains("no robot"),
        "played without baselines: {text}"
    );
    assert_eq!(later.updates, 2400);
    // The same gains, to the 3 decimals deploy writes them with.
    assert_eq!(later.results.len(), played.results.len());
    for (a, b) in later.results.iter().zip(&played.results) {
        assert_eq!(
            (a.case, &a.start, a.oracle_gain),
            (b.case, &b.start, b.oracle_gain)
        );
        assert!((a.gain - b.gain).abs() < 1e-3, "{a:?} against {b:?}");
    }
    // A resumed run with the same settings takes the first evaluation's baselines, and one
    // with other settings plays its own.
    let first = evaluator.folder(1200);
    assert_eq!(
        evaluator.earlier_baselines(),
        Some(first.join("results.csv"))
    );
    evaluator.config.runs += 1;
    assert_eq!(evaluator.earlier_baselines(), None);
}

#[test]
fn the_final_weights_are_played_on_every_core_after_the_running_evaluation() {
    let dir = tempfile::tempdir().unwrap();
    let mut evaluator = test_evaluator(dir.path(), fake_deploy(dir.path()), due());
    assert!(
        evaluator
            .poll(1200, || Some((Policy::Theta, vec![0; 4])))
            .is_none()
    );
    let played = evaluator.finish(1500, Policy::Average, &[1; 4]);
    let updates: Vec<(u64, Policy)> = played.iter().map(|p| (p.updates, p.policy)).collect();
    assert_eq!(
        updates,
        [(1200, Policy::Theta), (1500, Policy::Average)],
        "the running one, then the final one, each with the weights it played"
    );
    assert!(played.iter().all(|p| p.results.len() == 3));
    // Waited for first, the running one comes back alone, before the final one is played.
    evaluator.last = due();
    assert!(
        evaluator
            .poll(2100, || Some((Policy::Theta, vec![2; 4])))
            .is_none()
    );
    assert_eq!(evaluator.wait().map(|p| p.updates), Some(2100));
    let last: Vec<u64> = evaluator
        .finish(2400, Policy::Average, &[3; 4])
        .iter()
        .map(|p| p.updates)
        .collect();
    assert_eq!(last, [2400]);
    let args =
        |updates| std::fs::read_to_string(evaluator.folder(updates).join("args.txt")).unwrap();
    assert!(args(1200).contains("--threads=1"), "{}", args(1200));
    assert!(args(1500).contains("--threads=0"), "{}", args(1500));
    assert!(args(1500).contains("--no-baselines"), "{}", args(1500));
    // deploy eval takes the image side from the checkpoint.
    assert!(!args(1500).contains("--resolution"), "{}", args(1500));
    let weights = evaluator.folder(1500).join("main.safetensors");
    assert_eq!(std::fs::read(weights).unwrap(), [1; 4]);
    assert!(dir.path().join("best.json").is_file());
    // Weights already played are not played again.
    assert!(evaluator.finish(1500, Policy::Average, &[1; 4]).is_empty());
    assert!(evaluator.running.is_none());
}

#[test]
fn the_best_evaluation_is_recorded_and_survives_a_resume() {
    let dir = tempfile::tempdir().unwrap();
    let evaluator = || test_evaluator(dir.path(), dir.path().join("deploy"), Instant::now());
    let share = |case, gain| EvalResult {
        case,
        start: "[0.4, 2]".into(),
        gain,
        oracle_gain: 8.0,
    };
    // Two cells at 50% and 100% of the oracle: 75 on average.
    let results = |a, b| vec![share(1, a), share(2, b)];
    assert_eq!(selection_score(&results(4.0, 8.0)), Some(75.0));
    let no_oracle_gain = EvalResult {
        oracle_gain: 0.0,
        ..share(1, 1.0)
    };
    assert_eq!(selection_score(&[no_oracle_gain]), None);
    let mut e = evaluator();
    let best = || -> Best {
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("best.json")).unwrap())
            .unwrap()
    };
    e.keep_if_best(1200, Policy::Theta, &results(4.0, 8.0))
        .unwrap();
    assert_eq!((best().updates, best().score, best().seed), (1200, 75.0, 1));
    assert_eq!(best().policy, Some(Policy::Theta));
    assert!(
        best()
            .weights
            .ends_with("evaluations/000000001200/main.safetensors")
    );
    e.keep_if_best(2400, Policy::Theta, &results(2.0, 8.0))
        .unwrap();
    assert_eq!(best().updates, 1200, "a worse evaluation leaves the record");
    e.keep_if_best(3600, Policy::Average, &results(8.0, 8.0))
        .unwrap();
    assert_eq!((best().updates, best().score), (3600, 100.0));
    assert_eq!(best().policy, Some(Policy::Average));
    // A resumed run ranks against the record, not from nothing.
    let mut resumed = evaluator();
    assert_eq!(resumed.earlier_best(), Some(100.0));
    resumed.best = resumed.earlier_best();
    resumed
        .keep_if_best(4800, Policy::Average, &results(4.0, 8.0))
        .unwrap();
    assert_eq!(best().updates, 3600);
    assert!(!dir.path().join("best.json.partial").exists());
    // A record written before the policy was recorded still reads.
    let old = r#"{"updates":1200,"weights":"w","score":75.0,"seed":1}"#;
    assert_eq!(serde_json::from_str::<Best>(old).unwrap().policy, None);
}

#[test]
fn a_file_that_is_not_results_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("results.csv");
    std::fs::write(&path, "a,b\nx,y\n").unwrap();
    let e = read_results(&path).unwrap_err().to_string();
    assert!(e.contains("not a results.csv"), "{e}");
    assert!(read_results(&dir.path().join("none.csv")).is_err());
}

#[test]
fn map_specs_need_a_scope_and_a_file() {
    let with = |spec: &str| EvaluationConfig {
        every_s: 300,
        hri_maps: vec![spec.into()],
        ..Default::default()
    };
    for good in ["2:1=docs/hri/2-1/map.csv", "case3=maps/case3.txt"] {
        with(good)
            .validate()
            .unwrap_or_else(|e| panic!("{good}: {e}"));
    }
    for bad in ["docs/hri/2-1/map.csv", "2:1=", "x:y=m.csv", "case4=m.csv"] {
        let e = with(bad).validate().expect_err(bad).to_string();
        assert!(e.contains("evaluation.hri_maps"), "{bad}: {e}");
    }
}
