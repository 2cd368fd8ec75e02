//! The benchmark's commands: `tasks` (list), `gen` (expert demos to disk), `show`
//! (a contact sheet of an episode's cameras at its keyframes, or of a task's reset
//! under perturbations).

use anyhow::{Context, Result, bail};
use bridgevla_sim::demos::{self, EpisodeOutcome};
use bridgevla_sim::{Task, all_tasks, task_by_name};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Debug, clap::Args)]
pub struct TasksArgs {
    /// Print JSON (`[{"name", "variations": [[instructions...], ...]}]`) instead of a table.
    #[arg(long)]
    json: bool,
    /// List the perturbation factors (`eval --suite colosseum`, `gen --factors`,
    /// `show --factors`) and what each changes, instead of the tasks.
    #[arg(long, conflicts_with = "json")]
    factors: bool,
    /// List a suite's tasks instead: `gembench`, its four levels for a policy trained on
    /// `--tasks` (what `eval --suite gembench --tasks` runs).
    #[arg(long, value_parser = ["gembench"], conflicts_with_all = ["json", "factors"])]
    suite: Option<String>,
    /// With --suite: the trained tasks, comma-separated, or `all`.
    #[arg(long, default_value = "all", requires = "suite")]
    tasks: String,
}

pub fn run_tasks(args: &TasksArgs) -> Result<()> {
    if args.factors {
        for f in bridgevla_sim::perturb::Factor::ALL {
            println!("{:<20} {}", f.name(), f.describe());
        }
        println!("all                  every factor that applies to the task, at once");
        return Ok(());
    }
    if args.suite.is_some() {
        return list_gembench(&parse_tasks(&args.tasks)?);
    }
    let tasks = all_tasks();
    if args.json {
        let list: Vec<_> = tasks
            .iter()
            .map(|t| {
                let variations: Vec<_> = (0..t.variations()).map(|v| t.instructions(v)).collect();
                serde_json::json!({"name": t.name(), "variations": variations})
            })
            .collect();
        println!("{}", serde_json::to_string_pretty(&list)?);
        return Ok(());
    }
    println!("{:<30} {:>10}  example instruction", "task", "variations");
    for t in &tasks {
        let example = t.instructions(0).into_iter().next().unwrap_or_default();
        println!("{:<30} {:>10}  {example}", t.name(), t.variations());
    }
    println!(
        "{} tasks; `bridgevla tasks --json` lists every phrasing",
        tasks.len()
    );
    Ok(())
}

/// GemBench's levels for a policy trained on `trained`: each task with its base task,
/// variations and first instruction.
fn list_gembench(trained: &[&'static Task]) -> Result<()> {
    const LEVELS: [&str; 4] = [
        "new placements of the trained tasks",
        "new rigid objects: held-out colours and colour-object pairs",
        "new articulated objects and motions",
        "long-horizon chains of trained skills",
    ];
    let levels = bridgevla_sim::gembench_levels(trained);
    for (k, (level, what)) in levels.iter().zip(LEVELS).enumerate() {
        println!("L{}: {what}", k + 1);
        for t in level {
            let base = t.info().base.as_deref().unwrap_or("-");
            let example = t.instructions(0).into_iter().next().unwrap_or_default();
            let v = t.variations();
            println!("  {:<34} {base:<24} {v:>3}  {example}", t.name());
        }
        if level.is_empty() {
            println!("  (none for these trained tasks)");
        }
    }
    Ok(())
}

/// Task names from `--tasks`: a comma-separated list, or `all`.
pub fn parse_tasks(spec: &str) -> Result<Vec<&'static Task>> {
    if spec.trim() == "all" {
        return Ok(all_tasks());
    }
    let tasks: Vec<_> = spec
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(task_by_name)
        .collect::<Result<_, _>>()?;
    if tasks.is_empty() {
        bail!("--tasks is empty: name tasks (comma-separated) or `all`");
    }
    Ok(tasks)
}

#[derive(Debug, clap::Args)]
pub struct GenArgs {
    /// Tasks to record: comma-separated names or `all` (see `bridgevla tasks`).
    #[arg(long, default_value = "all")]
    tasks: String,
    /// Episodes per task (episode i uses variation i mod the task's variations).
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// Seed of the run; each episode's seed is derived from it, the task and the index.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Camera image size in pixels (RLBench: 128).
    #[arg(long, default_value_t = 128)]
    image_size: usize,
    /// Record every demo under these perturbation factors (`light_color,camera_pose`,
    /// or `all`: each that applies to the task; `bridgevla tasks --factors` lists them).
    #[arg(long, default_value = "none", value_name = "F,F,...|all")]
    factors: bridgevla_sim::perturb::Perturbation,
    /// Output root (`<out>/<task>/all_variations/episodes/episode<N>/`). Episodes already there are kept.
    #[arg(long)]
    out: PathBuf,
    /// Also write the report as JSON: `{"tasks": {"<task>": {"episodes": N, "expert_success": K}}}`.
    #[arg(long, value_name = "FILE.json")]
    report: Option<PathBuf>,
}

