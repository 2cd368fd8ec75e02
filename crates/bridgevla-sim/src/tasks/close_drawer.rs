//! close_drawer (GemBench level 3, the opposite of open_drawer): the named drawer of the
//! chest starts pulled out; push it back to within 3 cm of shut.

use super::cabinet::{Cabinet, TRAVEL};
use super::{TaskInstance, Variation};
use crate::Result;
use crate::scene::Scene;
use bridgevla_geom::Pose;
use glam::Vec3;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Builds one episode of the task's variation `v`.
pub fn build(scene: &mut Scene, v: &Variation, rng: &mut ChaCha8Rng) -> Result<TaskInstance> {
    // Further back than open_drawer's chest, so that the pulled-out drawer stays in reach.
    let front_x = rng.random_range(0.42..0.5);
    let cabinet = Cabinet::spawn(scene, front_x, rng.random_range(-0.2..0.2));
    let (drawer, out) = (v.index, rng.random_range(0.6..0.85) * TRAVEL);
    let open = Pose::from_translation(cabinet.closed[drawer].translation - Vec3::X * out);
    scene.set_pose(cabinet.drawers[drawer], open);
    let expert = cabinet.close_actions(drawer, out);
    Ok(TaskInstance {
        expert,
        success: Box::new(move |scene, _| cabinet.opening(scene, drawer) < 0.03),
    })
}
