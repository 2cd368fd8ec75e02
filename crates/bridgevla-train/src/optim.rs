//! AdamW whose state can be saved and restored (candle-nn's keeps its moments
//! private, and an interrupted run must resume with them), the learning-rate
//! schedule and gradient clipping.

use crate::{Result, TrainError};
use bridgevla_geom::WithPath;
use bridgevla_model::host::{GRAIN, chunk, cpu_slice, cpu_slice_mut, for_each_chunk, with_data};
use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, DType, InplaceOp2, Layout, Tensor, Var, bail};
use std::cell::Cell;
use std::collections::HashMap;
use std::path::Path;

/// Decoupled-weight-decay Adam over named parameters.
pub struct AdamW {
    params: Vec<(String, Var)>,
    moments: Vec<Moments>,
    /// Each parameter's learning rate as a share of the step's (1 unless scaled).
    lr_shares: Vec<f64>,
    pub step: usize,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

/// Adam's first and second moments of one parameter. For `f32` parameters on the CPU
/// they are plain vectors and an update is one fused loop, run in place on the thread
/// pool ([`HostStep`]: one pass over memory instead of a dozen tensor operations, each a
/// pass and a thread-pool dispatch); elsewhere they are tensors on the parameter's device.
enum Moments {
    Host { m: Vec<f32>, v: Vec<f32> },
    Tensors { m: Tensor, v: Tensor },
}

/// The constants of one update.
#[derive(Clone, Copy)]
struct Step {
    lr: f64,
    scale: f64,
    b1: f64,
    b2: f64,
    c1: f64,
    c2: f64,
    eps: f64,
    weight_decay: f64,
}

impl Moments {
    fn zeros(var: &Var) -> Result<Self> {
        Ok(if on_host(var) {
            let n = var.elem_count();
            Moments::Host {
                m: vec![0.0; n],
                v: vec![0.0; n],
            }
        } else {
            let t = var.as_tensor();
            Moments::Tensors {
                m: t.zeros_like()?,
                v: t.zeros_like()?,
            }
        })
    }

    /// `(m, v)` as tensors shaped like `var`.
    fn tensors(&self, var: &Var) -> Result<(Tensor, Tensor)> {
        Ok(match self {
            Moments::Host { m, v } => (
                Tensor::from_slice(m, var.shape(), var.device())?,
                Tensor::from_slice(v, var.shape(), var.device())?,
            ),
            Moments::Tensors { m, v } => (m.clone(), v.clone()),
        })
    }

    fn set(&mut self, m: &Tensor, v: &Tensor) -> Result<()> {
        match self {
            Moments::Host { m: hm, v: hv } => {
                *hm = m.flatten_all()?.to_dtype(DType::F32)?.to_vec1()?;
                *hv = v.flatten_all()?.to_dtype(DType::F32)?.to_vec1()?;
            }
            Moments::Tensors { m: tm, v: tv } => {
                *tm = m.clone();
                *tv = v.clone();
            }
        }
        Ok(())
    }

    /// Updates the moments with gradient `g` and `var` with the step.
    fn update(&mut self, var: &Var, g: &Tensor, k: Step) -> Result<()> {
        match self {
            Moments::Host { m, v } => {
                let step = HostStep {
                    moments: Cell::new(Some((m.as_mut_slice(), v.as_mut_slice()))),
                    k,
                };
                var.as_tensor().inplace_op2(&g.contiguous()?, &step)?;
            }
            Moments::Tensors { m, v } => {
                let g = (g * k.scale)?;
                let new_m = ((&*m * k.b1)? + (&g * (1.0 - k.b1))?)?;
                let new_v = ((&*v * k.b2)? + (g.sqr()? * (1.0 - k.b2))?)?;
                let update = ((&new_m / k.c1)? / ((&new_v / k.c2)?.sqrt()? + k.eps)?)?;
                let decayed = (var.as_tensor().detach() * (1.0 - k.lr * k.weight_decay))?;
                var.set(&(decayed - (update * k.lr)?)?)?;
                *m = new_m.detach();
                *v = new_v.detach();
            }
        }
        Ok(())
    }
}

/// Whether a parameter's moments live in host vectors (see [`Moments`]).
fn on_host(var: &Var) -> bool {
    var.device().is_cpu() && var.dtype() == DType::F32
}

/// One AdamW step of an `f32` CPU parameter, written into the parameter's own storage
/// (which the model's layers share) in chunks on candle's thread pool: no copies of the
/// parameter or its gradient, both cores busy.
struct HostStep<'a> {
    /// Taken by the one call of `cpu_fwd` (the trait hands it `&self`).
    moments: Cell<Option<(&'a mut [f32], &'a mut [f32])>>,
    k: Step,
}

