//! The checkpoint configuration: Hugging Face transformers' `PaliGemmaConfig` schema
//! (`config.json`), read from both the original `google/paligemma-3b-pt-224` files
//! (defaults left out, `torch_dtype`, `rope_theta`) and files saved by transformers 5.x
//! (`dtype`, `rope_parameters`). BridgeVLA's own settings live under the extra key
//! `"bridgevla"`, which transformers ignores.

use crate::{ModelError, Result};
use bridgevla_geom::WithPath;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// SigLIP vision tower (`vision_config`). Fields left out of a `config.json` take
/// [`VisionConfig::default`], SigLIP So400m/14 at 224 px (transformers' defaults for
/// PaliGemma).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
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

impl Default for VisionConfig {
    fn default() -> Self {
        Self {
            hidden_size: 1152,
            intermediate_size: 4304,
            num_hidden_layers: 27,
            num_attention_heads: 16,
            num_channels: 3,
            image_size: 224,
            patch_size: 14,
            layer_norm_eps: 1e-6,
        }
    }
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

/// Gemma decoder (`text_config`). Fields left out take [`TextConfig::default`], Gemma-2B.
/// The RoPE base is read from `rope_parameters.rope_theta` (transformers 5.x) or
/// `rope_theta` (older files) and written as the former.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(from = "TextConfigFile", into = "TextConfigFile")]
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

impl Default for TextConfig {
    fn default() -> Self {
        Self {
            hidden_size: 2048,
            intermediate_size: 16384,
            num_hidden_layers: 18,
            num_attention_heads: 8,
            num_key_value_heads: 1,
            head_dim: 256,
            vocab_size: 257216,
            rms_norm_eps: 1e-6,
            rope_theta: 10000.0,
        }
    }
}

/// `text_config` as the file has it.
#[derive(Serialize, Deserialize)]
#[serde(default)]
struct TextConfigFile {
    model_type: String,
    hidden_size: usize,
    intermediate_size: usize,
    num_hidden_layers: usize,
    num_attention_heads: usize,
    num_key_value_heads: usize,
    head_dim: usize,
    vocab_size: usize,
    rms_norm_eps: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    rope_theta: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    rope_parameters: Option<RopeParameters>,
    hidden_activation: String,
}

impl Default for TextConfigFile {
    /// Gemma-2B's fields, with neither RoPE key: a file's `rope_theta` is only read when
    /// its `rope_parameters` is missing, so the default must not supply the latter.
    fn default() -> Self {
        Self {
            rope_theta: None,
            rope_parameters: None,
            ..TextConfig::default().into()
        }
    }
}

#[derive(Serialize, Deserialize)]
struct RopeParameters {
    rope_theta: f64,
    #[serde(default = "default_rope_type")]
    rope_type: String,
}

fn default_rope_type() -> String {
    "default".into()
}

impl From<TextConfigFile> for TextConfig {
    fn from(f: TextConfigFile) -> Self {
        let rope_theta = f
            .rope_parameters
            .map(|r| r.rope_theta)
            .or(f.rope_theta)
            .unwrap_or(TextConfig::default().rope_theta);
        Self {
            hidden_size: f.hidden_size,
            intermediate_size: f.intermediate_size,
            num_hidden_layers: f.num_hidden_layers,
            num_attention_heads: f.num_attention_heads,
            num_key_value_heads: f.num_key_value_heads,
            head_dim: f.head_dim,
            vocab_size: f.vocab_size,
            rms_norm_eps: f.rms_norm_eps,
            rope_theta,
        }
    }
}

impl From<TextConfig> for TextConfigFile {
    fn from(t: TextConfig) -> Self {
        Self {
            model_type: "gemma".into(),
            hidden_size: t.hidden_size,
            intermediate_size: t.intermediate_size,
            num_hidden_layers: t.num_hidden_layers,
            num_attention_heads: t.num_attention_heads,
            num_key_value_heads: t.num_key_value_heads,
            head_dim: t.head_dim,
            vocab_size: t.vocab_size,
            rms_norm_eps: t.rms_norm_eps,
            rope_theta: None,
            rope_parameters: Some(RopeParameters {
                rope_theta: t.rope_theta,
                rope_type: default_rope_type(),
            }),
            hidden_activation: GELU_TANH.into(),
        }
    }
}

/// The largest width (hidden, intermediate, heads, head_dim) a config may give:
/// PaliGemma-3B's largest is 16384.
pub const MAX_WIDTH: usize = 65_536;
/// The most layers a tower may have (PaliGemma-3B: 27 and 18).
pub const MAX_LAYERS: usize = 512;
/// The largest vocabulary (PaliGemma: 257,216).
pub const MAX_VOCAB: usize = 1 << 20;
/// The largest image side a vision tower may take.
pub const MAX_IMAGE: usize = 4096;

/// transformers' name of the tanh approximation of GELU, which both towers use.
const GELU_TANH: &str = "gelu_pytorch_tanh";

/// BridgeVLA's settings beyond the backbone; fields left out take
/// [`BridgeVlaConfig::default`], the paper's settings for the 3B backbone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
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
    pub translation: TranslationHead,
    /// Added to every attention logit whose key is a prompt token, in every layer.
    /// Hundreds of image tokens against ten prompt tokens: a freshly initialised model
    /// spreads each image token's attention so evenly that the instruction hardly
    /// reaches it, and grounding a colour word is learnt slowly. +3 gives the prompt
    /// about half of the attention at initialisation. 0 is PaliGemma exactly (the
    /// pre-trained backbone, which has learnt where to look).
    pub text_attention_bias: f32,
    /// Append the gripper's current state to the prompt ("... . gripper open" or
    /// "... . gripper closed"; [`prompt_text`]). The reference feeds no robot state
    /// (false, the default): its pre-trained backbone reads the step of a task from the
    /// views. A small model trained on ten demos does not: with a block in the gripper it
    /// goes back for the block, and the held block is a few pixels in 112-px views.
    pub gripper_state_prompt: bool,
    /// Append the number of the action asked for to the prompt ("... . step 2": the
    /// episode's second keyframe action), as RVT feeds its time step. Off in the
    /// reference. With ten demos a small model does not tell "above the tap handle,
    /// about to grasp it" from "on the way to above it" in the views, and repeats the
    /// approach; the step number makes the two prompts differ.
    pub step_prompt: bool,
    /// What the policy was trained to see, written by training (absent from a config
    /// that was never trained here): deployment and evaluation use it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub trained_on: Option<TrainedOn>,
}

