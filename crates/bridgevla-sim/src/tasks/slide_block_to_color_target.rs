//! slide_block_to_color_target (RLBench): push a block across the table onto the square
//! target of the named colour, with the fingers closed (a contact-rich, collision-
//! ignoring motion).

use super::{TaskInstance, Variation};
use crate::Result;
use crate::gripper::top_down;
use crate::motion::Action;
use crate::scene::{BodyKind, Part, Scene, TABLE_TOP, colours};
use bridgevla_geom::Pose;
use glam::{Quat, Vec3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

const BLOCK: f32 = 0.025;
const TARGET: f32 = 0.05;
const TARGETS: [usize; 4] = [1, 2, 5, 3];

/// Builds one episode of the task's variation `v`.
pub fn build(scene: &mut Scene, v: &Variation, rng: &mut ChaCha8Rng) -> Result<TaskInstance> {
    // The block sits in the middle of the table; the targets lie around it.
    let block_at = Vec3::new(
        rng.random_range(0.15..0.35),
        rng.random_range(-0.1..0.1),
        0.0,
    );
    let offset = rng.random_range(0.0..std::f32::consts::TAU);
    let mut goal = Vec3::ZERO;
    for (k, &colour) in TARGETS.iter().enumerate() {
        let a = offset + k as f32 * std::f32::consts::FRAC_PI_2;
        let at = block_at + Vec3::new(a.cos(), a.sin(), 0.0) * rng.random_range(0.16..0.2);
        let pose = Pose::from_translation(at.with_z(TABLE_TOP + 0.0005));
        scene.add_object(
            &format!("{}_target", colours()[colour].name),
            BodyKind::Fixed,
            pose,
            &[Part::marker(TARGET, Vec3::ZERO, colours()[colour].rgb)],
        );
        if k == v.index {
            goal = at;
        }
    }
    let dir = (goal - block_at).normalize_or(Vec3::X);
    let push_yaw = dir.y.atan2(dir.x);
    let block = scene.add_object(
        "block",
        BodyKind::Dynamic,
        Pose::new(
            Quat::from_rotation_z(push_yaw),
            block_at.with_z(TABLE_TOP + BLOCK),
        ),
        &[Part::cuboid(
            Vec3::splat(BLOCK),
            Vec3::ZERO,
            [0.9, 0.9, 0.9],
        )],
    );
    // Closed fingers (x half 0.01) touch the block's back face; push until the
    // block's centre is on the target.
    let contact = BLOCK + 0.01 + 0.005;
    let height = TABLE_TOP + 0.02;
    let start = block_at - dir * (contact + 0.04);
    let end = goal - dir * contact;
    let expert = vec![
        Action::new(top_down(start.with_z(height + 0.1), push_yaw), false, false),
        Action::new(top_down(start.with_z(height), push_yaw), false, false),
        Action::new(top_down(end.with_z(height), push_yaw), false, true),
    ];
    Ok(TaskInstance {
        expert,
        success: Box::new(move |scene, _| {
            let p = scene.pose(block).translation;
            (p.x - goal.x).abs() < TARGET
                && (p.y - goal.y).abs() < TARGET
                && p.z < TABLE_TOP + 2.0 * BLOCK
        }),
    })
}
