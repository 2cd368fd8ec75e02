//! A branch-free `exp` and the loops that use it, compiled for the best instruction set
//! the CPU has (AVX-512, AVX2 or the x86-64 baseline), chosen at run time.
//!
//! Why: `f32::exp` calls libm one value at a time (a visible share of a training step's
//! profile, for the softmaxes of attention and the tanh of GELU). The polynomial below
//! inlines, so LLVM vectorises the loops around it: 8 or 16 lanes per instruction
//! instead of one call per value.

use bridgevla_geom::cpu::KernelPath;

const LOG2_E: f32 = std::f32::consts::LOG2_E;
// ln 2 split in two so that `n * LN2_HI` is exact for the n that occur (Cody-Waite).
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
/// Adding and subtracting 1.5 * 2^23 rounds an f32 of magnitude below 2^22 to an integer.
const ROUND: f32 = 12_582_912.0;
/// Below this, `exp` is under half the smallest subnormal: 0.
const UNDERFLOW: f32 = -103.972_08;
/// Above this, `exp` overflows: infinity (the scaling below gets there by itself).
const OVERFLOW: f32 = 89.0;

/// `exp(x)` within 2 ulp of the correctly rounded value over f32's range (tested
/// against f64), 0 below -103.97, infinity above 88.72, NaN for NaN.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let c = x.clamp(UNDERFLOW, OVERFLOW);
    let t = c * LOG2_E + ROUND;
    let n = t - ROUND;
    let r = (c - n * LN2_HI) - n * LN2_LO;
    // exp(r) on [-ln2 / 2, ln2 / 2]: Cephes' minimax polynomial for expf.
    let mut p = 1.987_569_1e-4;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 0.166_666_65;
    p = p * r + 0.5;
    let e = p * r * r + r + 1.0;
    // 2^n as two normal factors, so that n in [-150, 129] needs no subnormal or
    // infinite power of two (t's low mantissa bits hold n + 2^22).
    let n = t.to_bits() as i32 - ROUND.to_bits() as i32;
    let half = n >> 1;
    let s1 = f32::from_bits(((half + 127) << 23) as u32);
    let s2 = f32::from_bits(((n - half + 127) << 23) as u32);
    let y = e * s1 * s2;
    if x < UNDERFLOW { 0.0 } else { y }
}

/// Runs `f` compiled for the instruction set of [`KernelPath::current`]. `f` must be a
/// closure whose work inlines into it (slice loops over [`exp`] and arithmetic), so that
/// the chosen variant's instructions reach the loop.
#[inline(always)]
pub fn dispatch<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    match KernelPath::current() {
        // SAFETY: the CPU has the features each function is compiled for (`current`
        // checked them).
        KernelPath::Avx512 => return unsafe { with_avx512(f) },
        KernelPath::Avx2 => return unsafe { with_avx2(f) },
        KernelPath::Scalar => {}
    }
    f()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn with_avx512<R>(f: impl FnOnce() -> R) -> R {
    f()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn with_avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}

/// Lanes of the reductions below: independent partial results that vectorise.
const LANES: usize = 16;

/// The maximum of `v` (NaNs ignored, as `f32::max` does; -inf when empty).
#[inline(always)]
fn max(v: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let chunks = v.chunks_exact(LANES);
    let tail = chunks.remainder();
    for c in chunks {
        for (a, &x) in acc.iter_mut().zip(c) {
            *a = if x > *a { x } else { *a };
        }
    }
    tail.iter()
        .chain(&acc)
        .copied()
        .fold(f32::NEG_INFINITY, f32::max)
}

/// The sum of `v`, in [`LANES`] partial sums.
#[inline(always)]
fn sum(v: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let chunks = v.chunks_exact(LANES);
    let tail = chunks.remainder();
    for c in chunks {
        for (a, &x) in acc.iter_mut().zip(c) {
            *a += x;
        }
    }
    acc.iter().sum::<f32>() + tail.iter().sum::<f32>()
}

/// `sum(exp(v - m))`, in [`LANES`] partial sums.
#[inline(always)]
fn sum_exp(v: &[f32], m: f32) -> f32 {
    let mut acc = [0f32; LANES];
    let chunks = v.chunks_exact(LANES);
    let tail = chunks.remainder();
    for c in chunks {
        for (a, &x) in acc.iter_mut().zip(c) {
            *a += exp(x - m);
        }
    }
    acc.iter().sum::<f32>() + tail.iter().map(|&x| exp(x - m)).sum::<f32>()
}

