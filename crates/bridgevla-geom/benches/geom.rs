//! `cargo bench -p bridgevla-geom`: the renderer and the heatmap decoder.
//! Set `RAYON_NUM_THREADS=1` to measure on one core.

use bridgevla_geom::heatmap::{self, Heatmap, decode, decode_brute_force};
use bridgevla_geom::{Bounds, CubePoint, PointCloud, Renderer, Vec3, example};
use criterion::{Criterion, criterion_group, criterion_main};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::hint::black_box;

/// The example scene resampled to exactly 65,536 points, in cube coordinates: in
/// random order (the worst case for the z-buffer's memory accesses) or in the scene's
/// own surface-by-surface order (like cameras' clouds, which come row by row).
fn cloud_65k(shuffled: bool) -> PointCloud<bridgevla_geom::Cube> {
    let scene = example::tabletop(0.003).to_cube(&Bounds::RLBENCH);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut picks: Vec<usize> = (0..65_536)
        .map(|_| rng.random_range(0..scene.len()))
        .collect();
    if !shuffled {
        picks.sort_unstable();
    }
    let mut out = PointCloud::with_capacity(picks.len());
    for i in picks {
        out.push(scene.points()[i], scene.colors()[i]);
    }
    out
}

/// Three 224^2 probability maps like a trained model's: a sharp peak at a target's
/// projection on a low, noisy background, each normalised.
fn predicted_maps() -> [Heatmap; 3] {
    let r = Renderer::new(224);
    let target = CubePoint(Vec3::new(0.21, -0.37, 0.05));
    let peaks = heatmap::target_heatmaps(&r, target, 3.0).unwrap_or_else(|e| panic!("{e}"));
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    peaks.map(|p| {
        let noisy: Vec<f32> = p
            .values()
            .iter()
            .map(|v| v + rng.random::<f32>() * 1e-5)
            .collect();
        let total: f32 = noisy.iter().sum();
        Heatmap::new(224, noisy.iter().map(|v| v / total).collect())
            .unwrap_or_else(|e| panic!("{e}"))
    })
}

fn bench(c: &mut Criterion) {
    let cloud = cloud_65k(true);
    let renderer = Renderer::new(224);
    c.bench_function("render_3x224_65k_points", |b| {
        b.iter(|| renderer.render(black_box(&cloud)))
    });
    let mut images = renderer.render(&cloud);
    c.bench_function("render_into_3x224_65k_points", |b| {
        b.iter(|| renderer.render_into(black_box(&cloud), &mut images))
    });
    let ordered = cloud_65k(false);
    c.bench_function("render_into_3x224_65k_points_scene_order", |b| {
        b.iter(|| renderer.render_into(black_box(&ordered), &mut images))
    });
    let maps = predicted_maps();
    c.bench_function("decode_224_separable", |b| {
        b.iter(|| decode(black_box(&maps)))
    });
    let mut group = c.benchmark_group("brute_force");
    group.sample_size(10);
    group.bench_function("decode_224_brute_force", |b| {
        b.iter(|| decode_brute_force(black_box(&maps)))
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
