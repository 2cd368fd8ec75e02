//! Fused, multi-threaded CPU kernels with hand-written backward passes, as candle custom
//! ops: GELU (tanh), GeGLU, RMSNorm, LayerNorm, convex upsampling, im2col and a
//! blocked attention that never holds more than one block of query rows' scores.
//!
//! Why: candle's CPU composition of these (one pass and one new tensor per elementary
//! op, most of them on one thread) cost more than the matmuls of the small presets. Each
//! kernel falls back to that composition off the CPU or outside f32 (CUDA, bf16), and a
//! test compares values and gradients with it. Backward passes are first-order only:
//! their results carry no graph.

use crate::parallel::{GRAIN, chunk, for_each_chunk, for_each_row_block, map_chunks};
use crate::simd;
use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Shape, Storage, Tensor, bail,
};

type CResult<T> = candle_core::Result<T>;

/// Query rows per attention block.
const ATTENTION_BLOCK: usize = 64;

fn fused(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == DType::F32
}

/// The f32 elements of a contiguous CPU storage; an error naming `op` otherwise.
pub fn cpu_slice<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str) -> CResult<&'a [f32]> {
    let CpuStorage::F32(data) = storage else {
        bail!("{op}: expected f32 data")
    };
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => bail!("{op}: expected a contiguous tensor"),
    }
}

/// [`cpu_slice`] for writing (an in-place op's destination).
pub fn cpu_slice_mut<'a>(
    storage: &'a mut CpuStorage,
    layout: &Layout,
    op: &str,
) -> CResult<&'a mut [f32]> {
    let CpuStorage::F32(data) = storage else {
        bail!("{op}: expected f32 data")
    };
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&mut data[start..end]),
        None => bail!("{op}: expected a contiguous tensor"),
    }
}

/// Runs `f` on the f32 data of a CPU tensor (made contiguous first).
pub fn with_data<R>(t: &Tensor, op: &str, f: impl FnOnce(&[f32]) -> CResult<R>) -> CResult<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(s) => f(cpu_slice(s, layout, op)?),
        _ => bail!("{op}: expected a CPU tensor"),
    }
}

/// [`with_data`] on three tensors at once (a two-input op's inputs and its gradient).
fn with_data3<R>(
    a: &Tensor,
    b: &Tensor,
    c: &Tensor,
    op: &str,
    f: impl FnOnce(&[f32], &[f32], &[f32]) -> CResult<R>,
) -> CResult<R> {
    with_data(a, op, |a| {
        with_data(b, op, |b| with_data(c, op, |c| f(a, b, c)))
    })
}

/// A two-input op's gradients, shaped as its inputs `a` and `b`.
fn two_grads(
    a: &Tensor,
    da: Vec<f32>,
    b: &Tensor,
    db: Vec<f32>,
) -> CResult<(Option<Tensor>, Option<Tensor>)> {
    Ok((
        Some(Tensor::from_vec(da, a.shape(), a.device())?),
        Some(Tensor::from_vec(db, b.shape(), b.device())?),
    ))
}

/// Rows of `width` per parallel task.
fn rows_per_task(width: usize) -> usize {
    (GRAIN / width.max(1)).max(1)
}

fn last_dim(layout: &Layout) -> CResult<usize> {
    match layout.dims().last() {
        Some(&d) if d > 0 => Ok(d),
        _ => bail!(
            "expected a non-empty last dimension, got {:?}",
            layout.dims()
        ),
    }
}

/// Row-wise map over `rows` of `width`: `f(row index within task start, input rows, output rows)`.
fn map_rows(x: &[f32], width: usize, f: impl Fn(&[f32], &mut [f32]) + Sync) -> Vec<f32> {
    let mut out = vec![0f32; x.len()];
    let size = rows_per_task(width) * width;
    for_each_chunk([&mut out], [size], |i, [o]| {
        for (o, x) in o.chunks_mut(width).zip(chunk(x, size, i).chunks(width)) {
            f(x, o)
        }
    });
    out
}

const GELU_C: f32 = 0.797_884_6; // sqrt(2 / pi)
const GELU_A: f32 = 0.044_715;

/// `tanh` as `1 - 2 / (exp(2z) + 1)`: libm's `tanhf` (through `expm1f`) cost several
/// times `expf` here; this form is within 1e-7 absolute, saturates correctly and, with
/// the inlined [`simd::exp`], vectorises.
#[inline(always)]
fn tanh(z: f32) -> f32 {
    1.0 - 2.0 / (simd::exp(2.0 * z) + 1.0)
}