impl InplaceOp2 for HostStep<'_> {
    fn name(&self) -> &'static str {
        "adamw-step"
    }

    fn cpu_fwd(
        &self,
        param: &mut CpuStorage,
        param_layout: &Layout,
        grad: &CpuStorage,
        grad_layout: &Layout,
    ) -> candle_core::Result<()> {
        let name = self.name();
        let p = cpu_slice_mut(param, param_layout, name)?;
        let g = cpu_slice(grad, grad_layout, name)?;
        let Some((m, v)) = self.moments.take() else {
            bail!("{name}: the moments were already used")
        };
        if g.len() != p.len() || m.len() != p.len() || v.len() != p.len() {
            bail!(
                "{name}: {} parameters, {} gradients, {} + {} moments",
                p.len(),
                g.len(),
                m.len(),
                v.len()
            )
        }
        let k = self.k;
        let f = |x: f64| x as f32;
        let (scale, b1, b2, c1, c2) = (f(k.scale), f(k.b1), f(k.b2), f(k.c1), f(k.c2));
        let (lr, eps, decay) = (f(k.lr), f(k.eps), f(1.0 - k.lr * k.weight_decay));
        for_each_chunk([p, m, v], [GRAIN; 3], |i, [p, m, v]| {
            let g = chunk(g, GRAIN, i);
            for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
                let g = g * scale;
                *m = *m * b1 + g * (1.0 - b1);
                *v = *v * b2 + g * g * (1.0 - b2);
                let update = (*m / c1) / ((*v / c2).sqrt() + eps);
                *p = *p * decay - update * lr;
            }
        });
        Ok(())
    }
}

/// The sum of the squares of an `f32` CPU tensor's elements, read where they lie. One
/// thread, in order and in `f32`, as the copy-and-loop it replaced summed them: a pass over
/// memory either way, and runs stay bit for bit those of earlier builds.
fn host_sum_of_squares(t: &Tensor) -> Result<f32> {
    Ok(with_data(t, "gradient norm", |g| {
        Ok(g.iter().map(|x| x * x).sum())
    })?)
}

impl AdamW {
    pub fn new(params: Vec<(String, Var)>, weight_decay: f64) -> Result<Self> {
        let moments = params
            .iter()
            .map(|(_, var)| Moments::zeros(var))
            .collect::<Result<_>>()?;
        Ok(Self {
            lr_shares: vec![1.0; params.len()],
            params,
            moments,
            step: 0,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay,
        })
    }

    /// Gives the parameters whose names `select` picks `share` of every step's learning
    /// rate (and so of its weight decay), as a parameter group does in PyTorch; returns
    /// how many it picked.
    pub fn share_lr(&mut self, select: impl Fn(&str) -> bool, share: f64) -> usize {
        let mut picked = 0;
        for ((name, _), lr_share) in self.params.iter().zip(&mut self.lr_shares) {
            if select(name) {
                *lr_share = share;
                picked += 1;
            }
        }
        picked
    }

