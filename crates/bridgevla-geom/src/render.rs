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
use crate::cpu::KernelPath;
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

/// A method running [`Renderer::render_view_portable`] compiled with extra target
/// features (callers check that the CPU has them).
macro_rules! simd_variant {
    ($(#[$doc:meta])* $name:ident, $features:literal) => {
        $(#[$doc])*
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        fn $name(
            &self,
            cloud: &PointCloud<Cube>,
            view: View,
            image: &mut ViewImage,
            scratch: &mut Scratch,
        ) {
            self.render_view_portable(cloud, view, image, scratch)
        }
    };
}

impl Renderer {
    /// The reference's splat radius in cube units (a 5 px kernel at 224 px).
    pub const SPLAT_RADIUS: f32 = 0.012;

    /// The largest view size (pixel indices stay exact in `f32` and the padded
    /// buffers' indices in `u32`).
    pub const MAX_SIZE: usize = 8192;

    /// Views of `size` x `size` pixels (clamped into `1..=MAX_SIZE`) with the
    /// reference's splat radius.
    pub fn new(size: usize) -> Self {
        Self {
            size: size.clamp(1, Self::MAX_SIZE),
            splat_radius: Self::SPLAT_RADIUS,
        }
    }

    /// Sets the splat radius in cube units, clamped into `[0, 2]` (0 draws bare
    /// points; 2, the cube's width, already covers every view from any point).
    pub fn with_splat_radius(mut self, radius: f32) -> Self {
        self.splat_radius = if radius.is_finite() {
            radius.clamp(0.0, 2.0)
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
        SCRATCH.with_borrow_mut(|scratch| {
            #[cfg(target_arch = "x86_64")]
            match KernelPath::current() {
                // SAFETY: the CPU has the features each function is compiled for
                // (`current` checked them).
                KernelPath::Avx512 => {
                    return unsafe { self.render_view_avx512(cloud, view, image, scratch) };
                }
                KernelPath::Avx2 => {
                    return unsafe { self.render_view_avx2(cloud, view, image, scratch) };
                }
                KernelPath::Scalar => {}
            }
            self.render_view_portable(cloud, view, image, scratch)
        })
    }

    simd_variant!(
        /// The renderer compiled for AVX-512 (64-bit lanes compare and `min` natively:
        /// the splat's key comparisons are 8 per instruction).
        render_view_avx512,
        "avx512f,avx512vl,avx512dq,avx2,fma"
    );
    simd_variant!(
        /// The renderer compiled for AVX2.
        render_view_avx2,
        "avx2,fma"
    );

    /// The renderer itself; inlined (with everything it calls) into each of the
    /// instruction-set variants above.
    #[inline(always)]
    fn render_view_portable(
        &self,
        cloud: &PointCloud<Cube>,
        view: View,
        image: &mut ViewImage,
        scratch: &mut Scratch,
    ) {
        let n = self.size;
        let radius_px = self.splat_radius * n as f32 * 0.5;
        // Buffers are padded by the splat's reach so that the splat needs no border checks.
        let pad = if radius_px > 0.0 {
            (radius_px + 0.5).floor() as usize
        } else {
            0
        };
        let grid = Grid { n, pad };
        // One monomorphised loop per view keeps the projection branch-free.
        let points = cloud.points();
        match view {
            View::Top => scratch.zbuffer(points, grid, |p| View::Top.axes(p)),
            View::Front => scratch.zbuffer(points, grid, |p| View::Front.axes(p)),
            View::Right => scratch.zbuffer(points, grid, |p| View::Right.axes(p)),
        }
        image.resize(view, n);
        scratch.splat(grid, radius_px, image, cloud.colors());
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

    /// Makes this an `n` x `n` image of `view` (contents left to [`ViewImage::fill_row`]).
    fn resize(&mut self, view: View, n: usize) {
        self.view = view;
        self.size = n;
        self.rgb.resize(n * n, [0; 3]);
        self.depth.resize(n * n, -1.0);
        self.mask.resize(n * n, false);
    }

    /// Overwrites row `row` from the packed key of each of its pixels (`None`: all empty).
    #[inline(always)]
    fn fill_row(&mut self, row: usize, keys: Option<&[u64]>, colors: &[[u8; 3]]) {
        let out = row * self.size..(row + 1) * self.size;
        let Some(keys) = keys else {
            self.rgb[out.clone()].fill([0; 3]);
            self.depth[out.clone()].fill(-1.0);
            self.mask[out].fill(false);
            return;
        };
        let pixels = keys
            .iter()
            .zip(&mut self.rgb[out.clone()])
            .zip(&mut self.depth[out.clone()])
            .zip(&mut self.mask[out]);
        for (((&key, rgb), depth), mask) in pixels {
            let hit = key != EMPTY;
            let (d, i) = unpack(key);
            *mask = hit;
            *depth = if hit { d } else { -1.0 };
            *rgb = if hit { colors[i] } else { [0; 3] };
        }
    }
}

/// The key of a pixel no point covers: above every [`pack`]ed key.
const EMPTY: u64 = u64::MAX;

/// Per-thread working memory of the renderer, kept between calls.
#[derive(Default)]
struct Scratch {
    /// Packed key (see [`pack`]) of each pixel's nearest point, padded layout, plus one
    /// last slot that collects the points outside the view.
    zbuf: Vec<u64>,
    /// Offset in pixels of each pixel's nearest point from the pixel's centre, along
    /// columns and rows (0 where empty), padded layout.
    offset_u: Vec<f32>,
    offset_v: Vec<f32>,
    /// One row of keys after splatting.
    splatted: Vec<u64>,
    /// Whether each padded row has any z-buffer winner (scenes leave many rows of the
    /// side views empty: the space above the table).
    row_hit: Vec<bool>,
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

impl Scratch {
    /// Fills `zbuf` with the nearest point of each pixel, `offset_*` with where it lies
    /// in its pixel and `row_hit` with the rows that have any. `axes` maps a cube point to `(u, v, depth)` in cube units, as
    /// in [`View::project`].
    #[inline(always)]
    fn zbuffer(&mut self, points: &[Vec3], grid: Grid, axes: impl Fn(Vec3) -> (f32, f32, f32)) {
        let n = grid.n;
        let len = grid.width() * grid.width();
        self.zbuf.clear();
        self.zbuf.resize(len + 1, EMPTY);
        // Padding offsets are never written: zero from the first resize on.
        self.offset_u.resize(len, 0.0);
        self.offset_v.resize(len, 0.0);
        let f = n as f32 * 0.5;
        let project = |p: Vec3| {
            let (a, b, depth) = axes(p);
            (a * f + f, b * f + f, depth)
        };
        // Branch-free: a point outside the view lands in the last slot, and the nearer key
        // wins by `min`. In chunks: first project a chunk (vectorised), then scatter it
        // (the scattered read-modify-write is the cost that remains).
        const CHUNK: usize = 256;
        let (mut slots, mut keys) = ([0u32; CHUNK], [0u64; CHUNK]);
        let (nf, w) = (n as f32, grid.width());
        let zbuf = &mut self.zbuf[..];
        for (c, chunk) in points.chunks(CHUNK).enumerate() {
            let first = c * CHUNK;
            for (k, ((&p, slot), key)) in chunk.iter().zip(&mut slots).zip(&mut keys).enumerate() {
                let (u, v, depth) = project(p);
                // In the cube, u and v lie in [0, n], so `u < n` is all that is left to test
                // and truncation is floor.
                let inside = in_cube(p) & (u < nf) & (v < nf);
                let (col, row) = (to_index(u, nf), to_index(v, nf));
                *slot = if inside {
                    ((row + grid.pad) * w + col + grid.pad) as u32
                } else {
                    len as u32
                };
                *key = pack(depth, first + k);
            }
            // Neighbouring points of a scanned cloud often share a pixel, and each
            // read-modify-write would wait for the one before: interleave four streams
            // of the chunk so that consecutive updates are independent (`min` does not
            // care about order).
            const STREAMS: usize = 4;
            let lanes = chunk.len() / STREAMS;
            for i in 0..lanes {
                for s in 0..STREAMS {
                    let k = s * lanes + i;
                    let px = slots[k] as usize;
                    zbuf[px] = zbuf[px].min(keys[k]);
                }
            }
            for k in lanes * STREAMS..chunk.len() {
                let px = slots[k] as usize;
                zbuf[px] = zbuf[px].min(keys[k]);
            }
        }
        // The winners' positions, gathered once per pixel rather than stored per point.
        self.row_hit.clear();
        self.row_hit.resize(n + 2 * grid.pad, false);
        if points.is_empty() {
            return;
        }
        for row in 0..n {
            let start = grid.padded(0, row);
            let keys = &zbuf[start..start + n];
            // All keys empty exactly when their AND is (vectorised, no early exit).
            let hit = keys.iter().fold(EMPTY, |all, &key| all & key) != EMPTY;
            self.row_hit[row + grid.pad] = hit;
            if !hit {
                // Offsets of empty pixels are never used (but stay finite).
                continue;
            }
            let us = &mut self.offset_u[start..start + n];
            let vs = &mut self.offset_v[start..start + n];
            for (col, ((&key, ou), ov)) in keys.iter().zip(us).zip(vs).enumerate() {
                let hit = key != EMPTY;
                let i = if hit { unpack(key).1 } else { 0 };
                let (u, v, _) = project(points[i]);
                *ou = if hit { u - col as f32 - 0.5 } else { 0.0 };
                *ov = if hit { v - row as f32 - 0.5 } else { 0.0 };
            }
        }
    }

    /// Screen-space splatting into `image`, each row filled while its keys are still in
    /// cache (a row with no point in reach skips the work): every z-buffer winner covers the pixels
    /// whose centres lie within `radius` pixels of its exact projection (its own pixel
    /// keeps it anyway); each pixel keeps the smallest key among the discs covering it.
    ///
    /// Gathered rather than scattered: each pixel tests the winners of its neighbours,
    /// one whole row per neighbour offset, which vectorises. A neighbour at `(dc, dr)`
    /// holds its point at `(dc + ou, dr + ov)` from this pixel's centre with `ou, ov` in
    /// `[-0.5, 0.5)`, so only `|dc|, |dr| <= floor(radius + 0.5)` (the padding) can
    /// cover it: 1 at the reference's 1.34 px, a 3x3 window.
    #[inline(always)]
    fn splat(&mut self, grid: Grid, radius: f32, image: &mut ViewImage, colors: &[[u8; 3]]) {
        let (n, reach, w) = (grid.n, grid.pad as isize, grid.width() as isize);
        let r2 = radius * radius;
        self.splatted.resize(n, EMPTY);
        let offsets = (-reach..=reach)
            .flat_map(|dr| (-reach..=reach).map(move |dc| (dc, dr)))
            .filter(|&(dc, dr)| {
                // Skip offsets whose nearest possible point is out of reach anyway.
                let near = |d: isize| (d.abs() as f32 - 0.5).max(0.0);
                (dc, dr) != (0, 0) && near(dc).powi(2) + near(dr).powi(2) <= r2
            })
            .collect::<Vec<_>>();
        let out = &mut self.splatted[..n];
        for row in 0..n {
            // Padded rows `row ..= row + 2 pad` are in reach.
            if !self.row_hit[row..=row + 2 * grid.pad].contains(&true) {
                image.fill_row(row, None, colors);
                continue;
            }
            let centre = grid.padded(0, row);
            out.copy_from_slice(&self.zbuf[centre..centre + n]);
            for &(dc, dr) in &offsets {
                let start = (centre as isize + dr * w + dc) as usize;
                let keys = &self.zbuf[start..start + n];
                let us = &self.offset_u[start..start + n];
                let vs = &self.offset_v[start..start + n];
                let (dc, dr) = (dc as f32, dr as f32);
                for (((slot, &key), &ou), &ov) in out.iter_mut().zip(keys).zip(us).zip(vs) {
                    let (x, y) = (dc + ou, dr + ov);
                    let candidate = if x * x + y * y <= r2 { key } else { EMPTY };
                    *slot = (*slot).min(candidate);
                }
            }
            image.fill_row(row, Some(out), colors);
        }
    }
}

/// `floor(x)` for `x` in `[0, limit)`, clamped into that range otherwise (NaN gives 0).
/// Unlike `as`, whose saturating NaN-safe conversion stays scalar, this vectorises.
#[inline(always)]
fn to_index(x: f32, limit: f32) -> usize {
    let clamped = x.max(0.0).min(limit - 1.0);
    // SAFETY: `clamped` is finite (`max` drops NaN) and in `[0, limit - 1]`, with the
    // limit a view size (at most `Renderer::MAX_SIZE`), so it fits an i32.
    (unsafe { clamped.to_int_unchecked::<i32>() }) as usize
}

#[inline(always)]
fn in_cube(p: Vec3) -> bool {
    // False for NaN, so non-finite points are never drawn.
    p.abs().cmple(Vec3::ONE).all()
}

/// A key packs (depth bits, point index): depth >= 0 so its f32 bits order like the
/// value, and the smallest key is the nearest point, lowest index on ties.
#[inline(always)]
fn pack(depth: f32, index: usize) -> u64 {
    ((depth.max(0.0).to_bits() as u64) << 32) | index as u64
}

#[inline(always)]
fn unpack(key: u64) -> (f32, usize) {
    (
        f32::from_bits((key >> 32) as u32),
        (key & 0xffff_ffff) as usize,
    )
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
        // Points all over (and beyond) the cube, and a thin slab (most rows of the front
        // and right views empty, as above a table) with many points per pixel.
        let spreads = [(1.1, 1.1), (0.9, 0.06)];
        for radius in [0.0, 0.012, 0.05, 0.2] {
            for (xy, z) in spreads {
                let n = 24;
                let mut c = PointCloud::default();
                for i in 0..300 {
                    let p = Vec3::new(
                        rng.random_range(-xy..xy),
                        rng.random_range(-xy..xy),
                        rng.random_range(-z..z) + if z < 1.0 { 0.3 } else { 0.0 },
                    );
                    c.push(p, [(i % 256) as u8, (i / 256) as u8, 0]);
                }
                // A few exact duplicates.
                for i in 0..5 {
                    let p = c.points()[i];
                    c.push(p, [0, 0, 200 + i as u8]);
                }
                let r = Renderer::new(n).with_splat_radius(radius);
                let all = r.render(&c);
                for view in View::ALL {
                    let expect = brute_force(&c, view, n, radius * n as f32 * 0.5);
                    for img in [&r.render_view(&c, view), &all[view.index()]] {
                        for (px, &key) in expect.iter().enumerate() {
                            if key == u64::MAX {
                                assert!(!img.mask[px], "{view:?} r={radius} px {px}");
                                assert_eq!(img.depth[px], -1.0);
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
        }
    }

    #[test]
    fn reused_buffers_forget_the_previous_cloud() {
        // The scratch buffers and images are reused between calls: a sparse cloud after
        // a dense one (and an empty one after that) must not show any of the old points.
        let r = Renderer::new(32);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut dense = PointCloud::default();
        for _ in 0..5000 {
            let p = Vec3::from_array([(); 3].map(|_| rng.random_range(-1.0..1.0)));
            dense.push(p, [200; 3]);
        }
        let sparse = cloud(&[(Vec3::new(0.2, -0.3, 0.4), [1, 2, 3])]);
        let mut images = r.render(&dense);
        r.render_into(&sparse, &mut images);
        assert_eq!(images, r.render(&sparse));
        // At 32 px the reference radius is 0.19 px: the point's own pixel only.
        assert!(images.iter().all(|img| img.coverage() == 1));
        r.render_into(&PointCloud::default(), &mut images);
        assert!(images.iter().all(|img| img.coverage() == 0));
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
