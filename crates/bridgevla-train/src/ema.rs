//! An exponential moving average of the trainable weights (`train --ema DECAY`), the
//! average that a policy is then evaluated and served with. A checkpoint's
//! `model.safetensors` holds the average (so `eval`, `serve` and `--init` read it
//! unchanged); [`TRAINING_WEIGHTS`] beside it holds the weights the optimiser moves,
//! which `--resume` continues from.

use crate::optim::{checked, load_for};
use crate::{Result, TrainError};
use candle_core::{Tensor, Var};
use std::path::Path;

/// The checkpoint file of the optimiser's own weights in a run with an average.
pub const TRAINING_WEIGHTS: &str = "training_weights.safetensors";

/// The average of each trainable parameter, in the order of `LoadedParams::trainable`.
pub(crate) struct Ema {
    decay: f64,
    average: Vec<Tensor>,
}

impl Ema {
    /// An average that starts at the parameters' current values.
    pub(crate) fn new(decay: f64, params: &[(String, Var)]) -> Result<Self> {
        let average = params
            .iter()
            .map(|(_, var)| var.as_tensor().detach().copy())
            .collect::<candle_core::Result<_>>()?;
        Ok(Self { decay, average })
    }

    /// The decay after `updates` updates: `decay`, held down to `(1 + n) / (10 + n)`
    /// early on, so that the starting weights fade within the first steps instead of
    /// weighing on the average for `1 / (1 - decay)` of them.
    pub(crate) fn decay_after(&self, updates: usize) -> f64 {
        self.decay.min((1 + updates) as f64 / (10 + updates) as f64)
    }

    /// Folds the parameters' values into the average after the optimiser's update of
    /// step `step` (0 for the first), at [`Ema::decay_after`]`(step)`.
    pub(crate) fn update(&mut self, params: &[(String, Var)], step: usize) -> Result<()> {
        let d = self.decay_after(step);
        for (average, (_, var)) in self.average.iter_mut().zip(params) {
            let now = var.as_tensor().detach();
            *average = (average.affine(d, 0.0)? + now.affine(1.0 - d, 0.0)?)?;
        }
        Ok(())
    }

    /// Runs `f` with the average in the parameters' place, then puts the optimiser's
    /// weights back (also when `f` fails).
    pub(crate) fn with_average<T>(
        &self,
        params: &[(String, Var)],
        f: impl FnOnce() -> Result<T>,
    ) -> Result<T> {
        let training = params
            .iter()
            .map(|(_, var)| var.as_tensor().detach().copy())
            .collect::<candle_core::Result<Vec<_>>>()?;
        set_all(params, &self.average)?;
        let out = f();
        set_all(params, &training)?;
        out
    }
}

fn set_all(params: &[(String, Var)], values: &[Tensor]) -> Result<()> {
    for ((_, var), value) in params.iter().zip(values) {
        var.set(value)?;
    }
    Ok(())
}

/// Sets every trainable parameter from `path` (written by `LoadedParams::save`), naming
/// a missing file, a missing tensor or a shape that differs.
pub(crate) fn load_training_weights(path: &Path, params: &[(String, Var)]) -> Result<()> {
    if !path.is_file() {
        return Err(TrainError::Invalid(format!(
            "{} is missing: a run with --ema keeps the optimiser's weights there",
            path.display()
        )));
    }
    let map = load_for(path, params)?;
    for (name, var) in params {
        let t = checked(&map, path, name, var)?;
        var.set(&t.to_dtype(var.dtype())?)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn params(values: &[f32]) -> Vec<(String, Var)> {
        vec![(
            "w".to_string(),
            Var::from_slice(values, values.len(), &Device::Cpu).unwrap(),
        )]
    }

    fn values(params: &[(String, Var)]) -> Vec<f32> {
        params[0].1.as_tensor().to_vec1().unwrap()
    }

    #[test]
    fn the_average_follows_the_weights_at_the_ramped_decay() {
        let p = params(&[0.0, 10.0]);
        let mut ema = Ema::new(0.99, &p).unwrap();
        assert_eq!(ema.decay_after(0), 0.1);
        assert_eq!(ema.decay_after(10_000), 0.99);
        p[0].1
            .set(&Tensor::new(&[1.0f32, 0.0], &Device::Cpu).unwrap())
            .unwrap();
        ema.update(&p, 0).unwrap();
        // 0.1 of the old average, 0.9 of the new weights.
        let got: Vec<f32> = ema.average[0].to_vec1().unwrap();
        assert!(
            (got[0] - 0.9).abs() < 1e-6 && (got[1] - 1.0).abs() < 1e-6,
            "{got:?}"
        );
        ema.update(&p, 10_000).unwrap();
        let got: Vec<f32> = ema.average[0].to_vec1().unwrap();
        assert!(
            (got[0] - 0.901).abs() < 1e-6 && (got[1] - 0.99).abs() < 1e-6,
            "{got:?}"
        );
    }

    #[test]
    fn the_average_stands_in_only_while_asked_for() {
        let p = params(&[1.0, 2.0]);
        let ema = Ema::new(0.9, &p).unwrap();
        p[0].1
            .set(&Tensor::new(&[5.0f32, 6.0], &Device::Cpu).unwrap())
            .unwrap();
        let seen = ema.with_average(&p, || Ok(values(&p))).unwrap();
        assert_eq!(seen, [1.0, 2.0]);
        assert_eq!(values(&p), [5.0, 6.0]);
        let failed: Result<()> = ema.with_average(&p, || Err(TrainError::Invalid("no".into())));
        assert!(failed.is_err());
        assert_eq!(values(&p), [5.0, 6.0], "restored after a failure too");
    }

    #[test]
    fn training_weights_that_do_not_fit_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(TRAINING_WEIGHTS);
        let p = params(&[1.0, 2.0]);
        let err = load_training_weights(&path, &p).unwrap_err().to_string();
        assert!(err.contains("is missing"), "{err}");
        let other = std::collections::HashMap::from([(
            "w".to_string(),
            Tensor::new(&[1.0f32, 2.0, 3.0], &Device::Cpu).unwrap(),
        )]);
        candle_core::safetensors::save(&other, &path).unwrap();
        let err = load_training_weights(&path, &p).unwrap_err().to_string();
        assert!(err.contains("has shape [3]"), "{err}");
        let renamed = params(&[1.0, 2.0]);
        let renamed = vec![("v".to_string(), renamed[0].1.clone())];
        let err = load_training_weights(&path, &renamed)
            .unwrap_err()
            .to_string();
        assert!(err.contains("lacks v"), "{err}");
    }
}
