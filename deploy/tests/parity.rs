//! The pure-Rust backend computes the same Q-values as `pedreg-qnet` (libtorch) on the same
//! weights and images, within 1e-4.
#![cfg(feature = "tch")]

use pedreg_deploy::{
    BackendKind, PureNet, QFunction, TchNet, load_network, random_weights, read_weights,
};
use pedreg_proto::NetConfig;
use pedreg_qnet::QNet;
use std::sync::Arc;

mod common;

#[test]
fn pure_backend_matches_qnet_within_1e_4() {
    tch::manual_seed(11);
    let dueling = |size| NetConfig {
        dueling: true,
        ..NetConfig::paper(size)
    };
    for config in [NetConfig::paper(200), NetConfig::paper(84), dueling(84)] {
        let size = config.input_size;
        let qnet = QNet::new(config, tch::Device::Cpu).unwrap();
        let blob = qnet.to_safetensors();
        let weights = read_weights(&blob, None).unwrap();
        assert_eq!(*weights.config(), config);
        let mut pure = PureNet::new(Arc::new(weights));
        let mut tch_net = TchNet::from_safetensors(&blob, Some(&config.into())).unwrap();
        let frames = common::frames(size, 6);
        let mut worst = 0.0f32;
        for frame in &frames {
            let want = qnet.q_values(frame, 1);
            let got = pure.q_values(frame).unwrap();
            assert_eq!(
                tch_net.q_values(frame).unwrap(),
                want,
                "TchNet is qnet itself"
            );
            for (g, w) in got.iter().zip(&want) {
                worst = worst.max((g - w).abs());
            }
            assert!(
                got.iter().zip(&want).all(|(g, w)| (g - w).abs() <= 1e-4),
                "{config:?}: pure {got:?} vs qnet {want:?}"
            );
        }
        eprintln!("{config:?}: largest |pure - qnet| = {worst:e}");
    }
}

#[test]
fn both_backends_load_the_same_blob_through_the_seam() {
    let blob = random_weights(NetConfig::paper(36), 5)
        .unwrap()
        .to_safetensors();
    let frame = &common::frames(36, 1)[0];
    let mut pure = load_network(BackendKind::Pure, &blob, None).unwrap();
    let mut tch_net = load_network(BackendKind::Tch, &blob, None).unwrap();
    let (a, b) = (
        pure.q_values(frame).unwrap(),
        tch_net.q_values(frame).unwrap(),
    );
    assert!(
        a.iter().zip(&b).all(|(x, y)| (x - y).abs() <= 1e-4),
        "{a:?} vs {b:?}"
    );
    let err = tch_net.q_values(&[0; 5]).unwrap_err().to_string();
    assert!(err.contains("5 bytes"), "{err}");
}
