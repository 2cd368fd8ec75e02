//! `check`: a dataset read through before anything is trained on it.

use anyhow::{Result, bail};
use bridgevla_train::samples::Dataset;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Debug, clap::Args)]
pub struct CheckArgs {
    /// Episode root (`<data>/<task>/all_variations/episodes/episode<N>/`), as `gen` writes.
    #[arg(long)]
    data: PathBuf,
    /// Tasks to check: comma-separated names or `all` (default: every task folder found).
    #[arg(long)]
    tasks: Option<String>,
}

/// Reads every episode file and every image header under `--data`, in parallel, as
/// `train` does before its first step; exits 1 naming the first bad file.
pub fn run_check(args: &CheckArgs) -> Result<()> {
    let tasks: Vec<String> = match &args.tasks {
        Some(spec) => crate::sim_cmds::parse_tasks(spec)?
            .iter()
            .map(|t| t.name().to_string())
            .collect(),
        None => bridgevla_sim::all_tasks()
            .iter()
            .map(|t| t.name().to_string())
            .filter(|t| args.data.join(t).is_dir())
            .collect(),
    };
    if tasks.is_empty() {
        bail!(
            "no task folders under {} (expected <task>/all_variations/episodes/episode<N>; \
             `bridgevla tasks` lists the names)",
            args.data.display()
        );
    }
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
