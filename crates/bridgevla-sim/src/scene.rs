//! The physical tabletop: a rapier3d world with a table, objects made of convex parts,
//! and joints for articulated parts (drawers, taps, buttons).
//!
//! The world is z-up with gravity along -z and the table top at [`TABLE_TOP`], the
//! RLBench frame. Every collider carries its object's id (the mask value the cameras
//! write) and its colour in `user_data`, so the renderer needs no side table.

use crate::{Result, SimError};
use bridgevla_geom::Pose;
use glam::{Quat, Vec3};
use rapier3d::prelude::{
    ColliderBuilder, ColliderHandle, FixedJointBuilder, GenericJoint, ImpulseJointHandle,
    MotorModel, PhysicsWorld, PrismaticJointBuilder, RevoluteJointBuilder, RigidBodyBuilder,
    RigidBodyHandle, SharedShape,
};
use std::sync::OnceLock;

/// Height of the table's top surface (m), as in RLBench.
pub const TABLE_TOP: f32 = 0.752;
/// Physics time step (s).
pub const PHYSICS_DT: f32 = 0.01;

/// An RGB colour in `[0, 1]`.
pub type Rgb = [f32; 3];

/// A named colour of RLBench's variations: the word instructions use, and its RGB.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
pub struct NamedColour {
    pub name: String,
    pub rgb: Rgb,
}

/// The named colours of RLBench's variations (a subset that stays distinct on camera),
/// as `colours.toml` lists them; tasks refer to a colour by its index here.
pub fn colours() -> &'static [NamedColour] {
    #[derive(serde::Deserialize)]
    struct Table {
        colour: Vec<NamedColour>,
    }
    static COLOURS: OnceLock<Vec<NamedColour>> = OnceLock::new();
    COLOURS.get_or_init(|| {
        let table: Table = toml::from_str(include_str!("colours.toml"))
            .expect("colours.toml parses (tested by the_colour_table_parses)");
        table.colour
    })
}

/// The colour called `name` in [`colours`] (grey for a name it does not have).
pub fn colour(name: &str) -> Rgb {
    colours()
        .iter()
        .find(|c| c.name == name)
        .map_or([0.5, 0.5, 0.5], |c| c.rgb)
}

const TABLE_COLOUR: Rgb = [0.62, 0.48, 0.33];
const FLOOR_COLOUR: Rgb = [0.35, 0.35, 0.38];

/// How a body moves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BodyKind {
    /// Never moves (furniture).
    Fixed,
    /// Moved by physics (gravity, contacts, joints).
    Dynamic,
    /// Moved by the program (the gripper).
    Kinematic,
}

/// One convex part of an object, in the object's frame.
#[derive(Debug, Clone)]
pub struct Part {
    pub shape: Shape,
    pub pose: Pose,
    pub colour: Rgb,
    /// Seen by cameras but without contacts (flat markers on the table).
    pub marker: bool,
}

/// Convex primitives. Cylinders stand along their local z axis.
#[derive(Debug, Clone)]
pub enum Shape {
    Cuboid { half: Vec3 },
    Cylinder { half_height: f32, radius: f32 },
    Ball { radius: f32 },
    ConvexHull { points: Vec<Vec3> },
}

impl Part {
    pub fn cuboid(half: Vec3, at: Vec3, colour: Rgb) -> Self {
        Self {
            shape: Shape::Cuboid { half },
            pose: Pose::from_translation(at),
            colour,
            marker: false,
        }
    }

    /// The side walls (at +y, then -y) of a box whose inside has half extents `inner`
    /// above its floor's top face (z = 0), each wall `wall` half thick.
    pub fn side_walls(inner: Vec3, wall: f32, colour: Rgb) -> [Self; 2] {
        [1.0, -1.0].map(|side| {
            let at = Vec3::new(0.0, side * (inner.y + wall), inner.z);
            Self::cuboid(Vec3::new(inner.x, wall, inner.z), at, colour)
        })
    }

    pub fn ball(radius: f32, at: Vec3, colour: Rgb) -> Self {
        Self {
            shape: Shape::Ball { radius },
            pose: Pose::from_translation(at),
            colour,
            marker: false,
        }
    }

