//! What `eval --record` hears of each episode: a [`Recorder`] opens one [`EpisodeLog`]
//! per episode, which is told every keyframe step and then the success check. The
//! evaluation knows nothing of a file format; `bridgevla-record` writes rerun files.

use crate::Result;
use crate::eval::ExpertStep;
use bridgevla_data::CameraFrame;
use bridgevla_policy::Prediction;
use bridgevla_sim::Action;

/// Which episode of an evaluation a log is for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EpisodeId<'a> {
    pub task: &'a str,
    /// The perturbation's name (`none` unperturbed, as in a suite's settings).
    pub setting: &'a str,
    pub seed: usize,
    pub episode: usize,
    pub variation: usize,
}

/// One keyframe step as the agent met it.
pub struct StepSeen<'a> {
    /// 0 for the episode's first action.
    pub index: usize,
    pub instruction: &'a str,
    /// The cameras before the action (base frame).
    pub cameras: &'a [CameraFrame],
    /// The model's prediction, both passes' views and heatmaps (a local model only).
    pub prediction: Option<&'a Prediction>,
    pub action: &'a Action,
    /// The expert's keyframe of this index, planned at reset, if its plan is that long.
    pub expert: Option<&'a Action>,
    /// How far the action is from that keyframe (what `eval_episodes.jsonl` records).
    pub beside_expert: Option<&'a ExpertStep>,
    /// Why the episode failed at this step (a motion failure), if it did.
    pub failure: Option<&'a str>,
}

/// Opens a log per episode; shared by the episodes running in parallel.
pub trait Recorder: Send + Sync + std::fmt::Debug {
    fn open(&self, episode: &EpisodeId<'_>) -> Result<Box<dyn EpisodeLog>>;
}

/// One episode's log.
pub trait EpisodeLog {
    fn step(&mut self, step: &StepSeen<'_>) -> Result<()>;
    /// The end of the episode: its success check. Called once, after the last step.
    fn finish(self: Box<Self>, success: bool) -> Result<()>;
}
