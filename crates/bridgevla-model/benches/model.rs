//! `cargo bench -p bridgevla-model`: per preset, one forward pass (backbone + heatmap
//! head on three views) and one training step on a batch of two-pass samples
//! (pass 1 and pass 2 forward, all losses, backward, AdamW).

#[path = "../tests/common/mod.rs"]
mod common;

use bridgevla_model::BridgeVla;
use bridgevla_model::loss::heatmap_loss;
use bridgevla_model::preset::preset;
use candle_core::Device;
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use criterion::{Criterion, criterion_group, criterion_main};

// The allocator matters for candle on the CPU (a fresh tensor per op): as in the `bridgevla` binary.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

const BATCH: usize = 8;

fn bench(c: &mut Criterion) {
    let device = Device::Cpu;
    for name in ["tiny", "small"] {
        let config = preset(name).expect("preset");
        let (model, params) = BridgeVla::random(&config, 1, &device, true).expect("model");
        let b = common::batch(&model, BATCH, &device);
        let mut group = c.benchmark_group(name);
        group.sample_size(10);
        group.bench_function(format!("forward_batch{BATCH}"), |bench| {
            bench.iter(|| model.pass(&b.pixels, &b.prompts).expect("pass"))
        });
        let vars = params.trainable.iter().map(|(_, v)| v.clone()).collect();
        let mut opt = AdamW::new(
            vars,
            ParamsAdamW {
                lr: 1e-4,
                ..Default::default()
            },
        )
        .expect("adamw");
        group.bench_function(format!("train_step_two_pass_batch{BATCH}"), |bench| {
            bench.iter(|| {
                // The bench reuses the same views for both passes: the cost is the same.
                // Pass 1: heatmaps only; pass 2: heatmaps and every action head.
                let p1 = model.pass(&b.pixels, &b.prompts).expect("pass 1");
                let hm1 =
                    heatmap_loss(p1.heatmaps().expect("heatmaps"), &b.targets).expect("loss 1");
                let pass2 = common::loss(&model, &b);
                let total = (hm1 + pass2.total).expect("sum");
                opt.backward_step(&total).expect("step");
            })
        });
        group.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
