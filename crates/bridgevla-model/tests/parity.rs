//! The backbone against Hugging Face transformers: the fixture in `fixtures/tiny-paligemma`
//! was made by `scripts/make_parity_fixture.py` (a random tiny PaliGemma, three images,
//! a prompt, and transformers' last hidden state for them).

use bridgevla_model::{PaliGemma, PromptTokenizer};
use candle_core::{Device, Tensor};
use std::path::PathBuf;

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny-paligemma")
}

fn load_views(size: usize, device: &Device) -> Tensor {
    let views: Vec<Tensor> = (0..3)
        .map(|i| {
            let img = image::open(fixture().join(format!("view{i}.png")))
                .unwrap()
                .to_rgb8();
            let rgb: Vec<[u8; 3]> = img.pixels().map(|p| p.0).collect();
            PaliGemma::pixels_from_rgb(&rgb, size, device).unwrap()
        })
        .collect();
    Tensor::stack(&views, 0).unwrap().unsqueeze(0).unwrap()
}

#[test]
fn hidden_states_match_transformers() {
    let device = Device::Cpu;
    let (model, params) = PaliGemma::from_dir(&fixture(), &device).unwrap();
    assert!(params.trainable.is_empty());
    let expected =
        candle_core::safetensors::load(fixture().join("expected.safetensors"), &device).unwrap();
    let want = &expected["hidden"];
    let want_ids: Vec<i64> = expected["input_ids"]
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();

    let tokenizer =
        PromptTokenizer::from_file(&fixture().join("tokenizer.json"), model.config()).unwrap();
    let prompt_text = std::fs::read_to_string(fixture().join("prompt.txt")).unwrap();
    let prompt = tokenizer.encode(&prompt_text).unwrap();
    let n_img = 3 * model.config().vision.num_patches();
    let ids: Vec<i64> = std::iter::repeat_n(model.config().image_token_index as i64, n_img)
        .chain(prompt.iter().map(|&t| t as i64))
        .collect();
    assert_eq!(ids, want_ids, "prompt assembly differs from the reference");

    let pixels = load_views(model.config().vision.image_size, &device);
    let got = model.forward(&pixels, &[prompt]).unwrap();
    assert_eq!(got.dims(), want.dims());
    let (_, seq, _) = got.dims3().unwrap();
    let mut worst = 0f32;
    for pos in 0..seq {
        let a = got.get(0).unwrap().get(pos).unwrap();
        let b = want.get(0).unwrap().get(pos).unwrap();
        let diff: f32 = (&a - &b)
            .unwrap()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar()
            .unwrap();
        let norm: f32 = b.sqr().unwrap().sum_all().unwrap().to_scalar().unwrap();
        worst = worst.max((diff / norm).sqrt());
    }
    assert!(
        worst <= 1e-4,
        "largest relative error over positions: {worst:e}"
    );
}

#[test]
fn padded_prompts_do_not_change_the_unpadded_sample() {
    let device = Device::Cpu;
    let (model, _) = PaliGemma::from_dir(&fixture(), &device).unwrap();
    let tokenizer =
        PromptTokenizer::from_file(&fixture().join("tokenizer.json"), model.config()).unwrap();
    let long = tokenizer
        .encode("put the red block in the green plate")
        .unwrap();
    let short = tokenizer.encode("open the drawer").unwrap();
    let pixels = load_views(model.config().vision.image_size, &device);
    let both = Tensor::cat(&[&pixels, &pixels], 0).unwrap();
    let batch = model
        .forward(&both, &[long.clone(), short.clone()])
        .unwrap();
    let alone = model.forward(&pixels, &[short]).unwrap();
    let n = alone.dim(1).unwrap();
    let a = batch.get(1).unwrap().narrow(0, 0, n).unwrap();
    let diff = bridgevla_model::max_abs_diff(&a, &alone.get(0).unwrap()).unwrap();
    assert!(diff < 1e-4, "padding leaked into attention: {diff}");
}

