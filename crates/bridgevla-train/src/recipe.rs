//! The measured recipes as named, versioned presets (`recipes.toml`): which tasks, how
//! many demos, stage 1, fine-tuning and the final evaluation, so that each reported
//! number is one command away from being reproduced (`bridgevla recipe NAME`).

use crate::config::{KeyframeSampling, TrainConfig};
use crate::{Result, TrainError};
use bridgevla_model::Precision;
use bridgevla_sim::grounding::GroundingObjects;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The preset the recipes train.
const PRESET: &str = "small";

/// A recipe: every step from expert demos to the evaluation table.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Recipe {
    pub name: String,
    /// Changes whenever a step does; a folder made by one version refuses another.
    pub version: u32,
    pub about: String,
    pub tasks: Vec<String>,
    /// Expert demos per task: the first N of `gen --seed 0`.
    pub demos: usize,
    /// Grounding pre-training (none: fine-tune from random weights).
    pub stage1: Option<Stage1>,
    pub finetune: Finetune,
    pub eval: EvalPlan,
}

/// Stage 1: grounding pre-training of the small preset at batch 8.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Stage1 {
    pub steps: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// The objects of the generated scenes, here and in fine-tuning's grounding steps
    /// (absent: primitives).
    #[serde(default)]
    pub objects: GroundingObjects,
}

/// Stage 2: fine-tuning on the demos at batch 8.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Finetune {
    pub steps: usize,
    /// Every k-th step a grounding step (with stage 1 only).
    pub grounding_every: Option<usize>,
    /// Whether the prompt carries the gripper state (none: the preset's choice).
    pub gripper_state_prompt: Option<bool>,
    /// Whether the prompt carries the step (none: the preset's choice).
    pub step_prompt: Option<bool>,
    /// An evaluation every this many steps, for the success curve.
    pub eval_every: Option<usize>,
    /// Episodes per task of those evaluations.
    pub eval_episodes: usize,
    /// How a step draws its demo samples (absent: the reference's chains).
    #[serde(default)]
    pub keyframe_sampling: KeyframeSampling,
    /// The share of demo samples repainted by the colour swap (absent: none).
    pub colour_swap: Option<f64>,
}

/// The final evaluation: episodes per task and seed, and seeds.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct EvalPlan {
    pub episodes: usize,
    pub seeds: usize,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Recipes {
    recipe: Vec<Recipe>,
}

/// Every recipe, in the file's order.
pub fn recipes() -> Result<Vec<Recipe>> {
    let parsed: Recipes = toml::from_str(include_str!("recipes.toml"))
        .map_err(|e| TrainError::Invalid(format!("recipes.toml: {e}")))?;
    Ok(parsed.recipe)
}

/// The recipe called `name`; the error lists the others.
pub fn recipe(name: &str) -> Result<Recipe> {
    let all = recipes()?;
    let names: Vec<String> = all.iter().map(|r| r.name.clone()).collect();
    all.into_iter().find(|r| r.name == name).ok_or_else(|| {
        TrainError::Invalid(format!(
            "no recipe {name:?}; the recipes are {}",
            names.join(", ")
        ))
    })
}

/// The folders of a recipe's run under `out`.
pub struct Layout {
    pub demos: PathBuf,
    pub stage1: PathBuf,
    pub finetune: PathBuf,
    pub eval: PathBuf,
    /// The evaluation in the scenes of the demos (what the policy learnt from).
    pub eval_demo_scenes: PathBuf,
}

impl Layout {
    pub fn new(out: &Path) -> Self {
        Self {
            demos: out.join("demos"),
            stage1: out.join("stage1"),
            finetune: out.join("run"),
            eval: out.join("eval.json"),
            eval_demo_scenes: out.join("eval_demo_scenes.json"),
        }
    }
}

