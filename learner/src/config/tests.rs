use super::*;
use pedreg_sim::ShapingPotential;

fn dev() -> LearnerConfig {
    let mut c = LearnerConfig::cpu();
    c.server.insecure_no_auth = true;
    c
}

/// Why validation refuses `dev()` with these overrides (which must parse).
fn refusal(overrides: &[&str]) -> String {
    let overrides: Vec<String> = overrides.iter().map(|o| o.to_string()).collect();
    dev()
        .with_overrides(&overrides)
        .unwrap()
        .validate()
        .unwrap_err()
        .to_string()
}

#[test]
fn presets_validate_and_the_file_overlays_them() {
    dev().validate().unwrap();
    // docs/training/cpu-peb-30min: the cpu preset bootstraps at the time limit, the paper's
    // setting (γ may be 1 there) does not.
    assert!(LearnerConfig::cpu().train.bootstrap_at_time_limit);
    assert!(!LearnerConfig::paper().train.bootstrap_at_time_limit);
    // docs/training/cpu-swa40k-30min: the cpu preset averages θ from 40 000 updates, the paper
    // does not.
    assert_eq!(LearnerConfig::cpu().train.average_from, 40_000);
    assert_eq!(LearnerConfig::paper().train.average_from, 0);
    let c = LearnerConfig::from_toml(
        "cpu",
        "[train]\ngamma = 1.0\nbootstrap_at_time_limit = false\nloss = \"huber\"\n[server]\ninsecure_no_auth = true\n",
    )
    .unwrap();
    assert_eq!(c.network.input_size, 84);
    assert_eq!(c.train.gamma, 1.0);
    assert_eq!(c.train.loss, Loss::Huber);
    assert_eq!(c.train.batch_size, 32);
    c.clone().validate().unwrap();
    let round = LearnerConfig::from_toml("paper", &c.to_toml()).unwrap();
    assert_eq!(round, c);
    assert!(LearnerConfig::from_toml("cpu", "[train]\ngama = 1.0").is_err());
    assert!(LearnerConfig::preset("gpu").is_err());
    let open = "[server]\ninsecure_no_auth = true\n";
    let old =
        LearnerConfig::from_toml("cpu", &format!("calibration = \"geodesic-v3\"\n{open}")).unwrap();
    assert_eq!(old.calibration, "geodesic-v3");
    old.clone().validate().unwrap();
    let e = LearnerConfig::from_toml("cpu", &format!("calibration = \"v9\"\n{open}"))
        .unwrap()
        .validate()
        .unwrap_err()
        .to_string();
    assert!(e.contains("v9") && e.contains("geodesic-v3"), "{e}");
}

