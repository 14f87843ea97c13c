//! `learner serve` with TLS (tonic's rustls) on loopback: a CA and a server certificate for
//! 127.0.0.1 and localhost are made at test time; a client that trusts the CA fetches weights
//! over https (by IP and by name), while a plain-text client and a client trusting another CA get
//! nothing. An actor (`--tls-ca`, transitions over gRPC) feeds it over TLS, and `deploy run
//! --tls-ca` plans with its weights; a CA file that holds no certificate is refused by name.

use std::path::Path;
use std::time::Duration;

use pedreg_proto::client::{connect, connect_with_ca, fetch_weights, learner_client};
use pedreg_proto::v1::WeightsKind;
use pedreg_tests::{
    Process, binary, free_port, learner_status, learner_status_at, log_tail, robot_run_args,
    tiny_learner_args, wait_for_with,
};
use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, IsCa, KeyPair, KeyUsagePurpose};

const ROBOT: &str = "tls-test-robot";
const ACTOR: &str = "tls-test-actor";

/// A CA certificate (PEM) and its issuer, which signs server certificates.
fn certificate_authority(name: &str) -> CertifiedIssuer<'static, KeyPair> {
    let mut params = CertificateParams::new(Vec::<String>::new()).expect("CA params");
    params
        .distinguished_name
        .push(rcgen::DnType::CommonName, name);
    params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    CertifiedIssuer::self_signed(params, KeyPair::generate().expect("CA key")).expect("CA cert")
}

/// Writes `ca.pem`, `server.pem` and `server.key` (for 127.0.0.1 and localhost) into `dir`.
fn write_certificates(dir: &Path) -> Vec<u8> {
    let ca = certificate_authority("pedreg test CA");
    let key = KeyPair::generate().expect("server key");
    let cert = CertificateParams::new(vec!["127.0.0.1".to_string(), "localhost".to_string()])
        .expect("server params")
        .signed_by(&key, &ca)
        .expect("server cert");
    std::fs::write(dir.join("ca.pem"), ca.pem()).unwrap();
    std::fs::write(dir.join("server.pem"), cert.pem()).unwrap();
    std::fs::write(dir.join("server.key"), key.serialize_pem()).unwrap();
    ca.pem().into_bytes()
}

/// Fetches the main weights; the error as text.
async fn fetch(endpoint: &str, ca: Option<&[u8]>) -> Result<(u64, usize), String> {
    let channel = connect_with_ca(endpoint, ca)
        .await
        .map_err(|e| format!("connect: {e:?}"))?;
    let mut client = learner_client(channel);
    let (info, blob) = tokio::time::timeout(
        Duration::from_secs(20),
        fetch_weights(&mut client, WeightsKind::WeightsMain, 0, Some(ROBOT)),
    )
    .await
    .map_err(|_| "timed out".to_string())?
    .map_err(|s| format!("{:?}: {}", s.code(), s.message()))?;
    Ok((info.version, blob.len()))
}

