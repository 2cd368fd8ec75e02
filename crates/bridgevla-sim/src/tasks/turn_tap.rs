//! turn_tap (RLBench): turn the left or the right handle of a tap by a quarter turn.
//! Each handle is a bar on a revolute joint about the vertical; success is an
//! anticlockwise turn of 60 to 120 degrees. GemBench-style level 3 holds out the
//! opposite motion: the same taps turned clockwise.

use super::{TaskInstance, Variation};
use crate::Result;
use crate::gripper::top_down;
use crate::motion::Action;
use crate::scene::{BodyKind, Joint, Part, Scene, TABLE_TOP};
use bridgevla_geom::Pose;
use glam::{Quat, Vec3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

const SIDES: [&str; 2] = ["left", "right"];
const POST_HALF: f32 = 0.05;
const BAR_HALF: Vec3 = Vec3::new(0.045, 0.01, 0.012);

/// Builds one episode of the task's variation `v`: an anticlockwise quarter turn.
pub fn build(scene: &mut Scene, v: &Variation, rng: &mut ChaCha8Rng) -> Result<TaskInstance> {
    build_turning(scene, v, rng, 1.0)
}

/// The same taps, turned clockwise (the held-out motion).
pub fn build_clockwise(
    scene: &mut Scene,
    v: &Variation,
    rng: &mut ChaCha8Rng,
) -> Result<TaskInstance> {
    build_turning(scene, v, rng, -1.0)
}

/// One episode whose handle must turn a quarter turn in `direction` (+1 anticlockwise
/// seen from above, -1 clockwise).
fn build_turning(
    scene: &mut Scene,
    v: &Variation,
    rng: &mut ChaCha8Rng,
    direction: f32,
) -> Result<TaskInstance> {
    let centre = Vec3::new(rng.random_range(0.2..0.4), rng.random_range(-0.2..0.2), 0.0);
    let base_yaw = rng.random_range(-0.5..0.5f32);
    let metal = [0.7, 0.72, 0.75];
    let spread = 0.12;
    let base_pose = Pose::new(
        Quat::from_rotation_z(base_yaw),
        centre.with_z(TABLE_TOP + 0.015),
    );
    let mut parts = vec![Part::cuboid(
        Vec3::new(0.05, spread + 0.04, 0.015),
        Vec3::ZERO,
        [0.3, 0.3, 0.35],
    )];
    for side in [-1.0f32, 1.0] {
        parts.push(Part::cylinder(
            POST_HALF,
            0.012,
            Vec3::new(0.0, side * spread, 0.015 + POST_HALF),
            metal,
        ));
    }
    // The spout.
    parts.push(Part::cuboid(
        Vec3::new(0.06, 0.015, 0.015),
        Vec3::new(-0.04, 0.0, 0.09),
        metal,
    ));
    let base = scene.add_object("tap", BodyKind::Fixed, base_pose, &parts);
    let colours = [[0.85, 0.1, 0.1], [0.1, 0.25, 0.9]];
    let mut handles = Vec::new();
    // Left is +y as seen from the robot, which looks along +x.
    for (k, side) in [1.0f32, -1.0].into_iter().enumerate() {
        let local = Vec3::new(
            0.0,
            side * spread,
            0.015 + 2.0 * POST_HALF + BAR_HALF.z + 0.002,
        );
        let pose = base_pose.compose(&Pose::from_translation(local));
        let handle = scene.add_object(
            &format!("{}_tap", SIDES[k]),
            BodyKind::Dynamic,
            pose,
            &[Part::cuboid(BAR_HALF, Vec3::ZERO, colours[k])],
        );
        let hinge = Joint::Hinge {
            axis: Vec3::Z,
            limits: [-2.5, 2.5],
        };
        scene.join(base, handle, local, hinge);
        handles.push(handle);
    }
    let handle = handles[v.index];
    let at = scene.pose(handle).translation;
    // Fingers close across the bar's width (its local y).
    let grip_yaw = base_yaw;
    let turn = direction * std::f32::consts::FRAC_PI_2;
    let expert = vec![
        Action::new(top_down(at + Vec3::Z * 0.1, grip_yaw), true, false),
        Action::new(top_down(at, grip_yaw), false, false),
        Action::new(top_down(at, grip_yaw + turn), false, true),
    ];
    let rest = scene.pose(handle).rotation;
    Ok(TaskInstance {
        expert,
        // Turned in `direction` (seen from above) by 60 to 120 degrees.
        success: Box::new(move |scene, _| {
            let (axis, angle) = (rest.inverse() * scene.pose(handle).rotation).to_axis_angle();
            let signed = if axis.z < 0.0 { -angle } else { angle };
            (60f32.to_radians()..120f32.to_radians()).contains(&(direction * signed))
        }),
    })
}
