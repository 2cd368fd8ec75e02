//! A small built-in tabletop scene, sampled as a coloured point cloud: a wooden table
//! with three blocks and a plate inside RLBench's workspace. Used by
//! `bridgevla render --example`, the benchmarks and tests.

use crate::cloud::{PointCloud, World};
use glam::Vec3;

/// Height of the table surface in world coordinates (RLBench's table is at ~0.752 m).
pub const TABLE_HEIGHT: f32 = 0.752;

/// The tabletop scene sampled every `step` metres on every visible surface.
/// `step = 0.004` gives about 70,000 points.
pub fn tabletop(step: f32) -> PointCloud<World> {
    let step = if step.is_finite() && step > 1e-4 {
        step
    } else {
        0.004
    };
    let mut cloud = PointCloud::default();
    // Table top with a faint plank pattern so that a person can read the view's orientation.
    let (x0, x1, y0, y1) = (-0.28, 0.68, -0.48, 0.48);
    for (x, y) in grid(x0, x1, y0, y1, step) {
        let plank = ((x - x0) / 0.12) as i32 % 2 == 0;
        let color = if plank {
            [166, 120, 78]
        } else {
            [150, 106, 66]
        };
        cloud.push(Vec3::new(x, y, TABLE_HEIGHT), color);
    }
    let blocks = [
        (Vec3::new(0.05, -0.18, 0.0), 0.03, [220, 40, 40]),
        (Vec3::new(0.32, 0.12, 0.0), 0.03, [40, 180, 60]),
        (Vec3::new(-0.05, 0.22, 0.0), 0.04, [40, 80, 220]),
    ];
    for (c, half, color) in blocks {
        add_box(
            &mut cloud,
            Vec3::new(c.x, c.y, TABLE_HEIGHT + half),
            Vec3::splat(half),
            color,
            step,
        );
    }
    // A flat round plate.
    let (center, radius) = (Vec3::new(0.42, -0.22, TABLE_HEIGHT + 0.01), 0.09);
    for (x, y) in grid(-radius, radius, -radius, radius, step) {
        if x * x + y * y <= radius * radius {
            cloud.push(center + Vec3::new(x, y, 0.0), [235, 200, 40]);
        }
    }
    cloud
}

fn grid(x0: f32, x1: f32, y0: f32, y1: f32, step: f32) -> impl Iterator<Item = (f32, f32)> {
    let nx = ((x1 - x0) / step) as usize + 1;
    let ny = ((y1 - y0) / step) as usize + 1;
    (0..nx).flat_map(move |i| (0..ny).map(move |j| (x0 + i as f32 * step, y0 + j as f32 * step)))
}

/// Samples the five visible faces of a box (all but the bottom); side faces are
/// shaded darker so edges stay visible in the views.
fn add_box(cloud: &mut PointCloud<World>, center: Vec3, half: Vec3, color: [u8; 3], step: f32) {
    let shade = |k: f32| color.map(|c| (c as f32 * k) as u8);
    for (a, b) in grid(-half.x, half.x, -half.y, half.y, step) {
        cloud.push(center + Vec3::new(a, b, half.z), color);
    }
    for (a, b) in grid(-half.y, half.y, -half.z, half.z, step) {
        cloud.push(center + Vec3::new(half.x, a, b), shade(0.8));
        cloud.push(center + Vec3::new(-half.x, a, b), shade(0.7));
    }
    for (a, b) in grid(-half.x, half.x, -half.z, half.z, step) {
        cloud.push(center + Vec3::new(a, half.y, b), shade(0.75));
        cloud.push(center + Vec3::new(a, -half.y, b), shade(0.65));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Bounds;

    #[test]
    fn scene_is_inside_rlbench_workspace() {
        let c = tabletop(0.004);
        assert!(c.len() > 60_000, "{}", c.len());
        c.check_finite().unwrap();
        assert!(c.points().iter().all(|p| Bounds::RLBENCH.contains(*p)));
    }
}
