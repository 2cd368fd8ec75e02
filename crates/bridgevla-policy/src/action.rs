//! The policy's output: a keyframe pose for the gripper and its two flags.

use bridgevla_geom::{Pose, Quat, Vec3};

/// A 6-DoF keyframe action in the base frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Action {
    /// Where the gripper should go (position in metres, orientation), base frame.
    pub pose: Pose,
    pub gripper_open: bool,
    /// Whether the motion there may ignore collisions (RLBench's flag).
    pub ignore_collisions: bool,
}

impl Action {
    /// `[x, y, z, qx, qy, qz, qw, gripper_open, ignore_collisions]`, the layout robots and
    /// RLBench take (flags as 0.0 or 1.0).
    pub fn to_array(&self) -> [f32; 9] {
        let t = self.pose.translation;
        let q = self.pose.rotation;
        [
            t.x,
            t.y,
            t.z,
            q.x,
            q.y,
            q.z,
            q.w,
            f32::from(u8::from(self.gripper_open)),
            f32::from(u8::from(self.ignore_collisions)),
        ]
    }

    /// The inverse of [`Action::to_array`] (flags: above 0.5 is true).
    pub fn from_array(a: [f32; 9]) -> Self {
        Self {
            pose: Pose::new(
                Quat::from_xyzw(a[3], a[4], a[5], a[6]).normalize(),
                Vec3::new(a[0], a[1], a[2]),
            ),
            gripper_open: a[7] > 0.5,
            ignore_collisions: a[8] > 0.5,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_array_layout_round_trips() {
        let a = Action {
            pose: Pose::new(Quat::from_rotation_z(0.5), Vec3::new(0.1, -0.2, 0.9)),
            gripper_open: false,
            ignore_collisions: true,
        };
        let array = a.to_array();
        assert_eq!(array[7..], [0.0, 1.0]);
        assert_eq!(array[..3], [0.1, -0.2, 0.9]);
        let back = Action::from_array(array);
        assert!(back.pose.translation.abs_diff_eq(a.pose.translation, 1e-7));
        assert!(back.pose.rotation.abs_diff_eq(a.pose.rotation, 1e-6));
        assert_eq!((back.gripper_open, back.ignore_collisions), (false, true));
    }
}
