//! Blocked bidirectional attention: one block of query rows' scores at a time, recomputed
//! in the backward pass.

use super::*;

/// Query rows per attention block.
const ATTENTION_BLOCK: usize = 64;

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

impl TernaryOp for Attention {
    fn name(&self) -> &'static str {
        "bridgevla-attention"
    }

    fn fwd(&self, [(q, lq), (k, lk), (v, lv)]: [(&[f32], &Layout); 3]) -> Forward {
        let (g, n, m, d, e) = attention_dims(lq.dims(), lk.dims(), lv.dims())?;
        self.check_bias(g, m)?;
        let mut out = vec![0f32; g * n * e];
        if n > 0 && e > 0 {
            for_each_row_block(&mut out, (g, n, e), ATTENTION_BLOCK, |gi, r0, ob| {
                let rows = ob.len() / e;
                let qb = &q[(gi * n + r0) * d..(gi * n + r0 + rows) * d];
                let kg = &k[gi * m * d..(gi + 1) * m * d];
                let vg = &v[gi * m * e..(gi + 1) * m * e];
                let mut p = vec![0f32; rows * m];
                self.probabilities(&mut p, qb, kg, gi, (rows, m, d));
                let (p, vg) = (Mat::rows(&p, m), Mat::rows(vg, e));
                matmul_into(ob, (rows, e, m), p, vg, 1.0, false);
            });
        }
        let mut shape = lq.dims().to_vec();
        if let Some(last) = shape.last_mut() {
            *last = e;
        }
        Ok((CpuStorage::F32(out), Shape::from(shape)))
    }

    fn bwd(&self, [q, k, v]: [&Tensor; 3], grad: &Tensor) -> CResult<[Vec<f32>; 3]> {
        let dims = attention_dims(q.dims(), k.dims(), v.dims())?;
        let name = self.name();
        with_data(q, name, |q| {
            with_data3(k, v, grad, name, |k, v, go| {
                Ok(self.gradients(q, k, v, go, dims))
            })
        })
    }
}

impl Attention {
    /// Flash-style backward: per head, per block of query rows, recompute the
    /// probabilities, then `dV += P^T dO`, `dS = P (dO V^T - rowsum(P dO V^T))`,
    /// `dQ = scale dS K`, `dK += scale dS^T Q`.
    fn gradients(
        &self,
        q: &[f32],
        k: &[f32],
        v: &[f32],
        go: &[f32],
        (g, n, m, d, e): (usize, usize, usize, usize, usize),
    ) -> [Vec<f32>; 3] {
        let mut dq = vec![0f32; g * n * d];
        let mut dk = vec![0f32; g * m * d];
        let mut dv = vec![0f32; g * m * e];
        if n == 0 || d == 0 {
            return [dq, dk, dv];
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
                let (pt, gor) = (Mat::transposed(p, m), Mat::rows(gob, e));
                matmul_into(dv, (m, e, rows), pt, gor, 1.0, true);
                let vt = Mat::transposed(vg, e);
                matmul_into(dp, (rows, m, e), gor, vt, 1.0, false);
                for (ds, pr) in dp.chunks_mut(m).zip(p.chunks(m)) {
                    let dot: f32 = ds.iter().zip(pr).map(|(a, b)| a * b).sum();
                    ds.iter_mut()
                        .zip(pr)
                        .for_each(|(s, &pv)| *s = pv * (*s - dot));
                }
                let dqb = &mut dq[r0 * d..(r0 + rows) * d];
                let (ds, kr) = (Mat::rows(dp, m), Mat::rows(kg, d));
                matmul_into(dqb, (rows, d, m), ds, kr, self.scale, false);
                let (dst, qr) = (Mat::transposed(dp, m), Mat::rows(qb, d));
                matmul_into(dk, (m, d, rows), dst, qr, self.scale, true);
            }
        });
        [dq, dk, dv]
    }
}

