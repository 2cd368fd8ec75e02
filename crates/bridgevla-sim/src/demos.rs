//! Expert demonstrations to disk: parallel over episodes, resumable, with a per-task report.

use crate::env::record_expert;
use crate::tasks::Task;
use crate::{Result, SimError};
use bridgevla_data::{Episode, write_episode};
use bridgevla_geom::WithPath;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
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

/// Refuses 0 episodes, and counts and sizes over [`bridgevla_geom::limits`], naming the flag.
fn check_sizes(episodes: usize, image_size: usize) -> Result<()> {
    use bridgevla_geom::limits;
    if episodes == 0 {
        return Err(SimError::Config("--episodes must be at least 1".into()));
    }
    limits::check("--episodes", episodes, limits::MAX_EPISODES).map_err(SimError::Config)?;
    limits::check("--image-size", image_size, limits::MAX_CAMERA_SIZE).map_err(SimError::Config)?;
    if image_size < 8 {
        return Err(SimError::Config(format!(
            "--image-size must be at least 8, got {image_size}"
        )));
    }
    Ok(())
}

/// Records episode `index` of `task` under `out` (RLBench layout): variation
/// `index % variations`, seed [`episode_seed`]. An episode already on disk (its
/// `episode.json` is written last, atomically) is kept, so an interrupted run resumes.
pub fn generate_episode(
    task: &Task,
    index: usize,
    settings: &GenSettings,
    out: &Path,
) -> Result<EpisodeOutcome> {
    let dir = Episode::dir(out, task.name(), index);
    if dir.join("episode.json").is_file() {
        return Ok(EpisodeOutcome::Kept);
    }
    let episode_seed = episode_seed(settings.seed, task.name(), index);
    let demo = record_expert(
        task.name(),
        index % task.variations(),
        episode_seed,
        settings.image_size,
        &settings.perturbation,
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

/// What a demo folder was recorded with (`<out>/gen.json`): episodes of another seed or
/// camera size are never mixed into it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GenSettings {
    pub seed: u64,
    pub image_size: usize,
    /// Perturbations every demo is recorded under (`none` by default).
    #[serde(default)]
    pub perturbation: crate::perturb::Perturbation,
}

impl GenSettings {
    /// The settings a demo folder was recorded with (its `gen.json`).
    pub fn read(out: &Path) -> Result<Self> {
        let path = out.join("gen.json");
        let text = std::fs::read_to_string(&path).with_path(&path)?;
        serde_json::from_str(&text)
            .map_err(|e| SimError::Config(format!("{} is not a gen.json: {e}", path.display())))
    }

    /// Records these settings in `out`, or checks them against those recorded there.
    pub fn claim(&self, out: &Path) -> Result<()> {
        let path = out.join("gen.json");
        if !path.is_file() {
            let text = serde_json::to_string_pretty(self).unwrap_or_default();
            return Ok(bridgevla_geom::atomic::write(&path, text.as_bytes()).with_path(&path)?);
        }
        let stored = Self::read(out)?;
        for (flag, was, now) in [
            ("--seed", stored.seed.to_string(), self.seed.to_string()),
            (
                "--image-size",
                stored.image_size.to_string(),
                self.image_size.to_string(),
            ),
            (
                "--factors",
                stored.perturbation.name(),
                self.perturbation.name(),
            ),
        ] {
            if was != now {
                return Err(SimError::Config(format!(
                    "{} was recorded with {flag} {was}, not {now}; choose another --out \
                     (one folder of two recordings is a dataset neither command reproduces)",
                    out.display()
                )));
            }
        }
        Ok(())
    }
}

/// Records `episodes` demos of every task in `tasks`, episodes in parallel on the
/// rayon pool. `progress` is called once per finished episode.
pub fn generate(
    tasks: &[&'static Task],
    episodes: usize,
    settings: &GenSettings,
    out: &Path,
    progress: &(dyn Fn(&str, &EpisodeOutcome) + Sync),
) -> Result<GenReport> {
    check_sizes(episodes, settings.image_size)?;
    std::fs::create_dir_all(out).with_path(out)?;
    settings.claim(out)?;
    // Episodes are numbered, not listed: nothing is built per episode before it runs.
    let outcomes: Vec<(usize, EpisodeOutcome, f64)> = (0..tasks.len() * episodes)
        .into_par_iter()
        .map(|i| {
            let (t, e) = (i / episodes, i % episodes);
            let started = std::time::Instant::now();
            let outcome = generate_episode(tasks[t], e, settings, out)?;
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
