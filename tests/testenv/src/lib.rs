//! The one rule for the outside services a test needs (PostgreSQL, the moto S3 server, the tus
//! clients, the OpenAPI validator): a service that is given is used; one that is not given
//! fails the test, unless the run opted out of it by name in `FLYSCAN_TEST_SKIP`
//! (comma-separated, or `all`). An opted-out test returns early and appends a line to the file
//! named by `FLYSCAN_TEST_SKIP_LOG`, which `scripts/test` counts for the last line of its run:
//! a skip is never silent.
//!
//! `scripts/services.sh` starts the services and exports their variables; it fails the same
//! way when it cannot start one the run did not opt out of.

use std::io::Write;

/// The variable naming the services a run opts out of.
pub const SKIP_VAR: &str = "FLYSCAN_TEST_SKIP";
/// The variable naming the file opted-out tests are recorded in.
pub const SKIP_LOG_VAR: &str = "FLYSCAN_TEST_SKIP_LOG";

/// Whether this run opted out of `service` (named in `FLYSCAN_TEST_SKIP`, or `all` is).
pub fn opted_out(service: &str) -> bool {
    Env::from_process().opted_out(service)
}

/// The value of `var`, the variable that gives `service` to the tests, or `None` when it is
/// not given and the run opted out of `service` (the skip is recorded).
///
/// # Panics
/// When `var` is unset or empty and the run did not opt out of `service`: a test that needs
/// a service must not pass by skipping.
pub fn service_var(service: &str, var: &str, test: &str) -> Option<String> {
    Env::from_process().service_var(service, var, std::env::var(var).ok(), test)
}

/// Reports that `service` is not available to `test` (`why` says how that was found): records
/// a skip if the run opted out of `service`, and returns so that the caller returns early.
///
/// # Panics
/// When the run did not opt out of `service`.
pub fn unavailable(service: &str, why: &str, test: &str) {
    Env::from_process().unavailable(service, why, test);
}

/// The two variables of the rule, read once (tests build it by hand: the process
/// environment cannot be changed without `unsafe`).
struct Env {
    skip: Option<String>,
    log: Option<std::ffi::OsString>,
}

impl Env {
    fn from_process() -> Self {
        Self {
            skip: std::env::var(SKIP_VAR).ok(),
            log: std::env::var_os(SKIP_LOG_VAR).filter(|p| !p.is_empty()),
        }
    }

    fn opted_out(&self, service: &str) -> bool {
        self.skip.as_deref().is_some_and(|list| {
            list.split(',')
                .map(str::trim)
                .any(|s| s == service || s == "all")
        })
    }

    fn service_var(
        &self,
        service: &str,
        var: &str,
        value: Option<String>,
        test: &str,
    ) -> Option<String> {
        match value {
            Some(v) if !v.trim().is_empty() => Some(v),
            _ => {
                self.unavailable(service, &format!("{var} is not set"), test);
                None
            }
        }
    }

    fn unavailable(&self, service: &str, why: &str, test: &str) {
        assert!(
            self.opted_out(service),
            "{test} needs {service}, which is not available ({why}): run the tests through \
             scripts/test (or source scripts/services.sh), or opt out with {SKIP_VAR}={service}"
        );
        let test = current_test(test);
        eprintln!("SKIPPED {test}: {service} opted out ({why})");
        self.record(service, &test, why);
    }

    /// Appends `service <TAB> test <TAB> why` to the skip log, if the run keeps one.
    fn record(&self, service: &str, test: &str, why: &str) {
        let Some(path) = &self.log else {
            return;
        };
        let line = format!("{service}\t{test}\t{why}\n");
        // One write of a short line to a file opened for appending: lines from tests running
        // in parallel do not interleave.
        let written = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .and_then(|mut f| f.write_all(line.as_bytes()));
        if let Err(e) = written {
            panic!("cannot record the skip in {}: {e}", path.to_string_lossy());
        }
    }
}

/// The name libtest gives the running test (its thread's name) qualified by the test binary,
/// so that one test counts once however many services it lacks; `fallback` off a test thread.
fn current_test(fallback: &str) -> String {
    let binary = std::env::current_exe()
        .ok()
        .and_then(|p| p.file_stem().map(|s| s.to_string_lossy().into_owned()))
        .unwrap_or_default();
    let thread = std::thread::current();
    let name = match thread.name() {
        Some(n) if n != "main" => n.to_string(),
        _ => fallback.to_string(),
    };
    format!("{binary}::{name}")
}

#[cfg(test)]
mod tests {
    use super::Env;

    #[test]
    fn given_is_used_missing_fails_opted_out_is_recorded() {
        let dir = tempdir();
        let log = dir.join("skips.log");
        let strict = Env {
            skip: None,
            log: Some(log.clone().into()),
        };
        assert_eq!(
            strict
                .service_var("thing", "V", Some("x".into()), "t")
                .as_deref(),
            Some("x")
        );
        let missing = std::panic::catch_unwind(|| strict.service_var("thing", "V", None, "t"));
        assert!(missing.is_err(), "a missing service fails");
        let empty =
            std::panic::catch_unwind(|| strict.service_var("thing", "V", Some(" ".into()), "t"));
        assert!(empty.is_err(), "an empty variable is not a service");
        assert!(!log.exists(), "a failure is not a skip");

        let lenient = Env {
            skip: Some("other, thing".into()),
            ..strict
        };
        assert_eq!(lenient.service_var("thing", "V", None, "t"), None);
        let lines = std::fs::read_to_string(&log).unwrap();
        assert_eq!(lines.lines().count(), 1);
        assert!(lines.starts_with("thing\t"), "{lines}");
        assert!(
            lines.contains("given_is_used_missing_fails_opted_out_is_recorded"),
            "{lines}"
        );
        assert!(lines.trim_end().ends_with("V is not set"), "{lines}");
        assert!(!lenient.opted_out("third"));
        let all = Env {
            skip: Some("all".into()),
            log: None,
        };
        assert!(all.opted_out("third"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    fn tempdir() -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("flyscan-testenv-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }
}
