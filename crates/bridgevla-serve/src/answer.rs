//! One request, one reply: decode, act, encode. Every failure becomes an error reply,
//! never a panic or a dropped connection; the caller stays ready for the next message.

use crate::codec::{ErrorKind, WireError};
use crate::message::{Reply, decode_observation, encode_error, encode_reply};
use bridgevla_policy::{Policy, PolicyError, Prediction};
use std::time::Instant;

/// The reply bytes for one observation frame of at most `max_bytes`, acted on here
/// (without the server's queue).
pub fn answer(policy: &Policy, frame: &[u8], max_bytes: usize, queue_ms: f64) -> Vec<u8> {
    let started = Instant::now();
    let result = decode_observation(frame, max_bytes).and_then(|obs| {
        let heatmaps = obs.return_heatmaps;
        let r = obs.into_request()?;
        let prediction = policy
            .act_on_cloud(r.cloud, &r.instruction, r.state)
            .map_err(policy_error)?;
        Ok((heatmaps, prediction))
    });
    match result {
        Ok((heatmaps, prediction)) => {
            let infer_ms = started.elapsed().as_secs_f64() * 1e3;
            prediction_reply(&prediction, heatmaps, infer_ms, queue_ms)
        }
        Err(e) => encode_error(&e),
    }
}

/// The wire's name for a policy's error.
pub fn policy_error(e: PolicyError) -> WireError {
    match e {
        e @ PolicyError::EmptyWorkspace => WireError::new(ErrorKind::EmptyCloud, e.to_string()),
        PolicyError::NeedsActionsTaken(m) => {
            WireError::new(ErrorKind::MissingKey, format!("no \"actions_taken\": {m}"))
        }
        other => WireError::new(ErrorKind::Policy, other.to_string()),
    }
}

/// The reply bytes for a prediction (heatmaps when asked).
pub fn prediction_reply(p: &Prediction, heatmaps: bool, infer_ms: f64, queue_ms: f64) -> Vec<u8> {
    // The six maps are copied out only when asked for.
    let maps: Vec<Vec<f32>> = if heatmaps {
        let all = p.heatmaps.iter().flatten();
        all.map(|m| m.values().to_vec()).collect()
    } else {
        Vec::new()
    };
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
