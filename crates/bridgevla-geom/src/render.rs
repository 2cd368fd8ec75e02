//! The orthographic renderer of RVT-2 and BridgeVLA: a cube-coordinate point cloud
//! drawn into three axis-aligned views.
//!
//! Each view is an orthographic camera on a face of the cube `[-1, 1]^3` looking at
//! the origin, with the OpenCV camera frame (x right, y down) and `size / 2` pixels
//! per cube unit, principal point `size / 2`:
//!
//! | view  | eye | up | column `u`     | row `v`        | depth   |
//! |-------|-----|----|----------------|----------------|---------|
//! | top   | +z  | +y | `f x + c`      | `-f y + c`     | `1 - z` |
//! | front | +x  | +z | `f y + c`      | `-f z + c`     | `1 - x` |
//! | right | +y  | +z | `-f x + c`     | `-f z + c`     | `1 - y` |
//!
//! Pixel `(col, row)` covers `[col, col + 1) x [row, row + 1)` in `(u, v)`, so its
//! centre is `(col + 0.5, row + 0.5)`. The nearest point wins each pixel (z-buffer);
//! then every drawn point is splatted as a screen-space disc of `splat_radius` cube
//! units and each pixel takes the nearest disc that covers its centre. Points outside
//! the cube are not drawn. Ties are broken by point index, so output is deterministic.

use crate::cloud::{Cube, PointCloud};
use crate::workspace::CubePoint;
use glam::Vec3;

/// One of the three orthographic views.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum View {
    Top,
    Front,
    Right,
}

impl View {
    /// The views in the model's order.
    pub const ALL: [View; 3] = [View::Top, View::Front, View::Right];

    pub fn name(self) -> &'static str {
        match self {
            View::Top => "top",
            View::Front => "front",
            View::Right => "right",
        }
    }

    /// `(u, v, depth)` of a cube point in cube units: the camera frame of the view.
    #[inline(always)]
    fn axes(self, p: Vec3) -> (f32, f32, f32) {
        match self {
            View::Top => (p.x, -p.y, 1.0 - p.z),
            View::Front => (p.y, -p.z, 1.0 - p.x),
            View::Right => (-p.x, -p.z, 1.0 - p.y),
        }
    }

    /// Position in [`View::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }

    /// `(u, v)` in pixels and the depth (cube units from the eye's face) of a cube
    /// point in a view of `size` pixels.
    #[inline]
    pub fn project(self, p: Vec3, size: usize) -> (PixelCoord, f32) {
        let f = size as f32 * 0.5;
        let (u, v, depth) = self.axes(p);
        (
            PixelCoord {
                u: u * f + f,
                v: v * f + f,
            },
            depth,
        )
    }
}

/// A continuous position in a view, in pixels: `u` along columns, `v` along rows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelCoord {
    pub u: f32,
    pub v: f32,
}

impl PixelCoord {
    /// The `(col, row)` of the pixel containing this position, if inside a `size` x `size` image.
    #[inline]
    pub fn pixel(self, size: usize) -> Option<(usize, usize)> {
        let (u, v) = (self.u.floor(), self.v.floor());
        let s = size as f32;
        if u >= 0.0 && v >= 0.0 && u < s && v < s {
            Some((u as usize, v as usize))
        } else {
            None
        }
    }
}

/// One rendered view: row-major `size` x `size` channels.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewImage {
    pub view: View,
    pub size: usize,
    /// Colour of the winning point; `[0, 0, 0]` where empty.
    pub rgb: Vec<[u8; 3]>,
    /// Depth of the winning point in cube units from the view's face (0..2); `-1` where empty.
    pub depth: Vec<f32>,
    /// Whether a point (or its splat) covers the pixel.
    pub mask: Vec<bool>,
}

impl ViewImage {
    /// Number of covered pixels.
    pub fn coverage(&self) -> usize {
        self.mask.iter().filter(|&&m| m).count()
    }
}

/// Renders the three views; see the module documentation for the conventions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Renderer {
    size: usize,
    splat_radius: f32,
}

impl Default for Renderer {
    /// 224 px views with the reference's splat radius.
    fn default() -> Self {
        Self::new(224)
    }
}

impl Renderer {
    /// The reference's splat radius in cube units (a 5 px kernel at 224 px).
    pub const SPLAT_RADIUS: f32 = 0.012;

