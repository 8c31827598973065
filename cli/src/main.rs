//! The one flyscan binary: parses the command line and hands each subcommand to its module.

use clap::{Parser, Subcommand};

mod align_cmd;
mod calibrate_cmd;
mod demo_cmd;
mod eval_cmd;
mod exit;
mod lease_arg;
mod migrate_cmd;
mod progress;
mod rectify_cmd;
mod retention_args;
mod serve_cmd;
mod sim_cmd;
mod submit_cmd;
mod token_cmd;
mod worker_cmd;

/// flyscan: rectify motion-distorted aerial laser scans with panoramic video.
#[derive(Debug, Parser)]
#[command(name = "flyscan", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Serve the HTTP API, with in-process workers unless `--workers 0`.
    Serve(serve_cmd::ServeArgs),
    /// Upload captures to a server, run a job, optionally watch it and download the results.
    Submit(submit_cmd::SubmitArgs),
    /// Run jobs from the queue (the processing half of the service).
    Worker(worker_cmd::WorkerArgs),
    /// Apply the database's pending migrations and exit (once per deployment and upgrade,
    /// before the servers and workers start).
    Migrate(migrate_cmd::MigrateArgs),
    /// Manage API tokens (`token create` prints a new token once).
    Token(token_cmd::TokenArgs),
    /// Simulate a capture with ground truth.
    Sim(sim_cmd::SimArgs),
    /// Calibrate the rig's extrinsic from a static capture, without targets.
    Calibrate(calibrate_cmd::CalibrateArgs),
    /// Run the whole product once: simulate, serve, submit, wait, download.
    Demo(demo_cmd::DemoArgs),
    /// Rectify a capture: estimate the motion and move every point by its own pose.
    Rectify(rectify_cmd::RectifyArgs),
    /// Align scans (rectified, static captures, scan files) into the first one's frame.
    Align(align_cmd::AlignArgs),
    /// Score a rectification against a simulated capture's truth.
    Eval(eval_cmd::EvalArgs),
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Serve(args) => serve_cmd::run(args),
        Command::Submit(args) => submit_cmd::run(args),
        Command::Worker(args) => worker_cmd::run(args),
        Command::Migrate(args) => migrate_cmd::run(args),
        Command::Token(args) => token_cmd::run(args),
        Command::Sim(args) => sim_cmd::run(args),
        Command::Calibrate(args) => calibrate_cmd::run(args),
        Command::Demo(args) => demo_cmd::run(args),
        Command::Rectify(args) => rectify_cmd::run(args),
        Command::Align(args) => align_cmd::run(args),
        Command::Eval(args) => eval_cmd::run(args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => exit::report(&e),
    }
}
