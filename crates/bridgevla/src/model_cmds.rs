//! `bridgevla preset` and `bridgevla vlm-hidden`: model configurations and a check of
//! any checkpoint's backbone against another implementation.

use anyhow::{Context, Result, bail};
use bridgevla_model::{BridgeVla, PaliGemma, Precision, PromptTokenizer, preset};
use candle_core::Tensor;
use std::collections::HashMap;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct PresetArgs {
    /// Preset name: paligemma-3b-pt-224, small or tiny.
    name: String,
    /// Output folder for config.json (and tokenizer.json for small presets).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Also write the weights, random, as a checkpoint of the real size in Google's
    /// original layout (sharded safetensors with an index) and a stand-in tokenizer: what
    /// the real model costs to load and run, without its weights.
    #[arg(long)]
    random_weights: bool,
    /// The weights' type in the files.
    #[arg(long, default_value_t = Precision::default(), value_name = "f32|bf16", requires = "random_weights")]
    dtype: Precision,
    /// Seed of the random weights.
    #[arg(long, default_value_t = 0, requires = "random_weights")]
    seed: u64,
}

/// Shards of at most this many bytes (Google's 3B checkpoint comes in three).
const SHARD_BYTES: usize = 2 << 30;

pub fn run_preset(args: &PresetArgs) -> Result<()> {
    if args.random_weights {
        let dtype = args.dtype.dtype();
        let started = std::time::Instant::now();
        println!(
            "writing {} with random {} weights into {} ...",
            args.name,
            args.dtype,
            args.out.display()
        );
        let written =
            preset::write_random_checkpoint(&args.name, &args.out, dtype, args.seed, SHARD_BYTES)?;
        let bytes: u64 = written
            .iter()
            .filter_map(|p| std::fs::metadata(p).ok())
            .map(|m| m.len())
            .sum();
        println!(
            "wrote {} files, {:.2} GB, in {:.0} s",
            written.len(),
            bytes as f64 / 1e9,
            started.elapsed().as_secs_f64()
        );
        return Ok(());
    }
    let written = preset::write_preset(&args.name, &args.out)?;
    for path in &written {
        println!("wrote {}", path.display());
    }
    if written.len() == 1 {
        println!("(this preset uses the tokenizer.json that comes with its checkpoint)");
    }
    Ok(())
}

#[derive(Debug, clap::Args)]
pub struct VlmHiddenArgs {
    #[command(flatten)]
    precision: crate::device::DtypeArgs,
    #[command(flatten)]
    device: crate::device::DeviceArgs,
    /// Checkpoint folder (config.json, model.safetensors or shards + index, tokenizer.json),
    /// or a run folder that `train` wrote (its action heads are left aside).
    #[arg(long, value_name = "DIR")]
    model: PathBuf,
    /// Comma-separated images, one per view, each of the model's image size.
    #[arg(
        long,
        value_name = "A.png,B.png,C.png",
        value_delimiter = ',',
        required = true
    )]
    images: Vec<PathBuf>,
    /// The instruction.
    #[arg(long)]
    prompt: String,
    /// Output safetensors file; key `hidden`, shape [1, seq, width].
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
}

pub fn run_vlm_hidden(args: &VlmHiddenArgs) -> Result<()> {
    let device = args.device.open()?;
    if args.images.len() != BridgeVla::VIEWS {
        bail!(
            "--images takes {} images (top, front, right views), got {}",
            BridgeVla::VIEWS,
            args.images.len()
        );
    }
    let dir = bridgevla_train::train::resolve_checkpoint(&args.model);
    let (model, _) = PaliGemma::from_dir_as(&dir, &device, args.precision.dtype())
        .with_context(|| format!("cannot load the backbone of {}", dir.display()))?;
    let size = model.config().vision.image_size;
    let mut views = Vec::new();
    for path in &args.images {
        let img = image::open(path)
            .with_context(|| format!("cannot read image {}", path.display()))?
            .to_rgb8();
        if img.dimensions() != (size as u32, size as u32) {
            bail!(
                "{} is {}x{}, the model takes {size}x{size} images",
                path.display(),
                img.width(),
                img.height()
            );
        }
        let rgb: Vec<[u8; 3]> = img.pixels().map(|p| p.0).collect();
        views.push(PaliGemma::pixels_from_rgb(&rgb, size, &device)?);
    }
    let pixels = Tensor::stack(&views, 0)?.unsqueeze(0)?;
    let tokenizer = PromptTokenizer::from_file(&dir.join("tokenizer.json"), model.config())?;
    let prompt = tokenizer.encode(&args.prompt)?;
    // Written in f32 whatever the backbone's type, for comparing implementations.
    let hidden = model
        .forward(&pixels, &[prompt])?
        .to_dtype(candle_core::DType::F32)?;
    let map: HashMap<String, Tensor> = [("hidden".to_string(), hidden.clone())].into();
    candle_core::safetensors::save(&map, &args.out)
        .with_context(|| format!("cannot write {}", args.out.display()))?;
    println!("wrote {} (hidden {:?})", args.out.display(), hidden.dims());
    Ok(())
}