#[test]
fn bad_checkpoints_are_errors_naming_the_problem() {
    let device = Device::Cpu;
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().to_path_buf();
    for f in ["config.json", "tokenizer.json"] {
        std::fs::copy(fixture().join(f), dir.join(f)).unwrap();
    }
    // Truncated weights.
    let bytes = std::fs::read(fixture().join("model.safetensors")).unwrap();
    std::fs::write(dir.join("model.safetensors"), &bytes[..bytes.len() / 2]).unwrap();
    let e = PaliGemma::from_dir(&dir, &device).unwrap_err().to_string();
    assert!(
        e.contains("model.safetensors") && e.contains("truncated"),
        "{e}"
    );
    // A mis-shaped tensor.
    let mut tensors =
        candle_core::safetensors::load(fixture().join("model.safetensors"), &device).unwrap();
    tensors.insert(
        "multi_modal_projector.linear.bias".into(),
        Tensor::zeros(7, candle_core::DType::F32, &device).unwrap(),
    );
    tensors.insert(
        "extra.weight".into(),
        Tensor::zeros(1, candle_core::DType::F32, &device).unwrap(),
    );
    candle_core::safetensors::save(&tensors, dir.join("model.safetensors")).unwrap();
    let e = PaliGemma::from_dir(&dir, &device).unwrap_err().to_string();
    assert!(
        e.contains("multi_modal_projector.linear.bias") && e.contains("[7]") && e.contains("[32]"),
        "{e}"
    );
    // An unknown tensor.
    tensors.insert(
        "multi_modal_projector.linear.bias".into(),
        Tensor::zeros(32, candle_core::DType::F32, &device).unwrap(),
    );
    candle_core::safetensors::save(&tensors, dir.join("model.safetensors")).unwrap();
    let e = PaliGemma::from_dir(&dir, &device).unwrap_err().to_string();
    assert!(e.contains("extra.weight"), "{e}");
    // A missing tensor.
    tensors.remove("extra.weight");
    tensors.remove("language_model.model.norm.weight");
    candle_core::safetensors::save(&tensors, dir.join("model.safetensors")).unwrap();
    let e = PaliGemma::from_dir(&dir, &device).unwrap_err().to_string();
    assert!(
        e.contains("language_model.model.norm.weight") && e.contains("missing"),
        "{e}"
    );
}

#[test]
fn sharded_bf16_checkpoint_in_the_original_layout_loads() {
    // The original google/paligemma-3b-pt-224 files: bf16, two shards with an index,
    // `vision_tower.vision_model.*` names.
    let device = Device::Cpu;
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().to_path_buf();
    for f in ["config.json", "tokenizer.json"] {
        std::fs::copy(fixture().join(f), dir.join(f)).unwrap();
    }
    let tensors =
        candle_core::safetensors::load(fixture().join("model.safetensors"), &device).unwrap();
    let mut shards = [
        std::collections::HashMap::new(),
        std::collections::HashMap::new(),
    ];
    let mut index = serde_json::Map::new();
    for (i, (name, t)) in tensors.into_iter().enumerate() {
        let name = name.replacen("vision_tower.", "vision_tower.vision_model.", 1);
        let file = format!("model-0000{}-of-00002.safetensors", i % 2 + 1);
        index.insert(name.clone(), serde_json::Value::String(file));
        shards[i % 2].insert(name, t.to_dtype(candle_core::DType::BF16).unwrap());
    }
    for (i, shard) in shards.iter().enumerate() {
        candle_core::safetensors::save(
            shard,
            dir.join(format!("model-0000{}-of-00002.safetensors", i + 1)),
        )
        .unwrap();
    }
    let json = serde_json::json!({"metadata": {}, "weight_map": index});
    std::fs::write(dir.join("model.safetensors.index.json"), json.to_string()).unwrap();

    let (model, _) = PaliGemma::from_dir(&dir, &device).unwrap();
    let (reference, _) = PaliGemma::from_dir(&fixture(), &device).unwrap();
    let tokenizer =
        PromptTokenizer::from_file(&fixture().join("tokenizer.json"), model.config()).unwrap();
    let prompt = tokenizer.encode("open the drawer").unwrap();
    let pixels = load_views(model.config().vision.image_size, &device);
    let a = model
        .forward(&pixels, std::slice::from_ref(&prompt))
        .unwrap();
    let b = reference.forward(&pixels, &[prompt]).unwrap();
    // bf16 keeps ~3 significant digits.
    let rel: f32 = ((&a - &b)
        .unwrap()
        .sqr()
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
        / b.sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap())
    .sqrt();
    assert!(rel < 0.05, "bf16 copy differs by {rel}");
}

