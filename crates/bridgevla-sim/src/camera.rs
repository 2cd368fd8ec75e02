//! RGB-D cameras ray cast against the physics scene, so that colour, depth and masks
//! agree exactly with the physical state.
//!
//! The four RLBench cameras: `front`, `left_shoulder`, `right_shoulder` (fixed, looking
//! at the table from the front and from above the robot's shoulders) and `wrist` (on the
//! gripper's palm, looking along the approach direction). Shading is a Lambert term for
//! one directional light plus an ambient term.

use crate::scene::{Scene, collider_colour, collider_object_id};
use crate::{Result, SimError};
use bridgevla_data::CameraFrame;
use bridgevla_geom::{Camera, DepthImage, Intrinsics, Pose, RgbImage};
use glam::Vec3;
use rapier3d::prelude::{ColliderHandle, QueryFilter, Ray};

/// RLBench's camera names, in the order episodes store them.
pub const CAMERA_NAMES: [&str; 4] = ["front", "left_shoulder", "right_shoulder", "wrist"];
/// Near and far clip planes (m); background pixels read `far`.
pub const NEAR: f32 = 0.01;
pub const FAR: f32 = 4.5;

/// How the scene is lit: one directional light plus an ambient term, both of `colour`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lighting {
    /// Unit direction towards the light.
    pub direction: Vec3,
    /// RGB gain of the light (1 = white).
    pub colour: Vec3,
    pub ambient: f32,
    pub diffuse: f32,
    /// What a ray that hits nothing sees.
    pub sky: [u8; 3],
}

impl Default for Lighting {
    fn default() -> Self {
        Self {
            direction: Vec3::new(0.4, 0.3, 1.0).normalize(),
            colour: Vec3::ONE,
            ambient: 0.45,
            diffuse: 0.55,
            sky: [0, 0, 0],
        }
    }
}

/// Where a camera is mounted.
#[derive(Debug, Clone, Copy)]
enum Mount {
    /// Camera-to-world pose.
    World(Pose),
    /// Camera pose in the gripper frame.
    Wrist(Pose),
}

/// The cameras of the benchmark.
#[derive(Debug, Clone)]
pub struct CameraRig {
    pub size: usize,
    mounts: Vec<(&'static str, Mount, f32)>,
    pub lighting: Lighting,
    /// How far the table, and everything on it, stands above its usual height relative
    /// to the robot and its cameras (m; the `height` perturbation). The robot's base
    /// frame, in which cameras, observations and actions are given, is then the world
    /// frame moved down by this much: the fixed cameras render from that far lower, and
    /// every pose the rig reports is in the base frame.
    pub table_lift: f32,
}

impl CameraRig {
    /// The four RLBench cameras at `size` x `size` pixels (RLBench: 128).
    pub fn rlbench(size: usize) -> Result<Self> {
        if !(16..=1024).contains(&size) {
            return Err(SimError::Config(format!(
                "camera size {size} px is outside 16..=1024"
            )));
        }
        let table = Vec3::new(0.25, 0.0, 0.78);
        let look = |eye: Vec3| {
            Camera::look_at(eye, table, Vec3::Z).map_err(|e| SimError::Config(e.to_string()))
        };
        // The wrist camera sits on the palm, 2 cm off-axis, looking along the approach.
        let wrist = Pose::new(
            glam::Quat::from_rotation_z(std::f32::consts::FRAC_PI_2),
            Vec3::new(0.05, 0.0, -0.12),
        );
        Ok(Self {
            size,
            mounts: vec![
                (
                    "front",
                    Mount::World(look(Vec3::new(1.35, 0.0, 1.58))?),
                    50.0,
                ),
                (
                    "left_shoulder",
                    Mount::World(look(Vec3::new(-0.15, 0.62, 1.55))?),
                    60.0,
                ),
                (
                    "right_shoulder",
                    Mount::World(look(Vec3::new(-0.15, -0.62, 1.55))?),
                    60.0,
                ),
                ("wrist", Mount::Wrist(wrist), 70.0),
            ],
            lighting: Lighting::default(),
            table_lift: 0.0,
        })
    }

    /// The robot's base frame from the world frame: world points are `table_lift` higher
    /// in it.
    fn base_from_world(&self) -> Pose {
        Pose::from_translation(Vec3::Z * self.table_lift)
    }

    /// A world-frame pose in the robot's base frame (unchanged, to the bit, without a
    /// lift).
    pub fn to_base(&self, world: &Pose) -> Pose {
        if self.table_lift == 0.0 {
            return *world;
        }
        self.base_from_world().compose(world)
    }

    /// A base-frame pose in the world frame.
    pub fn to_world(&self, base: &Pose) -> Pose {
        if self.table_lift == 0.0 {
            return *base;
        }
        self.base_from_world().inverse().compose(base)
    }

