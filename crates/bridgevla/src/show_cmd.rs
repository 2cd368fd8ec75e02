//! `bridgevla show --task T [--factors F,...]`: a task's cameras at reset, unperturbed
//! and under each perturbation factor, so that a person sees what each one does; and
//! `show --grounding N`: stage 1's generated scenes with the phrases that name their
//! objects.

use anyhow::{Context, Result};
use bridgevla_sim::Env;
use bridgevla_sim::grounding::{GroundingObjects, grounding_scene};
use bridgevla_sim::perturb::Perturbation;
use bridgevla_train::train::GROUNDING_CAMERA_SIZE;
use std::path::Path;

#[derive(Debug, clap::Args)]
pub struct ResetArgs {
    /// With --task: perturbation factors, comma-separated, or `all` (each factor a row,
    /// and a last row with every factor at once).
    #[arg(long, requires = "task", value_name = "F,F,...|all")]
    factors: Option<String>,
    /// With --task: the episode's seed (placement and perturbations).
    #[arg(long, default_value_t = 0, requires = "task")]
    seed: u64,
    #[arg(long, default_value_t = 0, requires = "task")]
    variation: usize,
    /// With --task: camera size in pixels.
    #[arg(long, default_value_t = 128, requires = "task")]
    image_size: usize,
}

/// A camera's colour image as a picture.
pub fn picture(rgb: &bridgevla_geom::RgbImage) -> Result<image::RgbImage> {
    let bytes: Vec<u8> = rgb.data.iter().flatten().copied().collect();
    image::RgbImage::from_raw(rgb.width as u32, rgb.height as u32, bytes)
        .context("internal error: image buffer size mismatch")
}

/// The four cameras of `env` at reset, as pictures.
fn cameras(env: &Env) -> Result<Vec<image::RgbImage>> {
    env.observe()
        .cameras
        .iter()
        .map(|c| picture(&c.rgb))
        .collect()
}

pub fn show_reset(task: &str, args: &ResetArgs, out: &Path) -> Result<()> {
    bridgevla_data::picture::format_of(out)
        .with_context(|| format!("cannot write a picture to {}", out.display()))?;
    let factors = match &args.factors {
        Some(list) => crate::suite_cmd::parse_factors(Some(list))?,
        None => Vec::new(),
    };
    let mut rows = Vec::new();
    let settings = match factors.is_empty() {
        true => vec![Perturbation::None],
        false => bridgevla_train::suite::colosseum_settings(&factors),
    };
    for setting in &settings {
        let make =
            |p: &Perturbation| Env::perturbed(task, args.variation, args.seed, args.image_size, p);
        let env = match make(setting) {
            Ok(env) => env,
            Err(e) if e.to_string().contains("cannot apply") => {
                println!("  {}: {e}", setting.name());
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        rows.push((setting.name(), cameras(&env)?));
    }
    let instruction = bridgevla_sim::task_by_name(task)?
        .instructions(args.variation)
        .into_iter()
        .next()
        .unwrap_or_default();
    let title = format!(
        "{task} (seed {}): \"{instruction}\"; cameras {}",
        args.seed,
        bridgevla_sim::CAMERA_NAMES.join(", ")
    );
    write_sheet(out, &title, &rows)
}

/// Writes the contact sheet of `rows` under `title` to `out`, its folder made first.
fn write_sheet(out: &Path, title: &str, rows: &[(String, Vec<image::RgbImage>)]) -> Result<()> {
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("cannot create {}", parent.display()))?;
    }
    bridgevla_train::plot::labelled_rows(out, title, rows)?;
    println!("{} rows -> {}", rows.len(), out.display());
    Ok(())
}

/// The first `scenes` grounding scenes of `objects` (seeds 0, 1, ...), a row each at the
/// training's camera size, labelled with their phrases (the gripper's left out).
pub fn show_grounding(scenes: usize, objects: GroundingObjects, out: &Path) -> Result<()> {
    bridgevla_data::picture::format_of(out)
        .with_context(|| format!("cannot write a picture to {}", out.display()))?;
    anyhow::ensure!(scenes > 0, "--grounding needs at least one scene");
    let mut rows = Vec::with_capacity(scenes);
    for seed in 0..scenes as u64 {
        let scene = grounding_scene(seed, GROUNDING_CAMERA_SIZE, objects)?;
        let phrases: Vec<&str> = scene
            .objects
            .iter()
            .filter(|o| o.noun != "gripper")
            .map(|o| o.phrase.as_str())
            .collect();
        let pictures = scene.cameras.iter().map(|c| picture(&c.rgb));
        rows.push((phrases.join("\n"), pictures.collect::<Result<Vec<_>>>()?));
    }
    let title = format!(
        "grounding scenes ({} objects); cameras {}",
        objects.name(),
        bridgevla_sim::CAMERA_NAMES.join(", ")
    );
    write_sheet(out, &title, &rows)
}
