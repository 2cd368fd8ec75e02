//! `bridgevla render`: a point cloud (PLY or the built-in example) to the three
//! orthographic views the model sees, written as PNG files.

use anyhow::{Context, Result, bail};
use bridgevla_geom::{Bounds, PointCloud, Renderer, Vec3, ViewImage, World, example, limits, ply};
use bridgevla_train::colour_swap::ColourSwap;
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;
use std::path::{Path, PathBuf};

#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("input").required(true).args(["ply", "example", "episode"])))]
pub struct RenderArgs {
    /// Point cloud to render (PLY, ASCII or binary little-endian, with or without colours), world coordinates in metres.
    #[arg(long, value_name = "FILE")]
    ply: Option<PathBuf>,
    /// Render the built-in tabletop example scene instead of a file.
    #[arg(long)]
    example: bool,
    /// Render the fused cameras of a recorded episode folder (`.../episodes/episode<N>`).
    #[arg(long, value_name = "DIR")]
    episode: Option<PathBuf>,
    /// Frame of the episode to render.
    #[arg(long, default_value_t = 0, requires = "episode")]
    frame: usize,
    /// Repaint the episode's frame as `train --colour-swap` repaints a sample, under the
    /// colour permutation drawn from this seed (its instruction, renamed, is printed).
    #[arg(long, value_name = "SEED", requires = "episode")]
    colour_swap: Option<u64>,
    /// Output folder (created if missing).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Workspace box `x0,y0,z0,x1,y1,z1` in metres; points outside are dropped. Default: RLBench's.
    #[arg(long, value_name = "X0,Y0,Z0,X1,Y1,Z1", value_parser = parse_bounds, allow_hyphen_values = true)]
    bounds: Option<Bounds>,
    /// View size in pixels (8 to 1024).
    #[arg(long, default_value_t = 224, value_parser = clap::value_parser!(u32).range(8..=limits::MAX_VIEW_SIZE as i64))]
    size: u32,
    /// Splat radius in cube units (0 draws bare points; at most 12 pixels of the view).
    #[arg(long, default_value_t = Renderer::SPLAT_RADIUS)]
    splat_radius: f32,
}

/// Repaints `cloud` as training's colour swap of `seed` would, and says what became of
/// `instruction`.
fn colour_swap(cloud: &mut PointCloud<World>, instruction: String, seed: u64) {
    let mut renamed = instruction.clone();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    if ColourSwap::benchmark().repaint(cloud, &mut renamed, &mut rng) {
        println!("colour swap {seed}: {instruction:?} -> {renamed:?}");
    } else {
        println!(
            "colour swap {seed}: nothing repainted ({instruction:?} names no colour the cloud shows as the benchmark renders it)"
        );
    }
}

fn parse_bounds(text: &str) -> Result<Bounds, String> {
    let values: Vec<f32> = text
        .split(',')
        .map(|s| {
            s.trim()
                .parse::<f32>()
                .map_err(|_| format!("'{}' is not a number", s.trim()))
        })
        .collect::<Result<_, _>>()?;
    if values.len() != 6 {
        return Err(format!(
            "expected six numbers x0,y0,z0,x1,y1,z1, got {}",
            values.len()
        ));
    }
    Bounds::new(
        Vec3::new(values[0], values[1], values[2]),
        Vec3::new(values[3], values[4], values[5]),
    )
    .map_err(|e| e.to_string())
}