    pub fn cylinder(half_height: f32, radius: f32, at: Vec3, colour: Rgb) -> Self {
        Self {
            shape: Shape::Cylinder {
                half_height,
                radius,
            },
            pose: Pose::from_translation(at),
            colour,
            marker: false,
        }
    }

    /// A flat square marker of half side `half` lying on the surface at `at`.
    pub fn marker(half: f32, at: Vec3, colour: Rgb) -> Self {
        Self {
            marker: true,
            ..Self::cuboid(Vec3::new(half, half, 0.0005), at, colour)
        }
    }
}

/// An object in the scene: a rigid body and its parts.
#[derive(Debug, Clone)]
pub struct Object {
    pub name: String,
    pub body: RigidBodyHandle,
    pub colliders: Vec<ColliderHandle>,
    /// The mask value cameras write for this object (1-based).
    pub id: u32,
    /// A pattern over its colour ([`crate::perturb`]'s texture factors).
    pub texture: Option<crate::texture::Texture>,
}

/// The object id stored in a collider's `user_data`.
pub fn collider_object_id(user_data: u128) -> u32 {
    (user_data & 0xffff_ffff) as u32
}

/// The colour stored in a collider's `user_data`.
pub fn collider_colour(user_data: u128) -> [u8; 3] {
    let c = (user_data >> 32) as u32;
    [(c >> 16) as u8, (c >> 8) as u8, c as u8]
}

/// `colour` as the colliders store it and the cameras shade it (8 bits a channel).
pub fn colour_bytes(colour: Rgb) -> [u8; 3] {
    colour.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
}

fn pack_user_data(id: u32, colour: Rgb) -> u128 {
    let [r, g, b] = colour_bytes(colour).map(u32::from);
    let c = (r << 16) | (g << 8) | b;
    u128::from(id) | (u128::from(c) << 32)
}

/// `shape` scaled uniformly by `factor` about its origin; `None` for a kind of shape
/// the scene never builds.
fn scaled(shape: &SharedShape, factor: f32) -> Option<SharedShape> {
    if let Some(c) = shape.as_cuboid() {
        let h = c.half_extents * factor;
        return Some(SharedShape::cuboid(h.x, h.y, h.z));
    }
    if let Some(c) = shape.as_cylinder() {
        return Some(SharedShape::cylinder(
            c.half_height * factor,
            c.radius * factor,
        ));
    }
    if let Some(b) = shape.as_ball() {
        return Some(SharedShape::ball(b.radius * factor));
    }
    let hull = shape.as_convex_polyhedron()?;
    let points: Vec<Vec3> = hull.points().iter().map(|p| *p * factor).collect();
    SharedShape::convex_hull(&points)
}

pub(crate) fn to_rapier(p: &Pose) -> rapier3d::math::Pose {
    rapier3d::math::Pose::from_parts(p.translation, p.rotation)
}

pub(crate) fn from_rapier(p: &rapier3d::math::Pose) -> Pose {
    Pose::new(p.rotation, p.translation)
}

/// How a joint lets its moving object move relative to its base, in the base's frame.
#[derive(Debug, Clone, Copy)]
pub enum Joint {
    /// Along `axis` within `limits` (m). `spring` pulls it back to 0 with that stiffness
    /// (N/m); without one it has friction-like damping.
    Slide {
        axis: Vec3,
        limits: [f32; 2],
        spring: Option<f32>,
    },
    /// About `axis` within `limits` (rad), damped so that it stays where it is left.
    Hinge { axis: Vec3, limits: [f32; 2] },
}

impl Joint {
    fn generic(self) -> GenericJoint {
        match self {
            Self::Slide {
                axis,
                limits,
                spring,
            } => {
                let joint = PrismaticJointBuilder::new(axis).limits(limits);
                match spring {
                    // Force-based, so that `k` is a physical stiffness in N/m.
                    Some(k) => joint.motor_model(MotorModel::ForceBased).motor_position(
                        0.0,
                        k,
                        0.15 * k.sqrt(),
                    ),
                    None => joint.motor_velocity(0.0, 5.0),
                }
                .build()
                .into()
            }
            Self::Hinge { axis, limits } => RevoluteJointBuilder::new(axis)
                .limits(limits)
                .motor_velocity(0.0, 2.0)
                .build()
                .into(),
        }
    }
}

