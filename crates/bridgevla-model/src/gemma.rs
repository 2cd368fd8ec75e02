//! The Gemma decoder as PaliGemma uses it: scaled token embeddings, RMSNorm (1 + w),
//! rotary position embeddings, multi-query attention (bidirectional over the prefix),
//! GeGLU MLP, final norm. Names as transformers' `GemmaModel` under `language_model.model`.

use crate::kernels::{AttentionInputs, attention};
use crate::nn::{Linear, RmsNorm};
use crate::{Result, TextConfig, Weights};
use candle_core::{D, DType, Device, Tensor};

#[derive(Debug, Clone)]
struct DecoderLayer {
    input_layernorm: RmsNorm,
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    o_proj: Linear,
    post_attention_layernorm: RmsNorm,
    gate_proj: Linear,
    up_proj: Linear,
    down_proj: Linear,
}

/// Gemma's decoder stack.
#[derive(Debug, Clone)]
pub struct Gemma {
    config: TextConfig,
    embed_tokens: Tensor,
    layers: Vec<DecoderLayer>,
    norm: RmsNorm,
}

const PREFIX: &str = "language_model.model";

fn linear(w: &mut Weights, name: &str, out: usize, inp: usize) -> Result<Linear> {
    Ok(Linear {
        weight: w.take(&format!("{name}.weight"), &[out, inp])?,
        bias: None,
    })
}

fn rms(w: &mut Weights, name: &str, dim: usize, eps: f64) -> Result<RmsNorm> {
    Ok(RmsNorm {
        weight: w.take(&format!("{name}.weight"), &[dim])?,
        eps,
    })
}

impl Gemma {
    /// The embedding matrix's name.
    pub const EMBED_TOKENS: &'static str = "language_model.model.embed_tokens.weight";

    pub fn load(w: &mut Weights, config: &TextConfig) -> Result<Self> {
        let d = config.hidden_size;
        let hd = config.head_dim;
        let q = config.num_attention_heads * hd;
        let kv = config.num_key_value_heads * hd;
        let m = config.intermediate_size;
        let eps = config.rms_norm_eps;
        let embed_tokens = w.take(Self::EMBED_TOKENS, &[config.vocab_size, d])?;
        let mut layers = Vec::with_capacity(config.num_hidden_layers);
        for i in 0..config.num_hidden_layers {
            let p = format!("{PREFIX}.layers.{i}");
            layers.push(DecoderLayer {
                input_layernorm: rms(w, &format!("{p}.input_layernorm"), d, eps)?,
                q_proj: linear(w, &format!("{p}.self_attn.q_proj"), q, d)?,
                k_proj: linear(w, &format!("{p}.self_attn.k_proj"), kv, d)?,
                v_proj: linear(w, &format!("{p}.self_attn.v_proj"), kv, d)?,
                o_proj: linear(w, &format!("{p}.self_attn.o_proj"), d, q)?,
                post_attention_layernorm: rms(w, &format!("{p}.post_attention_layernorm"), d, eps)?,
                gate_proj: linear(w, &format!("{p}.mlp.gate_proj"), m, d)?,
                up_proj: linear(w, &format!("{p}.mlp.up_proj"), m, d)?,
                down_proj: linear(w, &format!("{p}.mlp.down_proj"), d, m)?,
            });
        }
        let norm = rms(w, &format!("{PREFIX}.norm"), d, eps)?;
        Ok(Self {
            config: config.clone(),
            embed_tokens,
            layers,
            norm,
        })
    }

    /// Token embeddings `[B, S, D]` of `ids [B, S]` (unscaled), in the layers' type.
    pub fn embed(&self, ids: &Tensor) -> Result<Tensor> {
        let (b, s) = ids.dims2()?;
        let flat = self.embed_tokens.index_select(&ids.flatten_all()?, 0)?;
        Ok(flat
            .reshape((b, s, self.config.hidden_size))?
            .to_dtype(self.dtype())?)
    }

