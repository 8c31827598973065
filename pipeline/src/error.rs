//! The one error type of the pipeline crate. Each variant says whose fault a failure is:
//! a file breaks a format or a rule (`Invalid`), an input handed over in memory does
//! (`Input`), the configuration (`Config`), rig.json lacks what a step needs (`RigNeeds`), the
//! file system (`Io`), an input we do not support (`Unsupported`), a bug (`Internal`), or
//! nobody's: the caller asked the step to stop (`Cancelled`, see [`crate::progress`]).
//! "No solution" (too few features, no convergence) is not an error: stages return it as a
//! [`crate::verdict::Verdict`] their caller handles.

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
    /// An input handed over in memory (a scan, frames, tracks, a trajectory, a request's
    /// arguments) breaks a rule of the step it is given to; `input` names it, since there may
    /// be no file to name.
    #[error("{input}: {message}")]
    Input {
        input: &'static str,
        message: String,
    },
    /// A bug: an invariant flyscan keeps itself does not hold. Never the user's fault.
    #[error("internal error (a bug in flyscan): {0}")]
    Internal(String),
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
    /// The caller's progress sink asked the step to stop ([`crate::progress::Flow`]); nothing
    /// is wrong with the input, and the step left no result.
    #[error("stopped: the caller asked the step to stop")]
    Cancelled,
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

    /// An in-memory input (see [`Error::Input`]) breaking a rule.
    pub fn input(input: &'static str, message: impl Into<String>) -> Self {
        Error::Input {
            input,
            message: message.into(),
        }
    }

    /// A broken invariant (see [`Error::Internal`]).
    pub fn internal(message: impl Into<String>) -> Self {
        Error::Internal(message.into())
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
