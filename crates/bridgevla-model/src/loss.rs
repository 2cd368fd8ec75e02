//! BridgeVLA's losses: heatmap cross-entropy against soft targets, and cross-entropy
//! for the rotation bins, the gripper and the collision flag (all weights 1).

use crate::bridgevla::ActionOutputs;
use crate::{ModelError, Result};
use candle_core::{D, Tensor};

/// Mean over maps of `-sum(target * log_softmax(logits))`; `logits` and `targets`
/// `[B, V, H, W]` (targets sum to 1 per map).
pub fn heatmap_loss(logits: &Tensor, targets: &Tensor) -> Result<Tensor> {
    if logits.dims() != targets.dims() {
        return Err(ModelError::Input(format!(
            "heatmap logits {:?} and targets {:?} differ in shape",
            logits.dims(),
            targets.dims()
        )));
    }
    let (b, v, h, w) = logits.dims4()?;
    let flat = logits.reshape((b * v, h * w))?;
    let logp = candle_nn::ops::log_softmax(&flat, D::Minus1)?;
    let ce = (logp * targets.reshape((b * v, h * w))?)?
        .sum(D::Minus1)?
        .neg()?;
    Ok(ce.mean_all()?)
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
    pub heatmap: Tensor,
    pub rotation: Tensor,
    pub gripper: Tensor,
    pub collision: Tensor,
}

/// `heatmap + rot_x + rot_y + rot_z + gripper + collision`; `heatmap` is the sum of
/// the heatmap losses of the passes.
pub fn bridgevla_loss(
    heatmap: Tensor,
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
    let total = (((&heatmap + &rotation)? + &gripper)? + &collision)?;
    Ok(Losses {
        total,
        heatmap,
        rotation,
        gripper,
        collision,
    })
}