/// (gelu(x), d gelu(x) / dx).
#[inline(always)]
fn gelu_and_grad(x: f32) -> (f32, f32) {
    let t = tanh(GELU_C * (x + GELU_A * x * x * x));
    let value = 0.5 * x * (1.0 + t);
    let grad = 0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * GELU_C * (1.0 + 3.0 * GELU_A * x * x);
    (value, grad)
}

#[inline(always)]
fn gelu(x: f32) -> f32 {
    0.5 * x * (1.0 + tanh(GELU_C * (x + GELU_A * x * x * x)))
}

#[inline(always)]
fn gelu_grad(x: f32) -> f32 {
    gelu_and_grad(x).1
}

/// Element-wise map over equal-length slices, in parallel.
fn zip_map(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32 + Sync) -> Vec<f32> {
    let mut out = vec![0f32; a.len()];
    for_each_chunk([&mut out], [GRAIN], |i, [o]| {
        simd::map2(o, chunk(a, GRAIN, i), chunk(b, GRAIN, i), &f);
    });
    out
}

struct Gelu;

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "bridgevla-gelu"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> CResult<(CpuStorage, Shape)> {
        let x = cpu_slice(storage, layout, self.name())?;
        Ok((
            CpuStorage::F32(zip_map(x, x, |x, _| gelu(x))),
            layout.shape().clone(),
        ))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> CResult<Option<Tensor>> {
        let dx = with_data(arg, self.name(), |x| {
            with_data(grad, self.name(), |g| {
                Ok(zip_map(x, g, |x, g| g * gelu_grad(x)))
            })
        })?;
        Ok(Some(Tensor::from_vec(dx, arg.shape(), arg.device())?))
    }
}

/// GELU with the tanh approximation (`gelu_pytorch_tanh`, candle's `gelu`).
pub fn gelu_tanh(x: &Tensor) -> CResult<Tensor> {
    if fused(x) {
        x.contiguous()?.apply_op1(Gelu)
    } else {
        reference::gelu_tanh(x)
    }
}

struct GeGlu;

impl CustomOp2 for GeGlu {
    fn name(&self) -> &'static str {
        "bridgevla-geglu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let gate = cpu_slice(s1, l1, self.name())?;
        let up = cpu_slice(s2, l2, self.name())?;
        if l1.shape() != l2.shape() {
            bail!("geglu: gate {:?} and up {:?} differ", l1.dims(), l2.dims())
        }
        Ok((
            CpuStorage::F32(zip_map(gate, up, |g, u| gelu(g) * u)),
            l1.shape().clone(),
        ))
    }

    fn bwd(
        &self,
        gate: &Tensor,
        up: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>)> {
        let (dg, du) = with_data3(gate, up, grad, self.name(), |g, u, gr| {
            let mut dg = vec![0f32; g.len()];
            let mut du = vec![0f32; g.len()];
            for_each_chunk([&mut dg, &mut du], [GRAIN; 2], |c, [dg, du]| {
                let (g, u, gr) = (chunk(g, GRAIN, c), chunk(u, GRAIN, c), chunk(gr, GRAIN, c));
                simd::dispatch(|| {
                    for i in 0..g.len() {
                        let (value, slope) = gelu_and_grad(g[i]);
                        dg[i] = gr[i] * slope * u[i];
                        du[i] = gr[i] * value;
                    }
                });
            });
            Ok((dg, du))
        })?;
        two_grads(gate, dg, up, du)
    }
}

/// `gelu_tanh(gate) * up`, Gemma's gated MLP activation.
pub fn geglu(gate: &Tensor, up: &Tensor) -> CResult<Tensor> {
    if fused(gate) && fused(up) {
        gate.contiguous()?.apply_op2(&up.contiguous()?, GeGlu)
    } else {
        reference::geglu(gate, up)
    }
}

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

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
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

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> CResult<(CpuStorage, Shape)> {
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

/// Sums per-task partial column sums of `width` into one vector.
fn sum_partials(partials: Vec<Vec<f32>>, width: usize) -> Vec<f32> {
    partials.into_iter().fold(vec![0f32; width], |mut acc, p| {
        acc.iter_mut().zip(&p).for_each(|(a, b)| *a += b);
        acc
    })
}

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

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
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
        let (dx, dw, _) = with_data(x, Self::RMS, |xs| {
            with_data(w, Self::RMS, |ws| {
                with_data(grad, Self::RMS, |g| Ok(self.backward(xs, ws, g)))
            })
        })?;
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), x.device())?),
            Some(Tensor::from_vec(dw, w.shape(), w.device())?),
        ))
    }
}

