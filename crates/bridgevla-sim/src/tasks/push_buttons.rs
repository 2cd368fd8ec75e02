//! push_buttons (RLBench, one button): press the button of the named colour. Buttons
//! are caps on sprung prismatic joints; success is a press deeper than 8 mm of the
//! named button before any other.

use super::{SuccessCheck, TaskInstance, Variation, colours_with, spread_positions};
use crate::Result;
use crate::gripper::top_down;
use crate::motion::Action;
use crate::scene::{self, BodyKind, Joint, Part, Scene, TABLE_TOP};
use bridgevla_geom::Pose;
use glam::Vec3;
use rand_chacha::ChaCha8Rng;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

const HOUSING_HALF: f32 = 0.02;
const CAP_HALF: f32 = 0.01;
const CAP_RADIUS: f32 = 0.022;
const PRESSED: f32 = 0.008;
/// Height of a resting cap's centre above the table.
pub(crate) const CAP_REST: f32 = 2.0 * HOUSING_HALF + CAP_HALF + 0.001;

/// A button's grey housing, centred at `centre` (its object's frame).
pub(crate) fn housing_part(centre: Vec3) -> Part {
    Part::cuboid(Vec3::new(0.04, 0.04, HOUSING_HALF), centre, [0.3, 0.3, 0.3])
}

/// A whole button of colour `rgb` in one object's frame, centred on its cap.
pub(crate) fn button_parts(rgb: [f32; 3]) -> [Part; 2] {
    let housing_centre = Vec3::new(0.0, 0.0, HOUSING_HALF - CAP_REST);
    [housing_part(housing_centre), cap_part(Vec3::ZERO, rgb)]
}

/// A button's cap of colour `rgb`, centred at `centre` (its object's frame).
pub(crate) fn cap_part(centre: Vec3, rgb: [f32; 3]) -> Part {
    Part::cylinder(CAP_HALF, CAP_RADIUS, centre, rgb)
}

/// Builds one episode of the task's variation `v`: the named button and two others.
pub fn build(scene: &mut Scene, v: &Variation, rng: &mut ChaCha8Rng) -> Result<TaskInstance> {
    let colours = colours_with(v.colour("colour")?, 3, rng);
    press_in_order(scene, &colours, 1, rng)
}

/// push_buttons_in_order (GemBench level 4): the three named buttons, in their order.
pub fn build_in_order(
    scene: &mut Scene,
    v: &Variation,
    rng: &mut ChaCha8Rng,
) -> Result<TaskInstance> {
    let order = ["first", "second", "third"].map(|key| v.colour(key));
    let colours = order.into_iter().collect::<Result<Vec<_>>>()?;
    press_in_order(scene, &colours, 3, rng)
}

/// Buttons of `colours` at random spots; the expert presses the first `targets` in
/// order, and success is that order with no other button pressed in between.
fn press_in_order(
    scene: &mut Scene,
    colours: &[usize],
    targets: usize,
    rng: &mut ChaCha8Rng,
) -> Result<TaskInstance> {
    let spots = spread_positions(rng, colours.len(), [0.05, 0.45], [-0.3, 0.3], 0.15)?;
    let buttons: Vec<Button> = colours
        .iter()
        .zip(&spots)
        .map(|(&colour, &at)| Button::add(scene, colour, at))
        .collect();
    let (targets, others) = buttons.split_at(targets);
    let mut expert: Vec<Action> = Vec::new();
    for button in targets {
        // Fingertips reach 5 mm below the tool centre point.
        let top = button.rest + CAP_HALF;
        let press = button.at.with_z(top - 0.012 + 0.005);
        if let Some(pressed) = expert.last().map(|a| a.pose.translation) {
            // Straight up off the button just pressed, before moving to the next.
            expert.push(Action::new(
                top_down(pressed + Vec3::Z * 0.1, 0.0),
                false,
                true,
            ));
        }
        expert.push(Action::new(
            top_down(button.at.with_z(top + 0.1), 0.0),
            false,
            false,
        ));
        expert.push(Action::new(top_down(press, 0.0), false, true));
    }
    Ok(TaskInstance {
        expert,
        success: pressed_in_order(targets.to_vec(), others.to_vec()),
    })
}

/// A button: its cap's object, the cap's resting height and its place on the table.
#[derive(Clone, Copy)]
struct Button {
    cap: usize,
    rest: f32,
    at: Vec3,
}

impl Button {
    /// A cap on a sprung prismatic joint in a fixed housing, at `at` on the table.
    fn add(scene: &mut Scene, colour: usize, at: Vec3) -> Self {
        let housing = scene.add_object(
            &format!("{}_button_housing", scene::colours()[colour].name),
            BodyKind::Fixed,
            Pose::from_translation(at.with_z(TABLE_TOP + HOUSING_HALF)),
            &[housing_part(Vec3::ZERO)],
        );
        let rest = TABLE_TOP + CAP_REST;
        let cap = scene.add_object(
            &format!("{}_button", scene::colours()[colour].name),
            BodyKind::Dynamic,
            Pose::from_translation(at.with_z(rest)),
            &[cap_part(Vec3::ZERO, scene::colours()[colour].rgb)],
        );
        let anchor = Vec3::new(0.0, 0.0, rest - TABLE_TOP - HOUSING_HALF);
        let spring = Joint::Slide {
            axis: Vec3::Z,
            limits: [-0.015, 0.0],
            spring: Some(60.0),
        };
        scene.join(housing, cap, anchor, spring);
        Self { cap, rest, at }
    }

    fn pressed(&self, scene: &Scene) -> bool {
        self.rest - scene.pose(self.cap).translation.z > PRESSED
    }
}

/// Success once every target has been pressed in order and the last is held down;
/// pressing another button, or a target out of turn, fails the episode (checked at every
/// frame).
fn pressed_in_order(targets: Vec<Button>, others: Vec<Button>) -> SuccessCheck {
    let wrong = AtomicBool::new(false);
    let reached = AtomicUsize::new(0);
    Box::new(move |scene, _| {
        let next = reached.load(Ordering::Relaxed);
        let early = targets.iter().skip(next + 1).any(|b| b.pressed(scene));
        if early || others.iter().any(|b| b.pressed(scene)) {
            wrong.store(true, Ordering::Relaxed);
        }
        if next + 1 < targets.len() && targets[next].pressed(scene) {
            reached.store(next + 1, Ordering::Relaxed);
        }
        let last = targets.last().is_some_and(|b| b.pressed(scene));
        !wrong.load(Ordering::Relaxed)
            && reached.load(Ordering::Relaxed) + 1 == targets.len()
            && last
    })
}