/// `sum(a * b)`, in [`LANES`] partial sums.
#[inline(always)]
fn dot_lanes(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (ca, cb) in ca.zip(cb) {
        for ((s, &x), &y) in acc.iter_mut().zip(ca).zip(cb) {
            *s += x * y;
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// `sum(a * b)`.
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    dispatch(|| dot_lanes(a, b))
}

/// For one row of logits `x` and target weights `t`: (`log(sum(exp(x)))`, `sum(t)`), what
/// both passes of the cross-entropy `-sum(t * log_softmax(x))` need (the forward pass
/// adds [`dot`]`(t, x)`).
pub fn cross_entropy_parts(x: &[f32], t: &[f32]) -> (f32, f32) {
    dispatch(|| {
        let m = max(x);
        let lse = if m == f32::NEG_INFINITY {
            m
        } else {
            m + sum_exp(x, m).ln()
        };
        (lse, sum(t))
    })
}

/// `row <- softmax(row)`.
#[inline(always)]
fn softmax(row: &mut [f32]) {
    let m = max(row);
    row.iter_mut().for_each(|x| *x = exp(*x - m));
    let inv = 1.0 / sum(row);
    row.iter_mut().for_each(|x| *x *= inv);
}

/// Softmax of each row of `width` of `rows`, in place.
pub fn softmax_rows(rows: &mut [f32], width: usize) {
    if width == 0 {
        return;
    }
    dispatch(|| rows.chunks_mut(width).for_each(softmax));
}

/// `out[i] = f(a[i], b[i])` over equal-length slices, vectorised where `f` allows.
pub fn map2(out: &mut [f32], a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32) {
    dispatch(|| {
        for ((o, &a), &b) in out.iter_mut().zip(a).zip(b) {
            *o = f(a, b);
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Units in the last place between `a` and the f64 value `b` rounded to f32.
    fn ulps(a: f32, b: f64) -> u32 {
        let b = b as f32;
        if a == b {
            return 0;
        }
        (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs() as u32
    }

    #[test]
    fn exp_is_within_two_ulp_of_f64_over_the_whole_range() {
        let mut worst = (0, 0f32);
        let n = 2_000_000;
        for i in 0..=n {
            let x = -103.0 + 191.5 * i as f32 / n as f32;
            let e = ulps(exp(x), (x as f64).exp());
            if e > worst.0 {
                worst = (e, x);
            }
        }
        assert!(worst.0 <= 2, "{} ulp at x = {}", worst.0, worst.1);
    }

    #[test]
    fn exp_edges_match_the_ieee_results() {
        assert_eq!(exp(0.0), 1.0);
        assert_eq!(exp(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp(-104.0), 0.0);
        assert_eq!(exp(88.8), f32::INFINITY);
        assert_eq!(exp(f32::INFINITY), f32::INFINITY);
        assert!(exp(f32::NAN).is_nan());
        assert!(exp(88.7).is_finite());
        assert!((exp(88.7) as f64 / (88.7f32 as f64).exp() - 1.0).abs() < 1e-6);
        // Subnormal results: exp(-100) = 3.7e-44, a few units of the smallest subnormal.
        assert!((exp(-100.0) as f64 - (-100f64).exp()).abs() < 1.5e-45);
    }

    #[test]
    fn softmax_matches_the_plain_formula_on_odd_widths() {
        for width in [1usize, 3, 15, 16, 17, 100, 601] {
            let rows: Vec<f32> = (0..3 * width)
                .map(|i| ((i * 7919) % 1000) as f32 / 50.0 - 10.0)
                .collect();
            let mut ours = rows.clone();
            softmax_rows(&mut ours, width);
            for (r, o) in rows.chunks(width).zip(ours.chunks(width)) {
                let m = r
                    .iter()
                    .copied()
                    .fold(f64::NEG_INFINITY, |a, b| a.max(b as f64));
                let e: Vec<f64> = r.iter().map(|&x| (x as f64 - m).exp()).collect();
                let s: f64 = e.iter().sum();
                for (e, &o) in e.iter().zip(o) {
                    assert!(
                        (o as f64 - e / s).abs() <= 1e-6 * (e / s) + 1e-12,
                        "width {width}"
                    );
                }
            }
        }
    }

    #[test]
    fn softmax_gives_masked_entries_zero_weight() {
        let mut row = [0.0, f32::NEG_INFINITY, 1.0, f32::NEG_INFINITY];
        softmax_rows(&mut row, 4);
        assert_eq!(row[1], 0.0);
        assert_eq!(row[3], 0.0);
        assert!((row[0] + row[2] - 1.0).abs() < 1e-7);
    }
}
