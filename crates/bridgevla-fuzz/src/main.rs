//! `bridgevla-fuzz TARGET [--seconds N]`: one fuzzing campaign, with a summary line.

use anyhow::Result;
use bridgevla_fuzz::{Budget, fuzz, targets};
use clap::Parser;
use std::path::PathBuf;

/// Fuzz a reader of user files (ply, episode, checkpoint, or all) for panics and hangs.
#[derive(Debug, Parser)]
#[command(name = "bridgevla-fuzz", version, about)]
struct Args {
    /// ply, episode, checkpoint, or all (one after another, each for --seconds).
    target: String,
    /// Seconds per target.
    #[arg(long, default_value_t = 600.0)]
    seconds: f64,
    /// Stop a target after this many inputs, if sooner.
    #[arg(long, default_value_t = u64::MAX)]
    inputs: u64,
    /// Seed of the mutations (another seed, other inputs).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Where inputs that panicked or hung are saved.
    #[arg(long, default_value = "fuzz-findings")]
    findings: PathBuf,
}

fn main() -> Result<std::process::ExitCode> {
    let args = Args::parse();
    let names: Vec<&str> = match args.target.as_str() {
        "all" => targets::NAMES.to_vec(),
        one => vec![one],
    };
    let scratch = std::env::temp_dir().join(format!("bridgevla-fuzz-{}", std::process::id()));
    let budget = Budget {
        seconds: args.seconds,
        inputs: args.inputs,
    };
    let mut failed = false;
    println!(
        "{:<12} {:>10} {:>8} {:>10} {:>12}",
        "target", "inputs", "panics", "inputs/s", "slowest (s)"
    );
    for name in names {
        let target = targets::by_name(name, &scratch)?;
        let report = fuzz(&target, budget, args.seed, &args.findings, &mut |r| {
            eprint!(
                "\r{name}: {} inputs, {} panics, {:.0} s",
                r.inputs,
                r.panics.len(),
                r.seconds
            );
        })?;
        eprint!("\r");
        println!(
            "{name:<12} {:>10} {:>8} {:>10.0} {:>12.3}",
            report.inputs,
            report.panics.len(),
            report.inputs as f64 / report.seconds.max(1e-9),
            report.slowest
        );
        for (path, message) in &report.panics {
            println!("  panic: {message}\n    input: {}", path.display());
        }
        failed |= !report.panics.is_empty();
    }
    std::fs::remove_dir_all(&scratch).ok();
    Ok(if failed {
        std::process::ExitCode::FAILURE
    } else {
        std::process::ExitCode::SUCCESS
    })
}
