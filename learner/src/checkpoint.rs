//! Checkpoints: `<dir>/ckpt-<updates>/` holding main.safetensors, target.safetensors,
//! optimizer.safetensors (Adam's moments), average.safetensors (θ's average, once it holds a
//! sample), state.json (counters) and replay/ (the replay snapshot, when the source has one).
//! Written into a temporary directory and renamed, so a crash never leaves a half checkpoint
//! that `--resume` would pick.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use pedreg_qnet::{NetConfig, tensors_from_safetensors, tensors_to_safetensors};
use serde::{Deserialize, Serialize};

use crate::{BatchSource, DoubleDqn, DqnCounters, LearnerError};

/// The counters of a checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CheckpointState {
    pub counters: DqnCounters,
    /// Newest published main-weights version.
    pub main_version: u64,
    pub episodes: u64,
    /// One past the highest episode number reported: the spawned actors of a resumed run start
    /// there (absent from checkpoints before 2026-12-25: 0, a fresh start of the schedule).
    #[serde(default)]
    pub next_episode: u64,
    pub network: NetConfig,
}

/// Writes a checkpoint and removes the oldest beyond `keep`; returns its directory.
pub fn write_checkpoint(
    dir: &Path,
    dqn: &DoubleDqn,
    state: &CheckpointState,
    source: Option<&dyn BatchSource>,
    keep: usize,
) -> Result<PathBuf, LearnerError> {
    std::fs::create_dir_all(dir)
        .map_err(LearnerError::io(format!("creating {}", dir.display())))?;
    let name = format!("ckpt-{:012}", state.counters.updates);
    let tmp = dir.join(format!(".tmp-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp)
        .map_err(LearnerError::io(format!("creating {}", tmp.display())))?;
    let write = |file: &str, bytes: &[u8]| {
        let path = tmp.join(file);
        std::fs::write(&path, bytes)
            .map_err(LearnerError::io(format!("writing {}", path.display())))
    };
    write("main.safetensors", &dqn.main().to_safetensors())?;
    write("target.safetensors", &dqn.target().to_safetensors())?;
    write(
        "optimizer.safetensors",
        &tensors_to_safetensors(&dqn.optimizer_tensors(), None)?,
    )?;
    if let Some(average) = dqn.average() {
        write("average.safetensors", &average.to_safetensors())?;
    }
    if let Some(source) = source {
        source.write_snapshot(&tmp.join("replay"))?;
    }
    let json = serde_json::to_vec_pretty(state).expect("state serialises");
    write("state.json", &json)?;
    let final_dir = dir.join(&name);
    let _ = std::fs::remove_dir_all(&final_dir);
    std::fs::rename(&tmp, &final_dir).map_err(LearnerError::io(format!(
        "renaming {} to {}",
        tmp.display(),
        final_dir.display()
    )))?;
    let mut all = list(dir)?;
    while all.len() > keep {
        let old = all.remove(0);
        let _ = std::fs::remove_dir_all(old);
    }
    Ok(final_dir)
}

/// Complete checkpoints in `dir`, oldest first.
fn list(dir: &Path) -> Result<Vec<PathBuf>, LearnerError> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Ok(Vec::new());
    };
    let mut found: Vec<PathBuf> = entries
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("ckpt-"))
                && p.join("state.json").is_file()
        })
        .collect();
    found.sort();
    Ok(found)
}

/// The newest complete checkpoint in `dir`, if any.
pub fn latest_checkpoint(dir: &Path) -> Result<Option<PathBuf>, LearnerError> {
    Ok(list(dir)?.pop())
}

