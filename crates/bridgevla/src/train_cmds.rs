//! `train`, `pretrain`, `eval` and `validate`: learn from demos, act in the benchmark, report.

use crate::device::DeviceArgs;
use crate::sim_cmds::parse_tasks;
use anyhow::{Context, Result, bail};
use bridgevla_model::TranslationHead;
use bridgevla_sim::demos::GenSettings;
use bridgevla_sim::grounding::GroundingObjects;
use bridgevla_train::Policy;
use bridgevla_train::config::KeyframeSampling;
use bridgevla_train::eval::{Agent, Departure, EvalReport, Protocol, evaluate};
use bridgevla_train::samples::Dataset;
use bridgevla_train::train::{GROUNDING_CAMERA_SIZE, resolve_checkpoint};
use bridgevla_train::train::{
    Progress, StepMetrics, SuccessPoint, TrainConfig, checkpoint_dir, train,
};
use bridgevla_train::validate::{grounding_accuracy, validate};
use bridgevla_train::variations::{
    TrainedVariations, VariationSplit, split_by_variation, trained_variations,
};
use candle_core::Device;
use indicatif::{ProgressBar, ProgressStyle};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The defaults of every training flag: [`TrainConfig::default`], the one place they live.
fn defaults() -> TrainConfig {
    TrainConfig::default()
}

/// The model and schedule every training run takes (`train` and `pretrain`).
#[derive(Debug, clap::Args)]
pub struct ScheduleArgs {
    /// Model preset (`bridgevla preset --help` lists them).
    #[arg(long, default_value_t = defaults().preset)]
    preset: String,
    #[command(flatten)]
    precision: crate::device::DtypeArgs,
    /// `heatmap` (BridgeVLA) or `regression`: the paper's table-1 ablation, an MLP on
    /// the pooled image tokens regressing the position (MSE loss).
    #[arg(long, default_value_t = defaults().translation)]
    translation: TranslationHead,
    #[arg(long, default_value_t = defaults().steps)]
    steps: usize,
    /// Let the learning-rate schedule span this many steps (at least --steps): the run
    /// stops part-way down the cosine, at a still-high rate.
    #[arg(long, value_name = "STEPS")]
    schedule_steps: Option<usize>,
    #[arg(long, default_value_t = defaults().batch)]
    batch: usize,
    /// Peak learning rate (linear warmup, then cosine decay to 10 %).
    #[arg(long, default_value_t = defaults().lr)]
    lr: f64,
    /// Steps of linear warmup to the peak learning rate.
    #[arg(long, value_name = "STEPS", default_value_t = defaults().warmup)]
    warmup: usize,
    /// AdamW's decoupled weight decay.
    #[arg(long, default_value_t = defaults().weight_decay)]
    weight_decay: f64,
    /// Clip the gradient's global norm to this.
    #[arg(long, value_name = "NORM", default_value_t = defaults().clip)]
    clip: f64,
    /// Seed of the random weights and of every batch (samples, augmentation, generated
    /// scenes): the same seed gives the same batches, another one measures the spread.
    #[arg(long, default_value_t = defaults().seed)]
    seed: u64,
    /// Steps between checkpoints.
    #[arg(long, default_value_t = defaults().save_every)]
    save_every: usize,
    /// Threads preparing batches (rendering the views) beside the training step.
    #[arg(long, default_value_t = defaults().workers)]
    workers: usize,
    /// The objects of the generated grounding scenes: `primitives` (blocks, cylinders,
    /// balls, squares, plates, targets in the benchmark's colours) or `benchmark`
    /// (those, and cubes, jars, buttons, pegs and the grocery items by name).
    #[arg(long, value_name = "OBJECTS", value_parser = parse_grounding_objects,
          default_value = default_grounding_objects())]
    grounding_objects: GroundingObjects,
}

/// The default of every `--grounding-objects` (the training config's).
pub fn default_grounding_objects() -> &'static str {
    defaults().grounding_objects.name()
}

pub fn parse_grounding_objects(name: &str) -> std::result::Result<GroundingObjects, String> {
    GroundingObjects::from_name(name).map_err(|e| e.to_string())
}

pub fn parse_keyframe_sampling(name: &str) -> std::result::Result<KeyframeSampling, String> {
    KeyframeSampling::from_name(name).map_err(|e| e.to_string())
}

impl ScheduleArgs {
    fn apply(&self, cfg: &mut TrainConfig) {
        cfg.preset = self.preset.clone();
        cfg.dtype = self.precision.dtype;
        cfg.translation = self.translation;
        cfg.steps = self.steps;
        cfg.schedule_steps = self.schedule_steps;
        cfg.batch = self.batch;
        cfg.lr = self.lr;
        cfg.warmup = self.warmup;
        cfg.weight_decay = self.weight_decay;
        cfg.clip = self.clip;
        cfg.seed = self.seed;
        cfg.save_every = self.save_every;
        cfg.workers = self.workers;
        cfg.grounding_objects = self.grounding_objects;
    }
}

