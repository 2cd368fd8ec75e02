//! open_drawer (RLBench): pull the named drawer of a chest at least 15 cm open.

use super::cabinet::{Cabinet, TRAVEL};
use super::{TaskInstance, Variation};
use crate::Result;
use crate::scene::Scene;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Builds one episode of the task's variation `v`.
pub fn build(scene: &mut Scene, v: &Variation, rng: &mut ChaCha8Rng) -> Result<TaskInstance> {
    let cabinet = Cabinet::spawn(
        scene,
        rng.random_range(0.3..0.42),
        rng.random_range(-0.2..0.2),
    );
    let drawer = v.index;
    let expert = cabinet.open_actions(drawer, TRAVEL - 0.02, false);
    Ok(TaskInstance {
        expert,
        success: Box::new(move |scene, _| cabinet.opening(scene, drawer) > 0.15),
    })
}
