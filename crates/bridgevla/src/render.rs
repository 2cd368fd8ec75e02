//! `bridgevla render`: a point cloud (PLY or the built-in example) to the three
//! orthographic views the model sees, written as PNG files.

use anyhow::{Context, Result, bail};
use bridgevla_geom::{Bounds, PointCloud, Renderer, Vec3, ViewImage, World, example, ply};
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
    /// Output folder (created if missing).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Workspace box `x0,y0,z0,x1,y1,z1` in metres; points outside are dropped. Default: RLBench's.
    #[arg(long, value_name = "X0,Y0,Z0,X1,Y1,Z1", value_parser = parse_bounds)]
    bounds: Option<Bounds>,
    /// View size in pixels.
    #[arg(long, default_value_t = 224, value_parser = clap::value_parser!(u32).range(8..=4096))]
    size: u32,
    /// Splat radius in cube units (0 draws bare points).
    #[arg(long, default_value_t = Renderer::SPLAT_RADIUS)]
    splat_radius: f32,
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
    let bounds = args.bounds.unwrap_or(Bounds::RLBENCH);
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
    let renderer = Renderer::new(args.size as usize).with_splat_radius(args.splat_radius);
    let views = renderer.render(&cloud.to_cube(&bounds));
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create output folder {}", args.out.display()))?;
    for view in &views {
        let name = view.view.name();
        let rgb = args.out.join(format!("{name}.png"));
        let depth = args.out.join(format!("{name}_depth.png"));
        save_rgb(&rgb, view)?;
        save_depth(&depth, view)?;
        println!(
            "  {name:>5}: {:5.1}% of pixels covered -> {}, {}",
            100.0 * view.coverage() as f64 / (view.size * view.size) as f64,
            rgb.display(),
            depth.display()
        );
    }
    let sheet = args.out.join("views.png");
    save_sheet(&sheet, &views)?;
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

fn save(path: &Path, size: usize, bytes: Vec<u8>) -> Result<()> {
    let img = image::RgbImage::from_raw(size as u32, size as u32, bytes)
        .context("internal error: image buffer size mismatch")?;
    img.save(path)
        .with_context(|| format!("cannot write {}", path.display()))
}

fn save_rgb(path: &Path, view: &ViewImage) -> Result<()> {
    save(path, view.size, rgb_bytes(view))
}

fn save_depth(path: &Path, view: &ViewImage) -> Result<()> {
    save(path, view.size, depth_bytes(view))
}

/// A 3 x 2 contact sheet: colour on top, depth below, views left to right.
fn save_sheet(path: &Path, views: &[ViewImage; 3]) -> Result<()> {
    let s = views[0].size as u32;
    let gap = 4;
    let mut sheet =
        image::RgbImage::from_pixel(3 * s + 2 * gap, 2 * s + gap, image::Rgb([40, 40, 40]));
    for (i, view) in views.iter().enumerate() {
        let x0 = i as u32 * (s + gap);
        for (row, bytes) in [rgb_bytes(view), depth_bytes(view)].into_iter().enumerate() {
            let y0 = row as u32 * (s + gap);
            for (p, px) in bytes.chunks_exact(3).enumerate() {
                let (x, y) = (p as u32 % s, p as u32 / s);
                sheet.put_pixel(x0 + x, y0 + y, image::Rgb([px[0], px[1], px[2]]));
            }
        }
    }
    sheet
        .save(path)
        .with_context(|| format!("cannot write {}", path.display()))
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
