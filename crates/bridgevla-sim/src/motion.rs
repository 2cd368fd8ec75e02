//! Keyframe actions and the motion executor that carries them out.
//!
//! An action is RLBench's: a target gripper pose, the gripper state to end in, and
//! whether the motion may ignore collisions. With `ignore_collisions = false` the
//! planner looks for a collision-free path of the gripper's swept shape (the held object
//! included): the straight path if it is free, else lift-move-descend over the scene.
//! With `ignore_collisions = true` the gripper moves straight and pushes what is in the
//! way. The gripper moves at a constant speed so that the recorded stream is stopped only
//! at the keyframes, which is what the reference's keyframe heuristic relies on.

use crate::gripper::Gripper;
use crate::scene::{PHYSICS_DT, Scene};
use bridgevla_geom::{Bounds, Pose};
use glam::{Quat, Vec3};
use rapier3d::parry;
use rapier3d::prelude::QueryFilter;

/// Gripper speed along a path (m/s).
pub const LINEAR_SPEED: f32 = 0.3;
/// Gripper turning speed (rad/s).
pub const ANGULAR_SPEED: f32 = 1.5;
/// Physics steps per recorded frame (20 frames per second, as RLBench records).
pub const STEPS_PER_FRAME: usize = 5;
/// Physics steps for the fingers to close or open.
pub const GRIPPER_STEPS: usize = 30;
/// The fewest recorded frames of a motion: the keyframe heuristic ignores stops within
/// 4 frames of the last one.
pub const MIN_MOTION_FRAMES: usize = 5;
/// Penetration the planner tolerates (resting contact, grasped objects on the table).
pub const PENETRATION_TOLERANCE: f32 = 0.003;
/// Penetration into fixed furniture at which a motion stops (the arm is blocked).
pub const BLOCKING_DEPTH: f32 = 0.005;
/// The planner does not check the first few millimetres of a path: a gripper that
/// starts in contact (after a push) must be able to back off.
pub const ESCAPE_DISTANCE: f32 = 0.015;

pub use bridgevla_data::Action;

/// A uniformly random action: a position in the workspace above the table, any
/// orientation, random gripper state and collision flag (the "random" reference policy).
pub fn random_action(rng: &mut impl rand::Rng) -> Action {
    use std::f32::consts::{FRAC_PI_2, PI};
    let b = Bounds::RLBENCH;
    let (lo, hi) = (b.min(), b.max());
    let p = Vec3::new(
        rng.random_range(lo.x..hi.x),
        rng.random_range(lo.y..hi.y),
        rng.random_range(crate::scene::TABLE_TOP..hi.z),
    );
    let q = Quat::from_euler(
        glam::EulerRot::XYZ,
        rng.random_range(-PI..PI),
        rng.random_range(-FRAC_PI_2..FRAC_PI_2),
        rng.random_range(-PI..PI),
    );
    Action::new(Pose::new(q, p), rng.random_bool(0.5), rng.random_bool(0.5))
}

/// Why an action could not be carried out (the episode ends as a failure).
#[derive(Debug, Clone, PartialEq)]
pub enum MotionFailure {
    OutsideWorkspace(Vec3),
    NoPath { blocked_by: String },
}

impl std::fmt::Display for MotionFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::OutsideWorkspace(p) => write!(
                f,
                "target ({:.3}, {:.3}, {:.3}) is outside the workspace",
                p.x, p.y, p.z
            ),
            Self::NoPath { blocked_by } => {
                write!(f, "no collision-free path found (blocked by {blocked_by})")
            }
        }
    }
}

/// What the executor reports at every recorded frame.
#[derive(Debug, Clone, Copy)]
pub struct FrameInfo {
    /// Gripper twist over the last frame `[vx, vy, vz, wx, wy, wz]` (m/s, rad/s): the
    /// stream the keyframe heuristic reads in place of joint velocities.
    pub twist: [f32; 6],
    /// The collision flag of the action being executed.
    pub ignore_collisions: bool,
}

