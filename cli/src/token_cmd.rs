//! `flyscan token create`: the bootstrap — creates the project if needed and an API token for
//! it, and prints the token once (only its SHA-256 is stored).

use anyhow::Context;
use flyscan_store::{Role, StoreError, SystemClock, TokenCreate, config};
use std::path::PathBuf;
use std::sync::Arc;

/// `flyscan token ...`
#[derive(Debug, clap::Args)]
pub struct TokenArgs {
    #[command(subcommand)]
    command: TokenCommand,
}

#[derive(Debug, clap::Subcommand)]
enum TokenCommand {
    /// Create a token for a project (creating the project if it does not exist).
    Create(CreateArgs),
}

#[derive(Debug, clap::Args)]
struct CreateArgs {
    /// The project the token belongs to.
    #[arg(long)]
    project: String,
    /// What the token may do: uploader, viewer or admin.
    #[arg(long, value_parser = parse_role)]
    role: Role,
    /// A note shown in token listings.
    #[arg(long, default_value = "")]
    label: String,
    /// Data folder of the embedded default (SQLite file).
    #[arg(long, env = "FLYSCAN_DATA", default_value = "./flyscan-data")]
    data: PathBuf,
    /// Database URL (`sqlite://…` or `postgres://…`); default a SQLite file in the data folder.
    #[arg(long, env = "DATABASE_URL")]
    database_url: Option<String>,
}

fn parse_role(s: &str) -> Result<Role, String> {
    s.parse()
}

pub fn run(args: TokenArgs) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Runtime::new().context("start the async runtime")?;
    match args.command {
        TokenCommand::Create(a) => runtime.block_on(create(a)),
    }
}

async fn create(args: CreateArgs) -> anyhow::Result<()> {
    std::fs::create_dir_all(&args.data)
        .with_context(|| format!("create the data folder {}", args.data.display()))?;
    let url = args
        .database_url
        .clone()
        .unwrap_or_else(|| config::default_database_url(&args.data));
    let store = flyscan_store::connect(&url, Arc::new(SystemClock))
        .await
        .with_context(|| format!("open the database {}", config::redact_url(&url)))?;
    let project = match store.project_get_by_name(&args.project).await {
        Ok(p) => p,
        Err(StoreError::NotFound { .. }) => match store.project_create(&args.project).await {
            Ok(p) => {
                eprintln!("created project {:?}", p.name);
                p
            }
            // Created meanwhile by another process.
            Err(StoreError::Conflict(_)) => store.project_get_by_name(&args.project).await?,
            Err(e) => return Err(e.into()),
        },
        Err(e) => return Err(e.into()),
    };
    let token = store
        .token_create(TokenCreate {
            project_id: project.id,
            role: args.role,
            label: args.label,
            expires_at: None,
        })
        .await?;
    eprintln!(
        "token {} ({} of project {:?}); it is shown once, keep it:",
        token.token.id, token.token.role, project.name
    );
    println!("{}", token.secret);
    Ok(())
}
