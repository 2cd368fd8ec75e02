//! Differentiable building blocks, composed from candle ops that have backward passes.

use crate::{Result, kernels};
use candle_core::{DType, Tensor};

/// The largest element-wise `|a - b|` of two tensors of one shape: how far two
/// implementations (or two runs) of the same computation disagree.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    Ok((a - b)?
        .abs()?
        .max_all()?
        .to_dtype(DType::F32)?
        .to_scalar()?)
}

/// `||a - b|| / ||a||` over all elements, in f32 (`b` may be of another float type): how
/// far a lower-precision run of a computation is from the reference one.
pub fn relative_l2(a: &Tensor, b: &Tensor) -> Result<f32> {
    let a = a.to_dtype(DType::F32)?;
    let b = b.to_dtype(DType::F32)?;
    let norm = |t: &Tensor| -> Result<f32> { Ok(t.sqr()?.sum_all()?.sqrt()?.to_scalar()?) };
    Ok(norm(&(&a - &b)?)? / norm(&a)?)
}

/// `y = x W^T + b` with `W` of shape `[out, in]` (PyTorch's layout).
#[derive(Debug, Clone)]
pub struct Linear {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
}

impl Linear {
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (&last, lead) = x
            .dims()
            .split_last()
            .ok_or_else(|| crate::ModelError::Input("a linear layer got a scalar".into()))?;
        let rows = lead.iter().product::<usize>();
        let y = x.reshape((rows, last))?.matmul(&self.weight.t()?)?;
        let y = match &self.bias {
            Some(b) => kernels::add_bias(&y, b)?,
            None => y,
        };
        let mut out = lead.to_vec();
        out.push(self.weight.dim(0)?);
        Ok(y.reshape(out)?)
    }
}

/// LayerNorm over the last dimension (SigLIP's).
#[derive(Debug, Clone)]
pub struct LayerNorm {
    pub weight: Tensor,
    pub bias: Tensor,
    pub eps: f64,
}

impl LayerNorm {
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(kernels::layer_norm(x, &self.weight, &self.bias, self.eps)?)
    }
}

/// Gemma's RMSNorm: `x / rms(x) * (1 + w)`, computed in f32.
#[derive(Debug, Clone)]
pub struct RmsNorm {
    pub weight: Tensor,
    pub eps: f64,
}

impl RmsNorm {
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dtype = x.dtype();
        let x = x.to_dtype(DType::F32)?;
        let weight = self.weight.to_dtype(DType::F32)?;
        Ok(kernels::rms_norm(&x, &weight, self.eps)?.to_dtype(dtype)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn layer_norm_and_rms_norm_values() {
        let dev = Device::Cpu;
        let x = Tensor::new(&[[1f32, 2.0, 3.0, 4.0]], &dev).unwrap();
        let ln = LayerNorm {
            weight: Tensor::ones(4, DType::F32, &dev).unwrap(),
            bias: Tensor::zeros(4, DType::F32, &dev).unwrap(),
            eps: 0.0,
        };
        let values = |y: Tensor| -> Vec<f32> { y.flatten_all().unwrap().to_vec1().unwrap() };
        let y = values(ln.forward(&x).unwrap());
        let s = 1.25f32.sqrt();
        for (a, b) in y.iter().zip([-1.5 / s, -0.5 / s, 0.5 / s, 1.5 / s]) {
            assert!((a - b).abs() < 1e-6);
        }
        let rms = RmsNorm {
            weight: Tensor::zeros(4, DType::F32, &dev).unwrap(),
            eps: 0.0,
        };
        let y = values(rms.forward(&x).unwrap());
        let r = 7.5f32.sqrt();
        assert!((y[3] - 4.0 / r).abs() < 1e-6);
    }

    #[test]
    fn gradients_flow_through_all_blocks() {
        let dev = Device::Cpu;
        let w = Var::randn(0f32, 1.0, (3, 4), &dev).unwrap();
        let g = Var::randn(0f32, 1.0, 3, &dev).unwrap();
        let lin = Linear {
            weight: w.as_tensor().clone(),
            bias: None,
        };
        let rms = RmsNorm {
            weight: g.as_tensor().clone(),
            eps: 1e-6,
        };
        let x = Tensor::randn(0f32, 1.0, (2, 5, 4), &dev).unwrap();
        let h = rms.forward(&lin.forward(&x).unwrap()).unwrap();
        let a = kernels::attention(kernels::AttentionInputs::new(&h, &h, &h, 0.5)).unwrap();
        let loss = a.sqr().unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        for v in [&w, &g] {
            let gr = grads.get(v.as_tensor()).expect("gradient");
            let norm: f32 = gr.sqr().unwrap().sum_all().unwrap().to_scalar().unwrap();
            assert!(norm > 0.0);
        }
    }
}
