//! `flyscan demo`: the whole product on one machine with nothing to install. It simulates a
//! tiny aerial capture, starts the embedded default service (`flyscan serve`: SQLite and a
//! local folder, one in-process worker), creates a token, submits the capture through the API
//! (`flyscan submit`), waits for the rectification, downloads the results and says where they
//! and the service are, with a one-time link that signs a browser in to the dashboard. Each
//! step is the real command run as a child process, so the demo exercises exactly what a user
//! runs. The admin token reaches the child through its environment and the user through a
//! file only they can read, never a command line.

use anyhow::{Context as _, bail};
use clap::Args;
use flyscan_sim::{MotionKind, Scale, SceneKind, SimConfig, simulate};
use std::io::{Read as _, Write as _};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Run the demo: simulate, serve, submit, wait, download.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Folder for everything the demo makes (capture, database, objects, results).
    #[arg(long, default_value = "./flyscan-demo")]
    data: PathBuf,
    /// Address for the service; default a free port on 127.0.0.1.
    #[arg(long)]
    listen: Option<SocketAddr>,
    /// Simulation seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Stop the service when the results are in, instead of serving until Ctrl-C.
    #[arg(long)]
    exit_when_done: bool,
}

/// Stops the child service when the demo ends, however it ends.
struct ServiceGuard(Child);

impl Drop for ServiceGuard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Runs the demo.
pub fn run(args: DemoArgs) -> anyhow::Result<()> {
    let exe = std::env::current_exe().context("find the flyscan binary")?;
    std::fs::create_dir_all(&args.data)
        .with_context(|| format!("create {}", args.data.display()))?;
    let data = std::fs::canonicalize(&args.data)?;
    let capture = data.join("capture");
    if !capture.join("scan.e57").exists() {
        eprintln!(
            "1/4 simulating a tiny balloon capture of the temple into {}",
            capture.display()
        );
        let config = SimConfig {
            give_extrinsic: true,
            ..SimConfig::new(
                SceneKind::Temple,
                MotionKind::Balloon,
                Scale::Tiny,
                args.seed,
            )
        };
        simulate(&config, &capture, &|_| {}).context("simulate the capture")?;
    } else {
        eprintln!(
            "1/4 using the capture simulated earlier in {}",
            capture.display()
        );
    }
    let service_data = data.join("service");
    let token = create_token(&exe, &service_data)?;

    let listen = match args.listen {
        Some(a) => a,
        None => free_local_port()?,
    };
    eprintln!("2/4 starting the embedded service on http://{listen} (SQLite + local folder)");
    let child = Command::new(&exe)
        .args([
            "serve",
            "--workers",
            "1",
            "--listen",
            &listen.to_string(),
            "--data",
        ])
        .arg(&service_data)
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .spawn()
        .context("start flyscan serve")?;
    let mut guard = ServiceGuard(child);
    wait_healthy(listen, &mut guard.0)?;

    eprintln!("3/4 uploading the capture and rectifying it through the API");
    let results = data.join("results");
    if results.exists() {
        std::fs::remove_dir_all(&results)?;
    }
    let url = format!("http://{listen}");
    // The token goes to the child in its environment, never on its command line (which any
    // user of the machine can read in the process list).
    let status = Command::new(&exe)
        .args(["submit", "--server", &url, "--watch", "-o"])
        .arg(&results)
        .arg(&capture)
        .env("FLYSCAN_TOKEN", &token)
        .status()
        .context("run flyscan submit")?;
    if !status.success() {
        bail!("the rectification did not succeed (flyscan submit exited with {status})");
    }
    eprintln!("4/4 done");
    println!("results:  {}", results.display());
    println!("capture:  {} (truth in truth/)", capture.display());
    println!("service:  {url} (API docs {url}/docs, OpenAPI {url}/openapi.json)");
    match dashboard_link(&url, &token) {
        Ok(link) => println!(
            "dashboard: {link} (signs a browser in to the demo project, once, within {} minutes)",
            flyscan_server::routes::signin::CODE_LIFETIME.as_secs() / 60
        ),
        Err(error) => {
            println!("dashboard: {url}/ (sign in with the token below; no link: {error:#})")
        }
    }
    let token_file = write_private(&data.join("token"), &token)?;
    println!(
        "token:    in {} (readable by you only; FLYSCAN_TOKEN=$(cat {}) flyscan submit ...)",
        token_file.display(),
        token_file.display()
    );
    println!(
        "score it: flyscan eval {} --truth {} --capture {}",
        results.display(),
        capture.join("truth").display(),
        capture.display()
    );
    if args.exit_when_done {
        return Ok(());
    }
    eprintln!("serving until Ctrl-C");
    let status = guard.0.wait()?;
    if !status.success() {
        bail!("the service stopped: {status}");
    }
    Ok(())
}

