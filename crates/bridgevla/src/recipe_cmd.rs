//! `recipe` and `quickstart`: a measured recipe's every step (demos, stage 1,
//! fine-tuning, evaluation), resumable, into one folder.

use crate::device::{DeviceArgs, DtypeArgs};
use crate::sim_cmds::parse_tasks;
use crate::train_cmds::{
    bar, evaluate_with_bar, load_policy, parse_keyframe_sampling, run_evaluation, run_training,
};
use anyhow::{Context, Result, bail};
use bridgevla_sim::{demos, task_by_name};
use bridgevla_train::config::KeyframeSampling;
use bridgevla_train::eval::{Agent, EvalReport, Protocol};
use bridgevla_train::recipe::{Layout, Recipe, Stage1, recipe, recipes};
use bridgevla_train::train::{TrainConfig, checkpoint_dir};
use candle_core::Device;
use std::path::{Path, PathBuf};

#[derive(Debug, clap::Args)]
pub struct RecipeArgs {
    #[command(flatten)]
    device: DeviceArgs,
    #[command(flatten)]
    precision: DtypeArgs,
    /// The recipe: quickstart, six-task, six-task-3-demos, twelve-task,
    /// twelve-task-3-demos (`--list` describes each).
    #[arg(required_unless_present = "list")]
    name: Option<String>,
    /// List the recipes and what each runs.
    #[arg(long, conflicts_with = "name")]
    list: bool,
    /// Folder for the demos, both runs, `eval.json` (held-out scenes),
    /// `eval_demo_scenes.json` (the demos' own), `summary.md` and `success.png`
    /// (default: `runs/<name>`). Run again to resume.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Seed of both stages' random weights and batches; the demos and the evaluation
    /// episodes stay the same, so other seeds measure the recipe's spread.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

pub fn run_recipe(args: &RecipeArgs) -> Result<()> {
    if args.list {
        for r in recipes()? {
            println!("{:<22} v{}  {}", r.name, r.version, r.about);
            let stage1 = r.stage1.as_ref().map_or(0, |s| s.steps);
            println!(
                "{:<22}      {} tasks x {} demos, stage 1 {stage1} steps, fine-tuning {} steps, eval {} x {}",
                "",
                r.tasks.len(),
                r.demos,
                r.finetune.steps,
                r.eval.episodes,
                r.eval.seeds
            );
        }
        return Ok(());
    }
    let name = args.name.as_deref().unwrap_or_default();
    let recipe = recipe(name)?;
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| Path::new("runs").join(name));
    let device = args.device.open()?;
    run_steps(&recipe, &out, args.seed, &device, &args.precision)?;
    Ok(())
}

/// What a folder was made by: a rerun must be the same recipe, version and seed.
#[derive(Debug, serde::Serialize, serde::Deserialize, PartialEq)]
struct Made {
    recipe: Recipe,
    seed: u64,
}

