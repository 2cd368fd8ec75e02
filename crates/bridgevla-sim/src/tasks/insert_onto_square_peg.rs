//! insert_onto_square_peg (RLBench): pick up a square ring and drop it over the peg of
//! the named colour. The ring is four bars around an 4 cm hole; the pegs are 2.4 cm
//! square, so the ring must be both placed and turned to within a few millimetres.

use super::{TaskInstance, Variation, colours_with, pick, spread_positions, yaw};
use crate::Result;
use crate::gripper::top_down;
use crate::motion::Action;
use crate::scene::{self, BodyKind, Part, Scene, TABLE_TOP};
use bridgevla_geom::Pose;
use glam::{Quat, Vec3};
use rand_chacha::ChaCha8Rng;

pub(crate) const PEG_HALF: Vec3 = Vec3::new(0.02, 0.02, 0.04);
const HOLE: f32 = 0.03;
const BAR: f32 = 0.01;
const RING_HALF_HEIGHT: f32 = 0.008;

/// Builds one episode of the task's variation `v`.
pub fn build(scene: &mut Scene, v: &Variation, rng: &mut ChaCha8Rng) -> Result<TaskInstance> {
    let colours = colours_with(v.colour("colour")?, 3, rng);
    let spots = spread_positions(rng, 2, [0.05, 0.45], [-0.3, 0.3], 0.25)?;
    // Three pegs in a row on a base.
    let base_pose = Pose::from_translation(spots[0].with_z(TABLE_TOP + 0.01));
    let mut parts = vec![Part::cuboid(
        Vec3::new(0.05, 0.2, 0.01),
        Vec3::ZERO,
        [0.35, 0.25, 0.15],
    )];
    for (k, &c) in colours.iter().enumerate() {
        let y = (k as f32 - 1.0) * 0.13;
        parts.push(Part::cuboid(
            PEG_HALF,
            Vec3::new(0.0, y, 0.01 + PEG_HALF.z),
            scene::colours()[c].rgb,
        ));
    }
    let pegs_order: Vec<f32> = (0..3).map(|k| (k as f32 - 1.0) * 0.13).collect();
    scene.add_object("pegs", BodyKind::Fixed, base_pose, &parts);
    let peg_top = TABLE_TOP + 0.02 + 2.0 * PEG_HALF.z;
    let peg_at = base_pose.translation + Vec3::new(0.0, pegs_order[0], 0.0);
    // The ring: four bars around the hole.
    let span = HOLE + BAR;
    let long = Vec3::new(BAR, HOLE + 2.0 * BAR, RING_HALF_HEIGHT);
    let wide = Vec3::new(HOLE, BAR, RING_HALF_HEIGHT);
    let orange = scene::colours()[6].rgb;
    let ring_parts = [
        Part::cuboid(long, Vec3::new(span, 0.0, 0.0), orange),
        Part::cuboid(long, Vec3::new(-span, 0.0, 0.0), orange),
        Part::cuboid(wide, Vec3::new(0.0, span, 0.0), orange),
        Part::cuboid(wide, Vec3::new(0.0, -span, 0.0), orange),
    ];
    let ring_yaw = yaw(rng, 0.6);
    let ring_pose = Pose::new(
        Quat::from_rotation_z(ring_yaw),
        spots[1].with_z(TABLE_TOP + RING_HALF_HEIGHT),
    );
    let ring = scene.add_object("ring", BodyKind::Dynamic, ring_pose, &ring_parts);
    // Grasp the +x bar across its width; place with the ring square to the pegs.
    let grasp_at = ring_pose.transform_point(Vec3::new(span, 0.0, 0.0));
    let quarter = std::f32::consts::FRAC_PI_2;
    let mut expert = pick(grasp_at, ring_yaw + quarter, 0.15);
    let over = peg_at + Vec3::new(span, 0.0, 0.0);
    let drop_z = peg_top + RING_HALF_HEIGHT + 0.01;
    expert.push(Action::new(
        top_down(over.with_z(drop_z + 0.08), quarter),
        false,
        false,
    ));
    expert.push(Action::new(
        top_down(over.with_z(drop_z), quarter),
        true,
        false,
    ));
    Ok(TaskInstance {
        expert,
        success: Box::new(move |scene, gripper| {
            // Around the peg (within the hole's play on each axis) and lowered.
            let p = scene.pose(ring).translation - peg_at;
            let play = HOLE - PEG_HALF.x + 0.003;
            !super::held(gripper, ring)
                && p.x.abs() < play
                && p.y.abs() < play
                && p.z + peg_at.z < peg_top - 0.01
        }),
    })
}
