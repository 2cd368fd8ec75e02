//! The BridgeVLA network: the PaliGemma backbone, the heatmap head on its image
//! tokens, and the action heads on per-view features. One network serves both
//! coarse-to-fine passes (the caller renders and zooms; see `bridgevla-geom`).

use crate::config::TranslationHead;
use crate::heads::{HeatmapHead, Mlp, RotationHead, view_features};
use crate::weights::LoadedParams;
use crate::{ModelError, PaliGemma, PaliGemmaConfig, Result, Weights};
use bridgevla_geom::PixelCoord;
use bridgevla_geom::WithPath;
use candle_core::{DType, Device, Tensor};
use std::path::Path;

/// Backbone + heads.
#[derive(Debug, Clone)]
pub struct BridgeVla {
    config: PaliGemmaConfig,
    backbone: PaliGemma,
    translation: TranslationModule,
    gripper: Mlp,
    collision: Mlp,
    rotation: RotationHead,
}

/// The translation head of the configured kind.
#[derive(Debug, Clone)]
enum TranslationModule {
    Heatmap(HeatmapHead),
    /// On the concatenated mean-pooled tokens of the views.
    Regression(Mlp),
}

/// A pass's translation output.
#[derive(Debug, Clone)]
pub enum Translation {
    /// Heatmap logits `[B, V, H, W]` (f32), H = W = the model's image size.
    Heatmaps(Tensor),
    /// The regressed target `[B, 3]` in the pass's cube frame.
    Position(Tensor),
}

/// What one pass of the backbone and the translation head gives.
#[derive(Debug, Clone)]
pub struct PassOutputs {
    pub translation: Translation,
    /// Image tokens `[B, V, D, g, g]`, for the action heads.
    pub tokens: Tensor,
}

impl PassOutputs {
    /// The heatmap logits; an error for a regression model.
    pub fn heatmaps(&self) -> Result<&Tensor> {
        match &self.translation {
            Translation::Heatmaps(h) => Ok(h),
            Translation::Position(_) => Err(ModelError::Input(
                "this model regresses the position; it has no heatmaps".into(),
            )),
        }
    }
}

/// Action head logits.
#[derive(Debug, Clone)]
pub struct ActionOutputs {
    /// `[B, bins]` for the Euler x, y and z bins.
    pub rotation: [Tensor; 3],
    /// `[B, 2]`: index 1 = open.
    pub gripper: Tensor,
    /// `[B, 2]`: index 1 = ignore collisions.
    pub collision: Tensor,
}

impl BridgeVla {
    /// Number of views.
    pub const VIEWS: usize = 3;

