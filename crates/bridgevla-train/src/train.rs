//! The fine-tuning loop and its run folder.
//!
//! ```text
//! RUN/config.json         the TrainConfig (what `--resume` reads back, and what a resumed
//!                         run's config must match: [`TrainConfig::check_continues`])
//! RUN/metrics.jsonl       one line per step: losses, learning rate, gradient norm, samples/s
//! RUN/loss.png            loss curves
//! RUN/checkpoint/         config.json, model.safetensors, tokenizer.json,
//!                         optimizer.safetensors, state.json (written to a temporary
//!                         folder, then swapped in: a kill -9 leaves the last whole one)
//! ```
//!
//! The batch of step `s` depends only on the run seed and `s`, so a resumed run sees
//! exactly the data the uninterrupted run would have.

use crate::inputs::{Batch, GroundingBatch, GroundingInputs, Inputs, Preparer};
use crate::optim::{AdamW, learning_rate};
use crate::samples::Dataset;
use crate::validate::{GROUNDING_SERIES, grounding_accuracy};
use crate::{Result, TrainError};
use bridgevla_data::fused_cloud;
use bridgevla_geom::WorldPoint;
use bridgevla_model::loss::{ActionTargets, bridgevla_loss, heatmap_loss, position_loss};
use bridgevla_model::tokenizer::instruction_tokenizer;
use bridgevla_model::weights::LoadedParams;
use bridgevla_model::{BridgeVla, PromptTokenizer, preset};
use bridgevla_model::{Translation, TranslationHead};
use bridgevla_sim::grounding::grounding_scene;
use candle_core::Device;
use candle_core::Tensor;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What a run learns.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// Stage 1 of the paper: heatmaps of named objects in labelled random scenes
    /// ([`bridgevla_sim::grounding`]); pass 1 only, the translation loss alone.
    Grounding,
    /// Stage 2: keyframe actions from demos (both passes, every head).
    #[default]
    Actions,
}

/// Camera size of the generated grounding scenes (the benchmark's).
pub const GROUNDING_CAMERA_SIZE: usize = 128;

/// Everything that defines a run. Fields left out of a `config.json` take
/// [`TrainConfig::default`], where every default lives (the command line reads them too).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct TrainConfig {
    pub data: PathBuf,
    pub tasks: Vec<String>,
    /// Demos per task to use (all when `None`).
    pub demos: Option<usize>,
    pub preset: String,
    pub steps: usize,
    /// Steps the learning-rate schedule spans, when longer than `steps`: the run stops
    /// part-way down the cosine, at a still-high rate (a stage-1 checkpoint a third of
    /// the way down a 3000-step schedule, say).
    pub schedule_steps: Option<usize>,
    pub batch: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// Steps of linear warmup to `lr`, before the cosine decay to 10 % of it.
    pub warmup: usize,
    /// AdamW's decoupled weight decay.
    pub weight_decay: f64,
    /// The gradient's global norm is clipped to this.
    pub clip: f64,
    pub seed: u64,
    pub save_every: usize,
    /// Data-loading threads.
    pub workers: usize,
    /// Evaluate the policy on the training tasks at every checkpoint whose step is a
    /// multiple of this (and at the end): `success.jsonl` and `success.png`.
    pub eval_every: Option<usize>,
    /// Episodes per task of those evaluations (one seed).
    pub eval_episodes: usize,
    /// Heatmaps (BridgeVLA) or the position-regression ablation.
    pub translation: TranslationHead,
    pub stage: Stage,
    /// Start from this run's (or checkpoint folder's) weights instead of random ones:
    /// stage 2 from stage 1. The optimiser starts fresh.
    pub init: Option<PathBuf>,
    /// In stage 2, make every `k`-th step a grounding step (as in stage 1), so that
    /// fine-tuning keeps the grounding (without it, fine-tuning erases what stage 1
    /// learnt: docs/results.md).
    pub grounding_every: Option<usize>,
    /// Whether prompts carry the gripper state
    /// ([`bridgevla_model::BridgeVlaConfig::gripper_state_prompt`]); `None` keeps the
    /// preset's (or the `init` checkpoint's) choice.
    pub gripper_state_prompt: Option<bool>,
}

