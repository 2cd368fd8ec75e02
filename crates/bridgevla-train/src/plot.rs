//! PNG pictures, drawn with plotters into our own RGB buffers and labelled in DejaVu Sans
//! (bundled: no system font is needed): loss and success curves (title, named axes,
//! ticks, a legend naming each line), and the evaluation's views with heatmaps.

use crate::{Result, TrainError};
use bridgevla_geom::WithPath;
use bridgevla_geom::{Heatmap, PixelCoord, ViewImage};
use image::{Rgb, RgbImage};
use plotters::coord::Shift;
use plotters::coord::ranged1d::{AsRangedCoord, ValueFormatter};
use plotters::prelude::*;
use std::path::Path;

const WIDTH: u32 = 900;
const HEIGHT: u32 = 450;
/// The family every label is drawn in: DejaVu Sans, registered on first use.
const FAMILY: &str = "sans-serif";

type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;
type Drawn = std::result::Result<
    (),
    DrawingAreaErrorKind<<BitMapBackend<'static> as DrawingBackend>::ErrorType>,
>;

/// DejaVu Sans at `size` px, in `colour`.
fn font(size: u32, colour: RGBColor) -> TextStyle<'static> {
    static REGISTERED: std::sync::Once = std::sync::Once::new();
    REGISTERED.call_once(|| {
        // The bundled font parses; were it not to, drawing text reports the error.
        let _ = plotters::style::register_font(FAMILY, FontStyle::Normal, dejavu::sans::regular());
    });
    (FAMILY, size).into_font().color(&colour)
}

fn rgb([r, g, b]: [u8; 3]) -> RGBColor {
    RGBColor(r, g, b)
}

/// Draws on `img` through plotters (`draw` gets the whole picture as its area).
fn draw_on(img: &mut RgbImage, path: &Path, draw: impl FnOnce(&Area) -> Drawn) -> Result<()> {
    let (w, h) = img.dimensions();
    let root = BitMapBackend::with_buffer(img.as_mut(), (w, h)).into_drawing_area();
    draw(&root)
        .and_then(|()| root.present())
        .map_err(|e| TrainError::plot(path, e))
}

fn save(path: &Path, img: &RgbImage) -> Result<()> {
    Ok(bridgevla_data::picture::save_rgb(path, img)
        .map_err(Box::new)
        .with_path(path)?)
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

/// A chart's frame on `root`: white, `title` above, room for the tick labels.
fn frame<'a, 'b>(
    root: &'a Area<'b>,
    title: &str,
) -> std::result::Result<
    ChartBuilder<'a, 'b, BitMapBackend<'b>>,
    DrawingAreaErrorKind<<BitMapBackend<'static> as DrawingBackend>::ErrorType>,
> {
    root.fill(&WHITE)?;
    let mut builder = ChartBuilder::on(root);
    builder
        .caption(title, font(22, BLACK))
        .margin(14)
        .x_label_area_size(44)
        .y_label_area_size(64);
    Ok(builder)
}

/// One line of a chart: its legend's name, its colour, its points.
struct Curve<'a> {
    name: &'a str,
    colour: [u8; 3],
    points: Vec<(f32, f32)>,
}

/// How a chart's y axis reads.
struct YAxis<'a, R> {
    range: R,
    name: &'a str,
    label: &'a dyn Fn(&f32) -> String,
}

/// `curves` against training steps `0..=last`: `title` above, `y` up the side, the
/// legend at `legend`; points are marked with dots of `dots` px (0: none).
fn chart<R>(
    path: &Path,
    title: &str,
    last: f32,
    y: YAxis<R>,
    legend: SeriesLabelPosition,
    curves: &[Curve],
    dots: u32,
) -> Result<()>
where
    R: AsRangedCoord<Value = f32>,
    R::CoordDescType: ValueFormatter<f32>,
{
    let mut img = RgbImage::new(WIDTH, HEIGHT);
    draw_on(&mut img, path, |root| {
        let mut chart = frame(root, title)?.build_cartesian_2d(0f32..last, y.range)?;
        chart
            .configure_mesh()
            .x_desc("steps")
            .y_desc(y.name)
            .x_label_formatter(&|v| compact(*v))
            .y_label_formatter(y.label)
            .label_style(font(14, BLACK))
            .axis_desc_style(font(16, BLACK))
            .draw()?;
        for curve in curves {
            let colour = rgb(curve.colour);
            let line = LineSeries::new(curve.points.iter().copied(), colour.stroke_width(2));
            chart
                .draw_series(line.point_size(dots))?
                .label(curve.name)
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 24, y)], colour.stroke_width(3))
                });
        }
        chart
            .configure_series_labels()
            .position(legend)
            .label_font(font(14, BLACK))
            .background_style(WHITE.mix(0.9))
            .border_style(BLACK)
            .draw()
    })?;
    save(path, &img)
}