/// The observations a policy was trained on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainedOn {
    /// The workspace box `[x0, y0, z0, x1, y1, z1]` in metres, base frame: what the
    /// views show.
    pub bounds: [f32; 6],
    /// The cameras of the demos, by name.
    pub cameras: Vec<String>,
    /// Their image side in pixels.
    pub camera_size: usize,
}

/// What a robot knows of itself when it asks for an action, as prompts may carry it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RobotState {
    pub gripper_open: bool,
    /// Keyframe actions already taken in this episode (0 for the first action).
    pub actions_taken: Option<usize>,
}

impl RobotState {
    /// The state at the start of an episode's `actions_taken`-th action.
    pub fn at(gripper_open: bool, actions_taken: usize) -> Self {
        Self {
            gripper_open,
            actions_taken: Some(actions_taken),
        }
    }
}

/// The prompt for `instruction` in robot state `state`, under `config`'s
/// [`BridgeVlaConfig::gripper_state_prompt`] and [`BridgeVlaConfig::step_prompt`]; an
/// error naming the missing count when the step is asked for and `state` has none.
pub fn prompt_text(
    config: &BridgeVlaConfig,
    instruction: &str,
    state: RobotState,
) -> Result<String, String> {
    let mut text = instruction.to_string();
    if config.gripper_state_prompt {
        let word = if state.gripper_open { "open" } else { "closed" };
        text.push_str(&format!(". gripper {word}"));
    }
    if config.step_prompt {
        let Some(taken) = state.actions_taken else {
            return Err(
                "this policy was trained with the step in its prompt (step_prompt): \
                 give the number of actions already taken in the episode"
                    .into(),
            );
        };
        text.push_str(&format!(". step {}", taken + 1));
    }
    Ok(text)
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

impl TranslationHead {
    /// The name `config.json` and `--translation` use.
    pub fn name(self) -> &'static str {
        match self {
            Self::Heatmap => "heatmap",
            Self::Regression => "regression",
        }
    }
}

