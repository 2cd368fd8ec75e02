//! The evaluation protocol: per task, `episodes` episodes for each of `seeds` seeds,
//! at most 25 keyframe actions each, binary success; mean and standard deviation of
//! the per-seed success rates. Episodes run in parallel.

use crate::plot::PassPanels;
use crate::record::{EpisodeId, EpisodeLog, Recorder, StepSeen};
use crate::{Result, TrainError};
use bridgevla_geom::{PointCloud, World, WorldPoint, Zoom, limits};
use bridgevla_policy::{Policy, Prediction, RobotState};
use bridgevla_sim::demos::GenSettings;
use bridgevla_sim::env::MAX_ACTIONS;
use bridgevla_sim::perturb::Perturbation;
use bridgevla_sim::{Action, Env, Task};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

/// Something outside this process that acts on observations: a policy server, say.
pub trait Actor: Sync {
    /// The action for the fused cloud of the observation (base frame).
    fn act(&self, cloud: PointCloud<World>, instruction: &str, state: RobotState)
    -> Result<Action>;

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
    /// How a local model's heatmaps were decoded (`product` or `mean`); absent for
    /// every other agent.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub view_fusion: Option<&'static str>,
    /// The `gen --seed` whose demos' scenes the episodes replayed ([`Scenes::Demos`]);
    /// absent for held-out scenes.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub demo_scenes: Option<u64>,
    /// Per task, success in the variations the policy's demos show and in the others
    /// ([`crate::variations`]); absent when the policy's run is not known.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub variations: Option<BTreeMap<String, crate::variations::VariationSplit>>,
    /// Every episode, in task, seed, episode order (`eval --json F` writes them to
    /// `F_episodes.jsonl`).
    #[serde(skip)]
    pub episodes: Vec<EpisodeRecord>,
}

/// One episode, step by step: what the agent did beside the expert's keyframe of the
/// same index (planned at reset), so a log shows where a failing episode parts from it.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct EpisodeRecord {
    pub task: String,
    pub seed: usize,
    pub episode: usize,
    pub variation: usize,
    pub instruction: String,
    pub success: bool,
    pub steps: Vec<StepRecord>,
}

/// One keyframe action of an episode.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct StepRecord {
    /// `[x, y, z, qx, qy, qz, qw, gripper_open, ignore_collisions]`.
    pub action: [f32; 9],
    /// The expert's keyframe of this index and how far the action is from it, if the
    /// expert's plan has that many keyframes.
    pub expert: Option<ExpertStep>,
}

/// The expert's keyframe beside an action.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ExpertStep {
    pub action: [f32; 9],
    /// Distance from the expert's position, metres.
    pub position_error_m: f64,
    /// Angle from the expert's orientation, degrees.
    pub rotation_error_deg: f64,
}

/// How far a step may be from the expert's before it counts as departing from the plan.
pub const DEPARTURE_M: f64 = 0.03;
pub const DEPARTURE_DEG: f64 = 15.0;
/// A departure this far from the expert's position went elsewhere (in the benchmark's
/// scenes most often to another object), not merely wide of the mark.
pub const FAR_M: f64 = 0.10;

/// How a step left the expert's plan, its largest miss first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Miss {
    /// More than [`FAR_M`] from the expert's position.
    Far,
    /// Between [`DEPARTURE_M`] and [`FAR_M`] from it.
    Near,
    /// In place, but more than [`DEPARTURE_DEG`] from the expert's orientation.
    Turn,
    /// In place and turned right, with the other gripper state.
    Gripper,
}

