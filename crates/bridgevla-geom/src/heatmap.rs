//! Per-view heatmaps: Gaussian ground truth for a 3D target, multi-object 2D targets
//! for pre-training, and decoding three predicted maps back to a 3D point.
//!
//! Decoding scores every point of the `size^3` grid of cube coordinates
//! `linspace(-1 + 1/size, 1 - 1/size, size)` by the mean of the three views'
//! probabilities at its projection and returns the best one. The grid points project
//! exactly onto pixel centres, and because the views are axis-aligned the score is
//! `top(x, y) + front(y, z) + right(x, z)`: [`decode`] finds the same argmax as the
//! dense evaluation ([`decode_brute_force`]) by bounding each `(x, y)` column with
//! the per-row maxima of the other two views and scanning only the columns whose
//! bound can still beat the best point found.

use crate::render::{PixelCoord, Renderer, View};
use crate::workspace::CubePoint;
use crate::{GeomError, Result};
use glam::Vec3;

/// The reference's Gaussian width for action targets, in pixels.
pub const SIGMA: f32 = 1.5;
/// The reference's Gaussian width for 2D grounding pre-training, in pixels.
pub const PRETRAIN_SIGMA: f32 = 2.0;
/// Values beyond this many sigmas are set to zero.
const TRUNCATE_SIGMAS: f32 = 3.0;

/// A square, row-major map over the pixels of one view.
#[derive(Debug, Clone, PartialEq)]
pub struct Heatmap {
    size: usize,
    values: Vec<f32>,
}

impl Heatmap {
    /// A map from `size * size` row-major values.
    pub fn new(size: usize, values: Vec<f32>) -> Result<Self> {
        if values.len() != size * size || size == 0 {
            return Err(GeomError::WrongLength {
                what: "heatmap values (size * size, size > 0)",
                expected: size * size,
                actual: values.len(),
            });
        }
        Ok(Self { size, values })
    }

    pub fn zeros(size: usize) -> Self {
        Self {
            size,
            values: vec![0.0; size * size],
        }
    }

    pub fn size(&self) -> usize {
        self.size
    }

    pub fn values(&self) -> &[f32] {
        &self.values
    }

    pub fn into_values(self) -> Vec<f32> {
        self.values
    }

    pub fn get(&self, col: usize, row: usize) -> f32 {
        self.values[row * self.size + col]
    }

    /// A Gaussian of `sigma` pixels around `center` (pixel centres sit at `+0.5`),
    /// zero beyond 3 sigma, normalised to sum 1. Errors if nothing of it is inside the view.
    pub fn gaussian(size: usize, center: PixelCoord, sigma: f32) -> Result<Self> {
        if !(sigma.is_finite() && sigma > 0.0) {
            return Err(GeomError::NotPositive {
                what: "heatmap sigma",
                value: sigma as f64,
            });
        }
        if !(center.u.is_finite() && center.v.is_finite()) {
            return Err(GeomError::NonFinite {
                what: "heatmap target",
                value: if center.u.is_finite() {
                    center.v
                } else {
                    center.u
                },
            });
        }
        let mut values = vec![0.0f32; size * size];
        let reach = TRUNCATE_SIGMAS * sigma;
        let reach2 = reach * reach;
        let inv = -0.5 / (sigma * sigma);
        // Pixels whose centre (index + 0.5) is within reach of `c`, clipped to the view.
        let range = |c: f32| {
            let lo = ((c - 0.5 - reach).ceil() as i64).max(0);
            let hi = ((c - 0.5 + reach).floor() as i64).min(size as i64 - 1);
            lo as usize..(hi + 1).max(lo) as usize
        };
        let mut total = 0.0f64;
        for row in range(center.v) {
            for col in range(center.u) {
                let du = col as f32 + 0.5 - center.u;
                let dv = row as f32 + 0.5 - center.v;
                let d2 = du * du + dv * dv;
                if d2 <= reach2 {
                    let value = (d2 * inv).exp();
                    values[row * size + col] = value;
                    total += value as f64;
                }
            }
        }
        if total == 0.0 {
            return Err(GeomError::TargetOutsideView {
                u: center.u,
                v: center.v,
                size,
            });
        }
        let scale = (1.0 / total) as f32;
        values.iter_mut().for_each(|v| *v *= scale);
        Ok(Self { size, values })
    }

