//! The real-robot paper's "place the <colour> block in the <colour> plate": two blocks
//! and two plates of different colours; the named block must end up resting on the
//! named plate.

use super::{
    TaskInstance, Variation, block_yaw, other_than, pick, place, rests_on_spot, spread_positions,
    yaw,
};
use crate::Result;
use crate::scene::{BodyKind, Part, Scene, TABLE_TOP, colours};
use bridgevla_geom::Pose;
use glam::{Quat, Vec3};
use rand_chacha::ChaCha8Rng;

const BLOCK: f32 = 0.025;
const PLATE_RADIUS: f32 = 0.08;
const PLATE_HALF: f32 = 0.006;
/// The block and plate colours of the variations (the catalog pairs each block colour
/// with each plate colour); the distractor block and plate take another of them.
const BLOCKS: [usize; 4] = [0, 1, 2, 3];
const PLATES: [usize; 4] = [4, 5, 8, 6];

/// Builds one episode of the task's variation `v`.
pub fn build(scene: &mut Scene, v: &Variation, rng: &mut ChaCha8Rng) -> Result<TaskInstance> {
    let (b, p) = (v.colour("block")?, v.colour("plate")?);
    let other_block = other_than(rng, &BLOCKS, b);
    let other_plate = other_than(rng, &PLATES, p);
    let spots = spread_positions(rng, 4, [0.0, 0.5], [-0.35, 0.35], 0.2)?;
    let mut block = 0;
    let mut plate_at = Vec3::ZERO;
    for (i, (colour, is_plate)) in [
        (b, false),
        (other_block, false),
        (p, true),
        (other_plate, true),
    ]
    .into_iter()
    .enumerate()
    {
        let at = spots[i];
        if is_plate {
            let pose = Pose::from_translation(at.with_z(TABLE_TOP + PLATE_HALF));
            scene.add_object(
                &format!("{}_plate", colours()[colour].name.as_str()),
                BodyKind::Fixed,
                pose,
                &[Part::cylinder(
                    PLATE_HALF,
                    PLATE_RADIUS,
                    Vec3::ZERO,
                    colours()[colour].rgb,
                )],
            );
            if i == 2 {
                plate_at = pose.translation;
            }
        } else {
            let a = yaw(rng, std::f32::consts::FRAC_PI_4);
            let pose = Pose::new(Quat::from_rotation_z(a), at.with_z(TABLE_TOP + BLOCK));
            let index = scene.add_object(
                &format!("{}_block", colours()[colour].name.as_str()),
                BodyKind::Dynamic,
                pose,
                &[Part::cuboid(
                    Vec3::splat(BLOCK),
                    Vec3::ZERO,
                    colours()[colour].rgb,
                )],
            );
            if i == 0 {
                block = index;
            }
        }
    }
    let block_pose = scene.pose(block);
    let a = block_yaw(&block_pose);
    let mut expert = pick(block_pose.translation, a, 0.15);
    let top = plate_at.z + PLATE_HALF;
    expert.extend(place(plate_at.with_z(top + BLOCK + 0.01), a));
    Ok(TaskInstance {
        expert,
        success: rests_on_spot(
            block,
            plate_at,
            PLATE_RADIUS - 0.01,
            [top, top + BLOCK + 0.01],
        ),
    })
}