impl Miss {
    pub fn name(self) -> &'static str {
        match self {
            Miss::Far => "far",
            Miss::Near => "near",
            Miss::Turn => "turn",
            Miss::Gripper => "gripper",
        }
    }

    /// How `step` misses its expert keyframe (`None`: it does not, or has none).
    fn of(step: &StepRecord) -> Option<Self> {
        let e = step.expert.as_ref()?;
        if e.position_error_m > FAR_M {
            Some(Miss::Far)
        } else if e.position_error_m > DEPARTURE_M {
            Some(Miss::Near)
        } else if e.rotation_error_deg > DEPARTURE_DEG {
            Some(Miss::Turn)
        } else {
            (step.action[7] != e.action[7]).then_some(Miss::Gripper)
        }
    }
}

/// Where and how an episode first left the expert's plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct Departure {
    /// The step's index (0: the first action).
    pub step: usize,
    pub miss: Miss,
}

impl EpisodeRecord {
    /// The first step more than [`DEPARTURE_M`] or [`DEPARTURE_DEG`] from the expert's
    /// keyframe of its index, or with the other gripper state (`None`: none did, or the
    /// episode ran past the expert's plan first).
    pub fn departure(&self) -> Option<Departure> {
        self.steps
            .iter()
            .enumerate()
            .find_map(|(step, s)| Miss::of(s).map(|miss| Departure { step, miss }))
    }
}

/// Per task, the failed episodes counted by where and how they first left the expert's
/// plan (`None`: they never did), steps in order.
pub fn departures(
    episodes: &[EpisodeRecord],
) -> BTreeMap<&str, BTreeMap<Option<Departure>, usize>> {
    let mut by_task: BTreeMap<&str, BTreeMap<Option<Departure>, usize>> = BTreeMap::new();
    for record in episodes.iter().filter(|r| !r.success) {
        let counts = by_task.entry(record.task.as_str()).or_default();
        *counts.entry(record.departure()).or_default() += 1;
    }
    by_task
}

/// Writes one JSON line per episode.
pub fn write_episodes(path: &Path, episodes: &[EpisodeRecord]) -> Result<()> {
    crate::run::write_lines(path, episodes)
}

impl StepRecord {
    fn new(action: &Action, expert: Option<&Action>) -> Self {
        let beside = |e: &Action| {
            let [a, b] = [action.pose.rotation, e.pose.rotation].map(|q| q.as_dquat());
            ExpertStep {
                action: e.to_vector(),
                position_error_m: f64::from(action.pose.translation.distance(e.pose.translation)),
                rotation_error_deg: bridgevla_geom::rotation::angle_between(a, b).to_degrees(),
            }
        };
        Self {
            action: action.to_vector(),
            expert: expert.map(beside),
        }
    }
}

/// The simulator seed of evaluation episode `episode` of `seed` (disjoint from the
/// demo seeds of `bridgevla gen`, which hash the task name).
pub fn eval_seed(seed: usize, episode: usize) -> u64 {
    0x00e7_a100_0000_0000 | ((seed as u64) << 20) | episode as u64
}

/// Which scenes the episodes are set in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Scenes {
    /// Scenes no demo was recorded in ([`eval_seed`]): what every result quotes.
    #[default]
    HeldOut,
    /// The scenes of the demos of `bridgevla gen --seed gen_seed`: episode `e` of seed
    /// `s` is demo `s * episodes + e` of its task, so `--episodes N --seeds 1` replays
    /// the scenes a `train --demos N` run learnt from. Their gap to the held-out scenes
    /// is how much a policy learnt its demos rather than its tasks.
    Demos { gen_seed: u64 },
}

impl Scenes {
    /// The variation and simulator seed of episode `episode` of `seed`, of `episodes`
    /// per seed.
    pub fn scene(self, task: &Task, seed: usize, episode: usize, episodes: usize) -> (usize, u64) {
        let index = seed * episodes + episode;
        let sim_seed = match self {
            Scenes::HeldOut => eval_seed(seed, episode),
            Scenes::Demos { gen_seed } => {
                bridgevla_sim::demos::episode_seed(gen_seed, task.name(), index)
            }
        };
        (index % task.variations(), sim_seed)
    }