    /// Several targets in one map (pre-training: all instances of a category): the
    /// average of their normalised Gaussians, normalised again. Targets entirely
    /// outside the view are skipped; errors if none is inside.
    pub fn multi_target(size: usize, centers: &[PixelCoord], sigma: f32) -> Result<Self> {
        let mut sum = vec![0.0f32; size * size];
        let mut inside = 0usize;
        let mut last_err = None;
        for &c in centers {
            match Self::gaussian(size, c, sigma) {
                Ok(h) => {
                    inside += 1;
                    sum.iter_mut().zip(&h.values).for_each(|(s, v)| *s += v);
                }
                Err(e @ GeomError::TargetOutsideView { .. }) => last_err = Some(e),
                Err(e) => return Err(e),
            }
        }
        if inside == 0 {
            return Err(last_err.unwrap_or(GeomError::WrongLength {
                what: "heatmap targets",
                expected: 1,
                actual: 0,
            }));
        }
        let mean: Vec<f32> = sum.iter().map(|s| s / inside as f32).collect();
        let total: f64 = mean.iter().map(|&v| v as f64).sum();
        let scale = (1.0 / total) as f32;
        Ok(Self {
            size,
            values: mean.into_iter().map(|v| v * scale).collect(),
        })
    }

    fn max_value(&self) -> f32 {
        self.values
            .iter()
            .copied()
            .fold(f32::NEG_INFINITY, f32::max)
    }

    /// Softmax over all pixels of a map of logits.
    pub fn softmax(&self) -> Self {
        let max = self.max_value();
        let exp: Vec<f32> = self.values.iter().map(|&v| (v - max).exp()).collect();
        let total: f32 = exp.iter().sum();
        Self {
            size: self.size,
            values: exp.into_iter().map(|v| v / total).collect(),
        }
    }

    /// Log-softmax over all pixels of a map of logits: the `ln` of [`Heatmap::softmax`],
    /// computed so that no pixel underflows to `-inf`.
    pub fn log_softmax(&self) -> Self {
        let max = self.max_value();
        let total: f32 = self.values.iter().map(|&v| (v - max).exp()).sum();
        let offset = max + total.ln();
        Self {
            size: self.size,
            values: self.values.iter().map(|&v| v - offset).collect(),
        }
    }

    /// `(col, row)` of the largest value (first on ties).
    pub fn argmax(&self) -> (usize, usize) {
        let mut best = 0;
        for (i, &v) in self.values.iter().enumerate() {
            if v > self.values[best] {
                best = i;
            }
        }
        (best % self.size, best / self.size)
    }
}

/// Ground-truth heatmaps of a cube-space target in each view ([`View::ALL`] order).
pub fn target_heatmaps(renderer: &Renderer, target: CubePoint, sigma: f32) -> Result<[Heatmap; 3]> {
    let [a, b, c] = renderer.project(target);
    let size = renderer.size();
    Ok([
        Heatmap::gaussian(size, a, sigma)?,
        Heatmap::gaussian(size, b, sigma)?,
        Heatmap::gaussian(size, c, sigma)?,
    ])
}

/// Cube coordinate of grid index `i` on a `size` grid: `-1 + (2i + 1) / size`.
pub fn grid_coordinate(i: usize, size: usize) -> f32 {
    -1.0 + (2 * i + 1) as f32 / size as f32
}

/// How decoding combines the three views' probabilities at a grid point.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ViewFusion {
    /// The reference's: their mean. One confident view can carry a point that the other
    /// two find unlikely, so where the views disagree it lands between objects.
    Mean,
    /// Their product (the sum of their logs): the point all three views find likely, the
    /// most likely point if the views are independent. Ours, measured against the mean on
    /// the same checkpoints (docs/results.md, "Decoding").
    #[default]
    Product,
}

impl ViewFusion {
    pub const ALL: [ViewFusion; 2] = [ViewFusion::Mean, ViewFusion::Product];

