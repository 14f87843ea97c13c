//! Planning from a directory of PNG frames gives the same actions (and Q-values) as planning from
//! the same frames rendered in memory by the simulator; malformed frames in the directory are
//! refused with a message and the rest still plan.

use pedreg_deploy::{
    BackendKind, FrameSource, NetConfig, Planner, PngDir, encode_png, random_weights,
};
use pedreg_sim::{Action, Env, RobotMode, Scenario, SimConfig};

const SIZE: u32 = 84;

#[test]
fn png_directory_plans_like_in_memory_frames() {
    let blob = random_weights(NetConfig::paper(SIZE), 3)
        .unwrap()
        .to_safetensors();
    let mut planner = Planner::from_safetensors(BackendKind::Pure, &blob, None, 7).unwrap();
    let mut env = Env::new(SimConfig {
        resolution: SIZE,
        ..Default::default()
    })
    .unwrap();
    let scenario = Scenario::case2()
        .robot(RobotMode::Controlled { x: 0.4, y: 2.0 })
        .seconds(25);
    env.reset(5, &scenario).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut in_memory = Vec::new();
    for t in 0..25 {
        let observation = env.observation().to_vec();
        std::fs::write(
            dir.path().join(format!("frame-{t:03}.png")),
            encode_png(&observation, SIZE).unwrap(),
        )
        .unwrap();
        let decision = planner.decide(&observation).unwrap();
        let action = Action::from_index(decision.action as u32).unwrap();
        in_memory.push(decision);
        if env.step(action).done {
            break;
        }
    }
    assert!(
        in_memory
            .iter()
            .any(|d| d.q_values != in_memory[0].q_values),
        "frames differ over time"
    );

    // Two malformed frames among the good ones: a wrong size and a non-PNG file.
    std::fs::write(
        dir.path().join("frame-010a.png"),
        encode_png(&vec![0; 3 * 36 * 36], 36).unwrap(),
    )
    .unwrap();
    std::fs::write(dir.path().join("frame-020a.png"), b"not a png at all").unwrap();

    let mut source = PngDir::open(dir.path(), SIZE).unwrap();
    let (mut from_files, mut refused) = (Vec::new(), Vec::new());
    while let Some(frame) = source.next_frame() {
        match frame {
            Ok(frame) => from_files.push(planner.decide(&frame.data).unwrap()),
            Err(e) => refused.push(e.to_string()),
        }
    }
    assert_eq!(
        from_files, in_memory,
        "same actions, Q-values and version, frame by frame"
    );
    assert_eq!(refused.len(), 2, "{refused:?}");
    assert!(
        refused[0].contains("frame-010a.png")
            && refused[0].contains("36x36 px but the network takes 84x84"),
        "{}",
        refused[0]
    );
    assert!(
        refused[1].contains("frame-020a.png") && refused[1].contains("not a readable PNG"),
        "{}",
        refused[1]
    );

    let err = PngDir::open(dir.path().join("missing"), SIZE)
        .unwrap_err()
        .to_string();
    assert!(err.contains("missing"), "{err}");
}
