//! A parallel-jaw gripper with the Franka hand's dimensions, as a kinematic body.
//!
//! Gripper frame: origin at the tool centre point (between the fingertips), z along the
//! approach direction (palm -> fingertips), fingers opening along y. This is the pose
//! the policy predicts and the episodes record.

use crate::scene::{BodyKind, Object, Part, Scene, from_rapier, to_rapier};
use bridgevla_geom::Pose;
use glam::{Quat, Vec3};
use rapier3d::prelude::{ColliderHandle, ImpulseJointHandle, QueryFilter, Ray, RigidBodyHandle};

/// The Franka hand's widest opening (m).
pub const MAX_OPENING: f32 = 0.08;
/// Finger pad half extents (x along the pad, y thickness, z length).
pub const FINGER_HALF: Vec3 = Vec3::new(0.01, 0.009, 0.025);
/// Finger centre along z (fingertips reach 5 mm past the tool centre point).
pub const FINGER_Z: f32 = -0.02;
/// Palm half extents and centre along z.
pub const PALM_HALF: Vec3 = Vec3::new(0.03, 0.1, 0.0325);
pub const PALM_Z: f32 = -0.0775;

const GRIPPER_COLOUR: [f32; 3] = [0.85, 0.85, 0.88];
const FINGER_COLOUR: [f32; 3] = [0.25, 0.25, 0.28];

/// What the gripper holds.
#[derive(Debug, Clone, Copy)]
pub struct Grasp {
    /// Index of the held object in [`Scene::objects`].
    pub object: usize,
    pub joint: ImpulseJointHandle,
    /// Pose of the held body in the gripper frame at the moment of the grasp.
    pub relative: Pose,
}

/// The gripper: its body in the scene, its opening and what it holds.
#[derive(Debug, Clone)]
pub struct Gripper {
    /// Index of the gripper in [`Scene::objects`].
    pub object: usize,
    pub opening: f32,
    pub open: bool,
    pub grasp: Option<Grasp>,
}

impl Gripper {
    /// Adds an open gripper at `pose`.
    pub fn spawn(scene: &mut Scene, pose: Pose) -> Self {
        let parts = [
            Part::cuboid(PALM_HALF, Vec3::new(0.0, 0.0, PALM_Z), GRIPPER_COLOUR),
            Part::cuboid(FINGER_HALF, finger_centre(MAX_OPENING, 1.0), FINGER_COLOUR),
            Part::cuboid(FINGER_HALF, finger_centre(MAX_OPENING, -1.0), FINGER_COLOUR),
        ];
        let object = scene.add_object("gripper", BodyKind::Kinematic, pose, &parts);
        Self {
            object,
            opening: MAX_OPENING,
            open: true,
            grasp: None,
        }
    }

