//! The network on one device against another (a CUDA GPU against the CPU): off the CPU
//! every fused kernel falls back to candle's composition, so this checks each of them
//! (SigLIP, Gemma, the heatmap head's upsampling, the action heads, the losses and the
//! backward pass) on a checkpoint's weights: the last hidden state, the heatmap logits
//! and every gradient of one training step. `bridgevla bench --parity` runs it.

use crate::loss::{ActionTargets, bridgevla_loss, heatmap_loss};
use crate::{BridgeVla, PaliGemmaConfig, PromptTokenizer, Result, Weights, relative_l2};
use bridgevla_geom::PixelCoord;
use candle_core::{DType, Device, Tensor};
use std::path::Path;

/// The tolerance (relative L2) of a device against the CPU: 1e-4 in f32, 1e-2 in bf16.
pub fn tolerance(dtype: DType) -> f32 {
    match dtype {
        DType::F32 => 1e-4,
        _ => 1e-2,
    }
}

/// What one device computes, moved to the CPU in f32.
pub struct Outputs {
    pub hidden: Tensor,
    pub heatmaps: Tensor,
    /// Every trained tensor's gradient, flattened into one vector in load order.
    pub gradients: Tensor,
}

/// Three views of a patterned image and the fixture's prompt.
fn inputs(dir: &Path, config: &PaliGemmaConfig, device: &Device) -> Result<(Tensor, Vec<u32>)> {
    let size = config.vision.image_size;
    let rgb: Vec<[u8; 3]> = (0..size * size)
        .map(|i| [(i % 251) as u8, (i * 7 % 253) as u8, (i * 13 % 255) as u8])
        .collect();
    let view = crate::PaliGemma::pixels_from_rgb(&rgb, size, device)?;
    // Three views with the same statistics: the image and two mirror images.
    let (mirrored, flipped) = (view.flip(&[2])?, view.flip(&[1])?);
    let pixels = Tensor::stack(&[&view, &mirrored, &flipped], 0)?.unsqueeze(0)?;
    let tokenizer = PromptTokenizer::from_file(&dir.join("tokenizer.json"), config)?;
    Ok((pixels, tokenizer.encode("open the drawer")?))
}

fn to_cpu(t: &Tensor) -> Result<Tensor> {
    Ok(t.to_device(&Device::Cpu)?.to_dtype(DType::F32)?)
}

/// The backbone's forward pass in `dtype` on the checkpoint in `dir`, and one training
/// step's gradients (the full loss: heatmaps and every action head) with the tower and
/// the embeddings frozen, as the paper freezes them (in bf16: mixed precision).
pub fn outputs(dir: &Path, device: &Device, dtype: DType) -> Result<Outputs> {
    let (inference, _) = BridgeVla::from_dir_as(dir, device, false, 0, dtype)?;
    let (pixels, prompt) = inputs(dir, inference.config(), device)?;
    let prompts = std::slice::from_ref(&prompt);
    let hidden = to_cpu(&inference.backbone().forward(&pixels, prompts)?)?;
    let heatmaps = to_cpu(inference.pass(&pixels, prompts)?.heatmaps()?)?;
    let mut config = inference.config().clone();
    config.bridgevla.freeze_vision = true;
    config.bridgevla.freeze_embeddings = true;
    let mut w = Weights::from_dir(dir, device)?
        .with_backbone_dtype(dtype)
        .with_trainable(BridgeVla::trainable(&config));
    let model = BridgeVla::load(&mut w, &config, 0)?;
    let params = w.finish()?;
    let pass = model.pass(&pixels, prompts)?;
    let maps = pass.heatmaps()?;
    let (_, views, h, wd) = maps.dims4()?;
    // Targets a third of the way across each view's middle row.
    let mut target = vec![0f32; views * h * wd];
    for v in 0..views {
        target[v * h * wd + (h / 2) * wd + wd / 3] = 1.0;
    }
    let target = Tensor::from_vec(target, maps.dims(), device)?;
    let point = PixelCoord {
        u: wd as f32 / 3.0,
        v: h as f32 / 2.0,
    };
    let rotation = [[5usize, 40, 71]];
    let actions = model.actions(&pass.tokens, &[vec![point; views]], Some(&rotation), true)?;
    let targets = ActionTargets {
        rotation: rotation.to_vec(),
        gripper: vec![1],
        collision: vec![0],
    };
    let loss = bridgevla_loss(heatmap_loss(maps, &target)?, &actions, &targets)?;
    let store = loss.total.backward()?;
    let mut flat = Vec::with_capacity(params.trainable.len());
    for (name, v) in &params.trainable {
        let g = store
            .get(v)
            .ok_or_else(|| crate::ModelError::Input(format!("{name} got no gradient")))?;
        flat.push(to_cpu(&g.flatten_all()?)?);
    }
    Ok(Outputs {
        hidden,
        heatmaps,
        gradients: Tensor::cat(&flat, 0)?,
    })
}

/// Relative L2 of `other` from `reference`: last hidden state, heatmap logits, gradients.
pub fn differences(reference: &Outputs, other: &Outputs) -> Result<[f32; 3]> {
    Ok([
        relative_l2(&reference.hidden, &other.hidden)?,
        relative_l2(&reference.heatmaps, &other.heatmaps)?,
        relative_l2(&reference.gradients, &other.gradients)?,
    ])
}
