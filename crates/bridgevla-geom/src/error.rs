use std::path::PathBuf;

/// Everything that can go wrong in geometry code; each variant names the offending value.
#[derive(Debug, thiserror::Error)]
pub enum GeomError {
    #[error("point {index} of the cloud has a non-finite coordinate ({x}, {y}, {z})")]
    NonFinitePoint {
        index: usize,
        x: f32,
        y: f32,
        z: f32,
    },
    #[error(
        "invalid workspace bounds: min {min:?} must be finite and strictly below max {max:?} on every axis"
    )]
    InvalidBounds { min: [f32; 3], max: [f32; 3] },
    #[error("{what}: expected {expected} values, got {actual}")]
    WrongLength {
        what: &'static str,
        expected: usize,
        actual: usize,
    },
    #[error("{what} must be finite, got {value}")]
    NonFinite { what: &'static str, value: f32 },
    #[error("{what} must be positive, got {value}")]
    NotPositive { what: &'static str, value: f64 },
    #[error(
        "pose matrix is not rigid: its 3x3 block is {deviation} away from orthonormal, determinant {determinant}"
    )]
    NotRigid { deviation: f32, determinant: f32 },
    #[error("quaternion {0:?} (xyzw) has zero or non-finite norm")]
    DegenerateQuaternion([f64; 4]),
    #[error("rotation bin {bin} on axis {axis} is outside 0..{bins}")]
    BinOutOfRange {
        axis: usize,
        bin: usize,
        bins: usize,
    },
    #[error("heatmap of view {view} has a non-finite value {value} at pixel {index}")]
    NonFiniteHeatmap {
        view: &'static str,
        index: usize,
        value: f32,
    },
    #[error(
        "target at pixel ({u:.2}, {v:.2}) lies outside the {size}x{size} view: its heatmap would be empty"
    )]
    TargetOutsideView { u: f32, v: f32, size: usize },
    #[error("unknown {what} {name:?}: choose one of {choices}")]
    UnknownName {
        what: &'static str,
        name: String,
        choices: String,
    },
    #[error("{path}: {message}")]
    Ply { path: PathBuf, message: String },
    #[error(transparent)]
    Io(#[from] FileError<std::io::Error>),
}

/// What went wrong with one file: its path, and the cause kept as the source. The
/// errors of every crate that reads or writes files wrap it, so that each names the
/// file the same way.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {source}")]
pub struct FileError<E> {
    pub path: PathBuf,
    #[source]
    pub source: E,
}

impl<E> FileError<E> {
    pub fn new(path: impl Into<PathBuf>, source: E) -> Self {
        Self {
            path: path.into(),
            source,
        }
    }
}

/// Names the file a fallible file operation was about: `std::fs::read(p).with_path(p)?`
/// turns its error into a [`FileError`], which `?` turns into whichever crate error wraps
/// one. (`.map_err(Box::new)` first keeps a large cause small.)
pub trait WithPath<T, E> {
    fn with_path(self, path: impl Into<PathBuf>) -> std::result::Result<T, FileError<E>>;
}

impl<T, E> WithPath<T, E> for std::result::Result<T, E> {
    fn with_path(self, path: impl Into<PathBuf>) -> std::result::Result<T, FileError<E>> {
        self.map_err(|source| FileError::new(path, source))
    }
}

/// The entry of `all` whose `name_of` is `name`; otherwise the names of all, joined by
/// commas, for the caller's error message.
pub fn choice_by_name<T: Copy>(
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
