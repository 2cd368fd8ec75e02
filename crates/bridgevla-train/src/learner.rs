//! The learner: a model, its parameters and optimiser at some step, how a run gets one
//! (random weights, `--init`, or a checkpoint to resume), and the training steps that
//! update it.

use crate::config::TrainConfig;
use crate::ema::{Ema, TRAINING_WEIGHTS, load_training_weights};
use crate::inputs::{Batch, GroundingBatch};
use crate::optim::{AdamW, learning_rate};
use crate::run::{CheckpointState, StepMetrics, checkpoint_dir, resolve_checkpoint};
use crate::{Result, TrainError};
use bridgevla_geom::WithPath;
use bridgevla_model::loss::{ActionTargets, bridgevla_loss, heatmap_loss, position_loss};
use bridgevla_model::siglip::SiglipVision;
use bridgevla_model::tokenizer::instruction_tokenizer;
use bridgevla_model::weights::LoadedParams;
use bridgevla_model::{BridgeVla, PaliGemmaConfig, PromptTokenizer, Translation, preset};
use candle_core::{Device, Tensor, Var};
use std::path::Path;

/// A model, its parameters and optimiser, at some step: what a training step updates.
pub struct Learner {
    pub model: BridgeVla,
    pub params: LoadedParams,
    pub(crate) opt: AdamW,
    pub tokenizer: PromptTokenizer,
    /// Steps taken.
    pub step: usize,
    /// The weights' moving average, with `--ema`.
    pub(crate) ema: Option<Ema>,
}

impl Learner {
    /// A fresh model of `cfg.preset` (random weights from `cfg.seed`) and optimiser.
    pub fn new(cfg: &TrainConfig, device: &Device) -> Result<Self> {
        fresh(cfg, device)
    }

    /// One training step on `batch` (both passes, all losses, backward, clipping,
    /// AdamW at the schedule's rate for this step); counts the step.
    pub fn step_on(&mut self, cfg: &TrainConfig, batch: &Batch) -> Result<StepMetrics> {
        let m = actions_step(self, cfg, batch)?;
        self.step += 1;
        Ok(m)
    }

    /// Runs `f` with the weights a checkpoint holds and evaluation uses: the moving
    /// average with `--ema`, else the optimiser's own.
    pub(crate) fn with_policy_weights<T>(&self, f: impl FnOnce(&Self) -> Result<T>) -> Result<T> {
        match &self.ema {
            Some(ema) => ema.with_average(&self.params.trainable, || f(self)),
            None => f(self),
        }
    }
}

/// AdamW over `trainable`, the vision tower at `cfg.vision_lr_share` of the learning
/// rate when the run gives one.
fn optimiser(trainable: &[(String, Var)], cfg: &TrainConfig) -> Result<AdamW> {
    let mut opt = AdamW::new(trainable.to_vec(), cfg.weight_decay)?;
    if let Some(share) = cfg.vision_lr_share
        && opt.share_lr(|name| name.starts_with(SiglipVision::PREFIX), share) == 0
    {
        return Err(TrainError::Invalid(format!(
            "--vision-lr {share}: no vision tower weights train (the --init checkpoint freezes them; pass --freeze-vision false)"
        )));
    }
    Ok(opt)
}

/// The weights of `cfg.init` (a run folder or a checkpoint folder) with a fresh optimiser.
fn initialised(init: &Path, cfg: &TrainConfig, device: &Device) -> Result<Learner> {
    let dir = resolve_checkpoint(init);
    let mut config = PaliGemmaConfig::from_file(&dir.join("config.json"))?;
    if let Some(on) = cfg.freeze_vision {
        config.bridgevla.freeze_vision = on;
    }
    let (model, params) =
        BridgeVla::from_dir_under(&dir, &config, device, true, cfg.seed, cfg.dtype.dtype())?;
    // The run records its preset: it must be what the weights are.
    if let Some(diff) = preset::preset(&cfg.preset)?.architecture_differs(model.config()) {
        return Err(TrainError::Invalid(format!(
            "{} is not a --preset {} model ({diff}); pass the --preset it was trained with",
            dir.display(),
            cfg.preset
        )));
    }
    if model.config().bridgevla.translation != cfg.translation {
        return Err(TrainError::Invalid(format!(
            "{} has a {:?} translation head, the run asks for {:?}",
            dir.display(),
            model.config().bridgevla.translation,
            cfg.translation
        )));
    }
    let tokenizer = PromptTokenizer::from_file(&dir.join("tokenizer.json"), model.config())?;
    let opt = optimiser(&params.trainable, cfg)?;
    Ok(Learner {
        model,
        params,
        opt,
        tokenizer,
        step: 0,
        ema: None,
    })
}

/// A new run's learner (random or `cfg.init` weights), with the run's prompt convention.
pub(crate) fn fresh(cfg: &TrainConfig, device: &Device) -> Result<Learner> {
    let mut learner = match &cfg.init {
        Some(init) => initialised(init, cfg, device)?,
        None => from_preset(cfg, device)?,
    };
    if let Some(on) = cfg.gripper_state_prompt {
        learner.model.set_gripper_state_prompt(on);
    }
    if let Some(on) = cfg.step_prompt {
        learner.model.set_step_prompt(on);
    }
    learner.ema = cfg
        .ema_decay
        .map(|decay| Ema::new(decay, &learner.params.trainable))
        .transpose()?;
    Ok(learner)
}

