//! Pinhole cameras and depth images -> world-frame point clouds.
//!
//! Conventions are RLBench's: the camera frame has x right, y down and z along the
//! optical axis; pixel `(u, v)` is (column, row) at integer coordinates; depth is the
//! metric distance along the optical axis (z), not along the ray; extrinsics map
//! camera to world.

use crate::cloud::{PointCloud, World};
use crate::{GeomError, Pose, Result};
use glam::{Mat3, Quat, Vec3};

/// Pinhole intrinsics: `u = fx * x / z + cx`, `v = fy * y / z + cy`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

impl Intrinsics {
    /// From a row-major 3x3 matrix `[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`.
    pub fn from_matrix(k: [[f32; 3]; 3]) -> Result<Self> {
        for &value in k.iter().flatten() {
            if !value.is_finite() {
                return Err(GeomError::NonFinite {
                    what: "intrinsics entry",
                    value,
                });
            }
        }
        for (what, value) in [
            ("|fx| of the intrinsics", k[0][0]),
            ("|fy| of the intrinsics", k[1][1]),
        ] {
            if value == 0.0 {
                return Err(GeomError::NotPositive { what, value: 0.0 });
            }
        }
        Ok(Self {
            fx: k[0][0],
            fy: k[1][1],
            cx: k[0][2],
            cy: k[1][2],
        })
    }

    /// Row-major 3x3 matrix.
    pub fn to_matrix(&self) -> [[f32; 3]; 3] {
        [
            [self.fx, 0.0, self.cx],
            [0.0, self.fy, self.cy],
            [0.0, 0.0, 1.0],
        ]
    }

    /// Square pixels, principal point at the image centre, horizontal field of view in degrees.
    pub fn from_fov(width: usize, height: usize, fov_deg: f32) -> Self {
        let f = width as f32 / (2.0 * (fov_deg.to_radians() / 2.0).tan());
        Self {
            fx: f,
            fy: f,
            cx: width as f32 / 2.0,
            cy: height as f32 / 2.0,
        }
    }
}

/// A metric depth image (metres along the optical axis), row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

/// An RGB image, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<[u8; 3]>,
}

/// A calibrated camera: image size, intrinsics, camera-to-world extrinsics and clip planes.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub width: usize,
    pub height: usize,
    pub intrinsics: Intrinsics,
    pub extrinsics: Pose,
    pub near: f32,
    pub far: f32,
}

impl Camera {
    /// Camera-to-world pose of a camera at `eye` looking at `target`, with image-up
    /// as close to `up` as possible (x right, y down, z forward).
    pub fn look_at(eye: Vec3, target: Vec3, up: Vec3) -> Result<Pose> {
        let forward = (target - eye).normalize_or_zero();
        let right = forward.cross(up).normalize_or_zero();
        if forward == Vec3::ZERO || right == Vec3::ZERO || !eye.is_finite() {
            return Err(GeomError::NonFinite {
                what: "look-at direction (eye == target, or up parallel to the view)",
                value: (target - eye).length(),
            });
        }
        let down = forward.cross(right);
        let r = Mat3::from_cols(right, down, forward);
        Ok(Pose::new(Quat::from_mat3(&r).normalize(), eye))
    }

