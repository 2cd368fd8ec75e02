//! `bridgevla`: the one command-line program of the project.

mod bench_cmd;
mod bench_serve;
mod data_cmds;
mod device;
mod model_cmds;
mod recipe_cmd;
mod render;
mod serve_cmd;
mod show_cmd;
mod sim_cmds;
mod suite_cmd;
mod train_cmds;

use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};

// candle allocates a fresh tensor per op: mimalloc is measurably faster than glibc's malloc.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `mi_option_purge_delay` in mimalloc.h's `mi_option_e` (libmimalloc-sys names no
/// constant for it).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// Keeps freed memory mapped: a training step frees and reallocates the same large
/// tensors, and mimalloc by default returns freed memory to the OS after its purge delay
/// (1000 ms in this build), so steps kept paying the kernel to zero fresh pages again
/// (docs/results.md has the measurement).
fn keep_freed_memory() {
    // SAFETY: sets a process-wide allocator option; called once at the start of main,
    // before any thread exists.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
}

/// An error and its causes on one line, each said once: errors that name a file show
/// their source in their own message and keep it as their `source()` too.
fn report(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let message = cause.to_string();
        if line.contains(&message) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&message);
    }
    line
}

/// A count of at least 1 (`--calls`, `--batch`): clap reports anything else as a usage error.
fn positive(text: &str) -> Result<usize, String> {
    match text.parse::<usize>() {
        Ok(0) => Err("must be at least 1".into()),
        Ok(n) => Ok(n),
        Err(e) => Err(e.to_string()),
    }
}

/// Writes `value` as pretty JSON (and a final newline) to `path`.
fn write_json(path: &std::path::Path, value: &impl serde::Serialize) -> anyhow::Result<()> {
    use anyhow::Context;
    let text = serde_json::to_string_pretty(value)? + "\n";
    bridgevla_geom::atomic::write(path, text.as_bytes())
        .with_context(|| format!("cannot write {}", path.display()))
}

/// BridgeVLA: a 3D vision-language-action policy (point cloud -> three orthographic
/// views -> vision-language model -> heatmaps -> 6-DoF keyframe action).
#[derive(Debug, Parser)]
#[command(name = "bridgevla", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Render a point cloud into the model's three orthographic views (top, front, right) as PNG files.
    Render(render::RenderArgs),
    /// Write a model preset's config.json (Hugging Face PaliGemma schema) and tokenizer.json.
    Preset(model_cmds::PresetArgs),
    /// List the benchmark's tasks, their variations and instructions.
    Tasks(sim_cmds::TasksArgs),
    /// Record scripted-expert demonstrations in the RLBench episode layout.
    Gen(sim_cmds::GenArgs),
    /// Read every episode file and image header of a dataset, as `train` does before step 1.
    Check(data_cmds::CheckArgs),
    /// Convert another tool's dataset into episodes (`import rlbench`).
    Import(data_cmds::ImportArgs),
    /// Write episodes in another tool's format (`export rlbench`).
    Export(data_cmds::ExportArgs),
    /// Draw a contact sheet of an episode's cameras at every keyframe.
    Show(sim_cmds::ShowArgs),
    /// Stage 1: pre-train the heatmap grounding on generated labelled scenes ("the red block").
    Pretrain(train_cmds::PretrainArgs),
    /// Train BridgeVLA on recorded demos (resumable run folder).
    Train(train_cmds::TrainArgs),
    /// Evaluate a checkpoint (or a reference policy) in the benchmark.
    Eval(train_cmds::EvalArgs),
    /// Score a checkpoint's action at every keyframe of held-out demos (position, rotation, flags).
    Validate(train_cmds::ValidateArgs),
    /// Record demos, train the small preset, evaluate: the whole pipeline on a laptop CPU.
    Quickstart(recipe_cmd::QuickstartArgs),
    /// Run a measured recipe (demos, stage 1, fine-tuning, a 25 x 3 evaluation), resumable.
    Recipe(recipe_cmd::RecipeArgs),
    /// Serve a checkpoint to robots: WebSocket (openpi's msgpack framing) and HTTP.
    Serve(serve_cmd::ServeArgs),
    /// Measure end-to-end inference latency (observation -> action, both passes).
    Bench(bench_cmd::BenchArgs),
    /// Write the backbone's last hidden state for three images and a prompt (to compare implementations).
    VlmHidden(model_cmds::VlmHiddenArgs),
}

fn main() -> std::process::ExitCode {
    keep_freed_memory();
    let matches = Cli::command().get_matches();
    let cli = Cli::from_arg_matches(&matches).unwrap_or_else(|e| e.exit());
    // The subcommand's own matches: which flags the user typed (`--resume` needs it).
    let sub = matches
        .subcommand()
        .map_or_else(clap::ArgMatches::default, |(_, m)| m.clone());
    // The kernels' instruction set is read from the environment once, on first use; an
    // unknown value would silently run the native path, so it stops here.
    if let Err(e) = bridgevla_geom::cpu::KernelPath::from_env() {
        eprintln!("error: {e}");
        return std::process::ExitCode::FAILURE;
    }
    let result = match cli.command {
        Command::Render(args) => render::run(&args),
        Command::Preset(args) => model_cmds::run_preset(&args),
        Command::VlmHidden(args) => model_cmds::run_vlm_hidden(&args),
        Command::Tasks(args) => sim_cmds::run_tasks(&args),
        Command::Bench(args) => bench_cmd::run_bench(&args),
        Command::Pretrain(args) => train_cmds::run_pretrain(&args, &sub),
        Command::Train(args) => train_cmds::run_train(&args, &sub),
        Command::Eval(args) => train_cmds::run_eval(&args),
        Command::Validate(args) => train_cmds::run_validate(&args),
        Command::Quickstart(args) => recipe_cmd::run_quickstart(&args),
        Command::Recipe(args) => recipe_cmd::run_recipe(&args),
        Command::Gen(args) => sim_cmds::run_gen(&args),
        Command::Show(args) => sim_cmds::run_show(&args),
        Command::Check(args) => data_cmds::run_check(&args),
        Command::Import(args) => data_cmds::run_import(&args),
        Command::Export(args) => data_cmds::run_export(&args),
        Command::Serve(args) => serve_cmd::run_serve(&args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", report(&e));
            std::process::ExitCode::FAILURE
        }
    }
}
