//! What defines a training run ([`TrainConfig`]), its one set of defaults, and the checks
//! of a config on its own and against the run it would continue.

use crate::{Result, TrainError};
use bridgevla_geom::RigidAugmentation;
use bridgevla_model::{Precision, TranslationHead};
use bridgevla_sim::grounding::GroundingObjects;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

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

/// How a fine-tuning step draws its demo samples, once a task is drawn (tasks are
/// drawn uniformly either way).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum KeyframeSampling {
    /// Every pair of the reference's overlapping chains equally likely
    /// ([`bridgevla_data::training_pairs`]): a keyframe is drawn as often as frames
    /// before it start chains, so an episode's first action is the rarest (about a
    /// tenth of a five-keyframe task's samples).
    #[default]
    Chains,
    /// Each keyframe of each episode equally likely, then one of the pairs that end at
    /// it (weighted as the chains weight them): the first action as often as the last.
    Keyframes,
}

impl KeyframeSampling {
    pub const ALL: [Self; 2] = [Self::Chains, Self::Keyframes];

    /// The name `--keyframe-sampling` and config files use.
    pub fn name(self) -> &'static str {
        match self {
            Self::Chains => "chains",
            Self::Keyframes => "keyframes",
        }
    }

    /// The one named `name`; the error lists the names.
    pub fn from_name(name: &str) -> Result<Self> {
        bridgevla_geom::choice_by_name(&Self::ALL, Self::name, name).map_err(|names| {
            TrainError::Invalid(format!(
                "unknown keyframe sampling {name:?}; the choices are {names}"
            ))
        })
    }
}

/// Camera size of the generated grounding scenes (the benchmark's).
pub const GROUNDING_CAMERA_SIZE: usize = 128;

/// Everything that defines a run. Fields left out of a `config.json` take
/// [`TrainConfig::default`], where every default lives (the command line reads them too).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct TrainConfig {
    /// The demos' episode root (`bridgevla gen`'s `--out`).
    pub data: PathBuf,
    /// Further episode roots read after `data`, each with the same tasks: plain and
    /// perturbed recordings of the same tasks, say.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub more_data: Vec<PathBuf>,
    pub tasks: Vec<String>,
    /// Demos per task and root to use (all when `None`).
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
    /// Whether prompts carry the step ([`bridgevla_model::BridgeVlaConfig::step_prompt`]);
    /// `None` keeps the preset's (or the `init` checkpoint's) choice.
    pub step_prompt: Option<bool>,
    /// Whether the vision tower stays as `init` gives it (the paper freezes its
    /// pre-trained SigLIP in both stages); `None` keeps the `init` checkpoint's choice.
    pub freeze_vision: Option<bool>,
    /// The vision tower's learning rate as a share of `lr` (between freezing it and
    /// training it as the rest); `None`: the same as the rest.
    pub vision_lr_share: Option<f64>,
    /// How stage 2 draws a task's demo samples.
    pub keyframe_sampling: KeyframeSampling,
    /// The yaw range (`+-`, degrees) of the rigid augmentation of stage 2's action
    /// samples ([`RigidAugmentation`]; the grounding steps keep the reference's).
    pub augment_yaw_deg: f32,
    /// The share of stage 2's action samples whose named colours are permuted, in the
    /// cloud and the instruction alike ([`crate::colour_swap`]); `None`: none.
    pub colour_swap: Option<f64>,
    /// Keep a moving average of the weights with this decay per step ([`crate::ema`]),
    /// which checkpoints hold and evaluations use; `None`: the weights as trained.
    pub ema_decay: Option<f64>,
    /// 2D grounding records (RoboPoint, COCO or JSONL: [`bridgevla_data::grounding`])
    /// for the grounding steps, beside or instead of the generated 3D scenes.
    pub grounding_data: Option<PathBuf>,
    /// The share of grounding steps made of those records (the rest: generated scenes);
    /// `None` with `grounding_data` is all of them.
    pub grounding_mix: Option<f64>,
    /// The objects of the generated grounding scenes (stage 1 and the grounding steps
    /// of stage 2): primitives, or those and the benchmark's own objects by the nouns
    /// its instructions use.
    pub grounding_objects: GroundingObjects,
    /// The type of the backbone's frozen parts (bf16: mixed precision, the trained
    /// parts keep f32 master weights and optimiser state).
    pub dtype: Precision,
}