/// The dashboard's address with a one-time sign-in code for `token` (the token itself never
/// goes into the URL).
fn dashboard_link(url: &str, token: &str) -> anyhow::Result<String> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let client = flyscan_api::client::Client::new(url, token)?;
    let code = runtime.block_on(client.sign_in_code())?;
    Ok(format!("{url}/#signin={}", code.code))
}

/// An admin token for the demo project, made with `flyscan token create`.
fn create_token(exe: &Path, service_data: &Path) -> anyhow::Result<String> {
    let out = Command::new(exe)
        .args([
            "token",
            "create",
            "--project",
            "demo",
            "--role",
            "admin",
            "--data",
        ])
        .arg(service_data)
        .env("RUST_LOG", "warn")
        .stderr(Stdio::inherit())
        .output()
        .context("run flyscan token create")?;
    if !out.status.success() {
        bail!("flyscan token create failed");
    }
    let token = String::from_utf8_lossy(&out.stdout).trim().to_string();
    if token.is_empty() {
        bail!("flyscan token create printed no token");
    }
    Ok(token)
}

/// Writes `secret` to `path` readable and writable by the owner only (0600 on Unix).
fn write_private(path: &Path, secret: &str) -> anyhow::Result<PathBuf> {
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create(true).truncate(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt as _;
        options.mode(0o600);
    }
    let mut file = options
        .open(path)
        .with_context(|| format!("write {}", path.display()))?;
    #[cfg(unix)]
    {
        // An older file keeps its mode through `open`: set it.
        use std::os::unix::fs::PermissionsExt as _;
        file.set_permissions(std::fs::Permissions::from_mode(0o600))?;
    }
    writeln!(file, "{secret}")?;
    Ok(path.to_owned())
}

fn free_local_port() -> anyhow::Result<SocketAddr> {
    let listener = TcpListener::bind("127.0.0.1:0").context("find a free port")?;
    Ok(listener.local_addr()?)
}

/// Polls `/healthz` until the service answers 200, failing if it exits or takes over 60 s.
fn wait_healthy(addr: SocketAddr, child: &mut Child) -> anyhow::Result<()> {
    let started = Instant::now();
    loop {
        if let Some(status) = child.try_wait()? {
            bail!("flyscan serve exited before it was ready: {status}");
        }
        if let Ok(mut stream) = TcpStream::connect_timeout(&addr, Duration::from_millis(200)) {
            let _ = stream.set_read_timeout(Some(Duration::from_secs(2)));
            let request =
                format!("GET /healthz HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n");
            if stream.write_all(request.as_bytes()).is_ok() {
                let mut response = String::new();
                let _ = stream.read_to_string(&mut response);
                if response.starts_with("HTTP/1.1 200") {
                    return Ok(());
                }
            }
        }
        if started.elapsed() > Duration::from_secs(60) {
            bail!("flyscan serve did not become healthy within 60 s");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[cfg(unix)]
    #[test]
    fn the_token_file_is_readable_by_its_owner_only() {
        use std::os::unix::fs::PermissionsExt as _;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("token");
        std::fs::write(&path, "old").unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).unwrap();
        write_private(&path, "fs_secret").unwrap();
        let mode = std::fs::metadata(&path).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        assert_eq!(std::fs::read_to_string(&path).unwrap().trim(), "fs_secret");
    }
}