/// One line of `success.jsonl`: the evaluation at a training step.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SuccessPoint {
    /// Steps trained.
    pub step: usize,
    /// Success rate per task.
    pub tasks: BTreeMap<String, f64>,
    pub mean: f64,
}

impl Default for TrainConfig {
    /// The recipe of docs/results.md, on no data yet (other batch sizes were not compared).
    fn default() -> Self {
        Self {
            data: PathBuf::new(),
            tasks: Vec::new(),
            demos: None,
            preset: "small".into(),
            steps: 1000,
            schedule_steps: None,
            batch: 8,
            lr: 1e-3,
            warmup: 50,
            weight_decay: 1e-4,
            clip: 1.0,
            seed: 0,
            save_every: 100,
            workers: 2,
            eval_every: None,
            eval_episodes: 10,
            translation: TranslationHead::Heatmap,
            stage: Stage::Actions,
            init: None,
            grounding_every: None,
            gripper_state_prompt: None,
        }
    }
}

impl TrainConfig {
    /// Defaults for `preset` on the data in `data`.
    pub fn new(data: PathBuf, tasks: Vec<String>, preset: &str) -> Self {
        Self {
            data,
            tasks,
            preset: preset.to_string(),
            ..Self::default()
        }
    }

    /// Defaults for a stage-1 (grounding) run of `preset`: its evaluations are held-out
    /// scenes, cheaper than episodes, so there are more of them.
    pub fn grounding(preset: &str) -> Self {
        Self {
            stage: Stage::Grounding,
            eval_episodes: 100,
            preset: preset.to_string(),
            ..Self::default()
        }
    }

    /// Whether step `step` trains grounding (every step of stage 1; every
    /// `grounding_every`-th of stage 2).
    fn is_grounding_step(&self, step: usize) -> bool {
        self.stage == Stage::Grounding
            || self
                .grounding_every
                .is_some_and(|k| (step + 1).is_multiple_of(k))
    }

    /// Refuses settings no run can use, naming each by its command-line flag.
    fn check(&self) -> Result<()> {
        let bad = |m: String| Err(TrainError::Invalid(m));
        if self.tasks.is_empty() && self.stage == Stage::Actions {
            return bad("no tasks to train on".into());
        }
        if self.grounding_every.is_some_and(|k| k < 2) {
            return bad(
                "--grounding-every must be at least 2 (every step would be grounding: use pretrain)"
                    .into(),
            );
        }
        if self.eval_every == Some(0) || self.eval_episodes == 0 {
            return bad(
                "--eval-every and --eval-episodes (--eval-scenes) must be at least 1".into(),
            );
        }
        for (flag, value) in [
            ("--batch", self.batch),
            ("--steps", self.steps),
            ("--save-every", self.save_every),
            ("--workers", self.workers),
        ] {
            if value == 0 {
                return bad(format!("{flag} must be at least 1"));
            }
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad(format!("--lr must be positive, got {}", self.lr));
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return bad(format!(
                "--weight-decay must be 0 or more, got {}",
                self.weight_decay
            ));
        }
        if !(self.clip.is_finite() && self.clip > 0.0) {
            return bad(format!("--clip must be positive, got {}", self.clip));
        }
        if let Some(span) = self.schedule_steps.filter(|&span| span < self.steps) {
            return bad(format!(
                "--schedule-steps ({span}) must be at least --steps ({})",
                self.steps
            ));
        }
        Ok(())
    }

