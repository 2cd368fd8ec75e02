//! Expert demonstrations to disk: parallel over episodes, resumable, with a per-task report.

use crate::Result;
use crate::env::record_expert;
use crate::tasks::Task;
use bridgevla_data::{Episode, write_episode};
use rayon::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;

/// Per-task counts of a generation run.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct TaskReport {
    pub episodes: usize,
    pub expert_success: usize,
    /// Wall time spent recording this task's new episodes, summed over threads (s).
    pub record_seconds: f64,
    /// `episode i (seed s): reason` for every episode the expert failed (not written).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub failures: Vec<String>,
}

/// `{"tasks": {"<task>": {"episodes": N, "expert_success": K}}}`.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct GenReport {
    pub tasks: BTreeMap<String, TaskReport>,
}

/// What became of one episode.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum EpisodeOutcome {
    /// Recorded and written.
    Written { frames: usize },
    /// Already on disk from an earlier run.
    Kept,
    /// The expert failed; nothing was written.
    Failed(String),
}

/// The seed of episode `index` of `task` in a run seeded with `seed`.
pub fn episode_seed(seed: u64, task: &str, index: usize) -> u64 {
    // FNV-1a over the task name, mixed with the run seed and index (stable across builds).
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in task.bytes() {
        h = (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
    }
    h ^ seed.wrapping_mul(0x9e37_79b9_7f4a_7c15)
        ^ (index as u64).wrapping_mul(0xbf58_476d_1ce4_e5b9)
}

/// Records episode `index` of `task` under `out` (RLBench layout): variation
/// `index % variations`, seed [`episode_seed`]. An episode already on disk (its
/// `episode.json` is written last, atomically) is kept, so an interrupted run resumes.
pub fn generate_episode(
    task: &dyn Task,
    index: usize,
    seed: u64,
    camera_size: usize,
    out: &Path,
) -> Result<EpisodeOutcome> {
    let dir = Episode::dir(out, task.name(), index);
    if dir.join("episode.json").is_file() {
        return Ok(EpisodeOutcome::Kept);
    }
    let episode_seed = episode_seed(seed, task.name(), index);
    let demo = record_expert(
        task.name(),
        index % task.variations(),
        episode_seed,
        camera_size,
    )?;
    if demo.success {
        write_episode(&dir, &demo.episode)?;
        Ok(EpisodeOutcome::Written {
            frames: demo.episode.frames.len(),
        })
    } else {
        let reason = demo
            .failure
            .unwrap_or_else(|| "success condition not met".into());
        Ok(EpisodeOutcome::Failed(format!(
            "episode {index} (seed {episode_seed}): {reason}"
        )))
    }
}

/// Records `episodes` demos of every task in `tasks`, episodes in parallel on the
/// rayon pool. `progress` is called once per finished episode.
pub fn generate(
    tasks: &[&'static dyn Task],
    episodes: usize,
    seed: u64,
    camera_size: usize,
    out: &Path,
    progress: &(dyn Fn(&str, &EpisodeOutcome) + Sync),
) -> Result<GenReport> {
    let jobs: Vec<(usize, usize)> = (0..tasks.len())
        .flat_map(|t| (0..episodes).map(move |e| (t, e)))
        .collect();
    let outcomes: Vec<(usize, EpisodeOutcome, f64)> = jobs
        .par_iter()
        .map(|&(t, e)| {
            let started = std::time::Instant::now();
            let outcome = generate_episode(tasks[t], e, seed, camera_size, out)?;
            progress(tasks[t].name(), &outcome);
            Ok((t, outcome, started.elapsed().as_secs_f64()))
        })
        .collect::<Result<_>>()?;
    let mut report = GenReport::default();
    for task in tasks {
        report.tasks.insert(
            task.name().to_string(),
            TaskReport {
                episodes,
                ..TaskReport::default()
            },
        );
    }
    for (t, outcome, seconds) in outcomes {
        let Some(entry) = report.tasks.get_mut(tasks[t].name()) else {
            continue;
        };
        if outcome != EpisodeOutcome::Kept {
            entry.record_seconds += seconds;
        }
        match outcome {
            EpisodeOutcome::Written { .. } | EpisodeOutcome::Kept => entry.expert_success += 1,
            EpisodeOutcome::Failed(reason) => entry.failures.push(reason),
        }
    }
    Ok(report)
}
