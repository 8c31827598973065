//! deploy/ against the binary it deploys: every environment variable the binary reads is in
//! the operator's table (deploy/README.md), every `FLYSCAN_*` variable the deploy files set
//! is one it reads, every `flyscan` command line in the Dockerfile, the compose file and the
//! manifests parses with the binary's own parser, the kustomization lists every manifest,
//! and the manifests and the compose file validate against their schemas
//! (`kubernetes-validate --strict`, `check-jsonschema`: the `deploy-validators` service,
//! installed by scripts/services.sh).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the workspace")
        .to_owned()
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Every `.rs` file under `dir`.
fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).expect("read a source folder") {
        let path = entry.expect("entry").path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// The quoted upper-case names after each occurrence of `marker` in `text`.
fn names_after(text: &str, marker: &str) -> Vec<String> {
    text.match_indices(marker)
        .filter_map(|(i, _)| {
            let rest = &text[i + marker.len()..];
            let name: String = rest
                .chars()
                .take_while(|c| c.is_ascii_uppercase() || c.is_ascii_digit() || *c == '_')
                .collect();
            (rest[name.len()..].starts_with('"') && !name.is_empty()).then_some(name)
        })
        .collect()
}

/// The variables the binary's crates read: clap's `env = "…"`, `env::var("…")`,
/// `env::var_os("…")` and `…_ENV: &str = "…"` constants (test helpers left out), plus the
/// ones read by libraries on our behalf (tracing's RUST_LOG, TMPDIR for scratch folders).
fn variables_read() -> BTreeSet<String> {
    let mut files = Vec::new();
    for krate in [
        "cli", "server", "worker", "store", "api", "pipeline", "layout", "sim",
    ] {
        rust_files(&repo().join(krate).join("src"), &mut files);
    }
    let mut names = BTreeSet::from(["RUST_LOG".to_owned(), "TMPDIR".to_owned()]);
    for file in files {
        if file.file_name().is_some_and(|n| n == "testkit.rs") {
            continue;
        }
        let text = read(&file);
        for marker in [
            "env = \"",
            "env::var(\"",
            "env::var_os(\"",
            "_ENV: &str = \"",
        ] {
            names.extend(names_after(&text, marker));
        }
    }
    names.retain(|n| !n.starts_with("FLYSCAN_TEST_"));
    names
}

#[test]
fn every_variable_the_binary_reads_is_documented_and_every_one_set_is_read() {
    let read_by_binary = variables_read();
    assert!(
        read_by_binary.contains("FLYSCAN_OPERATOR_TOKEN")
            && read_by_binary.contains("DATABASE_URL"),
        "the scan finds the variables: {read_by_binary:?}"
    );
    let docs = read(&repo().join("deploy/README.md"));
    let missing: Vec<&String> = read_by_binary
        .iter()
        .filter(|n| !docs.contains(&format!("`{n}`")))
        .collect();
    assert!(
        missing.is_empty(),
        "read by the binary but not in deploy/README.md's table: {missing:?}"
    );

    for file in deploy_files() {
        let text = read(&file);
        for word in text.split(|c: char| !(c.is_ascii_alphanumeric() || c == '_')) {
            if word.starts_with("FLYSCAN_") || word == "DATABASE_URL" {
                assert!(
                    read_by_binary.contains(word),
                    "{} sets {word}, which the binary does not read",
                    file.display()
                );
            }
        }
    }
}

/// The Dockerfile, the compose file and the manifests.
fn deploy_files() -> Vec<PathBuf> {
    let deploy = repo().join("deploy");
    let mut files = vec![deploy.join("Dockerfile"), deploy.join("compose.yaml")];
    files.extend(manifests());
    files.push(deploy.join("k8s/kustomization.yaml"));
    files
}

/// deploy/k8s/*.yaml but the kustomization.
fn manifests() -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(repo().join("deploy/k8s"))
        .expect("deploy/k8s")
        .map(|e| e.expect("entry").path())
        .filter(|p| p.extension().is_some_and(|e| e == "yaml"))
        .filter(|p| p.file_name().is_some_and(|n| n != "kustomization.yaml"))
        .collect();
    files.sort();
    files
}

/// The JSON-array command lines (`["serve", "--workers", "0"]`) of a deploy file whose
/// first word is a flyscan subcommand.
fn command_lines(text: &str) -> Vec<Vec<String>> {
    text.lines()
        .filter_map(|line| {
            let start = line.find('[')?;
            let end = line.rfind(']')?;
            serde_json::from_str::<Vec<String>>(&line[start..=end]).ok()
        })
        .filter(|args| {
            args.first().is_some_and(|a| {
                ["serve", "worker", "migrate", "token", "submit"].contains(&a.as_str())
            })
        })
        .collect()
}

#[test]
fn every_command_line_in_deploy_parses_with_the_binary() {
    let mut seen = BTreeSet::new();
    for file in deploy_files() {
        for args in command_lines(&read(&file)) {
            // Clap checks every flag and value before it prints the help and exits 0.
            let out = Command::new(env!("CARGO_BIN_EXE_flyscan"))
                .args(&args)
                .arg("--help")
                .env_clear()
                .output()
                .expect("flyscan runs");
            assert!(
                out.status.success(),
                "{}: `flyscan {}` does not parse:\n{}",
                file.display(),
                args.join(" "),
                String::from_utf8_lossy(&out.stderr)
            );
            seen.insert(args[0].clone());
        }
    }
    assert!(
        seen.contains("serve") && seen.contains("worker") && seen.contains("migrate"),
        "the deploy files run the migrations, the server and the worker: {seen:?}"
    );
    let dockerfile = read(&repo().join("deploy/Dockerfile"));
    assert!(
        dockerfile.matches("\nFROM ").count() + usize::from(dockerfile.starts_with("FROM ")) >= 2,
        "a multi-stage build"
    );
    assert!(
        dockerfile.contains("\nUSER 10001"),
        "the image runs as a non-root user"
    );
    assert!(
        dockerfile.contains("ENTRYPOINT [\"flyscan\"]"),
        "one binary"
    );
}