    /// The global L2 norm of the gradients.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f32> {
        let mut total = 0f32;
        for (_, var) in &self.params {
            if let Some(g) = grads.get(var.as_tensor()) {
                total += if on_host(var) {
                    // One pass over the gradient where it lies, not three tensor operations.
                    host_sum_of_squares(g)?
                } else {
                    g.sqr()?
                        .sum_all()?
                        .to_dtype(DType::F32)?
                        .to_scalar::<f32>()?
                };
            }
        }
        Ok(total.sqrt())
    }

    /// One update with learning rate `lr`, gradients scaled by `scale` (clipping).
    pub fn update(&mut self, grads: &GradStore, lr: f64, scale: f64) -> Result<()> {
        self.step += 1;
        let t = self.step as i32;
        let (b1, b2) = (self.beta1, self.beta2);
        let k = Step {
            lr,
            scale,
            b1,
            b2,
            c1: 1.0 - b1.powi(t),
            c2: 1.0 - b2.powi(t),
            eps: self.eps,
            weight_decay: self.weight_decay,
        };
        let groups = self
            .params
            .iter()
            .zip(&mut self.moments)
            .zip(&self.lr_shares);
        for (((_, var), moments), &share) in groups {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let k = Step {
                lr: lr * share,
                ..k
            };
            // Detached: a gradient may carry its graph, and moments built on it would keep
            // every step's graph alive (24 GB after 40 steps of the small preset).
            moments.update(var, &g.detach(), k)?;
        }
        Ok(())
    }

    /// Writes the moments (`m.<name>`, `v.<name>`) as safetensors.
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut map = HashMap::new();
        for ((name, var), moments) in self.params.iter().zip(&self.moments) {
            let (m, v) = moments.tensors(var)?;
            map.insert(format!("m.{name}"), m);
            map.insert(format!("v.{name}"), v);
        }
        Ok(candle_core::safetensors::save(&map, path)
            .map_err(Box::new)
            .with_path(path)?)
    }

    /// Restores moments written by [`AdamW::save`] for the same parameters.
    pub fn load(&mut self, path: &Path, step: usize) -> Result<()> {
        let map = load_for(path, &self.params)?;
        for ((name, var), moments) in self.params.iter().zip(&mut self.moments) {
            let get = |prefix: &str| checked(&map, path, &format!("{prefix}.{name}"), var);
            moments.set(get("m")?, get("v")?)?;
        }
        self.step = step;
        Ok(())
    }
}

/// The safetensors file `path`, read onto the device of `params`.
pub(crate) fn load_for(path: &Path, params: &[(String, Var)]) -> Result<HashMap<String, Tensor>> {
    let device = params
        .first()
        .map(|(_, var)| var.device().clone())
        .unwrap_or(candle_core::Device::Cpu);
    Ok(candle_core::safetensors::load(path, &device)
        .map_err(Box::new)
        .with_path(path)?)
}