/// Curves of `series` (name, colour, values per step) on a log scale, steps on the x
/// axis, and a legend naming each curve. Values that are not positive are left out.
pub fn loss_curves(path: &Path, series: &[(&str, [u8; 3], Vec<f32>)]) -> Result<()> {
    let shown = |v: &f32| v.is_finite() && *v > 0.0;
    let curves: Vec<Curve> = series
        .iter()
        .map(|(name, colour, values)| Curve {
            name,
            colour: *colour,
            points: (values.iter().enumerate())
                .filter(|(_, v)| shown(v))
                .map(|(i, &v)| (i as f32, v))
                .collect(),
        })
        .collect();
    let values = curves.iter().flat_map(|c| c.points.iter().map(|p| p.1));
    let (lo, hi) = values.fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), v| {
        (a.min(v), b.max(v))
    });
    let (lo, hi) = match (lo.is_finite(), lo < hi) {
        (true, true) => (lo, hi),
        (true, false) => (lo / 2.0, lo * 2.0),
        (false, _) => (0.1, 1.0),
    };
    let last = series.iter().map(|s| s.2.len()).max().unwrap_or(0).max(2) - 1;
    let y = YAxis {
        range: (lo..hi).log_scale(),
        name: "loss (log)",
        label: &|v| compact(*v),
    };
    chart(
        path,
        "training loss",
        last as f32,
        y,
        SeriesLabelPosition::UpperRight,
        &curves,
        0,
    )
}

/// Success rates (0..1, drawn in %) against training steps, one line per series, under
/// `title`, with a legend.
pub fn success_curve(
    path: &Path,
    title: &str,
    steps: &[f32],
    series: &[(String, [u8; 3], Vec<f32>)],
) -> Result<()> {
    let last = steps.iter().copied().fold(0f32, f32::max).max(1.0);
    let curves: Vec<Curve> = series
        .iter()
        .map(|(name, colour, values)| Curve {
            name,
            colour: *colour,
            points: (steps.iter().zip(values))
                .map(|(&s, &v)| (s, 100.0 * v.clamp(0.0, 1.0)))
                .collect(),
        })
        .collect();
    let y = YAxis {
        range: 0f32..100f32,
        name: "success",
        label: &|v| format!("{v:.0}%"),
    };
    chart(
        path,
        title,
        last,
        y,
        SeriesLabelPosition::LowerRight,
        &curves,
        4,
    )
}

/// Success as a colour: red at 0, yellow at 0.5, green at 1.
fn success_colour(v: f64) -> RGBColor {
    let v = v.clamp(0.0, 1.0);
    let (r, g) = match v < 0.5 {
        true => (1.0, 2.0 * v),
        false => (2.0 - 2.0 * v, 1.0),
    };
    RGBColor((60.0 + 180.0 * r) as u8, (60.0 + 160.0 * g) as u8, 70)
}

