use bridgevla_geom::FileError;
use std::path::PathBuf;

/// Everything that can go wrong in the model crate; each variant names the offending value.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("invalid model configuration: {0}")]
    Config(String),
    #[error(transparent)]
    Io(#[from] FileError<std::io::Error>),
    #[error(transparent)]
    TensorFile(#[from] FileError<Box<candle_core::Error>>),
    #[error(transparent)]
    TokenizerFile(#[from] FileError<TokenizerError>),
    #[error("checkpoint {path}: {message}")]
    Checkpoint { path: PathBuf, message: String },
    #[error("tensor {name}: expected shape {expected:?}, the checkpoint has {actual:?}")]
    Shape {
        name: String,
        expected: Vec<usize>,
        actual: Vec<usize>,
    },
    #[error("tensor {0} is missing from the checkpoint")]
    Missing(String),
    #[error("the checkpoint has tensors this model does not use: {0}")]
    Unknown(String),
    #[error("tokenizer: {0}")]
    Tokenizer(String),
    #[error("input: {0}")]
    Input(String),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// The tokenizers crate's error: a boxed error, which is not itself an `Error` type, so
/// that it can be a [`FileError`]'s source.
#[derive(Debug, thiserror::Error)]
#[error(transparent)]
pub struct TokenizerError(pub tokenizers::Error);
