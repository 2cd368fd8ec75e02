//! close_jar (RLBench, without the screwing turn): put the lid on the jar of the named
//! colour; a second jar is a distractor.

use super::{TaskInstance, Variation, colours_with, pick, place, rests_at, spread_positions};
use crate::Result;
use crate::scene::{self, BodyKind, Part, Scene, TABLE_TOP};
use bridgevla_geom::Pose;
use glam::Vec3;
use rand_chacha::ChaCha8Rng;

pub(crate) const JAR_HALF: f32 = 0.05;
const RADIUS: f32 = 0.03;
const LID_HALF: f32 = 0.012;

/// A jar of colour `rgb`, centred on its object's origin.
pub(crate) fn jar_part(rgb: [f32; 3]) -> Part {
    Part::cylinder(JAR_HALF, RADIUS, Vec3::ZERO, rgb)
}

/// Builds one episode of the task's variation `v`.
pub fn build(scene: &mut Scene, v: &Variation, rng: &mut ChaCha8Rng) -> Result<TaskInstance> {
    let colours = colours_with(v.colour("colour")?, 2, rng);
    let spots = spread_positions(rng, 3, [0.0, 0.5], [-0.3, 0.3], 0.16)?;
    let mut jars = Vec::new();
    for (&colour, at) in colours.iter().zip(&spots) {
        jars.push(scene.add_object(
            &format!("{}_jar", scene::colours()[colour].name),
            BodyKind::Dynamic,
            Pose::from_translation(at.with_z(TABLE_TOP + JAR_HALF)),
            &[jar_part(scene::colours()[colour].rgb)],
        ));
    }
    let lid = scene.add_object(
        "lid",
        BodyKind::Dynamic,
        Pose::from_translation(spots[2].with_z(TABLE_TOP + LID_HALF)),
        &[Part::cylinder(
            LID_HALF,
            RADIUS,
            Vec3::ZERO,
            [0.75, 0.75, 0.78],
        )],
    );
    let jar = jars[0];
    let jar_at = scene.pose(jar).translation;
    let top = jar_at.z + JAR_HALF;
    let mut expert = pick(scene.pose(lid).translation, 0.0, 0.2);
    expert.extend(place(jar_at.with_z(top + LID_HALF + 0.01), 0.0));
    Ok(TaskInstance {
        expert,
        success: Box::new(move |scene, gripper| {
            let jar_now = scene.pose(jar).translation;
            let z = jar_now.z + JAR_HALF + LID_HALF;
            rests_at(scene, gripper, lid, jar_now, 0.015, [z - 0.008, z + 0.008])
        }),
    })
}