    /// Checks that `self` may continue the run that was started with `stored`: every
    /// field that decides what the run learns (data, tasks, seed, batch, learning
    /// rate, stage, init, ...) must match. `steps` may change (to extend a run or
    /// stop it sooner), as may what only decides how it is run and watched (save_every,
    /// workers, eval_every, eval_episodes). Without this a resumed run would report
    /// the stored policy under a config that did not make it. The error names the
    /// field by its command-line flag.
    pub fn check_continues(&self, stored: &TrainConfig) -> Result<()> {
        // Destructured without `..`: a new field must be sorted here, learned or free.
        let TrainConfig {
            data,
            tasks,
            demos,
            preset,
            steps: _,
            schedule_steps,
            batch,
            lr,
            warmup,
            weight_decay,
            clip,
            seed,
            save_every: _,
            workers: _,
            eval_every: _,
            eval_episodes: _,
            translation,
            stage,
            init,
            grounding_every,
            gripper_state_prompt,
        } = self;
        let s = stored;
        let found = [
            differs("--data", data, &s.data),
            differs("--tasks", tasks, &s.tasks),
            differs("--demos", demos, &s.demos),
            differs("--preset", preset, &s.preset),
            differs("--schedule-steps", schedule_steps, &s.schedule_steps),
            differs("--batch", batch, &s.batch),
            differs("--lr", lr, &s.lr),
            differs("--warmup", warmup, &s.warmup),
            differs("--weight-decay", weight_decay, &s.weight_decay),
            differs("--clip", clip, &s.clip),
            differs("--seed", seed, &s.seed),
            differs("--translation", translation, &s.translation),
            differs("the stage (train or pretrain)", stage, &s.stage),
            differs("--init", init, &s.init),
            differs("--grounding-every", grounding_every, &s.grounding_every),
            differs(
                "--gripper-state-prompt",
                gripper_state_prompt,
                &s.gripper_state_prompt,
            ),
        ];
        match found.into_iter().flatten().next() {
            Some(message) => Err(TrainError::Invalid(format!(
                "{message} (resuming it would mix two runs)"
            ))),
            None => Ok(()),
        }
    }

    /// Steps the learning-rate schedule spans.
    pub fn schedule_span(&self) -> usize {
        self.schedule_steps.unwrap_or(self.steps)
    }
}

/// "the run was started with FLAG = stored, not new" when the two differ.
fn differs<T: PartialEq + Serialize>(flag: &str, new: &T, stored: &T) -> Option<String> {
    let shown = |v: &T| match serde_json::to_value(v) {
        Ok(serde_json::Value::Null) => "none".to_string(),
        Ok(serde_json::Value::String(text)) => text,
        Ok(value) => value.to_string(),
        Err(_) => "?".to_string(),
    };
    (new != stored).then(|| {
        format!(
            "the run was started with {flag} = {}, not {}",
            shown(stored),
            shown(new)
        )
    })
}

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct StepMetrics {
    pub step: usize,
    pub loss: f32,
    /// Heatmap cross-entropy (or, for the regression ablation, the position MSE),
    /// summed over both passes.
    #[serde(alias = "heatmap")]
    pub translation: f32,
    /// The pass-1 (whole workspace) part of `translation`; the rest is pass 2's.
    #[serde(default)]
    pub translation_coarse: f32,
    pub rotation: f32,
    pub gripper: f32,
    pub collision: f32,
    pub lr: f64,
    pub grad_norm: f32,
    pub samples_per_s: f32,
    /// A grounding step (stage 1, or interleaved by `grounding_every`): only the
    /// translation term is trained, the other terms read 0.
    #[serde(default)]
    pub grounding: bool,
}

/// The checkpoint folder of a run.
pub fn checkpoint_dir(run: &Path) -> PathBuf {
    run.join("checkpoint")
}

/// `path`'s checkpoint folder when `path` is a run folder, else `path` itself (the
/// commands take either).
pub fn resolve_checkpoint(path: &Path) -> PathBuf {
    if checkpoint_dir(path).is_dir() {
        checkpoint_dir(path)
    } else {
        path.to_path_buf()
    }
}

#[derive(Serialize, Deserialize)]
struct CheckpointState {
    step: usize,
}

