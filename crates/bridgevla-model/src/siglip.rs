//! The SigLIP vision tower: patch embedding, learned position embeddings, pre-LN
//! transformer encoder, final LayerNorm. Names as transformers' `SiglipVisionModel`.

use crate::kernels::{AttentionInputs, attention};
use crate::nn::{LayerNorm, Linear};
use crate::{Result, VisionConfig, Weights};
use candle_core::{DType, Tensor};

#[derive(Debug, Clone)]
struct EncoderLayer {
    layer_norm1: LayerNorm,
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    out_proj: Linear,
    layer_norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

/// SigLIP's vision transformer.
#[derive(Debug, Clone)]
pub struct SiglipVision {
    config: VisionConfig,
    patch_weight: Tensor,
    patch_bias: Tensor,
    position_embedding: Tensor,
    layers: Vec<EncoderLayer>,
    post_layernorm: LayerNorm,
}

pub(crate) fn linear(w: &mut Weights, prefix: &str, out: usize, inp: usize) -> Result<Linear> {
    Ok(Linear {
        weight: w.take(&format!("{prefix}.weight"), &[out, inp])?,
        bias: Some(w.take(&format!("{prefix}.bias"), &[out])?),
    })
}

pub(crate) fn layer_norm(w: &mut Weights, prefix: &str, dim: usize, eps: f64) -> Result<LayerNorm> {
    Ok(LayerNorm {
        weight: w.take(&format!("{prefix}.weight"), &[dim])?,
        bias: w.take(&format!("{prefix}.bias"), &[dim])?,
        eps,
    })
}

impl SiglipVision {
    /// What the names of the vision tower's weights start with (in the checkpoint's
    /// canonical naming).
    pub const PREFIX: &str = "vision_tower.";

    /// Loads the tower from `vision_tower.*` tensors.
    pub fn load(w: &mut Weights, config: &VisionConfig) -> Result<Self> {
        let d = config.hidden_size;
        let p = config.patch_size;
        let eps = config.layer_norm_eps;
        let patch_weight = w.take(
            "vision_tower.embeddings.patch_embedding.weight",
            &[d, config.num_channels, p, p],
        )?;
        let patch_bias = w.take("vision_tower.embeddings.patch_embedding.bias", &[d])?;
        let position_embedding = w.take(
            "vision_tower.embeddings.position_embedding.weight",
            &[config.num_patches(), d],
        )?;
        let mut layers = Vec::with_capacity(config.num_hidden_layers);
        for i in 0..config.num_hidden_layers {
            let pre = format!("vision_tower.encoder.layers.{i}");
            let m = config.intermediate_size;
            layers.push(EncoderLayer {
                layer_norm1: layer_norm(w, &format!("{pre}.layer_norm1"), d, eps)?,
                q_proj: linear(w, &format!("{pre}.self_attn.q_proj"), d, d)?,
                k_proj: linear(w, &format!("{pre}.self_attn.k_proj"), d, d)?,
                v_proj: linear(w, &format!("{pre}.self_attn.v_proj"), d, d)?,
                out_proj: linear(w, &format!("{pre}.self_attn.out_proj"), d, d)?,
                layer_norm2: layer_norm(w, &format!("{pre}.layer_norm2"), d, eps)?,
                fc1: linear(w, &format!("{pre}.mlp.fc1"), m, d)?,
                fc2: linear(w, &format!("{pre}.mlp.fc2"), d, m)?,
            });
        }
        let post_layernorm = layer_norm(w, "vision_tower.post_layernorm", d, eps)?;
        Ok(Self {
            config: config.clone(),
            patch_weight,
            patch_bias,
            position_embedding,
            layers,
            post_layernorm,
        })
    }

    /// The type its weights and activations are in.
    pub fn dtype(&self) -> DType {
        self.patch_weight.dtype()
    }

    /// `pixels [B, C, H, W]` (normalised to [-1, 1]) -> tokens `[B, num_patches, hidden]`
    /// in [`SiglipVision::dtype`].
    pub fn forward(&self, pixels: &Tensor) -> Result<Tensor> {
        let c = &self.config;
        let (b, _, _, _) = pixels.dims4()?;
        let pixels = pixels.to_dtype(self.dtype())?;
        // The stride-p, p x p patch convolution as a matmul over flattened patches
        // (same values; candle's convolution backward is slow on the CPU).
        let (g, p, ch) = (c.grid(), c.patch_size, c.num_channels);
        let patches = pixels
            .reshape((b, ch, g, p, g, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .reshape((b * g * g, ch * p * p))?;
        let w = self.patch_weight.reshape((c.hidden_size, ch * p * p))?;
        let x = crate::kernels::add_bias(&patches.matmul(&w.t()?)?, &self.patch_bias)?;
        // Row-major over the patch grid, as the convolution's flattened output.
        let x = x.reshape((b, g * g, c.hidden_size))?;
        let mut x = crate::kernels::add_bias(&x, &self.position_embedding)?;
        let heads = c.num_attention_heads;
        let hd = c.head_dim();
        let n = c.num_patches();
        let scale = 1.0 / (hd as f64).sqrt();
        let split = |t: Tensor| -> Result<Tensor> {
            Ok(t.reshape((b, n, heads, hd))?
                .transpose(1, 2)?
                .contiguous()?)
        };
        for layer in &self.layers {
            let h = layer.layer_norm1.forward(&x)?;
            let q = split(layer.q_proj.forward(&h)?)?;
            let k = split(layer.k_proj.forward(&h)?)?;
            let v = split(layer.v_proj.forward(&h)?)?;
            let a = attention(AttentionInputs::new(&q, &k, &v, scale))?
                .transpose(1, 2)?
                .reshape((b, n, c.hidden_size))?;
            x = (x + layer.out_proj.forward(&a)?)?;
            let h = layer.layer_norm2.forward(&x)?;
            let h = layer
                .fc2
                .forward(&crate::kernels::gelu_tanh(&layer.fc1.forward(&h)?)?)?;
            x = (x + h)?;
        }
        self.post_layernorm.forward(&x)
    }
}
