//! stack_blocks (RLBench, two high): put the named block on top of the other block of
//! its pair; a third block is a distractor. GemBench-style level 4 chains it: the
//! third block, named too, goes on top of the first (three high).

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

/// Three blocks of `colours` on spread spots, each at its own yaw; their object indices.
fn add_blocks(scene: &mut Scene, colours: &[usize], rng: &mut ChaCha8Rng) -> Result<Vec<usize>> {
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
    Ok(indices)
}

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
    let indices = add_blocks(scene, &colours, rng)?;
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

/// Three high: the `first` block on the green one, then the `second` on the `first`.
pub fn build_three(scene: &mut Scene, v: &Variation, rng: &mut ChaCha8Rng) -> Result<TaskInstance> {
    let colours = [v.colour("first")?, BASE, v.colour("second")?];
    let indices = add_blocks(scene, &colours, rng)?;
    let (first, base, second) = (indices[0], indices[1], indices[2]);
    let (a, b, c) = (scene.pose(first), scene.pose(base), scene.pose(second));
    let turn = block_yaw(&b);
    let mut expert = pick(a.translation, block_yaw(&a), 0.15);
    expert.extend(place(b.translation + Vec3::Z * (2.0 * BLOCK + 0.01), turn));
    expert.extend(pick(c.translation, block_yaw(&c), 0.15));
    expert.extend(place(b.translation + Vec3::Z * (4.0 * BLOCK + 0.01), turn));
    let base_z = b.translation.z;
    Ok(TaskInstance {
        expert,
        success: Box::new(move |scene, gripper| {
            let on = |upper: usize, lower: usize, level: f32| {
                let top = base_z + level * 2.0 * BLOCK;
                let under = scene.pose(lower).translation;
                rests_at(scene, gripper, upper, under, 0.02, [top - 0.01, top + 0.01])
            };
            on(first, base, 1.0) && on(second, first, 2.0)
        }),
    })
}