#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    #[command(flatten)]
    device: DeviceArgs,
    /// Episode root written by `bridgevla gen`; repeat it to train on several roots of
    /// the same tasks (plain and perturbed recordings, say), --demos from each.
    #[arg(long, required_unless_present = "resume", value_name = "DIR")]
    data: Vec<PathBuf>,
    /// Tasks to train on: comma-separated names or `all` (every task folder under the first --data).
    #[arg(long, default_value = "all")]
    tasks: String,
    #[command(flatten)]
    schedule: ScheduleArgs,
    /// Demos per task (and per --data root) to use (default: all on disk).
    #[arg(long)]
    demos: Option<usize>,
    /// Evaluate on the training tasks at every checkpoint that is a multiple of this
    /// many steps (and at the end): the success curve in success.jsonl / success.png.
    #[arg(long)]
    eval_every: Option<usize>,
    /// Episodes per task of each of those evaluations.
    #[arg(long, default_value_t = defaults().eval_episodes)]
    eval_episodes: usize,
    /// Start from the weights of this run (e.g. a `bridgevla pretrain` run) instead of random ones.
    #[arg(long, value_name = "RUN")]
    init: Option<PathBuf>,
    /// Make every K-th step a grounding step (as `pretrain`), so that fine-tuning keeps
    /// what stage 1 taught.
    #[arg(long, value_name = "K")]
    grounding_every: Option<usize>,
    /// Append the gripper's state to every prompt ("... . gripper open"), `true` or
    /// `false` (default: the preset's, or the `--init` checkpoint's, choice).
    #[arg(long, value_name = "BOOL")]
    gripper_state_prompt: Option<bool>,
    /// Append the number of the action asked for to every prompt ("... . step 2"), as
    /// RVT feeds its time step, `true` or `false` (default: the preset's, or the
    /// `--init` checkpoint's, choice); a robot then sends its action count with each
    /// observation.
    #[arg(long, value_name = "BOOL")]
    step_prompt: Option<bool>,
    /// Keep the `--init` checkpoint's vision tower as it is, `true` or `false` (default:
    /// that checkpoint's choice), as the paper keeps its pre-trained SigLIP: the demos
    /// then cannot bend what stage 1 taught it to see (docs/results.md has what that did
    /// to the small preset: better with 3 demos, worse with 10).
    #[arg(long, value_name = "BOOL", requires = "init")]
    freeze_vision: Option<bool>,
    /// Train the vision tower at this share of --lr (0 to 1; default: at --lr, as the
    /// rest): between freezing it, which keeps what stage 1 taught it to see, and
    /// training it in full, which makes the grasps precise.
    #[arg(long, value_name = "SHARE")]
    vision_lr: Option<f64>,
    /// How a step draws a task's demo samples: `chains` (the reference's overlapping
    /// chains, where an episode's first action is the rarest) or `keyframes` (each
    /// keyframe of each episode alike).
    #[arg(long, value_name = "HOW", value_parser = parse_keyframe_sampling,
          default_value = defaults().keyframe_sampling.name())]
    keyframe_sampling: KeyframeSampling,
    /// The yaw range of the demo samples' rigid augmentation, +- degrees (the
    /// reference's 45 by default; grounding steps always use 45).
    #[arg(long, value_name = "DEG", default_value_t = defaults().augment_yaw_deg)]
    augment_yaw: f32,
    /// Repaint this share of the demo samples (0 to 1) under a random permutation of the
    /// named colours, cloud and instruction alike ("push the red button" becomes "push
    /// the blue button" with the buttons' colours swapped), so that a few demos also
    /// teach the colour variations they never show. Default: none.
    #[arg(long, value_name = "SHARE")]
    colour_swap: Option<f64>,
    /// Evaluate and save a moving average of the weights, with this decay per step
    /// (0.999 say: about the last thousand steps); the optimiser's own weights are kept
    /// beside it for --resume. Default: the weights as trained.
    #[arg(long, value_name = "DECAY")]
    ema: Option<f64>,
    /// Run folder (config, metrics.jsonl, loss.png, checkpoint/).
    #[arg(long, required_unless_present = "resume")]
    out: Option<PathBuf>,
    /// Continue the interrupted run in this folder from its last checkpoint, under the
    /// config it was started with; only --steps, --save-every, --workers, --eval-every
    /// and --eval-episodes may be given with it (what the run learns cannot change).
    #[arg(long, value_name = "RUN", conflicts_with_all = [
        "data", "out", "tasks", "demos", "init", "grounding_every", "gripper_state_prompt", "step_prompt", "keyframe_sampling",
        "freeze_vision", "vision_lr", "augment_yaw", "colour_swap", "ema",
        "preset", "dtype", "translation", "schedule_steps", "batch", "lr", "warmup", "weight_decay", "clip",
        "seed", "grounding_objects",
    ])]
    resume: Option<PathBuf>,
}

