//! The network on a CUDA GPU against the CPU, on the transformers fixture: off the CPU
//! every fused kernel falls back to candle's composition, and this checks each of them
//! (SigLIP, Gemma, the heatmap head's upsampling, the action heads, the losses and the
//! backward pass) against the CPU kernels. The last hidden state, the heatmap logits and
//! every gradient agree within 1e-4 relative L2 in f32 and 1e-2 in bf16 (the backbone in
//! bf16 for the forward pass; mixed precision for the gradients).
//!
//! On a GPU machine: `cargo test --release -p bridgevla-model --features cuda --test
//! cuda_parity`, or the binary `scripts/build_cuda.sh` bundles (`scripts/gpu_checks.sh`).

use bridgevla_geom::PixelCoord;
use bridgevla_model::loss::{ActionTargets, bridgevla_loss, heatmap_loss};
use bridgevla_model::{BridgeVla, PaliGemmaConfig, PromptTokenizer, Weights, relative_l2};
use candle_core::{DType, Device, Tensor};
use std::path::PathBuf;

/// The fixture: `BRIDGEVLA_FIXTURE`, else the source tree's (the bundled binary runs
/// from the repository root on the GPU machine).
fn fixture() -> PathBuf {
    if let Some(dir) = std::env::var_os("BRIDGEVLA_FIXTURE") {
        return dir.into();
    }
    let here = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny-paligemma");
    match here.is_dir() {
        true => here,
        false => PathBuf::from("crates/bridgevla-model/tests/fixtures/tiny-paligemma"),
    }
}

/// What one device computes, moved to the CPU in f32.
struct Outputs {
    hidden: Tensor,
    heatmaps: Tensor,
    /// Every trained tensor's gradient, flattened into one vector in load order.
    gradients: Tensor,
}

/// Three views of a patterned image and the fixture's prompt.
fn inputs(config: &PaliGemmaConfig, device: &Device) -> (Tensor, Vec<u32>) {
    let size = config.vision.image_size;
    let rgb: Vec<[u8; 3]> = (0..size * size)
        .map(|i| [(i % 251) as u8, (i * 7 % 253) as u8, (i * 13 % 255) as u8])
        .collect();
    let view = bridgevla_model::PaliGemma::pixels_from_rgb(&rgb, size, device).unwrap();
    // Three views with the same statistics: the image and two mirror images.
    let (mirrored, flipped) = (view.flip(&[2]).unwrap(), view.flip(&[1]).unwrap());
    let pixels = Tensor::stack(&[&view, &mirrored, &flipped], 0)
        .unwrap()
        .unsqueeze(0)
        .unwrap();
    let tokenizer = PromptTokenizer::from_file(&fixture().join("tokenizer.json"), config).unwrap();
    (pixels, tokenizer.encode("open the drawer").unwrap())
}

fn to_cpu(t: &Tensor) -> Tensor {
    t.to_device(&Device::Cpu)
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap()
}

/// The backbone's forward pass in `dtype`, and one training step's gradients (the full
/// loss: heatmaps and every action head) with the frozen parts in `dtype`.
fn run(device: &Device, dtype: DType) -> Outputs {
    let (inference, _) = BridgeVla::from_dir_as(&fixture(), device, false, 0, dtype).unwrap();
    let (pixels, prompt) = inputs(inference.config(), device);
    let prompts = std::slice::from_ref(&prompt);
    let hidden = to_cpu(&inference.backbone().forward(&pixels, prompts).unwrap());
    let heatmaps = to_cpu(
        inference
            .pass(&pixels, prompts)
            .unwrap()
            .heatmaps()
            .unwrap(),
    );

    // Training freezes the tower and the embeddings, as the paper does: in bf16 they
    // are bf16 and the rest f32 master weights.
    let mut config = inference.config().clone();
    config.bridgevla.freeze_vision = true;
    config.bridgevla.freeze_embeddings = true;
    let mut w = Weights::from_dir(&fixture(), device)
        .unwrap()
        .with_backbone_dtype(dtype)
        .with_trainable(BridgeVla::trainable(&config));
    let model = BridgeVla::load(&mut w, &config, 0).unwrap();
    let params = w.finish().unwrap();
    let pass = model.pass(&pixels, prompts).unwrap();
    let maps = pass.heatmaps().unwrap();
    let (_, views, h, wd) = maps.dims4().unwrap();
    let mut target = vec![0f32; views * h * wd];
    for v in 0..views {
        target[v * h * wd + (h / 2) * wd + wd / 3] = 1.0;
    }
    let target = Tensor::from_vec(target, maps.dims(), device).unwrap();
    let centre = PixelCoord {
        u: wd as f32 / 3.0,
        v: h as f32 / 2.0,
    };
    let rotation = [[5usize, 40, 71]];
    let actions = model
        .actions(&pass.tokens, &[vec![centre; views]], Some(&rotation), true)
        .unwrap();
    let targets = ActionTargets {
        rotation: rotation.to_vec(),
        gripper: vec![1],
        collision: vec![0],
    };
    let loss = bridgevla_loss(heatmap_loss(maps, &target).unwrap(), &actions, &targets).unwrap();
    let store = loss.total.backward().unwrap();
    let flat: Vec<Tensor> = params
        .trainable
        .iter()
        .map(|(name, v)| {
            let g = store
                .get(v)
                .unwrap_or_else(|| panic!("{name} has no gradient"));
            to_cpu(&g.flatten_all().unwrap())
        })
        .collect();
    Outputs {
        hidden,
        heatmaps,
        gradients: Tensor::cat(&flat, 0).unwrap(),
    }
}

/// Relative L2 of `other` from `reference`: hidden state, heatmap logits, gradients.
fn differences(reference: &Outputs, other: &Outputs) -> [f32; 3] {
    [
        relative_l2(&reference.hidden, &other.hidden).unwrap(),
        relative_l2(&reference.heatmaps, &other.heatmaps).unwrap(),
        relative_l2(&reference.gradients, &other.gradients).unwrap(),
    ]
}

/// The comparison itself, on the CPU twice: the computation repeats bit for bit.
#[test]
fn the_cpu_repeats_the_comparison_exactly() {
    let (a, b) = (run(&Device::Cpu, DType::F32), run(&Device::Cpu, DType::F32));
    assert_eq!(differences(&a, &b), [0.0; 3]);
}

#[cfg(feature = "cuda")]
#[test]
fn the_gpu_matches_the_cpu_kernels() {
    let gpu = Device::new_cuda(0).expect("this test needs a CUDA GPU (device 0)");
    let mut failed = Vec::new();
    for (dtype, tolerance) in [(DType::F32, 1e-4f32), (DType::BF16, 1e-2)] {
        let d = differences(&run(&Device::Cpu, dtype), &run(&gpu, dtype));
        println!(
            "PARITY {dtype:?} (tolerance {tolerance:e}): last hidden state {:.3e}, \
             heatmap logits {:.3e}, gradients {:.3e}",
            d[0], d[1], d[2]
        );
        let names = ["last hidden state", "heatmap logits", "gradients"];
        for (name, value) in names.iter().zip(d) {
            if !(value <= tolerance) {
                failed.push(format!("{dtype:?} {name}: {value:e}"));
            }
        }
    }
    assert!(failed.is_empty(), "beyond tolerance: {failed:?}");
}
