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
use crate::loader::{Loader, Sources, Work};
use crate::run::{append_line, open_checkpoint, plot, save_checkpoint, write_lines, write_metrics};
use crate::samples::Dataset;
use crate::validate::{GROUNDING_SERIES, grounding_accuracy};
use crate::{Result, TrainError};
use bridgevla_geom::Bounds;
use bridgevla_geom::WithPath;
use bridgevla_model::TrainedOn;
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
    /// Called once the demos are read: the demos of each task and the training pairs.
    fn demos(&mut self, _per_task: &[(String, usize)], _pairs: usize) {}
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
    // Read before anything is written: a file without a usable record leaves no run.
    let records = match &cfg.grounding_data {
        Some(path) => Some((path, bridgevla_data::grounding::read_grounding(path)?)),
        None => None,
    };
    std::fs::create_dir_all(run).with_path(run)?;
    let mut state = open_learner(run, cfg, resume, device)?;
    let cfg_path = run.join("config.json");
    let json = serde_json::to_string_pretty(cfg).map_err(|e| TrainError::json(&cfg_path, e))?;
    bridgevla_geom::atomic::write(&cfg_path, json.as_bytes())?;
    if let Some((source, set)) = &records {
        log_grounding_records(run, source, cfg.records_share(), set)?;
    }
    let demos = match cfg.stage {
        Stage::Actions => {
            let demos = Dataset::open_roots(&cfg.demo_roots(), &cfg.tasks, cfg.demos)?;
            demos.verify()?;
            let counts = demos.episodes_per_task();
            progress.demos(
                &cfg.tasks.iter().cloned().zip(counts).collect::<Vec<_>>(),
                demos.pairs(),
            );
            Some(demos)
        }
        Stage::Grounding => None,
    };
    state.model.set_trained_on(trained_on(cfg, demos.as_ref()));
    let prep = Preparer::new(state.model.config(), state.tokenizer.clone(), device)?;
    let mut log = RunLog::open(run, cfg, state.step)?;
    progress.start(state.step, cfg.steps);
    std::thread::scope(|scope| {
        // Dropped when this closure returns, early or not, which stops the workers.
        let sources = Sources {
            demos: demos.as_ref(),
            records: records.as_ref().map(|(_, set)| set),
        };
        let mut loader = Loader::spawn(scope, sources, &prep, cfg, state.step);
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
                    let point = state.with_policy_weights(|s| log.evaluate(s, cfg, device))?;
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

/// Says what a run's 2D grounding records are (and what was skipped, by reason) on
/// stderr and in the run folder's `grounding_data.json`.
fn log_grounding_records(
    run: &Path,
    source: &Path,
    share: f64,
    set: &bridgevla_data::grounding::GroundingSet,
) -> Result<()> {
    eprintln!("grounding data {}: {}", source.display(), set.summary());
    let log = serde_json::json!({
        "source": source,
        "records": set.records.len(),
        "skipped": set.skipped,
        "share_of_grounding_steps": share,
    });
    let log_path = run.join("grounding_data.json");
    let text = serde_json::to_string_pretty(&log).map_err(|e| TrainError::json(&log_path, e))?;
    bridgevla_geom::atomic::write(&log_path, text.as_bytes())?;
    Ok(())
}

/// What the run's policy sees: the benchmark's workspace and the cameras of its demos
/// (of the generated scenes, in stage 1).
fn trained_on(cfg: &TrainConfig, demos: Option<&Dataset>) -> TrainedOn {
    let (min, max) = (Bounds::RLBENCH.min(), Bounds::RLBENCH.max());
    let first = demos.and_then(|d| d.episodes().first());
    let (cameras, camera_size) = match (cfg.stage, first) {
        (Stage::Actions, Some(e)) => (
            e.episode.camera_names.clone(),
            e.camera_models(0)
                .and_then(|c| c.first())
                .map_or(0, |c| c.width),
        ),
        _ => (
            bridgevla_sim::CAMERA_NAMES.map(String::from).to_vec(),
            GROUNDING_CAMERA_SIZE,
        ),
    };
    TrainedOn {
        bounds: [min.x, min.y, min.z, max.x, max.y, max.z],
        cameras,
        camera_size,
    }
}

/// The learner a run starts from: its last checkpoint when resuming one (under the config
/// that made it), else fresh weights (random or `cfg.init`). Refuses to start a new run
/// over an existing one, or in a folder that holds other files.
fn open_learner(run: &Path, cfg: &TrainConfig, resume: bool, device: &Device) -> Result<Learner> {
    let has_checkpoint = open_checkpoint(run)?;
    let stored = stored_config(run)?;
    if !resume {
        if has_checkpoint || stored.is_some() {
            return Err(TrainError::Invalid(format!(
                "{} already holds a run; pass --resume to continue it or choose another folder",
                run.display()
            )));
        }
        refuse_foreign_files(run)?;
        return fresh(cfg, device);
    }
    if let Some(stored) = &stored {
        cfg.check_continues(stored).map_err(|e| {
            TrainError::Invalid(format!("{}: {e}; choose another folder", run.display()))
        })?;
    } else if !has_checkpoint {
        refuse_foreign_files(run)?;
    }
    if !has_checkpoint {
        // Stopped before its first checkpoint: nothing was kept, so it starts again.
        return fresh(cfg, device);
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

/// The config of the run in `run`, when its `config.json` is a run's (a model folder's
/// `config.json` is not: it has no `save_every`).
pub(crate) fn stored_config(run: &Path) -> Result<Option<TrainConfig>> {
    let path = run.join("config.json");
    if !path.is_file() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&path).with_path(&path)?;
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| TrainError::json(&path, e))?;
    if value.get("save_every").is_none() {
        return Ok(None);
    }
    serde_json::from_value(value)
        .map(Some)
        .map_err(|e| TrainError::json(&path, e))
}

/// A new run goes into a new or empty folder: never over files that are not a run's.
fn refuse_foreign_files(run: &Path) -> Result<()> {
    let entries = std::fs::read_dir(run).with_path(run)?;
    let mut names: Vec<String> = entries
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    if names.is_empty() {
        return Ok(());
    }
    let shown = names.iter().take(3).cloned().collect::<Vec<_>>().join(", ");
    Err(TrainError::Invalid(format!(
        "{} holds files that are not a bridgevla run ({shown}{}); choose a new or empty folder",
        run.display(),
        if names.len() > 3 { ", ..." } else { "" }
    )))
}

/// What a run has logged so far (`metrics.jsonl`, `success.jsonl`), cut back to the
/// step it resumes from, and the tasks its evaluations run.
struct RunLog<'a> {
    run: &'a Path,
    metrics: Vec<StepMetrics>,
    successes: Vec<SuccessPoint>,
    eval_tasks: Vec<&'static bridgevla_sim::Task>,
}

impl<'a> RunLog<'a> {
    fn open(run: &'a Path, cfg: &TrainConfig, step: usize) -> Result<Self> {
        let metrics = read_metrics(run, step)?;
        write_metrics(run, &metrics)?;
        let successes = read_successes(run, step)?;
        write_lines(&run.join("success.jsonl"), &successes)?;
        // Only evaluation needs the tasks in the benchmark: imported data may have others.
        let eval_tasks = match cfg.eval_every {
            None => vec![],
            Some(_) => cfg
                .tasks
                .iter()
                .map(|t| {
                    bridgevla_sim::tasks::by_name(t).map_err(|e| {
                        TrainError::Invalid(format!(
                            "--eval-every evaluates in the benchmark: {e}; train on this task without it"
                        ))
                    })
                })
                .collect::<Result<Vec<_>>>()?,
        };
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
    tasks: &[&'static bridgevla_sim::Task],
    device: &Device,
    successes: &mut Vec<SuccessPoint>,
) -> Result<SuccessPoint> {
    let policy = crate::Policy::new(state.model.clone(), state.tokenizer.clone(), device)?;
    let point = match cfg.stage {
        Stage::Actions => {
            let agent = crate::eval::Agent::Model(&policy);
            let report = crate::eval::evaluate(
                &agent,
                tasks,
                &crate::eval::Protocol::new(cfg.eval_episodes, 1, 128),
                None,
                &|| {},
            )?;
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
            let r = grounding_accuracy(
                &policy,
                cfg.eval_episodes,
                GROUNDING_CAMERA_SIZE,
                cfg.grounding_objects,
            )?;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::{save_checkpoint_with_hook, write_lines_with_hook};
    use bridgevla_geom::atomic::kill_at;

    fn tiny() -> TrainConfig {
        TrainConfig {
            steps: 10,
            ..TrainConfig::grounding("tiny")
        }
    }

    #[test]
    fn a_kill_at_any_step_of_the_checkpoint_swap_resumes_from_a_whole_checkpoint() {
        let cfg = tiny();
        let device = Device::Cpu;
        let mut learner = Learner::new(&cfg, &device).unwrap();
        let mut steps_killed = 0;
        for n in 1.. {
            let run_tmp = tempfile::tempdir().unwrap();
            let run = run_tmp.path().to_path_buf();
            learner.step = 1;
            save_checkpoint(&run, &learner).unwrap();
            learner.step = 2;
            let saved = save_checkpoint_with_hook(&run, &learner, &mut kill_at(n));
            let resumed = open_learner(&run, &cfg, true, &device).unwrap();
            if saved.is_ok() {
                assert_eq!(resumed.step, 2);
                break;
            }
            steps_killed += 1;
            // Until the new checkpoint is sealed the old one is the newest whole one.
            let expected = if n <= 2 { 1 } else { 2 };
            assert_eq!(resumed.step, expected, "killed at step {n} of the swap");
            let left: Vec<_> = std::fs::read_dir(&run).unwrap().flatten().collect();
            assert_eq!(left.len(), 1, "killed at step {n}: {left:?}");
        }
        assert_eq!(steps_killed, 5);
    }

    #[test]
    fn a_kill_while_resume_cuts_the_metrics_back_loses_no_history() {
        let run_tmp = tempfile::tempdir().unwrap();
        let run = run_tmp.path().to_path_buf();
        let m = |step| StepMetrics {
            step,
            loss: 1.0,
            translation: 1.0,
            translation_coarse: 0.5,
            rotation: 0.0,
            gripper: 0.0,
            collision: 0.0,
            lr: 1e-3,
            grad_norm: 1.0,
            samples_per_s: 1.0,
            grounding: true,
        };
        let all: Vec<_> = (0..5).map(m).collect();
        for n in 1..=3 {
            write_lines(&run.join("metrics.jsonl"), &all).unwrap();
            let kept = read_metrics(&run, 3).unwrap();
            let cut = write_lines_with_hook(&run.join("metrics.jsonl"), &kept, &mut kill_at(n));
            assert_eq!(cut.is_ok(), n == 3);
            assert_eq!(
                read_metrics(&run, 3).unwrap(),
                all[..3],
                "killed at step {n}"
            );
        }
    }

    #[test]
    fn a_run_with_an_average_saves_it_as_the_model_and_resumes_from_its_own_weights() {
        let cfg = TrainConfig {
            ema_decay: Some(0.9),
            ..tiny()
        };
        let device = Device::Cpu;
        let mut learner = Learner::new(&cfg, &device).unwrap();
        // The average starts at the weights; move the weights away from it.
        let (name, var) = learner.params.trainable[0].clone();
        let start = var.as_tensor().copy().unwrap();
        let moved = start.affine(1.0, 1.0).unwrap();
        var.set(&moved).unwrap();
        learner.step = 3;
        let run_tmp = tempfile::tempdir().unwrap();
        let run = run_tmp.path().to_path_buf();
        save_checkpoint(&run, &learner).unwrap();
        let same = |a: &candle_core::Tensor, b: &candle_core::Tensor| {
            let d = (a - b).unwrap().abs().unwrap().max_all().unwrap();
            d.to_scalar::<f32>().unwrap() == 0.0
        };
        let dir = checkpoint_dir(&run);
        let load = |file: &str| candle_core::safetensors::load(dir.join(file), &device).unwrap();
        assert!(
            same(&load("model.safetensors")[&name], &start),
            "the model is the average"
        );
        assert!(same(&load(crate::ema::TRAINING_WEIGHTS)[&name], &moved));
        assert!(same(var.as_tensor(), &moved), "saving put the weights back");
        let resumed = open_learner(&run, &cfg, true, &device).unwrap();
        let resumed_var = resumed.params.trainable[0].1.clone();
        assert!(
            same(resumed_var.as_tensor(), &moved),
            "resumes from its own weights"
        );
        let average = resumed
            .with_policy_weights(|_| Ok(resumed_var.as_tensor().copy()?))
            .unwrap();
        assert!(same(&average, &start), "and from the saved average");
    }

    #[test]
    fn resume_refuses_a_checkpoint_without_its_state() {
        let cfg = tiny();
        let device = Device::Cpu;
        let run_tmp = tempfile::tempdir().unwrap();
        let run = run_tmp.path().to_path_buf();
        let learner = Learner::new(&cfg, &device).unwrap();
        save_checkpoint(&run, &learner).unwrap();
        std::fs::remove_file(checkpoint_dir(&run).join("state.json")).unwrap();
        let err = open_learner(&run, &cfg, true, &device).err().unwrap();
        assert!(err.to_string().contains("state.json is missing"), "{err}");
    }

    #[test]
    fn a_new_run_never_goes_over_another_folder() {
        let cfg = tiny();
        let device = Device::Cpu;
        let model_tmp = tempfile::tempdir().unwrap();
        let model = model_tmp.path().to_path_buf();
        std::fs::write(model.join("config.json"), r#"{"model_type": "paligemma"}"#).unwrap();
        std::fs::write(model.join("model.safetensors"), b"weights").unwrap();
        for resume in [false, true] {
            let err = open_learner(&model, &cfg, resume, &device).err().unwrap();
            assert!(err.to_string().contains("not a bridgevla run"), "{err}");
        }
        assert_eq!(
            std::fs::read(model.join("model.safetensors")).unwrap(),
            b"weights"
        );
        let run_tmp = tempfile::tempdir().unwrap();
        let run = run_tmp.path().to_path_buf();
        let learner = Learner::new(&cfg, &device).unwrap();
        save_checkpoint(&run, &learner).unwrap();
        let err = open_learner(&run, &cfg, false, &device).err().unwrap();
        assert!(err.to_string().contains("pass --resume"), "{err}");
    }

    #[test]
    fn a_frozen_vision_tower_leaves_the_trained_set_and_stays_frozen_on_resume() {
        let device = Device::Cpu;
        let stage1_tmp = tempfile::tempdir().unwrap();
        let stage1 = stage1_tmp.path().to_path_buf();
        save_checkpoint(&stage1, &Learner::new(&tiny(), &device).unwrap()).unwrap();
        let vision = |l: &Learner| {
            let names = l.params.trainable.iter().map(|(n, _)| n.as_str());
            names.filter(|n| n.starts_with("vision_tower.")).count()
        };
        let open = |freeze| {
            let cfg = TrainConfig {
                init: Some(stage1.clone()),
                freeze_vision: freeze,
                ..tiny()
            };
            fresh(&cfg, &device).unwrap()
        };
        let trained = open(None);
        assert!(vision(&trained) > 0, "stage 1's choice: the tower trains");
        let frozen = open(Some(true));
        assert_eq!(vision(&frozen), 0);
        assert!(frozen.params.trainable.len() < trained.params.trainable.len());
        assert!(frozen.model.config().bridgevla.freeze_vision);
        // The checkpoint records it, so a resumed run keeps the tower frozen.
        let run_tmp = tempfile::tempdir().unwrap();
        let run = run_tmp.path().to_path_buf();
        save_checkpoint(&run, &frozen).unwrap();
        let saved =
            bridgevla_model::PaliGemmaConfig::from_file(&checkpoint_dir(&run).join("config.json"))
                .unwrap();
        assert!(saved.bridgevla.freeze_vision);
        let cfg = TrainConfig {
            init: Some(stage1.clone()),
            freeze_vision: Some(true),
            ..tiny()
        };
        let resumed = open_learner(&run, &cfg, true, &device).unwrap();
        assert_eq!(vision(&resumed), 0);
        // A share of the learning rate for a tower that the weights keep frozen is refused.
        let cfg = TrainConfig {
            init: Some(run.clone()),
            vision_lr_share: Some(0.1),
            ..tiny()
        };
        let err = fresh(&cfg, &device).err().unwrap().to_string();
        assert!(
            err.contains("--vision-lr 0.1") && err.contains("--freeze-vision false"),
            "{err}"
        );
        let cfg = TrainConfig {
            freeze_vision: Some(false),
            ..cfg
        };
        assert!(vision(&fresh(&cfg, &device).unwrap()) > 0);
    }

    #[test]
    fn init_from_weights_of_another_preset_is_refused() {
        let device = Device::Cpu;
        let stage1_tmp = tempfile::tempdir().unwrap();
        let stage1 = stage1_tmp.path().to_path_buf();
        save_checkpoint(&stage1, &Learner::new(&tiny(), &device).unwrap()).unwrap();
        let cfg = TrainConfig {
            init: Some(stage1.clone()),
            ..TrainConfig::grounding("small")
        };
        let err = fresh(&cfg, &device).err().unwrap().to_string();
        assert!(err.contains("is not a --preset small model"), "{err}");
        let cfg = TrainConfig {
            init: Some(stage1),
            ..tiny()
        };
        assert!(fresh(&cfg, &device).is_ok());
    }
}