#[test]
fn the_kustomization_lists_every_manifest() {
    let kustomization = read(&repo().join("deploy/k8s/kustomization.yaml"));
    for file in manifests() {
        let name = file
            .file_name()
            .expect("name")
            .to_string_lossy()
            .into_owned();
        assert!(
            kustomization.contains(&format!("- {name}")),
            "kustomization.yaml does not list {name}"
        );
    }
}

/// The lines of a top-level compose service (`  name:` up to the next service).
fn compose_service<'a>(compose: &'a str, name: &str) -> Vec<&'a str> {
    let header = format!("  {name}:");
    compose
        .lines()
        .skip_while(|l| *l != header)
        .skip(1)
        .take_while(|l| l.is_empty() || l.starts_with("   ") || l.starts_with("  #"))
        .collect()
}

#[test]
fn migrations_run_once_before_the_servers_and_workers() {
    let compose = read(&repo().join("deploy/compose.yaml"));
    let migrate = compose_service(&compose, "migrate");
    assert!(
        migrate
            .iter()
            .any(|l| l.contains(r#"command: ["migrate"]"#))
            && migrate.iter().any(|l| l.contains(r#"restart: "no""#)),
        "a one-shot migrate service: {migrate:?}"
    );
    for service in ["server", "worker"] {
        let lines = compose_service(&compose, service);
        let after_migrate = lines.windows(2).any(|w| {
            w[0].trim() == "migrate:" && w[1].trim() == "condition: service_completed_successfully"
        });
        assert!(
            after_migrate,
            "{service} waits for the migrations to succeed: {lines:?}"
        );
        assert!(
            !lines
                .iter()
                .any(|l| l.contains("--migrate") || l.contains("FLYSCAN_MIGRATE")),
            "{service} does not migrate itself"
        );
    }
    let jobs: Vec<PathBuf> = manifests()
        .into_iter()
        .filter(|p| {
            let text = read(p);
            text.contains("\nkind: Job\n") && text.contains(r#"args: ["migrate"]"#)
        })
        .collect();
    assert_eq!(jobs.len(), 1, "one migrations Job in deploy/k8s");
    for file in manifests() {
        let text = read(&file);
        assert!(
            !text.contains("--migrate") && !text.contains("FLYSCAN_MIGRATE"),
            "{}: only the Job migrates",
            file.display()
        );
    }
}

/// Runs a validator; None when it is not installed (then the test skips only if the run
/// opted out of `deploy-validators`).
fn validator(program: &str, args: &[String]) -> Option<std::process::Output> {
    match Command::new(program).args(args).output() {
        Ok(out) => Some(out),
        Err(e) => {
            flyscan_testenv::unavailable(
                "deploy-validators",
                &format!("{program}: {e}"),
                "deploy_config",
            );
            None
        }
    }
}

#[test]
fn manifests_and_the_compose_file_validate_against_their_schemas() {
    let mut args = vec!["--strict".to_owned(), "--quiet".to_owned()];
    args.extend(manifests().iter().map(|p| p.to_string_lossy().into_owned()));
    let Some(out) = validator("kubernetes-validate", &args) else {
        return;
    };
    assert!(
        out.status.success(),
        "kubernetes-validate:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let compose = repo().join("deploy/compose.yaml");
    let Some(out) = validator(
        "check-jsonschema",
        &[
            "--builtin-schema".into(),
            "vendor.compose-spec".into(),
            compose.to_string_lossy().into_owned(),
        ],
    ) else {
        return;
    };
    assert!(
        out.status.success(),
        "check-jsonschema (compose):\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// `flyscan migrate` on SQLite (PostgreSQL's is service_e2e's first step): applies the
/// migrations, then has nothing left to do; a database it cannot use is a non-zero exit that
/// names it and the reason.
#[test]
fn flyscan_migrate_applies_once_and_fails_with_the_reason() {
    let dir = tempfile::tempdir().expect("tempdir");
    let url = format!("sqlite://{}", dir.path().join("flyscan.db").display());
    let migrate = |url: &str| {
        let out = Command::new(env!("CARGO_BIN_EXE_flyscan"))
            .args(["migrate", "--database-url", url])
            .env_clear()
            .env("RUST_LOG", "warn")
            .output()
            .expect("flyscan runs");
        (
            out.status,
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let (status, said) = migrate(&url);
    assert!(
        status.success() && said.contains("applied migrations"),
        "{said}"
    );
    let (status, said) = migrate(&url);
    assert!(
        status.success() && said.contains("already current"),
        "{said}"
    );
    for bad in [
        "mysql://db/flyscan",
        "sqlite:///proc/no-such-folder/flyscan.db",
    ] {
        let (status, said) = migrate(bad);
        assert!(
            !status.success() && said.contains("migrate the database"),
            "{bad}: {status:?} {said}"
        );
    }
}