fn mix(seed: u64, step: usize, item: usize) -> u64 {
    let mut z = seed
        ^ (step as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
        ^ (item as u64).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The inputs of item `item` of step `step`: a task drawn uniformly, then a pair of it.
fn make_item(
    data: &Dataset,
    prep: &Preparer,
    seed: u64,
    step: usize,
    item: usize,
) -> Result<Inputs> {
    let mut rng = ChaCha8Rng::seed_from_u64(mix(seed, step, item));
    let task = rng.random_range(0..data.by_task.len());
    let pairs = &data.by_task[task];
    let pair = pairs[rng.random_range(0..pairs.len())];
    let sample = data.sample(pair, rng.random_range(0..16), &prep.bounds)?;
    prep.training(&sample, rng.random())
}

/// Objects asked about per grounding scene in one batch: the same views with different
/// phrases and targets make the words matter (and a scene costs more to make than a
/// sample).
const OBJECTS_PER_SCENE: usize = 4;

/// The grounding items of step `step`: fresh labelled scenes, up to
/// [`OBJECTS_PER_SCENE`] of each one's objects, each with its own augmentation.
fn grounding_items(
    prep: &Preparer,
    cfg: &TrainConfig,
    step: usize,
) -> Result<Vec<GroundingInputs>> {
    let mut items = Vec::with_capacity(cfg.batch);
    let mut scene_index = 0;
    while items.len() < cfg.batch {
        let mut rng = ChaCha8Rng::seed_from_u64(mix(cfg.seed, step, scene_index));
        scene_index += 1;
        let scene = grounding_scene(rng.random(), GROUNDING_CAMERA_SIZE)?;
        let cloud = fused_cloud(&scene.cameras)?;
        let mut objects: Vec<_> = scene.objects.iter().collect();
        objects.shuffle(&mut rng);
        let take = OBJECTS_PER_SCENE.min(cfg.batch - items.len());
        for object in objects.into_iter().take(take) {
            items.push(prep.grounding(
                &cloud,
                WorldPoint(object.centre),
                &object.phrase,
                rng.random(),
            )?);
        }
    }
    Ok(items)
}

/// One step's batch.
enum Work {
    Actions(Batch),
    Grounding(GroundingBatch),
}

/// The batch of step `step`; `demos` is `None` only in stage 1, which never reads it.
fn make_batch(
    demos: Option<&Dataset>,
    prep: &Preparer,
    cfg: &TrainConfig,
    step: usize,
) -> Result<Work> {
    match demos {
        Some(data) if !cfg.is_grounding_step(step) => {
            let items = (0..cfg.batch)
                .map(|i| make_item(data, prep, cfg.seed, step, i))
                .collect::<Result<Vec<_>>>()?;
            Ok(Work::Actions(Batch::stack(&items)?))
        }
        _ => Ok(Work::Grounding(GroundingBatch::stack(&grounding_items(
            prep, cfg, step,
        )?)?)),
    }
}

/// A model, its parameters and optimiser, at some step: what a training step updates.
pub struct Learner {
    pub model: BridgeVla,
    pub params: LoadedParams,
    opt: AdamW,
    pub tokenizer: PromptTokenizer,
    /// Steps taken.
    pub step: usize,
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
}

/// The weights of `cfg.init` (a run folder or a checkpoint folder) with a fresh optimiser.
fn initialised(init: &Path, cfg: &TrainConfig, device: &Device) -> Result<Learner> {
    let dir = resolve_checkpoint(init);
    let (model, params) = BridgeVla::from_dir(&dir, device, true, cfg.seed)?;
    if model.config().bridgevla.translation != cfg.translation {
        return Err(TrainError::Invalid(format!(
            "{} has a {:?} translation head, the run asks for {:?}",
            dir.display(),
            model.config().bridgevla.translation,
            cfg.translation
        )));
    }
    let tokenizer = PromptTokenizer::from_file(&dir.join("tokenizer.json"), model.config())?;
    let opt = AdamW::new(params.trainable.clone(), cfg.weight_decay)?;
    Ok(Learner {
        model,
        params,
        opt,
        tokenizer,
        step: 0,
    })
}

/// A new run's learner (random or `cfg.init` weights), with the run's prompt convention.
fn fresh(cfg: &TrainConfig, device: &Device) -> Result<Learner> {
    let mut learner = match &cfg.init {
        Some(init) => initialised(init, cfg, device)?,
        None => from_preset(cfg, device)?,
    };
    if let Some(on) = cfg.gripper_state_prompt {
        learner.model.set_gripper_state_prompt(on);
    }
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
    let (model, params) = BridgeVla::random(&config, cfg.seed, device, true)?;
    let opt = AdamW::new(params.trainable.clone(), cfg.weight_decay)?;
    Ok(Learner {
        tokenizer: PromptTokenizer::new(tokenizer, &config),
        model,
        params,
        opt,
        step: 0,
    })
}

fn restore(run: &Path, cfg: &TrainConfig, device: &Device) -> Result<Learner> {
    let dir = checkpoint_dir(run);
    let state_path = dir.join("state.json");
    let text = std::fs::read_to_string(&state_path).map_err(|e| TrainError::io(&state_path, e))?;
    let saved: CheckpointState =
        serde_json::from_str(&text).map_err(|e| TrainError::io(&state_path, e))?;
    let (model, params) = BridgeVla::from_dir(&dir, device, true, cfg.seed)?;
    let tokenizer = PromptTokenizer::from_file(&dir.join("tokenizer.json"), model.config())?;
    let mut opt = AdamW::new(params.trainable.clone(), cfg.weight_decay)?;
    opt.load(&dir.join("optimizer.safetensors"), saved.step)?;
    Ok(Learner {
        model,
        params,
        opt,
        tokenizer,
        step: saved.step,
    })
}

fn save_checkpoint(run: &Path, state: &Learner) -> Result<()> {
    let dir = checkpoint_dir(run);
    let tmp = run.join("checkpoint.tmp");
    let old = run.join("checkpoint.old");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| TrainError::io(&tmp, e))?;
    }
    state.model.save(&state.params, &tmp)?;
    let tok = tmp.join("tokenizer.json");
    state
        .tokenizer
        .tokenizer()
        .save(&tok, false)
        .map_err(|e| TrainError::io(&tok, e))?;
    state.opt.save(&tmp.join("optimizer.safetensors"))?;
    let s = tmp.join("state.json");
    std::fs::write(
        &s,
        serde_json::to_string(&CheckpointState { step: state.step }).unwrap_or_default(),
    )
    .map_err(|e| TrainError::io(&s, e))?;
    if dir.exists() {
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(|e| TrainError::io(&old, e))?;
        }
        std::fs::rename(&dir, &old).map_err(|e| TrainError::io(&dir, e))?;
    }
    std::fs::rename(&tmp, &dir).map_err(|e| TrainError::io(&tmp, e))?;
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(|e| TrainError::io(&old, e))?;
    }
    Ok(())
}

