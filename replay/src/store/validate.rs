//! The checks that need no store state: ids in range, finite values, the frames a transition
//! must and must not carry, frame shapes.

use pedreg_proto::v1::{EpisodeReport, Frame};

use super::{NUM_ACTIONS, TransitionMeta};
use crate::{ReplayConfig, ReplayError};

/// Checks everything about a transition that does not depend on the store's state.
pub(super) fn validate_transition(
    t: &TransitionMeta,
    obs: Option<FrameRef<'_>>,
    next: Option<FrameRef<'_>>,
    config: &ReplayConfig,
) -> Result<(), ReplayError> {
    check_ids(t.actor_id, t.env_id, config)?;
    if t.action >= NUM_ACTIONS {
        return Err(ReplayError::invalid(
            "action",
            format!(
                "{} is out of range: valid actions are 0 ..= {} (up, down, left, right)",
                t.action,
                NUM_ACTIONS - 1
            ),
        ));
    }
    if !t.reward.is_finite() {
        return Err(ReplayError::invalid(
            "reward",
            format!("{} is not finite", t.reward),
        ));
    }
    if !(t.epsilon.is_finite() && (0.0..=1.0).contains(&t.epsilon)) {
        return Err(ReplayError::invalid(
            "epsilon",
            format!("{} is outside 0 ..= 1", t.epsilon),
        ));
    }
    let shape = config.frame;
    let check = |field: &'static str, f: FrameRef<'_>| {
        f.check_shape(shape.channels, shape.size)
            .map_err(|reason| ReplayError::invalid(field, reason))
    };
    match (obs, t.step) {
        (Some(o), 0) => check("observation", o)?,
        (None, 0) => {
            return Err(ReplayError::invalid(
                "observation",
                "missing: the first transition of an episode (step 0) must carry x_0",
            ));
        }
        (Some(_), step) => {
            return Err(ReplayError::invalid(
                "observation",
                format!(
                    "present at step {step}: only step 0 carries it, later steps reuse the previous next_observation"
                ),
            ));
        }
        (None, _) => {}
    }
    match next {
        Some(n) => check("next_observation", n)?,
        None => {
            return Err(ReplayError::invalid(
                "next_observation",
                "missing: every transition carries x_{t+1}",
            ));
        }
    }
    Ok(())
}

/// Checks an episode report's ids, outflow and robot start.
pub(super) fn validate_report(e: &EpisodeReport, config: &ReplayConfig) -> Result<(), ReplayError> {
    check_ids(e.actor_id, e.env_id, config)?;
    if !e.accumulated_outflow.is_finite() {
        return Err(ReplayError::invalid(
            "accumulated_outflow",
            format!("{} is not finite", e.accumulated_outflow),
        ));
    }
    if let Some(p) = &e.robot_start
        && !(p.x.is_finite() && p.y.is_finite())
    {
        return Err(ReplayError::invalid(
            "robot_start",
            format!("({}, {}) is not a finite position in metres", p.x, p.y),
        ));
    }
    Ok(())
}

fn check_ids(actor_id: u32, env_id: u32, config: &ReplayConfig) -> Result<(), ReplayError> {
    if actor_id >= config.max_actors {
        return Err(ReplayError::invalid(
            "actor_id",
            format!(
                "{actor_id} is not a known actor: valid ids are 0 ..= {}",
                config.max_actors - 1
            ),
        ));
    }
    if env_id >= config.max_envs_per_actor {
        return Err(ReplayError::invalid(
            "env_id",
            format!(
                "{env_id} is not a known environment id: valid ids are 0 ..= {}",
                config.max_envs_per_actor - 1
            ),
        ));
    }
    Ok(())
}

/// A borrowed frame (shape and CHW bytes), e.g. straight out of shared memory.
#[derive(Debug, Clone, Copy)]
pub struct FrameRef<'a> {
    pub channels: u32,
    pub height: u32,
    pub width: u32,
    pub data: &'a [u8],
}

impl<'a> From<&'a Frame> for FrameRef<'a> {
    fn from(f: &'a Frame) -> Self {
        Self {
            channels: f.channels,
            height: f.height,
            width: f.width,
            data: &f.data,
        }
    }
}

impl FrameRef<'_> {
    fn check_shape(&self, channels: u32, size: u32) -> Result<(), String> {
        pedreg_proto::check_frame_shape(
            [self.channels, self.height, self.width],
            self.data.len(),
            channels,
            size,
        )
    }
}