    /// RoPE tables `cos, sin [S, head_dim]` for positions `1..=S` (PaliGemma counts from 1).
    fn rope(&self, s: usize, device: &Device) -> Result<(Tensor, Tensor)> {
        let hd = self.config.head_dim;
        let inv: Vec<f32> = (0..hd / 2)
            .map(|i| 1.0 / self.config.rope_theta.powf(2.0 * i as f64 / hd as f64) as f32)
            .collect();
        let inv = Tensor::new(inv.as_slice(), device)?.reshape((1, hd / 2))?;
        let pos: Vec<f32> = (1..=s).map(|p| p as f32).collect();
        let pos = Tensor::new(pos.as_slice(), device)?.reshape((s, 1))?;
        let freqs = pos.broadcast_mul(&inv)?;
        let emb = Tensor::cat(&[&freqs, &freqs], D::Minus1)?;
        let dtype = self.dtype();
        Ok((emb.cos()?.to_dtype(dtype)?, emb.sin()?.to_dtype(dtype)?))
    }

    /// The last hidden state `[B, S, D]` (after the final norm) of input embeddings
    /// `[B, S, D]`, every position attending to every other (PaliGemma's prefix);
    /// `key_bias [B, 1, 1, S]` masks padding keys.
    pub fn forward_embeds(&self, embeds: &Tensor, key_bias: Option<&Tensor>) -> Result<Tensor> {
        let c = &self.config;
        let (b, s, d) = embeds.dims3()?;
        let (hq, hkv, hd) = (c.num_attention_heads, c.num_key_value_heads, c.head_dim);
        let group = hq / hkv;
        let (cos, sin) = self.rope(s, embeds.device())?;
        let rotate = |x: &Tensor| -> Result<Tensor> {
            // x [B, H, S, hd]: x * cos + rotate_half(x) * sin.
            let x1 = x.narrow(D::Minus1, 0, hd / 2)?;
            let x2 = x.narrow(D::Minus1, hd / 2, hd / 2)?;
            let rot = Tensor::cat(&[&x2.neg()?, &x1], D::Minus1)?;
            Ok((x.broadcast_mul(&cos)? + rot.broadcast_mul(&sin)?)?)
        };
        let scale = 1.0 / (hd as f64).sqrt();
        let mut x = (embeds * (d as f64).sqrt())?;
        for layer in &self.layers {
            let h = layer.input_layernorm.forward(&x)?;
            let heads = |t: Tensor, n: usize| -> Result<Tensor> {
                Ok(t.reshape((b, s, n, hd))?.transpose(1, 2)?.contiguous()?)
            };
            let q = rotate(&heads(layer.q_proj.forward(&h)?, hq)?)?;
            let k = rotate(&heads(layer.k_proj.forward(&h)?, hkv)?)?;
            let v = heads(layer.v_proj.forward(&h)?, hkv)?;
            // Query heads sharing a key/value head are adjacent: fold them into the
            // sequence axis, one attention per key/value head.
            let q = q.reshape((b, hkv, group * s, hd))?;
            let k = k.contiguous()?;
            let a = attention(AttentionInputs::new(&q, &k, &v, scale).with_key_bias(key_bias))?
                .reshape((b, hq, s, hd))?
                .transpose(1, 2)?
                .reshape((b, s, hq * hd))?;
            x = (x + layer.o_proj.forward(&a)?)?;
            let h = layer.post_attention_layernorm.forward(&x)?;
            let gated =
                crate::kernels::geglu(&layer.gate_proj.forward(&h)?, &layer.up_proj.forward(&h)?)?;
            let h = layer.down_proj.forward(&gated)?;
            x = (x + h)?;
        }
        self.norm.forward(&x)
    }

    pub fn config(&self) -> &TextConfig {
        &self.config
    }

    /// The type activations run in: the decoder layers' (in mixed-precision training
    /// the frozen embeddings are bf16 and the trained layers f32).
    pub fn dtype(&self) -> DType {
        self.norm.weight.dtype()
    }
}