pub fn run_gen(args: &GenArgs) -> Result<()> {
    let tasks = parse_tasks(&args.tasks)?;
    let total = (tasks.len() * args.episodes) as u64;
    let bar = ProgressBar::new(total).with_style(
        ProgressStyle::with_template(
            "{spinner} recording demos [{bar:30}] {pos}/{len} episodes, {per_sec}, ETA {eta} {msg}",
        )?
        .progress_chars("=> "),
    );
    let start = Instant::now();
    let report = demos::generate(
        &tasks,
        args.episodes,
        &demos::GenSettings {
            seed: args.seed,
            image_size: args.image_size,
            perturbation: args.factors.clone(),
        },
        &args.out,
        &|task, outcome| {
            if let EpisodeOutcome::Failed(reason) = outcome {
                let line = format!("expert failed on {task}: {reason}");
                if bar.is_hidden() {
                    eprintln!("{line}");
                } else {
                    bar.println(line);
                }
            }
            bar.inc(1);
        },
    )?;
    bar.finish_and_clear();
    let minutes = start.elapsed().as_secs_f64() / 60.0;
    println!(
        "{:<30} {:>8} {:>15} {:>18}",
        "task", "episodes", "expert success", "episodes/min/core"
    );
    for (name, t) in &report.tasks {
        let rate = if t.record_seconds > 0.0 {
            format!("{:.1}", 60.0 * t.episodes as f64 / t.record_seconds)
        } else {
            "(kept)".into()
        };
        println!(
            "{name:<30} {:>8} {:>10} ({:>3.0}%) {rate:>18}",
            t.episodes,
            t.expert_success,
            100.0 * t.expert_success as f64 / t.episodes.max(1) as f64
        );
    }
    println!(
        "{total} episodes in {:.1} min ({:.1} episodes/min) -> {}",
        minutes,
        total as f64 / minutes.max(1e-9),
        args.out.display()
    );
    if let Some(path) = &args.report {
        crate::write_json(path, &report)?;
        println!("report -> {}", path.display());
    }
    Ok(())
}

#[derive(Debug, clap::Args)]
#[group(id = "source", required = true, args = ["episode", "task", "grounding"])]
pub struct ShowArgs {
    /// An episode folder (`.../episodes/episode<N>`): one row per keyframe (the first
    /// frame on top), one column per camera.
    #[arg(long, conflicts_with = "task")]
    episode: Option<PathBuf>,
    /// A benchmark task instead: the cameras at reset, unperturbed and under each of
    /// `--factors`, a row each.
    #[arg(long)]
    task: Option<String>,
    #[command(flatten)]
    reset: crate::show_cmd::ResetArgs,
    /// Stage 1's generated grounding scenes instead: the first N, a row each, labelled
    /// with the phrases that name their objects.
    #[arg(long, value_name = "N", conflicts_with_all = ["episode", "task"])]
    grounding: Option<usize>,
    /// With --grounding: the scenes' objects (as `pretrain --grounding-objects`).
    #[arg(long, value_name = "OBJECTS", requires = "grounding",
          default_value = crate::train_cmds::default_grounding_objects(),
          value_parser = crate::train_cmds::parse_grounding_objects)]
    grounding_objects: bridgevla_sim::grounding::GroundingObjects,
    /// Output PNG.
    #[arg(long)]
    out: PathBuf,
}

pub fn run_show(args: &ShowArgs) -> Result<()> {
    match (&args.episode, &args.task, args.grounding) {
        (Some(episode), _, _) => show_episode(episode, &args.out),
        (None, Some(task), _) => crate::show_cmd::show_reset(task, &args.reset, &args.out),
        (None, None, Some(scenes)) => {
            crate::show_cmd::show_grounding(scenes, args.grounding_objects, &args.out)
        }
        (None, None, None) => bail!("pass --episode DIR, --task NAME or --grounding N"),
    }
}

fn show_episode(episode_dir: &Path, out: &Path) -> Result<()> {
    bridgevla_data::picture::format_of(out)
        .with_context(|| format!("cannot write a picture to {}", out.display()))?;
    let episode = bridgevla_data::read_episode(episode_dir)?;
    let keys = bridgevla_data::keyframes(&episode.motion());
    let rows: Vec<usize> = std::iter::once(0).chain(keys.iter().copied()).collect();
    let first = &episode.frames[0];
    let (w, h) = first
        .cameras
        .first()
        .map(|c| (c.rgb.width as u32, c.rgb.height as u32))
        .context("the episode has no cameras")?;
    let gap = 3;
    let cols = episode.camera_names.len() as u32;
    let mut sheet = image::RgbImage::from_pixel(
        cols * (w + gap) - gap,
        rows.len() as u32 * (h + gap) - gap,
        image::Rgb([40, 40, 40]),
    );
    for (r, &frame) in rows.iter().enumerate() {
        for (c, cam) in episode.frames[frame].cameras.iter().enumerate() {
            let tile = crate::show_cmd::picture(&cam.rgb)?;
            let (x, y) = (c as u32 * (w + gap), r as u32 * (h + gap));
            image::imageops::replace(&mut sheet, &tile, x.into(), y.into());
        }
    }
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("cannot create {}", parent.display()))?;
    }
    bridgevla_data::picture::save_rgb(out, &sheet)
        .with_context(|| format!("cannot write {}", out.display()))?;
    println!(
        "{} ({}, variation {}: {:?}): {} frames, keyframes {keys:?}",
        episode_dir.display(),
        episode.task,
        episode.variation,
        episode.instructions.first().map_or("", String::as_str),
        episode.frames.len()
    );
    println!(
        "rows: frame 0 and each keyframe; columns: {} -> {}",
        episode.camera_names.join(", "),
        out.display()
    );
    Ok(())
}
