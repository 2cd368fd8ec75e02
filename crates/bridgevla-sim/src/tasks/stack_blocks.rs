//! stack_blocks (RLBench, two high): put the named block on top of the other block of
//! its pair; a third block is a distractor.

use super::{
    Task, TaskInfo, TaskInstance, block_yaw, colours_with, pick, place, rests_at, spread_positions,
    yaw,
};
use crate::Result;
use crate::scene::{BodyKind, COLOURS, Part, Scene, TABLE_TOP};
use bridgevla_geom::Pose;
use glam::{Quat, Vec3};
use rand_chacha::ChaCha8Rng;

pub struct StackBlocks;

const BLOCK: f32 = 0.025;
/// Variation = colour of the block to move; the base block is always green.
const MOVED: [usize; 6] = [0, 2, 3, 4, 5, 6];
const BASE: usize = 1;

const INFO: TaskInfo = TaskInfo {
    name: "stack_blocks",
    variations: MOVED.len(),
    phrasings: &[
        "stack the {colour} block on the green block",
        "put the {colour} block on top of the green block",
        "place the {colour} cube onto the green cube",
    ],
    manipulated: &["{colour}_block"],
    receiving: &["green_block"],
    named_by_colour: &["{colour}_block", "green_block"],
};

impl Task for StackBlocks {
    fn info(&self) -> &'static TaskInfo {
        &INFO
    }

    fn words(&self, variation: usize) -> Vec<(&'static str, &'static str)> {
        vec![("colour", COLOURS[MOVED[variation]].0)]
    }

    fn build(
        &self,
        scene: &mut Scene,
        variation: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<TaskInstance> {
        let moved_colour = MOVED[variation];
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
                &format!("{}_block", COLOURS[*colour].0),
                BodyKind::Dynamic,
                pose,
                &[Part::cuboid(
                    Vec3::splat(BLOCK),
                    Vec3::ZERO,
                    COLOURS[*colour].1,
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
}