/// A table of success rates: one row per `rows` entry (its name and one cell per
/// column, `None` where the column does not apply), the `columns` named above it, each
/// cell coloured by its value and labelled in %.
pub fn heat_table(
    path: &Path,
    title: &str,
    columns: &[String],
    rows: &[(String, Vec<Option<f64>>)],
) -> Result<()> {
    const CELL: (u32, u32) = (64, 26);
    const NAMES: u32 = 240;
    const HEADER: u32 = 170;
    let width = NAMES + CELL.0 * columns.len() as u32 + 10;
    let height = 40 + HEADER + CELL.1 * rows.len() as u32 + 10;
    let mut img = RgbImage::from_pixel(width, height, Rgb([255, 255, 255]));
    draw_on(&mut img, path, |root| {
        root.draw_text(title, &font(20, BLACK), (10, 8))?;
        let top = 40 + HEADER as i32;
        for (c, name) in columns.iter().enumerate() {
            let x = (NAMES + CELL.0 * c as u32 + CELL.0 / 2 - 7) as i32;
            let style = font(14, BLACK).transform(FontTransform::Rotate270);
            root.draw_text(name, &style, (x, top - 6))?;
        }
        for (r, (name, cells)) in rows.iter().enumerate() {
            let y = top + (CELL.1 * r as u32) as i32;
            root.draw_text(name, &font(14, BLACK), (10, y + 6))?;
            for (c, cell) in cells.iter().enumerate() {
                let x = (NAMES + CELL.0 * c as u32) as i32;
                let corners = [(x, y), (x + CELL.0 as i32 - 2, y + CELL.1 as i32 - 2)];
                let (fill, label) = match cell {
                    Some(v) => (success_colour(*v), format!("{:.0}%", 100.0 * v)),
                    None => (RGBColor(225, 225, 225), "n/a".to_string()),
                };
                root.draw(&Rectangle::new(corners, fill.filled()))?;
                root.draw_text(&label, &font(14, BLACK), (x + 14, y + 5))?;
            }
        }
        Ok(())
    })?;
    save(path, &img)
}