    pub fn name(self) -> &'static str {
        match self {
            ViewFusion::Mean => "mean",
            ViewFusion::Product => "product",
        }
    }

    /// The fusion called `name`; the error lists the names.
    pub fn from_name(name: &str) -> Result<Self> {
        crate::choice_by_name(&Self::ALL, Self::name, name).map_err(|choices| {
            GeomError::UnknownName {
                what: "view fusion",
                name: name.to_string(),
                choices,
            }
        })
    }

    /// The grid point of highest fused probability for three maps of logits (a softmax
    /// over each map's pixels gives its probabilities).
    pub fn decode_logits(self, logits: &[Heatmap; 3]) -> Result<Decoded> {
        match self {
            ViewFusion::Mean => decode(&logits.each_ref().map(Heatmap::softmax)),
            ViewFusion::Product => decode(&logits.each_ref().map(Heatmap::log_softmax)),
        }
    }
}

impl std::str::FromStr for ViewFusion {
    type Err = GeomError;

    fn from_str(name: &str) -> Result<Self> {
        Self::from_name(name)
    }
}

impl std::fmt::Display for ViewFusion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The decoded 3D point of three heatmaps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decoded {
    pub point: CubePoint,
    /// Grid indices `[x, y, z]`.
    pub cell: [usize; 3],
    /// Mean of the three views' values at the point (log-probabilities under
    /// [`ViewFusion::Product`]).
    pub score: f32,
}

fn check_maps(maps: &[Heatmap; 3]) -> Result<usize> {
    let size = maps[0].size;
    for (map, view) in maps.iter().zip(View::ALL) {
        if map.size != size {
            return Err(GeomError::WrongLength {
                what: "heatmap size (all three views must match)",
                expected: size * size,
                actual: map.values.len(),
            });
        }
        if let Some(index) = map.values.iter().position(|v| !v.is_finite()) {
            return Err(GeomError::NonFiniteHeatmap {
                view: view.name(),
                index,
                value: map.values[index],
            });
        }
    }
    Ok(size)
}

fn decoded(cell: [usize; 3], sum: f32, size: usize) -> Decoded {
    Decoded {
        point: CubePoint(Vec3::from_array(cell.map(|i| grid_coordinate(i, size)))),
        cell,
        score: sum / 3.0,
    }
}

/// The grid point of highest mean probability, exactly as [`decode_brute_force`]
/// (same point, same tie-breaking: lowest `(x, y, z)` index), usually thousands of
/// times faster. Errors on NaN/inf values or mismatched sizes.
pub fn decode(maps: &[Heatmap; 3]) -> Result<Decoded> {
    let n = check_maps(maps)?;
    let [top, front, right] = maps;
    // Re-index each view by grid indices (see the projection table in `render`):
    // top(i, j) = T[n-1-j][i], front(j, k) = F[n-1-k][j], right(i, k) = R[n-1-k][n-1-i].
    let mut t = vec![0.0f32; n * n]; // [i][j]
    let mut f = vec![0.0f32; n * n]; // [j][k]
    let mut r = vec![0.0f32; n * n]; // [i][k]
    for a in 0..n {
        for b in 0..n {
            t[a * n + b] = top.values[(n - 1 - b) * n + a];
            f[a * n + b] = front.values[(n - 1 - b) * n + a];
            r[a * n + b] = right.values[(n - 1 - b) * n + (n - 1 - a)];
        }
    }
    let row_max = |m: &[f32], a: usize| {
        m[a * n..(a + 1) * n]
            .iter()
            .copied()
            .fold(f32::NEG_INFINITY, f32::max)
    };
    let f_max: Vec<f32> = (0..n).map(|j| row_max(&f, j)).collect();
    let r_max: Vec<f32> = (0..n).map(|i| row_max(&r, i)).collect();
    // Float addition is monotone, so this bound is >= every exact score of column (i, j).
    let bound = |i: usize, j: usize| (t[i * n + j] + f_max[j]) + r_max[i];

    let mut best = (f32::NEG_INFINITY, usize::MAX);
    let scan = |i: usize, j: usize, best: &mut (f32, usize)| {
        let tv = t[i * n + j];
        let fr = &f[j * n..(j + 1) * n];
        let rr = &r[i * n..(i + 1) * n];
        for k in 0..n {
            let s = (tv + fr[k]) + rr[k];
            let idx = (i * n + j) * n + k;
            if s > best.0 || (s == best.0 && idx < best.1) {
                *best = (s, idx);
            }
        }
    };
    // Seed with the most promising column, then visit only columns that can still win.
    let (mut si, mut sj, mut sb) = (0, 0, f32::NEG_INFINITY);
    for i in 0..n {
        for j in 0..n {
            let b = bound(i, j);
            if b > sb {
                (si, sj, sb) = (i, j, b);
            }
        }
    }
    scan(si, sj, &mut best);
    for i in 0..n {
        for j in 0..n {
            if bound(i, j) >= best.0 && (i, j) != (si, sj) {
                scan(i, j, &mut best);
            }
        }
    }
    let idx = best.1;
    Ok(decoded([idx / (n * n), (idx / n) % n, idx % n], best.0, n))
}

