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

/// The entry of `all` whose `name_of` is `name`; otherwise the names of all, joined by
/// commas, for the caller's error message.
pub fn by_name<T: Copy>(
    all: &[T],
    name_of: fn(T) -> &'static str,
    name: &str,
) -> Result<T, String> {
    all.iter()
        .copied()
        .find(|&t| name_of(t) == name)
        .ok_or_else(|| {
            let names: Vec<&str> = all.iter().map(|&t| name_of(t)).collect();
            names.join(", ")
        })
}
