//! `bridgevla bench --serve`: the robot server under load. An in-process server on a
//! loopback port, `--clients` connections each sending the task's first observation
//! (four RGB-D cameras) as fast as replies come, for `--seconds`; once with batching off
//! (`max_batch` 1) and once on (`--max-batch`).

use anyhow::{Result, bail};
use bridgevla_policy::Policy;
use bridgevla_serve::{Client, ClientError, Input, ObservationMessage, ServeConfig, Server};
use std::time::{Duration, Instant};

/// One load run's numbers.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LoadResult {
    pub max_batch: usize,
    pub clients: usize,
    pub seconds: f64,
    pub requests: usize,
    pub failed: usize,
    pub busy: usize,
    pub throughput_per_s: f64,
    pub p50_ms: f64,
    pub p99_ms: f64,
    /// Cores kept busy on average (the process's CPU time over the run's wall time; server
    /// and clients share the process), where Linux reports it.
    pub cores_busy: Option<f64>,
    /// The process's CPU time per answered request, milliseconds.
    pub cpu_ms_per_request: Option<f64>,
}

/// The process's peak resident memory (VmHWM), in MiB, on Linux.
pub fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

/// The process's CPU time so far (user and system, all threads), in seconds, on Linux:
/// fields 14 and 15 of `/proc/self/stat`, in USER_HZ ticks (100 per second on Linux).
pub fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // The command name (field 2) is in parentheses and may hold spaces: count after it.
    let after = &stat[stat.rfind(')')? + 1..];
    let fields: Vec<&str> = after.split_whitespace().collect();
    let ticks = |i: usize| fields.get(i)?.parse::<f64>().ok();
    // `after` starts at field 3, so field n is at index n - 3.
    Some((ticks(11)? + ticks(12)?) / 100.0)
}

/// Serves `policy` with `max_batch` and loads it with `clients` clients for `seconds`.
pub fn load(
    policy: Policy,
    observation: &ObservationMessage,
    clients: usize,
    seconds: f64,
    max_batch: usize,
) -> Result<LoadResult> {
    let config = ServeConfig {
        port: 0,
        max_batch,
        queue: clients.max(1) * 2,
        ..ServeConfig::default()
    };
    let server = Server::start(policy, "bench", &config, false)?;
    let url = format!("ws://{}", server.addr);
    let deadline = Instant::now() + Duration::from_secs_f64(seconds);
    let started = Instant::now();
    let cpu_before = process_cpu_seconds();
    let threads: Vec<_> = (0..clients)
        .map(|_| {
            let (url, observation) = (url.clone(), observation.clone());
            std::thread::spawn(move || -> Result<(Vec<f64>, usize, usize), ClientError> {
                let mut client = Client::connect(&url)?;
                let (mut times, mut failed, mut busy) = (Vec::new(), 0, 0);
                while Instant::now() < deadline {
                    let t = Instant::now();
                    match client.act(&observation) {
                        Ok(_) => times.push(t.elapsed().as_secs_f64() * 1e3),
                        Err(ClientError::Refused { kind, .. }) if kind == "busy" => busy += 1,
                        Err(_) => failed += 1,
                    }
                }
                Ok((times, failed, busy))
            })
        })
        .collect();
    let (mut times, mut failed, mut busy) = (Vec::new(), 0, 0);
    for t in threads {
        match t.join() {
            Ok(Ok((mine, f, b))) => {
                times.extend(mine);
                failed += f;
                busy += b;
            }
            Ok(Err(e)) => bail!("a client failed: {e}"),
            Err(_) => bail!("a client thread panicked"),
        }
    }
    let elapsed = started.elapsed().as_secs_f64();
    let cpu = process_cpu_seconds().zip(cpu_before).map(|(a, b)| a - b);
    server.stop()?;
    times.sort_by(f64::total_cmp);
    let at = |q: f64| {
        times
            .get(((times.len().max(1) - 1) as f64 * q).round() as usize)
            .copied()
            .unwrap_or(f64::NAN)
    };
    Ok(LoadResult {
        max_batch,
        clients,
        seconds: elapsed,
        requests: times.len(),
        failed,
        busy,
        throughput_per_s: times.len() as f64 / elapsed,
        p50_ms: at(0.5),
        p99_ms: at(0.99),
        cores_busy: cpu.map(|c| c / elapsed),
        cpu_ms_per_request: cpu.map(|c| c * 1e3 / times.len().max(1) as f64),
    })
}

/// The benchmark's observation: the task's first frame, as four cameras.
pub fn observation(task: &str) -> Result<ObservationMessage> {
    let env = bridgevla_sim::Env::new(task, 0, 0, 128)?;
    let obs = env.observe();
    let names = bridgevla_sim::CAMERA_NAMES.map(String::from);
    Ok(ObservationMessage {
        instruction: env.instructions().into_iter().next().unwrap_or_default(),
        input: Input::Cameras(names.into_iter().zip(obs.cameras).collect()),
        gripper_open: obs.gripper_open,
        actions_taken: Some(0),
        return_heatmaps: false,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_process_cpu_time_grows_with_work() {
        let Some(before) = process_cpu_seconds() else {
            eprintln!("skipped: /proc/self/stat is not readable here");
            return;
        };
        let started = Instant::now();
        let mut x = 0u64;
        let mut now = before;
        while now - before < 0.05 && started.elapsed() < Duration::from_secs(10) {
            for i in 0..1_000_000u64 {
                x = x.wrapping_mul(6364136223846793005).wrapping_add(i);
            }
            now = process_cpu_seconds().unwrap_or(before);
        }
        std::hint::black_box(x);
        assert!(now - before >= 0.05, "{before} s -> {now} s of CPU");
        // Never more CPU than wall time on all of this machine's cores.
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get()) as f64;
        assert!(now - before <= started.elapsed().as_secs_f64() * cores + 0.02);
    }
}