/// A progress bar over training steps.
struct Bar(ProgressBar);

impl Progress for Bar {
    fn start(&mut self, first: usize, total: usize) {
        self.0.set_length(total as u64);
        self.0.set_position(first as u64);
        self.0.reset_eta();
    }
    fn step(&mut self, m: &StepMetrics) -> bool {
        self.0.set_message(format!(
            "loss {:.3} (translation {:.3}) {:.1} samples/s",
            m.loss, m.translation, m.samples_per_s
        ));
        self.0.inc(1);
        true
    }
    fn checkpoint(&mut self, step: usize) {
        if self.0.is_hidden() {
            eprintln!("checkpoint at step {step}");
        }
    }
    fn demos(&mut self, per_task: &[(String, usize)], pairs: usize) {
        let tasks: Vec<String> = per_task.iter().map(|(t, n)| format!("{t} {n}")).collect();
        self.say(format!(
            "demos: {} ({pairs} training pairs)",
            tasks.join(", ")
        ));
    }
    fn evaluated(&mut self, point: &SuccessPoint) {
        let tasks: Vec<String> = point
            .tasks
            .iter()
            .map(|(t, s)| format!("{t} {:.0}%", 100.0 * s))
            .collect();
        let line = format!(
            "step {}: success {:.1}% ({})",
            point.step,
            100.0 * point.mean,
            tasks.join(", ")
        );
        self.say(line);
    }
}

impl Bar {
    /// A line above the bar, or on stderr where the bar is hidden (not a terminal).
    fn say(&self, line: String) {
        if self.0.is_hidden() {
            eprintln!("{line}");
        } else {
            self.0.println(line);
        }
    }
}

pub(crate) fn bar(template: &str) -> Result<ProgressBar> {
    Ok(ProgressBar::new(0)
        .with_style(ProgressStyle::with_template(template)?.progress_chars("=> ")))
}

pub(crate) fn run_training(
    run: &Path,
    cfg: &TrainConfig,
    resume: bool,
    device: &Device,
) -> Result<()> {
    let mut progress = Bar(bar(
        "{spinner} training [{bar:30}] step {pos}/{len} ETA {eta} {msg}",
    )?);
    let metrics = train(run, cfg, resume, device, &mut progress)?;
    progress.0.finish_and_clear();
    // The last fine-tuning step (not an interleaved grounding step, whose other terms read 0).
    let last = metrics
        .iter()
        .rev()
        .find(|m| !m.grounding)
        .or(metrics.last());
    if let Some(last) = last.filter(|m| m.grounding) {
        println!("step {}: grounding loss {:.4}", last.step + 1, last.loss);
    } else if let Some(last) = last {
        println!(
            "step {}: loss {:.4} (translation {:.4}, rotation {:.4}, gripper {:.4}, collision {:.4})",
            last.step + 1,
            last.loss,
            last.translation,
            last.rotation,
            last.gripper,
            last.collision
        );
    }
    println!(
        "run -> {} (checkpoint {}, metrics.jsonl, loss.png)",
        run.display(),
        checkpoint_dir(run).display()
    );
    Ok(())
}

/// Whether the user typed flag `id` (not a default).
fn given(matches: &clap::ArgMatches, id: &str) -> bool {
    matches.value_source(id) == Some(clap::parser::ValueSource::CommandLine)
}