/// Reads `metrics.jsonl`, keeping only steps before `before` (a resumed run redoes the rest).
pub fn read_metrics(run: &Path, before: usize) -> Result<Vec<StepMetrics>> {
    let path = run.join("metrics.jsonl");
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(Vec::new());
    };
    Ok(text
        .lines()
        .filter_map(|l| serde_json::from_str::<StepMetrics>(l).ok())
        .filter(|m| m.step < before)
        .collect())
}

fn write_metrics(run: &Path, metrics: &[StepMetrics]) -> Result<()> {
    write_lines(&run.join("metrics.jsonl"), metrics)
}

fn write_lines<T: Serialize>(path: &Path, items: &[T]) -> Result<()> {
    let mut text = String::new();
    for m in items {
        text.push_str(&serde_json::to_string(m).unwrap_or_default());
        text.push('\n');
    }
    std::fs::write(path, text).map_err(|e| TrainError::io(path, e))
}

/// Reads `success.jsonl`, keeping evaluations at steps up to `upto`.
pub fn read_successes(run: &Path, upto: usize) -> Result<Vec<SuccessPoint>> {
    let Ok(text) = std::fs::read_to_string(run.join("success.jsonl")) else {
        return Ok(Vec::new());
    };
    Ok(text
        .lines()
        .filter_map(|l| serde_json::from_str::<SuccessPoint>(l).ok())
        .filter(|p| p.step <= upto)
        .collect())
}