impl std::fmt::Display for TranslationHead {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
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
            step_prompt: false,
            trained_on: None,
        }
    }
}

/// The whole checkpoint configuration, `config.json` in Hugging Face transformers'
/// `PaliGemmaConfig` schema. Reading takes both the original `google/paligemma-3b-pt-224`
/// files (defaults left out, `torch_dtype`, `rope_theta`) and transformers 5.x's (`dtype`,
/// `rope_parameters`); writing gives transformers 5.x's layout. [`PaliGemmaConfig::default`]
/// is `google/paligemma-3b-pt-224`'s configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "ConfigIn", into = "ConfigOut")]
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

impl Default for PaliGemmaConfig {
    fn default() -> Self {
        let text = TextConfig::default();
        Self {
            vision: VisionConfig::default(),
            projection_dim: text.hidden_size,
            text,
            image_token_index: 257152,
            bos_token_id: 2,
            eos_token_id: 1,
            pad_token_id: 0,
            bridgevla: BridgeVlaConfig::default(),
        }
    }
}

/// `config.json` as read: left-out keys take transformers' defaults for PaliGemma
/// ([`PaliGemmaConfig::default`]).
#[derive(Deserialize)]
#[serde(default)]
struct ConfigIn {
    bos_token_id: u32,
    eos_token_id: u32,
    pad_token_id: u32,
    image_token_index: u32,
    /// The text width when left out.
    projection_dim: Option<usize>,
    vision_config: VisionConfig,
    text_config: TextConfig,
    bridgevla: BridgeVlaConfig,
}

impl Default for ConfigIn {
    fn default() -> Self {
        let d = PaliGemmaConfig::default();
        Self {
            bos_token_id: d.bos_token_id,
            eos_token_id: d.eos_token_id,
            pad_token_id: d.pad_token_id,
            image_token_index: d.image_token_index,
            projection_dim: None,
            vision_config: d.vision,
            text_config: d.text,
            bridgevla: d.bridgevla,
        }
    }
}

/// `config.json` as written: transformers 5.x's layout, with the keys it expects beside
/// the typed sections.
#[derive(Serialize)]
struct ConfigOut {
    architectures: [&'static str; 1],
    model_type: &'static str,
    bos_token_id: u32,
    eos_token_id: u32,
    pad_token_id: u32,
    image_token_index: u32,
    projection_dim: usize,
    hidden_size: usize,
    dtype: &'static str,
    vision_config: VisionOut,
    text_config: TextOut,
    bridgevla: BridgeVlaConfig,
}

#[derive(Serialize)]
struct TextOut {
    #[serde(flatten)]
    config: TextConfig,
    num_image_tokens: usize,
}

#[derive(Serialize)]
struct VisionOut {
    #[serde(flatten)]
    config: VisionConfig,
    model_type: &'static str,
    hidden_act: &'static str,
    num_image_tokens: usize,
    projection_dim: usize,
    vision_use_head: bool,
}

impl TryFrom<ConfigIn> for PaliGemmaConfig {
    type Error = String;
    fn try_from(f: ConfigIn) -> std::result::Result<Self, String> {
        let config = Self {
            projection_dim: f.projection_dim.unwrap_or(f.text_config.hidden_size),
            vision: f.vision_config,
            text: f.text_config,
            image_token_index: f.image_token_index,
            bos_token_id: f.bos_token_id,
            eos_token_id: f.eos_token_id,
            pad_token_id: f.pad_token_id,
            bridgevla: f.bridgevla,
        };
        config.validate().map_err(|e| match e {
            ModelError::Config(message) => message,
            other => other.to_string(),
        })?;
        Ok(config)
    }
}

impl From<PaliGemmaConfig> for ConfigOut {
    fn from(c: PaliGemmaConfig) -> Self {
        let num_image_tokens = c.vision.num_patches();
        Self {
            architectures: ["PaliGemmaForConditionalGeneration"],
            model_type: "paligemma",
            bos_token_id: c.bos_token_id,
            eos_token_id: c.eos_token_id,
            pad_token_id: c.pad_token_id,
            image_token_index: c.image_token_index,
            projection_dim: c.projection_dim,
            hidden_size: c.text.hidden_size,
            dtype: "float32",
            vision_config: VisionOut {
                model_type: "siglip_vision_model",
                hidden_act: GELU_TANH,
                num_image_tokens,
                projection_dim: c.projection_dim,
                vision_use_head: false,
                config: c.vision,
            },
            text_config: TextOut {
                config: c.text,
                num_image_tokens,
            },
            bridgevla: c.bridgevla,
        }
    }
}

impl PaliGemmaConfig {
    /// `google/paligemma-3b-pt-224`'s configuration: SigLIP So400m/14 at 224 px and Gemma-2B.
    pub fn paligemma_3b_pt_224() -> Self {
        Self::default()
    }

