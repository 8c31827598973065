//! The one mapping of a failed command to its exit code and message: a verdict without
//! solution and each kind of pipeline error get their own code, so scripts can tell "this
//! capture admits no answer" from "this capture is broken" from "the disk failed".
//! (`flyscan submit` exits with the codes of its own outcomes, see `submit_cmd::exit`.)

use flyscan_pipeline::{Error, NoSolution};
use std::process::ExitCode;

/// A bug or an error of no known kind.
pub const FAILED: u8 = 1;
/// The data is valid but admits no answer (too few tracks, no calibration, ...).
pub const NO_SOLUTION: u8 = 3;
/// The capture, the rig, the configuration or the request breaks a rule, or asks for
/// something flyscan does not do.
pub const BAD_INPUT: u8 = 4;
/// Reading or writing a local file failed.
pub const IO: u8 = 6;

/// The exit code of a command's error: from the typed cause anywhere in its chain.
pub fn code_of(err: &anyhow::Error) -> u8 {
    for cause in err.chain() {
        if cause.downcast_ref::<NoSolution>().is_some() {
            return NO_SOLUTION;
        }
        if let Some(e) = cause.downcast_ref::<Error>() {
            return match e {
                Error::Io { .. } => IO,
                Error::Invalid { .. }
                | Error::Input { .. }
                | Error::Unsupported { .. }
                | Error::Config { .. }
                | Error::RigNeeds { .. } => BAD_INPUT,
                Error::Internal(_) | Error::Cancelled => FAILED,
            };
        }
        if cause.downcast_ref::<std::io::Error>().is_some() {
            return IO;
        }
    }
    FAILED
}

/// Prints the error (its chain, and for no solution the reason in plain words) and answers
/// the exit code.
pub fn report(err: &anyhow::Error) -> ExitCode {
    let code = code_of(err);
    match err.chain().find_map(|c| c.downcast_ref::<NoSolution>()) {
        Some(n) => {
            eprintln!("no solution ({}): {}", n.reason, n.explain());
            // Context around the verdict (where its report went, what was being run).
            if err.chain().count() > 1 {
                eprintln!("{err}");
            }
        }
        None => eprintln!("Error: {err:#}"),
    }
    ExitCode::from(code)
}

#[cfg(test)]
mod tests {
    use super::*;
    use flyscan_pipeline::verdict::{NoSolutionReason, Stage};

    #[test]
    fn each_kind_of_failure_has_its_code() {
        let n = NoSolution::new(Stage::Track, NoSolutionReason::TooFewTracks, "0 tracks");
        assert_eq!(code_of(&anyhow::Error::new(n.clone())), NO_SOLUTION);
        assert_eq!(
            code_of(&anyhow::Error::new(n).context("rectifying capture/")),
            NO_SOLUTION
        );
        let bad = Error::input("scan", "the scan is empty");
        assert_eq!(code_of(&anyhow::Error::new(bad)), BAD_INPUT);
        let io = Error::io("x", std::io::Error::other("disk"));
        assert_eq!(code_of(&anyhow::Error::new(io)), IO);
        assert_eq!(code_of(&anyhow::anyhow!("something else")), FAILED);
        assert_eq!(code_of(&anyhow::Error::new(Error::internal("bug"))), FAILED);
    }
}
