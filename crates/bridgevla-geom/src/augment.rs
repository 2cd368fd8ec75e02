//! The reference's training augmentation: one random rigid transform applied jointly
//! to the point cloud and the target action, so that the pair stays consistent.

use crate::cloud::{PointCloud, World};
use crate::{Bounds, Pose};
use glam::{Quat, Vec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Random translation (a fraction of the workspace extent per axis) and yaw about the
/// action position; the translation is clamped so that the action stays in bounds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidAugmentation {
    /// Translation range per axis as a fraction of the workspace extent (`+-`).
    pub translation_fraction: Vec3,
    /// Yaw range in degrees (`+-`), about the world z axis through the action position.
    pub max_yaw_deg: f32,
}

impl Default for RigidAugmentation {
    /// The reference's ranges: `+-0.125` of the extent per axis, `+-45` degrees of yaw.
    fn default() -> Self {
        Self {
            translation_fraction: Vec3::splat(0.125),
            max_yaw_deg: 45.0,
        }
    }
}

impl RigidAugmentation {
    /// No perturbation at all.
    pub const NONE: RigidAugmentation = RigidAugmentation {
        translation_fraction: Vec3::ZERO,
        max_yaw_deg: 0.0,
    };

    /// A world-frame transform `p -> Rz(yaw) (p - anchor) + anchor + shift`, with
    /// `anchor + shift` inside `bounds` whenever `anchor` is.
    pub fn sample(&self, bounds: &Bounds, anchor: Vec3, rng: &mut impl Rng) -> Pose {
        let range = self.translation_fraction * bounds.extent();
        let mut unit = || rng.random_range(-1.0f32..=1.0);
        let raw = Vec3::new(unit(), unit(), unit()) * range;
        let yaw = (unit() * self.max_yaw_deg).to_radians();
        let shift = bounds.clamp(anchor + raw) - bounds.clamp(anchor);
        let rotation = Quat::from_rotation_z(yaw);
        Pose::new(rotation, anchor + shift - rotation * anchor)
    }

    /// [`RigidAugmentation::sample`] from a seed: the same seed gives the same transform on every platform.
    pub fn sample_seeded(&self, bounds: &Bounds, anchor: Vec3, seed: u64) -> Pose {
        self.sample(bounds, anchor, &mut ChaCha8Rng::seed_from_u64(seed))
    }

    /// Applies one sampled transform to a cloud and a target pose together.
    pub fn apply(
        &self,
        cloud: &PointCloud<World>,
        target: &Pose,
        bounds: &Bounds,
        seed: u64,
    ) -> (PointCloud<World>, Pose) {
        let t = self.sample_seeded(bounds, target.translation, seed);
        (cloud.transformed(&t), t.compose(target))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn deterministic_from_seed() {
        let aug = RigidAugmentation::default();
        let b = Bounds::RLBENCH;
        let a = Vec3::new(0.1, 0.2, 0.9);
        assert_eq!(aug.sample_seeded(&b, a, 42), aug.sample_seeded(&b, a, 42));
        assert_ne!(aug.sample_seeded(&b, a, 42), aug.sample_seeded(&b, a, 43));
        let none = RigidAugmentation::NONE.sample_seeded(&b, a, 1);
        assert!(
            none.translation.length() < 1e-6 && none.rotation.angle_between(Quat::IDENTITY) < 1e-6
        );
    }

    #[test]
    fn cloud_and_target_move_together() {
        let mut cloud = PointCloud::<World>::default();
        cloud.push(Vec3::new(0.1, 0.2, 0.9), [1; 3]);
        cloud.push(Vec3::new(0.3, 0.0, 0.8), [2; 3]);
        let target = Pose::new(Quat::from_rotation_x(0.3), Vec3::new(0.1, 0.2, 0.9));
        let (moved, new_target) =
            RigidAugmentation::default().apply(&cloud, &target, &Bounds::RLBENCH, 7);
        // The point at the target stays at the target; distances are preserved.
        assert!(moved.points()[0].abs_diff_eq(new_target.translation, 1e-5));
        let d0 = cloud.points()[0].distance(cloud.points()[1]);
        let d1 = moved.points()[0].distance(moved.points()[1]);
        assert!((d0 - d1).abs() < 1e-5);
        // The target's orientation is yawed, not tilted: its z axis is unchanged.
        let z0 = target.rotation * Vec3::Z;
        let z1 = new_target.rotation * Vec3::Z;
        assert!((z0.z - z1.z).abs() < 1e-5);
    }

    proptest! {
        #[test]
        fn ranges_and_bounds_hold(seed in any::<u64>(), t in prop::array::uniform3(0.0f32..=1.0)) {
            let b = Bounds::RLBENCH;
            let anchor = b.min() + Vec3::from_array(t) * b.extent();
            let aug = RigidAugmentation::default();
            let pose = aug.sample_seeded(&b, anchor, seed);
            let moved = pose.transform_point(anchor);
            prop_assert!(b.contains(b.clamp(moved)) && (moved - b.clamp(moved)).length() < 1e-5);
            let shift = moved - anchor;
            prop_assert!(shift.abs().cmple(b.extent() * 0.125 + 1e-5).all());
            prop_assert!(pose.rotation.angle_between(Quat::IDENTITY).to_degrees() <= 45.0 + 1e-3);
            let axis = pose.rotation.to_axis_angle().0;
            prop_assert!(pose.rotation.angle_between(Quat::IDENTITY) < 1e-4 || axis.z.abs() > 0.999);
        }
    }
}
