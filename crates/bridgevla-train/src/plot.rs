//! Small PNG pictures, labelled in an 8x8 bitmap font (font8x8): loss curves and success
//! curves (title, numbered axes, a legend naming each line), and the evaluation's views
//! with heatmaps.

use crate::{Result, TrainError};
use bridgevla_geom::{Heatmap, PixelCoord, ViewImage};
use image::{Rgb, RgbImage};
use std::path::Path;

const WIDTH: u32 = 900;
const HEIGHT: u32 = 450;
/// Margins: the title above, tick labels left and below, the x axis's name under them,
/// the legend on the right.
const LEFT: u32 = 64;
const BOTTOM: u32 = 40;
const TOP: u32 = 36;
const RIGHT: u32 = 204;
const BLACK: Rgb<u8> = Rgb([0, 0, 0]);
const GRID: Rgb<u8> = Rgb([215, 215, 215]);
/// Tick labels and legend entries: the 8x8 font at its size.
const SMALL: u32 = 1;

/// A white picture with a plot area and its two axes.
struct Canvas {
    img: RgbImage,
}

impl Canvas {
    /// The frame of a plot titled `title`, its y axis named `y_name`, its x axis "steps".
    fn new(title: &str, y_name: &str) -> Self {
        let mut img = RgbImage::from_pixel(WIDTH, HEIGHT, Rgb([255, 255, 255]));
        for x in LEFT..WIDTH - RIGHT {
            img.put_pixel(x, HEIGHT - BOTTOM, BLACK);
        }
        for y in TOP..=HEIGHT - BOTTOM {
            img.put_pixel(LEFT, y, BLACK);
        }
        draw_text(&mut img, title, LEFT, 4, TEXT_SCALE, BLACK);
        draw_text(&mut img, y_name, 4, TOP - 16, SMALL, BLACK);
        let x_name = "steps";
        let centre = (LEFT + WIDTH - RIGHT) / 2 - 4 * x_name.len() as u32;
        draw_text(&mut img, x_name, centre, HEIGHT - 12, SMALL, BLACK);
        Self { img }
    }

    /// A legend naming each line, right of the plot area.
    fn legend<'a>(&mut self, entries: impl Iterator<Item = (&'a str, [u8; 3])>) {
        let entries: Vec<_> = entries.collect();
        let longest = entries
            .iter()
            .map(|(n, _)| n.chars().count())
            .max()
            .unwrap_or(0) as u32;
        let (w, h) = (longest * 8 + 36, entries.len() as u32 * 12 + 8);
        let (x0, y0) = (WIDTH - RIGHT + 8, TOP);
        for x in x0..x0 + w {
            for y in y0..y0 + h {
                let edge = x == x0 || y == y0 || x == x0 + w - 1 || y == y0 + h - 1;
                self.img
                    .put_pixel(x, y, if edge { GRID } else { Rgb([255, 255, 255]) });
            }
        }
        for (i, (name, colour)) in entries.iter().enumerate() {
            let y = y0 + 4 + i as u32 * 12;
            for x in x0 + 4..x0 + 24 {
                for t in 3..5 {
                    self.img.put_pixel(x, y + t, Rgb(*colour));
                }
            }
            draw_text(&mut self.img, name, x0 + 30, y, SMALL, BLACK);
        }
    }

    /// Plot-area pixel of fractions `(fx, fy)` in [0, 1] (fy = 0 at the bottom).
    fn at(fx: f32, fy: f32) -> (f32, f32) {
        (
            LEFT as f32 + (WIDTH - LEFT - RIGHT) as f32 * fx,
            (HEIGHT - BOTTOM) as f32 - (HEIGHT - BOTTOM - TOP) as f32 * fy,
        )
    }

    fn put(&mut self, x: i64, y: i64, c: Rgb<u8>) {
        put_checked(&mut self.img, x, y, c);
    }

    fn segment(&mut self, (x0, y0): (f32, f32), (x1, y1): (f32, f32), c: Rgb<u8>) {
        let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
        for k in 0..=n {
            let t = k as f32 / n as f32;
            self.put((x0 + (x1 - x0) * t) as i64, (y0 + (y1 - y0) * t) as i64, c);
        }
    }

    /// `text`, its right end at `right` and vertical centre at `cy`.
    fn text_right(&mut self, text: &str, right: f32, cy: f32) {
        let w = text.chars().count() as f32 * 8.0;
        self.text(text, right - w, cy - 4.0);
    }

    fn text_centred(&mut self, text: &str, cx: f32, top: f32) {
        let w = text.chars().count() as f32 * 8.0;
        self.text(text, cx - w / 2.0, top);
    }

    fn text(&mut self, text: &str, left: f32, top: f32) {
        draw_text(
            &mut self.img,
            text,
            left.max(0.0) as u32,
            top.max(0.0) as u32,
            SMALL,
            BLACK,
        );
    }

    /// A horizontal grid line at `fy` labelled `label` on the left.
    fn y_tick(&mut self, fy: f32, label: &str) {
        let (_, y) = Self::at(0.0, fy);
        for x in (LEFT + 1..WIDTH - RIGHT).step_by(3) {
            self.put(x as i64, y as i64, GRID);
        }
        self.text_right(label, LEFT as f32 - 5.0, y);
    }

    /// A tick under the x axis at `fx` labelled `label`.
    fn x_tick(&mut self, fx: f32, label: &str) {
        let (x, y) = Self::at(fx, 0.0);
        for d in 1..4 {
            self.put(x as i64, y as i64 + d, BLACK);
        }
        self.text_centred(label, x, y + 6.0);
    }

    /// Ticks at up to 5 round step counts in [0, last].
    fn step_ticks(&mut self, last: f32) {
        let step = nice_step(last / 4.0);
        let mut v = 0.0;
        while v <= last * 1.0001 {
            self.x_tick(v / last, &compact(v));
            v += step;
        }
    }

    fn save(self, path: &Path) -> Result<()> {
        bridgevla_data::picture::save_rgb(path, &self.img).map_err(|e| TrainError::image(path, e))
    }
}

