//! GELU (tanh approximation) and Gemma's GeGLU, element-wise in parallel.

use super::*;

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

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Forward {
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

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Forward {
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

/// The same functions as compositions of candle ops (which have backward passes): the
/// fallback off the CPU or outside f32, and what the tests compare the kernels with.
pub mod reference {
    use super::CResult;
    use candle_core::Tensor;

    pub fn gelu_tanh(x: &Tensor) -> CResult<Tensor> {
        x.gelu()
    }

    pub fn geglu(gate: &Tensor, up: &Tensor) -> CResult<Tensor> {
        gate.gelu()? * up
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::testing::compare;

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
}
