//! Training samples from episodes on disk: keyframes by the reference heuristic, demo
//! augmentation (every 10th frame also starts a chain), the collision flag read from
//! the frame before each keyframe.

use crate::config::KeyframeSampling;
use crate::{Result, TrainError};
use bridgevla_data::{Episode, LazyEpisode, keyframes, training_pairs};
use bridgevla_geom::{Bounds, PointCloud, Pose, World};
use bridgevla_policy::RobotState;
use rand::Rng;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::{Arc, Mutex};

/// Memory the decoded-cloud cache may hold (bytes): every observation frame of a few
/// hundred demos fits, so each PNG is decoded and fused once per run.
pub const CLOUD_CACHE_BYTES: usize = 6 << 30;

/// A decoded cloud and the bounds it was cropped to.
type CachedCloud = (Bounds, Arc<PointCloud<World>>);

/// Cropped fused clouds already decoded, by (episode, frame), and the bytes they hold.
#[derive(Default)]
struct CloudCache {
    clouds: HashMap<(usize, usize), CachedCloud>,
    bytes: usize,
}

/// What the policy must output for one observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Target {
    pub pose: Pose,
    pub gripper_open: bool,
    pub ignore_collisions: bool,
}

/// One training pair: observation frame -> target keyframe of an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Pair {
    pub episode: usize,
    pub observation: usize,
    pub keyframe: usize,
}

/// A loaded sample.
#[derive(Debug, Clone)]
pub struct Sample {
    pub cloud: PointCloud<World>,
    pub instruction: String,
    /// The gripper state at the observation frame, and the actions an episode has
    /// taken when it asks for this keyframe (the keyframes before it).
    pub state: RobotState,
    pub target: Target,
}

/// The episodes of some tasks and their training pairs, images left on disk.
pub struct Dataset {
    pub tasks: Vec<String>,
    pub episodes: Vec<LazyEpisode>,
    /// Keyframe indices of each episode (same order as `episodes`).
    pub keyframes: Vec<Vec<usize>>,
    pub pairs: Vec<Pair>,
    /// Pair indices per task (same order as `tasks`), for task-uniform sampling.
    pub by_task: Vec<Vec<usize>>,
    /// Per task, the pair indices of each (episode, keyframe) target: the groups
    /// [`KeyframeSampling::Keyframes`] draws among.
    pub by_keyframe: Vec<Vec<Vec<usize>>>,
    cache: Mutex<CloudCache>,
}

impl Dataset {
    /// Opens up to `max_episodes` episodes (all when `None`) of each task under `root`
    /// (`<root>/<task>/all_variations/episodes/episode<N>`).
    pub fn open(root: &Path, tasks: &[String], max_episodes: Option<usize>) -> Result<Self> {
        Self::open_roots(&[root], tasks, max_episodes)
    }

    /// [`Dataset::open`] on several episode roots: up to `max_episodes` of each task
    /// from each root (every root must hold every task), the roots' episodes of a task
    /// sampled as one.
    pub fn open_roots(
        roots: &[&Path],
        tasks: &[String],
        max_episodes: Option<usize>,
    ) -> Result<Self> {
        let mut data = Self {
            tasks: tasks.to_vec(),
            episodes: Vec::new(),
            keyframes: Vec::new(),
            pairs: Vec::new(),
            by_task: Vec::new(),
            by_keyframe: Vec::new(),
            cache: Mutex::default(),
        };
        for task in tasks {
            let mut mine = Vec::new();
            for root in roots {
                let before = mine.len();
                data.add_episodes(root, task, max_episodes, &mut mine)?;
                if mine.len() == before {
                    return Err(TrainError::Invalid(format!(
                        "no episodes of task {task:?} under {} (expected {}); record some with `bridgevla gen`",
                        root.display(),
                        Episode::dir(root, task, 0).display()
                    )));
                }
            }
            data.by_keyframe.push(data.keyframe_groups(&mine));
            data.by_task.push(mine);
        }
        Ok(data)
    }

    /// Adds up to `max_episodes` episodes of `task` under `root` and their training
    /// pairs, pushing the pairs' indices onto `task_pairs`.
    fn add_episodes(
        &mut self,
        root: &Path,
        task: &str,
        max_episodes: Option<usize>,
        task_pairs: &mut Vec<usize>,
    ) -> Result<()> {
        let mut found = 0;
        for index in 0.. {
            if max_episodes.is_some_and(|m| found >= m) {
                break;
            }
            let dir = Episode::dir(root, task, index);
            if !dir.exists() {
                // Gaps are episodes the expert failed; stop after a long run of them.
                if index > found + 50 {
                    break;
                }
                continue;
            }
            let lazy = LazyEpisode::open(&dir)?;
            let keys = keyframes(&lazy.episode.motion());
            let episode = self.episodes.len();
            for (observation, keyframe) in training_pairs(&keys, lazy.len(), 10) {
                task_pairs.push(self.pairs.len());
                self.pairs.push(Pair {
                    episode,
                    observation,
                    keyframe,
                });
            }
            self.episodes.push(lazy);
            self.keyframes.push(keys);
            found += 1;
        }
        Ok(())
    }

