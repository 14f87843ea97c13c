//! The `learner` command line: `print-config` shows a preset without needing the tokens, and bad
//! values or missing tokens are refused before anything starts, with what to change.

use std::process::{Command, Output};

fn learner(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_learner"))
        .args(args)
        .env_remove("PEDREG_ACTOR_TOKEN")
        .env_remove("PEDREG_ROBOT_TOKEN")
        .env_remove("PEDREG_PRESET")
        .env("RUST_BACKTRACE", "0")
        .output()
        .expect("the learner binary runs")
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn print_config_needs_no_tokens_but_refuses_bad_values() {
    let ok = learner(&["print-config", "--preset", "cpu"]);
    assert!(ok.status.success(), "{}", stderr(&ok));
    let text = String::from_utf8(ok.stdout).unwrap();
    assert!(text.contains("input_size = 84"), "{text}");
    assert!(text.contains("actor_token = \"\""), "{text}");
    assert!(text.contains("insecure_no_auth = false"), "{text}");

    let bad = learner(&["print-config", "--preset", "cpu", "--set", "train.gamma=2"]);
    assert!(!bad.status.success());
    assert!(stderr(&bad).contains("train.gamma = 2"), "{}", stderr(&bad));
}

#[test]
fn serve_without_tokens_is_refused_and_says_what_to_set() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let out = learner(&[
        "serve",
        "--preset",
        "cpu",
        "--run-dir",
        run.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let err = stderr(&out);
    assert!(err.contains("PEDREG_ACTOR_TOKEN"), "{err}");
    assert!(err.contains("--insecure-no-auth"), "{err}");
    assert!(
        !run.exists(),
        "nothing is written before the configuration is valid"
    );
}