/// One attention call's operands: `q [.., n, d]`, `k [.., m, d]`, `v [.., m, e]`, the
/// score scale and an optional per-key bias (see [`attention`]).
#[derive(Clone, Copy, Debug)]
pub struct AttentionInputs<'a> {
    pub q: &'a Tensor,
    pub k: &'a Tensor,
    pub v: &'a Tensor,
    pub scale: f64,
    pub key_bias: Option<&'a Tensor>,
}

impl<'a> AttentionInputs<'a> {
    /// Attention of `q` over `k`/`v` with scores scaled by `scale` and no key bias.
    pub fn new(q: &'a Tensor, k: &'a Tensor, v: &'a Tensor, scale: f64) -> Self {
        Self {
            q,
            k,
            v,
            scale,
            key_bias: None,
        }
    }

    /// The same call with `key_bias [B, m]` added to the scores.
    pub fn with_key_bias(self, key_bias: Option<&'a Tensor>) -> Self {
        Self { key_bias, ..self }
    }
}

/// Bidirectional scaled dot-product attention: `q [.., n, d]`, `k [.., m, d]`,
/// `v [.., m, e]` -> `[.., n, e]`. `key_bias [B, m]` or `[B, 1, 1, m]` (e.g. a large negative value on
/// padding keys) is added to the scores of every query of the `G / B` consecutive
/// leading entries that belong to sample `b`.
pub fn attention(inputs: AttentionInputs) -> CResult<Tensor> {
    let (q, k, v, key_bias) = (inputs.q, inputs.k, inputs.v, inputs.key_bias);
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
            scale: inputs.scale as f32,
            bias,
            group,
        };
        q.contiguous()?
            .apply_op3(&k.contiguous()?, &v.contiguous()?, Ternary(op))
    } else {
        reference::attention(inputs)
    }
}

/// The same functions as compositions of candle ops (which have backward passes): the
/// fallback off the CPU or outside f32, and what the tests compare the kernels with.
pub mod reference {
    use super::{AttentionInputs, CResult};
    use candle_core::{D, Tensor};

    /// The composition [`super::attention`] computes, `key_bias [B, m]` included.
    pub fn attention(inputs: AttentionInputs) -> CResult<Tensor> {
        let (q, k, v, scale) = (inputs.q, inputs.k, inputs.v, inputs.scale);
        let key_bias = inputs.key_bias;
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
        // The softmax in f32 whatever the inputs' type, as transformers' eager attention.
        let probs = candle_nn::ops::softmax(&scores.to_dtype(candle_core::DType::F32)?, D::Minus1)?;
        probs.to_dtype(v.dtype())?.matmul(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::testing::{compare, rel_err};
    use candle_core::{DType, Device};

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
                |t| attention(AttentionInputs::new(&t[0], &t[1], &t[2], scale)),
                |t| reference::attention(AttentionInputs::new(&t[0], &t[1], &t[2], scale)),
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
                |t| {
                    attention(
                        AttentionInputs::new(&t[0], &t[1], &t[2], scale).with_key_bias(Some(&bias)),
                    )
                },
                |t| {
                    reference::attention(
                        AttentionInputs::new(&t[0], &t[1], &t[2], scale).with_key_bias(Some(&bias)),
                    )
                },
            );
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
        let f32_out =
            attention(AttentionInputs::new(&q, &k, &v, 0.5).with_key_bias(Some(&bias))).unwrap();
        let f64 = |x: &Tensor| x.to_dtype(DType::F64).unwrap();
        let (q64, k64, v64) = (f64(&q), f64(&k), f64(&v));
        let f64_out =
            attention(AttentionInputs::new(&q64, &k64, &v64, 0.5).with_key_bias(Some(&bias)))
                .unwrap();
        assert_eq!(f64_out.dtype(), DType::F64);
        assert!(rel_err(&f64_out.to_dtype(DType::F32).unwrap(), &f32_out) <= 1e-5);
    }
}