    /// Views of `size` x `size` pixels (at least 1) with the reference's splat radius.
    pub fn new(size: usize) -> Self {
        Self {
            size: size.max(1),
            splat_radius: Self::SPLAT_RADIUS,
        }
    }

    /// Sets the splat radius in cube units; 0 draws bare points.
    pub fn with_splat_radius(mut self, radius: f32) -> Self {
        self.splat_radius = if radius.is_finite() {
            radius.max(0.0)
        } else {
            0.0
        };
        self
    }

    pub fn size(&self) -> usize {
        self.size
    }

    pub fn splat_radius(&self) -> f32 {
        self.splat_radius
    }

    /// Where a cube point lands in each view, in [`View::ALL`] order.
    pub fn project(&self, p: CubePoint) -> [PixelCoord; 3] {
        View::ALL.map(|view| view.project(p.0, self.size).0)
    }

    /// Renders the three views of a cube-coordinate cloud, one thread per view.
    pub fn render(&self, cloud: &PointCloud<Cube>) -> [ViewImage; 3] {
        let mut images = View::ALL.map(|view| ViewImage::empty(view, 0));
        self.render_into(cloud, &mut images);
        images
    }

    /// [`Renderer::render`] into existing images, reusing their memory: the form for
    /// hot loops (fresh page-sized buffers cost page faults on every call).
    pub fn render_into(&self, cloud: &PointCloud<Cube>, images: &mut [ViewImage; 3]) {
        let [top, front, right] = images;
        rayon::join(
            || self.render_view_into(cloud, View::Top, top),
            || {
                rayon::join(
                    || self.render_view_into(cloud, View::Front, front),
                    || self.render_view_into(cloud, View::Right, right),
                )
            },
        );
    }

    /// Renders a single view.
    pub fn render_view(&self, cloud: &PointCloud<Cube>, view: View) -> ViewImage {
        let mut image = ViewImage::empty(view, 0);
        self.render_view_into(cloud, view, &mut image);
        image
    }

    /// Renders a single view into an existing image (resized as needed).
    pub fn render_view_into(&self, cloud: &PointCloud<Cube>, view: View, image: &mut ViewImage) {
        let n = self.size;
        let radius_px = self.splat_radius * n as f32 * 0.5;
        // Buffers are padded by the splat's reach so that the splat needs no border checks.
        let pad = if radius_px > 0.0 {
            (radius_px + 0.5).floor() as usize
        } else {
            0
        };
        SCRATCH.with_borrow_mut(|scratch| {
            let grid = Grid { n, pad };
            // One monomorphised z-buffer loop per view keeps the projection branch-free.
            let points = cloud.points();
            match view {
                View::Top => zbuffer(points, grid, scratch, |p| View::Top.axes(p)),
                View::Front => zbuffer(points, grid, scratch, |p| View::Front.axes(p)),
                View::Right => zbuffer(points, grid, scratch, |p| View::Right.axes(p)),
            }
            let keys = if radius_px > 0.0 {
                splat(grid, scratch, radius_px);
                &scratch.splatted
            } else {
                &scratch.zbuf
            };
            image.fill(view, grid, keys, cloud.colors());
        });
    }
}

impl ViewImage {
    fn empty(view: View, size: usize) -> Self {
        Self {
            view,
            size,
            rgb: vec![[0; 3]; size * size],
            depth: vec![-1.0; size * size],
            mask: vec![false; size * size],
        }
    }

    /// Overwrites the image from the packed key of each pixel (padded layout).
    fn fill(&mut self, view: View, grid: Grid, keys: &[u64], colors: &[[u8; 3]]) {
        let n = grid.n;
        self.view = view;
        self.size = n;
        self.rgb.resize(n * n, [0; 3]);
        self.depth.resize(n * n, -1.0);
        self.mask.resize(n * n, false);
        for row in 0..n {
            let start = grid.padded(0, row);
            let line = &keys[start..start + n];
            let out = row * n..(row + 1) * n;
            let rgb = &mut self.rgb[out.clone()];
            let depth = &mut self.depth[out.clone()];
            let mask = &mut self.mask[out];
            for (col, &key) in line.iter().enumerate() {
                let hit = key != u64::MAX;
                let (d, i) = unpack(key);
                mask[col] = hit;
                depth[col] = if hit { d } else { -1.0 };
                rgb[col] = if hit { colors[i] } else { [0; 3] };
            }
        }
    }
}