/// The smallest of 1, 2, 5 x 10^k that is >= `x`.
fn nice_step(x: f32) -> f32 {
    let p = 10f32.powf(x.max(1e-12).log10().floor());
    [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * p)
        .find(|&s| s >= x)
        .unwrap_or(10.0 * p)
}

/// A short label: `1500` -> `1.5k`, `0.02` -> `0.02`, `3e-05` for tiny values.
fn compact(v: f32) -> String {
    let a = v.abs();
    let s = if a >= 1000.0 {
        format!("{}k", trim(format!("{:.1}", v / 1000.0)))
    } else if a >= 1.0 || a == 0.0 {
        trim(format!("{v:.1}"))
    } else if a >= 0.001 {
        trim(format!("{v:.3}"))
    } else {
        format!("{v:.0e}")
    };
    s.replace("e-0", "e-")
}

fn trim(s: String) -> String {
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

/// Curves of `series` (name, colour, values per step) on a log scale with labelled
/// decades (and 2x, 5x lines when the range is narrow), steps on the x axis, and a
/// legend naming each curve.
pub fn loss_curves(path: &Path, series: &[(&str, [u8; 3], Vec<f32>)]) -> Result<()> {
    let mut canvas = Canvas::new("training loss", "loss (log)");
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
        let fy = |v: f32| (v.ln() - llo) / (lhi - llo);
        let narrow = hi / lo < 1000.0;
        let mut decade = 10f32.powf(lo.log10().floor());
        while decade <= hi {
            for m in [1.0, 2.0, 5.0] {
                let v = decade * m;
                if (m == 1.0 || narrow) && v >= lo && v <= hi {
                    canvas.y_tick(fy(v), &compact(v));
                }
            }
            decade *= 10.0;
        }
        canvas.step_ticks((n - 1) as f32);
        for (_, colour, values) in series {
            let mut last: Option<(f32, f32)> = None;
            for (i, &v) in values.iter().enumerate() {
                if !(v.is_finite() && v > 0.0) {
                    continue;
                }
                let p = Canvas::at(i as f32 / (n - 1) as f32, fy(v));
                if let Some(q) = last {
                    canvas.segment(q, p, Rgb(*colour));
                }
                last = Some(p);
            }
        }
    }
    canvas.legend(series.iter().map(|(name, colour, _)| (*name, *colour)));
    canvas.save(path)
}

/// Success rates (0..1, linear axis in %) against training steps, one line per series,
/// under `title`, with a legend.
pub fn success_curve(
    path: &Path,
    title: &str,
    steps: &[f32],
    series: &[(String, [u8; 3], Vec<f32>)],
) -> Result<()> {
    let mut canvas = Canvas::new(title, "success");
    for k in 0..=5 {
        canvas.y_tick(k as f32 / 5.0, &format!("{}%", 20 * k));
    }
    let last = steps.iter().copied().fold(0f32, f32::max).max(1.0);
    canvas.step_ticks(last);
    for (_, colour, values) in series {
        let points: Vec<(f32, f32)> = steps
            .iter()
            .zip(values)
            .map(|(&s, &v)| Canvas::at(s / last, v.clamp(0.0, 1.0)))
            .collect();
        for &(x, y) in &points {
            for dx in -2..=2 {
                for dy in -2..=2 {
                    canvas.put(x as i64 + dx, y as i64 + dy, Rgb(*colour));
                }
            }
        }
        for pair in points.windows(2) {
            canvas.segment(pair[0], pair[1], Rgb(*colour));
        }
    }
    canvas.legend(
        series
            .iter()
            .map(|(name, colour, _)| (name.as_str(), *colour)),
    );
    canvas.save(path)
}