/// Records `made` in `out/recipe.json`, or checks that it is what the folder holds.
fn claim(out: &Path, made: &Made) -> Result<()> {
    let path = out.join("recipe.json");
    if path.exists() {
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let mut earlier: Made = serde_json::from_str(&text)
            .with_context(|| format!("{} is not a recipe record", path.display()))?;
        // The description is prose, not part of what the folder was made by.
        earlier.recipe.about.clone_from(&made.recipe.about);
        if earlier != *made {
            bail!(
                "{} holds recipe {} v{} at seed {}, not {} v{} at seed {}: use another --out",
                out.display(),
                earlier.recipe.name,
                earlier.recipe.version,
                earlier.seed,
                made.recipe.name,
                made.recipe.version,
                made.seed
            );
        }
        return Ok(());
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    crate::write_json(&path, made)
}

/// Runs every step of `recipe` into `out` (absolute from here on, so that the runs'
/// configs and `train --resume` work from any directory); each resumes what an earlier
/// call finished.
pub fn run_steps(
    recipe: &Recipe,
    out: &Path,
    seed: u64,
    device: &Device,
    precision: &DtypeArgs,
) -> Result<EvalReport> {
    recipe.check()?;
    let out =
        std::path::absolute(out).with_context(|| format!("cannot resolve {}", out.display()))?;
    let tasks = recipe
        .tasks
        .iter()
        .map(|t| task_by_name(t))
        .collect::<Result<Vec<_>, _>>()?;
    claim(
        &out,
        &Made {
            recipe: recipe.clone(),
            seed,
        },
    )?;
    let layout = Layout::new(&out);
    let (stage1, finetune) = recipe.configs(&out, seed, precision.dtype);
    println!(
        "1/4 recording {} expert demos per task ({}) -> {}",
        recipe.demos,
        recipe.tasks.join(", "),
        layout.demos.display()
    );
    record_demos(&tasks, recipe.demos, &layout.demos)?;
    match &stage1 {
        Some(grounding) => {
            println!(
                "2/4 stage 1: grounding pre-training for {} steps -> {}",
                grounding.steps,
                layout.stage1.display()
            );
            run_training(&layout.stage1, grounding, true, device)?;
        }
        None => println!("2/4 stage 1 skipped (none in this recipe)"),
    }
    println!(
        "3/4 fine-tuning on the demos for {} steps -> {}",
        finetune.steps,
        layout.finetune.display()
    );
    run_training(&layout.finetune, &finetune, true, device)?;
    let plan = &recipe.eval;
    println!(
        "4/4 evaluating ({} episodes per task, {} seeds)",
        plan.episodes, plan.seeds
    );
    let policy = load_policy(&checkpoint_dir(&layout.finetune), device, precision.dtype())?;
    let agent = Agent::Model(&policy);
    let protocol = Protocol::new(plan.episodes, plan.seeds, 128);
    let report = run_evaluation(
        &agent,
        &tasks,
        &protocol,
        Some(&layout.eval),
        Some(&layout.finetune),
    )?;
    let fit = evaluate_in_demo_scenes(&agent, &tasks, recipe.demos, &layout)?;
    write_summary(recipe, seed, &out, &report, &fit)?;
    Ok(report)
}

/// How a recipe records its demos: `gen --seed 0`, 128-pixel cameras, unperturbed.
fn demo_settings() -> demos::GenSettings {
    demos::GenSettings {
        seed: 0,
        image_size: 128,
        perturbation: Default::default(),
    }
}

/// The policy in the scenes of its own demos, one episode each, into
/// `eval_demo_scenes.json`: beside the held-out result, how much of it was learnt for
/// the tasks rather than for these scenes.
fn evaluate_in_demo_scenes(
    agent: &Agent,
    tasks: &[&'static bridgevla_sim::Task],
    demos: usize,
    layout: &Layout,
) -> Result<EvalReport> {
    let protocol = Protocol::new(demos, 1, 128).in_scenes_of(&demo_settings());
    let fit = evaluate_with_bar(agent, tasks, &protocol, None)?;
    crate::write_json(&layout.eval_demo_scenes, &fit)?;
    println!(
        "in the scenes of its own demos: {:.1} % -> {}",
        100.0 * fit.mean,
        layout.eval_demo_scenes.display()
    );
    Ok(fit)
}

/// The first `demos` per task, recorded as [`demo_settings`] says (kept if recorded).
fn record_demos(tasks: &[&'static bridgevla_sim::Task], demos: usize, dir: &Path) -> Result<()> {
    let pb = bar("{spinner} recording demos [{bar:30}] {pos}/{len} ETA {eta}")?;
    pb.set_length((tasks.len() * demos) as u64);
    let report = demos::generate(tasks, demos, &demo_settings(), dir, &|_, _| pb.inc(1))?;
    pb.finish_and_clear();
    for (name, t) in &report.tasks {
        println!("  {name}: {}/{} demos", t.expert_success, t.episodes);
    }
    Ok(())
}

/// `out/summary.md`: the recipe, the per-task table (held out, and in the demos'
/// scenes), and the curve beside it.
fn write_summary(
    recipe: &Recipe,
    seed: u64,
    out: &Path,
    report: &EvalReport,
    fit: &EvalReport,
) -> Result<()> {
    let mut md = format!(
        "# {} v{} (training seed {seed})\n\n{}.\n\n| task | success | std | in its demos' scenes |\n| --- | --- | --- | --- |\n",
        recipe.name, recipe.version, recipe.about
    );
    let seen = |task: &str| fit.tasks.get(task).map_or(f64::NAN, |r| r.success_mean);
    for (task, r) in &report.tasks {
        md += &format!(
            "| {task} | {:.1} % | {:.1} | {:.1} % |\n",
            100.0 * r.success_mean,
            100.0 * r.success_std,
            100.0 * seen(task)
        );
    }
    md += &format!(
        "| **mean** | **{:.1} %** | | {:.1} % |\n\n{} held-out episodes per task x {} seeds \
         (`eval.json`){}; one episode in the scene of each of its {} demos per task \
         (`eval_demo_scenes.json`).\n",
        100.0 * report.mean,
        100.0 * fit.mean,
        recipe.eval.episodes,
        recipe.eval.seeds,
        report
            .view_fusion
            .map(|f| format!(", the views' heatmaps decoded by their {f}"))
            .unwrap_or_default(),
        recipe.demos
    );
    if let Some(split) = &report.variations {
        let all = bridgevla_train::variations::total(split);
        if all.unseen.episodes > 0 {
            md += &format!(
                "\nIn the variations its demos show: {} episodes; in the others: {} \
                 (`eval.json`'s `variations`, per task).\n",
                all.seen, all.unseen
            );
        }
    }
    let curve = Layout::new(out).finetune.join("success.png");
    if curve.is_file() {
        std::fs::copy(&curve, out.join("success.png"))
            .with_context(|| format!("cannot copy {}", curve.display()))?;
        md += "\nSuccess during fine-tuning: ![success](success.png)\n";
    }
    let path = out.join("summary.md");
    std::fs::write(&path, md).with_context(|| format!("cannot write {}", path.display()))?;
    println!("summary -> {}", path.display());
    Ok(())
}

#[derive(Debug, clap::Args)]
pub struct QuickstartArgs {
    #[command(flatten)]
    device: DeviceArgs,
    #[command(flatten)]
    precision: DtypeArgs,
    /// Folder for the demos, both runs and `eval.json`.
    #[arg(long, default_value = "runs/quickstart")]
    out: PathBuf,
    /// Tasks to learn, comma-separated (default: the quickstart recipe's: a button named
    /// by colour, a drawer, a tap; pick-and-place needs a longer recipe).
    #[arg(long)]
    tasks: Option<String>,
    /// Expert demos recorded per task (default: the recipe's).
    #[arg(long)]
    demos: Option<usize>,
    /// Stage-1 (grounding) steps of the small preset, batch 8; 0 fine-tunes from random
    /// weights (default: the recipe's).
    #[arg(long)]
    pretrain_steps: Option<usize>,
    /// Stage 1's peak learning rate (default: the recipe's).
    #[arg(long)]
    pretrain_lr: Option<f64>,
    /// Fine-tuning steps, batch 8 (default: the recipe's).
    #[arg(long)]
    steps: Option<usize>,
    /// How fine-tuning draws demo samples, `chains` or `keyframes` (as `train
    /// --keyframe-sampling`; default: the recipe's).
    #[arg(long, value_name = "HOW", value_parser = parse_keyframe_sampling)]
    keyframe_sampling: Option<KeyframeSampling>,
    /// Seed of both stages' random weights and batches; the demos and the evaluation
    /// episodes stay the same, so another seed measures the recipe's spread.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

/// The quickstart recipe with the command line's changes, evaluated on one seed (25
/// episodes per task: within a few points of what more seeds give) and without the
/// curve's evaluations, to keep it short; `recipe quickstart` runs all of it.
fn quickstart_recipe(args: &QuickstartArgs) -> Result<Recipe> {
    let mut r = recipe("quickstart")?;
    r.name = "quickstart (command)".into();
    if let Some(tasks) = &args.tasks {
        r.tasks = parse_tasks(tasks)?
            .iter()
            .map(|t| t.name().to_string())
            .collect();
    }
    r.demos = args.demos.unwrap_or(r.demos);
    r.finetune.steps = args.steps.unwrap_or(r.finetune.steps);
    if let Some(sampling) = args.keyframe_sampling {
        r.finetune.keyframe_sampling = sampling;
    }
    r.finetune.eval_every = None;
    r.eval.seeds = 1;
    let recipe_stage1 = r.stage1.take();
    let steps = args
        .pretrain_steps
        .or(recipe_stage1.as_ref().map(|s| s.steps));
    if let Some(steps) = steps.filter(|&s| s > 0) {
        // The recipe's rate and objects, or stage 1's defaults where it has no stage 1.
        let defaults = TrainConfig::grounding("small");
        let (lr, objects) = recipe_stage1.map_or((defaults.lr, defaults.grounding_objects), |s| {
            (s.lr, s.objects)
        });
        let lr = args.pretrain_lr.unwrap_or(lr);
        r.stage1 = Some(Stage1 { steps, lr, objects });
    }
    if r.stage1.is_none() {
        r.finetune.grounding_every = None;
    }
    Ok(r)
}

pub fn run_quickstart(args: &QuickstartArgs) -> Result<()> {
    let recipe = quickstart_recipe(args)?;
    let device = args.device.open()?;
    run_steps(&recipe, &args.out, args.seed, &device, &args.precision)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use bridgevla_train::variations::{Tally, VariationSplit};
    use clap::Parser;
    use std::collections::BTreeMap;

    #[derive(Parser)]
    struct Quickstart {
        #[command(flatten)]
        args: QuickstartArgs,
    }

    fn recipe_of(flags: &[&str]) -> Recipe {
        let flags = std::iter::once("quickstart").chain(flags.iter().copied());
        quickstart_recipe(&Quickstart::try_parse_from(flags).expect("flags parse").args)
            .expect("a recipe")
    }

    /// A folder is the same recipe's when only the description changed, not otherwise.
    #[test]
    fn a_folder_is_claimed_by_recipe_version_and_seed_not_by_its_description() {
        let dir = tempfile::tempdir().unwrap();
        let made = |about: &str, version: u32| Made {
            recipe: Recipe {
                about: about.into(),
                version,
                ..recipe("twelve-task").unwrap()
            },
            seed: 0,
        };
        claim(dir.path(), &made("first words", 2)).unwrap();
        claim(dir.path(), &made("other words", 2)).unwrap();
        let err = claim(dir.path(), &made("first words", 3)).unwrap_err();
        assert!(err.to_string().contains("not twelve-task v3"), "{err}");
    }

    /// The last step on the expert: it succeeds in its demos' scenes, which
    /// `eval_demo_scenes.json` says they were, and the summary puts both results side by
    /// side.
    #[test]
    fn the_summary_puts_the_demo_scenes_beside_the_held_out_ones() {
        let dir = tempfile::tempdir().unwrap();
        let layout = Layout::new(dir.path());
        let tasks = [task_by_name("push_buttons").unwrap()];
        let fit = evaluate_in_demo_scenes(&Agent::Expert, &tasks, 2, &layout).unwrap();
        assert_eq!(
            (fit.demo_scenes, fit.mean),
            (Some(demo_settings().seed), 1.0)
        );
        let text = std::fs::read_to_string(&layout.eval_demo_scenes).unwrap();
        assert!(text.contains("\"demo_scenes\": 0"), "{text}");
        let tally = |episodes, successes| Tally {
            episodes,
            successes,
        };
        let split = VariationSplit {
            seen: tally(3, 3),
            unseen: tally(4, 1),
        };
        let held_out = EvalReport {
            mean: 0.25,
            variations: Some(BTreeMap::from([("push_buttons".to_string(), split)])),
            ..fit.clone()
        };
        let quickstart = recipe("quickstart").unwrap();
        write_summary(&quickstart, 0, dir.path(), &held_out, &fit).unwrap();
        let summary = std::fs::read_to_string(dir.path().join("summary.md")).unwrap();
        assert!(
            summary.contains("| **mean** | **25.0 %** | | 100.0 % |"),
            "{summary}"
        );
        assert!(
            summary.contains("show: 100.0 % of 3 episodes; in the others: 25.0 % of 4"),
            "{summary}"
        );
        assert!(
            summary.contains("each of its 10 demos per task"),
            "{summary}"
        );
    }

    /// The flags reach the stage they name, and only that one; the rest is the recipe's.
    #[test]
    fn quickstart_flags_reach_their_stage() {
        let plain = recipe_of(&[]);
        let file = recipe("quickstart").unwrap();
        assert_eq!(
            (plain.stage1.as_ref(), plain.demos),
            (file.stage1.as_ref(), 10)
        );
        assert_eq!((plain.eval.seeds, plain.finetune.eval_every), (1, None));
        let flags = [
            "--pretrain-lr",
            "2e-4",
            "--pretrain-steps",
            "30",
            "--steps",
            "7",
            "--keyframe-sampling",
            "keyframes",
        ];
        let changed = recipe_of(&[&flags[..], &["--demos", "2", "--tasks", "turn_tap"]].concat());
        let stage1 = changed.stage1.clone().unwrap();
        assert_eq!((stage1.steps, stage1.lr), (30, 2e-4));
        assert_eq!((changed.finetune.steps, changed.demos), (7, 2));
        assert_eq!(
            changed.finetune.keyframe_sampling,
            KeyframeSampling::Keyframes
        );
        assert_eq!(
            plain.finetune.keyframe_sampling,
            file.finetune.keyframe_sampling
        );
        assert_eq!(changed.tasks, ["turn_tap"]);
        let (grounding, ft) = changed.configs(Path::new("/q"), 3, Default::default());
        assert_eq!((grounding.unwrap().lr, ft.seed), (2e-4, 3));
        assert_ne!(ft.lr, 2e-4);
        let scratch = recipe_of(&["--pretrain-steps", "0"]);
        let (none, ft) = scratch.configs(Path::new("/q"), 0, Default::default());
        assert!(none.is_none());
        assert_eq!((ft.init, ft.grounding_every), (None, None));
    }
}