/// `map[key]`, of `var`'s shape; the error names the file, the key and both shapes.
pub(crate) fn checked<'a>(
    map: &'a HashMap<String, Tensor>,
    path: &Path,
    key: &str,
    var: &Var,
) -> Result<&'a Tensor> {
    let t = map
        .get(key)
        .ok_or_else(|| TrainError::Invalid(format!("{} lacks {key}", path.display())))?;
    if t.dims() != var.dims() {
        return Err(TrainError::Invalid(format!(
            "{}: {key} has shape {:?}, the parameter {:?}",
            path.display(),
            t.dims(),
            var.dims()
        )));
    }
    Ok(t)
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

    /// The fused host loop against the tensor operations (the path of other devices),
    /// over several steps with weight decay and clipping.
    #[test]
    fn fused_host_update_matches_the_tensor_ops() {
        let dev = Device::Cpu;
        let init = Tensor::randn(0f32, 1.0, (37, 5), &dev).unwrap();
        let a = Var::from_tensor(&init.copy().unwrap()).unwrap();
        let b = Var::from_tensor(&init.copy().unwrap()).unwrap();
        let mut host = AdamW::new(vec![("w".into(), a.clone())], 0.01).unwrap();
        let mut reference = AdamW::new(vec![("w".into(), b.clone())], 0.01).unwrap();
        assert!(matches!(host.moments[0], Moments::Host { .. }));
        reference.moments[0] = Moments::Tensors {
            m: init.zeros_like().unwrap(),
            v: init.zeros_like().unwrap(),
        };
        let max_diff = |x: &Tensor, y: &Tensor| bridgevla_model::max_abs_diff(x, y).unwrap();
        for _ in 0..5 {
            let target = Tensor::randn(0f32, 1.0, (37, 5), &dev).unwrap();
            let loss = |x: &Var| {
                let d = (x.as_tensor() - &target).unwrap();
                (&d * &d).unwrap().sum_all().unwrap()
            };
            let (ga, gb) = (loss(&a).backward().unwrap(), loss(&b).backward().unwrap());
            let (na, nb) = (
                host.grad_norm(&ga).unwrap(),
                reference.grad_norm(&gb).unwrap(),
            );
            assert!((na - nb).abs() <= 1e-5 * nb, "{na} vs {nb}");
            host.update(&ga, 0.05, 0.7).unwrap();
            reference.update(&gb, 0.05, 0.7).unwrap();
            // A few f32 ulps at these magnitudes (|w| < 5): the tensor ops round
            // differently (candle divides by a scalar as a multiply by its reciprocal).
            let d = max_diff(a.as_tensor(), b.as_tensor());
            assert!(d < 1e-5, "{d}");
        }
        let (hm, hv) = host.moments[0].tensors(&a).unwrap();
        let (rm, rv) = reference.moments[0].tensors(&b).unwrap();
        assert!(max_diff(&hm, &rm) < 1e-5 && max_diff(&hv, &rv) < 1e-5);
        // The parameters moved: the comparison is not between two untouched copies.
        assert!(max_diff(a.as_tensor(), &init) > 0.1);
    }

    /// Against candle-nn's AdamW (an independent implementation of the same update) over
    /// several steps with weight decay: parameters of odd sizes, one spread over several
    /// of the thread pool's chunks, a gradient in a transposed (not contiguous) layout,
    /// and a tensor sharing a parameter's storage (as the model's layers do) that sees
    /// the update.
    #[test]
    fn host_update_matches_candle_nn_adamw() {
        use candle_nn::Optimizer;
        let dev = Device::Cpu;
        let shapes: [&[usize]; 3] = [&[3, 17_001], &[7], &[13, 5]];
        let inits: Vec<Tensor> = shapes
            .iter()
            .map(|s| Tensor::randn(0f32, 1.0, *s, &dev).unwrap())
            .collect();
        let vars = |inits: &[Tensor]| -> Vec<Var> {
            inits
                .iter()
                .map(|t| Var::from_tensor(&t.copy().unwrap()).unwrap())
                .collect()
        };
        let (ours, theirs) = (vars(&inits), vars(&inits));
        let (lr, weight_decay) = (0.01, 0.05);
        let named = ours
            .iter()
            .enumerate()
            .map(|(i, v)| (format!("p{i}"), v.clone()))
            .collect();
        let mut opt = AdamW::new(named, weight_decay).unwrap();
        assert!(
            opt.moments
                .iter()
                .all(|m| matches!(m, Moments::Host { .. }))
        );
        let params = candle_nn::ParamsAdamW {
            lr,
            beta1: opt.beta1,
            beta2: opt.beta2,
            eps: opt.eps,
            weight_decay,
        };
        let mut reference = candle_nn::AdamW::new(theirs.clone(), params).unwrap();
        let alias = ours[0].as_tensor().clone();
        let targets: Vec<Tensor> = shapes
            .iter()
            .map(|s| Tensor::randn(0f32, 1.0, *s, &dev).unwrap())
            .collect();
        let loss = |vars: &[Var]| {
            let mut total = Tensor::zeros((), DType::F32, &dev).unwrap();
            for (k, (v, t)) in vars.iter().zip(&targets).enumerate() {
                let d = (v.as_tensor() - t).unwrap();
                let term = (&d * &d).unwrap().sum_all().unwrap();
                total = (total + (term * (k + 1) as f64).unwrap()).unwrap();
            }
            total
        };
        for _ in 0..6 {
            let (mut g_ours, g_theirs) = (
                loss(&ours).backward().unwrap(),
                loss(&theirs).backward().unwrap(),
            );
            // Backward passes hand back contiguous gradients; the last one is swapped for
            // the same values in a transposed layout.
            let g = g_ours.get(ours[2].as_tensor()).expect("a gradient");
            let strided = g.t().unwrap().contiguous().unwrap().t().unwrap();
            assert!(!strided.is_contiguous());
            g_ours.insert(ours[2].as_tensor(), strided);
            opt.update(&g_ours, lr, 1.0).unwrap();
            reference.step(&g_theirs).unwrap();
            for (a, b) in ours.iter().zip(&theirs) {
                let a: Vec<f32> = a.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
                let b: Vec<f32> = b.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
                for (x, y) in a.iter().zip(&b) {
                    assert!((x - y).abs() <= 1e-5 * y.abs().max(1.0), "{x} vs {y}");
                }
            }
        }
        let moved = (ours[0].as_tensor() - &inits[0]).unwrap().abs().unwrap();
        let moved = moved.max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(moved > 0.03, "{moved}");
        let seen = (&alias - ours[0].as_tensor()).unwrap().abs().unwrap();
        assert_eq!(seen.max_all().unwrap().to_scalar::<f32>().unwrap(), 0.0);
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
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("adamw.safetensors");
        opt.save(&path).unwrap();
        let y = Var::new(&[0f32], &Device::Cpu).unwrap();
        let mut back = AdamW::new(vec![("x".into(), y)], 0.0).unwrap();
        back.load(&path, opt.step).unwrap();
        let first_moment = |o: &AdamW| {
            let (m, _) = o.moments[0].tensors(&o.params[0].1).unwrap();
            m.to_vec1::<f32>().unwrap()
        };
        assert_eq!(first_moment(&back), first_moment(&opt));
        let wrong = Var::new(&[0f32, 1.0], &Device::Cpu).unwrap();
        let mut bad = AdamW::new(vec![("x".into(), wrong)], 0.0).unwrap();
        assert!(
            bad.load(&path, 1)
                .unwrap_err()
                .to_string()
                .contains("shape")
        );
    }

    #[test]
    fn a_shared_learning_rate_moves_its_parameters_by_that_share() {
        let var = |v: f32| Var::new(&[v], &Device::Cpu).unwrap();
        let (a, b) = (var(0.0), var(0.0));
        let names = ["vision_tower.w", "language_model.w"];
        let params = names
            .iter()
            .map(|n| n.to_string())
            .zip([a.clone(), b.clone()]);
        let mut opt = AdamW::new(params.collect(), 0.0).unwrap();
        assert_eq!(opt.share_lr(|n| n.starts_with("vision_tower."), 0.25), 1);
        let loss = ((a.as_tensor() - 3.0).unwrap().sqr().unwrap()
            + (b.as_tensor() - 3.0).unwrap().sqr().unwrap())
        .unwrap()
        .sum_all()
        .unwrap();
        opt.update(&loss.backward().unwrap(), 0.1, 1.0).unwrap();
        // The first Adam step moves each by its learning rate times sign(g).
        let moved = |x: &Var| x.as_tensor().to_vec1::<f32>().unwrap()[0];
        assert!((moved(&a) - 0.025).abs() < 1e-6, "{}", moved(&a));
        assert!((moved(&b) - 0.1).abs() < 1e-6, "{}", moved(&b));
    }
}
