//! The heatmap loss's soft cross-entropy, one fused pass per map.

use super::*;

/// Row-wise cross-entropy against soft targets, `-sum(t * log_softmax(x))`, of `x` and
/// `t` `[N, L]` -> `[N]`.
struct SoftCrossEntropy;

impl SoftCrossEntropy {
    fn dims(x: &[usize], t: &[usize]) -> CResult<(usize, usize)> {
        match (x, t) {
            ([n, l], [tn, tl]) if n == tn && l == tl && *l > 0 => Ok((*n, *l)),
            _ => bail!("cross-entropy: logits {x:?} and targets {t:?} must be the same [N, L]"),
        }
    }
}

impl CustomOp2 for SoftCrossEntropy {
    fn name(&self) -> &'static str {
        "bridgevla-soft-cross-entropy"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Forward {
        let (n, l) = Self::dims(l1.dims(), l2.dims())?;
        let x = cpu_slice(s1, l1, self.name())?;
        let t = cpu_slice(s2, l2, self.name())?;
        let mut out = vec![0f32; n];
        for_each_chunk([&mut out], [1], |r, [o]| {
            let (x, t) = (chunk(x, l, r), chunk(t, l, r));
            let (lse, mass) = simd::cross_entropy_parts(x, t);
            o[0] = lse * mass - simd::dot(t, x);
        });
        Ok((CpuStorage::F32(out), Shape::from(n)))
    }

    fn bwd(
        &self,
        logits: &Tensor,
        targets: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>)> {
        let (_, l) = Self::dims(logits.dims(), targets.dims())?;
        let name = self.name();
        let (dx, dt) = with_data3(logits, targets, grad, name, |x, t, g| {
            let mut dx = vec![0f32; x.len()];
            let mut dt = vec![0f32; x.len()];
            // d/dx_i = g (sum(t) softmax(x)_i - t_i); d/dt_i = -g log_softmax(x)_i.
            for_each_chunk([&mut dx, &mut dt], [l, l], |r, [dx, dt]| {
                let (x, t, g) = (chunk(x, l, r), chunk(t, l, r), g[r]);
                let (lse, mass) = simd::cross_entropy_parts(x, t);
                simd::map2(dx, x, t, |x, t| g * (mass * simd::exp(x - lse) - t));
                simd::map2(dt, x, x, |x, _| g * (lse - x));
            });
            Ok((dx, dt))
        })?;
        two_grads(logits, dx, targets, dt)
    }
}

/// Cross-entropy of each row of `logits [N, L]` against soft `targets [N, L]`:
/// `-sum(targets * log_softmax(logits))` -> `[N]` (the heatmap loss, one pass over the
/// maps instead of candle's five ops and their backward passes).
pub fn soft_cross_entropy(logits: &Tensor, targets: &Tensor) -> CResult<Tensor> {
    if fused(logits) && fused(targets) {
        SoftCrossEntropy::dims(logits.dims(), targets.dims())?;
        logits
            .contiguous()?
            .apply_op2(&targets.contiguous()?, SoftCrossEntropy)
    } else {
        reference::soft_cross_entropy(logits, targets)
    }
}

/// The same functions as compositions of candle ops (which have backward passes): the
/// fallback off the CPU or outside f32, and what the tests compare the kernels with.
pub mod reference {
    use super::CResult;
    use candle_core::{D, Tensor};

