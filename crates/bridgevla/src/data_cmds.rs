//! `check`: a dataset read through before anything is trained on it; `import`: other
//! tools' datasets into it; and which tasks a dataset holds.

use anyhow::{Context, Result, bail};
use bridgevla_rlbench::import::Outcome;
use bridgevla_rlbench::{ImportOptions, import_rlbench};
use bridgevla_train::samples::Dataset;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The tasks `spec` names in the episode root `data`: `all` is every task folder there
/// (generated or imported, in or out of the benchmark); names must each have a folder.
pub fn dataset_tasks(spec: &str, data: &Path) -> Result<Vec<String>> {
    let mut present: Vec<String> = std::fs::read_dir(data)
        .with_context(|| format!("cannot read the episode root {}", data.display()))?
        .filter_map(|e| e.ok())
        .filter(|e| e.path().join("all_variations").is_dir())
        .filter_map(|e| e.file_name().to_str().map(String::from))
        .collect();
    present.sort();
    let tasks: Vec<String> = match spec.trim() {
        "all" => present.clone(),
        names => names
            .split(',')
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(String::from)
            .collect(),
    };
    if let Some(missing) = tasks.iter().find(|t| !present.contains(t)) {
        bail!(
            "no task {missing:?} under {} (it has: {})",
            data.display(),
            if present.is_empty() {
                "no task folders".to_string()
            } else {
                present.join(", ")
            }
        );
    }
    if tasks.is_empty() {
        bail!(
            "no task folders under {} (expected <task>/all_variations/episodes/episode<N>/, \
             as `bridgevla gen` and `bridgevla import` write)",
            data.display()
        );
    }
    Ok(tasks)
}

#[derive(Debug, clap::Args)]
pub struct CheckArgs {
    /// Episode root (`<data>/<task>/all_variations/episodes/episode<N>/`), as `gen` writes.
    #[arg(long)]
    data: PathBuf,
    /// Tasks to check: comma-separated names or `all` (every task folder found).
    #[arg(long, default_value = "all")]
    tasks: String,
}

/// Reads every episode file and every image header under `--data`, in parallel, as
/// `train` does before its first step; exits 1 naming the first bad file.
pub fn run_check(args: &CheckArgs) -> Result<()> {
    let tasks = dataset_tasks(&args.tasks, &args.data)?;
    let started = Instant::now();
    println!(
        "{:<30} {:>8} {:>8} {:>8}",
        "task", "episodes", "frames", "pairs"
    );
    let mut images = 0;
    for task in &tasks {
        let data = Dataset::open(&args.data, std::slice::from_ref(task), None)?;
        images += data.verify()?;
        let frames: usize = data.episodes().iter().map(|e| e.len()).sum();
        println!(
            "{task:<30} {:>8} {frames:>8} {:>8}",
            data.episodes().len(),
            data.pairs()
        );
    }
    println!(
        "ok: {images} images and their episode files checked in {:.1} s",
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

#[derive(Debug, clap::Args)]
pub struct ImportArgs {
    #[command(subcommand)]
    pub source: ImportSource,
}

#[derive(Debug, clap::Subcommand)]
pub enum ImportSource {
    /// RLBench demonstrations (PerAct's `<task>/all_variations/episodes/episode<N>/` or
    /// upstream's `<task>/variation<K>/episodes/episode<N>/`), read without Python.
    Rlbench(RlbenchArgs),
}

#[derive(Debug, clap::Args)]
pub struct RlbenchArgs {
    /// The dataset root: one folder per task.
    #[arg(long)]
    src: PathBuf,
    /// Episode root to write (`<out>/<task>/all_variations/episodes/episode<N>/`); a rerun
    /// into it keeps the episodes already imported.
    #[arg(long)]
    out: PathBuf,
    /// Tasks to import, comma-separated (default: every task folder under --src).
    #[arg(long, value_delimiter = ',')]
    tasks: Option<Vec<String>>,
    /// Cameras to keep, comma-separated; each episode must have them all (default: those
    /// of front, left_shoulder, right_shoulder and wrist each episode has).
    #[arg(long, value_delimiter = ',')]
    cameras: Option<Vec<String>>,
}

/// Imports a dataset; broken episodes are listed with their reasons and skipped.
pub fn run_import(args: &ImportArgs) -> Result<()> {
    let ImportSource::Rlbench(args) = &args.source;
    let options = ImportOptions {
        tasks: args.tasks.clone(),
        cameras: args.cameras.clone(),
    };
    let pb = indicatif::ProgressBar::new(0).with_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} importing [{bar:30}] {pos}/{len} episodes ETA {eta} {msg}",
        )
        .context("progress bar template")?
        .progress_chars("=> "),
    );
    let started = Instant::now();
    let report = import_rlbench(
        &args.src,
        &args.out,
        &options,
        |done, total, source, outcome| {
            pb.set_length(total as u64);
            pb.set_position(done as u64);
            pb.set_message(source.relative(&args.src));
            if let Outcome::Skipped { reason } = outcome {
                pb.suspend(|| eprintln!("skipped {}: {reason}", source.dir.display()));
            }
        },
    )?;
    pb.finish_and_clear();
    println!(
        "imported {} episodes, kept {} already there, skipped {} ({:.1} s) into {}",
        report.imported(),
        report.kept(),
        report.skipped(),
        started.elapsed().as_secs_f64(),
        args.out.display()
    );
    Ok(())
}

#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    #[command(subcommand)]
    pub target: ExportTarget,
}

#[derive(Debug, clap::Subcommand)]
pub enum ExportTarget {
    /// RLBench's pickles (`low_dim_obs.pkl`, `variation_number.pkl`,
    /// `variation_descriptions.pkl`) beside each episode's PNGs: the folders become
    /// PerAct-layout RLBench episodes for the reference's own loaders.
    Rlbench(ExportRlbenchArgs),
}

#[derive(Debug, clap::Args)]
pub struct ExportRlbenchArgs {
    /// Episode root (`<data>/<task>/all_variations/episodes/episode<N>/`); written in place.
    #[arg(long)]
    data: PathBuf,
    /// Tasks to export: comma-separated names or `all` (every task folder found).
    #[arg(long, default_value = "all")]
    tasks: String,
}

/// Writes RLBench's pickles into every episode of the named tasks.
pub fn run_export(args: &ExportArgs) -> Result<()> {
    let ExportTarget::Rlbench(args) = &args.target;
    let tasks = dataset_tasks(&args.tasks, &args.data)?;
    let data = Dataset::open(&args.data, &tasks, None)?;
    let pb = indicatif::ProgressBar::new(data.episodes().len() as u64).with_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} exporting [{bar:30}] {pos}/{len} episodes ETA {eta}",
        )
        .context("progress bar template")?
        .progress_chars("=> "),
    );
    for episode in data.episodes() {
        bridgevla_rlbench::export_episode(&episode.dir)?;
        pb.inc(1);
    }
    pb.finish_and_clear();
    println!(
        "wrote RLBench's pickles into {} episodes of {} under {}",
        data.episodes().len(),
        tasks.join(", "),
        args.data.display()
    );
    Ok(())
}
