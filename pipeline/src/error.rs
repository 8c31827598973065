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
    /// A setting of the configuration is out of its range or unknown; `section` is the root's
    /// section (`track`, `motion`, ...) so the message says where to look.
    #[error("config {section}: {message}")]
    Config {
        section: &'static str,
        message: String,
    },
    /// A step needs something rig.json does not say and the data cannot tell (DESIGN §3: every
    /// section is optional, each step asks only for what it uses). `field` is the rig.json
    /// field or section, `instead` what else would do (or why the data does not say it).
    #[error("{step} needs rig.json's {field}{}", instead.as_ref().map(|i| format!(" ({i})")).unwrap_or_default())]
    RigNeeds {
        step: Step,
        field: &'static str,
        instead: Option<String>,
    },
}

/// The steps that read a capture, for messages saying which one needs what.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    Rectify,
    Calibrate,
    Align,
    Evaluate,
}

impl std::fmt::Display for Step {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Step::Rectify => "rectify",
            Step::Calibrate => "calibrate",
            Step::Align => "align",
            Step::Evaluate => "evaluate",
        })
    }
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

    /// A step needing a rig.json field (see [`Error::RigNeeds`]).
    pub fn rig_needs(step: Step, field: &'static str, instead: impl Into<String>) -> Self {
        Error::RigNeeds {
            step,
            field,
            instead: Some(instead.into()),
        }
    }

    /// A bad setting in the root configuration's `section`.
    pub fn config(section: &'static str, message: impl Into<String>) -> Self {
        Error::Config {
            section,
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rig_needs_names_the_step_and_the_field() {
        let e = Error::rig_needs(
            Step::Rectify,
            "camera section",
            "or frames to read its size from",
        );
        assert_eq!(
            e.to_string(),
            "rectify needs rig.json's camera section (or frames to read its size from)"
        );
        let e = Error::RigNeeds {
            step: Step::Calibrate,
            field: "extrinsic",
            instead: None,
        };
        assert_eq!(e.to_string(), "calibrate needs rig.json's extrinsic");
    }
}
