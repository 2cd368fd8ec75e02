//! The evaluation protocol: per task, `episodes` episodes for each of `seeds` seeds,
//! at most 25 keyframe actions each, binary success; mean and standard deviation of
//! the per-seed success rates. Episodes run in parallel.

use crate::plot::PassPanels;
use crate::{Result, TrainError};
use bridgevla_geom::{PointCloud, World, WorldPoint, Zoom, limits};
use bridgevla_policy::{Policy, Prediction};
use bridgevla_sim::env::MAX_ACTIONS;
use bridgevla_sim::perturb::Perturbation;
use bridgevla_sim::{Action, Env, Task};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;

/// Something outside this process that acts on observations: a policy server, say.
pub trait Actor: Sync {
    /// The action for the fused cloud of the observation (base frame).
    fn act(
        &self,
        cloud: PointCloud<World>,
        instruction: &str,
        gripper_open: bool,
    ) -> Result<Action>;

    /// The camera size the policy was trained on, when it says.
    fn camera_size(&self) -> Option<usize> {
        None
    }
}

/// What acts in the episodes.
pub enum Agent<'a> {
    /// A trained model.
    Model(&'a Policy),
    /// A policy elsewhere, sent each observation's fused cloud (exactly what a local
    /// model acts on).
    Remote(&'a dyn Actor),
    /// The scripted expert (the upper reference point).
    Expert,
    /// Stays where it is.
    Noop,
    /// Uniformly random poses, gripper states and collision flags.
    Random,
}

/// Per-task results.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TaskResult {
    pub success_mean: f64,
    pub success_std: f64,
    pub episodes: usize,
    /// Success rate of each seed.
    pub per_seed: Vec<f64>,
}

/// `{"tasks": {"<task>": {...}}, "mean": f}`.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct EvalReport {
    pub tasks: BTreeMap<String, TaskResult>,
    pub mean: f64,
}

/// The simulator seed of evaluation episode `episode` of `seed` (disjoint from the
/// demo seeds of `bridgevla gen`, which hash the task name).
pub fn eval_seed(seed: usize, episode: usize) -> u64 {
    0x00e7_a100_0000_0000 | ((seed as u64) << 20) | episode as u64
}

/// A model's first prediction of an episode, with what a picture of it names.
pub struct FirstPrediction {
    pub instruction: String,
    pub prediction: Prediction,
    /// Where the expert's first keyframe put the gripper (world frame).
    pub target: Option<WorldPoint>,
}

/// Which episodes an evaluation runs: per task, `episodes` for each of `seeds` seeds,
/// with cameras of `camera_size` px, under `perturbation`.
#[derive(Debug, Clone)]
pub struct Protocol {
    pub episodes: usize,
    pub seeds: usize,
    pub camera_size: usize,
    pub perturbation: Perturbation,
}

impl Protocol {
    /// Unperturbed episodes.
    pub fn new(episodes: usize, seeds: usize, camera_size: usize) -> Self {
        Self {
            episodes,
            seeds,
            camera_size,
            perturbation: Perturbation::None,
        }
    }
}

/// One episode; `first_prediction` receives the model's first prediction (for pictures).
pub fn run_episode(
    agent: &Agent,
    task: &Task,
    variation: usize,
    sim_seed: u64,
    protocol: &Protocol,
    first_prediction: Option<&mut Option<FirstPrediction>>,
) -> Result<bool> {
    let (size, perturbation) = (protocol.camera_size, &protocol.perturbation);
    let mut env = Env::perturbed(task.name(), variation, sim_seed, size, perturbation)?;
    let instruction = env.instructions().into_iter().next().unwrap_or_default();
    let expert = env.expert_actions().to_vec();
    let mut rng = ChaCha8Rng::seed_from_u64(sim_seed ^ 0x5eed);
    let mut keep = first_prediction;
    for k in 0..MAX_ACTIONS {
        let action = match agent {
            Agent::Model(policy) => {
                let observation = env.observe();
                let prediction =
                    policy.act(&observation.cameras, &instruction, observation.gripper_open)?;
                let action = prediction.action;
                if let Some(slot) = keep.take() {
                    *slot = Some(FirstPrediction {
                        instruction: instruction.clone(),
                        prediction,
                        target: expert.first().map(|a| WorldPoint(a.pose.translation)),
                    });
                }
                action
            }
            Agent::Remote(actor) => {
                let observation = env.observe();
                let cloud = bridgevla_data::fused_cloud(&observation.cameras)?;
                actor.act(cloud, &instruction, observation.gripper_open)?
            }
            Agent::Expert => match expert.get(k) {
                Some(a) => *a,
                None => break,
            },
            Agent::Noop => Action::new(env.gripper.pose(&env.scene), env.gripper.open, false),
            Agent::Random => bridgevla_sim::motion::random_action(&mut rng),
        };
        if env.step(&action).done {
            break;
        }
    }
    Ok(env.success())
}

