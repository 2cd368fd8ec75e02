//! A fuzzer for the readers of what users bring (files and server messages), on stable
//! Rust (cargo-fuzz needs a nightly toolchain). It mutates valid files ([`mutate`]) and feeds random bytes to
//! each [`targets::Target`], and counts what must never happen: a panic (caught, its
//! input saved) or a hang (an input still running after [`HANG_SECONDS`]: the input is
//! saved and the process exits with status 3). It is not coverage-guided: its inputs
//! are the valid files bent in the ways real files break.

pub mod mutate;
pub mod targets;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// An input running this long is a hang.
pub const HANG_SECONDS: u64 = 10;

/// How long a campaign runs: whichever limit comes first.
#[derive(Debug, Clone, Copy)]
pub struct Budget {
    pub seconds: f64,
    pub inputs: u64,
}

/// What a campaign found.
#[derive(Debug, Clone, Default)]
pub struct Report {
    pub inputs: u64,
    pub seconds: f64,
    /// Saved inputs that panicked, with the panic message.
    pub panics: Vec<(PathBuf, String)>,
    /// The slowest input, in seconds.
    pub slowest: f64,
}

/// The input now running and when it started (ms since the campaign began; 0: none).
struct Running {
    input: Mutex<Vec<u8>>,
    since_ms: AtomicU64,
}

/// Exits the process (status 3) when one input runs past [`HANG_SECONDS`], saving it.
fn watchdog(running: Arc<Running>, started: Instant, path: PathBuf) {
    std::thread::spawn(move || {
        loop {
            std::thread::sleep(Duration::from_millis(200));
            let since = running.since_ms.load(Ordering::Acquire);
            let now = started.elapsed().as_millis() as u64;
            if since > 0 && now.saturating_sub(since) > HANG_SECONDS * 1000 {
                if let Ok(input) = running.input.lock() {
                    let _ = std::fs::write(&path, &*input);
                }
                eprintln!(
                    "hang: an input ran over {HANG_SECONDS} s; saved as {}",
                    path.display()
                );
                std::process::exit(3);
            }
        }
    });
}

/// Runs `target` on mutated seeds (and one input in 16 of random bytes) until the
/// budget is spent; panicking inputs are saved under `findings`. `tick` is called about
/// every second with the report so far.
pub fn fuzz(
    target: &targets::Target,
    budget: Budget,
    seed: u64,
    findings: &Path,
    tick: &mut dyn FnMut(&Report),
) -> std::io::Result<Report> {
    std::fs::create_dir_all(findings)?;
    let seeds = &target.seeds;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let started = Instant::now();
    let running = Arc::new(Running {
        input: Mutex::new(Vec::new()),
        since_ms: AtomicU64::new(0),
    });
    let hang_path = findings.join(format!("{}-hang-seed{seed}.bin", target.name));
    watchdog(running.clone(), started, hang_path);
    let message = Arc::new(Mutex::new(String::new()));
    let hook_message = message.clone();
    let previous_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        if let Ok(mut m) = hook_message.lock() {
            *m = info.to_string();
        }
    }));
    let mut report = Report::default();
    let mut last_tick = Instant::now();
    while report.inputs < budget.inputs && started.elapsed().as_secs_f64() < budget.seconds {
        let input = if seeds.is_empty() || rng.random_range(0..16) == 0 {
            let n = rng.random_range(0..4096);
            (0..n).map(|_| rng.random()).collect()
        } else {
            mutate::mutate(&seeds[rng.random_range(0..seeds.len())], &mut rng)
        };
        if let Ok(mut slot) = running.input.lock() {
            slot.clone_from(&input);
        }
        let t0 = Instant::now();
        running
            .since_ms
            .store(started.elapsed().as_millis() as u64 + 1, Ordering::Release);
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| target.run(&input)));
        running.since_ms.store(0, Ordering::Release);
        report.slowest = report.slowest.max(t0.elapsed().as_secs_f64());
        if outcome.is_err() {
            let path = findings.join(format!(
                "{}-panic-seed{seed}-{}.bin",
                target.name, report.inputs
            ));
            std::fs::write(&path, &input)?;
            let text = message.lock().map(|m| m.clone()).unwrap_or_default();
            report.panics.push((path, text));
        }
        report.inputs += 1;
        report.seconds = started.elapsed().as_secs_f64();
        if last_tick.elapsed() >= Duration::from_secs(1) {
            tick(&report);
            last_tick = Instant::now();
        }
    }
    std::panic::set_hook(previous_hook);
    report.seconds = started.elapsed().as_secs_f64();
    Ok(report)
}
