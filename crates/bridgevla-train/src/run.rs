//! A run folder on disk: its config, checkpoints, metrics and evaluations.
//!
//! ```text
//! RUN/config.json         the TrainConfig (what `--resume` reads back, and what a resumed
//!                         run's config must match: [`TrainConfig::check_continues`])
//! RUN/metrics.jsonl       one line per step: losses, learning rate, gradient norm, samples/s
//! RUN/loss.png            loss curves
//! RUN/success.jsonl       with `eval_every`: success (or grounding accuracy) per evaluation
//! RUN/success.png         its curves
//! RUN/checkpoint/         config.json, model.safetensors, tokenizer.json,
//!                         optimizer.safetensors, state.json, and with --ema
//!                         training_weights.safetensors (written aside, then
//!                         swapped in by bridgevla_geom::atomic: a kill -9 at any step
//!                         leaves the last whole one, which a resume finds)
//! ```

use crate::learner::Learner;
use crate::{Result, TrainError};
use bridgevla_geom::WithPath;
use bridgevla_geom::atomic;
use bridgevla_model::TokenizerError;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

/// One line of `success.jsonl`: the evaluation at a training step.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SuccessPoint {
    /// Steps trained.
    pub step: usize,
    /// Success rate per task.
    pub tasks: BTreeMap<String, f64>,
    pub mean: f64,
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
pub(crate) struct CheckpointState {
    pub(crate) step: usize,
}

pub(crate) fn save_checkpoint(run: &Path, state: &Learner) -> Result<()> {
    save_checkpoint_with_hook(run, state, &mut atomic::no_faults)
}

/// Writes the checkpoint folder and swaps it in ([`atomic::replace_dir`]): a kill at any
/// step leaves the previous checkpoint or this one, which [`open_checkpoint`] finds.
pub(crate) fn save_checkpoint_with_hook(
    run: &Path,
    state: &Learner,
    hook: atomic::Hook,
) -> Result<()> {
    let fill = |tmp: &Path| -> Result<()> {
        if state.ema.is_some() {
            // model.safetensors gets the average; the optimiser's weights go beside it.
            state.params.save(&tmp.join(crate::ema::TRAINING_WEIGHTS))?;
        }
        state.with_policy_weights(|s| Ok(s.model.save(&s.params, tmp)?))?;
        let tok = tmp.join("tokenizer.json");
        state
            .tokenizer
            .tokenizer()
            .save(&tok, false)
            .map_err(TokenizerError)
            .with_path(&tok)?;
        state.opt.save(&tmp.join("optimizer.safetensors"))?;
        let s = tmp.join("state.json");
        let json = serde_json::to_string(&CheckpointState { step: state.step })
            .map_err(|e| TrainError::json(&s, e))?;
        Ok(std::fs::write(&s, json).with_path(&s)?)
    };
    atomic::replace_dir_with_hook(&checkpoint_dir(run), fill, hook)
}

/// Finishes a checkpoint swap that a kill interrupted (keeping the newest whole
/// checkpoint) and says whether the run has a checkpoint. A checkpoint folder without its
/// `state.json` is an error, not a fresh start.
pub(crate) fn open_checkpoint(run: &Path) -> Result<bool> {
    let dir = checkpoint_dir(run);
    if !atomic::recover_dir(&dir)? {
        return Ok(false);
    }
    let state = dir.join("state.json");
    if !state.is_file() {
        return Err(TrainError::Invalid(format!(
            "{} is not a whole checkpoint: {} is missing (was it copied in part?)",
            dir.display(),
            state.display()
        )));
    }
    Ok(true)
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

pub(crate) fn write_metrics(run: &Path, metrics: &[StepMetrics]) -> Result<()> {
    write_lines(&run.join("metrics.jsonl"), metrics)
}

/// Replaces `path` with one JSON line per item, crash-safely (a resumed run cuts its logs
/// back this way: a kill there keeps the whole old file, which the next resume cuts again).
pub(crate) fn write_lines<T: Serialize>(path: &Path, items: &[T]) -> Result<()> {
    write_lines_with_hook(path, items, &mut atomic::no_faults)
}

pub(crate) fn write_lines_with_hook<T: Serialize>(
    path: &Path,
    items: &[T],
    hook: atomic::Hook,
) -> Result<()> {
    let mut text = String::new();
    for m in items {
        text.push_str(&serde_json::to_string(m).map_err(|e| TrainError::json(path, e))?);
        text.push('\n');
    }
    Ok(atomic::write_with_hook(
        path,
        |w| w.write_all(text.as_bytes()),
        hook,
    )?)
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

pub(crate) fn plot(run: &Path, metrics: &[StepMetrics]) -> Result<()> {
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

pub(crate) fn append_line(path: &Path, line: &str) -> Result<()> {
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_path(path)?;
    Ok(writeln!(f, "{line}").with_path(path)?)
}
