//! The PaliGemma backbone as BridgeVLA uses it: three views and an instruction in,
//! the last hidden state of every position out.
//!
//! Input sequence (the reference's): `num_patches` image tokens per view for each view,
//! then `bos`, the instruction and `"\n"`. Image tokens are the projected vision
//! features divided by `sqrt(text width)`; Gemma multiplies every embedding by
//! `sqrt(text width)`; attention is bidirectional over the whole prefix.

use crate::gemma::Gemma;
use crate::nn::Linear;
use crate::siglip::{SiglipVision, linear};
use crate::weights::LoadedParams;
use crate::{ModelError, PaliGemmaConfig, Result, Weights};
use candle_core::{DType, Device, Tensor};
use std::path::Path;

/// SigLIP + projector + Gemma.
#[derive(Debug, Clone)]
pub struct PaliGemma {
    config: PaliGemmaConfig,
    vision: SiglipVision,
    projector: Linear,
    gemma: Gemma,
}

/// The name of the projector's weight.
pub const PROJECTOR: &str = "multi_modal_projector.linear";

impl PaliGemma {
    /// Builds the backbone from checkpoint tensors.
    pub fn load(w: &mut Weights, config: &PaliGemmaConfig) -> Result<Self> {
        config.validate()?;
        let vision = SiglipVision::load(w, &config.vision)?;
        let projector = linear(
            w,
            PROJECTOR,
            config.projection_dim,
            config.vision.hidden_size,
        )?;
        let gemma = Gemma::load(w, &config.text)?;
        Ok(Self {
            config: config.clone(),
            vision,
            projector,
            gemma,
        })
    }

    /// Loads `config.json` and the safetensors of a checkpoint folder: the backbone, with
    /// a BridgeVLA checkpoint's action heads left aside (any other tensor is an error).
    /// For inference: no tensor is trainable.
    pub fn from_dir(dir: &Path, device: &Device) -> Result<(Self, LoadedParams)> {
        Self::from_dir_as(dir, device, DType::F32)
    }

    /// [`PaliGemma::from_dir`] with the weights in `dtype` (f32 or bf16).
    pub fn from_dir_as(dir: &Path, device: &Device, dtype: DType) -> Result<(Self, LoadedParams)> {
        let config = PaliGemmaConfig::from_file(&dir.join("config.json"))?;
        // A BridgeVLA checkpoint's action heads (`bridgevla.*`) are not the backbone's.
        let mut w = Weights::from_dir(dir, device)?
            .without("bridgevla.")
            .with_backbone_dtype(dtype);
        let model = Self::load(&mut w, &config)?;
        Ok((model, w.finish()?))
    }

    pub fn config(&self) -> &PaliGemmaConfig {
        &self.config
    }

    /// Vision tokens projected into the text space, `[B * V, T, D]`, scaled for merging.
    fn image_embeds(&self, pixels: &Tensor) -> Result<Tensor> {
        // Each part runs in its weights' type (mixed precision: a frozen bf16 tower
        // feeding a trained f32 projector and decoder).
        let feats = self.vision.forward(pixels)?;
        let proj = self
            .projector
            .forward(&feats.to_dtype(self.projector.weight.dtype())?)?;
        Ok((proj / (self.config.text.hidden_size as f64).sqrt())?.to_dtype(self.dtype())?)
    }