    /// The `gen --seed` whose demos' scenes these are; `None` for held-out scenes.
    pub fn demo_seed(self) -> Option<u64> {
        match self {
            Scenes::HeldOut => None,
            Scenes::Demos { gen_seed } => Some(gen_seed),
        }
    }
}

/// A model's first prediction of an episode, with what a picture of it names.
pub struct FirstPrediction {
    pub instruction: String,
    pub prediction: Prediction,
    /// Where the expert's first keyframe put the gripper (world frame).
    pub target: Option<WorldPoint>,
}

/// Which episodes an evaluation runs: per task, `episodes` for each of `seeds` seeds,
/// with cameras of `camera_size` px, under `perturbation`; each episode told to
/// `recorder` when there is one.
#[derive(Debug, Clone)]
pub struct Protocol {
    pub episodes: usize,
    pub seeds: usize,
    pub camera_size: usize,
    pub perturbation: Perturbation,
    pub recorder: Option<Arc<dyn Recorder>>,
    pub scenes: Scenes,
}

impl Protocol {
    /// Unperturbed held-out episodes, not recorded.
    pub fn new(episodes: usize, seeds: usize, camera_size: usize) -> Self {
        Self {
            episodes,
            seeds,
            camera_size,
            perturbation: Perturbation::None,
            recorder: None,
            scenes: Scenes::HeldOut,
        }
    }

    /// The same episodes set in the scenes of the demos `gen` recorded with `demos`
    /// (their seed, and the perturbations they were recorded under).
    pub fn in_scenes_of(self, demos: &GenSettings) -> Self {
        Self {
            scenes: Scenes::Demos {
                gen_seed: demos.seed,
            },
            perturbation: demos.perturbation.clone(),
            ..self
        }
    }
}

/// What one episode did: its success, its instruction and each action beside the
/// expert's.
pub struct EpisodeOutcome {
    pub success: bool,
    pub instruction: String,
    pub steps: Vec<StepRecord>,
}

