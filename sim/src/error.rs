//! The simulator's one error type: bad arguments, or a failure writing the capture.

use std::path::PathBuf;

/// Result with the simulator's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Why a simulation could not be written.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An argument is out of range or malformed (an unknown preset, a NaN origin, ...).
    #[error("invalid simulation argument: {0}")]
    Argument(String),
    /// Writing a capture file failed at the operating-system level.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// Encoding an image failed.
    #[error("{path}: cannot encode image: {message}")]
    Image { path: PathBuf, message: String },
    /// A pipeline writer (rig.json, TUM, E57, frames.csv) refused or failed.
    #[error(transparent)]
    Pipeline(#[from] flyscan_pipeline::Error),
}

impl Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}
