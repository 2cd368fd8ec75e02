use bridgevla_geom::FileError;
use bridgevla_model::TokenizerError;
use std::path::{Path, PathBuf};

/// Errors of training and evaluation; those about a file name it and keep the error
/// that caused them as their source.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Model(#[from] bridgevla_model::ModelError),
    #[error(transparent)]
    Data(#[from] bridgevla_data::DataError),
    #[error(transparent)]
    Sim(#[from] bridgevla_sim::SimError),
    #[error(transparent)]
    Policy(#[from] bridgevla_policy::PolicyError),
    #[error(transparent)]
    Geom(#[from] bridgevla_geom::GeomError),
    #[error(transparent)]
    Tensor(#[from] candle_core::Error),
    #[error(transparent)]
    Io(#[from] FileError<std::io::Error>),
    #[error("{path} is not valid JSON of the kind expected: {source}")]
    Json {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error(transparent)]
    Image(#[from] FileError<Box<image::ImageError>>),
    /// Drawing a picture failed (plotters).
    #[error("{path}: drawing failed: {source}")]
    Plot {
        path: PathBuf,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// An episode's recording (`eval --record`) could not be written.
    #[error("cannot write the recording {path}: {source}")]
    Record {
        path: PathBuf,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error(transparent)]
    Tensors(#[from] FileError<Box<candle_core::Error>>),
    #[error(transparent)]
    Tokenizer(#[from] FileError<TokenizerError>),
    /// A step of a crash-safe file or folder replacement ([`bridgevla_geom::atomic`]);
    /// its message names the path.
    #[error("{0}")]
    Files(#[from] std::io::Error),
    #[error("{0}")]
    Invalid(String),
}

impl TrainError {
    pub(crate) fn json(path: &Path, source: serde_json::Error) -> Self {
        Self::Json {
            path: path.to_path_buf(),
            source,
        }
    }

    pub(crate) fn plot(
        path: &Path,
        source: impl std::error::Error + Send + Sync + 'static,
    ) -> Self {
        Self::Plot {
            path: path.to_path_buf(),
            source: Box::new(source),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bridgevla_geom::WithPath;
    use std::error::Error;

    #[test]
    fn file_errors_name_the_file_and_keep_their_source() {
        let path = Path::new("/nonexistent/config.json");
        let e: TrainError = std::fs::read_to_string(path)
            .with_path(path)
            .unwrap_err()
            .into();
        assert!(e.to_string().contains("/nonexistent/config.json"), "{e}");
        let io = e.source().and_then(|s| s.downcast_ref::<std::io::Error>());
        assert_eq!(io.map(|s| s.kind()), Some(std::io::ErrorKind::NotFound));
        let e = TrainError::json(path, serde_json::from_str::<u32>("x").unwrap_err());
        assert!(
            e.source()
                .and_then(|s| s.downcast_ref::<serde_json::Error>())
                .is_some()
        );
        // Boxed, to keep the error small.
        let e: TrainError = (image::open(path).map_err(Box::new).with_path(path))
            .unwrap_err()
            .into();
        let boxed = e
            .source()
            .and_then(|s| s.downcast_ref::<Box<image::ImageError>>());
        assert!(boxed.is_some(), "{e:?}");
    }
}
