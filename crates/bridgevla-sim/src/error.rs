/// Errors of the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("unknown task {name:?} (known: {known})")]
    UnknownTask { name: String, known: String },
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error("task setup: {0}")]
    Task(String),
    #[error(transparent)]
    Data(#[from] bridgevla_data::DataError),
    #[error(transparent)]
    Io(#[from] bridgevla_geom::FileError<std::io::Error>),
}
