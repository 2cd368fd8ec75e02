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
use rapier3d::prelude::{QueryFilter, Ray};

/// RLBench's camera names, in the order episodes store them.
pub const CAMERA_NAMES: [&str; 4] = ["front", "left_shoulder", "right_shoulder", "wrist"];
/// Near and far clip planes (m); background pixels read `far`.
pub const NEAR: f32 = 0.01;
pub const FAR: f32 = 4.5;

const AMBIENT: f32 = 0.45;
const DIFFUSE: f32 = 0.55;
const SKY: [u8; 3] = [0, 0, 0];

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
    light: Vec3,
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
            light: Vec3::new(0.4, 0.3, 1.0).normalize(),
        })
    }

    /// The calibrated cameras for the gripper at `gripper_pose`.
    pub fn cameras(&self, gripper_pose: &Pose) -> Vec<Camera> {
        self.mounts
            .iter()
            .map(|(_, mount, fov)| {
                let extrinsics = match mount {
                    Mount::World(p) => *p,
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

    /// Renders every camera: RGB, metric depth along the optical axis and object masks.
    pub fn render(&self, scene: &Scene, gripper_pose: &Pose) -> Vec<CameraFrame> {
        let query = scene
            .world
            .query_pipeline_with_filter(QueryFilter::default());
        self.cameras(gripper_pose)
            .into_iter()
            .map(|camera| {
                let n = camera.width * camera.height;
                let mut rgb = vec![SKY; n];
                let mut depth = vec![FAR; n];
                let mut mask = vec![0u32; n];
                let axis = camera.extrinsics.transform_vector(Vec3::Z);
                for v in 0..camera.height {
                    for u in 0..camera.width {
                        let (origin, dir) = camera.pixel_ray(u as f32, v as f32);
                        let ray = Ray::new(origin, dir);
                        let max_toi = FAR / dir.dot(axis).max(1e-3);
                        let Some((handle, hit)) =
                            query.cast_ray_and_get_normal(&ray, max_toi, true)
                        else {
                            continue;
                        };
                        let z = hit.time_of_impact * dir.dot(axis);
                        if z < NEAR {
                            continue;
                        }
                        let i = v * camera.width + u;
                        let data = scene.world.colliders[handle].user_data;
                        let base = collider_colour(data);
                        let shade = AMBIENT + DIFFUSE * hit.normal.dot(self.light).max(0.0);
                        rgb[i] = base.map(|c| (f32::from(c) * shade).round().min(255.0) as u8);
                        depth[i] = z.min(FAR);
                        mask[i] = collider_object_id(data);
                    }
                }
                CameraFrame {
                    rgb: RgbImage {
                        width: camera.width,
                        height: camera.height,
                        data: rgb,
                    },
                    depth: DepthImage {
                        width: camera.width,
                        height: camera.height,
                        data: depth,
                    },
                    mask,
                    camera,
                }
            })
            .collect()
    }
}
