//! A PostgreSQL server of the test's own (initdb into a temporary folder, a free loopback
//! port, a socket folder of its own), so that a test can stop and start it while the service
//! runs without touching the machine's shared one. initdb and postgres refuse to run as
//! root: as root the cluster belongs to the `postgres` account and every command runs as it
//! (runuser); as anyone else, as the caller.

use std::path::{Path, PathBuf};
use std::process::Command;

/// A private PostgreSQL cluster; stopped (immediately) and removed when dropped.
pub struct PrivatePg {
    bin: PathBuf,
    root: tempfile::TempDir,
    port: u16,
    as_postgres: bool,
}

impl PrivatePg {
    /// Creates a cluster with the tools in `bin` (`/usr/lib/postgresql/N/bin`) and starts it.
    pub fn start(bin: &Path) -> PrivatePg {
        let as_postgres = is_root();
        let root = tempfile::Builder::new()
            .prefix("flyscan-pg-")
            .tempdir()
            .expect("tempdir");
        if as_postgres {
            let chown = Command::new("chown")
                .args(["-R", "postgres:"])
                .arg(root.path())
                .status()
                .expect("chown runs");
            assert!(chown.success(), "give the cluster folder to postgres");
        }
        let port = super::harness::free_addr().port();
        let pg = PrivatePg {
            bin: bin.to_owned(),
            root,
            port,
            as_postgres,
        };
        let data = pg.data();
        pg.run(
            "initdb",
            &[
                "-D",
                &data,
                "-U",
                "postgres",
                "--auth=trust",
                "-E",
                "UTF8",
                "--no-sync",
            ],
        );
        pg.start_again();
        pg
    }

    fn data(&self) -> String {
        self.root.path().join("data").to_string_lossy().into_owned()
    }

    /// `tool` of the cluster's PostgreSQL, run as the cluster's owner.
    fn command(&self, tool: &str) -> Command {
        let tool_path = self.bin.join(tool);
        if self.as_postgres {
            let mut c = Command::new("runuser");
            c.args(["-u", "postgres", "--"]).arg(tool_path);
            c
        } else {
            Command::new(tool_path)
        }
    }

    fn run(&self, tool: &str, args: &[&str]) {
        let out = self
            .command(tool)
            .args(args)
            .output()
            .unwrap_or_else(|e| panic!("{tool}: {e}"));
        assert!(
            out.status.success(),
            "{tool} {args:?} failed:\n{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }

    /// Starts the server (again) on its port and waits until it accepts connections.
    pub fn start_again(&self) {
        let options = format!(
            "-p {} -k {} -c listen_addresses=127.0.0.1 -c fsync=off -c max_connections=100",
            self.port,
            self.root.path().display()
        );
        let log = self.root.path().join("server.log");
        self.run(
            "pg_ctl",
            &[
                "-D",
                &self.data(),
                "-l",
                &log.to_string_lossy(),
                "-o",
                &options,
                "-w",
                "-t",
                "30",
                "start",
            ],
        );
    }

    /// Stops the server at once, as a crash would (`immediate`: no checkpoint, clients cut
    /// off; the next start recovers from the WAL).
    pub fn stop_now(&self) {
        self.run(
            "pg_ctl",
            &["-D", &self.data(), "-m", "immediate", "-w", "stop"],
        );
    }

    /// The URL of its `postgres` database.
    pub fn url(&self) -> String {
        format!("postgres://postgres@127.0.0.1:{}/postgres", self.port)
    }
}

impl Drop for PrivatePg {
    fn drop(&mut self) {
        let _ = self
            .command("pg_ctl")
            .args(["-D", &self.data(), "-m", "immediate", "-w", "stop"])
            .output();
    }
}

/// Whether this process runs as root (initdb's refusal).
fn is_root() -> bool {
    Command::new("id")
        .arg("-u")
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim() == "0")
        .unwrap_or(false)
}