    /// The world-frame ray through pixel `(u, v)`: origin and unit direction.
    pub fn pixel_ray(&self, u: f32, v: f32) -> (Vec3, Vec3) {
        let k = &self.intrinsics;
        let d = Vec3::new((u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0);
        let dir = self.extrinsics.transform_vector(d).normalize();
        (self.extrinsics.translation, dir)
    }

    /// Projects a world point to `(u, v, depth)`; `None` behind the camera.
    pub fn project(&self, p: Vec3) -> Option<(f32, f32, f32)> {
        let c = self.extrinsics.inverse().transform_point(p);
        if c.z <= 0.0 {
            return None;
        }
        let k = &self.intrinsics;
        Some((k.fx * c.x / c.z + k.cx, k.fy * c.y / c.z + k.cy, c.z))
    }

    /// World-frame points of every pixel with a finite positive depth, coloured from `rgb`.
    /// Points are not cropped to any workspace (see [`PointCloud::crop`]).
    pub fn unproject(&self, depth: &DepthImage, rgb: &RgbImage) -> Result<PointCloud<World>> {
        let n = self.width * self.height;
        for (what, w, h, len) in [
            ("depth image", depth.width, depth.height, depth.data.len()),
            ("rgb image", rgb.width, rgb.height, rgb.data.len()),
        ] {
            if w != self.width || h != self.height || len != n {
                return Err(GeomError::WrongLength {
                    what,
                    expected: n,
                    actual: if w * h == n { len } else { w * h },
                });
            }
        }
        let k = self.intrinsics;
        let pose = self.extrinsics;
        let mut cloud = PointCloud::with_capacity(n);
        for v in 0..self.height {
            for u in 0..self.width {
                let i = v * self.width + u;
                let z = depth.data[i];
                if !(z.is_finite() && z > 0.0) {
                    continue;
                }
                let c = Vec3::new(
                    (u as f32 - k.cx) * z / k.fx,
                    (v as f32 - k.cy) * z / k.fy,
                    z,
                );
                cloud.push(pose.transform_point(c), rgb.data[i]);
            }
        }
        Ok(cloud)
    }
}

/// Fuses the clouds of several cameras into one world-frame cloud.
pub fn fuse<'a>(
    views: impl IntoIterator<Item = (&'a Camera, &'a DepthImage, &'a RgbImage)>,
) -> Result<PointCloud<World>> {
    let mut cloud = PointCloud::default();
    for (camera, depth, rgb) in views {
        cloud.extend(&camera.unproject(depth, rgb)?);
    }
    Ok(cloud)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Bounds;

    fn camera(eye: Vec3, target: Vec3) -> Camera {
        Camera {
            width: 32,
            height: 24,
            intrinsics: Intrinsics::from_fov(32, 24, 60.0),
            extrinsics: Camera::look_at(eye, target, Vec3::Z).unwrap(),
            near: 0.01,
            far: 5.0,
        }
    }

    /// A depth image of the plane z = `height` seen by `cam`, by ray-plane intersection.
    fn plane_depth(cam: &Camera, height: f32) -> DepthImage {
        let inv = cam.extrinsics.inverse();
        let mut data = Vec::new();
        for v in 0..cam.height {
            for u in 0..cam.width {
                let (o, d) = cam.pixel_ray(u as f32, v as f32);
                let t = (height - o.z) / d.z;
                let hit = o + d * t;
                data.push(if t > 0.0 {
                    inv.transform_point(hit).z
                } else {
                    f32::NAN
                });
            }
        }
        DepthImage {
            width: cam.width,
            height: cam.height,
            data,
        }
    }

    #[test]
    fn look_at_axes() {
        // Looking straight down from above with up = +y: x right, y down, z forward.
        let pose = Camera::look_at(Vec3::new(0.0, 0.0, 2.0), Vec3::ZERO, Vec3::Y).unwrap();
        assert!(pose.transform_vector(Vec3::Z).abs_diff_eq(-Vec3::Z, 1e-6));
        assert!(pose.transform_vector(Vec3::X).abs_diff_eq(Vec3::X, 1e-6));
        assert!(pose.transform_vector(Vec3::Y).abs_diff_eq(-Vec3::Y, 1e-6));
        assert!(Camera::look_at(Vec3::Z, Vec3::ZERO, Vec3::Z).is_err());
    }

    #[test]
    fn depth_of_a_plane_unprojects_onto_the_plane() {
        let cam = camera(Vec3::new(1.0, 0.5, 1.5), Vec3::new(0.2, 0.0, 0.75));
        let depth = plane_depth(&cam, 0.75);
        let rgb = RgbImage {
            width: 32,
            height: 24,
            data: vec![[9, 8, 7]; 32 * 24],
        };
        let cloud = cam.unproject(&depth, &rgb).unwrap();
        assert_eq!(cloud.len(), 32 * 24);
        for p in cloud.points() {
            assert!((p.z - 0.75).abs() < 1e-4, "{p}");
        }
        // Every point projects back to its pixel.
        for (i, p) in cloud.points().iter().enumerate() {
            let (u, v, _) = cam.project(*p).unwrap();
            assert!((u - (i % 32) as f32).abs() < 1e-2 && (v - (i / 32) as f32).abs() < 1e-2);
        }
    }

    #[test]
    fn fusion_drops_invalid_depth_and_crop_drops_outside() {
        let a = camera(Vec3::new(1.2, 0.0, 1.5), Vec3::new(0.2, 0.0, 0.75));
        let b = camera(Vec3::new(0.2, 1.0, 1.5), Vec3::new(0.2, 0.0, 0.75));
        let mut da = plane_depth(&a, 0.75);
        da.data[0] = f32::NAN;
        da.data[1] = f32::INFINITY;
        da.data[2] = 0.0;
        let db = plane_depth(&b, 0.75);
        let rgb = RgbImage {
            width: 32,
            height: 24,
            data: vec![[1, 2, 3]; 32 * 24],
        };
        let mut cloud = fuse([(&a, &da, &rgb), (&b, &db, &rgb)]).unwrap();
        assert_eq!(cloud.len(), 2 * 32 * 24 - 3);
        cloud.check_finite().unwrap();
        let before = cloud.len();
        cloud.crop(&Bounds::RLBENCH);
        assert!(cloud.len() <= before);
        assert!(cloud.points().iter().all(|p| Bounds::RLBENCH.contains(*p)));
    }

    #[test]
    fn wrong_image_size_is_an_error() {
        let cam = camera(Vec3::new(1.0, 0.0, 1.0), Vec3::ZERO);
        let depth = DepthImage {
            width: 32,
            height: 24,
            data: vec![1.0; 10],
        };
        let rgb = RgbImage {
            width: 32,
            height: 24,
            data: vec![[0; 3]; 32 * 24],
        };
        let e = cam.unproject(&depth, &rgb).unwrap_err().to_string();
        assert!(e.contains("depth image") && e.contains("768"), "{e}");
        assert!(
            Intrinsics::from_matrix([[0.0, 0.0, 1.0], [0.0, 1.0, 1.0], [0.0, 0.0, 1.0]]).is_err()
        );
    }
}
