//! The checkpoint configuration: Hugging Face transformers' `PaliGemmaConfig` schema
//! (`config.json`), read from both the original `google/paligemma-3b-pt-224` files
//! (defaults left out, `torch_dtype`, `rope_theta`) and files saved by transformers 5.x
//! (`dtype`, `rope_parameters`). BridgeVLA's own settings live under the extra key
//! `"bridgevla"`, which transformers ignores.

use crate::{ModelError, Result};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::path::Path;

/// SigLIP vision tower (`vision_config`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VisionConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_channels: usize,
    pub image_size: usize,
    pub patch_size: usize,
    pub layer_norm_eps: f64,
}

impl VisionConfig {
    /// Tokens per image: `(image_size / patch_size)^2`.
    pub fn num_patches(&self) -> usize {
        self.grid() * self.grid()
    }

    /// Tokens per side of the image grid.
    pub fn grid(&self) -> usize {
        self.image_size / self.patch_size
    }

    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }
}

/// Gemma decoder (`text_config`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TextConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    pub head_dim: usize,
    pub vocab_size: usize,
    pub rms_norm_eps: f64,
    pub rope_theta: f64,
}

/// BridgeVLA's settings beyond the backbone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BridgeVlaConfig {
    /// Hidden widths of each action head's MLP (the paper: 4096, 2048).
    pub head_hidden: [usize; 2],
    /// Rotation bins per axis.
    pub rotation_bins: usize,
    /// Freeze the vision tower (true when it arrives pre-trained).
    pub freeze_vision: bool,
    /// Freeze the token embeddings (true when they arrive pre-trained).
    pub freeze_embeddings: bool,
    /// How the network predicts the translation (the paper's heatmaps, or the
    /// regression baseline of its table 1).
    #[serde(default)]
    pub translation: TranslationHead,
    /// Added to every attention logit whose key is a prompt token, in every layer.
    /// Hundreds of image tokens against ten prompt tokens: a freshly initialised model
    /// spreads each image token's attention so evenly that the instruction hardly
    /// reaches it, and grounding a colour word is learnt slowly. +3 gives the prompt
    /// about half of the attention at initialisation. 0 is PaliGemma exactly (the
    /// pre-trained backbone, which has learnt where to look).
    #[serde(default)]
    pub text_attention_bias: f32,
    /// Append the gripper's current state to the prompt ("... . gripper open" or
    /// "... . gripper closed"; [`prompt_text`]). The reference feeds no robot state
    /// (false, the default): its pre-trained backbone reads the step of a task from the
    /// views. A small model trained on ten demos does not: with a block in the gripper it
    /// goes back for the block, and the held block is a few pixels in 112-px views.
    #[serde(default)]
    pub gripper_state_prompt: bool,
}

/// The prompt for `instruction` when the gripper is open (`gripper_open`) or closed,
/// under `config`'s [`BridgeVlaConfig::gripper_state_prompt`].
pub fn prompt_text(config: &BridgeVlaConfig, instruction: &str, gripper_open: bool) -> String {
    if !config.gripper_state_prompt {
        return instruction.to_string();
    }
    let state = if gripper_open { "open" } else { "closed" };
    format!("{instruction}. gripper {state}")
}

/// The translation output of each pass.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TranslationHead {
    /// One heatmap per view, convex-upsampled from the image tokens (BridgeVLA).
    #[default]
    Heatmap,
    /// The ablation: an MLP on the mean-pooled image tokens of each view regresses the
    /// target's cube coordinates (MSE loss).
    Regression,
}

impl std::str::FromStr for TranslationHead {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "heatmap" => Ok(Self::Heatmap),
            "regression" => Ok(Self::Regression),
            other => Err(ModelError::Config(format!(
                "unknown translation head {other:?} (expected heatmap or regression)"
            ))),
        }
    }
}

impl Default for BridgeVlaConfig {
    /// The paper's settings for the 3B backbone.
    fn default() -> Self {
        Self {
            head_hidden: [4096, 2048],
            rotation_bins: 72,
            freeze_vision: true,
            freeze_embeddings: true,
            translation: TranslationHead::Heatmap,
            text_attention_bias: 0.0,
            gripper_state_prompt: false,
        }
    }
}