fn interpolate(a: &Pose, b: &Pose, t: f32) -> Pose {
    Pose::new(
        a.rotation.slerp(b.rotation, t).normalize(),
        a.translation.lerp(b.translation, t),
    )
}

fn segment_time(a: &Pose, b: &Pose) -> f32 {
    let d = a.translation.distance(b.translation) / LINEAR_SPEED;
    let r = a.rotation.angle_between(b.rotation) / ANGULAR_SPEED;
    d.max(r)
}

/// The collision checker and planner.
pub struct Planner<'a> {
    scene: &'a Scene,
    gripper: &'a Gripper,
}

impl<'a> Planner<'a> {
    pub fn new(scene: &'a Scene, gripper: &'a Gripper) -> Self {
        Self { scene, gripper }
    }

    /// The object the gripper (and what it holds) would penetrate at `pose`, if any.
    pub fn collision_at(&self, pose: &Pose) -> Option<String> {
        self.penetrated(pose, false, PENETRATION_TOLERANCE)
    }

    /// The fixed furniture (table, chest, ...) the gripper would be pushed into at
    /// `pose` by more than `tolerance`: a real arm stops there even when told to ignore
    /// collisions, while a kinematic body would pass through.
    pub fn blocked_at(&self, pose: &Pose) -> Option<String> {
        self.penetrated(pose, true, BLOCKING_DEPTH)
    }

    fn penetrated(&self, pose: &Pose, fixed_only: bool, tolerance: f32) -> Option<String> {
        let scene = self.scene;
        let own = [
            Some(self.gripper.body(scene)),
            self.gripper.grasp.map(|g| scene.objects[g.object].body),
        ];
        let predicate = |_, c: &rapier3d::prelude::Collider| {
            !c.is_sensor()
                && !own.contains(&c.parent())
                && (!fixed_only
                    || c.parent()
                        .and_then(|b| scene.world.bodies.get(b))
                        .is_none_or(|b| b.is_fixed()))
        };
        let filter = QueryFilter {
            predicate: Some(&predicate),
            ..QueryFilter::default()
        };
        for (part_pose, handle) in self.gripper.swept_parts(scene, pose) {
            let shape = scene.world.colliders[handle].shape();
            for (_, other) in scene.world.intersect_shape(part_pose, shape, filter) {
                let hit =
                    parry::query::contact(&part_pose, shape, other.position(), other.shape(), 0.0);
                if let Ok(Some(contact)) = hit
                    && contact.dist < -tolerance
                {
                    let id = crate::scene::collider_object_id(other.user_data);
                    let name = scene
                        .objects
                        .iter()
                        .find(|o| o.id == id)
                        .map_or("an unknown object", |o| o.name.as_str());
                    return Some(name.to_string());
                }
            }
        }
        None
    }

    /// The first obstacle along the polyline `path`, sampled every 5 mm / 0.05 rad.
    pub fn path_collision(&self, path: &[Pose]) -> Option<String> {
        let start = path.first()?.translation;
        for pair in path.windows(2) {
            let (a, b) = (&pair[0], &pair[1]);
            let d = a.translation.distance(b.translation) / 0.005;
            let r = a.rotation.angle_between(b.rotation) / 0.05;
            let samples = d.max(r).ceil().max(1.0) as usize;
            for k in 1..=samples {
                let pose = interpolate(a, b, k as f32 / samples as f32);
                if pose.translation.distance(start) < ESCAPE_DISTANCE {
                    continue;
                }
                if let Some(name) = self.collision_at(&pose) {
                    return Some(name);
                }
            }
        }
        None
    }