    /// Moves every fixed camera by `offset(name)`, a pose composed onto its own
    /// (the wrist camera stays on the gripper).
    pub fn move_fixed(&mut self, mut offset: impl FnMut(&str) -> Pose) {
        for (name, mount, _) in &mut self.mounts {
            if let Mount::World(pose) = mount {
                let delta = offset(name);
                *pose = Pose::new(
                    delta.rotation * pose.rotation,
                    pose.translation + delta.translation,
                );
            }
        }
    }

    /// The calibrated cameras for the gripper at `gripper_pose`, world frame (fixed
    /// cameras stand on the robot's base frame).
    pub fn cameras(&self, gripper_pose: &Pose) -> Vec<Camera> {
        self.mounts
            .iter()
            .map(|(_, mount, fov)| {
                let extrinsics = match mount {
                    Mount::World(p) => self.to_world(p),
                    Mount::Wrist(p) => gripper_pose.compose(p),
                };
                Camera {
                    width: self.size,
                    height: self.size,
                    intrinsics: Intrinsics::from_fov(self.size, self.size, *fov),
                    extrinsics,
                    near: NEAR,
                    far: FAR,
                }
            })
            .collect()
    }

    /// Renders every camera, the gripper at world pose `gripper_pose`: RGB, metric depth
    /// along the optical axis and object masks, each camera's pose in the base frame.
    ///
    /// Each collider is ray cast only over the pixels its bounding box covers on
    /// screen, nearest boxes first, skipping pixels that already hold something nearer
    /// than the box: the same nearest hit as casting every pixel's ray through the
    /// scene's BVH ([`CameraRig::render_reference`]), several times faster.
    pub fn render(&self, scene: &Scene, gripper_pose: &Pose) -> Vec<CameraFrame> {
        self.render_with(scene, gripper_pose, |camera, rays, hits| {
            let origin = camera.extrinsics.translation;
            let mut order: Vec<(f32, ColliderHandle)> = scene
                .world
                .colliders
                .iter()
                .map(|(handle, c)| (aabb_distance(origin, &c.compute_aabb()), handle))
                .collect();
            order.sort_by(|a, b| a.0.total_cmp(&b.0));
            for (near, handle) in order {
                let collider = &scene.world.colliders[handle];
                let [u0, u1, v0, v1] = screen_rect(camera, &collider.compute_aabb());
                // Cast in the shape's frame: one transform per collider, not per ray.
                let pose = collider.position();
                let inverse = pose.rotation.inverse();
                let local_origin = inverse * (origin - pose.translation);
                let shape = collider.shape();
                for v in v0..v1 {
                    for u in u0..u1 {
                        let i = v * camera.width + u;
                        if near >= hits.best[i] {
                            continue;
                        }
                        let ray = Ray::new(local_origin, inverse * rays[i]);
                        if let Some(hit) = shape.cast_local_ray_and_get_normal(
                            &ray,
                            hits.best[i].min(FAR * 4.0),
                            true,
                        ) && hit.time_of_impact < hits.best[i]
                        {
                            hits.best[i] = hit.time_of_impact;
                            hits.nearest[i] = Some((handle, pose.rotation * hit.normal));
                        }
                    }
                }
            }
        })
    }

    /// The straightforward renderer: one BVH ray cast per pixel (the check for [`CameraRig::render`]).
    pub fn render_reference(&self, scene: &Scene, gripper_pose: &Pose) -> Vec<CameraFrame> {
        let query = scene
            .world
            .query_pipeline_with_filter(QueryFilter::default());
        self.render_with(scene, gripper_pose, |camera, rays, hits| {
            let origin = camera.extrinsics.translation;
            for (i, dir) in rays.iter().enumerate() {
                let ray = Ray::new(origin, *dir);
                if let Some((handle, hit)) = query.cast_ray_and_get_normal(&ray, FAR * 4.0, true) {
                    hits.best[i] = hit.time_of_impact;
                    hits.nearest[i] = Some((handle, hit.normal));
                }
            }
        })
    }

    /// Every camera's frame, its nearest hits found by `cast` (from the camera, its
    /// pixels' ray directions and empty hits).
    fn render_with(
        &self,
        scene: &Scene,
        gripper_pose: &Pose,
        cast: impl Fn(&Camera, &[Vec3], &mut Hits),
    ) -> Vec<CameraFrame> {
        self.cameras(gripper_pose)
            .into_iter()
            .map(|camera| {
                let rays = pixel_rays(&camera);
                let mut hits = Hits::none(camera.width * camera.height);
                cast(&camera, &rays, &mut hits);
                let mut frame = self.shade(scene, camera, &rays, &hits);
                frame.camera.extrinsics = self.to_base(&frame.camera.extrinsics);
                frame
            })
            .collect()
    }

