//! `bridgevla bench`: measured numbers a user can reproduce.

use anyhow::{Context, Result};
use bridgevla_model::tokenizer::byte_level_tokenizer;
use bridgevla_model::{BridgeVla, PromptTokenizer, preset};
use bridgevla_sim::Env;
use bridgevla_train::Policy;
use bridgevla_train::train::checkpoint_dir;
use candle_core::Device;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// A run or checkpoint folder; without it a randomly initialised `--preset` (same cost).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    #[arg(long, default_value = "small")]
    preset: String,
    /// Timed calls (after 3 warm-up calls).
    #[arg(long, default_value_t = 100)]
    calls: usize,
    /// Task whose first observation is used.
    #[arg(long, default_value = "open_drawer")]
    task: String,
    /// Also write `{"median_s", "p99_s", "calls", ...}` here.
    #[arg(long, value_name = "FILE.json")]
    json: Option<PathBuf>,
}

/// End-to-end inference latency: observation (4 RGB-D cameras) -> fused cloud ->
/// views -> pass 1 -> zoom -> pass 2 -> action.
pub fn run_bench(args: &BenchArgs) -> Result<()> {
    let device = Device::Cpu;
    let policy = match &args.checkpoint {
        Some(dir) => {
            let dir = if dir.join("checkpoint").is_dir() {
                checkpoint_dir(dir)
            } else {
                dir.clone()
            };
            Policy::from_checkpoint(&dir, &device)
                .with_context(|| format!("cannot load {}", dir.display()))?
        }
        None => {
            let config = preset::preset(&args.preset)?;
            let (model, _) = BridgeVla::random(&config, 0, &device, false)?;
            let tokenizer = PromptTokenizer::new(byte_level_tokenizer()?, &config);
            Policy::new(model, tokenizer, &device)?
        }
    };
    let env = Env::new(&args.task, 0, 0, 128)?;
    let observation = env.observe();
    let instruction = env.instructions().into_iter().next().unwrap_or_default();
    for _ in 0..3 {
        policy.act(&observation, &instruction)?;
    }
    let mut times = Vec::with_capacity(args.calls);
    for _ in 0..args.calls.max(1) {
        let start = Instant::now();
        policy.act(&observation, &instruction)?;
        times.push(start.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    let at = |q: f64| times[((times.len() - 1) as f64 * q).round() as usize];
    let (median, p99) = (at(0.5), at(0.99));
    let model = args
        .checkpoint
        .as_ref()
        .map_or(format!("preset {} (random weights)", args.preset), |p| {
            p.display().to_string()
        });
    println!(
        "inference latency, {model}, observation -> action (both passes), {} calls: median {:.1} ms, p99 {:.1} ms",
        times.len(),
        median * 1e3,
        p99 * 1e3
    );
    if let Some(path) = &args.json {
        let json = serde_json::json!({
            "what": "inference latency, observation -> action, both passes",
            "model": model,
            "calls": times.len(),
            "median_s": median,
            "p99_s": p99,
            "threads": std::thread::available_parallelism().map_or(1, |n| n.get()),
        });
        std::fs::write(path, serde_json::to_string_pretty(&json)? + "\n")
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}