#[test]
fn overrides_set_keys_and_bad_values_are_refused_by_name() {
    let c = dev()
        .with_overrides(&[
            "train.gamma=0.5".into(),
            "network.input_size=100".into(),
            "replay.frame.size=100".into(),
            "output.dir=/tmp/x".into(),
        ])
        .unwrap();
    assert_eq!(c.train.gamma, 0.5);
    assert_eq!(c.network.input_size, 100);
    assert_eq!(c.output.dir, PathBuf::from("/tmp/x"));
    let dueling = dev()
        .with_overrides(&["network.dueling=true".into()])
        .unwrap();
    assert!(dueling.network.dueling);
    dueling.validate().unwrap();
    let piloted = dev().with_overrides(&["pilot.share=0.25".into()]).unwrap();
    assert_eq!(piloted.pilot.maps.len(), 6, "the training ratios' maps");
    piloted.validate().unwrap();
    let err = refusal(&["pilot.share=0.25", "pilot.maps=[]"]);
    assert!(err.contains("pilot.maps"), "{err}");
    let typo = dev().with_overrides(&["train.nope=1".into()]).unwrap_err();
    assert!(typo.to_string().contains("nope"), "{typo}");
    // An optional key that is unset can be set.
    let limited = dev()
        .with_overrides(&["replay.samples_per_insert=8.0".into()])
        .unwrap();
    assert_eq!(limited.replay.samples_per_insert, Some(8.0));
    for (key, message) in [
        ("train.gamma=1.5", "train.gamma = 1.5"),
        ("train.reward_scale=0", "train.reward_scale = 0"),
        ("train.advantage_learning=1", "train.advantage_learning = 1"),
        ("train.munchausen=1.5", "train.munchausen = 1.5"),
        ("train.munchausen_tau=0", "train.munchausen_tau = 0"),
        ("train.munchausen_clip=0", "train.munchausen_clip = 0"),
        (
            "train.demonstration_loss=-1",
            "train.demonstration_loss = -1",
        ),
        (
            "train.demonstration_margin=0",
            "train.demonstration_margin = 0",
        ),
        ("train.return_steps=0", "train.return_steps = 0"),
        ("train.reward_offset=nan", "train.reward_offset"),
        ("train.batch_size=0", "train.batch_size"),
        ("train.target_sync_every=0", "target_sync_every"),
        ("network.input_size=10", "network"),
        ("network.input_size=100", "replay.frame"),
        ("train.min_replay=4", "train.min_replay"),
        ("pilot.share=1.5", "pilot.share = 1.5"),
        ("switch_share=-0.1", "switch_share = -0.1"),
        ("paper_start_share=1.5", "paper_start_share = 1.5"),
        ("pilot.epsilon=2", "pilot.epsilon = 2"),
        (r#"pilot.maps=["2:1"]"#, "pilot.maps"),
        (r#"pilot.ratio_shares=["2:1"]"#, "pilot.ratio_shares"),
        (r#"pilot.ratio_shares=["2:1=1.5"]"#, "in 0..=1"),
        (r#"pilot.ratio_shares=["3:7=0.5"]"#, "not a training ratio"),
    ] {
        let err = refusal(&[key]);
        assert!(err.contains(message), "{key}: {err}");
    }
    let unmapped = refusal(&[
        r#"pilot.maps=["2:1=docs/hri/2-1/map.csv"]"#,
        r#"pilot.ratio_shares=["1:3=0.5"]"#,
    ]);
    assert!(unmapped.contains("pilot.maps names"), "{unmapped}");
    let decaying = [
        "train.learning_rate_decay_updates=100000",
        "train.learning_rate_final=1e-5",
    ];
    dev()
        .with_overrides(&decaying.map(String::from))
        .unwrap()
        .validate()
        .unwrap();
    let err = refusal(&[
        "train.learning_rate_decay_updates=100000",
        "train.learning_rate_final=1e-3",
    ]);
    assert!(err.contains("train.learning_rate_final = 0.001"), "{err}");
    let err = refusal(&["train.average_from=40000", "train.average_every=0"]);
    assert!(err.contains("train.average_every = 0"), "{err}");
    let err = refusal(&["train.bootstrap_at_time_limit=true", "train.gamma=1"]);
    assert!(
        err.contains("for γ 1 also set train.bootstrap_at_time_limit=false"),
        "{err}"
    );
    let err = refusal(&["train.munchausen=0.9", "train.advantage_learning=0.9"]);
    assert!(err.contains("choose one"), "{err}");
    let mut open = dev();
    open.server.listen = "0.0.0.0:50051".into();
    assert!(
        open.clone()
            .validate()
            .unwrap_err()
            .to_string()
            .contains("loopback")
    );
    for (external, message) in [
        ("https://10.0.0.2:50052", "external_ca is empty"),
        ("10.0.0.2", "host and a port"),
        ("ftp://10.0.0.2:50052", "scheme"),
        ("10.0.0.2:50052/x", "path"),
    ] {
        let mut c = dev();
        c.replay_source.external = external.into();
        let err = c.clone().validate().unwrap_err().to_string();
        assert!(err.contains(message), "{external}: {err}");
    }
    let mut c = dev();
    c.replay_source.external = "10.0.0.2:50052".into();
    c.clone().validate().unwrap();
    assert_eq!(
        crate::remote::replay_uri(&c.replay_source.external, false).unwrap(),
        "http://10.0.0.2:50052"
    );
    // With the replay's CA, a bare address means TLS and https is accepted.
    c.replay_source.external_ca = "ca.pem".into();
    c.clone().validate().unwrap();
    assert_eq!(
        crate::remote::replay_uri(&c.replay_source.external, true).unwrap(),
        "https://10.0.0.2:50052"
    );
    c.replay_source.external = String::new();
    let err = c.clone().validate().unwrap_err().to_string();
    assert!(err.contains("replay_source.external is empty"), "{err}");
    c.replay_source.external = "10.0.0.2:50052".into();
    c.replay_source.external_ca = String::new();
    c.replay_source.external_token = "a b".into();
    assert!(c.clone().validate().is_err());
    let mut no_tokens = LearnerConfig::cpu();
    no_tokens.server.insecure_no_auth = false;
    assert!(no_tokens.clone().validate().is_err());
    no_tokens.server.actor_token = "a-token".into();
    no_tokens.server.robot_token = "r-token".into();
    no_tokens.clone().validate().unwrap();
}

/// `pilot` with one (empty) 2:1 map written in `dir` and three quarters for 2:1; the map's flag.
fn on_one_map(mut pilot: PilotConfig, dir: &std::path::Path) -> (PilotConfig, String) {
    let map = dir.join("map.csv");
    std::fs::write(&map, "x,y,runs,mean,sd,raw_mean,values\n").unwrap();
    pilot.maps = vec![format!("2:1={}", map.display())];
    pilot.ratio_shares = vec!["2:1=0.75".into()];
    (pilot, format!("--pilot-map=2:1={}", map.display()))
}

#[test]
fn the_pilot_is_on_in_the_cpu_preset_and_off_without_its_maps() {
    assert_eq!(LearnerConfig::cpu().pilot.share, 0.5);
    assert_eq!(
        LearnerConfig::cpu().pilot.ratio_shares,
        ["2:1=0.75", "1:3=0.75"]
    );
    assert!(
        LearnerConfig::paper().pilot.actor_args(0.99).is_empty(),
        "share 0"
    );
    let dir = tempfile::tempdir().unwrap();
    let (mut pilot, map_flag) = on_one_map(LearnerConfig::cpu().pilot, dir.path());
    assert_eq!(
        pilot.actor_args(0.99),
        [
            "--pilot-share=0.5".to_string(),
            map_flag,
            "--pilot-ratio-share=2:1=0.75".to_string(),
        ]
    );
    pilot.epsilon = Some(0.05);
    assert_eq!(
        pilot.actor_args(0.99).last().unwrap(),
        "--pilot-epsilon=0.05"
    );
    pilot.maps.push("5:1=no/such/map.csv".into());
    assert!(
        pilot.actor_args(0.99).is_empty(),
        "a missing map turns it off"
    );
}

#[test]
fn a_ratio_share_reaches_the_actors_and_turns_the_pilot_on_alone() {
    let dir = tempfile::tempdir().unwrap();
    let (mut pilot, map_flag) = on_one_map(LearnerConfig::paper().pilot, dir.path());
    pilot.validate().unwrap();
    assert_eq!(
        pilot.actor_args(0.99),
        [
            "--pilot-share=0".to_string(),
            map_flag,
            "--pilot-ratio-share=2:1=0.75".to_string(),
        ]
    );
    pilot.ratio_shares = vec!["2:1=0".into()];
    assert!(pilot.actor_args(0.99).is_empty(), "every share 0");
    let overridden = dev()
        .with_overrides(&[r#"pilot.ratio_shares=["2:1=0.75", "1:3=0.75"]"#.into()])
        .unwrap();
    overridden.clone().validate().unwrap();
    assert_eq!(overridden.pilot.ratio_shares.len(), 2);
}

#[test]
fn the_shaping_reaches_the_actors_with_the_learners_gamma_and_needs_bootstrapping() {
    let dir = tempfile::tempdir().unwrap();
    let (mut pilot, map_flag) = on_one_map(LearnerConfig::paper().pilot, dir.path());
    pilot.ratio_shares.clear();
    assert!(pilot.actor_args(0.99).is_empty(), "no share, no shaping");
    pilot.shaping = 0.5;
    assert_eq!(
        pilot.actor_args(0.95),
        [
            "--pilot-share=0".to_string(),
            "--shaping=0.5".to_string(),
            "--shaping-gamma=0.95".to_string(),
            map_flag,
        ]
    );
    let shaped = |extra: &str| {
        dev()
            .with_overrides(&["pilot.shaping=0.5".into(), extra.into()])
            .unwrap()
            .validate()
    };
    shaped("train.gamma=0.99").unwrap();
    let e = shaped("train.bootstrap_at_time_limit=false")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("pilot.shaping") && e.contains("bootstrap_at_time_limit"),
        "{e}"
    );
    let e = shaped("pilot.shaping=-1").unwrap_err().to_string();
    assert!(e.contains("pilot.shaping = -1"), "{e}");
    // Some ratios only: each a mapped one, and only with a β.
    shaped(r#"pilot.shaping_ratios=["5:1", "1:11"]"#).unwrap();
    for (ratios, why) in [
        (r#"["3:7"]"#, "pilot.maps names"),
        (r#"["5-1"]"#, "e.g. 5:1"),
    ] {
        let e = shaped(&format!("pilot.shaping_ratios={ratios}"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("pilot.shaping_ratios") && e.contains(why), "{e}");
    }
    let e = dev()
        .with_overrides(&[r#"pilot.shaping_ratios=["5:1"]"#.into()])
        .unwrap()
        .validate()
        .unwrap_err()
        .to_string();
    assert!(e.contains("while pilot.shaping is 0"), "{e}");
    pilot.shaping_ratios = vec!["2:1".into()];
    assert!(
        pilot
            .actor_args(0.95)
            .contains(&"--shaping-ratio=2:1".to_string())
    );
    // The route potential: only with a β, and passed on.
    let route = r#"pilot.shaping_potential="route""#;
    shaped(route).unwrap();
    let e = dev()
        .with_overrides(&[route.into()])
        .unwrap()
        .validate()
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("pilot.shaping_potential") && e.contains("while pilot.shaping is 0"),
        "{e}"
    );
    let e = dev()
        .with_overrides(&[r#"pilot.shaping_potential="path""#.into()])
        .map(|c| c.validate())
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(e.contains("path"), "{e}");
    pilot.shaping_potential = ShapingPotential::Route;
    assert!(
        pilot
            .actor_args(0.95)
            .contains(&"--shaping-potential=route".to_string())
    );
    pilot.shaping_potential = ShapingPotential::Moves;
    assert!(
        pilot
            .actor_args(0.95)
            .contains(&"--shaping-potential=moves".to_string())
    );
    // Another potential for some ratios: each a mapped, shaped ratio, and passed on.
    let for_1_3 = r#"pilot.shaping_potential_ratios=["1:3=route"]"#;
    shaped(for_1_3).unwrap();
    for (extra, why) in [
        (
            r#"pilot.shaping_potential_ratios=["1:3=path"]"#,
            "e.g. 1:3=route",
        ),
        (
            r#"pilot.shaping_potential_ratios=["3:7=route"]"#,
            "pilot.maps names",
        ),
        (
            r#"pilot.shaping_ratios=["2:1"]"#,
            "pilot.shaping_ratios (when set)",
        ),
    ] {
        let e = dev()
            .with_overrides(&["pilot.shaping=0.5".into(), for_1_3.into(), extra.into()])
            .unwrap()
            .validate()
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("pilot.shaping_potential_ratios") && e.contains(why),
            "{e}"
        );
    }
    let e = dev()
        .with_overrides(&[for_1_3.into()])
        .unwrap()
        .validate()
        .unwrap_err()
        .to_string();
    assert!(e.contains("while pilot.shaping is 0"), "{e}");
    pilot.shaping_potential_ratios = vec!["1:3=route".into()];
    assert!(
        pilot
            .actor_args(0.95)
            .contains(&"--shaping-potential-ratio=1:3=route".to_string())
    );
}
