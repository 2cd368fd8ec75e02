//! A keyframe action: where the gripper goes and its two flags. What the policy outputs,
//! the simulator executes and the server sends, one type for all three.

use crate::{DataError, Result};
use bridgevla_geom::Pose;

/// A keyframe action: `[x, y, z, qx, qy, qz, qw, gripper_open, ignore_collisions]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Action {
    pub pose: Pose,
    pub gripper_open: bool,
    pub ignore_collisions: bool,
}

impl Action {
    pub fn new(pose: Pose, gripper_open: bool, ignore_collisions: bool) -> Self {
        Self {
            pose,
            gripper_open,
            ignore_collisions,
        }
    }

    /// From the 9-vector the policy outputs (quaternion normalised, flags at 0.5).
    pub fn from_vector(v: [f32; 9]) -> Result<Self> {
        if let Some(bad) = v.iter().find(|x| !x.is_finite()) {
            return Err(DataError::Invalid(format!(
                "non-finite entry {bad} in action {v:?}"
            )));
        }
        let pose = Pose::from_xyz_quat([v[0], v[1], v[2], v[3], v[4], v[5], v[6]])
            .map_err(|e| DataError::Invalid(format!("action {v:?}: {e}")))?;
        Ok(Self::new(pose, v[7] > 0.5, v[8] > 0.5))
    }

    /// `[x, y, z, qx, qy, qz, qw, gripper_open, ignore_collisions]` (quaternion with
    /// w >= 0, flags as 0.0 or 1.0): the layout robots, RLBench and the server take.
    pub fn to_vector(&self) -> [f32; 9] {
        let p = self.pose.to_xyz_quat();
        [
            p[0],
            p[1],
            p[2],
            p[3],
            p[4],
            p[5],
            p[6],
            f32::from(u8::from(self.gripper_open)),
            f32::from(u8::from(self.ignore_collisions)),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bridgevla_geom::{Quat, Vec3};

    #[test]
    fn the_vector_layout_round_trips_and_refuses_non_finite_entries() {
        let a = Action::new(
            Pose::new(Quat::from_rotation_z(0.5), Vec3::new(0.1, -0.2, 0.9)),
            false,
            true,
        );
        let v = a.to_vector();
        assert_eq!(v[7..], [0.0, 1.0]);
        assert_eq!(v[..3], [0.1, -0.2, 0.9]);
        let back = Action::from_vector(v).unwrap();
        assert!(back.pose.translation.abs_diff_eq(a.pose.translation, 1e-7));
        assert!(back.pose.rotation.abs_diff_eq(a.pose.rotation, 1e-6));
        assert_eq!((back.gripper_open, back.ignore_collisions), (false, true));
        let e = Action::from_vector([0.0, 0.0, f32::NAN, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0]);
        assert!(e.is_err_and(|e| e.to_string().contains("NaN")));
    }
}