/// The physics world and the objects in it.
pub struct Scene {
    pub world: PhysicsWorld,
    pub objects: Vec<Object>,
}

impl Default for Scene {
    fn default() -> Self {
        Self::new()
    }
}

impl Scene {
    /// An empty world (floor and table only), z up, gravity -9.81 m/s^2.
    pub fn new() -> Self {
        let mut world = PhysicsWorld::new();
        world.gravity = Vec3::new(0.0, 0.0, -9.81);
        world.integration_parameters.dt = PHYSICS_DT;
        // Recycled contacts stay stale for up to 5 cm of relative motion (the default
        // `normalized_contact_recycle_distance`): a ring dropped over a peg then hangs
        // in the air on the contacts of a moment before. Centimetre-scale objects need
        // fresh contacts every step.
        world.integration_parameters.contact_recycling = false;
        let mut scene = Self {
            world,
            objects: Vec::new(),
        };
        scene.add_object(
            "floor",
            BodyKind::Fixed,
            Pose::from_translation(Vec3::new(0.0, 0.0, -0.05)),
            &[Part::cuboid(
                Vec3::new(4.0, 4.0, 0.05),
                Vec3::ZERO,
                FLOOR_COLOUR,
            )],
        );
        scene.add_object(
            "table",
            BodyKind::Fixed,
            Pose::from_translation(Vec3::new(0.25, 0.0, TABLE_TOP - 0.03)),
            &[Part::cuboid(
                Vec3::new(0.55, 0.65, 0.03),
                Vec3::ZERO,
                TABLE_COLOUR,
            )],
        );
        scene
    }

    /// Adds an object of convex `parts` at `pose` and returns its index in [`Scene::objects`].
    pub fn add_object(&mut self, name: &str, kind: BodyKind, pose: Pose, parts: &[Part]) -> usize {
        let colliders = parts
            .iter()
            .map(|part| {
                let shape = match &part.shape {
                    Shape::Cuboid { half } => SharedShape::cuboid(half.x, half.y, half.z),
                    Shape::Cylinder {
                        half_height,
                        radius,
                    } => SharedShape::cylinder(*half_height, *radius),
                    Shape::Ball { radius } => SharedShape::ball(*radius),
                    Shape::ConvexHull { points } => {
                        SharedShape::convex_hull(points).unwrap_or_else(|| SharedShape::ball(0.01))
                    }
                };
                // parry's cylinders stand along y; ours along z.
                let local = match part.shape {
                    Shape::Cylinder { .. } => Pose::new(
                        part.pose.rotation * Quat::from_rotation_x(std::f32::consts::FRAC_PI_2),
                        part.pose.translation,
                    ),
                    _ => part.pose,
                };
                (shape, to_rapier(&local), part.colour, part.marker)
            })
            .collect();
        self.insert(name, kind, pose, colliders)
    }

    /// Adds a body of `kind` at `pose` with colliders `(shape, pose in the body, colour,
    /// sensor)`, all of one material; returns the object's index.
    fn insert(
        &mut self,
        name: &str,
        kind: BodyKind,
        pose: Pose,
        parts: Vec<(SharedShape, rapier3d::math::Pose, Rgb, bool)>,
    ) -> usize {
        let builder = match kind {
            BodyKind::Fixed => RigidBodyBuilder::fixed(),
            BodyKind::Dynamic => RigidBodyBuilder::dynamic()
                .can_sleep(false)
                .linear_damping(0.5)
                .angular_damping(1.0),
            BodyKind::Kinematic => RigidBodyBuilder::kinematic_position_based(),
        };
        let body = self.world.insert_body(builder.pose(to_rapier(&pose)));
        let id = self.objects.len() as u32 + 1;
        let colliders = parts
            .into_iter()
            .map(|(shape, local, colour, sensor)| {
                let collider = ColliderBuilder::new(shape)
                    .position(local)
                    .density(400.0)
                    .friction(0.9)
                    .restitution(0.0)
                    .user_data(pack_user_data(id, colour))
                    .sensor(sensor)
                    .build();
                self.world.insert_collider(collider, Some(body))
            })
            .collect();
        self.objects.push(Object {
            name: name.to_string(),
            body,
            colliders,
            id,
            texture: None,
        });
        self.objects.len() - 1
    }

