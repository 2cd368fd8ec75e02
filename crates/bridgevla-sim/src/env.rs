//! The RLBench-like environment: reset a task variation from a seed, observe, step with
//! keyframe actions, and record episodes in the on-disk format the trainer reads.

use crate::Result;
use crate::camera::{CAMERA_NAMES, CameraRig};
use crate::gripper::{Gripper, top_down};
use crate::motion::{Action, FrameInfo, execute};
use crate::perturb::{self, Perturbation, Target};
use crate::scene::Scene;
use crate::tasks::{self, Task, TaskInstance};
use bridgevla_data::{CameraFrame, Episode, Frame};
use bridgevla_geom::Pose;
use glam::Vec3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The gripper's pose at the start of every episode (above the table, pointing down).
pub fn home_pose() -> Pose {
    top_down(Vec3::new(0.25, 0.0, 1.2), 0.0)
}

/// The reference's evaluation limit: at most 25 keyframe actions per episode.
pub const MAX_ACTIONS: usize = 25;
/// Mixed into an episode's seed for its perturbations' random stream.
const PERTURBATION_STREAM: u64 = 0x9e37_79b9_7f4a_7c15;
/// Physics steps to let the scene come to rest after a reset.
const SETTLE_STEPS: usize = 200;

/// What the policy sees.
#[derive(Debug, Clone)]
pub struct Observation {
    pub cameras: Vec<CameraFrame>,
    pub gripper_pose: Pose,
    pub gripper_open: bool,
}

/// The result of one action.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutcome {
    pub success: bool,
    /// The episode is over: success, a motion failure, or the action budget spent.
    pub done: bool,
    /// Why the episode failed, when it did.
    pub failure: Option<String>,
}

/// One task episode in the simulator.
pub struct Env {
    pub scene: Scene,
    pub gripper: Gripper,
    pub task: &'static Task,
    pub variation: usize,
    pub seed: u64,
    instance: TaskInstance,
    /// The expert's actions in the robot's base frame.
    expert: Vec<Action>,
    rig: CameraRig,
    actions_taken: usize,
    success: bool,
    failure: Option<String>,
}

impl Env {
    /// Builds `task`'s `variation` with object placement drawn from `seed`, and lets the
    /// scene settle.
    pub fn new(task: &str, variation: usize, seed: u64, camera_size: usize) -> Result<Self> {
        Self::perturbed(task, variation, seed, camera_size, &Perturbation::None)
    }

    /// [`Env::new`] under `perturbation`, drawn from its own stream of `seed` (the
    /// placement is [`Env::new`]'s).
    pub fn perturbed(
        task: &str,
        variation: usize,
        seed: u64,
        camera_size: usize,
        perturbation: &Perturbation,
    ) -> Result<Self> {
        let task = tasks::by_name(task)?;
        let mut rig = CameraRig::rlbench(camera_size)?;
        let mut scene = Scene::new();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let instance = task.build(&mut scene, variation, &mut rng)?;
        if *perturbation != Perturbation::None {
            let roles = task.roles(&scene, variation)?;
            let instruction = task.instructions(variation).join(" ");
            let mut target = Target {
                scene: &mut scene,
                rig: &mut rig,
                roles: &roles,
                expert: &instance.expert,
                instruction: &instruction,
            };
            let mut stream = ChaCha8Rng::seed_from_u64(seed ^ PERTURBATION_STREAM);
            perturb::apply(perturbation, &mut target, &mut stream)?;
        }
        // The robot's home is in its base frame.
        let gripper = Gripper::spawn(&mut scene, rig.to_world(&home_pose()));
        let expert = instance
            .expert
            .iter()
            .map(|a| Action::new(rig.to_base(&a.pose), a.gripper_open, a.ignore_collisions))
            .collect();
        scene.settle(SETTLE_STEPS);
        let mut env = Self {
            scene,
            gripper,
            task,
            variation,
            seed,
            instance,
            expert,
            rig,
            actions_taken: 0,
            success: false,
            failure: None,
        };
        env.success = env.check_success();
        Ok(env)
    }

    fn check_success(&self) -> bool {
        (self.instance.success)(&self.scene, &self.gripper)
    }

    /// The instruction phrasings of this episode's variation.
    pub fn instructions(&self) -> Vec<String> {
        self.task.instructions(self.variation)
    }

    /// The scripted expert's keyframe actions for this episode (base frame).
    pub fn expert_actions(&self) -> &[Action] {
        &self.expert
    }

    /// The gripper's pose in the robot's base frame.
    pub fn gripper_pose(&self) -> Pose {
        self.rig.to_base(&self.gripper.pose(&self.scene))
    }

    pub fn success(&self) -> bool {
        self.success
    }

    pub fn failure(&self) -> Option<&str> {
        self.failure.as_deref()
    }

    pub fn camera_rig(&self) -> &CameraRig {
        &self.rig
    }

    /// The current observation (all cameras rendered), in the robot's base frame.
    pub fn observe(&self) -> Observation {
        let pose = self.gripper.pose(&self.scene);
        Observation {
            cameras: self.rig.render(&self.scene, &pose),
            gripper_pose: self.rig.to_base(&pose),
            gripper_open: self.gripper.open,
        }
    }

    fn done(&self) -> bool {
        self.success || self.failure.is_some() || self.actions_taken >= MAX_ACTIONS
    }