    /// Colour, depth and mask images from the nearest hit per pixel.
    fn shade(&self, scene: &Scene, camera: Camera, rays: &[Vec3], hits: &Hits) -> CameraFrame {
        let n = camera.width * camera.height;
        let light = &self.lighting;
        let mut rgb = vec![light.sky; n];
        let mut depth = vec![FAR; n];
        let mut mask = vec![0u32; n];
        let axis = camera.extrinsics.transform_vector(Vec3::Z);
        for i in 0..n {
            let Some((handle, normal)) = hits.nearest[i] else {
                continue;
            };
            let z = hits.best[i] * rays[i].dot(axis);
            if !(NEAR..FAR).contains(&z) {
                continue;
            }
            let data = scene.world.colliders[handle].user_data;
            let lambert = light.ambient + light.diffuse * normal.dot(light.direction).max(0.0);
            let object = &scene.objects[collider_object_id(data) as usize - 1];
            let pattern = object.texture.map_or(1.0, |t| {
                let hit = camera.extrinsics.translation + rays[i] * hits.best[i];
                let body = scene.world.bodies[object.body].position();
                t.brightness(body.inverse_transform_point(hit))
            });
            let gain = light.colour * (lambert * pattern);
            let colour = collider_colour(data);
            rgb[i] =
                std::array::from_fn(|k| (f32::from(colour[k]) * gain[k]).round().min(255.0) as u8);
            depth[i] = z;
            mask[i] = collider_object_id(data);
        }
        let (width, height) = (camera.width, camera.height);
        CameraFrame {
            rgb: RgbImage {
                width,
                height,
                data: rgb,
            },
            depth: DepthImage {
                width,
                height,
                data: depth,
            },
            mask,
            camera,
        }
    }
}

/// The nearest hit per pixel: its distance along the ray, and the collider with the
/// surface normal in the world frame.
struct Hits {
    best: Vec<f32>,
    nearest: Vec<Option<(ColliderHandle, Vec3)>>,
}

impl Hits {
    fn none(pixels: usize) -> Self {
        Self {
            best: vec![f32::INFINITY; pixels],
            nearest: vec![None; pixels],
        }
    }
}

/// The unit direction of every pixel's ray, row-major (all start at the camera centre).
fn pixel_rays(camera: &Camera) -> Vec<Vec3> {
    let w = camera.width;
    (0..w * camera.height)
        .map(|i| camera.pixel_ray((i % w) as f32, (i / w) as f32).1)
        .collect()
}

/// Distance from `p` to the box (0 inside).
fn aabb_distance(p: Vec3, aabb: &rapier3d::parry::bounding_volume::Aabb) -> f32 {
    let d = (aabb.mins - p).max(p - aabb.maxs).max(Vec3::ZERO);
    d.length()
}

/// Pixel columns `u0..u1` and rows `v0..v1` that the box can cover (all of them when
/// part of it is behind the camera).
fn screen_rect(camera: &Camera, aabb: &rapier3d::parry::bounding_volume::Aabb) -> [usize; 4] {
    let (w, h) = (camera.width, camera.height);
    let full = [0, w, 0, h];
    let (mut lo, mut hi) = (
        glam::Vec2::splat(f32::INFINITY),
        glam::Vec2::splat(f32::NEG_INFINITY),
    );
    for k in 0..8 {
        let corner = Vec3::new(
            if k & 1 == 0 { aabb.mins.x } else { aabb.maxs.x },
            if k & 2 == 0 { aabb.mins.y } else { aabb.maxs.y },
            if k & 4 == 0 { aabb.mins.z } else { aabb.maxs.z },
        );
        match camera.project(corner) {
            Some((u, v, z)) if z > NEAR => {
                lo = lo.min(glam::Vec2::new(u, v));
                hi = hi.max(glam::Vec2::new(u, v));
            }
            _ => return full,
        }
    }
    // Pixel (u, v) casts its ray through integer coordinates; keep a pixel of margin.
    let clamp = |x: f32, n: usize| x.clamp(0.0, n as f32) as usize;
    [
        clamp(lo.x.floor() - 1.0, w),
        clamp(hi.x.ceil() + 2.0, w),
        clamp(lo.y.floor() - 1.0, h),
        clamp(hi.y.ceil() + 2.0, h),
    ]
}

#[cfg(test)]
mod tests {
    use crate::env::Env;

    /// The fast renderer matches one BVH ray cast per pixel.
    #[test]
    fn fast_render_matches_reference() {
        for (task, seed) in [("put_item_in_drawer", 3), ("turn_tap", 1), ("close_jar", 2)] {
            let env = Env::new(task, 0, seed, 64).unwrap();
            let pose = env.gripper.pose(&env.scene);
            let fast = env.camera_rig().render(&env.scene, &pose);
            let slow = env.camera_rig().render_reference(&env.scene, &pose);
            for (a, b) in fast.iter().zip(&slow) {
                let differ = a.mask.iter().zip(&b.mask).filter(|(x, y)| x != y).count();
                // Ties on shared faces may go either way; nothing else may differ.
                assert!(
                    differ <= a.mask.len() / 500,
                    "{task}: {differ} mask pixels differ"
                );
                let depth_err = a
                    .depth
                    .data
                    .iter()
                    .zip(&b.depth.data)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0f32, f32::max);
                assert!(depth_err < 1e-3, "{task}: depth differs by {depth_err}");
                assert!(a.mask.iter().any(|&m| m > 2), "{task}: no object in view");
            }
        }
    }
}
