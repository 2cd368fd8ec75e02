//! Rigid transforms (SE(3)) as a rotation quaternion and a translation.

use crate::rotation::canonical_quat;
use crate::{GeomError, Result};
use glam::{DQuat, Mat3, Mat4, Quat, Vec3};

/// A rigid transform `p -> rotation * p + translation`.
///
/// As an end-effector pose it is the gripper frame in the world; as camera
/// extrinsics it is camera-to-world.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub rotation: Quat,
    pub translation: Vec3,
}

impl Default for Pose {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Pose {
    pub const IDENTITY: Pose = Pose {
        rotation: Quat::IDENTITY,
        translation: Vec3::ZERO,
    };

    pub fn new(rotation: Quat, translation: Vec3) -> Self {
        Self {
            rotation,
            translation,
        }
    }

    /// A pure translation.
    pub fn from_translation(translation: Vec3) -> Self {
        Self::new(Quat::IDENTITY, translation)
    }

    /// The inverse transform.
    pub fn inverse(&self) -> Self {
        let inv = self.rotation.inverse();
        Self::new(inv, -(inv * self.translation))
    }

    /// `self * other`: apply `other` first, then `self`.
    pub fn compose(&self, other: &Pose) -> Self {
        Self::new(
            (self.rotation * other.rotation).normalize(),
            self.rotation * other.translation + self.translation,
        )
    }

    pub fn transform_point(&self, p: Vec3) -> Vec3 {
        self.rotation * p + self.translation
    }

    pub fn transform_vector(&self, v: Vec3) -> Vec3 {
        self.rotation * v
    }

    /// The 4x4 homogeneous matrix.
    pub fn to_matrix(&self) -> Mat4 {
        Mat4::from_rotation_translation(self.rotation, self.translation)
    }

    /// From a 4x4 homogeneous matrix (column-major, glam's layout). The upper-left
    /// block must be a rotation (orthonormal, determinant +1) to within `1e-3`.
    pub fn from_matrix(m: &Mat4) -> Result<Self> {
        let values = m.to_cols_array();
        if let Some(&value) = values.iter().find(|v| !v.is_finite()) {
            return Err(GeomError::NonFinite {
                what: "pose matrix entry",
                value,
            });
        }
        let r = Mat3::from_mat4(*m);
        let err = (r.transpose() * r - Mat3::IDENTITY)
            .to_cols_array()
            .iter()
            .fold(0.0f32, |a, v| a.max(v.abs()));
        if err > 1e-3 || r.determinant() < 0.0 {
            return Err(GeomError::NotRigid {
                deviation: err,
                determinant: r.determinant(),
            });
        }
        Ok(Self::new(
            Quat::from_mat3(&r).normalize(),
            m.w_axis.truncate(),
        ))
    }

    /// From `[x, y, z, qx, qy, qz, qw]`, the first seven entries of the reference's action vector.
    pub fn from_xyz_quat(v: [f32; 7]) -> Result<Self> {
        if let Some(&value) = v.iter().find(|x| !x.is_finite()) {
            return Err(GeomError::NonFinite {
                what: "pose entry",
                value,
            });
        }
        let q = DQuat::from_xyzw(v[3] as f64, v[4] as f64, v[5] as f64, v[6] as f64);
        let q = canonical_quat(q)?;
        Ok(Self::new(q.as_quat(), Vec3::new(v[0], v[1], v[2])))
    }

    /// `[x, y, z, qx, qy, qz, qw]` with the quaternion canonical (`w >= 0`).
    pub fn to_xyz_quat(&self) -> [f32; 7] {
        let q = if self.rotation.w < 0.0 {
            -self.rotation
        } else {
            self.rotation
        };
        let t = self.translation;
        [t.x, t.y, t.z, q.x, q.y, q.z, q.w]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn any_pose() -> impl Strategy<Value = Pose> {
        (
            prop::array::uniform4(-1.0f32..1.0),
            prop::array::uniform3(-5.0f32..5.0),
        )
            .prop_filter("non-degenerate", |(q, _)| {
                q.iter().map(|v| v * v).sum::<f32>() > 1e-2
            })
            .prop_map(|(q, t)| Pose::new(Quat::from_array(q).normalize(), Vec3::from_array(t)))
    }

    #[test]
    fn hand_computed_transform() {
        // 90 degrees about z then shift by x+1: (1, 0, 0) -> (0, 1, 0) -> (1, 1, 0).
        let p = Pose::new(Quat::from_rotation_z(std::f32::consts::FRAC_PI_2), Vec3::X);
        assert!(
            p.transform_point(Vec3::X)
                .abs_diff_eq(Vec3::new(1.0, 1.0, 0.0), 1e-6)
        );
        assert!(p.transform_vector(Vec3::X).abs_diff_eq(Vec3::Y, 1e-6));
    }

    #[test]
    fn matrix_errors_name_the_problem() {
        let mut m = Mat4::IDENTITY;
        m.x_axis.x = 2.0;
        assert!(Pose::from_matrix(&m).is_err());
        let mut m = Mat4::IDENTITY;
        m.w_axis.y = f32::NAN;
        let e = Pose::from_matrix(&m).unwrap_err().to_string();
        assert!(e.contains("NaN"), "{e}");
        let e = Pose::from_xyz_quat([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).unwrap_err();
        assert!(matches!(e, GeomError::DegenerateQuaternion(_)));
    }

    proptest! {
        #[test]
        fn inverse_round_trip(p in any_pose(), x in prop::array::uniform3(-3.0f32..3.0)) {
            let x = Vec3::from_array(x);
            let back = p.inverse().transform_point(p.transform_point(x));
            prop_assert!(back.abs_diff_eq(x, 1e-4), "{} vs {}", back, x);
            let id = p.compose(&p.inverse());
            prop_assert!(id.translation.length() < 1e-4);
            prop_assert!(id.rotation.dot(Quat::IDENTITY).abs() > 1.0 - 1e-5);
        }

        #[test]
        fn compose_is_sequential_application(a in any_pose(), b in any_pose(), x in prop::array::uniform3(-3.0f32..3.0)) {
            let x = Vec3::from_array(x);
            let lhs = a.compose(&b).transform_point(x);
            let rhs = a.transform_point(b.transform_point(x));
            prop_assert!(lhs.abs_diff_eq(rhs, 1e-4));
        }

        #[test]
        fn matrix_and_vector_round_trip(p in any_pose()) {
            let m = Pose::from_matrix(&p.to_matrix()).unwrap();
            prop_assert!(m.translation.abs_diff_eq(p.translation, 1e-5));
            prop_assert!(m.rotation.dot(p.rotation).abs() > 1.0 - 1e-5);
            let v = Pose::from_xyz_quat(p.to_xyz_quat()).unwrap();
            prop_assert!(v.rotation.w >= 0.0);
            prop_assert!(v.rotation.dot(p.rotation).abs() > 1.0 - 1e-5);
        }
    }
}