/// The whole checkpoint configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct PaliGemmaConfig {
    pub vision: VisionConfig,
    pub text: TextConfig,
    /// Width of the projector's output (= the text width).
    pub projection_dim: usize,
    pub image_token_index: u32,
    pub bos_token_id: u32,
    pub eos_token_id: u32,
    pub pad_token_id: u32,
    pub bridgevla: BridgeVlaConfig,
}

fn get_usize(v: &Value, key: &str, default: Option<usize>, ctx: &str) -> Result<usize> {
    match v.get(key) {
        Some(x) => x.as_u64().map(|x| x as usize).ok_or_else(|| {
            ModelError::Config(format!(
                "{ctx}.{key} must be a non-negative integer, got {x}"
            ))
        }),
        None => default.ok_or_else(|| ModelError::Config(format!("{ctx}.{key} is missing"))),
    }
}

fn get_f64(v: &Value, key: &str, default: f64, ctx: &str) -> Result<f64> {
    match v.get(key) {
        Some(x) => x
            .as_f64()
            .ok_or_else(|| ModelError::Config(format!("{ctx}.{key} must be a number, got {x}"))),
        None => Ok(default),
    }
}

impl PaliGemmaConfig {
    /// `google/paligemma-3b-pt-224`'s configuration: SigLIP So400m/14 at 224 px and Gemma-2B.
    pub fn paligemma_3b_pt_224() -> Self {
        Self {
            vision: VisionConfig {
                hidden_size: 1152,
                intermediate_size: 4304,
                num_hidden_layers: 27,
                num_attention_heads: 16,
                num_channels: 3,
                image_size: 224,
                patch_size: 14,
                layer_norm_eps: 1e-6,
            },
            text: TextConfig {
                hidden_size: 2048,
                intermediate_size: 16384,
                num_hidden_layers: 18,
                num_attention_heads: 8,
                num_key_value_heads: 1,
                head_dim: 256,
                vocab_size: 257216,
                rms_norm_eps: 1e-6,
                rope_theta: 10000.0,
            },
            projection_dim: 2048,
            image_token_index: 257152,
            bos_token_id: 2,
            eos_token_id: 1,
            pad_token_id: 0,
            bridgevla: BridgeVlaConfig::default(),
        }
    }

    /// Parses `config.json` text; defaults are transformers' for PaliGemma.
    pub fn from_json(text: &str) -> Result<Self> {
        let root: Value = serde_json::from_str(text)
            .map_err(|e| ModelError::Config(format!("config.json is not valid JSON: {e}")))?;
        let d = Self::paligemma_3b_pt_224();
        let empty = Value::Object(Default::default());
        let vc = root.get("vision_config").unwrap_or(&empty);
        let tc = root.get("text_config").unwrap_or(&empty);
        let vision = VisionConfig {
            hidden_size: get_usize(
                vc,
                "hidden_size",
                Some(d.vision.hidden_size),
                "vision_config",
            )?,
            intermediate_size: get_usize(
                vc,
                "intermediate_size",
                Some(d.vision.intermediate_size),
                "vision_config",
            )?,
            num_hidden_layers: get_usize(
                vc,
                "num_hidden_layers",
                Some(d.vision.num_hidden_layers),
                "vision_config",
            )?,
            num_attention_heads: get_usize(
                vc,
                "num_attention_heads",
                Some(d.vision.num_attention_heads),
                "vision_config",
            )?,
            num_channels: get_usize(vc, "num_channels", Some(3), "vision_config")?,
            image_size: get_usize(vc, "image_size", Some(224), "vision_config")?,
            patch_size: get_usize(vc, "patch_size", Some(14), "vision_config")?,
            layer_norm_eps: get_f64(vc, "layer_norm_eps", 1e-6, "vision_config")?,
        };
        let heads = get_usize(
            tc,
            "num_attention_heads",
            Some(d.text.num_attention_heads),
            "text_config",
        )?;
        let hidden = get_usize(tc, "hidden_size", Some(d.text.hidden_size), "text_config")?;
        // transformers 5.x nests the RoPE base in `rope_parameters`.
        let rope_theta = match tc.get("rope_parameters") {
            Some(rp) => get_f64(rp, "rope_theta", 10000.0, "text_config.rope_parameters")?,
            None => get_f64(tc, "rope_theta", 10000.0, "text_config")?,
        };
        let text = TextConfig {
            hidden_size: hidden,
            intermediate_size: get_usize(
                tc,
                "intermediate_size",
                Some(d.text.intermediate_size),
                "text_config",
            )?,
            num_hidden_layers: get_usize(
                tc,
                "num_hidden_layers",
                Some(d.text.num_hidden_layers),
                "text_config",
            )?,
            num_attention_heads: heads,
            num_key_value_heads: get_usize(tc, "num_key_value_heads", Some(1), "text_config")?,
            head_dim: get_usize(tc, "head_dim", Some(256), "text_config")?,
            vocab_size: get_usize(tc, "vocab_size", Some(d.text.vocab_size), "text_config")?,
            rms_norm_eps: get_f64(tc, "rms_norm_eps", 1e-6, "text_config")?,
            rope_theta,
        };
        let bridgevla = match root.get("bridgevla") {
            Some(b) => serde_json::from_value(b.clone())
                .map_err(|e| ModelError::Config(format!("bridgevla section: {e}")))?,
            None => BridgeVlaConfig::default(),
        };
        let config = Self {
            projection_dim: get_usize(&root, "projection_dim", Some(text.hidden_size), "config")?,
            image_token_index: get_usize(&root, "image_token_index", Some(257152), "config")?
                as u32,
            bos_token_id: get_usize(&root, "bos_token_id", Some(2), "config")? as u32,
            eos_token_id: get_usize(&root, "eos_token_id", Some(1), "config")? as u32,
            pad_token_id: get_usize(&root, "pad_token_id", Some(0), "config")? as u32,
            vision,
            text,
            bridgevla,
        };
        config.validate()?;
        Ok(config)
    }