/// One episode; `first_prediction` receives the model's first prediction (for pictures)
/// and `log` every step.
pub fn run_episode(
    agent: &Agent,
    task: &Task,
    variation: usize,
    sim_seed: u64,
    protocol: &Protocol,
    first_prediction: Option<&mut Option<FirstPrediction>>,
    mut log: Option<&mut dyn EpisodeLog>,
) -> Result<EpisodeOutcome> {
    let (size, perturbation) = (protocol.camera_size, &protocol.perturbation);
    let mut env = Env::perturbed(task.name(), variation, sim_seed, size, perturbation)?;
    let instruction = env.instructions().into_iter().next().unwrap_or_default();
    let expert = env.expert_actions().to_vec();
    let mut rng = ChaCha8Rng::seed_from_u64(sim_seed ^ 0x5eed);
    let mut keep = first_prediction;
    let mut steps = Vec::new();
    for k in 0..MAX_ACTIONS {
        // The scripted agents need no cameras, unless the episode is recorded.
        let mut observation = log.is_some().then(|| env.observe());
        let state = RobotState::at(env.gripper.open, k);
        let mut prediction = None;
        let action = match agent {
            Agent::Model(policy) => {
                let o = observation.get_or_insert_with(|| env.observe());
                let p = policy.act(&o.cameras, &instruction, state)?;
                prediction.insert(p).action
            }
            Agent::Remote(actor) => {
                let o = observation.get_or_insert_with(|| env.observe());
                let cloud = bridgevla_data::fused_cloud(&o.cameras)?;
                actor.act(cloud, &instruction, state)?
            }
            Agent::Expert => match expert.get(k) {
                Some(a) => *a,
                None => break,
            },
            Agent::Noop => Action::new(env.gripper_pose(), env.gripper.open, false),
            Agent::Random => bridgevla_sim::motion::random_action(&mut rng),
        };
        let record = StepRecord::new(&action, expert.get(k));
        let outcome = env.step(&action);
        if let (Some(log), Some(o)) = (log.as_deref_mut(), &observation) {
            log.step(&StepSeen {
                index: k,
                instruction: &instruction,
                cameras: &o.cameras,
                prediction: prediction.as_ref(),
                action: &action,
                expert: expert.get(k),
                beside_expert: record.expert.as_ref(),
                failure: outcome.failure.as_deref(),
            })?;
        }
        steps.push(record);
        if let (Some(slot), Some(prediction)) = (keep.take(), prediction) {
            *slot = Some(FirstPrediction {
                instruction: instruction.clone(),
                prediction,
                target: expert.first().map(|a| WorldPoint(a.pose.translation)),
            });
        }
        if outcome.done {
            break;
        }
    }
    Ok(EpisodeOutcome {
        success: env.success(),
        instruction,
        steps,
    })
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
    let records = (0..total)
        .into_par_iter()
        .map(|i| {
            let (t, s, e) = (i / (seeds * episodes), i / episodes % seeds, i % episodes);
            let task = tasks[t];
            let (variation, sim_seed) = protocol.scenes.scene(task, s, e, episodes);
            let mut first = None;
            let want_picture = pictures.is_some() && s == 0 && e == 0;
            let slot = if want_picture { Some(&mut first) } else { None };
            let mut log = match &protocol.recorder {
                Some(recorder) => Some(recorder.open(&EpisodeId {
                    task: task.name(),
                    setting: &protocol.perturbation.name(),
                    seed: s,
                    episode: e,
                    variation,
                })?),
                None => None,
            };
            let open = log.as_mut().map(|l| &mut **l as &mut dyn EpisodeLog);
            let outcome = run_episode(agent, task, variation, sim_seed, protocol, slot, open)?;
            if let Some(log) = log {
                log.finish(outcome.success)?;
            }
            if let (Some(dir), Some(first), Agent::Model(policy)) = (pictures, first, agent) {
                let path = dir.join(format!("{}.png", task.name()));
                picture(&path, task.name(), policy, &first)?;
            }
            progress();
            Ok(EpisodeRecord {
                task: task.name().to_string(),
                seed: s,
                episode: e,
                variation,
                instruction: outcome.instruction,
                success: outcome.success,
                steps: outcome.steps,
            })
        })
        .collect::<Result<Vec<EpisodeRecord>>>()?;
    let mut wins = vec![0usize; tasks.len() * seeds];
    for (i, record) in records.iter().enumerate() {
        wins[i / episodes] += usize::from(record.success);
    }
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
    let view_fusion = match agent {
        Agent::Model(policy) => Some(policy.view_fusion.name()),
        _ => None,
    };
    Ok(EvalReport {
        tasks: tasks_out,
        mean,
        view_fusion,
        demo_scenes: protocol.scenes.demo_seed(),
        variations: None,
        episodes: records,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episodes_of(agent: &Agent) -> Vec<EpisodeRecord> {
        let tasks = [bridgevla_sim::tasks::by_name("open_drawer").expect("a task")];
        let report =
            evaluate(agent, &tasks, &Protocol::new(2, 2, 16), None, &|| {}).expect("an evaluation");
        report.episodes
    }

    #[test]
    fn the_expert_never_departs_and_doing_nothing_departs_at_once() {
        let expert = episodes_of(&Agent::Expert);
        assert_eq!(expert.len(), 4);
        let order: Vec<_> = expert.iter().map(|r| (r.seed, r.episode)).collect();
        assert_eq!(order, [(0, 0), (0, 1), (1, 0), (1, 1)]);
        for record in &expert {
            assert!(record.success);
            assert_eq!(record.departure(), None);
            let mut errors = record.steps.iter().map(|s| s.expert.as_ref());
            assert!(errors.all(|e| e.is_some_and(|e| e.position_error_m == 0.0)));
            assert!(!record.instruction.is_empty());
        }
        for record in episodes_of(&Agent::Noop) {
            assert!(!record.success);
            let departure = record.departure().map(|d| d.step);
            assert_eq!(departure, Some(0));
            assert_eq!(record.steps.len(), MAX_ACTIONS);
            let first = record.steps[0].expert.as_ref().map(|e| e.position_error_m);
            assert!(first.is_some_and(|d| d > DEPARTURE_M));
        }
        // Counted per task by that step, the successes left out.
        let noop = episodes_of(&Agent::Noop);
        let counts = departures(&noop);
        let at_once = Departure {
            step: 0,
            miss: Miss::Far,
        };
        assert_eq!(counts["open_drawer"], BTreeMap::from([(Some(at_once), 4)]));
        assert!(departures(&expert).is_empty());
    }

    #[test]
    fn demo_scenes_are_the_scenes_gen_recorded_and_held_out_ones_are_not() {
        use bridgevla_data::episode::{Episode, LazyEpisode};
        use bridgevla_sim::demos::generate_episode;
        let task = bridgevla_sim::tasks::by_name("push_buttons").expect("a task");
        let tmp = tempfile::tempdir().expect("a temporary folder");
        let settings = GenSettings {
            seed: 7,
            image_size: 16,
            perturbation: Perturbation::None,
        };
        let demos = Scenes::Demos { gen_seed: 7 };
        let (episodes, seeds) = (2, 2);
        for index in 0..episodes * seeds {
            generate_episode(task, index, &settings, tmp.path()).expect("a demo");
            let dir = Episode::dir(tmp.path(), task.name(), index);
            let demo = LazyEpisode::open(&dir).expect("the demo").episode;
            let (s, e) = (index / episodes, index % episodes);
            assert_eq!(
                demos.scene(task, s, e, episodes),
                (demo.variation, demo.seed)
            );
            let held_out = Scenes::HeldOut.scene(task, s, e, episodes);
            assert_eq!(held_out.0, demo.variation, "the variations cycle alike");
            assert_ne!(held_out.1, demo.seed, "episode {index}");
        }
        let protocol = Protocol::new(episodes, seeds, 16).in_scenes_of(&settings);
        assert_eq!(protocol.scenes, demos);
        let report = evaluate(&Agent::Expert, &[task], &protocol, None, &|| {}).expect("it runs");
        assert_eq!(report.demo_scenes, Some(7));
        assert!(report.episodes.iter().all(|r| r.success));
    }

    #[test]
    fn a_miss_is_named_by_its_largest_error() {
        let open = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0];
        let closed = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0];
        let step = |m: f64, deg: f64, action| StepRecord {
            action,
            expert: Some(ExpertStep {
                action: open,
                position_error_m: m,
                rotation_error_deg: deg,
            }),
        };
        let cases = [
            (step(0.2, 90.0, closed), Some(Miss::Far)),
            (step(0.05, 90.0, closed), Some(Miss::Near)),
            (step(0.01, 20.0, closed), Some(Miss::Turn)),
            (step(0.01, 5.0, closed), Some(Miss::Gripper)),
            (step(0.01, 5.0, open), None),
        ];
        for (s, miss) in &cases {
            assert_eq!(Miss::of(s), *miss, "{s:?}");
        }
        let past_the_plan = StepRecord {
            action: closed,
            expert: None,
        };
        assert_eq!(Miss::of(&past_the_plan), None);
        // The first step that misses is the departure.
        let record = EpisodeRecord {
            task: "t".into(),
            seed: 0,
            episode: 0,
            variation: 0,
            instruction: String::new(),
            success: false,
            steps: vec![
                step(0.0, 0.0, open),
                step(0.01, 20.0, open),
                step(0.2, 0.0, open),
            ],
        };
        let turn = Departure {
            step: 1,
            miss: Miss::Turn,
        };
        assert_eq!(record.departure(), Some(turn));
    }
}
