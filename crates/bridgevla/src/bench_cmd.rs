//! `bridgevla bench`: measured numbers a user can reproduce.

use anyhow::{Context, Result};
use bridgevla_model::tokenizer::instruction_tokenizer;
use bridgevla_model::{BridgeVla, PromptTokenizer, RobotState, preset};
use bridgevla_sim::Env;
use bridgevla_train::Policy;
use bridgevla_train::inputs::{Batch, Inputs, Preparer};
use bridgevla_train::optim::AdamW;
use bridgevla_train::samples::{Sample, Target};
use bridgevla_train::train::{Learner, TrainConfig};
use candle_core::{DType, Device, Tensor};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    #[command(flatten)]
    precision: crate::device::DtypeArgs,
    #[command(flatten)]
    device: crate::device::DeviceArgs,
    /// A run or checkpoint folder (with `--training`, the weights the steps start from, of
    /// `--preset`'s architecture); without it a randomly initialised `--preset` (same cost).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    #[arg(long, default_value = "small")]
    preset: String,
    /// Timed calls (after 3 warm-up calls).
    #[arg(long, default_value_t = 100, value_parser = crate::positive)]
    calls: usize,
    /// Task whose first observation is used.
    #[arg(long, default_value = "open_drawer")]
    task: String,
    /// Also write the results here (latency: `{"median_s", "p99_s", "calls", ...}`;
    /// training: `{"preset", "batch", "backbone_forward_ms", "backbone_train_step_ms",
    /// "full_train_step_ms"}`).
    #[arg(long, value_name = "FILE.json")]
    json: Option<PathBuf>,
    /// Time training instead of inference: the backbone's forward pass, a backbone-only
    /// training step and the full two-pass training step (medians of `--calls`).
    #[arg(long)]
    training: bool,
    /// Samples per training batch (`--training`).
    #[arg(long, default_value_t = 8, value_parser = crate::positive)]
    batch: usize,
    /// Compare `--device` with the CPU on `--checkpoint` instead: the last hidden state,
    /// the heatmap logits and one training step's gradients, all in `--dtype`; fails
    /// beyond 1e-4 relative in f32, 1e-2 in bf16.
    #[arg(long, requires = "checkpoint", conflicts_with_all = ["training", "serve"])]
    parity: bool,
    /// Load the robot server instead: one client, then `--clients` connections on
    /// loopback, without and with batching (`--max-batch`), `--seconds` each.
    #[arg(long, conflicts_with = "training")]
    serve: bool,
    /// Concurrent clients (`--serve`).
    #[arg(long, default_value_t = 8, value_parser = crate::positive)]
    clients: usize,
    /// Seconds per load run (`--serve`).
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// The batched run's largest batch (`--serve`).
    #[arg(long, default_value_t = 8, value_parser = crate::positive)]
    max_batch: usize,
}