/// The backbone in bf16 (the GPU configuration) against f32 on the fixture: the last
/// hidden state within 3e-2 and BridgeVLA's heatmap logits (heads in f32) within 6e-2 relative (L2
/// over all elements; bf16 keeps 8 significant bits, so rounding the weights alone moves
/// each layer's output by about 0.4 %).
#[test]
fn the_backbone_in_bf16_stays_near_f32() {
    use bridgevla_model::{BridgeVla, Translation};
    use candle_core::DType;
    let device = Device::Cpu;
    let load = |dtype| {
        BridgeVla::from_dir_as(&fixture(), &device, false, 0, dtype)
            .unwrap()
            .0
    };
    let (full, half) = (load(DType::F32), load(DType::BF16));
    assert_eq!(half.backbone().dtype(), DType::BF16);
    let tokenizer =
        PromptTokenizer::from_file(&fixture().join("tokenizer.json"), full.config()).unwrap();
    let prompt = tokenizer.encode("open the drawer").unwrap();
    let pixels = load_views(full.config().vision.image_size, &device);
    let relative = |a: &Tensor, b: &Tensor| bridgevla_model::relative_l2(a, b).unwrap();
    let a = full
        .backbone()
        .forward(&pixels, std::slice::from_ref(&prompt))
        .unwrap();
    let b = half
        .backbone()
        .forward(&pixels, std::slice::from_ref(&prompt))
        .unwrap();
    assert_eq!(b.dtype(), DType::BF16);
    let hidden = relative(&a, &b);
    assert!(hidden < 3e-2, "last hidden state: {hidden}");
    let maps = |m: &BridgeVla| match m
        .pass(&pixels, std::slice::from_ref(&prompt))
        .unwrap()
        .translation
    {
        Translation::Heatmaps(h) => h,
        Translation::Position(_) => panic!("the fixture's heads are heatmaps"),
    };
    let heat = relative(&maps(&full), &maps(&half));
    assert!(heat < 6e-2, "heatmap logits: {heat}");
    eprintln!("bf16 against f32: last hidden state {hidden:.5}, heatmap logits {heat:.5}");
}