impl Default for TrainConfig {
    /// The recipe of docs/results.md, on no data yet (other batch sizes were not compared).
    fn default() -> Self {
        Self {
            data: PathBuf::new(),
            more_data: Vec::new(),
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
            step_prompt: None,
            freeze_vision: None,
            vision_lr_share: None,
            keyframe_sampling: KeyframeSampling::Chains,
            augment_yaw_deg: RigidAugmentation::default().max_yaw_deg,
            colour_swap: None,
            ema_decay: None,
            grounding_data: None,
            grounding_mix: None,
            grounding_objects: GroundingObjects::Primitives,
            dtype: Precision::F32,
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
    pub(crate) fn is_grounding_step(&self, step: usize) -> bool {
        self.stage == Stage::Grounding
            || self
                .grounding_every
                .is_some_and(|k| (step + 1).is_multiple_of(k))
    }

    /// The share of grounding steps made of 2D records (0 without any).
    pub fn records_share(&self) -> f64 {
        match &self.grounding_data {
            None => 0.0,
            Some(_) => self.grounding_mix.unwrap_or(1.0),
        }
    }

    /// Refuses settings no run can use, naming each by its command-line flag.
    pub(crate) fn check(&self) -> Result<()> {
        let bad = |m: String| Err(TrainError::Invalid(m));
        if let Some(mix) = self.grounding_mix {
            if self.grounding_data.is_none() {
                return bad("--grounding-mix needs grounding records (--data FILE_OR_DIR)".into());
            }
            if !(0.0..=1.0).contains(&mix) {
                return bad(format!(
                    "--grounding-mix must be between 0 and 1, got {mix}"
                ));
            }
        }
        if self.grounding_data.is_some() && self.translation == TranslationHead::Regression {
            return bad(
                "2D grounding records train heatmaps; --translation regression has none".into(),
            );
        }
        if self.tasks.is_empty() && self.stage == Stage::Actions {
            return bad("no tasks to train on".into());
        }
        if self.freeze_vision == Some(true) && self.init.is_none() {
            return bad(
                "--freeze-vision true needs --init: a vision tower frozen at random weights sees nothing"
                    .into(),
            );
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
        if !(0.0..=180.0).contains(&self.augment_yaw_deg) {
            return bad(format!(
                "--augment-yaw must be between 0 and 180 degrees, got {}",
                self.augment_yaw_deg
            ));
        }
        if let Some(share) = self.vision_lr_share {
            if !(share > 0.0 && share <= 1.0) {
                return bad(format!(
                    "--vision-lr must be above 0 and at most 1 (a share of --lr; --freeze-vision true is 0), got {share}"
                ));
            }
            if self.freeze_vision == Some(true) {
                return bad("--vision-lr is for a vision tower that trains; --freeze-vision true freezes it".into());
            }
        }
        if let Some(share) = self.colour_swap.filter(|p| !(*p > 0.0 && *p <= 1.0)) {
            return bad(format!(
                "--colour-swap must be above 0 and at most 1 (the share of samples repainted), got {share}"
            ));
        }
        if let Some(decay) = self.ema_decay.filter(|d| !(*d > 0.0 && *d < 1.0)) {
            return bad(format!(
                "--ema must be between 0 and 1 (a decay per step, 0.999 say), got {decay}"
            ));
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
            more_data,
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
            step_prompt,
            freeze_vision,
            vision_lr_share,
            keyframe_sampling,
            augment_yaw_deg,
            colour_swap,
            ema_decay,
            grounding_data,
            grounding_mix,
            grounding_objects,
            dtype,
        } = self;
        let s = stored;
        let found = [
            differs("--data", data, &s.data),
            differs("--data (the further roots)", more_data, &s.more_data),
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
            differs("--step-prompt", step_prompt, &s.step_prompt),
            differs("--freeze-vision", freeze_vision, &s.freeze_vision),
            differs("--vision-lr", vision_lr_share, &s.vision_lr_share),
            differs(
                "--keyframe-sampling",
                keyframe_sampling,
                &s.keyframe_sampling,
            ),
            differs("--augment-yaw", augment_yaw_deg, &s.augment_yaw_deg),
            differs("--colour-swap", colour_swap, &s.colour_swap),
            differs("--ema", ema_decay, &s.ema_decay),
            differs(
                "--data (grounding records)",
                grounding_data,
                &s.grounding_data,
            ),
            differs("--grounding-mix", grounding_mix, &s.grounding_mix),
            differs(
                "--grounding-objects",
                grounding_objects,
                &s.grounding_objects,
            ),
            differs("--dtype", dtype, &s.dtype),
        ];
        match found.into_iter().flatten().next() {
            Some(message) => Err(TrainError::Invalid(format!(
                "{message} (resuming it would mix two runs)"
            ))),
            None => Ok(()),
        }
    }

    /// The demos' episode roots: `data`, then `more_data`.
    pub fn demo_roots(&self) -> Vec<&Path> {
        std::iter::once(self.data.as_path())
            .chain(self.more_data.iter().map(PathBuf::as_path))
            .collect()
    }

    /// Steps the learning-rate schedule spans.
    pub fn schedule_span(&self) -> usize {
        self.schedule_steps.unwrap_or(self.steps)
    }

    /// The rigid augmentation of stage 2's action samples.
    pub fn augmentation(&self) -> RigidAugmentation {
        RigidAugmentation {
            max_yaw_deg: self.augment_yaw_deg,
            ..RigidAugmentation::default()
        }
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
    fn keyframe_sampling_is_named_and_an_unknown_name_lists_the_choices() {
        for sampling in KeyframeSampling::ALL {
            assert_eq!(
                KeyframeSampling::from_name(sampling.name()).unwrap(),
                sampling
            );
        }
        let err = KeyframeSampling::from_name("uniform")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("\"uniform\"; the choices are chains, keyframes"),
            "{err}"
        );
    }

    #[test]
    fn grounding_records_settings_are_checked() {
        let mut cfg = TrainConfig::grounding("tiny");
        cfg.grounding_mix = Some(0.5);
        let err = cfg.check().unwrap_err().to_string();
        assert!(
            err.contains("--grounding-mix needs grounding records"),
            "{err}"
        );
        cfg.grounding_data = Some("/records.jsonl".into());
        assert!(cfg.check().is_ok());
        assert_eq!(cfg.records_share(), 0.5);
        cfg.grounding_mix = Some(1.5);
        let err = cfg.check().unwrap_err().to_string();
        assert!(err.contains("between 0 and 1, got 1.5"), "{err}");
        cfg.grounding_mix = None;
        assert_eq!(cfg.records_share(), 1.0);
        cfg.translation = TranslationHead::Regression;
        let err = cfg.check().unwrap_err().to_string();
        assert!(err.contains("--translation regression"), "{err}");
    }

    #[test]
    fn the_augmentation_yaw_is_checked_and_reaches_the_augmentation() {
        let mut cfg = started();
        assert_eq!(cfg.augmentation(), RigidAugmentation::default());
        cfg.augment_yaw_deg = 15.0;
        assert_eq!(cfg.augmentation().max_yaw_deg, 15.0);
        for bad in [-1.0, 181.0, f32::NAN] {
            cfg.augment_yaw_deg = bad;
            assert_refused(&cfg, "--augment-yaw", bad);
        }
    }

    #[test]
    fn the_average_decay_is_checked() {
        let mut cfg = started();
        cfg.ema_decay = Some(0.999);
        assert!(cfg.check().is_ok());
        for bad in [0.0, 1.0, -0.5, f64::NAN] {
            cfg.ema_decay = Some(bad);
            assert_refused(&cfg, "--ema", bad);
        }
    }

    #[test]
    fn the_colour_swap_share_is_checked() {
        let mut cfg = started();
        for good in [0.5, 1.0] {
            cfg.colour_swap = Some(good);
            assert!(cfg.check().is_ok());
        }
        for bad in [0.0, 1.5, -0.5, f64::NAN] {
            cfg.colour_swap = Some(bad);
            assert_refused(&cfg, "--colour-swap", bad);
        }
    }

    #[test]
    fn the_vision_learning_rate_share_is_checked() {
        let mut cfg = started();
        cfg.vision_lr_share = Some(0.1);
        assert!(cfg.check().is_ok());
        for bad in [0.0, 1.5, f64::NAN] {
            cfg.vision_lr_share = Some(bad);
            assert_refused(&cfg, "--vision-lr", bad);
        }
        cfg.vision_lr_share = Some(0.1);
        cfg.init = Some("/stage1".into());
        cfg.freeze_vision = Some(true);
        assert_refused(&cfg, "--vision-lr", "--freeze-vision true");
    }

    #[test]
    fn a_frozen_vision_tower_needs_weights_to_start_from() {
        let mut cfg = started();
        cfg.freeze_vision = Some(true);
        assert_refused(&cfg, "--freeze-vision", "--init");
        cfg.init = Some("/stage1".into());
        assert!(cfg.check().is_ok());
        cfg.init = None;
        cfg.freeze_vision = Some(false);
        assert!(cfg.check().is_ok());
    }

    /// `cfg.check()` refuses `cfg` with an error naming `flag` and the value `bad`.
    fn assert_refused(cfg: &TrainConfig, flag: &str, bad: impl std::fmt::Display) {
        let err = cfg.check().unwrap_err().to_string();
        assert!(
            err.contains(flag) && err.contains(&bad.to_string()),
            "{err}"
        );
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
        let changes: [(&str, Change); 18] = [
            ("--vision-lr", |c| c.vision_lr_share = Some(0.1)),
            ("--ema", |c| c.ema_decay = Some(0.999)),
            ("--colour-swap", |c| c.colour_swap = Some(0.5)),
            ("--freeze-vision", |c| c.freeze_vision = Some(true)),
            ("--keyframe-sampling", |c| {
                c.keyframe_sampling = KeyframeSampling::Keyframes
            }),
            ("--augment-yaw", |c| c.augment_yaw_deg = 15.0),
            ("--data (the further roots)", |c| {
                c.more_data.push("/perturbed".into())
            }),
            ("--data (grounding records)", |c| {
                c.grounding_data = Some("/r.jsonl".into())
            }),
            ("--grounding-mix", |c| c.grounding_mix = Some(0.5)),
            ("--grounding-objects", |c| {
                c.grounding_objects = GroundingObjects::Benchmark
            }),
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