pub fn run(args: &RenderArgs) -> Result<()> {
    if !(args.splat_radius.is_finite() && args.splat_radius >= 0.0) {
        bail!(
            "--splat-radius must be a non-negative number, got {}",
            args.splat_radius
        );
    }
    let pixels = args.splat_radius * args.size as f32 / 2.0;
    if pixels > limits::MAX_SPLAT_PIXELS {
        bail!(
            "--splat-radius {} is {pixels:.1} pixels at --size {}, more than the limit of {} \
             (a render would take seconds to minutes)",
            args.splat_radius,
            args.size,
            limits::MAX_SPLAT_PIXELS
        );
    }
    let bounds = args.bounds.unwrap_or(Bounds::RLBENCH);
    let mut instruction = None;
    let (mut cloud, source): (PointCloud<World>, String) = match &args.ply {
        Some(path) => {
            let cloud = ply::read_ply(path)?;
            cloud
                .check_finite()
                .with_context(|| format!("{} is not a valid point cloud", path.display()))?;
            (cloud, path.display().to_string())
        }
        None => match &args.episode {
            Some(dir) => {
                let episode = bridgevla_data::read_episode(dir)?;
                // Uncropped: the crop below reports what the workspace drops.
                let cloud = episode.fused_cloud(args.frame)?;
                let name = format!("{} frame {} ({})", dir.display(), args.frame, episode.task);
                instruction = episode.instructions.first().cloned();
                (cloud, name)
            }
            None => (
                example::tabletop(0.004),
                "the built-in tabletop example".into(),
            ),
        },
    };
    let total = cloud.len();
    cloud.crop(&bounds);
    println!(
        "{source}: {total} points, {} inside the workspace [{:?} .. {:?}]",
        cloud.len(),
        bounds.min().to_array(),
        bounds.max().to_array()
    );
    if cloud.is_empty() {
        eprintln!("warning: no point lies inside the workspace; the views will be empty");
    }
    if let Some(seed) = args.colour_swap {
        colour_swap(&mut cloud, instruction.unwrap_or_default(), seed);
    }
    let renderer = Renderer::new(args.size as usize).with_splat_radius(args.splat_radius);
    let views = renderer.render(&cloud.to_cube(&bounds));
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create output folder {}", args.out.display()))?;
    // Each view's colour and depth pictures, made once for their own files and the sheet.
    let mut pictures = Vec::with_capacity(views.len());
    for view in &views {
        let name = view.view.name();
        let (rgb, depth) = (
            to_image(view, rgb_bytes(view))?,
            to_image(view, depth_bytes(view))?,
        );
        let (rgb_path, depth_path) = (
            args.out.join(format!("{name}.png")),
            args.out.join(format!("{name}_depth.png")),
        );
        save(&rgb_path, &rgb)?;
        save(&depth_path, &depth)?;
        println!(
            "  {name:>5}: {:5.1}% of pixels covered -> {}, {}",
            100.0 * view.coverage() as f64 / (view.size * view.size) as f64,
            rgb_path.display(),
            depth_path.display()
        );
        pictures.push((rgb, depth));
    }
    let sheet = args.out.join("views.png");
    save(&sheet, &contact_sheet(&pictures))?;
    println!("  all views and depths side by side -> {}", sheet.display());
    Ok(())
}

fn rgb_bytes(view: &ViewImage) -> Vec<u8> {
    view.rgb.iter().flatten().copied().collect()
}

/// Depth as grey levels stretched over the view's own depth range: nearest to the
/// view's face is white, farthest is dark grey, empty is black.
fn depth_bytes(view: &ViewImage) -> Vec<u8> {
    let valid = view.depth.iter().copied().filter(|&d| d >= 0.0);
    let (lo, hi) = valid.fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), d| {
        (lo.min(d), hi.max(d))
    });
    let span = (hi - lo).max(1e-6);
    view.depth
        .iter()
        .flat_map(|&d| {
            let g = if d < 0.0 {
                0
            } else {
                (255.0 - (d - lo) / span * 195.0) as u8
            };
            [g, g, g]
        })
        .collect()
}

fn to_image(view: &ViewImage, bytes: Vec<u8>) -> Result<image::RgbImage> {
    image::RgbImage::from_raw(view.size as u32, view.size as u32, bytes)
        .context("internal error: image buffer size mismatch")
}

fn save(path: &Path, img: &image::RgbImage) -> Result<()> {
    bridgevla_data::picture::save_rgb(path, img)
        .with_context(|| format!("cannot write {}", path.display()))
}

/// Views left to right, colour on top, depth below, on a dark grey background.
fn contact_sheet(pictures: &[(image::RgbImage, image::RgbImage)]) -> image::RgbImage {
    let s = pictures.first().map_or(0, |(rgb, _)| rgb.width());
    let gap = 4;
    let n = pictures.len() as u32;
    let mut sheet = image::RgbImage::from_pixel(
        n * s + n.saturating_sub(1) * gap,
        2 * s + gap,
        image::Rgb([40, 40, 40]),
    );
    for (i, (rgb, depth)) in pictures.iter().enumerate() {
        let x = (i as u32 * (s + gap)) as i64;
        image::imageops::replace(&mut sheet, rgb, x, 0);
        image::imageops::replace(&mut sheet, depth, x, (s + gap) as i64);
    }
    sheet
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_parser_reports_bad_values() {
        assert!(parse_bounds("0,0,0,1,1,1").is_ok());
        assert!(parse_bounds("0,0,0,1,1").unwrap_err().contains("got 5"));
        assert!(parse_bounds("0,0,x,1,1,1").unwrap_err().contains("'x'"));
        assert!(
            parse_bounds("1,0,0,0,1,1")
                .unwrap_err()
                .contains("strictly below")
        );
    }
}