impl CustomOp3 for Norm {
    fn name(&self) -> &'static str {
        Self::LAYER
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        self.check(l1, l2)?;
        self.check(l1, l3)?;
        let x = cpu_slice(s1, l1, Self::LAYER)?;
        let w = cpu_slice(s2, l2, Self::LAYER)?;
        let b = cpu_slice(s3, l3, Self::LAYER)?;
        Ok((
            CpuStorage::F32(self.forward(x, w, Some(b))),
            l1.shape().clone(),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let name = Self::LAYER;
        let (dx, dw, db) = with_data(x, name, |xs| {
            with_data(w, name, |ws| {
                with_data(grad, name, |g| Ok(self.backward(xs, ws, g)))
            })
        })?;
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), x.device())?),
            Some(Tensor::from_vec(dw, w.shape(), w.device())?),
            Some(Tensor::from_vec(db, b.shape(), b.device())?),
        ))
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
            .apply_op3(&weight.contiguous()?, &bias.contiguous()?, op)
    } else {
        reference::layer_norm(x, weight, bias, eps)
    }
}

/// A row-major matrix view: element `(r, c)` at `data[r * rs + c * cs]`.
#[derive(Clone, Copy)]
struct Mat<'a> {
    data: &'a [f32],
    rs: usize,
    cs: usize,
}

impl<'a> Mat<'a> {
    fn rows(data: &'a [f32], width: usize) -> Self {
        Self {
            data,
            rs: width,
            cs: 1,
        }
    }

    /// The transpose of a row-major matrix of `width` columns.
    fn transposed(data: &'a [f32], width: usize) -> Self {
        Self {
            data,
            rs: 1,
            cs: width,
        }
    }

    fn fits(&self, rows: usize, cols: usize) -> bool {
        rows == 0 || cols == 0 || (rows - 1) * self.rs + (cols - 1) * self.cs < self.data.len()
    }
}

/// `dst [m, n] (row-major) = (accumulate ? dst : 0) + scale * lhs [m, k] * rhs [k, n]`,
/// single-threaded (callers parallelise over blocks).
fn matmul_into(
    dst: &mut [f32],
    (m, n, k): (usize, usize, usize),
    lhs: Mat,
    rhs: Mat,
    scale: f32,
    accumulate: bool,
) {
    assert!(
        dst.len() >= m * n && lhs.fits(m, k) && rhs.fits(k, n),
        "matmul_into: operands too small"
    );
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            dst[..m * n].fill(0.0);
        }
        return;
    }
    // SAFETY: the assert above keeps every index the kernel touches inside the slices,
    // and `dst` does not alias the operands (it is borrowed mutably).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            rhs.cs as isize,
            rhs.rs as isize,
            1.0,
            scale,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// Bidirectional attention of `q [G, n, d]` over `k [G, m, d]`, `v [G, m, e]` (G = the
/// flattened leading dimensions), with an optional additive key bias shared by
/// `group` consecutive G entries (`bias [G / group, m]`).
struct Attention {
    scale: f32,
    bias: Option<Vec<f32>>,
    group: usize,
}

/// The shapes of one attention call: (G, n, m, d, e).
fn attention_dims(
    q: &[usize],
    k: &[usize],
    v: &[usize],
) -> CResult<(usize, usize, usize, usize, usize)> {
    let split = |s: &[usize]| -> Option<(usize, usize, usize)> {
        let (&c, rest) = s.split_last()?;
        let (&r, lead) = rest.split_last()?;
        Some((lead.iter().product(), r, c))
    };
    match (split(q), split(k), split(v)) {
        (Some((g, n, d)), Some((gk, m, dk)), Some((gv, mv, e)))
            if g == gk && g == gv && d == dk && m == mv && m > 0 =>
        {
            Ok((g, n, m, d, e))
        }
        _ => bail!("attention: q {q:?}, k {k:?} and v {v:?} do not fit"),
    }
}

impl Attention {
    /// Softmax probabilities of one block of query rows: `p [rows, m]`.
    fn probabilities(
        &self,
        p: &mut [f32],
        q: &[f32],
        k: &[f32],
        gi: usize,
        dims: (usize, usize, usize),
    ) {
        let (rows, m, d) = dims;
        matmul_into(
            p,
            (rows, m, d),
            Mat::rows(q, d),
            Mat::transposed(k, d),
            self.scale,
            false,
        );
        let bias = self
            .bias
            .as_ref()
            .map(|b| &b[(gi / self.group) * m..(gi / self.group + 1) * m]);
        if let Some(b) = bias {
            for row in p.chunks_mut(m) {
                row.iter_mut().zip(b).for_each(|(s, b)| *s += b);
            }
        }
        simd::softmax_rows(p, m);
    }

