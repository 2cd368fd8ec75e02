//! reach_and_drag (RLBench): pick up a stick and use it to drag a cube back onto the
//! target of the named colour.

use super::{TaskInstance, Variation, pick};
use crate::Result;
use crate::gripper::top_down;
use crate::motion::Action;
use crate::scene::{BodyKind, Part, Scene, TABLE_TOP, colours};
use bridgevla_geom::Pose;
use glam::{Quat, Vec3};
use rand::Rng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

const TARGETS: [usize; 4] = [0, 1, 2, 3];
const CUBE: f32 = 0.025;
const STICK_HALF: Vec3 = Vec3::new(0.012, 0.15, 0.012);
const TARGET: f32 = 0.05;

/// Builds one episode of the task's variation `v`.
pub fn build(scene: &mut Scene, v: &Variation, rng: &mut ChaCha8Rng) -> Result<TaskInstance> {
    // Cube far from the robot; the targets in a line between it and the robot (in
    // a random order), so that the variation is how far to drag it.
    let cube_at = Vec3::new(
        rng.random_range(0.52..0.56),
        rng.random_range(-0.1..0.15),
        TABLE_TOP + CUBE,
    );
    let mut order: Vec<usize> = (0..TARGETS.len()).collect();
    order.shuffle(rng);
    let mut goal = Vec3::ZERO;
    for (slot, &k) in order.iter().enumerate() {
        let at = Vec3::new(
            cube_at.x - 0.12 * (slot + 1) as f32,
            cube_at.y,
            TABLE_TOP + 0.0005,
        );
        let colour = TARGETS[k];
        scene.add_object(
            &format!("{}_target", colours()[colour].name),
            BodyKind::Fixed,
            Pose::from_translation(at),
            &[Part::marker(TARGET, Vec3::ZERO, colours()[colour].rgb)],
        );
        if k == v.index {
            goal = at;
        }
    }
    let cube = scene.add_object(
        "cube",
        BodyKind::Dynamic,
        Pose::from_translation(cube_at),
        &[Part::cuboid(Vec3::splat(CUBE), Vec3::ZERO, [0.9, 0.9, 0.9])],
    );
    let stick_yaw = rng.random_range(-0.3..0.3f32);
    let stick_at = Vec3::new(
        rng.random_range(0.05..0.15),
        rng.random_range(-0.32..-0.28),
        TABLE_TOP + STICK_HALF.z,
    );
    let stick_pose = Pose::new(Quat::from_rotation_z(stick_yaw), stick_at);
    scene.add_object(
        "stick",
        BodyKind::Dynamic,
        stick_pose,
        &[Part::cuboid(STICK_HALF, Vec3::ZERO, [0.4, 0.25, 0.1])],
    );
    // Hold the stick 3 cm from its -y end; fingers across its width (local x).
    let grip_local = Vec3::new(0.0, -STICK_HALF.y + 0.03, 0.0);
    let grasp = stick_pose.transform_point(grip_local);
    let quarter = std::f32::consts::FRAC_PI_2;
    let mut expert = pick(grasp, stick_yaw + quarter, 0.12);
    // Held square to the world, the stick's centre is `-grip_local` from the tool.
    let offset = -grip_local;
    let height = TABLE_TOP + STICK_HALF.z + 0.004;
    let behind = Vec3::new(cube_at.x + CUBE + STICK_HALF.x + 0.02, goal.y, height) - offset;
    let end = Vec3::new(goal.x + CUBE + STICK_HALF.x, goal.y, height) - offset;
    expert.push(Action::new(
        top_down(behind + Vec3::Z * 0.1, quarter),
        false,
        false,
    ));
    expert.push(Action::new(top_down(behind, quarter), false, false));
    expert.push(Action::new(top_down(end, quarter), false, true));
    Ok(TaskInstance {
        expert,
        success: Box::new(move |scene, _| {
            let p = scene.pose(cube).translation;
            (p.x - goal.x).abs() < TARGET && (p.y - goal.y).abs() < TARGET
        }),
    })
}