#[test]
fn learner_serves_weights_over_tls_to_clients_that_trust_its_ca_only() {
    let dir = tempfile::tempdir().unwrap();
    let ca_pem = write_certificates(dir.path());
    let port = free_port();
    let listen = format!("127.0.0.1:{port}");
    let run_dir = dir.path().join("run");
    let (cert, key) = (dir.path().join("server.pem"), dir.path().join("server.key"));
    let (run, cert, key) = (
        run_dir.to_str().unwrap().to_string(),
        cert.to_str().unwrap().to_string(),
        key.to_str().unwrap().to_string(),
    );
    let mut args = tiny_learner_args(&listen, &run);
    args.extend(
        [
            "--tls-cert",
            &cert,
            "--tls-key",
            &key,
            "--set",
            "replay_source.shm=false",
        ]
        .map(String::from),
    );
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let mut learner = Process::start(
        "learner",
        &binary("pedreg-learner", "learner"),
        &args,
        &[
            ("RUST_LOG", "info"),
            ("PEDREG_ACTOR_TOKEN", ACTOR),
            ("PEDREG_ROBOT_TOKEN", ROBOT),
        ],
        dir.path(),
    );
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let by_ip = format!("https://127.0.0.1:{port}");
    let context = || log_tail(dir.path(), "learner", 30);

    // The weights published at start (version 0), over https with the CA.
    let (version, bytes) = wait_for_with(
        Duration::from_secs(120),
        "weights over https",
        context,
        || {
            learner.assert_running(context);
            runtime.block_on(fetch(&by_ip, Some(&ca_pem))).ok()
        },
    );
    assert_eq!(version, 0);
    assert!(bytes > 100_000, "a weights blob of {bytes} bytes");
    // The certificate names localhost too; a bare host:port with a CA means https.
    let by_name = runtime
        .block_on(fetch(&format!("localhost:{port}"), Some(&ca_pem)))
        .expect("https by name");
    assert_eq!(by_name, (version, bytes));

    // Plain text to the TLS port: no weights.
    for plain in [
        format!("127.0.0.1:{port}"),
        format!("http://127.0.0.1:{port}"),
    ] {
        let err = runtime
            .block_on(fetch(&plain, None))
            .expect_err("a plain-text client got weights from the TLS port");
        eprintln!("plain text {plain}: {err}");
        assert!(
            !err.contains("Unauthenticated"),
            "refused for the token, not TLS: {err}"
        );
    }
    // https without a CA, and with a CA that did not sign the server's certificate: refused.
    let plain_connect = runtime.block_on(async {
        match connect(&by_ip).await {
            Ok(channel) => fetch_weights(
                &mut learner_client(channel),
                WeightsKind::WeightsMain,
                0,
                Some(ROBOT),
            )
            .await
            .map(|_| ())
            .map_err(|s| s.to_string()),
            Err(e) => Err(format!("{e:?}")),
        }
    });
    assert!(plain_connect.is_err(), "https without a CA got weights");
    let other_ca = certificate_authority("another CA").pem().into_bytes();
    let err = runtime
        .block_on(fetch(&by_ip, Some(&other_ca)))
        .expect_err("a client trusting another CA got weights");
    eprintln!("another CA: {err}");
    assert!(
        err.contains("Certificate"),
        "not refused for its certificate: {err}"
    );

    // Still serving after the refused handshakes.
    assert_eq!(
        runtime.block_on(fetch(&by_ip, Some(&ca_pem))).unwrap(),
        (version, bytes)
    );

    // An actor trusting the CA: weights and transitions both travel over TLS (gRPC transport).
    let ca_file = dir.path().join("ca.pem");
    let ca_arg = ca_file.to_str().unwrap();
    let by_name = format!("localhost:{port}");
    let mut actor = Process::start(
        "actor",
        &binary("pedreg-actor", "actor"),
        &[
            "--count",
            "1",
            "--learner",
            &by_name,
            "--tls-ca",
            ca_arg,
            "--transport",
            "grpc",
            "--seconds",
            "20",
            "--max-episodes",
            "2",
        ],
        &[("RUST_LOG", "info"), ("PEDREG_ACTOR_TOKEN", ACTOR)],
        dir.path(),
    );
    let both = || {
        format!(
            "{}\n--- actor ---\n{}",
            context(),
            log_tail(dir.path(), "actor", 30)
        )
    };
    let stored = wait_for_with(
        Duration::from_secs(180),
        "transitions over TLS",
        both,
        || {
            let s = learner_status_at(&by_ip, Some(&ca_pem), Some(ROBOT))?;
            let inserted = s.replay?.inserted_total;
            (inserted >= 40).then_some(inserted)
        },
    );
    assert!(stored >= 40, "{stored} transitions stored");
    let status = actor
        .wait_timeout(Duration::from_secs(120))
        .unwrap_or_else(|| panic!("the actor did not finish its 2 episodes:\n{}", both()));
    assert!(status.success(), "actor over TLS: {status}\n{}", both());

    // A robot trusting the CA plans 3 decisions with the learner's weights.
    let deploy = binary("pedreg-deploy", "deploy");
    let robot_args = robot_run_args(&by_name, Some(ca_arg), 60);
    let robot_args: Vec<&str> = robot_args.iter().map(String::as_str).collect();
    let mut robot = Process::start(
        "deploy",
        &deploy,
        &robot_args,
        &[("PEDREG_TOKEN", ROBOT)],
        dir.path(),
    );
    let status = robot
        .wait_timeout(Duration::from_secs(120))
        .expect("deploy run over TLS did not finish");
    let log = log_tail(dir.path(), "deploy", 30);
    assert!(
        status.success() && log.contains("weights=v"),
        "deploy run over TLS: {status}\n{log}"
    );

    // A "CA" file without a certificate: refused at start, naming the file.
    let not_pem = dir.path().join("server.key");
    let mut bad = Process::start(
        "deploy-bad-ca",
        &deploy,
        &[
            "run",
            "--learner",
            &by_name,
            "--tls-ca",
            not_pem.to_str().unwrap(),
            "--steps",
            "1",
        ],
        // The message, not a backtrace, in the log's tail.
        &[("PEDREG_TOKEN", ROBOT), ("RUST_BACKTRACE", "0")],
        dir.path(),
    );
    let status = bad
        .wait_timeout(Duration::from_secs(60))
        .expect("deploy run with a bad CA file did not exit");
    let log = log_tail(dir.path(), "deploy-bad-ca", 30);
    assert!(
        !status.success() && log.contains("server.key") && log.contains("no PEM certificate"),
        "bad CA file: {status}\n{log}"
    );
    assert!(learner.terminate(Duration::from_secs(30)).is_some());
}