    fn info<'a>(&self, scene: &'a Scene) -> &'a Object {
        &scene.objects[self.object]
    }

    pub fn body(&self, scene: &Scene) -> RigidBodyHandle {
        self.info(scene).body
    }

    /// The tool centre point's pose in the world.
    pub fn pose(&self, scene: &Scene) -> Pose {
        scene.pose(self.object)
    }

    /// Moves the gripper (kinematically) to `pose` over the next physics step.
    pub fn drive_to(&self, scene: &mut Scene, pose: &Pose) {
        let body = self.body(scene);
        scene.world.bodies[body].set_next_kinematic_position(to_rapier(pose));
    }

    /// Places the fingers at `opening` (m between the pads).
    fn set_opening(&mut self, scene: &mut Scene, opening: f32) {
        self.opening = opening.clamp(0.0, MAX_OPENING);
        let colliders = self.info(scene).colliders.clone();
        for (c, side) in [(colliders[1], 1.0), (colliders[2], -1.0)] {
            let local = Pose::from_translation(finger_centre(self.opening, side));
            if let Some(collider) = scene.world.colliders.get_mut(c) {
                collider.set_position_wrt_parent(to_rapier(&local));
            }
        }
    }

    /// Closes the fingers. An object between the pads stops them and is attached to the
    /// gripper (RLBench attaches a grasped object to the hand in the same way).
    pub fn close(&mut self, scene: &mut Scene) {
        self.open = false;
        if self.grasp.is_some() {
            return;
        }
        let pose = self.pose(scene);
        match self.object_between_fingers(scene, &pose) {
            Some((object, width)) => {
                self.set_opening(scene, width);
                let holder = self.body(scene);
                let held = scene.objects[object].body;
                let joint = scene.attach(holder, held);
                let relative = pose.inverse().compose(&scene.pose(object));
                self.grasp = Some(Grasp {
                    object,
                    joint,
                    relative,
                });
            }
            None => self.set_opening(scene, 0.0),
        }
    }

    /// Opens the fingers and releases what they hold.
    pub fn release(&mut self, scene: &mut Scene) {
        self.open = true;
        if let Some(grasp) = self.grasp.take() {
            scene.detach(grasp.joint);
        }
        self.set_opening(scene, MAX_OPENING);
    }

    /// The non-fixed-furniture object whose surface lies between the pads, and the pad
    /// separation at which both pads touch it. Rays are cast from each pad's inner face
    /// towards the other over a grid on the pad.
    fn object_between_fingers(&self, scene: &Scene, pose: &Pose) -> Option<(usize, f32)> {
        let gripper_body = self.body(scene);
        let filter = QueryFilter {
            exclude_rigid_body: Some(gripper_body),
            ..QueryFilter::only_dynamic()
        };
        let query = scene.world.query_pipeline_with_filter(filter);
        let half = self.opening / 2.0;
        let mut best: [Option<(u32, f32)>; 2] = [None, None];
        for (slot, side) in [(0, 1.0f32), (1, -1.0)] {
            for ix in [-0.7f32, 0.0, 0.7] {
                for iz in [-0.8f32, -0.4, 0.0, 0.4, 0.8] {
                    let local = Vec3::new(
                        ix * FINGER_HALF.x,
                        side * half,
                        FINGER_Z + iz * FINGER_HALF.z,
                    );
                    let origin = pose.transform_point(local);
                    let dir = pose.transform_vector(Vec3::new(0.0, -side, 0.0));
                    let ray = Ray::new(origin, dir);
                    if let Some((c, toi)) = query.cast_ray(&ray, self.opening, true) {
                        let id =
                            crate::scene::collider_object_id(scene.world.colliders[c].user_data);
                        if best[slot].is_none_or(|(_, t)| toi < t) {
                            best[slot] = Some((id, toi));
                        }
                    }
                }
            }
        }
        let (Some((a, ta)), Some((b, tb))) = (best[0], best[1]) else {
            return None;
        };
        if a != b {
            return None;
        }
        let index = scene.objects.iter().position(|o| o.id == a)?;
        Some((index, (self.opening - ta - tb).max(0.0)))
    }

    /// The gripper's convex parts (and those of the object it holds) with their world
    /// poses if the tool centre point were at `pose`: what the planner sweeps.
    pub fn swept_parts(
        &self,
        scene: &Scene,
        pose: &Pose,
    ) -> Vec<(rapier3d::math::Pose, ColliderHandle)> {
        let mut parts = Vec::new();
        let current = self.pose(scene);
        let to_new = pose.compose(&current.inverse());
        let mut push = |object: usize| {
            for &c in &scene.objects[object].colliders {
                let world = from_rapier(scene.world.colliders[c].position());
                parts.push((to_rapier(&to_new.compose(&world)), c));
            }
        };
        push(self.object);
        if let Some(g) = self.grasp {
            push(g.object);
        }
        parts
    }
}

/// Centre of a finger pad at `opening`, `side` = +1 (left, +y) or -1.
fn finger_centre(opening: f32, side: f32) -> Vec3 {
    Vec3::new(0.0, side * (opening / 2.0 + FINGER_HALF.y), FINGER_Z)
}

/// The gripper pointing straight down (approach -z in the world) with yaw `yaw` about z.
pub fn top_down(position: Vec3, yaw: f32) -> Pose {
    Pose::new(
        (Quat::from_rotation_z(yaw) * Quat::from_rotation_x(std::f32::consts::PI)).normalize(),
        position,
    )
}

/// The gripper pointing horizontally along `+x` rotated by `yaw` about z, fingers
/// opening horizontally (`vertical_fingers = false`) or vertically.
pub fn side_on(position: Vec3, yaw: f32, vertical_fingers: bool) -> Pose {
    // z_gripper = +x, y_gripper = +y (horizontal fingers) or +z (vertical fingers).
    let base = if vertical_fingers {
        Quat::from_mat3(&glam::Mat3::from_cols(Vec3::Y, Vec3::Z, Vec3::X))
    } else {
        Quat::from_mat3(&glam::Mat3::from_cols(Vec3::NEG_Z, Vec3::Y, Vec3::X))
    };
    Pose::new((Quat::from_rotation_z(yaw) * base).normalize(), position)
}
