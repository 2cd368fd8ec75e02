//! BridgeVLA's losses: heatmap cross-entropy against soft targets (or, for the
//! regression ablation, the position's mean squared error), and cross-entropy for the
//! rotation bins, the gripper and the collision flag (all weights 1).

use crate::bridgevla::ActionOutputs;
use crate::{ModelError, Result};
use candle_core::{D, Tensor};

/// An error naming both shapes unless `output` (called `what`) and `targets` agree.
fn same_shape(what: &str, output: &Tensor, targets: &Tensor) -> Result<()> {
    if output.dims() == targets.dims() {
        return Ok(());
    }
    Err(ModelError::Input(format!(
        "{what} {:?} and targets {:?} differ in shape",
        output.dims(),
        targets.dims()
    )))
}

/// Mean over maps of `-sum(target * log_softmax(logits))`; `logits` and `targets`
/// `[B, V, H, W]` (targets sum to 1 per map).
pub fn heatmap_loss(logits: &Tensor, targets: &Tensor) -> Result<Tensor> {
    same_shape("heatmap logits", logits, targets)?;
    let (b, v, h, w) = logits.dims4()?;
    let ce = crate::kernels::soft_cross_entropy(
        &logits.reshape((b * v, h * w))?,
        &targets.reshape((b * v, h * w))?,
    )?;
    Ok(ce.mean_all()?)
}

/// Mean squared error of regressed positions `[B, 3]` against `targets [B, 3]`.
pub fn position_loss(predicted: &Tensor, targets: &Tensor) -> Result<Tensor> {
    same_shape("predicted positions", predicted, targets)?;
    Ok((predicted - targets)?.sqr()?.mean_all()?)
}

fn class_loss(logits: &Tensor, labels: &[u32]) -> Result<Tensor> {
    let classes = logits.dim(D::Minus1)? as u32;
    if let Some(bad) = labels.iter().find(|&&l| l >= classes) {
        return Err(ModelError::Input(format!(
            "label {bad} outside {classes} classes"
        )));
    }
    let labels = Tensor::new(labels, logits.device())?;
    Ok(candle_nn::loss::cross_entropy(logits, &labels)?)
}

/// Ground truth for the action heads.
#[derive(Debug, Clone)]
pub struct ActionTargets {
    pub rotation: Vec<[usize; 3]>,
    /// 1 = open.
    pub gripper: Vec<u32>,
    /// 1 = ignore collisions.
    pub collision: Vec<u32>,
}

/// The loss terms, each a scalar tensor.
#[derive(Debug, Clone)]
pub struct Losses {
    pub total: Tensor,
    /// The translation loss (heatmaps, or the regression's MSE).
    pub translation: Tensor,
    pub rotation: Tensor,
    pub gripper: Tensor,
    pub collision: Tensor,
}

/// `translation + rot_x + rot_y + rot_z + gripper + collision`; `translation` is the
/// sum of the passes' translation losses.
pub fn bridgevla_loss(
    translation: Tensor,
    actions: &ActionOutputs,
    targets: &ActionTargets,
) -> Result<Losses> {
    let mut rotation: Option<Tensor> = None;
    for axis in 0..3 {
        let labels: Vec<u32> = targets.rotation.iter().map(|r| r[axis] as u32).collect();
        let l = class_loss(&actions.rotation[axis], &labels)?;
        rotation = Some(match rotation {
            Some(r) => (r + l)?,
            None => l,
        });
    }
    let rotation = rotation.ok_or_else(|| ModelError::Input("no rotation axes".into()))?;
    let gripper = class_loss(&actions.gripper, &targets.gripper)?;
    let collision = class_loss(&actions.collision, &targets.collision)?;
    let total = (((&translation + &rotation)? + &gripper)? + &collision)?;
    Ok(Losses {
        total,
        translation,
        rotation,
        gripper,
        collision,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn position_loss_is_the_mean_squared_error() {
        let d = Device::Cpu;
        let p = Tensor::new(&[[0.5f32, -0.5, 0.0], [1.0, 0.0, 0.0]], &d).unwrap();
        let t = Tensor::new(&[[0.0f32, 0.0, 0.0], [0.0, 0.0, 2.0]], &d).unwrap();
        let l = position_loss(&p, &t).unwrap().to_scalar::<f32>().unwrap();
        // (0.25 + 0.25 + 0 + 1 + 0 + 4) / 6
        assert!((l - 5.5 / 6.0).abs() < 1e-6, "{l}");
        let e = position_loss(&p, &t.narrow(1, 0, 2).unwrap())
            .unwrap_err()
            .to_string();
        assert!(e.contains("differ in shape"), "{e}");
    }
}
