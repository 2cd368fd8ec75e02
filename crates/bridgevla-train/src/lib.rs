//! `bridgevla-train`: learning BridgeVLA from demonstrations and measuring it.
//!
//! - [`samples`]: training samples from episodes on disk (keyframes, demo
//!   augmentation, fused clouds, targets).
//! - [`inputs`]: one sample -> the two passes' views, target heatmaps and labels
//!   (joint rigid augmentation, zoom around the target plus noise).
//! - [`optim`]: AdamW with a saveable state, warmup + cosine schedule, clipping.
//! - [`ema`]: the moving average of the weights that `train --ema` evaluates and saves.
//! - [`config`]: what defines a run, its defaults and checks.
//! - [`run`]: the run folder (config, checkpoints, metrics, evaluations).
//! - [`learner`]: model + optimiser, how a run gets one, the training steps.
//! - [`train`]: the training loop (batches from a private loader, in step order).
//! - [`policy`]: coarse-to-fine inference, observation -> action.
//! - [`eval`]: the evaluation protocol against `bridgevla-sim`.
//! - [`validate`]: per-keyframe errors on held-out demos, without the simulator.
//! - [`variations`]: success in the variations a run's demos show against the others.
//! - [`suite`]: the generalisation suites (COLOSSEUM's factors, GemBench's levels).
//! - [`recipe`]: the measured recipes as named, versioned presets.
//! - [`record`]: what an episode's recorder (`eval --record`) is told.

pub mod colour_swap;
pub mod config;
pub mod ema;
mod error;
pub mod eval;
pub mod inputs;
pub mod learner;
mod loader;
pub mod optim;
pub mod plot;
pub mod recipe;
pub mod record;
pub mod run;
pub mod samples;
pub mod suite;
pub mod train;
pub mod validate;
pub mod variations;

pub use bridgevla_policy::{Policy, Prediction};
pub use error::TrainError;

pub type Result<T, E = TrainError> = std::result::Result<T, E>;
