//! BridgeVLA's data on disk and in memory: keyframe [`Action`]s, episodes in the
//! RLBench/PerAct layout,
//! the reference's keyframe heuristic, the (start, keyframe) training pairs, 2D grounding
//! datasets (RoboPoint, COCO, JSONL), and pictures written crash-safely.

pub mod action;
pub mod episode;
mod error;
pub mod grounding;
pub mod keyframes;
pub mod picture;

pub use action::Action;
pub use episode::{
    CameraFrame, Episode, Frame, LazyEpisode, fused_cloud, read_episode, write_episode,
    write_episode_json,
};
pub use error::DataError;
pub use keyframes::{keyframes, training_pairs};

/// Result type of this crate.
pub type Result<T, E = DataError> = std::result::Result<T, E>;