impl Recipe {
    /// The two training configs under `out` for training seed `seed`: stage 1 (none
    /// without one) and the fine-tuning on `out/demos`, from stage 1's weights.
    pub fn configs(
        &self,
        out: &Path,
        seed: u64,
        dtype: Precision,
    ) -> (Option<TrainConfig>, TrainConfig) {
        let layout = Layout::new(out);
        let mut cfg = TrainConfig::new(layout.demos, self.tasks.clone(), PRESET);
        // All on disk would include demos of an earlier run with more of them.
        cfg.demos = Some(self.demos);
        cfg.steps = self.finetune.steps;
        cfg.seed = seed;
        cfg.dtype = dtype;
        cfg.gripper_state_prompt = self.finetune.gripper_state_prompt;
        cfg.step_prompt = self.finetune.step_prompt;
        cfg.eval_every = self.finetune.eval_every;
        cfg.eval_episodes = self.finetune.eval_episodes;
        cfg.keyframe_sampling = self.finetune.keyframe_sampling;
        cfg.colour_swap = self.finetune.colour_swap;
        let Some(stage1) = &self.stage1 else {
            return (None, cfg);
        };
        let mut grounding = TrainConfig::grounding(PRESET);
        grounding.steps = stage1.steps;
        grounding.seed = seed;
        grounding.dtype = dtype;
        grounding.lr = stage1.lr;
        grounding.save_every = 200;
        grounding.grounding_objects = stage1.objects;
        cfg.grounding_objects = stage1.objects;
        cfg.init = Some(layout.stage1);
        cfg.grounding_every = self.finetune.grounding_every;
        (Some(grounding), cfg)
    }

    /// Checks the recipe's numbers (the file's, or a command line's overrides).
    pub fn check(&self) -> Result<()> {
        let bad = |what: &str| Err(TrainError::Invalid(format!("recipe {}: {what}", self.name)));
        if self.tasks.is_empty() {
            return bad("no tasks");
        }
        if self.demos == 0 {
            return bad("demos must be at least 1");
        }
        if self.finetune.steps == 0 || self.eval.episodes == 0 || self.eval.seeds == 0 {
            return bad("fine-tuning steps, evaluation episodes and seeds must be at least 1");
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_recipes_parse_and_name_benchmark_tasks() {
        let all = recipes().unwrap();
        let names: Vec<_> = all.iter().map(|r| r.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "quickstart",
                "six-task",
                "six-task-3-demos",
                "twelve-task",
                "twelve-task-3-demos"
            ]
        );
        for r in &all {
            r.check().unwrap();
            for task in &r.tasks {
                bridgevla_sim::task_by_name(task).unwrap();
            }
        }
        assert_eq!(recipe("twelve-task").unwrap().tasks.len(), 12);
        let err = recipe("thirteen").unwrap_err().to_string();
        assert!(
            err.contains("\"thirteen\"") && err.contains("six-task"),
            "{err}"
        );
    }

    #[test]
    fn configs_carry_the_recipe_to_both_stages() {
        let six = recipe("six-task").unwrap();
        let (stage1, ft) = six.configs(Path::new("/r"), 2, Precision::F32);
        let stage1 = stage1.expect("six-task has a stage 1");
        assert_eq!((stage1.steps, stage1.lr, stage1.seed), (3000, 1e-3, 2));
        assert_eq!(ft.init.as_deref(), Some(Path::new("/r/stage1")));
        assert_eq!((ft.steps, ft.demos, ft.seed), (3000, Some(10), 2));
        assert_eq!(
            (ft.grounding_every, ft.gripper_state_prompt, ft.step_prompt),
            (Some(4), Some(true), None)
        );
        let quick = recipe("quickstart").unwrap();
        let (_, ft) = quick.configs(Path::new("/r"), 0, Precision::F32);
        assert_eq!(ft.step_prompt, Some(true));
        assert_eq!(ft.data, Path::new("/r/demos"));
        assert_eq!(ft.keyframe_sampling, KeyframeSampling::Chains);
        for name in ["twelve-task", "twelve-task-3-demos"] {
            let (_, ft) = recipe(name)
                .unwrap()
                .configs(Path::new("/r"), 0, Precision::F32);
            assert_eq!(ft.keyframe_sampling, KeyframeSampling::Keyframes, "{name}");
        }
        let (_, three) =
            recipe("twelve-task-3-demos")
                .unwrap()
                .configs(Path::new("/r"), 0, Precision::F32);
        assert_eq!((three.demos, three.colour_swap), (Some(3), Some(0.5)));
        assert_eq!(ft.colour_swap, None, "twelve-task: not measured with it");
        let mut scratch = six.clone();
        scratch.stage1 = None;
        let (none, ft) = scratch.configs(Path::new("/r"), 0, Precision::F32);
        assert!(none.is_none() && ft.init.is_none() && ft.grounding_every.is_none());
    }
}