    fn check_bias(&self, g: usize, m: usize) -> CResult<()> {
        if let Some(b) = &self.bias
            && (self.group == 0 || !g.is_multiple_of(self.group) || b.len() != g / self.group * m)
        {
            bail!(
                "attention: key bias of {} values for {g} heads of {m} keys in groups of {}",
                b.len(),
                self.group
            )
        }
        Ok(())
    }
}

impl CustomOp3 for Attention {
    fn name(&self) -> &'static str {
        "bridgevla-attention"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let (g, n, m, d, e) = attention_dims(l1.dims(), l2.dims(), l3.dims())?;
        self.check_bias(g, m)?;
        let q = cpu_slice(s1, l1, self.name())?;
        let k = cpu_slice(s2, l2, self.name())?;
        let v = cpu_slice(s3, l3, self.name())?;
        let mut out = vec![0f32; g * n * e];
        if n > 0 && e > 0 {
            for_each_row_block(&mut out, (g, n, e), ATTENTION_BLOCK, |gi, r0, ob| {
                let rows = ob.len() / e;
                let qb = &q[(gi * n + r0) * d..(gi * n + r0 + rows) * d];
                let kg = &k[gi * m * d..(gi + 1) * m * d];
                let vg = &v[gi * m * e..(gi + 1) * m * e];
                let mut p = vec![0f32; rows * m];
                self.probabilities(&mut p, qb, kg, gi, (rows, m, d));
                matmul_into(
                    ob,
                    (rows, e, m),
                    Mat::rows(&p, m),
                    Mat::rows(vg, e),
                    1.0,
                    false,
                );
            });
        }
        let mut shape = l1.dims().to_vec();
        if let Some(last) = shape.last_mut() {
            *last = e;
        }
        Ok((CpuStorage::F32(out), Shape::from(shape)))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (g, n, m, d, e) = attention_dims(q.dims(), k.dims(), v.dims())?;
        let name = self.name();
        let (dq, dk, dv) = with_data(q, name, |q| {
            with_data(k, name, |k| {
                with_data(v, name, |v| {
                    with_data(grad, name, |go| {
                        Ok(self.backward(q, k, v, go, (g, n, m, d, e)))
                    })
                })
            })
        })?;
        Ok((
            Some(Tensor::from_vec(dq, q.shape(), q.device())?),
            Some(Tensor::from_vec(dk, k.shape(), k.device())?),
            Some(Tensor::from_vec(dv, v.shape(), v.device())?),
        ))
    }
}

impl Attention {
    /// Flash-style backward: per head, per block of query rows, recompute the
    /// probabilities, then `dV += P^T dO`, `dS = P (dO V^T - rowsum(P dO V^T))`,
    /// `dQ = scale dS K`, `dK += scale dS^T Q`.
    #[allow(clippy::type_complexity)]
    fn backward(
        &self,
        q: &[f32],
        k: &[f32],
        v: &[f32],
        go: &[f32],
        (g, n, m, d, e): (usize, usize, usize, usize, usize),
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let mut dq = vec![0f32; g * n * d];
        let mut dk = vec![0f32; g * m * d];
        let mut dv = vec![0f32; g * m * e];
        if n == 0 || d == 0 {
            return (dq, dk, dv);
        }
        let sizes = [n * d, m * d, m * e.max(1)];
        for_each_chunk([&mut dq, &mut dk, &mut dv], sizes, |gi, [dq, dk, dv]| {
            let kg = &k[gi * m * d..(gi + 1) * m * d];
            let vg = &v[gi * m * e..(gi + 1) * m * e];
            let mut p = vec![0f32; ATTENTION_BLOCK * m];
            let mut dp = vec![0f32; ATTENTION_BLOCK * m];
            for r0 in (0..n).step_by(ATTENTION_BLOCK) {
                let rows = ATTENTION_BLOCK.min(n - r0);
                let qb = &q[(gi * n + r0) * d..(gi * n + r0 + rows) * d];
                let gob = &go[(gi * n + r0) * e..(gi * n + r0 + rows) * e];
                let p = &mut p[..rows * m];
                let dp = &mut dp[..rows * m];
                self.probabilities(p, qb, kg, gi, (rows, m, d));
                matmul_into(
                    dv,
                    (m, e, rows),
                    Mat::transposed(p, m),
                    Mat::rows(gob, e),
                    1.0,
                    true,
                );
                matmul_into(
                    dp,
                    (rows, m, e),
                    Mat::rows(gob, e),
                    Mat::transposed(vg, e),
                    1.0,
                    false,
                );
                for (ds, pr) in dp.chunks_mut(m).zip(p.chunks(m)) {
                    let dot: f32 = ds.iter().zip(pr).map(|(a, b)| a * b).sum();
                    ds.iter_mut()
                        .zip(pr)
                        .for_each(|(s, &pv)| *s = pv * (*s - dot));
                }
                let dqb = &mut dq[r0 * d..(r0 + rows) * d];
                matmul_into(
                    dqb,
                    (rows, d, m),
                    Mat::rows(dp, m),
                    Mat::rows(kg, d),
                    self.scale,
                    false,
                );
                matmul_into(
                    dk,
                    (m, d, rows),
                    Mat::transposed(dp, m),
                    Mat::rows(qb, d),
                    self.scale,
                    true,
                );
            }
        });
        (dq, dk, dv)
    }
}