/// Continues the run in `run` with the config it was started with, changed only where
/// the user gave one of the flags that do not change what it learns.
fn resume_run(run: &Path, device: &Device, overrides: impl FnOnce(&mut TrainConfig)) -> Result<()> {
    let path = run.join("config.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("{} is not a run folder (no config.json)", run.display()))?;
    let mut cfg: TrainConfig =
        serde_json::from_str(&text).with_context(|| format!("{} is malformed", path.display()))?;
    overrides(&mut cfg);
    run_training(run, &cfg, true, device)
}

impl ScheduleArgs {
    /// The flags of a resumed run that the user gave (clap refuses the others), with the
    /// command's evaluation flags: `--eval-every` and (its id, its value) of the
    /// episodes-per-evaluation flag (`--eval-episodes` or `--eval-scenes`).
    fn override_given(
        &self,
        cfg: &mut TrainConfig,
        m: &clap::ArgMatches,
        (eval_every, (episodes_id, episodes)): (Option<usize>, (&str, usize)),
    ) {
        if given(m, "eval_every") {
            cfg.eval_every = eval_every;
        }
        if given(m, episodes_id) {
            cfg.eval_episodes = episodes;
        }
        if given(m, "steps") {
            cfg.steps = self.steps;
        }
        if given(m, "save_every") {
            cfg.save_every = self.save_every;
        }
        if given(m, "workers") {
            cfg.workers = self.workers;
        }
    }
}

pub fn run_train(args: &TrainArgs, matches: &clap::ArgMatches) -> Result<()> {
    if let Some(run) = &args.resume {
        let evaluation = (args.eval_every, ("eval_episodes", args.eval_episodes));
        return resume_run(run, &args.device.open()?, |cfg| {
            args.schedule.override_given(cfg, matches, evaluation);
        });
    }
    let (Some((data, more_data)), Some(out)) = (args.data.split_first(), &args.out) else {
        bail!("--data and --out are required for a new run");
    };
    let tasks = crate::data_cmds::dataset_tasks(&args.tasks, data)?;
    // Every further root must hold the same tasks (checked before a run folder is made).
    for root in more_data {
        crate::data_cmds::dataset_tasks(&tasks.join(","), root)?;
    }
    // Absolute, so that `--resume` works from any directory.
    let absolute = |p: &Path| {
        std::path::absolute(p).with_context(|| format!("cannot resolve {}", p.display()))
    };
    let mut cfg = TrainConfig::new(absolute(data)?, tasks, &args.schedule.preset);
    cfg.more_data = more_data
        .iter()
        .map(|p| absolute(p))
        .collect::<Result<_>>()?;
    args.schedule.apply(&mut cfg);
    cfg.demos = args.demos;
    cfg.eval_every = args.eval_every;
    cfg.eval_episodes = args.eval_episodes;
    cfg.init = args.init.as_deref().map(absolute).transpose()?;
    cfg.grounding_every = args.grounding_every;
    cfg.gripper_state_prompt = args.gripper_state_prompt;
    cfg.step_prompt = args.step_prompt;
    cfg.freeze_vision = args.freeze_vision;
    cfg.vision_lr_share = args.vision_lr;
    cfg.keyframe_sampling = args.keyframe_sampling;
    cfg.augment_yaw_deg = args.augment_yaw;
    cfg.colour_swap = args.colour_swap;
    cfg.ema_decay = args.ema;
    run_training(out, &cfg, false, &args.device.open()?)
}

#[derive(Debug, clap::Args)]
pub struct PretrainArgs {
    #[command(flatten)]
    device: DeviceArgs,
    #[command(flatten)]
    schedule: ScheduleArgs,
    /// Measure grounding accuracy on held-out scenes at every checkpoint that is a
    /// multiple of this many steps (and at the end): success.jsonl / success.png.
    #[arg(long)]
    eval_every: Option<usize>,
    /// Held-out scenes per measurement.
    #[arg(long, default_value_t = TrainConfig::grounding(&defaults().preset).eval_episodes)]
    eval_scenes: usize,
    /// 2D grounding records to train on (the paper's stage 1): RoboPoint's detection
    /// JSON, a COCO instances file, a JSONL of {image, prompt, boxes, units}, or a folder
    /// of them. Without it, the benchmark's generated 3D scenes.
    #[arg(long, value_name = "FILE_OR_DIR")]
    data: Option<PathBuf>,
    /// With --data: the share of steps made of its records, the rest of generated
    /// scenes (default 1: records only).
    #[arg(long, value_name = "F", requires = "data")]
    grounding_mix: Option<f64>,
    /// Run folder (config, metrics.jsonl, loss.png, checkpoint/).
    #[arg(long, required_unless_present = "resume")]
    out: Option<PathBuf>,
    /// Continue the interrupted run in this folder from its last checkpoint, under the
    /// config it was started with; only --steps, --save-every, --workers, --eval-every
    /// and --eval-scenes may be given with it.
    #[arg(long, value_name = "RUN", conflicts_with_all = ["out", "data", "grounding_mix", "preset", "dtype", "translation", "schedule_steps", "batch", "lr", "warmup", "weight_decay", "clip", "seed", "grounding_objects"])]
    resume: Option<PathBuf>,
}

pub fn run_pretrain(args: &PretrainArgs, matches: &clap::ArgMatches) -> Result<()> {
    if let Some(run) = &args.resume {
        let evaluation = (args.eval_every, ("eval_scenes", args.eval_scenes));
        return resume_run(run, &args.device.open()?, |cfg| {
            args.schedule.override_given(cfg, matches, evaluation);
        });
    }
    let Some(out) = &args.out else {
        bail!("--out is required for a new run");
    };
    let mut cfg = TrainConfig::grounding(&args.schedule.preset);
    args.schedule.apply(&mut cfg);
    cfg.eval_every = args.eval_every;
    cfg.eval_episodes = args.eval_scenes;
    cfg.grounding_data = args.data.as_deref().map(std::path::absolute).transpose()?;
    cfg.grounding_mix = args.grounding_mix;
    run_training(out, &cfg, false, &args.device.open()?)
}

#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    #[command(flatten)]
    precision: crate::device::DtypeArgs,
    #[command(flatten)]
    decode: crate::device::DecodeArgs,
    #[command(flatten)]
    device: DeviceArgs,
    /// A run folder (its checkpoint/) or a checkpoint folder.
    #[arg(long, required_unless_present_any = ["policy", "remote"])]
    checkpoint: Option<PathBuf>,
    /// A reference policy instead of a checkpoint.
    #[arg(long, value_parser = ["expert", "noop", "random"], conflicts_with_all = ["checkpoint", "remote"])]
    policy: Option<String>,
    /// A policy server (`bridgevla serve`) instead of a local checkpoint: the same
    /// episodes, each observation sent to it.
    #[arg(long, value_name = "ws://HOST:PORT", conflicts_with = "checkpoint")]
    remote: Option<String>,
    #[arg(long, default_value = "all")]
    tasks: String,
    /// Episodes per task and seed.
    #[arg(long, default_value_t = 25)]
    episodes: usize,
    #[arg(long, default_value_t = 3)]
    seeds: usize,
    /// Camera image size (default: that of the checkpoint's demos, else 128; a checkpoint
    /// refuses another).
    #[arg(long)]
    image_size: Option<usize>,
    /// Write the results as JSON: `{"tasks": {"<task>": {"success_mean", "success_std", "episodes"}}, "mean", "view_fusion"}`,
    /// `"demo_scenes": <gen seed>` with --demo-scenes, and for a run folder `"variations": {"<task>": {"seen", "unseen"}}`,
    /// the episodes in the variations its demos show and in the others (with --suite: `{"suite", "rows": {"<task>": {"<setting>": {...}}}, "mean", "ratio"}`
    /// and a heat-table PNG beside it).
    #[arg(long, value_name = "FILE.json")]
    json: Option<PathBuf>,
    /// Run a generalisation suite: `colosseum`, every task unperturbed, under each
    /// perturbation factor and under all of them at once; `gembench`, the tasks (level
    /// 1, new placements) and the held-out tasks based on them (levels 2-4; `bridgevla
    /// tasks --suite gembench` lists them).
    #[arg(long, value_parser = ["colosseum", "gembench"])]
    suite: Option<String>,
    /// The suite's factors, comma-separated (default: every one; `bridgevla tasks
    /// --factors` lists them).
    #[arg(long, requires = "suite", value_name = "F,F,...")]
    factors: Option<String>,
    /// Write one rerun recording per episode, `DIR/<setting>/<task>/seed<S>_episode<E>.rrd`:
    /// the cameras, the fused cloud, both passes' views and heatmaps, the predicted and
    /// the expert's keyframes and the success check, per action. Open one with the rerun
    /// viewer (`pip install rerun-sdk`, `rerun FILE.rrd`). Needs a binary built with
    /// `--features record`.
    #[arg(long, value_name = "DIR")]
    record: Option<PathBuf>,
    /// Set the episodes in the scenes of the demos under DIR (a `gen` folder; its
    /// gen.json names their seed and perturbations) instead of held-out ones: episode e
    /// of seed s is demo s x episodes + e, so `--episodes 10 --seeds 1` replays the
    /// scenes a `train --demos 10` run learnt from. The gap to the held-out result is
    /// how much the policy learnt its demos rather than its tasks.
    #[arg(long, value_name = "DIR", conflicts_with = "suite")]
    demo_scenes: Option<PathBuf>,
}

