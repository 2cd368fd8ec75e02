//! AdamW whose state can be saved and restored (candle-nn's keeps its moments
//! private, and an interrupted run must resume with them), the learning-rate
//! schedule and gradient clipping.

use crate::{Result, TrainError};
use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};
use std::collections::HashMap;
use std::path::Path;

/// Decoupled-weight-decay Adam over named parameters.
pub struct AdamW {
    params: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    pub step: usize,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl AdamW {
    pub fn new(params: Vec<(String, Var)>, weight_decay: f64) -> Result<Self> {
        let zeros = |v: &Var| v.as_tensor().zeros_like();
        let m = params
            .iter()
            .map(|(_, v)| zeros(v))
            .collect::<std::result::Result<_, _>>()?;
        let v = params
            .iter()
            .map(|(_, v)| zeros(v))
            .collect::<std::result::Result<_, _>>()?;
        Ok(Self {
            params,
            m,
            v,
            step: 0,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay,
        })
    }

    /// The global L2 norm of the gradients.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f32> {
        let mut total = 0f32;
        for (_, var) in &self.params {
            if let Some(g) = grads.get(var.as_tensor()) {
                total += g
                    .sqr()?
                    .sum_all()?
                    .to_dtype(DType::F32)?
                    .to_scalar::<f32>()?;
            }
        }
        Ok(total.sqrt())
    }

    /// One update with learning rate `lr`, gradients scaled by `scale` (clipping).
    pub fn update(&mut self, grads: &GradStore, lr: f64, scale: f64) -> Result<()> {
        self.step += 1;
        let t = self.step as i32;
        let (b1, b2) = (self.beta1, self.beta2);
        let c1 = 1.0 - b1.powi(t);
        let c2 = 1.0 - b2.powi(t);
        for (i, (_, var)) in self.params.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            // Detached: a gradient may carry its graph, and moments built on it would keep
            // every step's graph alive (24 GB after 40 steps of the small preset).
            let g = (g.detach() * scale)?;
            let m = ((&self.m[i] * b1)? + (&g * (1.0 - b1))?)?;
            let v = ((&self.v[i] * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let update = ((&m / c1)? / ((&v / c2)?.sqrt()? + self.eps)?)?;
            let decayed = (var.as_tensor().detach() * (1.0 - lr * self.weight_decay))?;
            var.set(&(decayed - (update * lr)?)?)?;
            self.m[i] = m.detach();
            self.v[i] = v.detach();
        }
        Ok(())
    }

    /// Writes the moments (`m.<name>`, `v.<name>`) as safetensors.
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut map = HashMap::new();
        for (i, (name, _)) in self.params.iter().enumerate() {
            map.insert(format!("m.{name}"), self.m[i].clone());
            map.insert(format!("v.{name}"), self.v[i].clone());
        }
        candle_core::safetensors::save(&map, path).map_err(|e| TrainError::io(path, e))
    }

    /// Restores moments written by [`AdamW::save`] for the same parameters.
    pub fn load(&mut self, path: &Path, step: usize) -> Result<()> {
        let device = self
            .m
            .first()
            .map(|t| t.device().clone())
            .unwrap_or(candle_core::Device::Cpu);
        let map =
            candle_core::safetensors::load(path, &device).map_err(|e| TrainError::io(path, e))?;
        for (i, (name, var)) in self.params.iter().enumerate() {
            for (prefix, slot) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                let key = format!("{prefix}.{name}");
                let t = map.get(&key).ok_or_else(|| {
                    TrainError::Invalid(format!("{}: optimiser state lacks {key}", path.display()))
                })?;
                if t.dims() != var.dims() {
                    return Err(TrainError::Invalid(format!(
                        "{}: {key} has shape {:?}, the parameter {:?}",
                        path.display(),
                        t.dims(),
                        var.dims()
                    )));
                }
                *slot = t.clone();
            }
        }
        self.step = step;
        Ok(())
    }
}

/// Linear warmup to `peak` over `warmup` steps, then cosine decay to 10 % of it.
pub fn learning_rate(step: usize, total: usize, warmup: usize, peak: f64) -> f64 {
    if step < warmup {
        return peak * (step + 1) as f64 / warmup as f64;
    }
    let span = total.saturating_sub(warmup).max(1) as f64;
    let progress = ((step - warmup) as f64 / span).min(1.0);
    let floor = 0.1 * peak;
    floor + (peak - floor) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn schedule_warms_up_then_decays() {
        assert!((learning_rate(0, 100, 10, 1.0) - 0.1).abs() < 1e-9);
        assert!((learning_rate(9, 100, 10, 1.0) - 1.0).abs() < 1e-9);
        assert!(learning_rate(50, 100, 10, 1.0) < 1.0);
        assert!((learning_rate(100, 100, 10, 1.0) - 0.1).abs() < 1e-9);
    }

    /// Minimises (x - 3)^2 and matches a hand-written Adam step.
    #[test]
    fn adamw_minimises_and_round_trips() {
        let x = Var::new(&[0f32], &Device::Cpu).unwrap();
        let mut opt = AdamW::new(vec![("x".into(), x.clone())], 0.0).unwrap();
        let loss = |x: &Var| {
            (x.as_tensor() - 3.0)
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
        };
        let g = loss(&x).backward().unwrap();
        opt.update(&g, 0.1, 1.0).unwrap();
        // First Adam step moves by lr * sign(g).
        let v: Vec<f32> = x.as_tensor().to_vec1().unwrap();
        assert!((v[0] - 0.1).abs() < 1e-5, "{v:?}");
        for _ in 0..300 {
            let g = loss(&x).backward().unwrap();
            opt.update(&g, 0.1, 1.0).unwrap();
        }
        let v: Vec<f32> = x.as_tensor().to_vec1().unwrap();
        assert!((v[0] - 3.0).abs() < 0.05, "{v:?}");
        let path = std::env::temp_dir().join(format!(
            "bridgevla-adamw-{}.safetensors",
            std::process::id()
        ));
        opt.save(&path).unwrap();
        let y = Var::new(&[0f32], &Device::Cpu).unwrap();
        let mut back = AdamW::new(vec![("x".into(), y)], 0.0).unwrap();
        back.load(&path, opt.step).unwrap();
        assert_eq!(
            back.m[0].to_vec1::<f32>().unwrap(),
            opt.m[0].to_vec1::<f32>().unwrap()
        );
        let wrong = Var::new(&[0f32, 1.0], &Device::Cpu).unwrap();
        let mut bad = AdamW::new(vec![("x".into(), wrong)], 0.0).unwrap();
        assert!(
            bad.load(&path, 1)
                .unwrap_err()
                .to_string()
                .contains("shape")
        );
        std::fs::remove_file(&path).ok();
    }
}
