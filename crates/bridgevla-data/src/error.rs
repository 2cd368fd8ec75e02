use bridgevla_geom::FileError;
use std::path::PathBuf;

/// Everything that can go wrong reading or writing data; each names the file and the problem.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error(transparent)]
    Io(#[from] FileError<std::io::Error>),
    #[error(transparent)]
    Image(#[from] FileError<Box<image::ImageError>>),
    #[error(transparent)]
    Json(#[from] FileError<serde_json::Error>),
    #[error("episode {path} is inconsistent: {message}")]
    Inconsistent { path: PathBuf, message: String },
    #[error("{0}")]
    Invalid(String),
}