/// The recorder of `eval --record DIR`.
#[cfg(feature = "record")]
fn recorder(dir: &Path) -> Result<std::sync::Arc<dyn bridgevla_train::record::Recorder>> {
    Ok(std::sync::Arc::new(bridgevla_record::RerunRecorder::new(
        dir,
    )))
}

#[cfg(not(feature = "record"))]
fn recorder(dir: &Path) -> Result<std::sync::Arc<dyn bridgevla_train::record::Recorder>> {
    bail!(
        "--record {}: this bridgevla was built without rerun recordings; rebuild it with \
         `cargo build --release -p bridgevla --features record`",
        dir.display()
    )
}

fn print_report(report: &EvalReport) {
    println!(
        "{:<30} {:>8} {:>9} {:>7}",
        "task", "episodes", "success", "std"
    );
    for (name, r) in &report.tasks {
        println!(
            "{name:<30} {:>8} {:>8.1}% {:>6.1}%",
            r.episodes,
            100.0 * r.success_mean,
            100.0 * r.success_std
        );
    }
    println!("{:<30} {:>8} {:>8.1}%", "mean", "", 100.0 * report.mean);
    if let Some(seed) = report.demo_scenes {
        println!(
            "(in the scenes of `gen --seed {seed}`'s demos: the training scenes, not held out)"
        );
    }
    if let Some(split) = &report.variations {
        print_variations(split);
    }
    print_departures(report);
}

/// Success in the variations the demos show against the others, where there are others.
fn print_variations(split: &BTreeMap<String, VariationSplit>) {
    let all = bridgevla_train::variations::total(split);
    if all.unseen.episodes == 0 {
        println!("(every episode is in a variation the demos show)");
        return;
    }
    println!(
        "in the variations the demos show: {}; in the others: {}",
        all.seen, all.unseen
    );
    for (task, s) in split.iter().filter(|(_, s)| s.unseen.episodes > 0) {
        println!("  {task:<28} shown {}, others {}", s.seen, s.unseen);
    }
}

