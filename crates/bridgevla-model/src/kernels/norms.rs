//! RMSNorm (Gemma) and LayerNorm (SigLIP) over the last dimension.

use super::*;

/// Normalisation of rows: RMSNorm `x / rms(x) * (offset + w)` (Gemma: offset 1) when
/// `centre` is false, LayerNorm `(x - mean) / std * w + b` when true.
struct Norm {
    eps: f32,
    centre: bool,
    offset: f32,
}

impl Norm {
    const RMS: &'static str = "bridgevla-rms-norm";
    const LAYER: &'static str = "bridgevla-layer-norm";

    /// (mean, 1 / std) of a row.
    fn stats(&self, x: &[f32]) -> (f32, f32) {
        let n = x.len() as f32;
        let mean = if self.centre {
            x.iter().sum::<f32>() / n
        } else {
            0.0
        };
        let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
        (mean, 1.0 / (var + self.eps).sqrt())
    }

    fn forward(&self, x: &[f32], w: &[f32], b: Option<&[f32]>) -> Vec<f32> {
        let d = w.len();
        map_rows(x, d, |x, o| {
            let (mean, r) = self.stats(x);
            for (i, (o, &v)) in o.iter_mut().zip(x).enumerate() {
                *o = (v - mean) * r * (self.offset + w[i]) + b.map_or(0.0, |b| b[i]);
            }
        })
    }

    /// (dx, dw, db) of the rows `x` with upstream gradient `g`.
    fn backward(&self, x: &[f32], w: &[f32], g: &[f32]) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let d = w.len();
        let mut dx = vec![0f32; x.len()];
        let size = rows_per_task(d) * d;
        let partials: Vec<(Vec<f32>, Vec<f32>)> = map_chunks(&mut dx, size, |c, dx| {
            let (x, g) = (chunk(x, size, c), chunk(g, size, c));
            let mut dw = vec![0f32; d];
            let mut db = vec![0f32; d];
            let mut gy = vec![0f32; d];
            for ((dx, x), g) in dx.chunks_mut(d).zip(x.chunks(d)).zip(g.chunks(d)) {
                let (mean, r) = self.stats(x);
                let (mut sum_gy, mut sum_gy_xhat) = (0f32, 0f32);
                for i in 0..d {
                    let xhat = (x[i] - mean) * r;
                    gy[i] = g[i] * (self.offset + w[i]);
                    sum_gy += gy[i];
                    sum_gy_xhat += gy[i] * xhat;
                    dw[i] += g[i] * xhat;
                    db[i] += g[i];
                }
                let n = d as f32;
                let (mean_gy, mean_gy_xhat) = (sum_gy / n, sum_gy_xhat / n);
                for i in 0..d {
                    let xhat = (x[i] - mean) * r;
                    let centred = if self.centre { gy[i] - mean_gy } else { gy[i] };
                    dx[i] = r * (centred - xhat * mean_gy_xhat);
                }
            }
            (dw, db)
        });
        let (dw, db): (Vec<_>, Vec<_>) = partials.into_iter().unzip();
        (dx, sum_partials(dw, d), sum_partials(db, d))
    }

    fn check(&self, x: &Layout, w: &Layout) -> CResult<()> {
        if last_dim(x)? != w.shape().elem_count() || w.dims().len() != 1 {
            bail!("norm: input {:?} with weight {:?}", x.dims(), w.dims())
        }
        Ok(())
    }
}

impl CustomOp2 for Norm {
    fn name(&self) -> &'static str {
        Self::RMS
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Forward {
        self.check(l1, l2)?;
        let x = cpu_slice(s1, l1, Self::RMS)?;
        let w = cpu_slice(s2, l2, Self::RMS)?;
        Ok((
            CpuStorage::F32(self.forward(x, w, None)),
            l1.shape().clone(),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, _) = with_data3(x, w, grad, Self::RMS, |xs, ws, g| {
            Ok(self.backward(xs, ws, g))
        })?;
        two_grads(x, dx, w, dw)
    }
}

impl TernaryOp for Norm {
    fn name(&self) -> &'static str {
        Self::LAYER
    }

    fn fwd(&self, [(x, lx), (w, lw), (b, lb)]: [(&[f32], &Layout); 3]) -> Forward {
        self.check(lx, lw)?;
        self.check(lx, lb)?;
        let out = self.forward(x, w, Some(b));
        Ok((CpuStorage::F32(out), lx.shape().clone()))
    }

    fn bwd(&self, [x, w, _]: [&Tensor; 3], grad: &Tensor) -> CResult<[Vec<f32>; 3]> {
        let (dx, dw, db) = with_data3(x, w, grad, Self::LAYER, |xs, ws, g| {
            Ok(self.backward(xs, ws, g))
        })?;
        Ok([dx, dw, db])
    }
}

/// Gemma's RMSNorm over the last dimension, `x / sqrt(mean(x^2) + eps) * (1 + w)`.
pub fn rms_norm(x: &Tensor, weight: &Tensor, eps: f64) -> CResult<Tensor> {
    if fused(x) && fused(weight) {
        let op = Norm {
            eps: eps as f32,
            centre: false,
            offset: 1.0,
        };
        x.contiguous()?.apply_op2(&weight.contiguous()?, op)
    } else {
        reference::rms_norm(x, weight, eps)
    }
}

/// LayerNorm over the last dimension, `(x - mean) / sqrt(var + eps) * w + b`.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> CResult<Tensor> {
    if fused(x) && fused(weight) && fused(bias) {
        let op = Norm {
            eps: eps as f32,
            centre: true,
            offset: 0.0,
        };
        x.contiguous()?
            .apply_op3(&weight.contiguous()?, &bias.contiguous()?, Ternary(op))
    } else {
        reference::layer_norm(x, weight, bias, eps)
    }
}

/// The same functions as compositions of candle ops (which have backward passes): the
/// fallback off the CPU or outside f32, and what the tests compare the kernels with.
pub mod reference {
    use super::CResult;
    use candle_core::{D, Tensor};

    pub fn rms_norm(x: &Tensor, weight: &Tensor, eps: f64) -> CResult<Tensor> {
        let ms = x.sqr()?.mean_keepdim(D::Minus1)?;
        x.broadcast_div(&(ms + eps)?.sqrt()?)?
            .broadcast_mul(&(weight + 1.0)?)
    }

    pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> CResult<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let centred = x.broadcast_sub(&mean)?;
        let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
        centred
            .broadcast_div(&(var + eps)?.sqrt()?)?
            .broadcast_mul(weight)?
            .broadcast_add(bias)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::testing::compare;

    #[test]
    fn norms_match_composition() {
        for (seed, (rows, d)) in [(1usize, 3usize), (3, 7), (257, 33), (2, 128)]
            .into_iter()
            .enumerate()
        {
            let (x, w) = (&[rows, d][..], &[d][..]);
            compare(
                &[x, w],
                seed as u64,
                |t| rms_norm(&t[0], &t[1], 1e-6),
                |t| reference::rms_norm(&t[0], &t[1], 1e-6),
            );
            compare(
                &[x, w, w],
                seed as u64,
                |t| layer_norm(&t[0], &t[1], &t[2], 1e-6),
                |t| reference::layer_norm(&t[0], &t[1], &t[2], 1e-6),
            );
        }
    }
}