/// Evaluates the current model on the training tasks (one seed, `eval_episodes` each,
/// the benchmark's 128^2 cameras), appends to `success.jsonl`, redraws `success.png`.
fn evaluate_now(
    run: &Path,
    state: &Learner,
    cfg: &TrainConfig,
    tasks: &[&'static dyn bridgevla_sim::Task],
    device: &Device,
    successes: &mut Vec<SuccessPoint>,
) -> Result<SuccessPoint> {
    let policy = crate::Policy::new(state.model.clone(), state.tokenizer.clone(), device)?;
    let point = match cfg.stage {
        Stage::Actions => {
            let agent = crate::eval::Agent::Model(&policy);
            let report =
                crate::eval::evaluate(&agent, tasks, cfg.eval_episodes, 1, 128, None, &|| {})?;
            SuccessPoint {
                step: state.step,
                tasks: report
                    .tasks
                    .iter()
                    .map(|(name, r)| (name.clone(), r.success_mean))
                    .collect(),
                mean: report.mean,
            }
        }
        Stage::Grounding => {
            let r = grounding_accuracy(&policy, cfg.eval_episodes, GROUNDING_CAMERA_SIZE)?;
            let [hits, object] = GROUNDING_SERIES.map(String::from);
            SuccessPoint {
                step: state.step,
                tasks: BTreeMap::from([(hits, r.hits), (object, r.right_object)]),
                mean: r.hits,
            }
        }
    };
    successes.retain(|p| p.step != point.step);
    successes.push(point.clone());
    write_lines(&run.join("success.jsonl"), successes)?;
    let steps: Vec<f32> = successes.iter().map(|p| p.step as f32).collect();
    let mut series = vec![(
        "mean".to_string(),
        [0, 0, 0],
        successes.iter().map(|p| p.mean as f32).collect::<Vec<_>>(),
    )];
    let palette = [
        [200, 30, 30],
        [30, 90, 200],
        [30, 160, 60],
        [200, 140, 0],
        [140, 40, 160],
        [0, 150, 150],
    ];
    let names = match cfg.stage {
        Stage::Actions => cfg.tasks.clone(),
        Stage::Grounding => GROUNDING_SERIES.map(String::from).to_vec(),
    };
    for (i, task) in names.iter().enumerate() {
        let values = successes
            .iter()
            .map(|p| p.tasks.get(task).copied().unwrap_or(0.0) as f32)
            .collect();
        series.push((task.clone(), palette[i % palette.len()], values));
    }
    crate::plot::success_curve(&run.join("success.png"), &steps, &series)?;
    Ok(point)
}

fn plot(run: &Path, metrics: &[StepMetrics]) -> Result<()> {
    // Grounding steps are drawn as their own curve (gaps elsewhere: the plot skips NaN).
    let get = |grounding: bool, f: fn(&StepMetrics) -> f32| {
        metrics
            .iter()
            .map(|m| {
                if m.grounding == grounding {
                    f(m)
                } else {
                    f32::NAN
                }
            })
            .collect::<Vec<_>>()
    };
    let mut series = vec![
        ("total", [0, 0, 0], get(false, |m| m.loss)),
        ("translation", [200, 30, 30], get(false, |m| m.translation)),
        (
            "translation, pass 1",
            [230, 130, 130],
            get(false, |m| m.translation_coarse),
        ),
        ("rotation", [30, 90, 200], get(false, |m| m.rotation)),
        ("gripper", [30, 160, 60], get(false, |m| m.gripper)),
        ("collision", [200, 140, 0], get(false, |m| m.collision)),
    ];
    if metrics.iter().any(|m| m.grounding) {
        series.push(("grounding", [140, 40, 160], get(true, |m| m.translation)));
    }
    crate::plot::loss_curves(&run.join("loss.png"), &series)
}

/// What a caller sees of the run as it goes.
pub trait Progress {
    fn start(&mut self, first_step: usize, total: usize);
    /// Called after every step; returning `false` stops the run there (as an
    /// interruption would: what is after the last checkpoint is redone on resume).
    fn step(&mut self, metrics: &StepMetrics) -> bool;
    fn checkpoint(&mut self, step: usize);
    /// Called after each evaluation during training (`eval_every`).
    fn evaluated(&mut self, _point: &SuccessPoint) {}
}

/// Trains (or, when `RUN/checkpoint` exists and `resume`, continues) the run in `run`.
pub fn train(
    run: &Path,
    cfg: &TrainConfig,
    resume: bool,
    device: &Device,
    progress: &mut dyn Progress,
) -> Result<Vec<StepMetrics>> {
    cfg.check()?;
    std::fs::create_dir_all(run).map_err(|e| TrainError::io(run, e))?;
    let cfg_path = run.join("config.json");
    let mut state = if resume && checkpoint_dir(run).join("state.json").is_file() {
        if cfg_path.is_file() {
            let text =
                std::fs::read_to_string(&cfg_path).map_err(|e| TrainError::io(&cfg_path, e))?;
            let stored: TrainConfig =
                serde_json::from_str(&text).map_err(|e| TrainError::io(&cfg_path, e))?;
            cfg.check_continues(&stored).map_err(|e| {
                TrainError::Invalid(format!("{}: {e}; choose another folder", run.display()))
            })?;
        }
        let state = restore(run, cfg, device)?;
        if state.step > cfg.steps {
            return Err(TrainError::Invalid(format!(
                "{} is at step {}, beyond the {} steps asked for",
                run.display(),
                state.step,
                cfg.steps
            )));
        }
        state
    } else {
        if checkpoint_dir(run).exists() && !resume {
            return Err(TrainError::Invalid(format!(
                "{} already holds a run; pass --resume to continue it or choose another folder",
                run.display()
            )));
        }
        fresh(cfg, device)?
    };
    std::fs::write(
        &cfg_path,
        serde_json::to_string_pretty(cfg).unwrap_or_default(),
    )
    .map_err(|e| TrainError::io(&cfg_path, e))?;
    let demos = match cfg.stage {
        Stage::Actions => Some(Dataset::open(&cfg.data, &cfg.tasks, cfg.demos)?),
        Stage::Grounding => None,
    };
    let prep = Preparer::new(state.model.config(), state.tokenizer.clone(), device)?;
    let mut metrics = read_metrics(run, state.step)?;
    write_metrics(run, &metrics)?;
    let mut successes = read_successes(run, state.step)?;
    write_lines(&run.join("success.jsonl"), &successes)?;
    let eval_tasks = cfg
        .tasks
        .iter()
        .map(|t| bridgevla_sim::tasks::by_name(t))
        .collect::<std::result::Result<Vec<_>, _>>()?;
    let metrics_path = run.join("metrics.jsonl");
    progress.start(state.step, cfg.steps);
    let first = state.step;
    let workers = cfg.workers.max(1);
    let mut result = Ok(());
    std::thread::scope(|scope| {
        let (tx, rx) = std::sync::mpsc::sync_channel::<(usize, Result<Work>)>(2 * workers);
        for w in 0..workers {
            let tx = tx.clone();
            let (demos, prep) = (demos.as_ref(), &prep);
            scope.spawn(move || {
                for step in (first + w..cfg.steps).step_by(workers) {
                    if tx.send((step, make_batch(demos, prep, cfg, step))).is_err() {
                        break;
                    }
                }
            });
        }
        drop(tx);
        let mut waiting: BTreeMap<usize, Result<Work>> = BTreeMap::new();
        let mut keep_going = true;
        while keep_going && state.step < cfg.steps {
            let batch = loop {
                if let Some(b) = waiting.remove(&state.step) {
                    break Some(b);
                }
                match rx.recv() {
                    Ok((s, b)) => {
                        waiting.insert(s, b);
                    }
                    Err(_) => break None,
                }
            };
            let Some(batch) = batch else {
                result = Err(TrainError::Invalid("the data loaders stopped early".into()));
                break;
            };
            let started = Instant::now();
            let outcome = batch.and_then(|work| match work {
                Work::Actions(b) => actions_step(&mut state, cfg, &b),
                Work::Grounding(b) => grounding_step(&mut state, cfg, &b),
            });
            match outcome {
                Ok(mut m) => {
                    m.samples_per_s = cfg.batch as f32 / started.elapsed().as_secs_f32().max(1e-6);
                    keep_going = progress.step(&m);
                    if let Err(e) = append_line(
                        &metrics_path,
                        &serde_json::to_string(&m).unwrap_or_default(),
                    ) {
                        result = Err(e);
                        break;
                    }
                    metrics.push(m);
                }
                Err(e) => {
                    result = Err(e);
                    break;
                }
            }
            state.step += 1;
            if state.step % cfg.save_every == 0 || state.step == cfg.steps {
                let saved = save_checkpoint(run, &state).and_then(|()| plot(run, &metrics));
                if let Err(e) = saved {
                    result = Err(e);
                    break;
                }
                progress.checkpoint(state.step);
                let due = cfg
                    .eval_every
                    .is_some_and(|n| state.step % n == 0 || state.step == cfg.steps);
                if due {
                    match evaluate_now(run, &state, cfg, &eval_tasks, device, &mut successes) {
                        Ok(point) => progress.evaluated(&point),
                        Err(e) => {
                            result = Err(e);
                            break;
                        }
                    }
                }
            }
        }
        // Unblock the loaders so that the scope can end.
        drop(rx);
    });
    result?;
    Ok(metrics)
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
fn grounding_step(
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
fn actions_step(state: &mut Learner, cfg: &TrainConfig, b: &Batch) -> Result<StepMetrics> {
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

fn append_line(path: &Path, line: &str) -> Result<()> {
    use std::io::Write;
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| TrainError::io(path, e))?;
    writeln!(f, "{line}").map_err(|e| TrainError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn started() -> TrainConfig {
        TrainConfig::new(
            PathBuf::from("/demos"),
            vec!["push_buttons".into()],
            "small",
        )
    }

    #[test]
    fn a_config_file_takes_the_defaults_it_leaves_out() {
        let cfg: TrainConfig =
            serde_json::from_str(r#"{"data": "/d", "tasks": ["push_buttons"], "lr": 0.002}"#)
                .unwrap();
        let expected = TrainConfig {
            lr: 0.002,
            ..TrainConfig::new("/d".into(), vec!["push_buttons".into()], "small")
        };
        assert_eq!(cfg, expected);
        let back: TrainConfig =
            serde_json::from_str(&serde_json::to_string(&cfg).unwrap()).unwrap();
        assert_eq!(back, cfg);
    }

    #[test]
    fn a_run_continues_only_under_the_config_that_made_it() {
        let stored = started();
        let mut longer = started();
        longer.steps *= 2;
        longer.save_every = 7;
        longer.workers = 1;
        longer.eval_every = Some(50);
        assert!(longer.check_continues(&stored).is_ok());
        type Change = fn(&mut TrainConfig);
        let changes: [(&str, Change); 8] = [
            ("--seed", |c| c.seed = 1),
            ("--batch", |c| c.batch = 4),
            ("--tasks", |c| c.tasks.push("turn_tap".into())),
            ("--lr", |c| c.lr = 2e-3),
            ("--init", |c| c.init = Some("/stage1".into())),
            ("--grounding-every", |c| c.grounding_every = Some(4)),
            ("--warmup", |c| c.warmup = 10),
            ("--translation", |c| {
                c.translation = TranslationHead::Regression
            }),
        ];
        for (field, change) in changes {
            let mut other = started();
            change(&mut other);
            let err = other.check_continues(&stored).unwrap_err().to_string();
            assert!(err.contains(field), "{field}: {err}");
        }
        let mut seeded = started();
        seeded.seed = 1;
        let err = seeded.check_continues(&stored).unwrap_err().to_string();
        assert!(err.contains("--seed = 0, not 1"), "{err}");
        let mut capped = started();
        capped.demos = Some(10);
        let err = capped.check_continues(&stored).unwrap_err().to_string();
        assert!(err.contains("--demos = none, not 10"), "{err}");
        let mut regressing = started();
        regressing.translation = TranslationHead::Regression;
        let err = regressing.check_continues(&stored).unwrap_err().to_string();
        assert!(
            err.contains("--translation = heatmap, not regression"),
            "{err}"
        );
    }
}