fn from_preset(cfg: &TrainConfig, device: &Device) -> Result<Learner> {
    let mut config = preset::preset(&cfg.preset)?;
    config.bridgevla.translation = cfg.translation;
    let tokenizer = instruction_tokenizer()?;
    if tokenizer.get_vocab_size(true) != config.text.vocab_size {
        return Err(TrainError::Invalid(format!(
            "preset {} has a vocabulary of {} tokens; training from scratch needs the instruction tokenizer's ({})",
            cfg.preset,
            config.text.vocab_size,
            tokenizer.get_vocab_size(true)
        )));
    }
    let (model, params) = BridgeVla::random_as(&config, cfg.seed, device, true, cfg.dtype.dtype())?;
    let opt = optimiser(&params.trainable, cfg)?;
    Ok(Learner {
        tokenizer: PromptTokenizer::new(tokenizer, &config),
        model,
        params,
        opt,
        step: 0,
        ema: None,
    })
}

pub(crate) fn restore(run: &Path, cfg: &TrainConfig, device: &Device) -> Result<Learner> {
    let dir = checkpoint_dir(run);
    let state_path = dir.join("state.json");
    let text = std::fs::read_to_string(&state_path).with_path(&state_path)?;
    let saved: CheckpointState =
        serde_json::from_str(&text).map_err(|e| TrainError::json(&state_path, e))?;
    let (model, params) = BridgeVla::from_dir_as(&dir, device, true, cfg.seed, cfg.dtype.dtype())?;
    let tokenizer = PromptTokenizer::from_file(&dir.join("tokenizer.json"), model.config())?;
    let mut opt = optimiser(&params.trainable, cfg)?;
    opt.load(&dir.join("optimizer.safetensors"), saved.step)?;
    // With an average, model.safetensors is the average; the optimiser's weights lie beside.
    let ema = match cfg.ema_decay {
        Some(decay) => {
            let ema = Ema::new(decay, &params.trainable)?;
            load_training_weights(&dir.join(TRAINING_WEIGHTS), &params.trainable)?;
            Some(ema)
        }
        None => None,
    };
    Ok(Learner {
        model,
        params,
        opt,
        tokenizer,
        step: saved.step,
        ema,
    })
}

/// Backward from `total` (already checked finite), clipping, AdamW: (gradient norm, lr).
fn apply_gradients(state: &mut Learner, cfg: &TrainConfig, total: &Tensor) -> Result<(f32, f64)> {
    let grads = total.backward()?;
    let norm = state.opt.grad_norm(&grads)?;
    let scale = if norm > cfg.clip as f32 {
        cfg.clip / norm as f64
    } else {
        1.0
    };
    let lr = learning_rate(state.step, cfg.schedule_span(), cfg.warmup, cfg.lr);
    state.opt.update(&grads, lr, scale)?;
    if let Some(ema) = &mut state.ema {
        ema.update(&state.params.trainable, state.step)?;
    }
    Ok((norm, lr))
}

fn check_finite(loss: f32, step: usize) -> Result<()> {
    if loss.is_finite() {
        Ok(())
    } else {
        Err(TrainError::Invalid(format!(
            "the loss became {loss} at step {step}; lower the learning rate"
        )))
    }
}

/// A stage-1 step: pass 1 on labelled scenes, the translation loss alone (the heatmap
/// cross-entropy, or the position MSE of the regression ablation).
pub(crate) fn grounding_step(
    state: &mut Learner,
    cfg: &TrainConfig,
    b: &GroundingBatch,
) -> Result<StepMetrics> {
    let out = state.model.pass(&b.pixels, &b.prompts)?;
    let total = match &out.translation {
        Translation::Heatmaps(h) => heatmap_loss(h, &b.targets)?,
        Translation::Position(p) => position_loss(p, &b.positions)?,
    };
    let loss = total.to_scalar::<f32>()?;
    check_finite(loss, state.step)?;
    let (grad_norm, lr) = apply_gradients(state, cfg, &total)?;
    Ok(StepMetrics {
        step: state.step,
        loss,
        translation: loss,
        translation_coarse: loss,
        rotation: 0.0,
        gripper: 0.0,
        collision: 0.0,
        lr,
        grad_norm,
        samples_per_s: 0.0,
        grounding: true,
    })
}

/// A stage-2 step: both passes, every loss.
pub(crate) fn actions_step(
    state: &mut Learner,
    cfg: &TrainConfig,
    b: &Batch,
) -> Result<StepMetrics> {
    let model = &state.model;
    let translation_loss = |out: &Translation, pass: usize| match out {
        Translation::Heatmaps(h) => heatmap_loss(h, &b.targets[pass]),
        Translation::Position(p) => position_loss(p, &b.positions[pass]),
    };
    let out1 = model.pass(&b.pixels[0], &b.prompts)?;
    let h1 = translation_loss(&out1.translation, 0)?;
    let out2 = model.pass(&b.pixels[1], &b.prompts)?;
    let h2 = translation_loss(&out2.translation, 1)?;
    let actions = model.actions(&out2.tokens, &b.points, Some(&b.rotation), true)?;
    let targets = ActionTargets {
        rotation: b.rotation.clone(),
        gripper: b.gripper.clone(),
        collision: b.collision.clone(),
    };
    let coarse = h1.to_scalar::<f32>()?;
    let losses = bridgevla_loss((h1 + h2)?, &actions, &targets)?;
    let loss = losses.total.to_scalar::<f32>()?;
    check_finite(loss, state.step)?;
    let (norm, lr) = apply_gradients(state, cfg, &losses.total)?;
    let scalar = |t: &candle_core::Tensor| t.to_scalar::<f32>();
    Ok(StepMetrics {
        step: state.step,
        loss,
        translation: scalar(&losses.translation)?,
        translation_coarse: coarse,
        rotation: scalar(&losses.rotation)?,
        gripper: scalar(&losses.gripper)?,
        collision: scalar(&losses.collision)?,
        lr,
        grad_norm: norm,
        samples_per_s: 0.0,
        grounding: false,
    })
}