/// Per task, the failed episodes counted by the step at which they first left the
/// expert's plan, and how: where a policy goes wrong, not only how often.
fn print_departures(report: &EvalReport) {
    use bridgevla_train::eval::{DEPARTURE_DEG, DEPARTURE_M, FAR_M};
    let by_task = bridgevla_train::eval::departures(&report.episodes);
    if by_task.is_empty() {
        return;
    }
    println!(
        "failed episodes by the first action off the expert's (far: > {} cm, near: > {} cm, \
         turn: > {DEPARTURE_DEG} deg, gripper: the other state):",
        100.0 * FAR_M,
        100.0 * DEPARTURE_M,
    );
    for (task, counts) in by_task {
        println!("  {task:<28} {}", departure_line(&counts));
    }
}

/// "step 1: 5 (far 3, turn 2), never: 1": the steps in order, the episodes that never
/// left the plan last.
fn departure_line(counts: &BTreeMap<Option<Departure>, usize>) -> String {
    // Ordered by step, then kind: each step's total and its kinds in one entry.
    let mut steps: BTreeMap<usize, (usize, Vec<String>)> = BTreeMap::new();
    for (d, n) in counts.iter().filter_map(|(d, n)| d.map(|d| (d, n))) {
        let (total, kinds) = steps.entry(d.step).or_default();
        *total += n;
        kinds.push(format!("{} {n}", d.miss.name()));
    }
    let mut parts: Vec<String> = (steps.iter())
        .map(|(k, (total, kinds))| format!("step {}: {total} ({})", k + 1, kinds.join(", ")))
        .collect();
    if let Some(never) = counts.get(&None) {
        parts.push(format!("never: {never}"));
    }
    parts.join(", ")
}

/// `DIR/eval.json` -> `DIR/eval_episodes.jsonl`.
fn episodes_path(json: &Path) -> PathBuf {
    let stem = json.file_stem().and_then(|s| s.to_str()).unwrap_or("eval");
    json.with_file_name(format!("{stem}_episodes.jsonl"))
}

