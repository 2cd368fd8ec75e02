//! The network trains: every trainable parameter gets a gradient from the BridgeVLA
//! loss, and a single batch can be over-fitted.

mod common;

use bridgevla_model::BridgeVla;
use bridgevla_model::preset::preset;
use candle_core::Device;
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use common::{batch, loss};

#[test]
fn every_trainable_parameter_gets_a_gradient() {
    let device = Device::Cpu;
    let config = preset("tiny").unwrap();
    let (model, params) = BridgeVla::random(&config, 3, &device, true).unwrap();
    // Nothing is frozen in the tiny preset: backbone and heads all train.
    assert!(params.trainable.len() > 60, "{}", params.trainable.len());
    assert!(
        params
            .trainable
            .iter()
            .any(|(n, _)| n.starts_with("vision_tower."))
    );
    let b = batch(&model, 4, &device);
    let grads = loss(&model, &b).total.backward().unwrap();
    let mut missing = Vec::new();
    for (name, var) in &params.trainable {
        let norm = grads
            .get(var.as_tensor())
            .map(|g| {
                g.sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
            })
            .unwrap_or(0.0);
        if norm.is_nan() || norm <= 0.0 {
            missing.push(name.clone());
        }
    }
    assert!(missing.is_empty(), "no gradient for {missing:?}");
}

#[test]
fn an_inference_model_records_no_backward_graph() {
    // Loaded without `train`, the weights are plain tensors: no output of a pass or of
    // the action heads (whose BatchNorm statistics are `Var`s) carries a graph.
    let device = Device::Cpu;
    let config = preset("tiny").unwrap();
    let (model, params) = BridgeVla::random(&config, 3, &device, false).unwrap();
    assert!(params.trainable.is_empty());
    let b = batch(&model, 2, &device);
    let out = model.pass(&b.pixels, &b.prompts).unwrap();
    assert!(!out.heatmaps().unwrap().track_op() && !out.tokens.track_op());
    let actions = model.actions(&out.tokens, &b.points, None, false).unwrap();
    assert!(actions.rotation.iter().all(|r| !r.track_op()));
    assert!(!actions.gripper.track_op() && !actions.collision.track_op());
    // The same heads in a trainable model do record one.
    let (model, _) = BridgeVla::random(&config, 3, &device, true).unwrap();
    let out = model.pass(&b.pixels, &b.prompts).unwrap();
    assert!(out.heatmaps().unwrap().track_op());
}

#[test]
fn frozen_parts_follow_the_config() {
    let device = Device::Cpu;
    let mut config = preset("tiny").unwrap();
    config.bridgevla.freeze_vision = true;
    config.bridgevla.freeze_embeddings = true;
    let (_, params) = BridgeVla::random(&config, 3, &device, true).unwrap();
    assert!(
        params
            .trainable
            .iter()
            .all(|(n, _)| !n.starts_with("vision_tower."))
    );
    assert!(
        params
            .trainable
            .iter()
            .all(|(n, _)| !n.contains("embed_tokens"))
    );
    assert!(
        params
            .trainable
            .iter()
            .any(|(n, _)| n.starts_with("multi_modal_projector."))
    );
    assert!(
        params
            .trainable
            .iter()
            .all(|(n, _)| !n.contains("running_"))
    );
}

/// Trains on one fixed batch; returns how much of the reducible loss is gone.
fn overfit(preset_name: &str, batch_size: usize, steps: usize, lr: f64) -> (f32, f32, f32) {
    let device = Device::Cpu;
    let config = preset(preset_name).unwrap();
    let (model, params) = BridgeVla::random(&config, 5, &device, true).unwrap();
    let b = batch(&model, batch_size, &device);
    let vars = params.trainable.iter().map(|(_, v)| v.clone()).collect();
    let mut opt = AdamW::new(
        vars,
        ParamsAdamW {
            lr,
            weight_decay: 0.0,
            ..Default::default()
        },
    )
    .unwrap();
    let first = loss(&model, &b).total.to_scalar::<f32>().unwrap();
    let mut last = first;
    for _ in 0..steps {
        let l = loss(&model, &b);
        last = l.total.to_scalar::<f32>().unwrap();
        opt.backward_step(&l.total).unwrap();
    }
    // The heatmap term cannot reach zero (soft targets have entropy), so compare the
    // reducible part: the loss minus the targets' mean entropy per map.
    let t: Vec<f32> = b.targets.flatten_all().unwrap().to_vec1().unwrap();
    let maps = (batch_size * 3) as f32;
    let entropy: f32 = -t
        .iter()
        .filter(|&&p| p > 0.0)
        .map(|&p| p * p.ln())
        .sum::<f32>()
        / maps;
    (first, last, 1.0 - (last - entropy) / (first - entropy))
}

#[test]
fn a_single_batch_can_be_overfitted() {
    let (first, last, reduction) = overfit("tiny", 4, 150, 3e-3);
    assert!(
        reduction > 0.9,
        "loss {first} -> {last}: only {reduction:.2} of it gone"
    );
}

/// The small preset (minutes in release: `cargo test --release -p bridgevla-model --test
/// training -- --ignored`).
#[test]
#[ignore]
fn the_small_preset_overfits_a_batch() {
    let (first, last, reduction) = overfit("small", 2, 200, 1e-3);
    println!(
        "small preset: loss {first} -> {last}, {:.1}% of the reducible loss gone",
        reduction * 100.0
    );
    assert!(
        reduction > 0.9,
        "loss {first} -> {last}: only {reduction:.2} of it gone"
    );
}

#[test]
fn checkpoints_round_trip() {
    let device = Device::Cpu;
    let config = preset("tiny").unwrap();
    let (model, params) = BridgeVla::random(&config, 9, &device, false).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("checkpoint");
    model.save(&params, &dir).unwrap();
    let (back, _) = BridgeVla::from_dir(&dir, &device, false, 0).unwrap();
    let b = batch(&model, 2, &device);
    let heatmaps = |m: &BridgeVla| {
        m.pass(&b.pixels, &b.prompts)
            .unwrap()
            .heatmaps()
            .unwrap()
            .clone()
    };
    let (a, c) = (heatmaps(&model), heatmaps(&back));
    let diff = bridgevla_model::max_abs_diff(&a, &c).unwrap();
    assert_eq!(diff, 0.0);
}
