use bridgevla_geom::FileError;
use std::path::{Path, PathBuf};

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

impl DataError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        FileError::new(path, source).into()
    }

    pub(crate) fn image(path: &Path, source: image::ImageError) -> Self {
        FileError::new(path, Box::new(source)).into()
    }

    pub(crate) fn json(path: &Path, source: serde_json::Error) -> Self {
        FileError::new(path, source).into()
    }
}
