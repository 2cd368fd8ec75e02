//! meat_off_grill (RLBench): take the named piece of meat off the grill and put it on
//! the plate beside it.

use super::{TaskInstance, Variation, pick, place, rests_on_spot};
use crate::Result;
use crate::scene::{BodyKind, Part, Scene, TABLE_TOP};
use bridgevla_geom::Pose;
use glam::Vec3;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

const GRILL_HALF: Vec3 = Vec3::new(0.09, 0.14, 0.04);
const MEAT_HALF: Vec3 = Vec3::new(0.035, 0.022, 0.012);
const PLATE_RADIUS: f32 = 0.08;

/// Builds one episode of the task's variation `v`.
pub fn build(scene: &mut Scene, v: &Variation, rng: &mut ChaCha8Rng) -> Result<TaskInstance> {
    let grill_at = Vec3::new(
        rng.random_range(0.2..0.4),
        rng.random_range(-0.3..-0.05),
        0.0,
    );
    let dark = [0.15, 0.15, 0.15];
    let mut parts = vec![Part::cuboid(
        GRILL_HALF - Vec3::Z * 0.005,
        Vec3::new(0.0, 0.0, -0.005),
        [0.3, 0.3, 0.32],
    )];
    // Bars across the top.
    for k in -4..=4 {
        parts.push(Part::cuboid(
            Vec3::new(GRILL_HALF.x, 0.004, 0.004),
            Vec3::new(0.0, k as f32 * 0.03, GRILL_HALF.z - 0.004),
            dark,
        ));
    }
    let grill = Pose::from_translation(grill_at.with_z(TABLE_TOP + GRILL_HALF.z));
    scene.add_object("grill", BodyKind::Fixed, grill, &parts);
    let grill_top = TABLE_TOP + 2.0 * GRILL_HALF.z;
    let meats = [
        ("chicken", [0.85, 0.6, 0.35], -0.06),
        ("steak", [0.55, 0.15, 0.12], 0.06),
    ];
    let mut target = (0, Vec3::ZERO);
    for (k, (name, colour, dy)) in meats.into_iter().enumerate() {
        let at = grill_at + Vec3::new(0.0, dy, grill_top + MEAT_HALF.z + 0.001);
        let index = scene.add_object(
            name,
            BodyKind::Dynamic,
            Pose::from_translation(at.with_z(grill_top + MEAT_HALF.z + 0.001)),
            &[Part::cuboid(MEAT_HALF, Vec3::ZERO, colour)],
        );
        if k == v.index {
            target = (index, at.with_z(grill_top + MEAT_HALF.z + 0.001));
        }
    }
    let plate_at = Vec3::new(
        rng.random_range(0.1..0.35),
        rng.random_range(0.15..0.3),
        TABLE_TOP + 0.006,
    );
    scene.add_object(
        "plate",
        BodyKind::Fixed,
        Pose::from_translation(plate_at),
        &[Part::cylinder(
            0.006,
            PLATE_RADIUS,
            Vec3::ZERO,
            [0.95, 0.95, 0.95],
        )],
    );
    let (meat, meat_at) = target;
    // Fingers close across the meat's short side (y).
    let mut expert = pick(meat_at, 0.0, 0.15);
    let plate_top = plate_at.z + 0.006;
    expert.extend(place(plate_at.with_z(plate_top + MEAT_HALF.z + 0.01), 0.0));
    Ok(TaskInstance {
        expert,
        success: rests_on_spot(
            meat,
            plate_at,
            PLATE_RADIUS - 0.02,
            [plate_top, plate_top + 0.03],
        ),
    })
}
