//! RAFT's convex upsampling of the heatmaps, and the im2col that gathers the 3x3
//! neighbourhoods of the heatmap head's convolutions.

use super::*;

/// RAFT's convex upsampling: for each of the S sub-pixels of low-resolution cell p,
/// `out[p, s] = sum_k softmax(scale * logits[p, s, :])_k neighbours[p, k]` over the
/// cell's K neighbours.
struct ConvexUpsample {
    scale: f32,
}

impl ConvexUpsample {
    /// (P, S, K) of logits `[.., P, S, K]` and neighbours `[.., P, K]` (leading dims folded into P).
    fn dims(logits: &[usize], neighbours: &[usize]) -> CResult<(usize, usize, usize)> {
        let n = logits.len();
        if n < 2
            || neighbours.len() != n - 1
            || logits[..n - 2] != neighbours[..n - 2]
            || logits[n - 1] != neighbours[n - 2]
        {
            bail!("convex upsampling: logits {logits:?} and neighbours {neighbours:?} do not fit")
        }
        let p = logits[..n - 2].iter().product();
        Ok((p, logits[n - 2], logits[n - 1]))
    }

    /// One cell: the softmax weights of its `S x K` logits `l` into `w` (row `s` for
    /// sub-pixel `s`) and the blended values into `out` (`S`). The exponentials, the
    /// costly part, run as one contiguous loop over the cell, each against its own
    /// sub-pixel's maximum (`shift`, scratch of `S x K`), so that under
    /// [`simd::dispatch`] they vectorise; K (9) is too short a row for that.
    #[inline(always)]
    fn blend_cell(&self, l: &[f32], nb: &[f32], out: &mut [f32], w: &mut [f32], shift: &mut [f32]) {
        let (k, scale) = (nb.len(), self.scale);
        for (shift, l) in shift.chunks_mut(k).zip(l.chunks(k)) {
            shift.fill(l.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v)) * scale);
        }
        for ((w, &l), &m) in w.iter_mut().zip(l).zip(shift.iter()) {
            *w = simd::exp(l * scale - m);
        }
        for (o, w) in out.iter_mut().zip(w.chunks_mut(k)) {
            let inv = 1.0 / w.iter().sum::<f32>();
            let mut blended = 0f32;
            for (w, &n) in w.iter_mut().zip(nb) {
                *w *= inv;
                blended += *w * n;
            }
            *o = blended;
        }
    }
}

impl CustomOp2 for ConvexUpsample {
    fn name(&self) -> &'static str {
        "bridgevla-convex-upsample"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Forward {
        let (_, s, k) = Self::dims(l1.dims(), l2.dims())?;
        let logits = cpu_slice(s1, l1, self.name())?;
        let nb = cpu_slice(s2, l2, self.name())?;
        let mut out = vec![0f32; logits.len() / k.max(1)];
        if k > 0 && s > 0 {
            // One task per run of cells of about GRAIN logits.
            let cells = (GRAIN / (s * k)).max(1);
            for_each_chunk([&mut out], [cells * s], |c, [o]| {
                let l = chunk(logits, cells * s * k, c);
                let nb = chunk(nb, cells * k, c);
                let (mut w, mut shift) = (vec![0f32; s * k], vec![0f32; s * k]);
                simd::dispatch(|| {
                    for ((o, l), nb) in o.chunks_mut(s).zip(l.chunks(s * k)).zip(nb.chunks(k)) {
                        self.blend_cell(l, nb, o, &mut w, &mut shift);
                    }
                });
            });
        }
        let dims = l1.dims();
        Ok((CpuStorage::F32(out), Shape::from(&dims[..dims.len() - 1])))
    }