    /// The pairs among `pairs` grouped by target, in (episode, keyframe) order.
    fn keyframe_groups(&self, pairs: &[usize]) -> Vec<Vec<usize>> {
        let mut groups: BTreeMap<(usize, usize), Vec<usize>> = BTreeMap::new();
        for &i in pairs {
            let pair = self.pairs[i];
            groups
                .entry((pair.episode, pair.keyframe))
                .or_default()
                .push(i);
        }
        groups.into_values().collect()
    }

    /// A training pair of task `task` (an index into `tasks`) drawn as `sampling` says.
    pub fn draw(&self, task: usize, sampling: KeyframeSampling, rng: &mut impl Rng) -> Pair {
        let pairs = match sampling {
            KeyframeSampling::Chains => &self.by_task[task],
            KeyframeSampling::Keyframes => {
                let groups = &self.by_keyframe[task];
                &groups[rng.random_range(0..groups.len())]
            }
        };
        self.pairs[pairs[rng.random_range(0..pairs.len())]]
    }

    /// Checks every image of every episode ([`LazyEpisode::verify`]), in parallel, and
    /// returns how many were checked: a corrupt frame fails a run before its first step.
    pub fn verify(&self) -> Result<usize> {
        use rayon::prelude::*;
        self.episodes.par_iter().try_for_each(|e| e.verify())?;
        Ok(self.episodes.iter().map(LazyEpisode::image_count).sum())
    }

    /// The episodes, in task order.
    pub fn episodes(&self) -> &[LazyEpisode] {
        &self.episodes
    }

    /// Number of training pairs (observation, keyframe).
    pub fn pairs(&self) -> usize {
        self.pairs.len()
    }

    /// Number of episodes per task.
    pub fn episodes_per_task(&self) -> Vec<usize> {
        let mut counts = vec![0; self.tasks.len()];
        for e in &self.episodes {
            if let Some(t) = self.tasks.iter().position(|t| *t == e.episode.task) {
                counts[t] += 1;
            }
        }
        counts
    }

    /// The cropped fused cloud of a frame, decoded once and then served from memory
    /// (while the cache has room).
    fn cloud(&self, episode: usize, frame: usize, bounds: &Bounds) -> Result<PointCloud<World>> {
        let key = (episode, frame);
        if let Ok(cache) = self.cache.lock()
            && let Some((b, cloud)) = cache.clouds.get(&key)
            && b == bounds
        {
            return Ok(PointCloud::clone(cloud));
        }
        let cloud = self.episodes[episode].cloud(frame, bounds)?;
        let bytes = cloud.len() * (std::mem::size_of::<glam::Vec3>() + 3);
        if let Ok(mut cache) = self.cache.lock()
            && cache.bytes + bytes <= CLOUD_CACHE_BYTES
        {
            cache.bytes += bytes;
            cache.clouds.insert(key, (*bounds, Arc::new(cloud.clone())));
        }
        Ok(cloud)
    }

    /// The chain of episode `episode` from its first frame (first frame -> keyframe 1
    /// -> keyframe 2 -> ...): what a policy meets when it acts from the start.
    pub fn first_chain(&self, episode: usize) -> Vec<Pair> {
        training_pairs(
            &self.keyframes[episode],
            self.episodes[episode].len(),
            usize::MAX,
        )
        .into_iter()
        .map(|(observation, keyframe)| Pair {
            episode,
            observation,
            keyframe,
        })
        .collect()
    }

    /// Loads `pair`: the cropped fused cloud of its observation frame, the instruction
    /// phrasing chosen by `phrasing`, and the keyframe's target.
    pub fn sample_pair(&self, pair: Pair, phrasing: usize, bounds: &Bounds) -> Result<Sample> {
        let lazy = &self.episodes[pair.episode];
        let frames = &lazy.episode.frames;
        let key = &frames[pair.keyframe];
        // The flag that drove the motion into the keyframe is on the frame before it.
        let before = &frames[pair.keyframe.saturating_sub(1)];
        let instructions = &lazy.episode.instructions;
        let instruction = instructions
            .get(phrasing % instructions.len().max(1))
            .cloned()
            .unwrap_or_default();
        Ok(Sample {
            cloud: self.cloud(pair.episode, pair.observation, bounds)?,
            instruction,
            state: RobotState::at(
                frames[pair.observation].gripper_open,
                self.keyframes[pair.episode]
                    .iter()
                    .filter(|&&k| k < pair.keyframe)
                    .count(),
            ),
            target: Target {
                pose: key.gripper_pose,
                gripper_open: key.gripper_open,
                ignore_collisions: before.ignore_collisions,
            },
        })
    }
}
