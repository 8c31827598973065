//! The one error type of the pipeline crate. Each variant says whose fault a failure is:
//! the input breaks a format or a rule (`Invalid`), the file system (`Io`), an input we do not
//! support (`Unsupported`). "No solution" (too few features, no convergence) is not an error:
//! stages return it as a value their caller handles.

use std::path::{Path, PathBuf};

/// Result with the pipeline's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Why a pipeline call failed, naming the file where one is involved.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Reading or writing a file failed at the operating-system level.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The input breaks its format or a rule of flyscan's (bad magic, truncation, NaN, time
    /// going backwards, counts that disagree, ...).
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    /// The input is well formed but asks for something flyscan does not do.
    #[error("{path}: unsupported: {message}")]
    Unsupported { path: PathBuf, message: String },
    /// A stage cannot run with what it was given (too few features, no overlap in time, a
    /// missing extrinsic); the message names the cause.
    #[error("{0}")]
    Stage(String),
}

impl Error {
    /// An I/O error on `path`.
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }

    /// A format or validation error on `path`.
    pub fn invalid(path: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Error::Invalid {
            path: path.as_ref().to_path_buf(),
            message: message.into(),
        }
    }

    /// An unsupported feature of `path`.
    pub fn unsupported(path: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Error::Unsupported {
            path: path.as_ref().to_path_buf(),
            message: message.into(),
        }
    }
}