    fn bwd(
        &self,
        logits: &Tensor,
        neighbours: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>)> {
        let (_, s, k) = Self::dims(logits.dims(), neighbours.dims())?;
        let name = self.name();
        let (dl, dn) = with_data3(logits, neighbours, grad, name, |l, nb, g| {
            let mut dl = vec![0f32; l.len()];
            let mut dn = vec![0f32; nb.len()];
            if k > 0 && s > 0 {
                let cells = (GRAIN / (s * k)).max(1);
                let sizes = [cells * s * k, cells * k];
                for_each_chunk([&mut dl, &mut dn], sizes, |c, [dl, dn]| {
                    let l = chunk(l, cells * s * k, c);
                    let nb = chunk(nb, cells * k, c);
                    let g = chunk(g, cells * s, c);
                    let (mut w, mut shift) = (vec![0f32; s * k], vec![0f32; s * k]);
                    let mut out = vec![0f32; s];
                    let cell = dl.chunks_mut(s * k).zip(dn.chunks_mut(k));
                    let inputs = l.chunks(s * k).zip(nb.chunks(k)).zip(g.chunks(s));
                    simd::dispatch(|| {
                        for ((dl, dn), ((l, nb), g)) in cell.zip(inputs) {
                            self.blend_cell(l, nb, &mut out, &mut w, &mut shift);
                            let rows = dl.chunks_mut(k).zip(w.chunks(k));
                            for ((dl, w), (&g, &out)) in rows.zip(g.iter().zip(&out)) {
                                for i in 0..k {
                                    dl[i] = g * w[i] * (nb[i] - out) * self.scale;
                                    dn[i] += g * w[i];
                                }
                            }
                        }
                    });
                });
            }
            Ok((dl, dn))
        })?;
        two_grads(logits, dl, neighbours, dn)
    }
}

/// Convex upsampling: `logits [.., P, S, K]`, `neighbours [.., P, K]` -> `[.., P, S]`,
/// each output the softmax(`scale * logits`)-weighted mean of its cell's neighbours.
pub fn convex_upsample(logits: &Tensor, neighbours: &Tensor, scale: f64) -> CResult<Tensor> {
    if fused(logits) && fused(neighbours) {
        ConvexUpsample::dims(logits.dims(), neighbours.dims())?;
        logits.contiguous()?.apply_op2(
            &neighbours.contiguous()?,
            ConvexUpsample {
                scale: scale as f32,
            },
        )
    } else {
        reference::convex_upsample(logits, neighbours, scale)
    }
}

/// Channels-last patch extraction for a stride-1 `k x k` convolution with `padding`.
struct Im2Col {
    k: usize,
    padding: usize,
}

impl Im2Col {
    /// Output height and width for an `h x w` input (`im2col` checks that the window fits).
    fn output(&self, h: usize, w: usize) -> (usize, usize) {
        let span = |n: usize| n + 2 * self.padding + 1 - self.k;
        (span(h), span(w))
    }

