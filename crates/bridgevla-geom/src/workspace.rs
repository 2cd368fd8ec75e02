//! The workspace box, the normalisation of world coordinates into the cube `[-1, 1]^3`
//! that the renderer and heatmaps work in, and the zoom of the second pass.

use crate::{GeomError, Result};
use glam::Vec3;

/// A point in world coordinates (metres).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct WorldPoint(pub Vec3);

/// A point in cube coordinates: the workspace mapped into `[-1, 1]^3`
/// (or, after a [`Zoom`], the zoomed cube).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CubePoint(pub Vec3);

/// An axis-aligned workspace box in world coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bounds {
    min: Vec3,
    max: Vec3,
}

impl Bounds {
    /// RLBench's workspace: x in [-0.3, 0.7], y in [-0.5, 0.5], z in [0.6, 1.6] metres.
    pub const RLBENCH: Bounds = Bounds {
        min: Vec3::new(-0.3, -0.5, 0.6),
        max: Vec3::new(0.7, 0.5, 1.6),
    };

    /// A box from its corners; errors unless finite with `min < max` on every axis.
    pub fn new(min: Vec3, max: Vec3) -> Result<Self> {
        let ok = min.is_finite() && max.is_finite() && min.cmplt(max).all();
        if !ok {
            return Err(GeomError::InvalidBounds {
                min: min.to_array(),
                max: max.to_array(),
            });
        }
        Ok(Self { min, max })
    }

    pub fn min(&self) -> Vec3 {
        self.min
    }

    pub fn max(&self) -> Vec3 {
        self.max
    }

    pub fn center(&self) -> Vec3 {
        (self.min + self.max) * 0.5
    }

    pub fn extent(&self) -> Vec3 {
        self.max - self.min
    }

    /// World units to cube units: `2 / max_extent` (one scale for all axes, so shapes keep their proportions).
    pub fn scale(&self) -> f32 {
        2.0 / self.extent().max_element()
    }

    /// Whether `p` lies inside the box (closed). False for NaN.
    pub fn contains(&self, p: Vec3) -> bool {
        p.cmpge(self.min).all() && p.cmple(self.max).all()
    }

    /// Clamps `p` into the box.
    pub fn clamp(&self, p: Vec3) -> Vec3 {
        p.clamp(self.min, self.max)
    }

    /// `(p - center) * scale`.
    pub fn to_cube(&self, p: WorldPoint) -> CubePoint {
        CubePoint((p.0 - self.center()) * self.scale())
    }

    /// The inverse of [`Bounds::to_cube`].
    pub fn to_world(&self, p: CubePoint) -> WorldPoint {
        WorldPoint(p.0 / self.scale() + self.center())
    }
}

/// The coarse-to-fine zoom: the second pass sees `factor * (p - center)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Zoom {
    pub center: CubePoint,
    pub factor: f32,
}

impl Zoom {
    /// The reference's zoom factor.
    pub const FACTOR: f32 = 4.0;

    /// A zoom by [`Zoom::FACTOR`] around `center`.
    pub fn around(center: CubePoint) -> Self {
        Self {
            center,
            factor: Self::FACTOR,
        }
    }

    /// Into the zoomed cube.
    pub fn apply(&self, p: CubePoint) -> CubePoint {
        CubePoint((p.0 - self.center.0) * self.factor)
    }

    /// Back from the zoomed cube: `p / factor + center`.
    pub fn invert(&self, p: CubePoint) -> CubePoint {
        CubePoint(p.0 / self.factor + self.center.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn rlbench_corners_map_to_cube_corners() {
        let b = Bounds::RLBENCH;
        assert!(
            b.to_cube(WorldPoint(b.min()))
                .0
                .abs_diff_eq(Vec3::splat(-1.0), 1e-6)
        );
        assert!(
            b.to_cube(WorldPoint(b.max()))
                .0
                .abs_diff_eq(Vec3::splat(1.0), 1e-6)
        );
        assert!(
            b.to_cube(WorldPoint(Vec3::new(0.2, 0.0, 1.1)))
                .0
                .abs_diff_eq(Vec3::ZERO, 1e-6)
        );
    }

    #[test]
    fn non_cubic_bounds_keep_proportions() {
        let b = Bounds::new(Vec3::ZERO, Vec3::new(2.0, 1.0, 0.5)).unwrap();
        assert_eq!(b.scale(), 1.0);
        let c = b.to_cube(WorldPoint(Vec3::new(2.0, 1.0, 0.5))).0;
        assert!(c.abs_diff_eq(Vec3::new(1.0, 0.5, 0.25), 1e-6));
    }

    #[test]
    fn invalid_bounds_are_errors() {
        assert!(Bounds::new(Vec3::ONE, Vec3::ZERO).is_err());
        assert!(Bounds::new(Vec3::ZERO, Vec3::new(1.0, 0.0, 1.0)).is_err());
        let e = Bounds::new(Vec3::ZERO, Vec3::splat(f32::NAN)).unwrap_err();
        assert!(e.to_string().contains("NaN"), "{e}");
        assert!(!Bounds::RLBENCH.contains(Vec3::splat(f32::NAN)));
    }

    #[test]
    fn zoom_matches_reference_formula() {
        let z = Zoom::around(CubePoint(Vec3::new(0.1, -0.2, 0.3)));
        let p = z.apply(CubePoint(Vec3::new(0.2, -0.2, 0.0))).0;
        assert!(p.abs_diff_eq(Vec3::new(0.4, 0.0, -1.2), 1e-6));
    }

    proptest! {
        #[test]
        fn cube_round_trip(
            lo in prop::array::uniform3(-2.0f32..0.0),
            size in prop::array::uniform3(0.1f32..3.0),
            t in prop::array::uniform3(0.0f32..1.0),
        ) {
            let lo = Vec3::from_array(lo);
            let b = Bounds::new(lo, lo + Vec3::from_array(size)).unwrap();
            let p = lo + Vec3::from_array(t) * b.extent();
            let c = b.to_cube(WorldPoint(p));
            prop_assert!(c.0.abs().max_element() <= 1.0 + 1e-5);
            prop_assert!(b.to_world(c).0.abs_diff_eq(p, 1e-5));
        }

        #[test]
        fn zoom_round_trip(c in prop::array::uniform3(-1.0f32..1.0), p in prop::array::uniform3(-1.0f32..1.0)) {
            let z = Zoom::around(CubePoint(Vec3::from_array(c)));
            let p = CubePoint(Vec3::from_array(p));
            prop_assert!(z.invert(z.apply(p)).0.abs_diff_eq(p.0, 1e-5));
        }
    }
}