    /// The last hidden state `[B, V * T + L, D]` for images `[B, V, C, H, W]` (pixel
    /// values in [-1, 1]) and one token list per sample (from [`crate::PromptTokenizer::encode`]).
    /// Shorter prompts are padded at the end; padding is masked out of attention, and
    /// its hidden states are meaningless. Prompt keys get `text_attention_bias`.
    pub fn forward(&self, pixels: &Tensor, prompts: &[Vec<u32>]) -> Result<Tensor> {
        let (b, v, c, h, wd) = pixels.dims5()?;
        let vc = &self.config.vision;
        if c != vc.num_channels || h != vc.image_size || wd != vc.image_size {
            return Err(ModelError::Input(format!(
                "images must be [B, views, {}, {}, {}], got [{b}, {v}, {c}, {h}, {wd}]",
                vc.num_channels, vc.image_size, vc.image_size
            )));
        }
        if prompts.len() != b {
            return Err(ModelError::Input(format!(
                "{b} image sets but {} prompts",
                prompts.len()
            )));
        }
        let vocab = self.config.text.vocab_size as u32;
        let longest = prompts.iter().map(Vec::len).max().unwrap_or(0);
        if longest == 0 {
            return Err(ModelError::Input(
                "every prompt is empty (it needs at least bos)".into(),
            ));
        }
        let text_bias = self.config.bridgevla.text_attention_bias;
        let mut ids = Vec::with_capacity(b * longest);
        let mut bias = Vec::with_capacity(b * (v * vc.num_patches() + longest));
        for p in prompts {
            if let Some(bad) = p.iter().find(|&&t| t >= vocab) {
                return Err(ModelError::Input(format!(
                    "token id {bad} is outside the vocabulary of {vocab}"
                )));
            }
            ids.extend_from_slice(p);
            ids.extend(std::iter::repeat_n(
                self.config.pad_token_id,
                longest - p.len(),
            ));
            bias.extend(std::iter::repeat_n(0f32, v * vc.num_patches()));
            bias.extend(std::iter::repeat_n(text_bias, p.len()));
            bias.extend(std::iter::repeat_n(-1e9f32, longest - p.len()));
        }
        let device = pixels.device();
        let ids = Tensor::from_vec(ids, (b, longest), device)?;
        let text = self.gemma.embed(&ids)?;
        let images = self
            .image_embeds(&pixels.reshape((b * v, c, h, wd))?)?
            .reshape((b, v * vc.num_patches(), self.config.text.hidden_size))?;
        let embeds = Tensor::cat(&[&images, &text], 1)?;
        let padded = prompts.iter().any(|p| p.len() < longest);
        let key_bias = if padded || text_bias != 0.0 {
            Some(
                Tensor::from_vec(bias, (b, 1, 1, v * vc.num_patches() + longest), device)?
                    .to_dtype(self.dtype())?,
            )
        } else {
            None
        };
        self.gemma.forward_embeds(&embeds, key_bias.as_ref())
    }

    /// Pixel values in [-1, 1] (`(x / 255 - 0.5) / 0.5`, the processor's normalisation)
    /// `[C, H, W]` from row-major RGB bytes.
    pub fn pixels_from_rgb(rgb: &[[u8; 3]], size: usize, device: &Device) -> Result<Tensor> {
        if rgb.len() != size * size {
            return Err(ModelError::Input(format!(
                "an image of {size}x{size} needs {} pixels, got {}",
                size * size,
                rgb.len()
            )));
        }
        let mut planes = vec![0f32; 3 * size * size];
        for (i, px) in rgb.iter().enumerate() {
            for ch in 0..3 {
                planes[ch * size * size + i] = px[ch] as f32 / 127.5 - 1.0;
            }
        }
        Ok(Tensor::from_vec(planes, (3, size, size), device)?)
    }

    pub fn dtype(&self) -> DType {
        self.gemma.dtype()
    }
}

#[cfg(test)]
mod tests {
    use crate::{BridgeVla, preset::preset};
    use candle_core::{Device, Tensor};

    /// The prompt bias reaches the image tokens (and only changes the output when set),
    /// and a bias that is not a finite number is refused.
    #[test]
    fn text_attention_bias_changes_what_image_tokens_see() {
        let device = Device::Cpu;
        let mut config = preset("tiny").unwrap();
        let size = config.vision.image_size;
        let pixels = Tensor::randn(0f32, 0.5, (1, 3, 3, size, size), &device).unwrap();
        let prompt = vec![vec![config.bos_token_id, 100, 101, 102]];
        let image_tokens = 3 * config.vision.num_patches();
        let hidden = |bias: f32| {
            let mut c = config.clone();
            c.bridgevla.text_attention_bias = bias;
            let (model, _) = BridgeVla::random(&c, 7, &device, false).unwrap();
            let h = model.backbone().forward(&pixels, &prompt).unwrap();
            h.narrow(1, 0, image_tokens).unwrap()
        };
        let diff = crate::max_abs_diff;
        let (none, again, biased) = (hidden(0.0), hidden(0.0), hidden(3.0));
        assert_eq!(diff(&none, &again).unwrap(), 0.0);
        let changed = diff(&none, &biased).unwrap();
        assert!(changed > 1e-3, "{changed}");

        config.bridgevla.text_attention_bias = f32::NAN;
        let e = config.validate().unwrap_err().to_string();
        assert!(e.contains("text_attention_bias NaN"), "{e}");
    }
}