    /// Gives every part of object `index` the colour `recolour` makes of its own.
    pub fn recolour(&mut self, index: usize, recolour: impl Fn(Rgb) -> Rgb) {
        let object = &self.objects[index];
        for &c in &object.colliders {
            let collider = &mut self.world.colliders[c];
            let old = collider_colour(collider.user_data).map(|v| f32::from(v) / 255.0);
            collider.user_data = pack_user_data(object.id, recolour(old));
        }
    }

    /// A copy of object `source` (its shapes, at its pose; fixed if it is, else
    /// dynamic) in one `colour`, called `name`; returns its index.
    pub fn add_copy(&mut self, source: usize, name: &str, colour: Rgb) -> usize {
        let pose = self.pose(source);
        let kind = match self.world.bodies[self.objects[source].body].is_fixed() {
            true => BodyKind::Fixed,
            false => BodyKind::Dynamic,
        };
        let parts = self.objects[source]
            .colliders
            .iter()
            .map(|&c| {
                let collider = &self.world.colliders[c];
                let local = collider.position_wrt_parent().copied();
                let local = local.unwrap_or(rapier3d::math::Pose::IDENTITY);
                (
                    collider.shared_shape().clone(),
                    local,
                    colour,
                    collider.is_sensor(),
                )
            })
            .collect();
        self.insert(name, kind, pose, parts)
    }

    /// A dynamic cube of half side `half` and `colour` called `name`, resting on the
    /// table at its centre; returns its index.
    pub fn add_block(&mut self, name: &str, half: f32, colour: Rgb) -> usize {
        let at = Vec3::new(0.25, 0.0, TABLE_TOP + half);
        let part = Part::cuboid(Vec3::splat(half), Vec3::ZERO, colour);
        self.add_object(name, BodyKind::Dynamic, Pose::from_translation(at), &[part])
    }

    /// Removes the object added last (with its body and colliders).
    pub fn remove_last(&mut self) {
        if let Some(object) = self.objects.pop() {
            self.world.remove_body(object.body);
        }
    }

    /// The world-frame bounding box `(min, max)` of object `index`'s parts, where its
    /// body is now (also before the next step moves the colliders along).
    pub fn bounds(&self, index: usize) -> (Vec3, Vec3) {
        let mut lo = Vec3::splat(f32::INFINITY);
        let mut hi = Vec3::splat(f32::NEG_INFINITY);
        let object = &self.objects[index];
        let body = *self.world.bodies[object.body].position();
        for &c in &object.colliders {
            let collider = &self.world.colliders[c];
            let local = collider
                .position_wrt_parent()
                .copied()
                .unwrap_or(rapier3d::math::Pose::IDENTITY);
            let aabb = collider.shape().compute_aabb(&(body * local));
            lo = lo.min(aabb.mins);
            hi = hi.max(aabb.maxs);
        }
        (lo, hi)
    }

    /// Scales object `index` uniformly by `factor` about the centre of its bounding
    /// box's base, so that it stands where it stood (its mass follows its volume).
    pub fn scale(&mut self, index: usize, factor: f32) -> Result<()> {
        let (lo, hi) = self.bounds(index);
        let pivot = ((lo + hi) / 2.0).with_z(lo.z);
        let object = &self.objects[index];
        for &c in &object.colliders {
            let collider = &mut self.world.colliders[c];
            let shape = scaled(collider.shared_shape(), factor).ok_or_else(|| {
                SimError::Task(format!("{}: a part of it cannot be scaled", object.name))
            })?;
            collider.set_shape(shape);
            let local = collider.position_wrt_parent().copied();
            let local = local.unwrap_or(rapier3d::math::Pose::IDENTITY);
            collider.set_translation_wrt_parent(local.translation * factor);
        }
        let body = &mut self.world.bodies[object.body];
        let mut pose = *body.position();
        pose.translation = pivot + (pose.translation - pivot) * factor;
        body.set_position(pose, true);
        Ok(())
    }

    /// Whether object `index` is held by a joint (a drawer, a button, a tap handle).
    pub fn is_jointed(&self, index: usize) -> bool {
        let body = self.objects[index].body;
        let joints = &self.world.impulse_joints;
        joints.attached_joints(body).next().is_some()
    }

