//! `bridgevla-sim`: the built-in manipulation benchmark.
//!
//! A rapier3d tabletop with a kinematic parallel-jaw gripper ([`gripper`]), a motion
//! executor that plans collision-free paths for keyframe actions ([`motion`]), RGB-D
//! cameras ray cast against the physics scene ([`camera`]), tasks with randomised
//! placement, language variations, scripted experts and physical success checks
//! ([`tasks`]), the RLBench-like environment and demo recorder ([`env`], [`demos`]),
//! and labelled scenes for grounding pre-training ([`grounding`]).

pub mod camera;
pub mod demos;
pub mod env;
mod error;
pub mod gripper;
pub mod grounding;
pub mod motion;
pub mod perturb;
pub mod scene;
pub mod tasks;
pub mod texture;

pub use camera::{CAMERA_NAMES, CameraRig};
pub use env::{Demo, Env, Observation, StepOutcome, record_expert};
pub use error::SimError;
pub use motion::Action;
pub use tasks::{Task, all as all_tasks, by_name as task_by_name, gembench as gembench_levels};

pub type Result<T, E = SimError> = std::result::Result<T, E>;
