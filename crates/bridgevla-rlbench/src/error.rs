use bridgevla_geom::FileError;
use std::path::PathBuf;

/// What can go wrong reading RLBench's files; each names the file and the problem.
#[derive(Debug, thiserror::Error)]
pub enum RlbenchError {
    #[error(transparent)]
    Io(#[from] FileError<std::io::Error>),
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error(transparent)]
    Data(#[from] bridgevla_data::DataError),
    /// A crash-safe folder write failed (the message names the path).
    #[error(transparent)]
    Write(#[from] std::io::Error),
}

impl RlbenchError {
    pub(crate) fn invalid(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Self::Invalid {
            path: path.into(),
            message: message.into(),
        }
    }
}
