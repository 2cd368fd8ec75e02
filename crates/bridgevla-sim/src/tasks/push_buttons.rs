//! push_buttons (RLBench, one button): press the button of the named colour. Buttons
//! are caps on sprung prismatic joints; success is a press deeper than 8 mm of the
//! named button before any other.

use super::{TaskInstance, Variation, colours_with, spread_positions};
use crate::Result;
use crate::gripper::top_down;
use crate::motion::Action;
use crate::scene::{BodyKind, COLOURS, Part, Scene, TABLE_TOP};
use bridgevla_geom::Pose;
use glam::Vec3;
use rand_chacha::ChaCha8Rng;
use std::sync::atomic::{AtomicBool, Ordering};

const HOUSING_HALF: f32 = 0.02;
const CAP_HALF: f32 = 0.01;
const CAP_RADIUS: f32 = 0.022;
const PRESSED: f32 = 0.008;

/// Builds one episode of the task's variation `v`.
pub fn build(scene: &mut Scene, v: &Variation, rng: &mut ChaCha8Rng) -> Result<TaskInstance> {
    let colours = colours_with(v.colour("colour")?, 3, rng);
    let spots = spread_positions(rng, 3, [0.05, 0.45], [-0.3, 0.3], 0.15)?;
    let mut target = (0, 0.0, Vec3::ZERO);
    let mut others = Vec::new();
    for (k, (&colour, at)) in colours.iter().zip(&spots).enumerate() {
        let housing = scene.add_object(
            &format!("{}_button_housing", COLOURS[colour].0),
            BodyKind::Fixed,
            Pose::from_translation(at.with_z(TABLE_TOP + HOUSING_HALF)),
            &[Part::cuboid(
                Vec3::new(0.04, 0.04, HOUSING_HALF),
                Vec3::ZERO,
                [0.3, 0.3, 0.3],
            )],
        );
        let rest = TABLE_TOP + 2.0 * HOUSING_HALF + CAP_HALF + 0.001;
        let cap = scene.add_object(
            &format!("{}_button", COLOURS[colour].0),
            BodyKind::Dynamic,
            Pose::from_translation(at.with_z(rest)),
            &[Part::cylinder(
                CAP_HALF,
                CAP_RADIUS,
                Vec3::ZERO,
                COLOURS[colour].1,
            )],
        );
        scene.slide(
            housing,
            cap,
            Vec3::Z,
            Vec3::new(0.0, 0.0, rest - TABLE_TOP - HOUSING_HALF),
            [-0.015, 0.0],
            Some(60.0),
        );
        if k == 0 {
            target = (cap, rest, *at);
        } else {
            others.push((cap, rest));
        }
    }
    let (cap, rest, at) = target;
    // Fingertips reach 5 mm below the tool centre point.
    let top = rest + CAP_HALF;
    let press = top - 0.012 + 0.005;
    let expert = vec![
        Action::new(top_down(at.with_z(top + 0.1), 0.0), false, false),
        Action::new(top_down(at.with_z(press), 0.0), false, true),
    ];
    // Pressing another button first fails the episode (checked at every frame).
    let wrong = AtomicBool::new(false);
    Ok(TaskInstance {
        expert,
        success: Box::new(move |scene, _| {
            let pressed =
                |(cap, rest): (usize, f32)| rest - scene.pose(cap).translation.z > PRESSED;
            if others.iter().any(|&o| pressed(o)) {
                wrong.store(true, Ordering::Relaxed);
            }
            !wrong.load(Ordering::Relaxed) && pressed((cap, rest))
        }),
    })
}