/// The reference's dense evaluation: every one of the `size^3` grid points is
/// projected into the three views and scored. For tests and benchmarks.
pub fn decode_brute_force(maps: &[Heatmap; 3]) -> Result<Decoded> {
    let n = check_maps(maps)?;
    // Pixel of each grid coordinate in each view, from the projection itself.
    let pixel_of = |view: View, p: Vec3| -> usize {
        let (pc, _) = view.project(p, n);
        let (col, row) = pc.pixel(n).unwrap_or((0, 0));
        row * n + col
    };
    let mut best = (f32::NEG_INFINITY, usize::MAX);
    for i in 0..n {
        let x = grid_coordinate(i, n);
        for j in 0..n {
            let y = grid_coordinate(j, n);
            let tv = maps[0].values[pixel_of(View::Top, Vec3::new(x, y, 0.0))];
            for k in 0..n {
                let z = grid_coordinate(k, n);
                let p = Vec3::new(x, y, z);
                let s = (tv + maps[1].values[pixel_of(View::Front, p)])
                    + maps[2].values[pixel_of(View::Right, p)];
                if s > best.0 {
                    best = (s, (i * n + j) * n + k);
                }
            }
        }
    }
    let idx = best.1;
    Ok(decoded([idx / (n * n), (idx / n) % n, idx % n], best.0, n))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_maps(n: usize, rng: &mut ChaCha8Rng, peaked: bool) -> [Heatmap; 3] {
        std::array::from_fn(|_| {
            let mut values: Vec<f32> = (0..n * n).map(|_| rng.random::<f32>()).collect();
            if peaked {
                let c = PixelCoord {
                    u: rng.random_range(0.0..n as f32),
                    v: rng.random_range(0.0..n as f32),
                };
                let g = Heatmap::gaussian(n, c, 2.0).unwrap();
                values
                    .iter_mut()
                    .zip(g.values())
                    .for_each(|(v, g)| *v = *v * 1e-3 + g);
            }
            Heatmap::new(n, values).unwrap()
        })
    }

    #[test]
    fn gaussian_is_normalised_truncated_and_centred() {
        let c = PixelCoord { u: 10.5, v: 20.5 };
        let h = Heatmap::gaussian(32, c, SIGMA).unwrap();
        let total: f32 = h.values().iter().sum();
        assert!((total - 1.0).abs() < 1e-5);
        assert_eq!(h.argmax(), (10, 20));
        // 3 sigma = 4.5 px: (14, 20) is 4 px away (kept), (15, 20) is 5 px (zero).
        assert!(h.get(14, 20) > 0.0);
        assert_eq!(h.get(15, 20), 0.0);
        // Symmetric around the centre.
        assert!((h.get(9, 20) - h.get(11, 20)).abs() < 1e-7);
        // Value ratio at distance 1 is exp(-1 / (2 sigma^2)).
        let ratio = h.get(11, 20) / h.get(10, 20);
        assert!((ratio - (-1.0f32 / (2.0 * SIGMA * SIGMA)).exp()).abs() < 1e-5);
    }

    #[test]
    fn gaussian_errors() {
        let far = PixelCoord { u: -50.0, v: 3.0 };
        assert!(matches!(
            Heatmap::gaussian(32, far, 1.5),
            Err(GeomError::TargetOutsideView { .. })
        ));
        let c = PixelCoord { u: 3.0, v: 3.0 };
        assert!(Heatmap::gaussian(32, c, 0.0).is_err());
        let nan = PixelCoord {
            u: f32::NAN,
            v: 3.0,
        };
        assert!(Heatmap::gaussian(32, nan, 1.0).is_err());
        // Partly outside: still normalised.
        let edge = PixelCoord { u: 0.2, v: 31.9 };
        let h = Heatmap::gaussian(32, edge, 1.5).unwrap();
        assert!((h.values().iter().sum::<f32>() - 1.0).abs() < 1e-5);
    }

    #[test]
    fn multi_target_averages_then_normalises() {
        // Both fully inside the view (3 sigma = 6 px from the edges).
        let a = PixelCoord { u: 8.5, v: 8.5 };
        let b = PixelCoord { u: 22.5, v: 22.5 };
        let h = Heatmap::multi_target(32, &[a, b], PRETRAIN_SIGMA).unwrap();
        assert!((h.values().iter().sum::<f32>() - 1.0).abs() < 1e-5);
        assert!((h.get(8, 8) - h.get(22, 22)).abs() < 1e-6);
        let single = Heatmap::gaussian(32, a, PRETRAIN_SIGMA).unwrap();
        assert!((h.get(8, 8) - single.get(8, 8) / 2.0).abs() < 1e-6);
        let outside = PixelCoord { u: 500.0, v: 5.5 };
        let h2 = Heatmap::multi_target(32, &[a, outside], PRETRAIN_SIGMA).unwrap();
        assert_eq!(h2, single);
        assert!(Heatmap::multi_target(32, &[], 2.0).is_err());
    }

    #[test]
    fn target_heatmaps_decode_to_the_target() {
        let r = Renderer::new(64);
        let target = CubePoint(Vec3::new(0.3, -0.45, 0.1));
        let maps = target_heatmaps(&r, target, SIGMA).unwrap();
        let d = decode(&maps).unwrap();
        // Within one grid cell (2 / 64 cube units) on each axis.
        assert!(
            (d.point.0 - target.0).abs().max_element() <= 2.0 / 64.0,
            "{d:?}"
        );
        assert_eq!(d, decode_brute_force(&maps).unwrap());
    }

    #[test]
    fn decode_matches_brute_force_on_random_maps() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for (n, peaked) in [(8, false), (17, false), (40, false), (40, true), (64, true)] {
            for _ in 0..5 {
                let maps = random_maps(n, &mut rng, peaked);
                assert_eq!(decode(&maps).unwrap(), decode_brute_force(&maps).unwrap());
            }
        }
        // The paper's size, once each kind.
        for peaked in [false, true] {
            let maps = random_maps(224, &mut rng, peaked);
            assert_eq!(decode(&maps).unwrap(), decode_brute_force(&maps).unwrap());
        }
    }

    #[test]
    fn decode_ties_pick_the_lowest_index() {
        let maps = std::array::from_fn(|_| Heatmap::zeros(12));
        let d = decode(&maps).unwrap();
        assert_eq!(d.cell, [0, 0, 0]);
        assert_eq!(d, decode_brute_force(&maps).unwrap());
        // Coarsely quantised values: many exact ties.
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for _ in 0..10 {
            let maps = std::array::from_fn(|_| {
                Heatmap::new(
                    10,
                    (0..100).map(|_| rng.random_range(0..3) as f32).collect(),
                )
                .unwrap()
            });
            assert_eq!(decode(&maps).unwrap(), decode_brute_force(&maps).unwrap());
        }
    }

    #[test]
    fn decode_rejects_bad_maps() {
        let mut maps: [Heatmap; 3] = std::array::from_fn(|_| Heatmap::zeros(8));
        maps[1].values[5] = f32::NAN;
        let e = decode(&maps).unwrap_err().to_string();
        assert!(e.contains("front") && e.contains("pixel 5"), "{e}");
        let maps = [Heatmap::zeros(8), Heatmap::zeros(8), Heatmap::zeros(9)];
        assert!(decode(&maps).is_err());
        assert!(Heatmap::new(4, vec![0.0; 15]).is_err());
    }

    /// Logits of a map peaked (`height` above the rest) at the pixels of `points`.
    fn peaks(n: usize, pixels: &[(PixelCoord, f32)]) -> Heatmap {
        let mut logits = Heatmap::zeros(n);
        for (c, height) in pixels {
            if let Some((col, row)) = c.pixel(n) {
                logits.values[row * n + col] = *height;
            }
        }
        logits
    }

    #[test]
    fn log_softmax_is_the_log_of_softmax_and_never_infinite() {
        let logits = Heatmap::new(2, vec![0.0, 1.0, -3.0, 200.0]).unwrap();
        let (p, lp) = (logits.softmax(), logits.log_softmax());
        for (a, b) in p.values().iter().zip(lp.values()) {
            assert!(b.is_finite());
            if *a > 1e-30 {
                assert!((a.ln() - b).abs() < 1e-4, "{a} {b}");
            }
        }
        // exp(-203) underflows f32, its log does not.
        assert!((lp.get(0, 1) + 203.0).abs() < 1e-3);
    }

    #[test]
    fn product_fusion_picks_the_point_the_views_agree_on() {
        // Top is sure of A; front and right both point at B, and see nothing at A.
        let n = 32;
        let r = Renderer::new(n);
        let at =
            |cell: [usize; 3]| CubePoint(Vec3::from_array(cell.map(|i| grid_coordinate(i, n))));
        let (a, b) = (at([8, 8, 8]), at([24, 20, 18]));
        let [ta, fa, ra] = r.project(a);
        let [tb, fb, rb] = r.project(b);
        let logits = [
            peaks(n, &[(ta, 12.0), (tb, 9.0)]),
            peaks(n, &[(fb, 6.0), (fa, -5.0)]),
            peaks(n, &[(rb, 6.0), (ra, -5.0)]),
        ];
        let mean = ViewFusion::Mean.decode_logits(&logits).unwrap();
        let product = ViewFusion::Product.decode_logits(&logits).unwrap();
        // The mean follows the one sure view to A's column; the product goes to B.
        assert_eq!(mean.cell[..2], [8, 8], "{mean:?}");
        assert_eq!(product.cell, [24, 20, 18], "{product:?}");
    }

    #[test]
    fn view_fusions_go_by_name() {
        for f in ViewFusion::ALL {
            assert_eq!(ViewFusion::from_name(f.name()).unwrap(), f);
            assert_eq!(f.to_string(), f.name());
        }
        let e = ViewFusion::from_name("median").unwrap_err().to_string();
        assert!(
            e.contains("\"median\"") && e.contains("mean, product"),
            "{e}"
        );
    }

    #[test]
    fn product_fusion_finds_the_largest_product_of_probabilities() {
        // Brute force: every grid point's product of the three softmax values.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for n in [6, 11, 16] {
            let logits: [Heatmap; 3] = std::array::from_fn(|_| {
                Heatmap::new(n, (0..n * n).map(|_| rng.random_range(-4.0..4.0)).collect()).unwrap()
            });
            let p = logits.each_ref().map(Heatmap::softmax);
            let product_at = |q: Vec3| -> f32 {
                View::ALL
                    .iter()
                    .zip(&p)
                    .map(|(view, map)| {
                        let (col, row) = view.project(q, n).0.pixel(n).unwrap();
                        map.get(col, row)
                    })
                    .product()
            };
            let mut best = 0.0f32;
            for i in 0..n {
                for j in 0..n {
                    for k in 0..n {
                        let q = [i, j, k].map(|c| grid_coordinate(c, n));
                        best = best.max(product_at(Vec3::from_array(q)));
                    }
                }
            }
            let found = ViewFusion::Product.decode_logits(&logits).unwrap();
            let got = product_at(found.point.0);
            assert!(
                (got - best).abs() <= 1e-5 * best,
                "n {n}: {got} against {best}"
            );
        }
    }

    proptest! {
        #[test]
        fn decode_equals_brute_force(seed in any::<u64>(), n in 2usize..20, peaked in any::<bool>()) {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let maps = random_maps(n, &mut rng, peaked);
            prop_assert_eq!(decode(&maps).unwrap(), decode_brute_force(&maps).unwrap());
        }
    }
}
