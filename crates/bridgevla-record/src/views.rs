//! Both passes' rendered views with the predicted heatmaps laid over them.

use crate::{Result, RrdLog};
use bridgevla_geom::{Heatmap, ViewImage};
use bridgevla_policy::Prediction;
use re_sdk_types::archetypes as rr;

/// `views/pass<1|2>/<view>/rgb` and `.../heatmap` for each of the three views.
pub(crate) fn log_passes(log: &RrdLog, prediction: &Prediction) -> Result<()> {
    for (pass, (views, maps)) in prediction
        .views
        .iter()
        .zip(&prediction.heatmaps)
        .enumerate()
    {
        for (view, map) in views.iter().zip(maps) {
            let entity = format!("views/pass{}/{}", pass + 1, view.view.name());
            log.put(&format!("{entity}/rgb"), &view_image(view))?;
            log.put(&format!("{entity}/heatmap"), &overlay(map))?;
        }
    }
    Ok(())
}

fn view_image(view: &ViewImage) -> rr::Image {
    let rgb: Vec<u8> = view.rgb.iter().flatten().copied().collect();
    let side = view.size as u32;
    rr::Image::from_rgb24(rgb, [side, side])
}

/// Red whose opacity is each pixel's probability over the map's peak: the shape of the
/// prediction shows whatever the map's absolute scale.
fn overlay(map: &Heatmap) -> rr::Image {
    let peak = map.values().iter().copied().fold(0.0f32, f32::max);
    let scale = if peak > 0.0 { 255.0 / peak } else { 0.0 };
    let rgba: Vec<u8> = (map.values().iter())
        .flat_map(|&v| [255, 0, 0, (v.max(0.0) * scale).round().min(255.0) as u8])
        .collect();
    let side = map.size() as u32;
    rr::Image::from_rgba32(rgba, [side, side])
}