    /// Moves object `index` to `pose` (at rest).
    pub fn set_pose(&mut self, index: usize, pose: Pose) {
        let body = &mut self.world.bodies[self.objects[index].body];
        body.set_position(to_rapier(&pose), true);
        body.set_linvel(Vec3::ZERO, true);
        body.set_angvel(Vec3::ZERO, true);
    }

    /// The objects other than the floor and the table (what a task adds).
    pub fn task_objects(&self) -> std::ops::Range<usize> {
        2.min(self.objects.len())..self.objects.len()
    }

    /// The index of the object called `name`.
    pub fn find(&self, name: &str) -> Result<usize> {
        self.objects
            .iter()
            .position(|o| o.name == name)
            .ok_or_else(|| SimError::Task(format!("no object called {name:?} in the scene")))
    }

    /// World pose of object `index`.
    pub fn pose(&self, index: usize) -> Pose {
        from_rapier(self.world.bodies[self.objects[index].body].position())
    }

    /// Linear speed of object `index` (m/s).
    pub fn speed(&self, index: usize) -> f32 {
        self.world.bodies[self.objects[index].body]
            .linvel()
            .length()
    }

    /// Joins object `moving` to `base` as `joint` says, anchored at `anchor_base` in
    /// `base`'s frame (and at the moving object's origin), with contacts between the two
    /// off.
    pub fn join(
        &mut self,
        base: usize,
        moving: usize,
        anchor_base: Vec3,
        joint: Joint,
    ) -> ImpulseJointHandle {
        let mut joint = joint.generic();
        joint
            .set_local_anchor1(anchor_base)
            .set_local_anchor2(Vec3::ZERO)
            .set_contacts_enabled(false);
        let (a, b) = (self.objects[base].body, self.objects[moving].body);
        self.world.insert_impulse_joint(a, b, joint)
    }

    /// Rigidly attaches body `held` to body `holder` where they are now, with contacts
    /// between the two disabled (a grasp).
    pub fn attach(&mut self, holder: RigidBodyHandle, held: RigidBodyHandle) -> ImpulseJointHandle {
        let p1 = *self.world.bodies[holder].position();
        let p2 = *self.world.bodies[held].position();
        let joint = FixedJointBuilder::new()
            .local_frame1(p1.inv_mul(&p2))
            .local_frame2(rapier3d::math::Pose::IDENTITY)
            .contacts_enabled(false);
        self.world.insert_impulse_joint(holder, held, joint)
    }

    /// Removes a joint made by [`Scene::attach`].
    pub fn detach(&mut self, joint: ImpulseJointHandle) {
        self.world.remove_impulse_joint(joint);
    }

    /// Runs `steps` physics steps.
    pub fn step(&mut self, steps: usize) {
        for _ in 0..steps {
            self.world.step();
        }
    }

    /// Steps until every dynamic body is (nearly) at rest, at most `max_steps`.
    pub fn settle(&mut self, max_steps: usize) {
        for _ in 0..max_steps {
            self.world.step();
            let moving = self
                .world
                .bodies
                .iter()
                .any(|(_, b)| b.is_dynamic() && b.linvel().length() > 0.005);
            if !moving {
                break;
            }
        }
    }

    /// The highest point of any non-fixed object, or of fixed furniture other than the
    /// floor and table (for the planner's safe height).
    pub fn top(&self) -> f32 {
        let mut top = TABLE_TOP;
        for object in self.objects.iter().skip(2) {
            for &c in &object.colliders {
                top = top.max(self.world.colliders[c].compute_aabb().maxs.z);
            }
        }
        top
    }
}

#[cfg(test)]
mod colour_tests {
    use super::*;

    #[test]
    fn the_colour_table_parses() {
        let table = colours();
        assert_eq!(table.len(), 12);
        let mut names: Vec<_> = table.iter().map(|c| c.name.as_str()).collect();
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), 12, "names are distinct");
        assert!(
            table
                .iter()
                .flat_map(|c| c.rgb)
                .all(|v| (0.0..=1.0).contains(&v))
        );
        // Read as the f32 literals they were: the scenes stay bit-identical.
        assert_eq!(colour("red"), [0.85, 0.1, 0.1]);
        assert_eq!(colour("navy"), [0.0, 0.0, 0.45]);
        assert_eq!(colour("no such colour"), [0.5, 0.5, 0.5]);
    }
}
