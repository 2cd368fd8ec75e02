//! put_groceries_in_cupboard (RLBench): grasp the named grocery item from the side,
//! lift it and put it on the cupboard's shelf (open front facing the robot).

use super::{TaskInstance, Variation, held};
use crate::Result;
use crate::gripper::side_on;
use crate::motion::Action;
use crate::scene::{BodyKind, Part, Scene, TABLE_TOP};
use bridgevla_geom::Pose;
use glam::Vec3;
use rand::Rng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

/// Name, colour, half extents (the fingers close across y, which is at most 3.2 cm).
pub(crate) const GROCERIES: [(&str, [f32; 3], Vec3); 5] = [
    ("soup", [0.8, 0.1, 0.1], Vec3::new(0.025, 0.025, 0.045)),
    ("spam", [0.2, 0.3, 0.8], Vec3::new(0.035, 0.022, 0.04)),
    ("sugar", [0.95, 0.95, 0.9], Vec3::new(0.02, 0.03, 0.05)),
    ("coffee", [0.35, 0.2, 0.1], Vec3::new(0.025, 0.025, 0.055)),
    ("mustard", [0.95, 0.8, 0.1], Vec3::new(0.02, 0.028, 0.06)),
];
const SHELF_HEIGHT: f32 = 0.22;
const INNER: Vec3 = Vec3::new(0.1, 0.2, 0.1);
const WALL: f32 = 0.01;

/// Builds one episode of the task's variation `v`.
pub fn build(scene: &mut Scene, v: &Variation, rng: &mut ChaCha8Rng) -> Result<TaskInstance> {
    let front_x = rng.random_range(0.4..0.48);
    let y = rng.random_range(-0.15..0.15);
    let shelf = Vec3::new(front_x + INNER.x, y, TABLE_TOP + SHELF_HEIGHT);
    scene.add_object(
        "cupboard",
        BodyKind::Fixed,
        Pose::from_translation(shelf),
        &cupboard_parts(),
    );
    let item = add_groceries(scene, v.index, rng);
    let at = scene.pose(item).translation;
    let expert = expert_actions(at, GROCERIES[v.index].2, shelf, front_x);
    Ok(TaskInstance {
        expert,
        success: Box::new(move |scene, gripper| {
            let p = scene.pose(item).translation - shelf;
            !held(gripper, item)
                && p.x.abs() < INNER.x
                && p.y.abs() < INNER.y
                && (0.0..2.0 * INNER.z).contains(&p.z)
                && scene.speed(item) < 0.05
        }),
    })
}

/// The cupboard, relative to the centre of its shelf: floor (the shelf), roof, back and
/// sides, raised on a solid stand.
fn cupboard_parts() -> [Part; 6] {
    let white = [0.85, 0.85, 0.8];
    let [left, right] = Part::side_walls(INNER, WALL, white);
    [
        Part::cuboid(
            Vec3::new(INNER.x, INNER.y + WALL, WALL),
            Vec3::new(0.0, 0.0, -WALL),
            white,
        ),
        Part::cuboid(
            Vec3::new(INNER.x, INNER.y + WALL, WALL),
            Vec3::new(0.0, 0.0, 2.0 * INNER.z + WALL),
            white,
        ),
        Part::cuboid(
            Vec3::new(WALL, INNER.y + WALL, INNER.z + WALL),
            Vec3::new(INNER.x + WALL, 0.0, INNER.z),
            white,
        ),
        left,
        right,
        Part::cuboid(
            Vec3::new(INNER.x, INNER.y, SHELF_HEIGHT / 2.0 - WALL),
            Vec3::new(0.0, 0.0, -SHELF_HEIGHT / 2.0 - WALL),
            [0.5, 0.5, 0.48],
        ),
    ]
}

/// Whether grocery `g` of [`GROCERIES`] is a can (soup, coffee: a cylinder) rather
/// than a box.
pub(crate) fn is_can(g: usize) -> bool {
    matches!(GROCERIES[g].0, "soup" | "coffee")
}

/// Grocery `g` of [`GROCERIES`], centred on its object's origin.
pub(crate) fn grocery_part(g: usize) -> Part {
    let (_, colour, half) = GROCERIES[g];
    if is_can(g) {
        Part::cylinder(half.z, half.x, Vec3::ZERO, colour)
    } else {
        Part::cuboid(half, Vec3::ZERO, colour)
    }
}

/// The named item and two others, standing in a row on the table in front of the
/// cupboard, 20 cm apart so that the palm passes between them; the named one's index.
fn add_groceries(scene: &mut Scene, variation: usize, rng: &mut ChaCha8Rng) -> usize {
    let mut names: Vec<usize> = (0..GROCERIES.len()).filter(|&g| g != variation).collect();
    names.shuffle(rng);
    names.truncate(2);
    names.insert(rng.random_range(0..=2), variation);
    let y0 = rng.random_range(-0.1..0.1);
    let mut item = 0;
    for (slot, &g) in names.iter().enumerate() {
        let (name, _, half) = GROCERIES[g];
        let at = Vec3::new(
            rng.random_range(0.0..0.2),
            y0 + (slot as f32 - 1.0) * 0.2,
            TABLE_TOP + half.z,
        );
        let index = scene.add_object(
            name,
            BodyKind::Dynamic,
            Pose::from_translation(at),
            &[grocery_part(g)],
        );
        if g == variation {
            item = index;
        }
    }
    item
}

/// The expert: a side grasp of the item at `at` (half-extents `half`) at its middle,
/// or higher where the palm would not clear the table (so that it holds a resized item
/// too), lifted to the shelf's height, through the
/// cupboard's front (at `front_x`) onto the shelf, released, and back out.
fn expert_actions(at: Vec3, half: Vec3, shelf: Vec3, front_x: f32) -> Vec<Action> {
    let grasp = at.with_z(at.z.max(TABLE_TOP + 0.045));
    let lift_z = shelf.z + (grasp.z - (at.z - half.z)) + 0.015;
    let inside = Vec3::new(shelf.x - 0.01, shelf.y, lift_z);
    let front = Vec3::new(front_x - 0.12, shelf.y, lift_z);
    vec![
        Action::new(side_on(grasp - Vec3::X * 0.1, 0.0, false), true, false),
        Action::new(side_on(grasp, 0.0, false), false, false),
        Action::new(
            side_on(grasp.with_z(lift_z + 0.05), 0.0, false),
            false,
            false,
        ),
        Action::new(side_on(front, 0.0, false), false, false),
        Action::new(side_on(inside, 0.0, false), true, false),
        Action::new(side_on(front, 0.0, false), true, false),
    ]
}
