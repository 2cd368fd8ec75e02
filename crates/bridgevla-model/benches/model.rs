//! `cargo bench -p bridgevla-model`: per preset, one forward pass (backbone + heatmap
//! head on three views) and one training step on a batch of two-pass samples
//! (pass 1 and pass 2 forward, all losses, backward, AdamW).

use bridgevla_geom::{Heatmap, PixelCoord};
use bridgevla_model::loss::{ActionTargets, bridgevla_loss, heatmap_loss};
use bridgevla_model::preset::preset;
use bridgevla_model::tokenizer::byte_level_tokenizer;
use bridgevla_model::{BridgeVla, PromptTokenizer};
use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use criterion::{Criterion, criterion_group, criterion_main};

// The allocator matters for candle on the CPU (a fresh tensor per op): as in the `bridgevla` binary.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

const BATCH: usize = 8;

struct Batch {
    pixels: Tensor,
    prompts: Vec<Vec<u32>>,
    targets: Tensor,
    points: Vec<Vec<PixelCoord>>,
    actions: ActionTargets,
}

fn batch(model: &BridgeVla, device: &Device) -> Batch {
    let c = model.config();
    let size = c.vision.image_size;
    let tok = PromptTokenizer::new(byte_level_tokenizer().expect("tokenizer"), c);
    let prompts = (0..BATCH)
        .map(|i| {
            tok.encode(
                [
                    "put the red block in the green plate",
                    "open the top drawer",
                ][i % 2],
            )
            .expect("prompt")
        })
        .collect();
    let mut maps = Vec::new();
    let mut points = Vec::new();
    for i in 0..BATCH {
        let mut per = Vec::new();
        for v in 0..3 {
            let p = PixelCoord {
                u: ((i * 13 + v * 7) % size) as f32 + 0.5,
                v: ((i * 5 + v * 3) % size) as f32 + 0.5,
            };
            maps.extend(
                Heatmap::gaussian(size, p, 1.5)
                    .expect("gaussian")
                    .into_values(),
            );
            per.push(p);
        }
        points.push(per);
    }
    Batch {
        pixels: Tensor::randn(0f32, 0.5, (BATCH, 3, 3, size, size), device).expect("pixels"),
        prompts,
        targets: Tensor::from_vec(maps, (BATCH, 3, size, size), device).expect("targets"),
        points,
        actions: ActionTargets {
            rotation: (0..BATCH)
                .map(|i| [i % 72, (i * 5) % 72, (i * 7) % 72])
                .collect(),
            gripper: (0..BATCH).map(|i| (i % 2) as u32).collect(),
            collision: vec![0; BATCH],
        },
    }
}

fn bench(c: &mut Criterion) {
    let device = Device::Cpu;
    for name in ["tiny", "small"] {
        let config = preset(name).expect("preset");
        let (model, params) = BridgeVla::random(&config, 1, &device, true).expect("model");
        let b = batch(&model, &device);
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
                let p1 = model.pass(&b.pixels, &b.prompts).expect("pass 1");
                let p2 = model.pass(&b.pixels, &b.prompts).expect("pass 2");
                let hm = (heatmap_loss(&p1.heatmaps, &b.targets).expect("loss 1")
                    + heatmap_loss(&p2.heatmaps, &b.targets).expect("loss 2"))
                .expect("sum");
                let actions = model
                    .actions(&p2.tokens, &b.points, Some(&b.actions.rotation), true)
                    .expect("heads");
                let loss = bridgevla_loss(hm, &actions, &b.actions).expect("loss");
                opt.backward_step(&loss.total).expect("step");
            })
        });
        group.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
