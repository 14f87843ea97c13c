//! Round trips of every message at realistic sizes, and the chunking rules.

use super::v1::*;
use super::*;
use prost::Message;

const PIXELS_200: usize = 3 * 200 * 200;
/// Bytes of the paper network's weights at 200 px: 4 335 780 f32 parameters.
const PAPER_WEIGHTS_BYTES: usize =
    4 * (16 * 3 * 8 * 8 + 16 + 32 * 16 * 4 * 4 + 32 + 16928 * 256 + 256 + 256 * 4 + 4);

fn frame(seed: u8) -> Frame {
    Frame {
        channels: 3,
        height: 200,
        width: 200,
        data: (0..PIXELS_200)
            .map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed))
            .collect(),
    }
}

fn round_trip<M: Message + Default + PartialEq + std::fmt::Debug>(message: &M) {
    let bytes = message.encode_to_vec();
    let decoded = M::decode(bytes.as_slice()).expect("decodes");
    assert_eq!(&decoded, message);
}

fn transition(step: u32) -> Transition {
    Transition {
        actor_id: 3,
        env_id: 1,
        episode: 17,
        step,
        observation: (step == 0).then(|| frame(1)),
        action: Action::Right as u32,
        reward: 14.6,
        next_observation: Some(frame(2)),
        done: step == 399,
        weights_version: 12_000,
        epsilon: 0.1,
        demonstration: step % 2 == 1,
    }
}

#[test]
fn replay_messages_round_trip() {
    round_trip(&InsertRequest {
        item: Some(insert_request::Item::Transition(transition(0))),
    });
    round_trip(&InsertRequest {
        item: Some(insert_request::Item::Transition(transition(5))),
    });
    round_trip(&InsertRequest {
        item: Some(insert_request::Item::Episode(EpisodeReport {
            actor_id: 1,
            env_id: 0,
            episode: 9,
            ratio_a: 2,
            ratio_b: 1,
            accumulated_outflow: 6485.2,
            raw_exits: 6490,
            steps: 400,
            epsilon: 0.4,
            weights_version: 77,
            seed: u64::MAX,
            piloted: true,
            switch_at: 300,
            switch_a: 1,
            switch_b: 11,
            robot_start: Some(Position { x: 3.4, y: 7.4 }),
        })),
    });
    round_trip(&InsertSummary {
        transitions_accepted: 1 << 40,
        episodes_accepted: 3,
        duplicates: 7,
    });
    round_trip(&InsertRequest {
        item: Some(insert_request::Item::Session(InsertSession {
            id: u64::MAX,
        })),
    });
    round_trip(&SampleRequest {
        batch_size: 32,
        max_batches: 0,
        return_steps: 5,
        gamma: 0.95,
    });
    let batch = SampleBatch {
        transitions: (0..32)
            .map(|i| SampledTransition {
                key: i,
                observation: Some(frame(i as u8)),
                action: (i % 4) as u32,
                reward: i as f32 * 0.5,
                next_observation: Some(frame(i as u8 + 1)),
                done: i == 31,
                weight: 0.7,
                weights_version: i,
                steps: 1 + (i % 5) as u32,
                demonstration: i % 3 == 0,
            })
            .collect(),
    };
    assert!(batch.encoded_len() > 32 * 2 * PIXELS_200);
    assert!(batch.encoded_len() < MAX_MESSAGE_BYTES);
    round_trip(&batch);
    round_trip(&UpdatePrioritiesRequest {
        keys: (0..32).collect(),
        priorities: vec![0.25; 32],
    });
    round_trip(&UpdatePrioritiesResponse { updated: 31 });
    round_trip(&StatusRequest {});
}

fn replay_stats() -> ReplayStats {
    ReplayStats {
        size: 100_000,
        capacity: 100_000,
        bytes: 1_400_000_000,
        byte_capacity: 4 << 30,
        inserted_total: 3_000_000,
        sampled_total: 96_000_000,
        evicted_total: 2_900_000,
        rejected_total: 4,
        insert_rate: 812.5,
        sample_rate: 3200.0,
        insert_blocked_seconds: 1.5,
        sample_blocked_seconds: 0.25,
        actors: (0..4)
            .map(|i| ActorStats {
                actor_id: i,
                transitions: 1000 + i as u64,
                episodes: 2,
                last_weights_version: 40,
                last_accumulated_outflow: 6000.5,
            })
            .collect(),
        episodes_total: 7500,
        mean_bytes_per_transition: 11_234.5,
        duplicates_total: 12,
    }
}