/// [`evaluate`] under a progress bar of its episodes.
pub(crate) fn evaluate_with_bar(
    agent: &Agent,
    tasks: &[&'static bridgevla_sim::Task],
    protocol: &Protocol,
    pictures: Option<&Path>,
) -> Result<EvalReport> {
    let total = (tasks.len() * protocol.episodes * protocol.seeds) as u64;
    let pb = bar("{spinner} evaluating [{bar:30}] {pos}/{len} episodes ETA {eta}")?;
    pb.set_length(total);
    let report = evaluate(agent, tasks, protocol, pictures, &|| pb.inc(1))?;
    pb.finish_and_clear();
    Ok(report)
}

/// Evaluates, prints the report and writes it to `json`; `run` (the agent's training
/// run, if known) splits the result by the variations its demos show.
pub(crate) fn run_evaluation(
    agent: &Agent,
    tasks: &[&'static bridgevla_sim::Task],
    protocol: &Protocol,
    json: Option<&Path>,
    run: Option<&Path>,
) -> Result<EvalReport> {
    let pictures = json.and_then(Path::parent).map(|p| p.join("eval_pictures"));
    if let Some(dir) = &pictures {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let trained = run.and_then(demo_variations);
    let mut report = evaluate_with_bar(agent, tasks, protocol, pictures.as_deref())?;
    report.variations = trained.map(|t| split_by_variation(&report.episodes, &t));
    print_report(&report);
    if let Some(path) = json {
        crate::write_json(path, &report)?;
        let episodes = episodes_path(path);
        bridgevla_train::eval::write_episodes(&episodes, &report.episodes)?;
        println!(
            "results -> {} (each episode: {})",
            path.display(),
            episodes.display()
        );
        if let (Some(dir), Agent::Model(_)) = (&pictures, agent) {
            println!("views and predicted heatmaps per task -> {}", dir.display());
        }
    }
    Ok(report)
}

/// The variations of the demos `run` trained on, or `None` (said why) when they cannot
/// be read: the result is still worth having without the split.
fn demo_variations(run: &Path) -> Option<TrainedVariations> {
    match trained_variations(run) {
        Ok(found) => found,
        Err(e) => {
            eprintln!(
                "note: cannot tell which variations the demos of {} show ({e}); no split by them",
                run.display()
            );
            None
        }
    }
}

/// Loads the policy of a run folder (its checkpoint/) or of a checkpoint folder.
pub fn load_policy(dir: &Path, device: &Device, dtype: candle_core::DType) -> Result<Policy> {
    let dir = resolve_checkpoint(dir);
    Policy::from_checkpoint_as(&dir, device, dtype)
        .with_context(|| format!("cannot load the checkpoint {}", dir.display()))
}

pub fn run_eval(args: &EvalArgs) -> Result<()> {
    let tasks = parse_tasks(&args.tasks)?;
    if let (Some(fusion), None) = (args.decode.view_fusion, &args.checkpoint) {
        bail!(
            "--view-fusion {fusion} decodes the heatmaps of a --checkpoint run here; a reference \
             policy has none, and a server (--remote) decodes by its own `serve --view-fusion`"
        );
    }
    let policy;
    let remote;
    let agent = match (&args.checkpoint, args.policy.as_deref()) {
        (Some(dir), _) => {
            policy = load_policy(dir, &args.device.open()?, args.precision.dtype())?
                .with_view_fusion(args.decode.view_fusion());
            Agent::Model(&policy)
        }
        (None, None) if args.remote.is_some() => {
            let url = args.remote.clone().unwrap_or_default();
            remote = crate::serve_cmd::Remote::connect(&url)?;
            Agent::Remote(&remote)
        }
        (None, Some("expert")) => Agent::Expert,
        (None, Some("noop")) => Agent::Noop,
        (None, Some("random")) => Agent::Random,
        _ => bail!("pass --checkpoint RUN or --policy expert|noop|random"),
    };
    let recorded = match &agent {
        Agent::Model(p) => p
            .model
            .config()
            .bridgevla
            .trained_on
            .as_ref()
            .map(|t| t.camera_size),
        Agent::Remote(actor) => actor.camera_size(),
        _ => None,
    };
    let image_size = match (args.image_size, recorded) {
        (Some(asked), Some(size)) if asked != size => bail!(
            "--image-size {asked}: the checkpoint was trained on {size}-pixel cameras \
             (its views of other cameras are not what it learnt from)"
        ),
        (Some(size), _) | (None, Some(size)) => size,
        (None, None) => 128,
    };
    let mut protocol = Protocol::new(args.episodes, args.seeds, image_size);
    if let Some(dir) = &args.record {
        protocol.recorder = Some(recorder(dir)?);
    }
    if let Some(dir) = &args.demo_scenes {
        let recorded = GenSettings::read(dir)
            .with_context(|| format!("--demo-scenes {}: not a demo folder", dir.display()))?;
        protocol = protocol.in_scenes_of(&recorded);
    }
    let outcome = run_suite_or_tasks(args, &agent, &tasks, &protocol);
    if let (Some(dir), Ok(())) = (&args.record, &outcome) {
        println!(
            "one recording per episode -> {} (open one with `rerun FILE.rrd`)",
            dir.display()
        );
    }
    outcome
}

fn run_suite_or_tasks(
    args: &EvalArgs,
    agent: &Agent,
    tasks: &[&'static bridgevla_sim::Task],
    protocol: &Protocol,
) -> Result<()> {
    if args.suite.as_deref() == Some("gembench") {
        if args.factors.is_some() {
            bail!("--factors belongs to --suite colosseum; gembench's levels are unperturbed");
        }
        return crate::suite_cmd::run_gembench(agent, tasks, protocol, args.json.as_deref());
    }
    if args.suite.is_some() {
        let factors = crate::suite_cmd::parse_factors(args.factors.as_deref())?;
        return crate::suite_cmd::run_colosseum(
            agent,
            tasks,
            &factors,
            protocol,
            args.json.as_deref(),
        );
    }
    run_evaluation(
        agent,
        tasks,
        protocol,
        args.json.as_deref(),
        args.checkpoint.as_deref(),
    )?;
    Ok(())
}

#[derive(Debug, clap::Args)]
pub struct ValidateArgs {
    #[command(flatten)]
    precision: crate::device::DtypeArgs,
    #[command(flatten)]
    device: DeviceArgs,
    /// A run folder (its checkpoint/) or a checkpoint folder.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Held-out demos (`bridgevla gen --seed` other than the training demos').
    #[arg(long, required_unless_present_any = ["grounding_scenes", "grounding"])]
    data: Option<PathBuf>,
    /// Instead of demos: measure stage-1 grounding on this many held-out labelled scenes.
    #[arg(long, conflicts_with = "data")]
    grounding_scenes: Option<usize>,
    /// The objects of those scenes (as `pretrain --grounding-objects`).
    #[arg(long, value_name = "OBJECTS", value_parser = parse_grounding_objects,
          default_value = default_grounding_objects(), requires = "grounding_scenes")]
    grounding_objects: GroundingObjects,
    /// Instead of demos: the share of these held-out 2D grounding records (RoboPoint,
    /// COCO or JSONL, as `pretrain --data` reads) whose heatmap peak is inside a box.
    #[arg(long, value_name = "FILE_OR_DIR", conflicts_with_all = ["data", "grounding_scenes"])]
    grounding: Option<PathBuf>,
    #[arg(long, default_value = "all")]
    tasks: String,
    /// Episodes per task to score (default: all on disk).
    #[arg(long)]
    episodes: Option<usize>,
    /// Write the results as JSON: `{"tasks": {"<task>": [{"keyframe", "coarse_mm", ...}]}}`.
    #[arg(long, value_name = "FILE.json")]
    json: Option<PathBuf>,
}

pub fn run_validate(args: &ValidateArgs) -> Result<()> {
    let policy = load_policy(
        &args.checkpoint,
        &args.device.open()?,
        args.precision.dtype(),
    )?;
    if let Some(scenes) = args.grounding_scenes {
        validate_on_scenes(
            &policy,
            scenes,
            args.grounding_objects,
            args.json.as_deref(),
        )
    } else if let Some(path) = &args.grounding {
        validate_on_records(&policy, path, args.json.as_deref())
    } else if let Some(data) = &args.data {
        validate_on_demos(&policy, data, args)
    } else {
        bail!("pass --data DIR (held-out demos), --grounding FILE or --grounding-scenes N")
    }
}

/// Stage 1's grounding on `scenes` generated held-out scenes.
fn validate_on_scenes(
    policy: &Policy,
    scenes: usize,
    objects: GroundingObjects,
    json: Option<&Path>,
) -> Result<()> {
    let r = grounding_accuracy(policy, scenes, GROUNDING_CAMERA_SIZE, objects)?;
    println!(
        "grounding on {} held-out scenes: {:.1}% within 3 cm, {:.1}% nearest to the named object \
         ({:.1}% of the {} whose colour alone names it), mean error {:.1} mm",
        r.scenes,
        100.0 * r.hits,
        100.0 * r.right_object,
        100.0 * r.right_object_unique_colour,
        r.unique_colour_scenes,
        r.error_mm
    );
    println!(
        "  weakest colours (right / asked; the wrong guesses' colours): {}",
        r.weakest_colours(4).join("; ")
    );
    if let Some(path) = json {
        crate::write_json(path, &r)?;
    }
    Ok(())
}

/// The grounding on held-out 2D records (RoboPoint, COCO or JSONL).
fn validate_on_records(policy: &Policy, path: &Path, json: Option<&Path>) -> Result<()> {
    let set = bridgevla_data::grounding::read_grounding(path)?;
    let r = bridgevla_train::validate::record_accuracy(policy, &set)?;
    println!(
        "grounding on {} held-out records of {}: {:.1}% with the heatmap peak inside a box",
        r.records,
        path.display(),
        100.0 * r.inside
    );
    if !r.skipped.is_empty() {
        println!("  skipped: {}", set.summary());
    }
    if let Some(json) = json {
        crate::write_json(json, &r)?;
    }
    Ok(())
}

/// Every keyframe of held-out demos, per task and keyframe.
fn validate_on_demos(policy: &Policy, data: &Path, args: &ValidateArgs) -> Result<()> {
    let tasks = crate::data_cmds::dataset_tasks(&args.tasks, data)?;
    let data = Dataset::open(data, &tasks, args.episodes)?;
    let pb = bar("{spinner} validating [{bar:30}] {pos}/{len} keyframes ETA {eta}")?;
    let observations = (0..data.episodes.len()).map(|e| data.first_chain(e).len());
    pb.set_length(observations.sum::<usize>() as u64);
    let report = validate(policy, &data, &|| pb.inc(1))?;
    pb.finish_and_clear();
    println!(
        "{:<30} {:>3} {:>4} {:>10} {:>9} {:>6} {:>11} {:>8} {:>8} {:>9}",
        "task",
        "key",
        "n",
        "coarse mm",
        "final mm",
        "<=1cm",
        "other step",
        "rot deg",
        "gripper",
        "collision"
    );
    for (task, rows) in &report.tasks {
        for r in rows {
            println!(
                "{task:<30} {:>3} {:>4} {:>10.1} {:>9.1} {:>5.0}% {:>10.0}% {:>8.1} {:>7.0}% {:>8.0}%",
                r.keyframe,
                r.samples,
                r.coarse_mm,
                r.fine_mm,
                100.0 * r.within_1cm,
                100.0 * r.wrong_step,
                r.rotation_deg,
                100.0 * r.gripper_accuracy,
                100.0 * r.collision_accuracy
            );
        }
    }
    if let Some(path) = &args.json {
        crate::write_json(path, &report)?;
        println!("results -> {}", path.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use bridgevla_train::eval::Miss;

    #[test]
    fn a_departure_line_counts_each_step_then_its_kinds() {
        let at = |step, miss| Some(Departure { step, miss });
        let counts = BTreeMap::from([
            (at(0, Miss::Far), 3),
            (at(0, Miss::Turn), 2),
            (at(2, Miss::Gripper), 1),
            (None, 4),
        ]);
        assert_eq!(
            departure_line(&counts),
            "step 1: 5 (far 3, turn 2), step 3: 1 (gripper 1), never: 4"
        );
    }
}
