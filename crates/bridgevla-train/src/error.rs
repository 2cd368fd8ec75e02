use std::path::PathBuf;

/// Errors of training and evaluation.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Model(#[from] bridgevla_model::ModelError),
    #[error(transparent)]
    Data(#[from] bridgevla_data::DataError),
    #[error(transparent)]
    Sim(#[from] bridgevla_sim::SimError),
    #[error(transparent)]
    Geom(#[from] bridgevla_geom::GeomError),
    #[error(transparent)]
    Tensor(#[from] candle_core::Error),
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("{0}")]
    Invalid(String),
}

impl TrainError {
    pub(crate) fn io(path: &std::path::Path, e: impl std::fmt::Display) -> Self {
        Self::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        }
    }
}
