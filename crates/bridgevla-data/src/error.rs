use std::path::PathBuf;

/// Everything that can go wrong reading or writing data; each names the file and the problem.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("episode {path} is inconsistent: {message}")]
    Inconsistent { path: PathBuf, message: String },
    #[error("{0}")]
    Invalid(String),
}