    /// The first size in which `other`'s network differs from this one's
    /// ("text hidden_size 256, not 512"), or `None` when their weights have the same shapes.
    pub fn architecture_differs(&self, other: &Self) -> Option<String> {
        let (v, w, t, u) = (&self.vision, &other.vision, &self.text, &other.text);
        [
            ("vision hidden_size", v.hidden_size, w.hidden_size),
            (
                "vision intermediate_size",
                v.intermediate_size,
                w.intermediate_size,
            ),
            (
                "vision num_hidden_layers",
                v.num_hidden_layers,
                w.num_hidden_layers,
            ),
            ("vision image_size", v.image_size, w.image_size),
            ("vision patch_size", v.patch_size, w.patch_size),
            ("text hidden_size", t.hidden_size, u.hidden_size),
            (
                "text intermediate_size",
                t.intermediate_size,
                u.intermediate_size,
            ),
            (
                "text num_hidden_layers",
                t.num_hidden_layers,
                u.num_hidden_layers,
            ),
            (
                "text num_attention_heads",
                t.num_attention_heads,
                u.num_attention_heads,
            ),
            ("text vocab_size", t.vocab_size, u.vocab_size),
            (
                "head_hidden[0]",
                self.bridgevla.head_hidden[0],
                other.bridgevla.head_hidden[0],
            ),
            (
                "head_hidden[1]",
                self.bridgevla.head_hidden[1],
                other.bridgevla.head_hidden[1],
            ),
        ]
        .into_iter()
        .find(|(_, a, b)| a != b)
        .map(|(name, a, b)| format!("{name} {b}, not {a}"))
    }

    /// Parses `config.json` text; left-out fields take transformers' defaults for
    /// PaliGemma. An error names the field (`text_config.hidden_size`) and the problem.
    pub fn from_json(text: &str) -> Result<Self> {
        let mut de = serde_json::Deserializer::from_str(text);
        serde_path_to_error::deserialize(&mut de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            if inner.is_syntax() || inner.is_eof() {
                ModelError::Config(format!("config.json is not valid JSON: {inner}"))
            } else if path == "." {
                ModelError::Config(inner.to_string())
            } else {
                ModelError::Config(format!("{path}: {inner}"))
            }
        })
    }

