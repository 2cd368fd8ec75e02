//! A synthetic training batch shared by the training tests and the model benchmark.

use bridgevla_geom::{Heatmap, PixelCoord};
use bridgevla_model::BridgeVla;
use bridgevla_model::PromptTokenizer;
use bridgevla_model::loss::{ActionTargets, Losses, bridgevla_loss, heatmap_loss};
use bridgevla_model::tokenizer::instruction_tokenizer;
use candle_core::{Device, Tensor};

/// Random views, prompts, Gaussian heatmap targets and action labels for `b` samples.
pub struct Batch {
    pub pixels: Tensor,
    pub prompts: Vec<Vec<u32>>,
    pub targets: Tensor,
    pub points: Vec<Vec<PixelCoord>>,
    pub actions: ActionTargets,
}

/// A deterministic batch (pixels are random).
pub fn batch(model: &BridgeVla, b: usize, device: &Device) -> Batch {
    let c = model.config();
    let size = c.vision.image_size;
    let pixels = Tensor::randn(0f32, 0.5, (b, 3, 3, size, size), device).unwrap();
    let tok = PromptTokenizer::new(instruction_tokenizer().unwrap(), c);
    let words = [
        "put the red block in the green plate",
        "open the top drawer",
        "push the red button",
    ];
    let prompts = (0..b).map(|i| tok.encode(words[i % 3]).unwrap()).collect();
    let mut maps = Vec::new();
    let mut points = Vec::new();
    for i in 0..b {
        let mut per = Vec::new();
        for v in 0..3 {
            let p = PixelCoord {
                u: ((i * 7 + v * 5) % size) as f32 + 0.5,
                v: ((i * 3 + v * 11) % size) as f32 + 0.5,
            };
            maps.extend(Heatmap::gaussian(size, p, 1.5).unwrap().into_values());
            per.push(p);
        }
        points.push(per);
    }
    let targets = Tensor::from_vec(maps, (b, 3, size, size), device).unwrap();
    let actions = ActionTargets {
        rotation: (0..b)
            .map(|i| [i % 72, (i * 5) % 72, (i * 11) % 72])
            .collect(),
        gripper: (0..b).map(|i| (i % 2) as u32).collect(),
        collision: (0..b).map(|i| ((i / 2) % 2) as u32).collect(),
    };
    Batch {
        pixels,
        prompts,
        targets,
        points,
        actions,
    }
}

/// One pass, the heatmap loss and the action heads: the BridgeVLA loss.
pub fn loss(model: &BridgeVla, b: &Batch) -> Losses {
    let out = model.pass(&b.pixels, &b.prompts).unwrap();
    let hm = heatmap_loss(out.heatmaps().unwrap(), &b.targets).unwrap();
    let actions = model
        .actions(&out.tokens, &b.points, Some(&b.actions.rotation), true)
        .unwrap();
    bridgevla_loss(hm, &actions, &b.actions).unwrap()
}