/// Both passes' views and heatmaps of `first`, with the predicted point and the
/// expert's target marked in each view.
fn picture(path: &Path, task: &str, policy: &Policy, first: &FirstPrediction) -> Result<()> {
    let p = &first.prediction;
    let zoom = Zoom::around(policy.preparer.bounds.to_cube(p.coarse));
    let project = |point: WorldPoint, pass: usize| {
        let cube = policy.preparer.bounds.to_cube(point);
        let cube = if pass == 0 { cube } else { zoom.apply(cube) };
        policy.preparer.renderer.project(cube)
    };
    let predicted = [p.coarse, WorldPoint(p.action.pose.translation)];
    let rows: Vec<PassPanels> = (0..2)
        .map(|pass| PassPanels {
            label: if pass == 0 { "pass 1" } else { "pass 2 (4x)" },
            views: &p.views[pass],
            maps: &p.heatmaps[pass],
            predicted: project(predicted[pass], pass),
            target: first.target.map(|t| project(t, pass)),
        })
        .collect();
    let title = format!("{task}: \"{}\"", first.instruction);
    crate::plot::views_with_heatmaps(path, &title, &rows)
}

/// Refuses episode and seed counts of 0 or over [`limits::MAX_EPISODES`], and cameras
/// over [`limits::MAX_CAMERA_SIZE`], naming the flag.
fn check_counts(episodes: usize, seeds: usize, camera_size: usize) -> Result<()> {
    limits::check("--image-size", camera_size, limits::MAX_CAMERA_SIZE)
        .map_err(TrainError::Invalid)?;
    for (flag, n) in [("--episodes", episodes), ("--seeds", seeds)] {
        if n == 0 {
            return Err(TrainError::Invalid(format!("{flag} must be at least 1")));
        }
        limits::check(flag, n, limits::MAX_EPISODES).map_err(TrainError::Invalid)?;
    }
    Ok(())
}

/// Evaluates `agent` on `tasks`. Writes `<task>.png` (views and heatmaps of the first
/// prediction of the first episode) into `pictures` for a model agent.
pub fn evaluate(
    agent: &Agent,
    tasks: &[&'static Task],
    protocol: &Protocol,
    pictures: Option<&Path>,
    progress: &(dyn Fn() + Sync),
) -> Result<EvalReport> {
    let (episodes, seeds) = (protocol.episodes, protocol.seeds);
    check_counts(episodes, seeds, protocol.camera_size)?;
    // Episodes are numbered, not listed: nothing is built per episode before it runs.
    let total = tasks.len() * seeds * episodes;
    let wins = (0..total)
        .into_par_iter()
        .map(|i| {
            let (t, s, e) = (i / (seeds * episodes), i / episodes % seeds, i % episodes);
            let task = tasks[t];
            let variation = (e + s * episodes) % task.variations();
            let mut first = None;
            let want_picture = pictures.is_some() && s == 0 && e == 0;
            let slot = if want_picture { Some(&mut first) } else { None };
            let ok = run_episode(agent, task, variation, eval_seed(s, e), protocol, slot)?;
            if let (Some(dir), Some(first), Agent::Model(policy)) = (pictures, first, agent) {
                let path = dir.join(format!("{}.png", task.name()));
                picture(&path, task.name(), policy, &first)?;
            }
            progress();
            Ok((t * seeds + s, ok))
        })
        .try_fold(
            || vec![0usize; tasks.len() * seeds],
            |mut wins, outcome: Result<(usize, bool)>| -> Result<Vec<usize>> {
                let (slot, ok) = outcome?;
                wins[slot] += usize::from(ok);
                Ok(wins)
            },
        )
        .try_reduce(
            || vec![0usize; tasks.len() * seeds],
            |a, b| -> Result<Vec<usize>> { Ok(a.iter().zip(&b).map(|(x, y)| x + y).collect()) },
        )?;
    let mut tasks_out = BTreeMap::new();
    for (t, task) in tasks.iter().enumerate() {
        let per_seed: Vec<f64> = wins[t * seeds..(t + 1) * seeds]
            .iter()
            .map(|&w| w as f64 / episodes as f64)
            .collect();
        let mean = per_seed.iter().sum::<f64>() / seeds as f64;
        let var = per_seed.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / seeds as f64;
        tasks_out.insert(
            task.name().to_string(),
            TaskResult {
                success_mean: mean,
                success_std: var.sqrt(),
                episodes: episodes * seeds,
                per_seed,
            },
        );
    }
    let mean =
        tasks_out.values().map(|r| r.success_mean).sum::<f64>() / tasks_out.len().max(1) as f64;
    Ok(EvalReport {
        tasks: tasks_out,
        mean,
    })
}
