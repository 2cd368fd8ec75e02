//! The training loop: both stages, with checkpoints, metrics and evaluations as it goes.
//! The run folder is [`crate::run`]'s, the batches [`crate::loader`]'s, the steps
//! [`crate::learner`]'s.

pub use crate::config::{GROUNDING_CAMERA_SIZE, Stage, TrainConfig};
pub use crate::learner::Learner;
pub use crate::run::{
    StepMetrics, SuccessPoint, checkpoint_dir, read_metrics, read_successes, resolve_checkpoint,
};

use crate::inputs::Preparer;
use crate::learner::{actions_step, fresh, grounding_step, restore};
use crate::loader::{Loader, Work};
use crate::run::{append_line, plot, save_checkpoint, write_lines, write_metrics};
use crate::samples::Dataset;
use crate::validate::{GROUNDING_SERIES, grounding_accuracy};
use crate::{Result, TrainError};
use candle_core::Device;
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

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
    let mut state = open_learner(run, cfg, resume, device)?;
    let cfg_path = run.join("config.json");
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
    let mut log = RunLog::open(run, cfg, state.step)?;
    progress.start(state.step, cfg.steps);
    std::thread::scope(|scope| {
        // Dropped when this closure returns, early or not, which stops the workers.
        let mut loader = Loader::spawn(scope, demos.as_ref(), &prep, cfg, state.step);
        while state.step < cfg.steps {
            let work = loader.batch(state.step)?;
            let started = Instant::now();
            let mut m = match work {
                Work::Actions(b) => actions_step(&mut state, cfg, &b)?,
                Work::Grounding(b) => grounding_step(&mut state, cfg, &b)?,
            };
            m.samples_per_s = cfg.batch as f32 / started.elapsed().as_secs_f32().max(1e-6);
            let keep_going = progress.step(&m);
            log.step(m)?;
            state.step += 1;
            if state.step % cfg.save_every == 0 || state.step == cfg.steps {
                save_checkpoint(run, &state)?;
                plot(run, &log.metrics)?;
                progress.checkpoint(state.step);
                let due = cfg
                    .eval_every
                    .is_some_and(|n| state.step % n == 0 || state.step == cfg.steps);
                if due {
                    let point = log.evaluate(&state, cfg, device)?;
                    progress.evaluated(&point);
                }
            }
            if !keep_going {
                break;
            }
        }
        Ok::<(), TrainError>(())
    })?;
    Ok(log.metrics)
}

/// The learner a run starts from: its last checkpoint when resuming one (under the config
/// that made it), else fresh weights (random or `cfg.init`). Refuses to start a new run
/// over an existing one.
fn open_learner(run: &Path, cfg: &TrainConfig, resume: bool, device: &Device) -> Result<Learner> {
    if !(resume && checkpoint_dir(run).join("state.json").is_file()) {
        if checkpoint_dir(run).exists() && !resume {
            return Err(TrainError::Invalid(format!(
                "{} already holds a run; pass --resume to continue it or choose another folder",
                run.display()
            )));
        }
        return fresh(cfg, device);
    }
    let cfg_path = run.join("config.json");
    if cfg_path.is_file() {
        let text = std::fs::read_to_string(&cfg_path).map_err(|e| TrainError::io(&cfg_path, e))?;
        let stored: TrainConfig =
            serde_json::from_str(&text).map_err(|e| TrainError::json(&cfg_path, e))?;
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
    Ok(state)
}

/// What a run has logged so far (`metrics.jsonl`, `success.jsonl`), cut back to the
/// step it resumes from, and the tasks its evaluations run.
struct RunLog<'a> {
    run: &'a Path,
    metrics: Vec<StepMetrics>,
    successes: Vec<SuccessPoint>,
    eval_tasks: Vec<&'static dyn bridgevla_sim::Task>,
}

impl<'a> RunLog<'a> {
    fn open(run: &'a Path, cfg: &TrainConfig, step: usize) -> Result<Self> {
        let metrics = read_metrics(run, step)?;
        write_metrics(run, &metrics)?;
        let successes = read_successes(run, step)?;
        write_lines(&run.join("success.jsonl"), &successes)?;
        let eval_tasks = cfg
            .tasks
            .iter()
            .map(|t| bridgevla_sim::tasks::by_name(t))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        Ok(Self {
            run,
            metrics,
            successes,
            eval_tasks,
        })
    }

    /// Appends one step's metrics to `metrics.jsonl`.
    fn step(&mut self, m: StepMetrics) -> Result<()> {
        let line = serde_json::to_string(&m).unwrap_or_default();
        append_line(&self.run.join("metrics.jsonl"), &line)?;
        self.metrics.push(m);
        Ok(())
    }

    fn evaluate(
        &mut self,
        state: &Learner,
        cfg: &TrainConfig,
        device: &Device,
    ) -> Result<SuccessPoint> {
        evaluate_now(
            self.run,
            state,
            cfg,
            &self.eval_tasks,
            device,
            &mut self.successes,
        )
    }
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
    let title = match cfg.stage {
        Stage::Actions => "success on the training tasks",
        Stage::Grounding => "grounding on held-out scenes",
    };
    crate::plot::success_curve(&run.join("success.png"), title, &steps, &series)?;
    Ok(point)
}
