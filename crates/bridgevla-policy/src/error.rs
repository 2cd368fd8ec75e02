/// Errors of acting: a checkpoint that does not load, an observation the policy cannot
/// use (each names the problem).
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error(transparent)]
    Model(#[from] bridgevla_model::ModelError),
    #[error(transparent)]
    Data(#[from] bridgevla_data::DataError),
    #[error(transparent)]
    Geom(#[from] bridgevla_geom::GeomError),
    #[error(transparent)]
    Tensor(#[from] candle_core::Error),
    /// An observation the policy cannot act on.
    #[error("{0}")]
    Observation(String),
    /// Nothing of the observation lies inside the workspace the policy was trained on.
    #[error("the observation has no point inside the workspace")]
    EmptyWorkspace,
    /// The policy's prompt carries the step, and the request does not say it.
    #[error("{0}")]
    NeedsActionsTaken(String),
}