    /// Reads `config.json` from a file.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| ModelError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        Self::from_json(&text).map_err(|e| match e {
            ModelError::Config(m) => ModelError::Config(format!("{}: {m}", path.display())),
            other => other,
        })
    }

    /// Checks the sizes fit together.
    pub fn validate(&self) -> Result<()> {
        let v = &self.vision;
        let t = &self.text;
        let bad = |m: String| Err(ModelError::Config(m));
        if v.patch_size == 0 || !v.image_size.is_multiple_of(v.patch_size) {
            return bad(format!(
                "vision image_size {} is not a multiple of patch_size {}",
                v.image_size, v.patch_size
            ));
        }
        if v.num_attention_heads == 0 || !v.hidden_size.is_multiple_of(v.num_attention_heads) {
            return bad(format!(
                "vision hidden_size {} is not divisible by num_attention_heads {}",
                v.hidden_size, v.num_attention_heads
            ));
        }
        if t.num_key_value_heads == 0
            || !t.num_attention_heads.is_multiple_of(t.num_key_value_heads)
        {
            return bad(format!(
                "text num_attention_heads {} is not a multiple of num_key_value_heads {}",
                t.num_attention_heads, t.num_key_value_heads
            ));
        }
        if !t.head_dim.is_multiple_of(2) {
            return bad(format!(
                "text head_dim {} must be even for rotary embeddings",
                t.head_dim
            ));
        }
        if self.projection_dim != t.hidden_size {
            return bad(format!(
                "projection_dim {} must equal text hidden_size {}",
                self.projection_dim, t.hidden_size
            ));
        }
        let bias = self.bridgevla.text_attention_bias;
        if !bias.is_finite() || bias.abs() > 30.0 {
            return bad(format!(
                "bridgevla.text_attention_bias {bias} must be a finite number within +-30"
            ));
        }
        for (name, id) in [
            ("image_token_index", self.image_token_index),
            ("bos_token_id", self.bos_token_id),
        ] {
            if id as usize >= t.vocab_size {
                return bad(format!(
                    "{name} {id} is outside the vocabulary of {}",
                    t.vocab_size
                ));
            }
        }
        Ok(())
    }

    /// `config.json` in transformers 5.x's layout, plus the `bridgevla` section.
    pub fn to_json(&self) -> String {
        let v = &self.vision;
        let t = &self.text;
        let value = serde_json::json!({
            "architectures": ["PaliGemmaForConditionalGeneration"],
            "model_type": "paligemma",
            "bos_token_id": self.bos_token_id,
            "eos_token_id": self.eos_token_id,
            "pad_token_id": self.pad_token_id,
            "image_token_index": self.image_token_index,
            "projection_dim": self.projection_dim,
            "hidden_size": t.hidden_size,
            "dtype": "float32",
            "vision_config": {
                "model_type": "siglip_vision_model",
                "hidden_size": v.hidden_size,
                "intermediate_size": v.intermediate_size,
                "num_hidden_layers": v.num_hidden_layers,
                "num_attention_heads": v.num_attention_heads,
                "num_channels": v.num_channels,
                "image_size": v.image_size,
                "patch_size": v.patch_size,
                "layer_norm_eps": v.layer_norm_eps,
                "hidden_act": "gelu_pytorch_tanh",
                "num_image_tokens": v.num_patches(),
                "projection_dim": self.projection_dim,
                "vision_use_head": false,
            },
            "text_config": {
                "model_type": "gemma",
                "hidden_size": t.hidden_size,
                "intermediate_size": t.intermediate_size,
                "num_hidden_layers": t.num_hidden_layers,
                "num_attention_heads": t.num_attention_heads,
                "num_key_value_heads": t.num_key_value_heads,
                "head_dim": t.head_dim,
                "vocab_size": t.vocab_size,
                "rms_norm_eps": t.rms_norm_eps,
                "rope_parameters": {"rope_theta": t.rope_theta, "rope_type": "default"},
                "hidden_activation": "gelu_pytorch_tanh",
                "num_image_tokens": v.num_patches(),
            },
            "bridgevla": self.bridgevla,
        });
        serde_json::to_string_pretty(&value).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The original download's config.json leaves most values to transformers' defaults.
    const ORIGINAL_3B: &str = r#"{
      "_name_or_path": "final_ckpt", "architectures": ["PaliGemmaForConditionalGeneration"],
      "bos_token_id": 2, "eos_token_id": 1, "hidden_size": 2048, "ignore_index": -100,
      "image_token_index": 257152, "model_type": "paligemma", "pad_token_id": 0,
      "projection_dim": 2048,
      "text_config": {"hidden_size": 2048, "intermediate_size": 16384, "model_type": "gemma",
        "num_attention_heads": 8, "num_hidden_layers": 18, "num_image_tokens": 256,
        "num_key_value_heads": 1, "torch_dtype": "float32", "vocab_size": 257216},
      "torch_dtype": "float32", "transformers_version": "4.41.0.dev0",
      "vision_config": {"hidden_size": 1152, "intermediate_size": 4304,
        "model_type": "siglip_vision_model", "num_attention_heads": 16, "num_hidden_layers": 27,
        "num_image_tokens": 256, "patch_size": 14, "projection_dim": 2048,
        "projector_hidden_act": "gelu_fast", "vision_use_head": false}
    }"#;

    #[test]
    fn original_download_equals_the_preset() {
        let c = PaliGemmaConfig::from_json(ORIGINAL_3B).unwrap();
        assert_eq!(c, PaliGemmaConfig::paligemma_3b_pt_224());
        assert_eq!(c.vision.num_patches(), 256);
    }

    #[test]
    fn the_gripper_state_enters_the_prompt_only_when_asked() {
        let mut c = BridgeVlaConfig::default();
        assert_eq!(prompt_text(&c, "open the drawer", false), "open the drawer");
        c.gripper_state_prompt = true;
        assert_eq!(
            prompt_text(&c, "open the drawer", true),
            "open the drawer. gripper open"
        );
        assert_eq!(
            prompt_text(&c, "open the drawer", false),
            "open the drawer. gripper closed"
        );
        // Older checkpoints' config.json has no such field: off.
        let mut old: serde_json::Value =
            serde_json::from_str(&PaliGemmaConfig::paligemma_3b_pt_224().to_json()).unwrap();
        let fields = old["bridgevla"].as_object_mut().unwrap();
        assert!(fields.remove("gripper_state_prompt").is_some());
        let back = PaliGemmaConfig::from_json(&old.to_string()).unwrap();
        assert!(!back.bridgevla.gripper_state_prompt);
    }

    #[test]
    fn round_trip_through_our_json() {
        let c = PaliGemmaConfig::paligemma_3b_pt_224();
        assert_eq!(PaliGemmaConfig::from_json(&c.to_json()).unwrap(), c);
    }

    #[test]
    fn bad_configs_name_the_field() {
        let e = PaliGemmaConfig::from_json("{").unwrap_err().to_string();
        assert!(e.contains("not valid JSON"), "{e}");
        let e = PaliGemmaConfig::from_json(r#"{"vision_config": {"patch_size": 15}}"#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("patch_size 15"), "{e}");
        let e = PaliGemmaConfig::from_json(r#"{"text_config": {"hidden_size": "big"}}"#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("text_config.hidden_size"), "{e}");
    }
}