/// Restores a checkpoint into `dqn` (same network shape); returns its counters.
pub fn load_checkpoint(path: &Path, dqn: &mut DoubleDqn) -> Result<CheckpointState, LearnerError> {
    let read = |file: &str| {
        let p = path.join(file);
        std::fs::read(&p).map_err(LearnerError::io(format!("reading {}", p.display())))
    };
    let state: CheckpointState = serde_json::from_slice(&read("state.json")?).map_err(|error| {
        LearnerError::CheckpointState {
            dir: path.to_owned(),
            error,
        }
    })?;
    if state.network != *dqn.main().config() {
        return Err(LearnerError::Checkpoint(format!(
            "checkpoint {} holds a network of shape {:?} but the configuration asks for {:?}",
            path.display(),
            state.network,
            dqn.main().config()
        )));
    }
    let optimizer: HashMap<_, _> =
        tensors_from_safetensors(&read("optimizer.safetensors")?, dqn.device())?
            .into_iter()
            .collect();
    dqn.restore(
        &read("main.safetensors")?,
        &read("target.safetensors")?,
        &optimizer,
        || read("average.safetensors"),
        state.counters,
    )?;
    Ok(state)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{DeviceBatch, MemorySource, TrainConfig};
    use pedreg_qnet::QNet;
    use tch::Device;

    #[test]
    fn a_checkpoint_resumes_to_bit_identical_weights_optimizer_and_counters() {
        let config = TrainConfig {
            target_sync_every: 2,
            average_from: 2,
            average_every: 1,
            ..TrainConfig::default()
        };
        let source = MemorySource::random(8, 3, 36, 3);
        let batch = |seed: usize| {
            let b = source.sample(4 + seed).unwrap().unwrap();
            DeviceBatch::from_host(&b, Device::Cpu).unwrap()
        };
        let mut dqn = DoubleDqn::new(
            QNet::new(NetConfig::paper(36), Device::Cpu).unwrap(),
            &config,
        )
        .unwrap();
        for i in 0..3 {
            dqn.update(&batch(i)).unwrap();
        }
        let dir = tempfile::tempdir().unwrap();
        let state = CheckpointState {
            counters: dqn.counters(),
            main_version: 3,
            episodes: 7,
            next_episode: 4,
            network: NetConfig::paper(36),
        };
        for _ in 0..3 {
            write_checkpoint(dir.path(), &dqn, &state, None, 2).unwrap();
        }
        let latest = latest_checkpoint(dir.path()).unwrap().unwrap();
        assert!(latest.ends_with("ckpt-000000000003"));
        let mut resumed = DoubleDqn::new(
            QNet::new(NetConfig::paper(36), Device::Cpu).unwrap(),
            &config,
        )
        .unwrap();
        let loaded = load_checkpoint(&latest, &mut resumed).unwrap();
        assert_eq!(loaded, state);
        assert_eq!(resumed.counters(), dqn.counters());
        assert_eq!(resumed.counters().updates, 3);
        assert_eq!(resumed.target_version(), 2);
        assert!(resumed.main().to_safetensors() == dqn.main().to_safetensors());
        assert!(resumed.target().to_safetensors() == dqn.target().to_safetensors());
        assert_eq!(
            resumed.counters().average_samples,
            2,
            "θ after updates 2 and 3"
        );
        let average = |d: &DoubleDqn| d.average().unwrap().to_safetensors();
        assert!(average(&resumed) == average(&dqn));
        assert!(
            dqn.policy().1.to_safetensors() == average(&dqn),
            "the average is the policy"
        );
        let opt = |d: &DoubleDqn| tensors_to_safetensors(&d.optimizer_tensors(), None).unwrap();
        assert!(
            opt(&resumed) == opt(&dqn),
            "Adam moments restored bit-exactly"
        );
        // The same next update from both gives the same weights.
        let next = batch(1);
        dqn.update(&next).unwrap();
        resumed.update(&next).unwrap();
        assert!(resumed.main().to_safetensors() == dqn.main().to_safetensors());
        assert!(average(&resumed) == average(&dqn));
        // A checkpoint of another shape is refused by name.
        let mut other = DoubleDqn::new(
            QNet::new(NetConfig::paper(44), Device::Cpu).unwrap(),
            &config,
        )
        .unwrap();
        let err = load_checkpoint(&latest, &mut other).unwrap_err();
        assert!(err.to_string().contains("shape"), "{err}");
        // With averaging turned off the checkpoint's average is not read: its file may be gone.
        std::fs::remove_file(latest.join("average.safetensors")).unwrap();
        let off = TrainConfig {
            average_from: 0,
            ..config.clone()
        };
        let mut plain =
            DoubleDqn::new(QNet::new(NetConfig::paper(36), Device::Cpu).unwrap(), &off).unwrap();
        load_checkpoint(&latest, &mut plain).unwrap();
        assert!(plain.average().is_none());
        // A checkpoint from before `next_episode` loads as a fresh start of the actors' schedule.
        let path = latest.join("state.json");
        let mut json: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
        json.as_object_mut().unwrap().remove("next_episode");
        std::fs::write(&path, serde_json::to_vec(&json).unwrap()).unwrap();
        let old = load_checkpoint(&latest, &mut plain).unwrap();
        assert_eq!((old.next_episode, old.episodes), (0, 7));
        // With it on, the missing file is an error that names it.
        let err = load_checkpoint(&latest, &mut resumed).unwrap_err();
        assert!(err.to_string().contains("average.safetensors"), "{err}");
    }
}