    /// Reads `config.json` from a file.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_path(path)?;
        Self::from_json(&text).map_err(|e| match e {
            ModelError::Config(m) => ModelError::Config(format!("{}: {m}", path.display())),
            other => other,
        })
    }

    /// Checks the sizes fit together, and that none is beyond [`MAX_WIDTH`],
    /// [`MAX_LAYERS`] or [`MAX_VOCAB`] (a config is read before any weight: its sizes
    /// decide what is allocated).
    pub fn validate(&self) -> Result<()> {
        self.check_limits()?;
        self.check_relations()
    }

    /// Every size is 1 to its limit.
    fn check_limits(&self) -> Result<()> {
        let (v, t, b) = (&self.vision, &self.text, &self.bridgevla);
        let sizes = [
            ("vision_config.hidden_size", v.hidden_size, MAX_WIDTH),
            (
                "vision_config.intermediate_size",
                v.intermediate_size,
                MAX_WIDTH,
            ),
            (
                "vision_config.num_hidden_layers",
                v.num_hidden_layers,
                MAX_LAYERS,
            ),
            (
                "vision_config.num_attention_heads",
                v.num_attention_heads,
                MAX_WIDTH,
            ),
            ("vision_config.num_channels", v.num_channels, 4),
            ("vision_config.image_size", v.image_size, MAX_IMAGE),
            ("text_config.hidden_size", t.hidden_size, MAX_WIDTH),
            (
                "text_config.intermediate_size",
                t.intermediate_size,
                MAX_WIDTH,
            ),
            (
                "text_config.num_hidden_layers",
                t.num_hidden_layers,
                MAX_LAYERS,
            ),
            (
                "text_config.num_attention_heads",
                t.num_attention_heads,
                MAX_WIDTH,
            ),
            ("text_config.head_dim", t.head_dim, MAX_WIDTH),
            ("text_config.vocab_size", t.vocab_size, MAX_VOCAB),
            ("projection_dim", self.projection_dim, MAX_WIDTH),
            ("bridgevla.head_hidden[0]", b.head_hidden[0], MAX_WIDTH),
            ("bridgevla.head_hidden[1]", b.head_hidden[1], MAX_WIDTH),
            ("bridgevla.rotation_bins", b.rotation_bins, 3600),
        ];
        for (name, value, limit) in sizes {
            if value == 0 || value > limit {
                return Err(ModelError::Config(format!(
                    "{name} is {value}; it must be 1 to {limit}"
                )));
            }
        }
        Ok(())
    }

    /// The sizes fit together (patches tile the image, heads divide the width, ...).
    fn check_relations(&self) -> Result<()> {
        let (v, t) = (&self.vision, &self.text);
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
        serde_json::to_string_pretty(self).unwrap_or_default()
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
    fn the_gripper_state_and_step_enter_the_prompt_only_when_asked() {
        let mut c = BridgeVlaConfig::default();
        let text = |c: &BridgeVlaConfig, open, taken| {
            prompt_text(c, "open the drawer", RobotState::at(open, taken)).unwrap()
        };
        assert_eq!(text(&c, false, 3), "open the drawer");
        c.gripper_state_prompt = true;
        assert_eq!(text(&c, true, 0), "open the drawer. gripper open");
        assert_eq!(text(&c, false, 0), "open the drawer. gripper closed");
        c.step_prompt = true;
        assert_eq!(
            text(&c, false, 1),
            "open the drawer. gripper closed. step 2"
        );
        let unknown = RobotState {
            gripper_open: true,
            actions_taken: None,
        };
        let err = prompt_text(&c, "open the drawer", unknown).unwrap_err();
        assert!(err.contains("step_prompt"), "{err}");
        // Older checkpoints' config.json has no such field: off.
        let mut old: serde_json::Value =
            serde_json::from_str(&PaliGemmaConfig::paligemma_3b_pt_224().to_json()).unwrap();
        let fields = old["bridgevla"].as_object_mut().unwrap();
        assert!(fields.remove("gripper_state_prompt").is_some());
        assert!(fields.remove("step_prompt").is_some());
        let back = PaliGemmaConfig::from_json(&old.to_string()).unwrap();
        assert!(!back.bridgevla.gripper_state_prompt);
        assert!(!back.bridgevla.step_prompt);
    }

    #[test]
    fn the_rope_base_is_read_from_either_layout() {
        let older = r#"{"text_config": {"rope_theta": 50000.0}}"#;
        assert_eq!(
            PaliGemmaConfig::from_json(older).unwrap().text.rope_theta,
            50000.0
        );
        let newer = r#"{"text_config": {"rope_parameters": {"rope_theta": 20000.0}}}"#;
        assert_eq!(
            PaliGemmaConfig::from_json(newer).unwrap().text.rope_theta,
            20000.0
        );
        let neither = PaliGemmaConfig::from_json("{}").unwrap();
        assert_eq!(neither.text.rope_theta, 10000.0);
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