/// A contact sheet: rows of equally sized pictures under `title`, each row named on
/// its left (a name may have several lines).
pub fn labelled_rows(path: &Path, title: &str, rows: &[(String, Vec<RgbImage>)]) -> Result<()> {
    const NAMES: u32 = 170;
    let (w, h) = rows
        .first()
        .and_then(|r| r.1.first())
        .map_or((1, 1), |p| p.dimensions());
    let columns = rows.iter().map(|r| r.1.len()).max().unwrap_or(0) as u32;
    let width = NAMES + columns * (w + GAP);
    let height = 34 + rows.len() as u32 * (h + GAP);
    let mut img = RgbImage::from_pixel(width, height, Rgb([30, 30, 30]));
    for (r, (_, pictures)) in rows.iter().enumerate() {
        for (c, picture) in pictures.iter().enumerate() {
            let (x, y) = (NAMES + c as u32 * (w + GAP), 34 + r as u32 * (h + GAP));
            image::imageops::replace(&mut img, picture, x.into(), y.into());
        }
    }
    draw_on(&mut img, path, |root| {
        root.draw_text(title, &font(18, LIGHT), (8, 8))?;
        for (r, (name, _)) in rows.iter().enumerate() {
            // A name of several lines is centred on its row as a block.
            let lines: Vec<&str> = name.lines().collect();
            let top = 34 + (r as u32 * (h + GAP) + h / 2) as i32 - 8 * lines.len() as i32;
            for (k, line) in lines.iter().enumerate() {
                root.draw_text(line, &font(15, LIGHT), (8, top + 16 * k as i32))?;
            }
        }
        Ok(())
    })?;
    save(path, &img)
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
const GAP: u32 = 6;
const PREDICTED: RGBColor = RGBColor(255, 255, 0);
const TARGET: RGBColor = RGBColor(0, 230, 255);
const LIGHT: RGBColor = RGBColor(235, 235, 235);

/// The views of both passes with the predicted heatmaps blended in red, a title, a
/// label per panel (pass and view), the predicted point (yellow x) and the target
/// (cyan circle) where known, and a legend.
pub fn views_with_heatmaps(path: &Path, title: &str, rows: &[PassPanels]) -> Result<()> {
    let size = rows.first().map_or(1, |r| r.views[0].size) as u32;
    let panel = size * PANEL_SCALE;
    // Text as large as a panel's label leaves room for (18 px for the 336 px panels of
    // 112 px views), and the height of a line of it.
    let text_size = (panel / 18).clamp(8, 18);
    let line = text_size + 8;
    let width = 3 * panel + 4 * GAP;
    let height = line + rows.len() as u32 * (line + panel + GAP) + line;
    let mut img = RgbImage::from_pixel(width, height, Rgb([30, 30, 30]));
    let origin = |r: usize, c: usize| {
        let top = line + r as u32 * (line + panel + GAP);
        (GAP + c as u32 * (panel + GAP), top)
    };
    for (r, row) in rows.iter().enumerate() {
        for c in 0..3 {
            let (left, top) = origin(r, c);
            blend_panel(&mut img, (left, top + line), &row.views[c], &row.maps[c]);
        }
    }
    draw_on(&mut img, path, |root| {
        let text = |s: &str, (x, y): (u32, u32), colour| {
            root.draw_text(s, &font(text_size, colour), (x as i32, y as i32))
        };
        text(title, (GAP, 4), LIGHT)?;
        for (r, row) in rows.iter().enumerate() {
            for (c, view) in bridgevla_geom::View::ALL.iter().enumerate() {
                let (left, top) = origin(r, c);
                text(
                    &format!("{}: {}", row.label, view.name()),
                    (left, top + 4),
                    LIGHT,
                )?;
                // A point outside this view (the target, zoomed out of pass 2) is not drawn.
                let at = |p: PixelCoord| {
                    let inside =
                        (0.0..size as f32).contains(&p.u) && (0.0..size as f32).contains(&p.v);
                    let scaled =
                        |q: f32, start: u32| start as i32 + (q * PANEL_SCALE as f32) as i32;
                    inside.then_some((scaled(p.u, left), scaled(p.v, top + line)))
                };
                if let Some(centre) = row.target.and_then(|t| at(t[c])) {
                    root.draw(&Circle::new(centre, 9, TARGET.stroke_width(2)))?;
                }
                if let Some(centre) = at(row.predicted[c]) {
                    root.draw(&Cross::new(centre, 8, PREDICTED.stroke_width(3)))?;
                }
            }
        }
        let bottom = height - line + 4;
        text("red: predicted heatmap", (GAP, bottom), LIGHT)?;
        text(
            "x predicted point",
            (GAP + 14 * text_size, bottom),
            PREDICTED,
        )?;
        text("o target", (GAP + 25 * text_size, bottom), TARGET)
    })?;
    save(path, &img)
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn short_labels() {
        assert_eq!(compact(1500.0), "1.5k");
        assert_eq!(compact(2000.0), "2k");
        assert_eq!(compact(20.0), "20");
        assert_eq!(compact(0.02), "0.02");
        assert_eq!(compact(0.0), "0");
        assert_eq!(compact(0.00003), "3e-5");
    }

    #[test]
    fn curves_have_labelled_axes_and_a_legend() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().to_path_buf();
        let red = [200, 30, 30];
        let losses = dir.join("loss.png");
        let falling: Vec<f32> = (0..300).map(|i| 30.0 / (1.0 + i as f32 / 20.0)).collect();
        loss_curves(&losses, &[("total", red, falling)]).unwrap();
        let success = dir.join("success.png");
        let s = [("mean".to_string(), red, vec![0.0, 0.25, 0.5])];
        success_curve(&success, "success", &[100.0, 200.0, 300.0], &s).unwrap();
        for path in [losses, success] {
            let img = image::open(&path).unwrap().to_rgb8();
            assert_eq!(img.dimensions(), (WIDTH, HEIGHT));
            let count = |x0: u32, x1: u32, y0: u32, y1: u32, f: &dyn Fn([u8; 3]) -> bool| {
                (x0..x1)
                    .flat_map(|x| (y0..y1).map(move |y| (x, y)))
                    .filter(|&(x, y)| f(img.get_pixel(x, y).0))
                    .count()
            };
            let dark = |p: [u8; 3]| p.iter().all(|&c| c < 96);
            // Text: the title above, tick labels left of the plot and under it.
            assert!(count(0, WIDTH, 0, 40, &dark) > 50, "{}", path.display());
            assert!(
                count(0, 70, 40, HEIGHT - 60, &dark) > 50,
                "{}",
                path.display()
            );
            assert!(
                count(80, WIDTH, HEIGHT - 50, HEIGHT, &dark) > 50,
                "{}",
                path.display()
            );
            // The curve and its legend entry.
            let in_colour = |p: [u8; 3]| p == red;
            assert!(
                count(0, WIDTH, 0, HEIGHT, &in_colour) > 200,
                "{}",
                path.display()
            );
        }
    }

    #[test]
    fn a_curve_with_nothing_to_draw_is_still_a_picture() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("loss.png");
        loss_curves(&path, &[("total", [0, 0, 0], vec![f32::NAN, 0.0])]).unwrap();
        loss_curves(&path, &[]).unwrap();
        assert!(image::open(&path).is_ok());
    }
}