/// One row of [`views_with_heatmaps`]: a pass's three views, its predicted maps, and
/// in each view the predicted point and (where known) the target.
pub struct PassPanels<'a> {
    pub label: &'a str,
    pub views: &'a [ViewImage; 3],
    pub maps: &'a [Heatmap; 3],
    pub predicted: [PixelCoord; 3],
    pub target: Option<[PixelCoord; 3]>,
}

/// Each view is drawn this many times its size, so that a 112 px view is readable.
const PANEL_SCALE: u32 = 3;
/// Text: the 8x8 font at twice its size.
const TEXT_SCALE: u32 = 2;
const LINE: u32 = 8 * TEXT_SCALE + 8;
const PREDICTED: Rgb<u8> = Rgb([255, 255, 0]);
const TARGET: Rgb<u8> = Rgb([0, 230, 255]);
const LIGHT: Rgb<u8> = Rgb([235, 235, 235]);

/// The views of both passes with the predicted heatmaps blended in red, a title, a
/// label per panel (pass and view), the predicted point (yellow cross) and the target
/// (cyan circle) where known, and a legend.
pub fn views_with_heatmaps(path: &Path, title: &str, rows: &[PassPanels]) -> Result<()> {
    let size = rows.first().map_or(1, |r| r.views[0].size) as u32;
    let panel = size * PANEL_SCALE;
    let gap = 6;
    let width = 3 * panel + 4 * gap;
    let height = LINE + rows.len() as u32 * (LINE + panel + gap) + LINE;
    let mut img = RgbImage::from_pixel(width, height, Rgb([30, 30, 30]));
    draw_text(&mut img, title, gap, 4, TEXT_SCALE, LIGHT);
    for (r, row) in rows.iter().enumerate() {
        let top = LINE + r as u32 * (LINE + panel + gap);
        for (c, view) in bridgevla_geom::View::ALL.iter().enumerate() {
            let left = gap + c as u32 * (panel + gap);
            let label = format!("{}: {}", row.label, view.name());
            draw_text(&mut img, &label, left, top + 4, TEXT_SCALE, LIGHT);
            let origin = (left, top + LINE);
            blend_panel(&mut img, origin, &row.views[c], &row.maps[c]);
            // A point outside this view (the target, zoomed out of pass 2) is not drawn.
            let at = |p: PixelCoord| {
                let inside = (0.0..size as f32).contains(&p.u) && (0.0..size as f32).contains(&p.v);
                inside.then_some((
                    origin.0 as f32 + p.u * PANEL_SCALE as f32,
                    origin.1 as f32 + p.v * PANEL_SCALE as f32,
                ))
            };
            if let Some(centre) = row.target.and_then(|t| at(t[c])) {
                ring(&mut img, centre, 9.0, TARGET);
            }
            if let Some(centre) = at(row.predicted[c]) {
                cross(&mut img, centre, 8, PREDICTED);
            }
        }
    }
    let legend_top = height - LINE + 4;
    draw_text(
        &mut img,
        "red: predicted heatmap",
        gap,
        legend_top,
        TEXT_SCALE,
        LIGHT,
    );
    draw_text(
        &mut img,
        "+ predicted point",
        gap + 24 * 8 * TEXT_SCALE,
        legend_top,
        TEXT_SCALE,
        PREDICTED,
    );
    draw_text(
        &mut img,
        "o target",
        gap + 43 * 8 * TEXT_SCALE,
        legend_top,
        TEXT_SCALE,
        TARGET,
    );
    bridgevla_data::picture::save_rgb(path, &img).map_err(|e| TrainError::image(path, e))
}