/// Bidirectional scaled dot-product attention: `q [.., n, d]`, `k [.., m, d]`,
/// `v [.., m, e]` -> `[.., n, e]`. `key_bias [B, m]` or `[B, 1, 1, m]` (e.g. a large negative value on
/// padding keys) is added to the scores of every query of the `G / B` consecutive
/// leading entries that belong to sample `b`.
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f64,
    key_bias: Option<&Tensor>,
) -> CResult<Tensor> {
    if fused(q) && fused(k) && fused(v) && key_bias.is_none_or(fused) {
        let (g, _, m, _, _) = attention_dims(q.dims(), k.dims(), v.dims())?;
        let (bias, group) = match key_bias {
            Some(b) => {
                let b = b.flatten_all()?.to_vec1::<f32>()?;
                let samples = b.len() / m;
                if samples == 0 || !b.len().is_multiple_of(m) || !g.is_multiple_of(samples) {
                    bail!(
                        "attention: key bias of {} values for {g} heads of {m} keys",
                        b.len()
                    )
                }
                (Some(b), g / samples)
            }
            None => (None, 1),
        };
        let op = Attention {
            scale: scale as f32,
            bias,
            group,
        };
        q.contiguous()?
            .apply_op3(&k.contiguous()?, &v.contiguous()?, op)
    } else {
        reference::attention(q, k, v, scale, key_bias)
    }
}

/// `y + b` where `b`'s shape is the trailing part of `y`'s (a layer's bias, a position
/// embedding): `y` as rows of `b.len()`.
struct AddBias;

impl AddBias {
    /// The row width (`b`'s element count), when `b`'s dims end `y`'s.
    fn width(y: &[usize], b: &[usize]) -> CResult<usize> {
        let c: usize = b.iter().product();
        if b.len() > y.len() || y[y.len() - b.len()..] != *b || c == 0 {
            bail!("add_bias: bias {b:?} is not the trailing part of {y:?}")
        }
        Ok(c)
    }
}