    /// Carries out one keyframe action (base frame), calling `on_frame` at every
    /// recorded frame. Success is checked at every frame and latches, as RLBench checks
    /// it every step.
    pub fn step_with(
        &mut self,
        action: &Action,
        on_frame: &mut dyn FnMut(&Scene, &Gripper, FrameInfo),
    ) -> StepOutcome {
        if !self.done() {
            self.actions_taken += 1;
            let instance = &self.instance;
            let mut success = false;
            let world = Action {
                pose: self.rig.to_world(&action.pose),
                ..*action
            };
            let result = execute(
                &mut self.scene,
                &mut self.gripper,
                &world,
                &mut |s, g, info| {
                    success |= (instance.success)(s, g);
                    on_frame(s, g, info);
                },
            );
            self.success |= success;
            if let Err(failure) = result {
                self.failure = Some(failure.to_string());
            } else if !self.success {
                // Let released objects come to rest before the final check.
                self.scene.settle(60);
                self.success = self.check_success();
            }
        }
        StepOutcome {
            success: self.success,
            done: self.done(),
            failure: self.failure.clone(),
        }
    }

    /// Carries out one keyframe action without recording.
    pub fn step(&mut self, action: &Action) -> StepOutcome {
        self.step_with(action, &mut |_, _, _| {})
    }
}

/// One recorded frame: the gripper's state and every camera (base frame).
fn record_frame(rig: &CameraRig, scene: &Scene, gripper: &Gripper, info: FrameInfo) -> Frame {
    let pose = gripper.pose(scene);
    Frame {
        gripper_pose: rig.to_base(&pose),
        gripper_open: gripper.open,
        joint_velocities: info.twist.to_vec(),
        ignore_collisions: info.ignore_collisions,
        cameras: rig.render(scene, &pose),
    }
}

/// An expert demonstration and where its keyframes landed in the recording.
#[derive(Debug, Clone)]
pub struct Demo {
    pub episode: Episode,
    /// The frame index at which each expert action completed.
    pub expert_keyframes: Vec<usize>,
    pub success: bool,
    pub failure: Option<String>,
}

/// Runs the scripted expert on `task`/`variation`/`seed` under `perturbation` and
/// records every frame.
pub fn record_expert(
    task: &str,
    variation: usize,
    seed: u64,
    camera_size: usize,
    perturbation: &Perturbation,
) -> Result<Demo> {
    let mut env = Env::perturbed(task, variation, seed, camera_size, perturbation)?;
    let actions = env.expert_actions().to_vec();
    let rig = env.rig.clone();
    let at_rest = FrameInfo {
        twist: [0.0; 6],
        ignore_collisions: false,
    };
    let first = record_frame(&rig, &env.scene, &env.gripper, at_rest);
    let mut frames = vec![first];
    let mut expert_keyframes = Vec::with_capacity(actions.len());
    for action in &actions {
        let mut new_frames = Vec::new();
        let outcome = env.step_with(action, &mut |scene, gripper, info| {
            new_frames.push(record_frame(&rig, scene, gripper, info));
        });
        frames.extend(new_frames);
        expert_keyframes.push(frames.len() - 1);
        if outcome.done {
            break;
        }
    }
    Ok(Demo {
        episode: Episode {
            task: env.task.name().to_string(),
            variation,
            instructions: env.instructions(),
            seed,
            camera_names: CAMERA_NAMES.iter().map(|s| s.to_string()).collect(),
            frames,
        },
        expert_keyframes,
        success: env.success(),
        failure: env.failure().map(str::to_string),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gripper::top_down;

    #[test]
    fn bad_requests_are_reported() {
        let err = Env::new("no_such_task", 0, 0, 32)
            .err()
            .map(|e| e.to_string());
        assert!(err.is_some_and(|e| e.contains("no_such_task")));
        let err = Env::new("open_drawer", 99, 0, 32)
            .err()
            .map(|e| e.to_string());
        assert!(
            err.is_some_and(|e| e.contains("99") && e.contains("0..3")),
            ""
        );
        let err = Env::new("open_drawer", 0, 0, 4)
            .err()
            .map(|e| e.to_string());
        assert!(err.is_some_and(|e| e.contains("4 px")));
        let err = Action::from_vector([0.0, 0.0, f32::NAN, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0]);
        assert!(err.is_err_and(|e| e.to_string().contains("NaN")));
    }

    #[test]
    fn out_of_workspace_target_ends_the_episode() {
        let mut env = Env::new("stack_blocks", 0, 1, 16).unwrap();
        let action = Action::new(top_down(Vec3::new(2.0, 0.0, 1.0), 0.0), true, false);
        let outcome = env.step(&action);
        assert!(outcome.done && !outcome.success);
        assert!(
            outcome
                .failure
                .is_some_and(|f| f.contains("outside the workspace"))
        );
    }

    #[test]
    fn recording_is_deterministic() {
        let a =
            record_expert("slide_block_to_color_target", 1, 5, 16, &Perturbation::None).unwrap();
        let b =
            record_expert("slide_block_to_color_target", 1, 5, 16, &Perturbation::None).unwrap();
        assert_eq!(a.episode, b.episode);
    }

    /// Doing nothing, or moving at random, does not pass any task's success check.
    #[test]
    fn idle_and_random_policies_fail() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for task in tasks::all() {
            for seed in 0..2u64 {
                let mut idle = Env::new(task.name(), 0, seed, 16).unwrap();
                let stay = Action::new(idle.gripper.pose(&idle.scene), true, false);
                for _ in 0..3 {
                    idle.step(&stay);
                }
                assert!(
                    !idle.success(),
                    "{} seed {seed}: idle policy succeeded",
                    task.name()
                );
                let mut random = Env::new(task.name(), 0, seed, 16).unwrap();
                for _ in 0..6 {
                    let action = crate::motion::random_action(&mut rng);
                    if random.step(&action).done {
                        break;
                    }
                }
                assert!(
                    !random.success(),
                    "{} seed {seed}: random policy succeeded",
                    task.name()
                );
            }
        }
    }
}