/// Training in bf16 is mixed precision: the frozen parts (here the vision tower and the
/// embeddings, as the paper freezes them) are bf16, every trained tensor is an f32 master
/// weight, and the gradients are those of f32 arithmetic on the same (bf16-rounded)
/// frozen weights within 2e-2 relative L2 (rounding the weights alone moves them 5 % on
/// this random fixture, where the gradients nearly cancel).
#[test]
fn mixed_precision_trains_f32_master_weights_beside_a_frozen_bf16_tower() {
    use bridgevla_model::weights::{LoadedParams, is_backbone};
    use bridgevla_model::{BridgeVla, PaliGemmaConfig, Translation, Weights};
    use candle_core::DType;
    let device = Device::Cpu;
    let mut config = PaliGemmaConfig::from_file(&fixture().join("config.json")).unwrap();
    config.bridgevla.freeze_vision = true;
    config.bridgevla.freeze_embeddings = true;
    let trained = BridgeVla::trainable(&config);
    let load = |w: Weights| {
        let mut w = w.with_trainable(BridgeVla::trainable(&config));
        let model = BridgeVla::load(&mut w, &config, 0).unwrap();
        (model, w.finish().unwrap())
    };
    let file = || Weights::from_dir(&fixture(), &device).unwrap();
    let (mixed, mixed_params) = load(file().with_backbone_dtype(DType::BF16));
    for (name, t) in &mixed_params.all {
        let want = match is_backbone(name) && !trained(name) {
            true => DType::BF16,
            false => DType::F32,
        };
        assert_eq!(t.dtype(), want, "{name}");
    }
    let frozen = mixed_params
        .all
        .iter()
        .filter(|(_, t)| t.dtype() == DType::BF16);
    assert!(frozen.count() > 10, "the vision tower is frozen");
    assert!(
        mixed_params
            .trainable
            .iter()
            .all(|(_, v)| v.dtype() == DType::F32)
    );
    // f32 arithmetic on the frozen weights rounded as the mixed run holds them.
    let rounded: std::collections::HashMap<String, Tensor> =
        candle_core::safetensors::load(fixture().join("model.safetensors"), &device)
            .unwrap()
            .into_iter()
            .map(|(name, t)| match is_backbone(&name) && !trained(&name) {
                true => (
                    name,
                    t.to_dtype(DType::BF16)
                        .unwrap()
                        .to_dtype(DType::F32)
                        .unwrap(),
                ),
                false => (name, t),
            })
            .collect();
    let (exact, exact_params) = load(Weights::from_tensors(fixture(), rounded, &device));
    let (full, full_params) = load(file());
    let tokenizer =
        PromptTokenizer::from_file(&fixture().join("tokenizer.json"), full.config()).unwrap();
    let prompt = tokenizer.encode("open the drawer").unwrap();
    let pixels = load_views(full.config().vision.image_size, &device);
    // The heatmap loss against a target at each view's centre reaches the backbone and
    // the heatmap head: every trained tensor it reaches, flattened into one vector.
    let gradients = |m: &BridgeVla, params: &LoadedParams| -> (Vec<String>, Tensor) {
        let Translation::Heatmaps(maps) = m
            .pass(&pixels, std::slice::from_ref(&prompt))
            .unwrap()
            .translation
        else {
            panic!("the fixture's heads are heatmaps")
        };
        let (_, v, h, w) = maps.dims4().unwrap();
        let mut target = vec![0f32; v * h * w];
        for view in 0..v {
            target[view * h * w + (h / 2) * w + w / 2] = 1.0;
        }
        let target = Tensor::from_vec(target, maps.dims(), &device).unwrap();
        let loss = bridgevla_model::loss::heatmap_loss(&maps, &target).unwrap();
        let store = loss.backward().unwrap();
        let (names, flat): (Vec<String>, Vec<Tensor>) = params
            .trainable
            .iter()
            .filter_map(|(name, v)| Some((name.clone(), store.get(v)?.flatten_all().unwrap())))
            .unzip();
        (names, Tensor::cat(&flat, 0).unwrap())
    };
    let (names, mixed_grads) = gradients(&mixed, &mixed_params);
    let (exact_names, exact_grads) = gradients(&exact, &exact_params);
    assert_eq!(names, exact_names, "the same tensors get gradients");
    assert!(names.iter().any(|n| n.starts_with("language_model.")));
    let rel = bridgevla_model::relative_l2(&exact_grads, &mixed_grads).unwrap();
    let to_f32 =
        bridgevla_model::relative_l2(&gradients(&full, &full_params).1, &mixed_grads).unwrap();
    eprintln!(
        "mixed precision gradients: {rel:.5} from f32 arithmetic, {to_f32:.5} from f32 weights"
    );
    assert!(rel < 2e-2, "gradients: {rel}");
}