    /// Which tensors train under `config`: everything but the frozen parts and the
    /// BatchNorm running statistics.
    pub fn trainable(config: &PaliGemmaConfig) -> impl Fn(&str) -> bool + 'static {
        let b = config.bridgevla.clone();
        move |name: &str| {
            !(name.contains("running_")
                || b.freeze_vision && name.starts_with(crate::siglip::SiglipVision::PREFIX)
                || b.freeze_embeddings && name == crate::gemma::Gemma::EMBED_TOKENS)
        }
    }

    /// Builds the network; head tensors missing from `w` (a plain PaliGemma checkpoint)
    /// are initialised from `seed`.
    pub fn load(w: &mut Weights, config: &PaliGemmaConfig, seed: u64) -> Result<Self> {
        let backbone = PaliGemma::load(w, config)?;
        let d = config.text.hidden_size;
        let features = Self::VIEWS * 2 * d;
        let hidden = config.bridgevla.head_hidden;
        Ok(Self {
            translation: match config.bridgevla.translation {
                TranslationHead::Heatmap => TranslationModule::Heatmap(HeatmapHead::load(
                    w,
                    d,
                    config.vision.patch_size,
                    seed,
                )?),
                TranslationHead::Regression => TranslationModule::Regression(Mlp::load(
                    w,
                    "bridgevla.position",
                    [Self::VIEWS * d, hidden[0], hidden[1], 3],
                    seed,
                )?),
            },
            gripper: Mlp::load(
                w,
                "bridgevla.gripper",
                [features, hidden[0], hidden[1], 2],
                seed,
            )?,
            collision: Mlp::load(
                w,
                "bridgevla.collision",
                [features, hidden[0], hidden[1], 2],
                seed,
            )?,
            rotation: RotationHead::load(
                w,
                features,
                hidden,
                config.bridgevla.rotation_bins,
                seed,
            )?,
            backbone,
            config: config.clone(),
        })
    }

    /// A new network with random weights (deterministic from `seed`); trainable
    /// parameters are `Var`s when `train`.
    pub fn random(
        config: &PaliGemmaConfig,
        seed: u64,
        device: &Device,
        train: bool,
    ) -> Result<(Self, LoadedParams)> {
        Self::random_as(config, seed, device, train, DType::F32)
    }

    /// [`BridgeVla::random`] with the backbone's frozen parts in `dtype`
    /// ([`Weights::with_backbone_dtype`]).
    pub fn random_as(
        config: &PaliGemmaConfig,
        seed: u64,
        device: &Device,
        train: bool,
        dtype: DType,
    ) -> Result<(Self, LoadedParams)> {
        let mut w = Weights::random(seed, device).with_backbone_dtype(dtype);
        if train {
            w = w.with_trainable(Self::trainable(config));
        }
        let model = Self::load(&mut w, config, seed)?;
        Ok((model, w.finish()?))
    }

    /// Loads a checkpoint folder (a BridgeVLA checkpoint, or a PaliGemma one whose heads
    /// are then initialised from `seed`).
    pub fn from_dir(
        dir: &Path,
        device: &Device,
        train: bool,
        seed: u64,
    ) -> Result<(Self, LoadedParams)> {
        Self::from_dir_as(dir, device, train, seed, DType::F32)
    }

    /// [`BridgeVla::from_dir`] with the backbone in `dtype` (bf16 halves its memory and,
    /// on GPUs, its time); the heads stay f32, and so do trained tensors when `train`
    /// (mixed precision: [`Weights::with_backbone_dtype`]).
    pub fn from_dir_as(
        dir: &Path,
        device: &Device,
        train: bool,
        seed: u64,
        dtype: DType,
    ) -> Result<(Self, LoadedParams)> {
        let config = PaliGemmaConfig::from_file(&dir.join("config.json"))?;
        Self::from_dir_under(dir, &config, device, train, seed, dtype)
    }

    /// [`BridgeVla::from_dir_as`] under `config` instead of the folder's own
    /// `config.json`: the same architecture (the weights' shapes are checked), other
    /// settings, such as which parts train (`train --freeze-vision`).
    pub fn from_dir_under(
        dir: &Path,
        config: &PaliGemmaConfig,
        device: &Device,
        train: bool,
        seed: u64,
        dtype: DType,
    ) -> Result<(Self, LoadedParams)> {
        let mut w = Weights::from_dir(dir, device)?.with_backbone_dtype(dtype);
        if train {
            w = w.with_trainable(Self::trainable(config));
        }
        let model = Self::load(&mut w, config, seed)?;
        Ok((model, w.finish()?))
    }

    /// Writes `config.json` and `model.safetensors` into `dir`.
    pub fn save(&self, params: &LoadedParams, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).with_path(dir)?;
        let cfg = dir.join("config.json");
        bridgevla_geom::atomic::write(&cfg, self.config.to_json().as_bytes()).with_path(&cfg)?;
        params.save(&dir.join("model.safetensors"))
    }

    pub fn config(&self) -> &PaliGemmaConfig {
        &self.config
    }

    /// Whether prompts carry the gripper state (see
    /// [`crate::BridgeVlaConfig::gripper_state_prompt`]): a convention of how the
    /// network is fed, not of its weights, so fine-tuning may choose it.
    pub fn set_gripper_state_prompt(&mut self, on: bool) {
        self.config.bridgevla.gripper_state_prompt = on;
    }

    /// Whether prompts carry the step (see [`crate::BridgeVlaConfig::step_prompt`]),
    /// chosen by fine-tuning as the gripper state is.
    pub fn set_step_prompt(&mut self, on: bool) {
        self.config.bridgevla.step_prompt = on;
    }

    /// Records what the policy is trained on ([`crate::TrainedOn`]), saved with it.
    pub fn set_trained_on(&mut self, trained_on: crate::TrainedOn) {
        self.config.bridgevla.trained_on = Some(trained_on);
    }

    pub fn backbone(&self) -> &PaliGemma {
        &self.backbone
    }

    /// One pass: images `[B, V, C, H, W]` and prompts -> the translation output and
    /// image tokens.
    pub fn pass(&self, pixels: &Tensor, prompts: &[Vec<u32>]) -> Result<PassOutputs> {
        let (b, v, _, _, _) = pixels.dims5()?;
        // The heads run in f32 whatever the backbone's type.
        let hidden = self
            .backbone
            .forward(pixels, prompts)?
            .to_dtype(DType::F32)?;
        let g = self.config.vision.grid();
        let d = self.config.text.hidden_size;
        // The backbone's image tokens are channels-last already: the heatmap head's layout.
        let grid = hidden.narrow(1, 0, v * g * g)?.reshape((b * v, g, g, d))?;
        let translation = match &self.translation {
            TranslationModule::Heatmap(head) => {
                let size = g * self.config.vision.patch_size;
                Translation::Heatmaps(head.forward_nhwc(&grid)?.reshape((b, v, size, size))?)
            }
            TranslationModule::Regression(mlp) => {
                let pooled = grid
                    .reshape((b, v, g * g, d))?
                    .mean(2)?
                    .reshape((b, v * d))?;
                Translation::Position(mlp.forward(&pooled)?)
            }
        };
        let tokens = grid
            .reshape((b, v, g, g, d))?
            .permute((0, 1, 4, 2, 3))?
            .contiguous()?;
        Ok(PassOutputs {
            translation,
            tokens,
        })
    }

    /// The action heads on the features at `points[b][view]` (heatmap pixels: the
    /// ground-truth target in training, the predicted peak at test time).
    pub fn actions(
        &self,
        tokens: &Tensor,
        points: &[Vec<PixelCoord>],
        teacher: Option<&[[usize; 3]]>,
        train: bool,
    ) -> Result<ActionOutputs> {
        let features = view_features(tokens, points, self.config.vision.patch_size)?;
        Ok(ActionOutputs {
            rotation: self.rotation.forward(&features, teacher, train)?,
            gripper: self.gripper.forward(&features)?,
            collision: self.collision.forward(&features)?,
        })
    }
}