impl CustomOp2 for AddBias {
    fn name(&self) -> &'static str {
        "bridgevla-add-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let c = Self::width(l1.dims(), l2.dims())?;
        let y = cpu_slice(s1, l1, self.name())?;
        let b = cpu_slice(s2, l2, self.name())?;
        let mut out = vec![0f32; y.len()];
        let size = rows_per_task(c) * c;
        for_each_chunk([&mut out], [size], |i, [o]| {
            for (o, y) in o.chunks_mut(c).zip(chunk(y, size, i).chunks(c)) {
                for ((o, &y), &b) in o.iter_mut().zip(y).zip(b) {
                    *o = y + b;
                }
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    /// `dy = g` as is; `db` = the column sums of `g`, as per-task partial sums (candle
    /// reduces a broadcast's gradient on one thread while the other core waits).
    fn bwd(
        &self,
        _y: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>)> {
        let c = b.elem_count();
        let db = with_data(grad, self.name(), |g| {
            let rows = g.len() / c;
            let per_task = rows_per_task(c);
            let mut partial = vec![0f32; rows.div_ceil(per_task) * c];
            for_each_chunk([&mut partial], [c], |i, [p]| {
                for row in chunk(g, per_task * c, i).chunks(c) {
                    p.iter_mut().zip(row).for_each(|(p, &g)| *p += g);
                }
            });
            let mut db = vec![0f32; c];
            for p in partial.chunks(c) {
                db.iter_mut().zip(p).for_each(|(d, &p)| *d += p);
            }
            Ok(db)
        })?;
        Ok((
            Some(grad.clone()),
            Some(Tensor::from_vec(db, b.shape(), b.device())?),
        ))
    }
}

/// `y + b` for a `b` whose shape ends `y`'s (e.g. `[.., C]` + `[C]`), with a parallel
/// backward pass for `b`.
pub fn add_bias(y: &Tensor, b: &Tensor) -> CResult<Tensor> {
    if fused(y) && fused(b) {
        AddBias::width(y.dims(), b.dims())?;
        y.contiguous()?.apply_op2(&b.contiguous()?, AddBias)
    } else {
        y.broadcast_add(b)
    }
}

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

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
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

    pub fn softmax_last_dim(x: &Tensor) -> CResult<Tensor> {
        candle_nn::ops::softmax(x, D::Minus1)
    }

    pub fn soft_cross_entropy(logits: &Tensor, targets: &Tensor) -> CResult<Tensor> {
        let logp = candle_nn::ops::log_softmax(logits, D::Minus1)?;
        (logp * targets)?.sum(D::Minus1)?.neg()
    }

    pub fn convex_upsample(logits: &Tensor, neighbours: &Tensor, scale: f64) -> CResult<Tensor> {
        let w = softmax_last_dim(&(logits * scale)?)?;
        w.broadcast_mul(&neighbours.unsqueeze(D::Minus2)?)?
            .sum(D::Minus1)
    }

    pub fn gelu_tanh(x: &Tensor) -> CResult<Tensor> {
        x.gelu()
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

    pub fn geglu(gate: &Tensor, up: &Tensor) -> CResult<Tensor> {
        gate.gelu()? * up
    }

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

    /// `key_bias [B, m]` as in [`super::attention`].
    pub fn attention(
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        scale: f64,
        key_bias: Option<&Tensor>,
    ) -> CResult<Tensor> {
        let scores = (q.matmul(&k.t()?)? * scale)?;
        let scores = match key_bias {
            Some(bias) => {
                let m = k.dim(D::Minus2)?;
                let b = bias.elem_count() / m.max(1);
                let shape = scores.dims().to_vec();
                scores
                    .reshape((b, (), m))?
                    .broadcast_add(&bias.reshape((b, 1, m))?.to_dtype(scores.dtype())?)?
                    .reshape(shape)?
            }
            None => scores,
        };
        candle_nn::ops::softmax(&scores, D::Minus1)?.matmul(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// max |a - b| / max |b| over all elements.
    fn rel_err(a: &Tensor, b: &Tensor) -> f32 {
        assert_eq!(a.dims(), b.dims());
        let a: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
        let scale = b.iter().fold(1e-12f32, |m, v| m.max(v.abs()));
        a.iter()
            .zip(&b)
            .fold(0f32, |m, (x, y)| m.max((x - y).abs()))
            / scale
    }

    /// Runs `fused` and `reference` on the same inputs and compares values and the
    /// gradients of a random projection of the output with respect to every input.
    fn compare(
        shapes: &[&[usize]],
        seed: u64,
        fused: impl Fn(&[Tensor]) -> CResult<Tensor>,
        reference: impl Fn(&[Tensor]) -> CResult<Tensor>,
    ) {
        let dev = Device::Cpu;
        let rng_tensor = |shape: &[usize], salt: u64| {
            let n: usize = shape.iter().product();
            let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(salt);
            let v: Vec<f32> = (0..n)
                .map(|_| {
                    state = state
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    ((state >> 40) as f32 / (1u64 << 24) as f32) * 4.0 - 2.0
                })
                .collect();
            Tensor::from_vec(v, shape, &dev).unwrap()
        };
        let vars: Vec<Var> = shapes
            .iter()
            .enumerate()
            .map(|(i, s)| Var::from_tensor(&rng_tensor(s, i as u64 + 1)).unwrap())
            .collect();
        let inputs: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
        let ours = fused(&inputs).unwrap();
        let theirs = reference(&inputs).unwrap();
        let err = rel_err(&ours, &theirs);
        assert!(err <= 1e-5, "values differ: {err} for {shapes:?}");
        let r = rng_tensor(ours.dims(), 99);
        let g_ours = (&ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let g_theirs = (&theirs * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for (i, v) in vars.iter().enumerate() {
            let a = g_ours.get(v.as_tensor()).expect("fused gradient");
            let b = g_theirs.get(v.as_tensor()).expect("reference gradient");
            let err = rel_err(a, b);
            assert!(err <= 1e-5, "gradient {i} differs: {err} for {shapes:?}");
        }
    }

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
    fn add_bias_matches_the_broadcast() {
        let shapes: [(&[usize], &[usize]); 5] = [
            (&[1, 1], &[1]),
            (&[3, 7], &[7]),
            (&[2, 5, 17], &[17]),
            (&[4099, 3], &[3]),
            (&[2, 3, 4], &[3, 4]),
        ];
        for (seed, (y, b)) in shapes.into_iter().enumerate() {
            compare(
                &[y, b],
                seed as u64,
                |t| add_bias(&t[0], &t[1]),
                |t| t[0].broadcast_add(&t[1]),
            );
        }
        let dev = Device::Cpu;
        let y = Tensor::zeros((2, 5), DType::F32, &dev).unwrap();
        let b = Tensor::zeros(4, DType::F32, &dev).unwrap();
        let err = add_bias(&y, &b).unwrap_err().to_string();
        assert!(err.contains("[4]") && err.contains("[2, 5]"), "{err}");
    }

    #[test]
    fn soft_cross_entropy_rejects_mismatched_shapes() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((2, 5), DType::F32, &dev).unwrap();
        let t = Tensor::zeros((2, 4), DType::F32, &dev).unwrap();
        let err = soft_cross_entropy(&x, &t).unwrap_err().to_string();
        assert!(err.contains("[2, 5]") && err.contains("[2, 4]"), "{err}");
    }

    #[test]
    fn gelu_and_geglu_match_composition() {
        for (seed, shape) in [&[1usize][..], &[3, 7], &[5, 4099]].iter().enumerate() {
            compare(
                &[shape],
                seed as u64,
                |t| gelu_tanh(&t[0]),
                |t| reference::gelu_tanh(&t[0]),
            );
            compare(
                &[shape, shape],
                seed as u64,
                |t| geglu(&t[0], &t[1]),
                |t| reference::geglu(&t[0], &t[1]),
            );
        }
    }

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

    #[test]
    fn attention_matches_composition() {
        // (leading dims, n, m, d, e): odd sizes, more rows than one block, m != n.
        let cases: [(&[usize], usize, usize, usize, usize); 4] = [
            (&[1], 1, 1, 1, 1),
            (&[2, 3], 5, 7, 4, 3),
            (&[2], 131, 70, 16, 16),
            (&[3, 1], 64, 65, 8, 5),
        ];
        for (seed, (lead, n, m, d, e)) in cases.into_iter().enumerate() {
            let shape = |r: usize, c: usize| [lead, &[r, c]].concat();
            let (q, k, v) = (shape(n, d), shape(m, d), shape(m, e));
            let scale = 1.0 / (d as f64).sqrt();
            compare(
                &[&q, &k, &v],
                seed as u64,
                |t| attention(&t[0], &t[1], &t[2], scale, None),
                |t| reference::attention(&t[0], &t[1], &t[2], scale, None),
            );
            // A key bias per sample (the first leading dimension), padding the last key.
            let b = lead[0];
            let mut bias = vec![0f32; b * m];
            for s in 0..b {
                if m > 1 {
                    bias[s * m + m - 1] = -1e9;
                }
                bias[s * m] = 0.5 * s as f32;
            }
            let bias = Tensor::from_vec(bias, (b, 1, 1, m), &Device::Cpu).unwrap();
            compare(
                &[&q, &k, &v],
                seed as u64 + 10,
                |t| attention(&t[0], &t[1], &t[2], scale, Some(&bias)),
                |t| reference::attention(&t[0], &t[1], &t[2], scale, Some(&bias)),
            );
        }
    }

    // Random shapes, odd sizes likely, for every kernel against its composition (the
    // fixed cases above pin the corner cases; these search between them). A fixed seed,
    // so that CI runs the same 256 cases every time (3000 random ones passed).
    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig {
            cases: 256,
            rng_seed: proptest::test_runner::RngSeed::Fixed(20261216),
            ..proptest::prelude::ProptestConfig::default()
        })]

        #[test]
        fn random_shapes_match_composition(
            seed in 0u64..1000,
            lead in proptest::collection::vec(1usize..5, 1..3),
            last in 1usize..300,
            // Norms at least 3 wide: a LayerNorm of 1 or 2 elements (an RMSNorm of 1) has a
            // constant output up to sign, and its input gradient is rounding noise in any
            // f32 arithmetic (candle's composition is itself 1e-4 off f64 there).
            (rows, width) in (1usize..40, 3usize..70),
            (n, m, d, e, biased) in (1usize..140, 1usize..80, 1usize..17, 1usize..17, proptest::bool::ANY),
            (s, k) in (1usize..30, 1usize..10),
            (h, w, c, half, pad) in (1usize..9, 1usize..9, 1usize..4, 0usize..3, 0usize..3),
        ) {
            let x = [&lead[..], &[last]].concat();
            compare(&[&x], seed, |t| gelu_tanh(&t[0]), |t| reference::gelu_tanh(&t[0]));
            compare(&[&x, &x], seed, |t| geglu(&t[0], &t[1]), |t| reference::geglu(&t[0], &t[1]));
            compare(&[&x, &[last]], seed, |t| add_bias(&t[0], &t[1]), |t| t[0].broadcast_add(&t[1]));

            let (y, g) = (&[rows, width][..], &[width][..]);
            compare(&[y, g], seed, |t| rms_norm(&t[0], &t[1], 1e-6), |t| reference::rms_norm(&t[0], &t[1], 1e-6));
            compare(
                &[y, g, g],
                seed,
                |t| layer_norm(&t[0], &t[1], &t[2], 1e-6),
                |t| reference::layer_norm(&t[0], &t[1], &t[2], 1e-6),
            );

            let shape = |r: usize, c: usize| [&lead[..], &[r, c]].concat();
            let (q, kk, v) = (shape(n, d), shape(m, d), shape(m, e));
            let scale = 1.0 / (d as f64).sqrt();
            let b = lead[0];
            let bias = biased.then(|| {
                let values: Vec<f32> = (0..b * m).map(|i| ((i * 7 % 5) as f32 - 2.0) * 0.5).collect();
                let mut dims = vec![b];
                dims.extend(std::iter::repeat_n(1, lead.len()));
                dims.push(m);
                Tensor::from_vec(values, dims, &Device::Cpu).unwrap()
            });
            compare(
                &[&q, &kk, &v],
                seed,
                |t| attention(&t[0], &t[1], &t[2], scale, bias.as_ref()),
                |t| reference::attention(&t[0], &t[1], &t[2], scale, bias.as_ref()),
            );

            let (l, nb) = ([&lead[..], &[s, k]].concat(), [&lead[..], &[k]].concat());
            compare(
                &[&l, &nb],
                seed,
                |t| convex_upsample(&t[0], &t[1], 0.1),
                |t| reference::convex_upsample(&t[0], &t[1], 0.1),
            );

            let kernel = 2 * half + 1;
            let pad = pad.min(half);
            let image = [lead[0], h + kernel, w + kernel, c];
            compare(&[&image], seed, |t| im2col(&t[0], kernel, pad), |t| reference::im2col(&t[0], kernel, pad));
        }
    }

    /// Off f32 the attention falls back to the composition, whose key bias (built in f32
    /// by the model) is cast to the scores' dtype.
    #[test]
    fn attention_falls_back_with_an_f32_key_bias() {
        let dev = Device::Cpu;
        let t = |shape: &[usize], s: f64| {
            let n: usize = shape.iter().product();
            let v: Vec<f32> = (0..n).map(|i| ((i as f64 * s).sin()) as f32).collect();
            Tensor::from_vec(v, shape, &dev).unwrap()
        };
        let (q, k, v) = (t(&[2, 5, 4], 0.7), t(&[2, 6, 4], 1.3), t(&[2, 6, 3], 0.4));
        let bias = t(&[2, 1, 6], 2.1);
        let f32_out = attention(&q, &k, &v, 0.5, Some(&bias)).unwrap();
        let f64 = |x: &Tensor| x.to_dtype(DType::F64).unwrap();
        let f64_out = attention(&f64(&q), &f64(&k), &f64(&v), 0.5, Some(&bias)).unwrap();
        assert_eq!(f64_out.dtype(), DType::F64);
        assert!(rel_err(&f64_out.to_dtype(DType::F32).unwrap(), &f32_out) <= 1e-5);
    }

    #[test]
    fn bad_shapes_are_errors() {
        let dev = Device::Cpu;
        let q = Tensor::zeros((2, 3, 4), DType::F32, &dev).unwrap();
        let k = Tensor::zeros((2, 5, 3), DType::F32, &dev).unwrap();
        let e = attention(&q, &k, &k, 1.0, None).unwrap_err().to_string();
        assert!(e.contains("do not fit"), "{e}");
        let w = Tensor::zeros(3, DType::F32, &dev).unwrap();
        let e = rms_norm(&q, &w, 1e-6).unwrap_err().to_string();
        assert!(e.contains("weight"), "{e}");
        let x = Tensor::zeros((1, 2, 2, 1), DType::F32, &dev).unwrap();
        let e = im2col(&x, 5, 0).unwrap_err().to_string();
        assert!(e.contains("does not fit"), "{e}");
    }
}
