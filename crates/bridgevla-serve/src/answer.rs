//! One request, one reply: decode, act, encode. Every failure becomes an error reply,
//! never a panic or a dropped connection; the caller stays ready for the next message.

use crate::codec::{ErrorKind, WireError};
use crate::message::{
    Input, ObservationMessage, Reply, decode_observation, encode_error, encode_reply,
};
use bridgevla_policy::{Policy, PolicyError, Prediction};
use std::time::Instant;

/// The reply bytes for one observation frame of at most `max_bytes`, acted on here
/// (without the server's queue).
pub fn answer(policy: &Policy, frame: &[u8], max_bytes: usize, queue_ms: f64) -> Vec<u8> {
    let started = Instant::now();
    let result = decode_observation(frame, max_bytes).and_then(|obs| {
        let prediction = act(policy, &obs)?;
        Ok((obs.return_heatmaps, prediction))
    });
    match result {
        Ok((heatmaps, prediction)) => {
            let infer_ms = started.elapsed().as_secs_f64() * 1e3;
            prediction_reply(&prediction, heatmaps, infer_ms, queue_ms)
        }
        Err(e) => encode_error(&e),
    }
}

/// The policy's prediction for a decoded observation.
pub fn act(policy: &Policy, obs: &ObservationMessage) -> Result<Prediction, WireError> {
    let result = match &obs.input {
        Input::Cloud(cloud) => {
            policy.act_on_cloud(cloud.clone(), &obs.instruction, obs.gripper_open)
        }
        Input::Cameras(cameras) => {
            let frames: Vec<_> = cameras.iter().map(|(_, c)| c.clone()).collect();
            policy.act(&frames, &obs.instruction, obs.gripper_open)
        }
    };
    result.map_err(policy_error)
}

/// The wire's name for a policy's error.
pub fn policy_error(e: PolicyError) -> WireError {
    match e {
        PolicyError::Observation(m) if m.contains("no point inside the workspace") => {
            WireError::new(ErrorKind::EmptyCloud, m)
        }
        other => WireError::new(ErrorKind::Policy, other.to_string()),
    }
}

/// `{"error": {"kind", "message"}}` bytes.
pub fn error_reply(e: &WireError) -> Vec<u8> {
    encode_error(e)
}

/// The reply bytes for a prediction (heatmaps when asked).
pub fn prediction_reply(p: &Prediction, heatmaps: bool, infer_ms: f64, queue_ms: f64) -> Vec<u8> {
    let maps: Vec<Vec<f32>> = p
        .heatmaps
        .iter()
        .flatten()
        .map(|m| m.values().to_vec())
        .collect();
    let size = p.heatmaps[0][0].size();
    encode_reply(&Reply {
        action: p.action.to_vector(),
        coarse_point: p.coarse.0.to_array(),
        fine_point: p.action.pose.translation.to_array(),
        heatmaps: heatmaps.then_some((&maps[..], size)),
        infer_ms,
        queue_ms,
    })
}