    /// A path from the gripper's pose to `target`: straight when collisions are ignored,
    /// else straight if free, else lift-move-descend at the lowest free height.
    pub fn plan(
        &self,
        target: &Pose,
        ignore_collisions: bool,
    ) -> std::result::Result<Vec<Pose>, MotionFailure> {
        let bounds = Bounds::RLBENCH;
        if !bounds.contains(target.translation) {
            return Err(MotionFailure::OutsideWorkspace(target.translation));
        }
        let start = self.gripper.pose(self.scene);
        let direct = vec![start, *target];
        if ignore_collisions {
            return Ok(direct);
        }
        let Some(mut blocked_by) = self.path_collision(&direct) else {
            return Ok(direct);
        };
        let low = start.translation.z.max(target.translation.z);
        let heights = [low + 0.08, self.scene.top() + 0.15, bounds.max().z - 0.15];
        for h in heights {
            if h < low || h > bounds.max().z {
                continue;
            }
            let up = Pose::new(start.rotation, start.translation.with_z(h));
            let over = Pose::new(target.rotation, target.translation.with_z(h));
            let path = vec![start, up, over, *target];
            match self.path_collision(&path) {
                None => return Ok(path),
                Some(name) => blocked_by = name,
            }
        }
        Err(MotionFailure::NoPath { blocked_by })
    }
}

fn twist(a: &Pose, b: &Pose, dt: f32) -> [f32; 6] {
    let v = (b.translation - a.translation) / dt;
    let (axis, angle) = (b.rotation * a.rotation.inverse()).to_axis_angle();
    let angle = if angle > std::f32::consts::PI {
        angle - 2.0 * std::f32::consts::PI
    } else {
        angle
    };
    let w = axis * angle / dt;
    [v.x, v.y, v.z, w.x, w.y, w.z]
}

/// Carries out `action`: plans, moves the gripper at constant speed while physics runs,
/// then opens or closes the fingers. `on_frame` is called at every recorded frame
/// (every [`STEPS_PER_FRAME`] physics steps). Returns the motion failure, if any, in
/// which case the gripper has not moved.
pub fn execute(
    scene: &mut Scene,
    gripper: &mut Gripper,
    action: &Action,
    on_frame: &mut dyn FnMut(&Scene, &Gripper, FrameInfo),
) -> std::result::Result<(), MotionFailure> {
    let path = Planner::new(scene, gripper).plan(&action.pose, action.ignore_collisions)?;
    let times: Vec<f32> = path
        .windows(2)
        .map(|w| segment_time(&w[0], &w[1]))
        .collect();
    let total: f32 = times.iter().sum();
    let frame_dt = STEPS_PER_FRAME as f32 * PHYSICS_DT;
    let info = |twist| FrameInfo {
        twist,
        ignore_collisions: action.ignore_collisions,
    };
    let moves = total > 1e-3;
    if moves {
        let frames = ((total / frame_dt).ceil() as usize).max(MIN_MOTION_FRAMES);
        let steps = frames * STEPS_PER_FRAME;
        let mut last = gripper.pose(scene);
        let mut was_blocked = Planner::new(scene, gripper).blocked_at(&last).is_some();
        for k in 1..=steps {
            let mut t = total * k as f32 / steps as f32;
            let mut pose = *path.last().unwrap_or(&action.pose);
            for (i, &dt) in times.iter().enumerate() {
                if t <= dt || i + 1 == times.len() {
                    pose = interpolate(&path[i], &path[i + 1], (t / dt.max(1e-9)).min(1.0));
                    break;
                }
                t -= dt;
            }
            let blocked = Planner::new(scene, gripper).blocked_at(&pose).is_some();
            if blocked && !was_blocked {
                // Pushed into furniture: the motion ends where it is (one that starts
                // inside may back out).
                break;
            }
            was_blocked = blocked;
            gripper.drive_to(scene, &pose);
            scene.step(1);
            if k % STEPS_PER_FRAME == 0 {
                on_frame(scene, gripper, info(twist(&last, &pose, frame_dt)));
                last = pose;
            }
        }
    }
    let change = action.gripper_open != gripper.open;
    if change {
        if action.gripper_open {
            gripper.release(scene);
        } else {
            gripper.close(scene);
        }
    }
    if change || moves {
        let hold = gripper.pose(scene);
        let steps = if change {
            GRIPPER_STEPS
        } else {
            STEPS_PER_FRAME
        };
        for _ in 0..steps {
            gripper.drive_to(scene, &hold);
            scene.step(1);
        }
        on_frame(scene, gripper, info([0.0; 6]));
    }
    Ok(())
}