/// `replay serve --tls-cert/--tls-key`: a learner that trusts its CA (`replay_source.external_ca`)
/// samples from it over TLS and forwards the inserts it receives to it; a plain-text client of the
/// replay gets nothing.
#[test]
fn the_learner_samples_from_a_replay_over_tls() {
    let dir = tempfile::tempdir().unwrap();
    write_certificates(dir.path());
    let file = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let (replay_port, learner_port) = (free_port(), free_port());
    let replay_listen = format!("127.0.0.1:{replay_port}");
    let (cert, key) = (file("server.pem"), file("server.key"));
    let mut replay = Process::start(
        "replay",
        &binary("pedreg-replay", "replay"),
        &[
            "serve",
            "--listen",
            &replay_listen,
            "--insecure-no-auth",
            "--no-shm",
            "--frame-size",
            "36",
            "--min-size-to-sample",
            "32",
            "--tls-cert",
            &cert,
            "--tls-key",
            &key,
        ],
        &[("RUST_LOG", "info")],
        dir.path(),
    );
    let replay_log = || log_tail(dir.path(), "replay", 20);
    wait_for_with(
        Duration::from_secs(60),
        "replay serve to listen",
        replay_log,
        || replay_log().contains("replay listening on").then_some(()),
    );

    let listen = format!("127.0.0.1:{learner_port}");
    let mut args = tiny_learner_args(&listen, &file("run"));
    args.extend([
        "--insecure-no-auth".to_string(),
        "--set".to_string(),
        format!("replay_source.external=localhost:{replay_port}"),
        "--set".to_string(),
        format!("replay_source.external_ca=\"{}\"", file("ca.pem")),
    ]);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let mut learner = Process::start(
        "learner",
        &binary("pedreg-learner", "learner"),
        &args,
        &[("RUST_LOG", "info")],
        dir.path(),
    );
    let context = || {
        format!(
            "{}\n--- replay ---\n{}",
            log_tail(dir.path(), "learner", 30),
            replay_log()
        )
    };
    // Transitions into the learner (plain text), which forwards them to the replay over TLS.
    wait_for_with(
        Duration::from_secs(120),
        "the learner to serve",
        context,
        || {
            learner.assert_running(context);
            learner_status(learner_port)
        },
    );
    let output = std::process::Command::new(binary("pedreg-replay", "replay-test-producer"))
        .args(["--transport", "grpc", "--size", "36", "--envs", "2"])
        .arg(format!("--endpoint=127.0.0.1:{learner_port}"))
        .args(["--actor-id=0", "--episodes=3", "--steps=20"])
        .output()
        .expect("the producer runs");
    assert!(
        output.status.success(),
        "producer through the learner failed:\n{}\n{}",
        String::from_utf8_lossy(&output.stderr),
        context()
    );
    // The replay's counts (fetched over TLS) and updates on its batches (sampled over TLS).
    let (inserted, updates) = wait_for_with(
        Duration::from_secs(120),
        "updates from the TLS replay",
        context,
        || {
            let s = learner_status(learner_port)?;
            let inserted = s.replay.as_ref()?.inserted_total;
            (inserted >= 120 && s.updates > 0).then_some((inserted, s.updates))
        },
    );
    assert!(inserted >= 120 && updates > 0, "{inserted} {updates}");

    // Plain text to the TLS replay: no status.
    let plain = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
        .block_on(async {
            let channel = connect(&format!("http://127.0.0.1:{replay_port}"))
                .await
                .map_err(|e| format!("{e:?}"))?;
            pedreg_proto::v1::replay_client::ReplayClient::new(channel)
                .replay_status(pedreg_proto::v1::StatusRequest {})
                .await
                .map(|r| r.into_inner().size)
                .map_err(|s| s.to_string())
        });
    assert!(
        plain.is_err(),
        "a plain-text client read the TLS replay's status: {plain:?}"
    );
    assert!(learner.terminate(Duration::from_secs(30)).is_some());
    assert!(replay.terminate(Duration::from_secs(30)).is_some());
}