#[test]
fn learner_messages_round_trip() {
    round_trip(&GetWeightsRequest {
        kind: WeightsKind::WeightsTarget as i32,
        min_version: 5,
    });
    round_trip(&SubscribeWeightsRequest {
        kind: WeightsKind::WeightsMain as i32,
        after_version: 9,
    });
    let info = WeightsInfo {
        kind: WeightsKind::WeightsMain as i32,
        version: 42,
        network: Some(crate::NetConfig::paper(200).into()),
        updates: 42,
        ..Default::default()
    };
    let blob: Vec<u8> = (0..PAPER_WEIGHTS_BYTES).map(|i| (i % 251) as u8).collect();
    let chunks = chunk_weights(info, &blob);
    assert_eq!(
        chunks.len(),
        PAPER_WEIGHTS_BYTES.div_ceil(WEIGHTS_CHUNK_BYTES)
    );
    for chunk in &chunks {
        // Every chunk fits tonic's default 4 MiB decoding limit.
        assert!(chunk.encoded_len() < 4 * 1024 * 1024);
        round_trip(chunk);
    }
    round_trip(&PlanRequest {
        image: Some(frame(9)),
    });
    round_trip(&PlanResponse {
        action: Action::Down as i32,
        q_values: vec![1.0, 2.5, -3.0, 0.125],
        weights_version: 42,
    });
    round_trip(&LearnerStatus {
        updates: 123_456,
        main_version: 123_000,
        target_version: 120_000,
        updates_per_second: 31.5,
        last_loss: 0.015,
        mean_q: 5400.0,
        data_wait_fraction: 0.01,
        policy_lag_mean: 250.0,
        replay: Some(replay_stats()),
        network: Some(crate::NetConfig::paper(84).into()),
        episodes: 900,
        recent_accumulated_outflow: 6100.0,
    });
}

#[test]
fn paper_weights_reassemble_bit_exact() {
    let blob: Vec<u8> = (0..PAPER_WEIGHTS_BYTES)
        .map(|i| (i * 7 % 256) as u8)
        .collect();
    let info = WeightsInfo {
        version: 8,
        ..Default::default()
    };
    let mut assembler = WeightsAssembler::default();
    let mut out = None;
    for chunk in chunk_weights(info, &blob) {
        // Through the codec too, as the wire would.
        let chunk = WeightsChunk::decode(chunk.encode_to_vec().as_slice()).unwrap();
        if let Some(done) = assembler.push(chunk).unwrap() {
            out = Some(done);
        }
    }
    let (info, bytes) = out.expect("the last chunk completes the blob");
    assert_eq!(info.version, 8);
    assert_eq!(info.total_bytes, PAPER_WEIGHTS_BYTES as u64);
    assert!(bytes == blob);
}

#[test]
fn empty_blob_is_one_chunk() {
    let chunks = chunk_weights(WeightsInfo::default(), &[]);
    assert_eq!(chunks.len(), 1);
    assert!(chunks[0].last && chunks[0].info.is_some());
    let mut assembler = WeightsAssembler::default();
    let (_, blob) = assembler.push(chunks[0].clone()).unwrap().unwrap();
    assert!(blob.is_empty());
}

#[test]
fn assembler_refuses_bad_streams() {
    let blob = vec![1u8; 3 * WEIGHTS_CHUNK_BYTES];
    let chunks = chunk_weights(WeightsInfo::default(), &blob);

    let mut assembler = WeightsAssembler::default();
    assert_eq!(
        assembler.push(chunks[1].clone()),
        Err(WeightsError::NoHeader {
            offset: WEIGHTS_CHUNK_BYTES as u64
        })
    );

    let mut assembler = WeightsAssembler::default();
    assembler.push(chunks[0].clone()).unwrap();
    assert_eq!(
        assembler.push(chunks[2].clone()),
        Err(WeightsError::Gap {
            expected: WEIGHTS_CHUNK_BYTES as u64,
            got: 2 * WEIGHTS_CHUNK_BYTES as u64
        })
    );

    let mut corrupted = chunks.clone();
    corrupted[1].data[10] ^= 0xff;
    let mut assembler = WeightsAssembler::default();
    let result: Result<Vec<_>, _> = corrupted.into_iter().map(|c| assembler.push(c)).collect();
    assert!(matches!(result, Err(WeightsError::Checksum { .. })));

    let mut truncated = chunks.clone();
    truncated.remove(1);
    truncated[1].offset = WEIGHTS_CHUNK_BYTES as u64;
    let mut assembler = WeightsAssembler::default();
    let result: Result<Vec<_>, _> = truncated.into_iter().map(|c| assembler.push(c)).collect();
    assert!(matches!(result, Err(WeightsError::Length { .. })));
}

#[test]
fn frame_shape_checks_name_the_problem() {
    let good = frame(0);
    assert!(good.check_shape(3, 200).is_ok());
    let err = good.check_shape(3, 84).unwrap_err();
    assert!(
        err.contains("3x200x200") && err.contains("3x84x84"),
        "{err}"
    );
    let mut short = frame(0);
    short.data.truncate(100);
    let err = short.check_shape(3, 200).unwrap_err();
    assert!(err.contains("100 bytes") && err.contains("120000"), "{err}");
}

#[test]
fn an_episode_switched_only_when_its_second_is_set() {
    let one_ratio = EpisodeReport {
        ratio_a: 5,
        ratio_b: 1,
        ..Default::default()
    };
    assert_eq!(one_ratio.switch(), None);
    let switched = EpisodeReport {
        switch_at: 300,
        switch_a: 1,
        switch_b: 11,
        ..one_ratio
    };
    assert_eq!(switched.switch(), Some((300, (1, 11))));
}
