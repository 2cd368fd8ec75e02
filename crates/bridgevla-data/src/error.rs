use std::path::PathBuf;

/// Everything that can go wrong reading or writing data; each names the file and the problem.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Image {
        path: PathBuf,
        #[source]
        source: Box<image::ImageError>,
    },
    #[error("{path}: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("episode {path} is inconsistent: {message}")]
    Inconsistent { path: PathBuf, message: String },
    #[error("{0}")]
    Invalid(String),
}
