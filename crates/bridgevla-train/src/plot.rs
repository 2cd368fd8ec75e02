//! Small PNG pictures without a plotting dependency: loss curves, views with heatmaps.

use crate::{Result, TrainError};
use bridgevla_geom::{Heatmap, ViewImage};
use image::{Rgb, RgbImage};
use std::path::Path;

/// Curves of `series` (name, colour, values per step) on a log scale, 640x360.
pub fn loss_curves(path: &Path, series: &[(&str, [u8; 3], Vec<f32>)]) -> Result<()> {
    let (w, h, pad) = (640u32, 360u32, 24u32);
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let values = series
        .iter()
        .flat_map(|s| s.2.iter().copied())
        .filter(|v| v.is_finite() && *v > 0.0);
    let (lo, hi) = values.fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), v| {
        (a.min(v), b.max(v))
    });
    let n = series.iter().map(|s| s.2.len()).max().unwrap_or(0);
    if n >= 2 && lo < hi {
        let (llo, lhi) = (lo.ln(), hi.ln());
        for x in pad..w - pad {
            img.put_pixel(x, h - pad, Rgb([0, 0, 0]));
        }
        for y in pad..h - pad {
            img.put_pixel(pad, y, Rgb([0, 0, 0]));
        }
        for (_, colour, values) in series {
            let mut last: Option<(f32, f32)> = None;
            for (i, &v) in values.iter().enumerate() {
                if !(v.is_finite() && v > 0.0) {
                    continue;
                }
                let x = pad as f32 + (w - 2 * pad) as f32 * i as f32 / (n - 1) as f32;
                let y = (h - pad) as f32 - (h - 2 * pad) as f32 * (v.ln() - llo) / (lhi - llo);
                if let Some((x0, y0)) = last {
                    let steps = ((x - x0).abs().max((y - y0).abs()).ceil() as usize).max(1);
                    for k in 0..=steps {
                        let t = k as f32 / steps as f32;
                        let (px, py) = (x0 + (x - x0) * t, y0 + (y - y0) * t);
                        if px >= 0.0 && py >= 0.0 && (px as u32) < w && (py as u32) < h {
                            img.put_pixel(px as u32, py as u32, Rgb(*colour));
                        }
                    }
                }
                last = Some((x, y));
            }
        }
    }
    img.save(path).map_err(|e| TrainError::io(path, e))
}

/// Success rates (0..1, linear axis) against training steps, one line per series, 640x360.
pub fn success_curve(
    path: &Path,
    steps: &[f32],
    series: &[(String, [u8; 3], Vec<f32>)],
) -> Result<()> {
    let (w, h, pad) = (640u32, 360u32, 24u32);
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    for x in pad..w - pad {
        img.put_pixel(x, h - pad, Rgb([0, 0, 0]));
        // Grid lines at 20 % steps.
        for k in 1..=5u32 {
            if x % 4 == 0 {
                img.put_pixel(x, h - pad - (h - 2 * pad) * k / 5, Rgb([200, 200, 200]));
            }
        }
    }
    for y in pad..h - pad {
        img.put_pixel(pad, y, Rgb([0, 0, 0]));
    }
    let last = steps.iter().copied().fold(0f32, f32::max).max(1.0);
    let at = |step: f32, v: f32| {
        (
            pad as f32 + (w - 2 * pad) as f32 * step / last,
            (h - pad) as f32 - (h - 2 * pad) as f32 * v.clamp(0.0, 1.0),
        )
    };
    for (_, colour, values) in series {
        let points: Vec<(f32, f32)> = steps.iter().zip(values).map(|(&s, &v)| at(s, v)).collect();
        for (x, y) in &points {
            for dx in -2i32..=2 {
                for dy in -2i32..=2 {
                    let (px, py) = (*x as i32 + dx, *y as i32 + dy);
                    if px >= 0 && py >= 0 && (px as u32) < w && (py as u32) < h {
                        img.put_pixel(px as u32, py as u32, Rgb(*colour));
                    }
                }
            }
        }
        for pair in points.windows(2) {
            let ((x0, y0), (x1, y1)) = (pair[0], pair[1]);
            let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
            for k in 0..=n {
                let t = k as f32 / n as f32;
                let (px, py) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
                if px >= 0.0 && py >= 0.0 && (px as u32) < w && (py as u32) < h {
                    img.put_pixel(px as u32, py as u32, Rgb(*colour));
                }
            }
        }
    }
    img.save(path).map_err(|e| TrainError::io(path, e))
}

/// One row per pass: each view with its predicted heatmap blended in red.
pub fn views_with_heatmaps(path: &Path, rows: &[(&[ViewImage; 3], &[Heatmap; 3])]) -> Result<()> {
    let s = rows.first().map_or(1, |r| r.0[0].size) as u32;
    let gap = 3;
    let mut img = RgbImage::from_pixel(
        3 * s + 2 * gap,
        rows.len() as u32 * (s + gap),
        Rgb([40, 40, 40]),
    );
    for (r, (views, maps)) in rows.iter().enumerate() {
        for (c, (view, map)) in views.iter().zip(maps.iter()).enumerate() {
            let peak = map.values().iter().copied().fold(0f32, f32::max).max(1e-12);
            for (i, (rgb, p)) in view.rgb.iter().zip(map.values()).enumerate() {
                let a = (p / peak).clamp(0.0, 1.0);
                let px = [
                    (rgb[0] as f32 * (1.0 - a) + 255.0 * a) as u8,
                    (rgb[1] as f32 * (1.0 - a)) as u8,
                    (rgb[2] as f32 * (1.0 - a)) as u8,
                ];
                let (x, y) = ((i as u32) % s, (i as u32) / s);
                img.put_pixel(c as u32 * (s + gap) + x, r as u32 * (s + gap) + y, Rgb(px));
            }
        }
    }
    img.save(path).map_err(|e| TrainError::io(path, e))
}