/// Per-thread working memory of the renderer, kept between calls.
#[derive(Default)]
struct Scratch {
    /// Packed key (see [`pack`]) of each pixel's nearest point, padded layout.
    zbuf: Vec<u64>,
    /// Sub-pixel position of each pixel's nearest point, padded layout.
    frac: Vec<(f32, f32)>,
    /// Keys after splatting, padded layout.
    splatted: Vec<u64>,
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::default();
}

/// An `n` x `n` view stored with `pad` empty pixels around it.
#[derive(Clone, Copy)]
struct Grid {
    n: usize,
    pad: usize,
}

impl Grid {
    fn width(self) -> usize {
        self.n + 2 * self.pad
    }

    #[inline]
    fn padded(self, col: usize, row: usize) -> usize {
        (row + self.pad) * self.width() + col + self.pad
    }
}

/// Fills `scratch.zbuf` and `scratch.frac`: the nearest point of each pixel and its
/// sub-pixel position. `axes` maps a cube point to `(u, v, depth)` in cube units, as
/// in [`View::project`].
fn zbuffer(
    points: &[Vec3],
    grid: Grid,
    scratch: &mut Scratch,
    axes: impl Fn(Vec3) -> (f32, f32, f32),
) {
    let n = grid.n;
    let w = grid.width();
    scratch.zbuf.clear();
    scratch.zbuf.resize(w * w, u64::MAX);
    scratch.frac.resize(w * w, (0.0, 0.0));
    let (zbuf, frac) = (&mut scratch.zbuf, &mut scratch.frac);
    let f = n as f32 * 0.5;
    for (i, &p) in points.iter().enumerate() {
        if !in_cube(p) {
            continue;
        }
        let (a, b, depth) = axes(p);
        let (u, v) = (a * f + f, b * f + f);
        // In the cube, u and v lie in [0, n]: truncation is floor. (Casting through
        // i32 is a single instruction; a float-to-usize cast is not.)
        let (col, row) = (u as i32 as usize, v as i32 as usize);
        if col < n && row < n {
            let key = pack(depth, i);
            let px = grid.padded(col, row);
            if key < zbuf[px] {
                zbuf[px] = key;
                frac[px] = (u - col as f32, v - row as f32);
            }
        }
    }
}

#[inline]
fn in_cube(p: Vec3) -> bool {
    // False for NaN, so non-finite points are never drawn.
    p.abs().cmple(Vec3::ONE).all()
}

/// A key packs (depth bits, point index): depth >= 0 so its f32 bits order like the
/// value, and the smallest key is the nearest point, lowest index on ties.
#[inline]
fn pack(depth: f32, index: usize) -> u64 {
    ((depth.max(0.0).to_bits() as u64) << 32) | index as u64
}

#[inline]
fn unpack(key: u64) -> (f32, usize) {
    (
        f32::from_bits((key >> 32) as u32),
        (key & 0xffff_ffff) as usize,
    )
}