/// One view, scaled up, with its map blended in red (opacity = value / the map's peak).
fn blend_panel(img: &mut RgbImage, (left, top): (u32, u32), view: &ViewImage, map: &Heatmap) {
    let s = view.size as u32;
    let peak = map.values().iter().copied().fold(0f32, f32::max).max(1e-12);
    for (i, (rgb, p)) in view.rgb.iter().zip(map.values()).enumerate() {
        let a = (p / peak).clamp(0.0, 1.0);
        let px = Rgb([
            (rgb[0] as f32 * (1.0 - a) + 255.0 * a) as u8,
            (rgb[1] as f32 * (1.0 - a)) as u8,
            (rgb[2] as f32 * (1.0 - a)) as u8,
        ]);
        let (x, y) = ((i as u32) % s, (i as u32) / s);
        for dy in 0..PANEL_SCALE {
            for dx in 0..PANEL_SCALE {
                img.put_pixel(left + x * PANEL_SCALE + dx, top + y * PANEL_SCALE + dy, px);
            }
        }
    }
}

/// Sets pixel `(x, y)` when it lies inside `img`; points outside are dropped.
fn put_checked(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

/// A plus sign of arm `arm` px, 3 px thick, centred on `(x, y)`.
fn cross(img: &mut RgbImage, (x, y): (f32, f32), arm: i64, c: Rgb<u8>) {
    let (x, y) = (x as i64, y as i64);
    for d in -arm..=arm {
        for t in -1..=1 {
            put_checked(img, x + d, y + t, c);
            put_checked(img, x + t, y + d, c);
        }
    }
}

/// A circle of radius `r` px, 2 px thick.
fn ring(img: &mut RgbImage, (x, y): (f32, f32), r: f32, c: Rgb<u8>) {
    for k in 0..96 {
        let a = k as f32 / 96.0 * std::f32::consts::TAU;
        for rr in [r, r + 1.0] {
            put_checked(img, (x + rr * a.cos()) as i64, (y + rr * a.sin()) as i64, c);
        }
    }
}

/// `text` in the 8x8 bitmap font scaled by `scale`, top-left at `(left, top)`;
/// characters the font lacks are drawn as '?'.
fn draw_text(img: &mut RgbImage, text: &str, left: u32, top: u32, scale: u32, c: Rgb<u8>) {
    use font8x8::UnicodeFonts;
    for (i, ch) in text.chars().enumerate() {
        let glyph = font8x8::BASIC_FONTS
            .get(ch)
            .or_else(|| font8x8::BASIC_FONTS.get('?'))
            .unwrap_or([0; 8]);
        let x0 = left as i64 + (i as u32 * 8 * scale) as i64;
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8 {
                if bits >> col & 1 == 1 {
                    for dy in 0..scale as i64 {
                        for dx in 0..scale as i64 {
                            let x = x0 + col as i64 * scale as i64 + dx;
                            let y = top as i64 + row as i64 * scale as i64 + dy;
                            put_checked(img, x, y, c);
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_ticks_and_short_labels() {
        assert_eq!(nice_step(0.3), 0.5);
        assert_eq!(nice_step(150.0), 200.0);
        assert_eq!(nice_step(1.0), 1.0);
        assert_eq!(compact(1500.0), "1.5k");
        assert_eq!(compact(2000.0), "2k");
        assert_eq!(compact(20.0), "20");
        assert_eq!(compact(0.02), "0.02");
        assert_eq!(compact(0.0), "0");
        assert_eq!(compact(0.00003), "3e-5");
    }

    #[test]
    fn curves_have_labelled_axes() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().to_path_buf();
        let losses = dir.join("loss.png");
        let falling: Vec<f32> = (0..300).map(|i| 30.0 / (1.0 + i as f32 / 20.0)).collect();
        loss_curves(&losses, &[("total", [0, 0, 0], falling)]).unwrap();
        let success = dir.join("success.png");
        let s = [("mean".to_string(), [0, 0, 0], vec![0.0, 0.25, 0.5])];
        success_curve(&success, "success", &[100.0, 200.0, 300.0], &s).unwrap();
        for path in [losses, success] {
            let img = image::open(&path).unwrap().to_rgb8();
            assert_eq!(img.dimensions(), (WIDTH, HEIGHT));
            // Tick labels: dark pixels left of the y axis and under the x axis.
            let dark = |x0: u32, x1: u32, y0: u32, y1: u32| {
                (x0..x1)
                    .flat_map(|x| (y0..y1).map(move |y| (x, y)))
                    .filter(|&(x, y)| img.get_pixel(x, y).0 == [0, 0, 0])
                    .count()
            };
            assert!(dark(0, LEFT - 4, 0, HEIGHT) > 20, "{}", path.display());
            assert!(
                dark(LEFT + 8, WIDTH, HEIGHT - BOTTOM + 5, HEIGHT) > 20,
                "{}",
                path.display()
            );
        }
    }
}
