//! put_item_in_drawer (RLBench; the real-robot paper's "put the <object> in the
//! <upper/lower> drawer"): open the named drawer, then put the object from the table
//! into it.

use super::cabinet::{Cabinet, TRAVEL, TRAY_HALF};
use super::{TaskInstance, Variation, block_yaw, held, pick, place};
use crate::Result;
use crate::gripper::side_on;
use crate::motion::Action;
use crate::scene::{BodyKind, Part, Scene, TABLE_TOP};
use bridgevla_geom::Pose;
use glam::{Quat, Vec3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

const ITEMS: [(&str, [f32; 3]); 2] = [("block", [0.9, 0.15, 0.1]), ("cup", [0.1, 0.5, 0.9])];
const ITEM_HALF: f32 = 0.02;

fn split(variation: usize) -> (usize, usize) {
    (variation % ITEMS.len(), variation / ITEMS.len())
}

/// Builds one episode of the task's variation `v`.
pub fn build(scene: &mut Scene, v: &Variation, rng: &mut ChaCha8Rng) -> Result<TaskInstance> {
    let (item, drawer) = split(v.index);
    let cabinet = Cabinet::spawn(
        scene,
        rng.random_range(0.36..0.42),
        rng.random_range(0.05..0.2),
    );
    let item_at = Vec3::new(
        rng.random_range(0.0..0.2),
        rng.random_range(-0.35..-0.2),
        TABLE_TOP + ITEM_HALF,
    );
    let (name, colour) = ITEMS[item];
    let part = if item == 0 {
        Part::cuboid(Vec3::splat(ITEM_HALF), Vec3::ZERO, colour)
    } else {
        Part::cylinder(ITEM_HALF, ITEM_HALF, Vec3::ZERO, colour)
    };
    let pose = Pose::new(Quat::from_rotation_z(rng.random_range(-0.7..0.7)), item_at);
    let object = scene.add_object(name, BodyKind::Dynamic, pose, &[part]);
    let opened = TRAVEL - 0.02;
    let mut expert = cabinet.open_actions(drawer, opened, true);
    let handle = cabinet.handle(drawer) - Vec3::X * opened;
    // Back away from the handle before turning to the item.
    expert.push(Action::new(
        side_on(handle - Vec3::X * 0.08, 0.0, false),
        true,
        false,
    ));
    let grasp_yaw = if item == 0 {
        block_yaw(&scene.pose(object))
    } else {
        0.0
    };
    expert.extend(pick(item_at, grasp_yaw, 0.25));
    // Into the part of the tray that is out of the chest.
    let tray = cabinet.closed[drawer].translation - Vec3::X * opened;
    let drop = Vec3::new(
        tray.x - TRAY_HALF.x + 0.07,
        tray.y,
        tray.z + ITEM_HALF + 0.01,
    );
    expert.extend(place(drop, 0.0).into_iter().take(2));
    Ok(TaskInstance {
        expert,
        success: Box::new(move |scene, gripper| {
            let tray = scene.pose(cabinet.drawers[drawer]);
            let local = tray
                .inverse()
                .transform_point(scene.pose(object).translation);
            !held(gripper, object)
                && local.x.abs() < TRAY_HALF.x
                && local.y.abs() < TRAY_HALF.y
                && (0.0..TRAY_HALF.z).contains(&local.z)
        }),
    })
}
