//! Coloured point clouds, tagged with the frame their coordinates are in.

use crate::workspace::{Bounds, CubePoint, WorldPoint, Zoom};
use crate::{GeomError, Pose, Result};
use glam::Vec3;
use std::marker::PhantomData;

/// The frame a cloud's coordinates are in: [`World`] (metres) or [`Cube`] (`[-1, 1]^3`).
pub trait Frame: Copy + Default + std::fmt::Debug + Send + Sync + 'static {}

/// World coordinates, metres.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct World;

/// Cube coordinates: the workspace normalised into `[-1, 1]^3`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Cube;

impl Frame for World {}
impl Frame for Cube {}

/// Points with one RGB colour each, in frame `F`.
#[derive(Debug, Clone, PartialEq)]
pub struct PointCloud<F: Frame> {
    points: Vec<Vec3>,
    colors: Vec<[u8; 3]>,
    frame: PhantomData<F>,
}

impl<F: Frame> Default for PointCloud<F> {
    fn default() -> Self {
        Self {
            points: Vec::new(),
            colors: Vec::new(),
            frame: PhantomData,
        }
    }
}

impl<F: Frame> PointCloud<F> {
    /// A cloud from matching point and colour lists.
    pub fn new(points: Vec<Vec3>, colors: Vec<[u8; 3]>) -> Result<Self> {
        if points.len() != colors.len() {
            return Err(GeomError::WrongLength {
                what: "point cloud colours",
                expected: points.len(),
                actual: colors.len(),
            });
        }
        Ok(Self {
            points,
            colors,
            frame: PhantomData,
        })
    }

    /// An empty cloud with room for `n` points.
    pub fn with_capacity(n: usize) -> Self {
        Self {
            points: Vec::with_capacity(n),
            colors: Vec::with_capacity(n),
            frame: PhantomData,
        }
    }

    pub fn push(&mut self, point: Vec3, color: [u8; 3]) {
        self.points.push(point);
        self.colors.push(color);
    }

    /// Appends all points of `other` (same frame).
    pub fn extend(&mut self, other: &PointCloud<F>) {
        self.points.extend_from_slice(&other.points);
        self.colors.extend_from_slice(&other.colors);
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    pub fn points(&self) -> &[Vec3] {
        &self.points
    }

    pub fn colors(&self) -> &[[u8; 3]] {
        &self.colors
    }

    /// The colours, to repaint in place (the points stay as they are).
    pub fn colors_mut(&mut self) -> &mut [[u8; 3]] {
        &mut self.colors
    }

    /// Errors on the first point with a NaN or infinite coordinate.
    pub fn check_finite(&self) -> Result<()> {
        match self.points.iter().position(|p| !p.is_finite()) {
            None => Ok(()),
            Some(index) => {
                let p = self.points[index];
                Err(GeomError::NonFinitePoint {
                    index,
                    x: p.x,
                    y: p.y,
                    z: p.z,
                })
            }
        }
    }

    /// Keeps the points for which `keep` is true.
    pub fn retain(&mut self, mut keep: impl FnMut(Vec3) -> bool) {
        let mut j = 0;
        for i in 0..self.points.len() {
            if keep(self.points[i]) {
                self.points[j] = self.points[i];
                self.colors[j] = self.colors[i];
                j += 1;
            }
        }
        self.points.truncate(j);
        self.colors.truncate(j);
    }

    /// Applies `f` to every point, keeping the colours; `G` is the frame of the result.
    fn map_points<G: Frame>(&self, f: impl Fn(Vec3) -> Vec3) -> PointCloud<G> {
        PointCloud {
            points: self.points.iter().map(|&p| f(p)).collect(),
            colors: self.colors.clone(),
            frame: PhantomData,
        }
    }

    /// The cloud moved by a rigid transform (in its own frame).
    pub fn transformed(&self, pose: &Pose) -> PointCloud<F> {
        self.map_points(|p| pose.transform_point(p))
    }
}

impl PointCloud<World> {
    /// Drops non-finite points and points outside `bounds`, as the reference does
    /// before rendering.
    pub fn crop(&mut self, bounds: &Bounds) {
        self.retain(|p| bounds.contains(p));
    }

    /// The cloud in cube coordinates of `bounds` (no cropping: see [`PointCloud::crop`]).
    pub fn to_cube(&self, bounds: &Bounds) -> PointCloud<Cube> {
        self.map_points(|p| bounds.to_cube(WorldPoint(p)).0)
    }
}

impl PointCloud<Cube> {
    /// The cloud in the zoomed cube of the second pass.
    pub fn zoomed(&self, zoom: &Zoom) -> PointCloud<Cube> {
        self.map_points(|p| zoom.apply(CubePoint(p)).0)
    }

    /// Back to world coordinates of `bounds`.
    pub fn to_world(&self, bounds: &Bounds) -> PointCloud<World> {
        self.map_points(|p| bounds.to_world(CubePoint(p)).0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crop_drops_nan_inf_and_outside() {
        let pts = vec![
            Vec3::new(0.0, 0.0, 1.0),
            Vec3::new(f32::NAN, 0.0, 1.0),
            Vec3::new(0.0, f32::INFINITY, 1.0),
            Vec3::new(5.0, 0.0, 1.0),
            Vec3::new(0.7, 0.5, 1.6),
        ];
        let colors = (0..5).map(|i| [i as u8; 3]).collect();
        let mut c = PointCloud::<World>::new(pts, colors).unwrap();
        assert!(matches!(
            c.check_finite(),
            Err(GeomError::NonFinitePoint { index: 1, .. })
        ));
        c.crop(&Bounds::RLBENCH);
        assert_eq!(c.len(), 2);
        assert_eq!(c.colors(), &[[0; 3], [4; 3]]);
        c.check_finite().unwrap();
    }

    #[test]
    fn mismatched_colours_are_an_error() {
        let e = PointCloud::<World>::new(vec![Vec3::ZERO], vec![]).unwrap_err();
        assert!(e.to_string().contains("expected 1"), "{e}");
    }

    #[test]
    fn cube_round_trip_and_zoom() {
        let b = Bounds::RLBENCH;
        let mut c = PointCloud::<World>::default();
        c.push(Vec3::new(0.2, 0.0, 1.1), [1, 2, 3]);
        c.push(Vec3::new(0.7, 0.5, 1.6), [4, 5, 6]);
        let cube = c.to_cube(&b);
        assert!(cube.points()[1].abs_diff_eq(Vec3::ONE, 1e-6));
        let z = cube.zoomed(&Zoom::around(CubePoint(Vec3::splat(0.75))));
        assert!(z.points()[1].abs_diff_eq(Vec3::ONE, 1e-6));
        let back = cube.to_world(&b);
        assert!(back.points()[0].abs_diff_eq(c.points()[0], 1e-6));
        assert_eq!(back.colors(), c.colors());
    }
}
