//! stack_blocks (RLBench, two high): put the named block on top of the other block of
//! its pair; a third block is a distractor.

use super::{
    TaskInstance, Variation, block_yaw, colours_with, pick, place, rests_at, spread_positions, yaw,
};
use crate::Result;
use crate::scene::{self, BodyKind, Part, Scene, TABLE_TOP};
use bridgevla_geom::Pose;
use glam::{Quat, Vec3};
use rand_chacha::ChaCha8Rng;

const BLOCK: f32 = 0.025;
/// Variation = colour of the block to move; the base block is always green.
const BASE: usize = 1;

/// Builds one episode of the task's variation `v`.
pub fn build(scene: &mut Scene, v: &Variation, rng: &mut ChaCha8Rng) -> Result<TaskInstance> {
    let moved_colour = v.colour("colour")?;
    let mut colours = vec![moved_colour, BASE];
    colours.extend(
        colours_with(moved_colour, 4, rng)
            .into_iter()
            .filter(|c| *c != BASE)
            .skip(1)
            .take(1),
    );
    let spots = spread_positions(rng, 3, [0.0, 0.5], [-0.35, 0.35], 0.15)?;
    let mut indices = Vec::new();
    for (colour, at) in colours.iter().zip(&spots) {
        let pose = Pose::new(
            Quat::from_rotation_z(yaw(rng, std::f32::consts::FRAC_PI_4)),
            at.with_z(TABLE_TOP + BLOCK),
        );
        indices.push(scene.add_object(
            &format!("{}_block", scene::colours()[*colour].name),
            BodyKind::Dynamic,
            pose,
            &[Part::cuboid(
                Vec3::splat(BLOCK),
                Vec3::ZERO,
                scene::colours()[*colour].rgb,
            )],
        ));
    }
    let (moved, base) = (indices[0], indices[1]);
    let (from, to) = (scene.pose(moved), scene.pose(base));
    let mut expert = pick(from.translation, block_yaw(&from), 0.15);
    // Turn the held block to the base block's yaw (same grasp offset).
    let turn = block_yaw(&to);
    expert.extend(place(to.translation + Vec3::Z * (2.0 * BLOCK + 0.01), turn));
    let base_at = to.translation;
    Ok(TaskInstance {
        expert,
        success: Box::new(move |scene, gripper| {
            let top = base_at.z + 2.0 * BLOCK;
            rests_at(
                scene,
                gripper,
                moved,
                scene.pose(base).translation,
                0.02,
                [top - 0.01, top + 0.01],
            )
        }),
    })
}
