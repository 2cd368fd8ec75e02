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
}

/// The process's peak resident memory (VmHWM), in MiB, on Linux.
pub fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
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