/// Screen-space splatting into `scratch.splatted`: every z-buffer winner covers the
/// pixels whose centres lie within `radius` pixels of its exact projection (its own
/// pixel keeps it anyway); each pixel keeps the smallest key among the discs covering it.
///
/// A neighbour at offset `(dc, dr)` has its centre at `(dc + 0.5 - fu, dr + 0.5 - fv)`
/// from a point at sub-pixel `(fu, fv)`, so only `|dc|, |dr| <= floor(radius + 0.5)` (the
/// padding) can be covered: 1 at the reference's 1.34 px, a 3x3 window. The window is
/// tested without branches; the padding means borders need no checks.
fn splat(grid: Grid, scratch: &mut Scratch, radius: f32) {
    let r2 = radius * radius;
    let (n, reach, w) = (grid.n, grid.pad, grid.width());
    let Scratch {
        zbuf,
        frac,
        splatted,
    } = scratch;
    splatted.clear();
    splatted.extend_from_slice(zbuf);
    let offsets: Vec<f32> = (0..=2 * reach)
        .map(|d| d as f32 - reach as f32 + 0.5)
        .collect();
    for row in 0..n {
        for col in 0..n {
            let px = grid.padded(col, row);
            let key = zbuf[px];
            if key == u64::MAX {
                continue;
            }
            let (fu, fv) = frac[px];
            // Top-left corner of the window.
            let corner = row * w + col;
            for (dr, &oy) in offsets.iter().enumerate() {
                let dy = oy - fv;
                let start = corner + dr * w;
                let line = &mut splatted[start..start + offsets.len()];
                for (slot, &ox) in line.iter_mut().zip(&offsets) {
                    let dx = ox - fu;
                    // Branch-free: the candidate is `key` where covered, the empty key elsewhere.
                    let covered = (dx * dx + dy * dy <= r2) as u64;
                    *slot = (*slot).min(key | covered.wrapping_sub(1));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};

    fn cloud(points: &[(Vec3, [u8; 3])]) -> PointCloud<Cube> {
        let mut c = PointCloud::default();
        for &(p, col) in points {
            c.push(p, col);
        }
        c
    }

    #[test]
    fn axis_conventions() {
        // +x is to the right in top, to the left in right; +z is up in front and right.
        let (pc, d) = View::Top.project(Vec3::new(1.0, 1.0, 1.0), 224);
        assert_eq!((pc.u, pc.v, d), (224.0, 0.0, 0.0));
        let (pc, d) = View::Front.project(Vec3::new(-1.0, -1.0, 1.0), 224);
        assert_eq!((pc.u, pc.v, d), (0.0, 0.0, 2.0));
        let (pc, d) = View::Right.project(Vec3::new(1.0, 0.0, -1.0), 224);
        assert_eq!((pc.u, pc.v, d), (0.0, 224.0, 1.0));
        // The centre of the cube is at the centre of every view.
        for view in View::ALL {
            let (pc, _) = view.project(Vec3::ZERO, 224);
            assert_eq!((pc.u, pc.v), (112.0, 112.0));
        }
    }

    #[test]
    fn empty_outside_and_nan_clouds_render_empty() {
        let r = Renderer::new(32);
        let empty = PointCloud::default();
        let outside = cloud(&[
            (Vec3::new(1.5, 0.0, 0.0), [255; 3]),
            (Vec3::new(0.0, -1.01, 0.0), [255; 3]),
            (Vec3::new(f32::NAN, 0.0, 0.0), [255; 3]),
            (Vec3::new(0.0, f32::INFINITY, 0.0), [255; 3]),
        ]);
        for c in [&empty, &outside] {
            for img in r.render(c) {
                assert_eq!(img.coverage(), 0);
                assert!(img.depth.iter().all(|&d| d == -1.0));
                assert!(img.rgb.iter().all(|&c| c == [0; 3]));
            }
        }
    }

    #[test]
    fn nearest_point_wins_and_duplicates_are_deterministic() {
        let r = Renderer::new(16).with_splat_radius(0.0);
        let c = cloud(&[
            (Vec3::new(0.1, 0.1, -0.5), [10, 0, 0]),
            (Vec3::new(0.1, 0.1, 0.5), [20, 0, 0]),
            (Vec3::new(0.1, 0.1, 0.5), [30, 0, 0]),
        ]);
        let [top, front, right] = r.render(&c);
        // Top looks down: the highest point (z = 0.5), first of the duplicates.
        let (col, row) = r.project(CubePoint(Vec3::new(0.1, 0.1, 0.5)))[0]
            .pixel(16)
            .unwrap();
        assert_eq!(top.rgb[row * 16 + col], [20, 0, 0]);
        assert!((top.depth[row * 16 + col] - 0.5).abs() < 1e-6);
        assert_eq!(top.coverage(), 1);
        // Front and right see the two heights separately.
        assert_eq!(front.coverage(), 2);
        assert_eq!(right.coverage(), 2);
    }

    #[test]
    fn splat_kernel_matches_reference_size() {
        // At 224 px, radius 0.012 is 1.344 px: a point at a pixel centre covers the
        // 4-neighbourhood (distance 1) but not the diagonals (1.414).
        let r = Renderer::new(224);
        let f = 112.0;
        let (x, y) = ((100.5 - f) / f, (f - 60.5) / f);
        let c = cloud(&[(Vec3::new(x, y, 0.0), [1, 2, 3])]);
        let top = r.render_view(&c, View::Top);
        assert_eq!(top.coverage(), 5);
        // Off-centre, the disc never reaches beyond the 3x3 neighbourhood (1.34 + 0.5 < 2).
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for _ in 0..50 {
            let p = Vec3::new(
                rng.random_range(-0.9..0.9),
                rng.random_range(-0.9..0.9),
                0.0,
            );
            let img = r.render_view(&cloud(&[(p, [9; 3])]), View::Top);
            let (col, row) = View::Top.project(p, 224).0.pixel(224).unwrap();
            for (px, &m) in img.mask.iter().enumerate() {
                if m {
                    let (c2, r2) = (px % 224, px / 224);
                    assert!(c2.abs_diff(col) <= 1 && r2.abs_diff(row) <= 1);
                }
            }
            assert!((3..=9).contains(&img.coverage()), "{}", img.coverage());
        }
    }

    /// Brute force: each pixel scans all points for its z-buffer winner, then every
    /// pixel scans all winners for the nearest disc covering its centre.
    fn brute_force(c: &PointCloud<Cube>, view: View, n: usize, radius_px: f32) -> Vec<u64> {
        let mut zbuf = vec![u64::MAX; n * n];
        for (px, slot) in zbuf.iter_mut().enumerate() {
            for (i, &p) in c.points().iter().enumerate() {
                let (pc, d) = view.project(p, n);
                if in_cube(p) && pc.pixel(n) == Some((px % n, px / n)) {
                    *slot = (*slot).min(pack(d, i));
                }
            }
        }
        let mut out = zbuf.clone();
        for (px, slot) in out.iter_mut().enumerate() {
            let (cu, cv) = ((px % n) as f32 + 0.5, (px / n) as f32 + 0.5);
            for (qx, &key) in zbuf.iter().enumerate() {
                if key == u64::MAX {
                    continue;
                }
                let (pc, _) = view.project(c.points()[unpack(key).1], n);
                let covers =
                    qx == px || (pc.u - cu).powi(2) + (pc.v - cv).powi(2) <= radius_px.powi(2);
                if covers {
                    *slot = (*slot).min(key);
                }
            }
        }
        out
    }

    #[test]
    fn matches_brute_force_renderer() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for radius in [0.0, 0.012, 0.05, 0.2] {
            let n = 24;
            let mut c = PointCloud::default();
            for i in 0..300 {
                let p = Vec3::new(
                    rng.random_range(-1.1..1.1),
                    rng.random_range(-1.1..1.1),
                    rng.random_range(-1.1..1.1),
                );
                c.push(p, [(i % 256) as u8, (i / 256) as u8, 0]);
            }
            // A few exact duplicates.
            for i in 0..5 {
                let p = c.points()[i];
                c.push(p, [0, 0, 200 + i as u8]);
            }
            let r = Renderer::new(n).with_splat_radius(radius);
            for view in View::ALL {
                let expect = brute_force(&c, view, n, radius * n as f32 * 0.5);
                let img = r.render_view(&c, view);
                for (px, &key) in expect.iter().enumerate() {
                    if key == u64::MAX {
                        assert!(!img.mask[px], "{view:?} r={radius} px {px}");
                    } else {
                        let (d, i) = unpack(key);
                        assert!(img.mask[px], "{view:?} r={radius} px {px}");
                        assert_eq!(img.rgb[px], c.colors()[i]);
                        assert_eq!(img.depth[px], d);
                    }
                }
            }
        }
    }

    proptest! {
        #[test]
        fn projection_lands_on_the_drawn_pixel(p in prop::array::uniform3(-0.999f32..0.999)) {
            let p = Vec3::from_array(p);
            let r = Renderer::new(64).with_splat_radius(0.0);
            let images = r.render(&cloud(&[(p, [7, 8, 9])]));
            let coords = r.project(CubePoint(p));
            for (img, pc) in images.iter().zip(coords) {
                let (col, row) = pc.pixel(64).unwrap();
                prop_assert_eq!(img.coverage(), 1);
                prop_assert!(img.mask[row * 64 + col]);
                prop_assert_eq!(img.rgb[row * 64 + col], [7, 8, 9]);
            }
        }
    }
}