    /// For output pixel `(y, x)` of an `h x w` input: each tap's column offset (in
    /// channels) and the input pixel it reads, for the taps that fall inside.
    fn taps(
        &self,
        y: usize,
        x: usize,
        h: usize,
        w: usize,
        c: usize,
    ) -> impl Iterator<Item = (usize, usize)> + '_ {
        (0..self.k * self.k).filter_map(move |t| {
            let sy = (y + t / self.k).checked_sub(self.padding)?;
            let sx = (x + t % self.k).checked_sub(self.padding)?;
            (sy < h && sx < w).then_some((t * c, sy * w + sx))
        })
    }
}

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "bridgevla-im2col"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Forward {
        let x = cpu_slice(storage, layout, self.name())?;
        let (n, h, w, c) = layout.shape().dims4()?;
        let (oh, ow) = self.output(h, w);
        let row = self.k * self.k * c;
        let mut out = vec![0f32; n * oh * ow * row];
        // One task per output row of one image.
        for_each_chunk([&mut out], [ow * row], |ny, [o]| {
            let (img, y) = (ny / oh, ny % oh);
            let src = &x[img * h * w * c..(img + 1) * h * w * c];
            for (xo, o) in o.chunks_mut(row).enumerate() {
                for (t, p) in self.taps(y, xo, h, w, c) {
                    o[t..t + c].copy_from_slice(&src[p * c..(p + 1) * c]);
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((n, oh, ow, row))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> CResult<Option<Tensor>> {
        let (n, h, w, c) = arg.dims4()?;
        let (_, oh, ow, row) = grad.dims4()?;
        let dx = with_data(grad, self.name(), |g| {
            let mut dx = vec![0f32; n * h * w * c];
            // One task per image: the taps of different output pixels overlap.
            for_each_chunk([&mut dx], [h * w * c], |img, [d]| {
                let g = &g[img * oh * ow * row..(img + 1) * oh * ow * row];
                for (pixel, gr) in g.chunks(row).enumerate() {
                    for (t, p) in self.taps(pixel / ow, pixel % ow, h, w, c) {
                        for (d, g) in d[p * c..(p + 1) * c].iter_mut().zip(&gr[t..t + c]) {
                            *d += g;
                        }
                    }
                }
            });
            Ok(dx)
        })?;
        Ok(Some(Tensor::from_vec(dx, arg.shape(), arg.device())?))
    }
}

/// The `k x k` neighbourhoods of a channels-last `x [N, H, W, C]` zero-padded by
/// `padding`: `[N, H', W', k * k * C]` ordered (dy, dx, C), the columns of a stride-1
/// convolution as one matmul (im2col).
pub fn im2col(x: &Tensor, k: usize, padding: usize) -> CResult<Tensor> {
    let (_, h, w, _) = x.dims4()?;
    if k == 0 || h + 2 * padding < k || w + 2 * padding < k {
        bail!(
            "im2col: a {k}x{k} window with padding {padding} does not fit {:?}",
            x.dims()
        );
    }
    if fused(x) {
        x.contiguous()?.apply_op1(Im2Col { k, padding })
    } else {
        reference::im2col(x, k, padding)
    }
}

/// The same functions as compositions of candle ops (which have backward passes): the
/// fallback off the CPU or outside f32, and what the tests compare the kernels with.
pub mod reference {
    use super::CResult;
    use candle_core::{D, Tensor};

    pub fn softmax_last_dim(x: &Tensor) -> CResult<Tensor> {
        candle_nn::ops::softmax(x, D::Minus1)
    }

    pub fn convex_upsample(logits: &Tensor, neighbours: &Tensor, scale: f64) -> CResult<Tensor> {
        let w = softmax_last_dim(&(logits * scale)?)?;
        w.broadcast_mul(&neighbours.unsqueeze(D::Minus2)?)?
            .sum(D::Minus1)
    }

    pub fn im2col(x: &Tensor, k: usize, padding: usize) -> CResult<Tensor> {
        let (_, h, w, _) = x.dims4()?;
        let (oh, ow) = super::Im2Col { k, padding }.output(h, w);
        let padded = x
            .pad_with_zeros(1, padding, padding)?
            .pad_with_zeros(2, padding, padding)?;
        let mut taps = Vec::with_capacity(k * k);
        for dy in 0..k {
            for dx in 0..k {
                taps.push(padded.narrow(1, dy, oh)?.narrow(2, dx, ow)?);
            }
        }
        Tensor::cat(&taps, 3)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::testing::compare;

    #[test]
    fn convex_upsampling_matches_composition() {
        for (seed, (lead, s, k)) in [
            (&[1usize][..], 1usize, 1usize),
            (&[2, 3], 4, 9),
            (&[5], 196, 9),
        ]
        .into_iter()
        .enumerate()
        {
            let l = [lead, &[s, k]].concat();
            let n = [lead, &[k]].concat();
            compare(
                &[&l, &n],
                seed as u64,
                |t| convex_upsample(&t[0], &t[1], 0.1),
                |t| reference::convex_upsample(&t[0], &t[1], 0.1),
            );
        }
    }

    #[test]
    fn im2col_matches_composition() {
        for (seed, (shape, k, p)) in [
            (&[1usize, 1, 1, 1][..], 1usize, 0usize),
            (&[2, 8, 8, 5][..], 3, 1),
            (&[3, 5, 7, 3][..], 3, 0),
            (&[1, 6, 4, 2][..], 5, 2),
        ]
        .into_iter()
        .enumerate()
        {
            compare(
                &[shape],
                seed as u64,
                |t| im2col(&t[0], k, p),
                |t| reference::im2col(&t[0], k, p),
            );
        }
    }
}