    pub fn soft_cross_entropy(logits: &Tensor, targets: &Tensor) -> CResult<Tensor> {
        let logp = candle_nn::ops::log_softmax(logits, D::Minus1)?;
        (logp * targets)?.sum(D::Minus1)?.neg()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::testing::rel_err;
    use candle_core::{DType, Device, Var};

    #[test]
    fn soft_cross_entropy_matches_f64_and_the_composition() {
        // Against f64 rather than candle's composition for the gradients: on [5, 4099]
        // the composition's logit gradient was itself 1.1e-5 off the f64 one in a one-off
        // check (ours 8e-8), above this test's 1e-5 bound.
        // Targets are arbitrary reals, not distributions: the gradients hold for any
        // weights, so this also checks the sum(t) term.
        let dev = Device::Cpu;
        for (seed, (n, l)) in [(1usize, 1usize), (3, 17), (2, 1000), (5, 4099)]
            .into_iter()
            .enumerate()
        {
            let mut state = seed as u64 + 7;
            let mut random = |count: usize| -> Vec<f32> {
                (0..count)
                    .map(|_| {
                        state = state
                            .wrapping_mul(6364136223846793005)
                            .wrapping_add(1442695040888963407);
                        ((state >> 40) as f32 / (1u64 << 24) as f32) * 4.0 - 2.0
                    })
                    .collect()
            };
            let (x, t, g) = (random(n * l), random(n * l), random(n));
            let (mut value, mut dx, mut dt) = (vec![0f64; n], vec![0f64; n * l], vec![0f64; n * l]);
            for r in 0..n {
                let (xs, ts) = (&x[r * l..(r + 1) * l], &t[r * l..(r + 1) * l]);
                let m = xs.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b as f64));
                let lse = m + xs.iter().map(|&v| (v as f64 - m).exp()).sum::<f64>().ln();
                let mass: f64 = ts.iter().map(|&v| v as f64).sum();
                value[r] = -xs
                    .iter()
                    .zip(ts)
                    .map(|(&a, &b)| b as f64 * (a as f64 - lse))
                    .sum::<f64>();
                for j in 0..l {
                    let (xj, tj, gr) = (xs[j] as f64, ts[j] as f64, g[r] as f64);
                    dx[r * l + j] = gr * (mass * (xj - lse).exp() - tj);
                    dt[r * l + j] = gr * (lse - xj);
                }
            }
            let rel = |ours: &Tensor, exact: &[f64]| {
                let ours: Vec<f32> = ours.flatten_all().unwrap().to_vec1().unwrap();
                let scale = exact.iter().fold(1e-12f64, |a, &b| a.max(b.abs()));
                ours.iter()
                    .zip(exact)
                    .fold(0f64, |a, (&p, &q)| a.max((p as f64 - q).abs()))
                    / scale
            };
            let xv = Var::from_tensor(&Tensor::from_vec(x, (n, l), &dev).unwrap()).unwrap();
            let tv = Var::from_tensor(&Tensor::from_vec(t, (n, l), &dev).unwrap()).unwrap();
            let ours = soft_cross_entropy(xv.as_tensor(), tv.as_tensor()).unwrap();
            let theirs = reference::soft_cross_entropy(xv.as_tensor(), tv.as_tensor()).unwrap();
            assert!(
                rel_err(&ours, &theirs) <= 1e-5,
                "values against the composition, {n} x {l}"
            );
            assert!(rel(&ours, &value) <= 1e-5, "values against f64, {n} x {l}");
            let g = Tensor::from_vec(g, n, &dev).unwrap();
            let grads = (ours * g).unwrap().sum_all().unwrap().backward().unwrap();
            let gx = grads.get(xv.as_tensor()).expect("logit gradient");
            let gt = grads.get(tv.as_tensor()).expect("target gradient");
            assert!(
                rel(gx, &dx) <= 1e-5,
                "logit gradient {} for {n} x {l}",
                rel(gx, &dx)
            );
            assert!(
                rel(gt, &dt) <= 1e-5,
                "target gradient {} for {n} x {l}",
                rel(gt, &dt)
            );
        }
    }

    #[test]
    fn soft_cross_entropy_rejects_mismatched_shapes() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((2, 5), DType::F32, &dev).unwrap();
        let t = Tensor::zeros((2, 4), DType::F32, &dev).unwrap();
        let err = soft_cross_entropy(&x, &t).unwrap_err().to_string();
        assert!(err.contains("[2, 5]") && err.contains("[2, 4]"), "{err}");
    }
}