/// Median of `calls` timed runs of `f` (after one warm-up run), in milliseconds.
fn median_ms(calls: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let mut times = Vec::with_capacity(calls);
    for _ in 0..calls.max(1) {
        let start = Instant::now();
        f()?;
        times.push(start.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    Ok(times[times.len() / 2])
}

/// A training batch of `batch` copies of the task's first observation, each with its
/// own augmentation, through the training data path (fused cloud, augmentation, both
/// passes' views).
fn first_observation_batch(task: &str, batch: usize, prep: &Preparer) -> Result<Batch> {
    let env = Env::new(task, 0, 0, 128)?;
    let observation = env.observe();
    let instruction = env.instructions().into_iter().next().unwrap_or_default();
    let mut cloud = bridgevla_data::fused_cloud(&observation.cameras)?;
    cloud.crop(&prep.bounds);
    let target = env
        .expert_actions()
        .first()
        .copied()
        .context("the task's expert has no action")?;
    let sample = Sample {
        cloud,
        instruction,
        state: RobotState::at(observation.gripper_open, 0),
        target: Target {
            pose: target.pose,
            gripper_open: target.gripper_open,
            ignore_collisions: target.ignore_collisions,
        },
    };
    let augmentation = TrainConfig::default().augmentation();
    let items = (0..batch)
        .map(|i| Inputs::training(prep, &sample, &augmentation, i as u64))
        .collect::<bridgevla_train::Result<Vec<_>>>()?;
    Ok(Batch::stack(&items)?)
}

/// The medians of [`run_training_bench`], in the PyTorch peer's schema.
struct TrainingTimes {
    backbone_forward_ms: f64,
    backbone_train_step_ms: f64,
    full_train_step_ms: f64,
    optimizer_update_ms: f64,
}

/// Backbone only: forward, a loss on its last hidden state, backward, AdamW.
fn backbone_step_ms(
    learner: &Learner,
    cfg: &TrainConfig,
    batch: &Batch,
    calls: usize,
) -> Result<f64> {
    let backbone_vars: Vec<_> = learner
        .params
        .trainable
        .iter()
        .filter(|(name, _)| !name.starts_with("bridgevla."))
        .cloned()
        .collect();
    let mut opt = AdamW::new(backbone_vars, cfg.weight_decay)?;
    median_ms(calls, || {
        let hidden = learner
            .model
            .backbone()
            .forward(&batch.pixels[0], &batch.prompts)?;
        let grads = hidden.sqr()?.mean_all()?.backward()?;
        opt.update(&grads, cfg.lr, 1.0)?;
        Ok(())
    })
}

/// The optimiser alone: gradient norm and AdamW over every trainable parameter, on
/// gradients of a cheap loss (their values do not change the cost).
fn optimizer_ms(learner: &Learner, cfg: &TrainConfig, calls: usize) -> Result<f64> {
    let trainable = learner.params.trainable.clone();
    let device = trainable
        .first()
        .map_or(Device::Cpu, |(_, var)| var.device().clone());
    let mut total = Tensor::zeros((), DType::F32, &device)?;
    for (_, var) in &trainable {
        total = (total + var.as_tensor().sqr()?.sum_all()?)?;
    }
    let grads = total.backward()?;
    let mut opt = AdamW::new(trainable, cfg.weight_decay)?;
    median_ms(calls, || {
        let norm = opt.grad_norm(&grads)?;
        opt.update(&grads, cfg.lr, 1.0 / norm.max(1.0) as f64)?;
        Ok(())
    })
}

/// Training-step timings on real inputs: the benchmark's first observation of `--task`
/// through the training data path, from `--checkpoint`'s weights (the preset's
/// vocabulary and freezing: the 3B one's random-weights checkpoint) or random ones.
fn run_training_bench(args: &BenchArgs) -> Result<()> {
    let device = args.device.open()?;
    let data = PathBuf::from("(synthetic)");
    let mut cfg = TrainConfig::new(data, vec![args.task.clone()], &args.preset);
    cfg.batch = args.batch;
    cfg.dtype = args.precision.dtype;
    cfg.init = args.checkpoint.clone();
    let mut learner = Learner::new(&cfg, &device)?;
    let prep = Preparer::new(learner.model.config(), learner.tokenizer.clone(), &device)?;
    let batch = first_observation_batch(&args.task, args.batch, &prep)?;
    let calls = args.calls;
    let model = learner.model.clone();
    let backbone_forward_ms = median_ms(calls, || {
        model.backbone().forward(&batch.pixels[0], &batch.prompts)?;
        Ok(())
    })?;
    let backbone_train_step_ms = backbone_step_ms(&learner, &cfg, &batch, calls)?;
    let full_train_step_ms = median_ms(calls, || {
        learner.step_on(&cfg, &batch)?;
        Ok(())
    })?;
    let optimizer_update_ms = optimizer_ms(&learner, &cfg, calls)?;
    let times = TrainingTimes {
        backbone_forward_ms,
        backbone_train_step_ms,
        full_train_step_ms,
        optimizer_update_ms,
    };
    report_training(args, &times)
}

/// Prints the table and writes the JSON of `bench --training`.
fn report_training(args: &BenchArgs, t: &TrainingTimes) -> Result<()> {
    let calls = args.calls;
    println!(
        "training, preset {}, batch {} (two-pass samples), median of {calls}:",
        args.preset, args.batch
    );
    println!(
        "  backbone forward          {:9.1} ms",
        t.backbone_forward_ms
    );
    println!(
        "  backbone train step       {:9.1} ms",
        t.backbone_train_step_ms
    );
    println!(
        "  full two-pass train step  {:9.1} ms",
        t.full_train_step_ms
    );
    println!(
        "  AdamW + norm alone        {:9.1} ms",
        t.optimizer_update_ms
    );
    if let Some(path) = &args.json {
        let json = serde_json::json!({
            "preset": args.preset,
            "batch": args.batch,
            "dtype": args.precision.dtype,
            "device": args.device.device.to_string(),
            "backbone_forward_ms": t.backbone_forward_ms,
            "backbone_train_step_ms": t.backbone_train_step_ms,
            "full_train_step_ms": t.full_train_step_ms,
            "optimizer_update_ms": t.optimizer_update_ms,
            "calls": calls,
            "threads": std::thread::available_parallelism().map_or(1, |n| n.get()),
        });
        crate::write_json(path, &json)?;
    }
    Ok(())
}

/// `--device` against the CPU on `--checkpoint` ([`bridgevla_model::parity`]).
fn run_parity(args: &BenchArgs) -> Result<()> {
    use bridgevla_model::parity::{differences, outputs, tolerance};
    let dir = args
        .checkpoint
        .as_deref()
        .context("--parity needs --checkpoint")?;
    let dir = bridgevla_train::run::resolve_checkpoint(dir);
    let (device, dtype) = (args.device.open()?, args.precision.dtype());
    let cpu = outputs(&dir, &Device::Cpu, dtype)?;
    let other = outputs(&dir, &device, dtype)?;
    let d = differences(&cpu, &other)?;
    let limit = tolerance(dtype);
    println!(
        "parity {} {} against the CPU (relative L2, limit {limit:e}): last hidden state \
         {:.3e}, heatmap logits {:.3e}, gradients {:.3e}",
        args.device.device, args.precision.dtype, d[0], d[1], d[2]
    );
    if let Some(path) = &args.json {
        let json = serde_json::json!({
            "device": args.device.device.to_string(),
            "dtype": args.precision.dtype,
            "hidden": d[0], "heatmaps": d[1], "gradients": d[2], "limit": limit,
        });
        crate::write_json(path, &json)?;
    }
    if d.iter().any(|&x| x.is_nan() || x > limit) {
        anyhow::bail!(
            "{} differs from the CPU beyond {limit:e}",
            args.device.device
        );
    }
    Ok(())
}

/// The checkpoint's policy, or the preset's with random weights (the same cost).
fn bench_policy(args: &BenchArgs) -> Result<Policy> {
    let device = args.device.open()?;
    let dtype = args.precision.dtype();
    Ok(match &args.checkpoint {
        Some(dir) => crate::train_cmds::load_policy(dir, &device, dtype)?,
        None if dtype != candle_core::DType::F32 => anyhow::bail!(
            "--dtype {} needs --checkpoint (`bridgevla preset NAME --random-weights --out DIR` writes one)",
            args.precision.dtype
        ),
        None => {
            let config = preset::preset(&args.preset)?;
            let (model, _) = BridgeVla::random(&config, 0, &device, false)?;
            let tokenizer = PromptTokenizer::new(instruction_tokenizer()?, &config);
            Policy::new(model, tokenizer, &device)?
        }
    })
}

/// The server under load, batching off and on; the second's throughput against the first's.
fn run_serve_bench(args: &BenchArgs) -> Result<()> {
    if !(args.seconds.is_finite() && args.seconds > 0.0 && args.seconds <= 3600.0) {
        anyhow::bail!("--seconds must be in (0, 3600], got {}", args.seconds);
    }
    let observation = crate::bench_serve::observation(&args.task)?;
    let mut runs = Vec::new();
    // One client alone, then --clients without and with batching.
    for (clients, max_batch) in [(1, 1), (args.clients, 1), (args.clients, args.max_batch)] {
        let policy = bench_policy(args)?;
        let r = crate::bench_serve::load(policy, &observation, clients, args.seconds, max_batch)?;
        println!(
            "max_batch {:>2}: {} clients, {} requests in {:.1} s = {:.2}/s, p50 {:.1} ms, p99 {:.1} ms, {} failed, {} busy",
            r.max_batch,
            r.clients,
            r.requests,
            r.seconds,
            r.throughput_per_s,
            r.p50_ms,
            r.p99_ms,
            r.failed,
            r.busy
        );
        if let (Some(cores), Some(cpu)) = (r.cores_busy, r.cpu_ms_per_request) {
            println!("              {cores:.2} cores busy, {cpu:.1} CPU-ms per request");
        }
        runs.push(r);
    }
    let peak = crate::bench_serve::peak_rss_mib();
    if let Some(mib) = peak {
        println!("peak memory (server and clients, one process): {mib:.0} MiB");
    }
    let (alone, batched) = (&runs[0], &runs[2]);
    println!(
        "{} clients with batching: {:.2}x one client's throughput (without: {:.2}x); p99 {:.2}x one client's median",
        batched.clients,
        batched.throughput_per_s / alone.throughput_per_s.max(1e-9),
        runs[1].throughput_per_s / alone.throughput_per_s.max(1e-9),
        batched.p99_ms / alone.p50_ms
    );
    if let Some(path) = &args.json {
        crate::write_json(
            path,
            &serde_json::json!({"runs": runs, "peak_rss_mib": peak}),
        )?;
    }
    Ok(())
}

/// End-to-end inference latency: observation (4 RGB-D cameras) -> fused cloud ->
/// views -> pass 1 -> zoom -> pass 2 -> action.
pub fn run_bench(args: &BenchArgs) -> Result<()> {
    if args.parity {
        return run_parity(args);
    }
    if args.training {
        return run_training_bench(args);
    }
    if args.serve {
        return run_serve_bench(args);
    }
    let policy = bench_policy(args)?;
    let env = Env::new(&args.task, 0, 0, 128)?;
    let observation = env.observe();
    let instruction = env.instructions().into_iter().next().unwrap_or_default();
    let state = RobotState::at(observation.gripper_open, 0);
    for _ in 0..3 {
        policy.act(&observation.cameras, &instruction, state)?;
    }
    let mut times = Vec::with_capacity(args.calls);
    for _ in 0..args.calls.max(1) {
        let start = Instant::now();
        policy.act(&observation.cameras, &instruction, state)?;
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
    let kernels = bridgevla_geom::cpu::KernelPath::current().name();
    println!(
        "inference latency, {model}, observation -> action (both passes), {} calls, {kernels} kernels: median {:.1} ms, p99 {:.1} ms",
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
            "kernels": kernels,
        });
        crate::write_json(path, &json)?;
    }
    Ok(())
}
