//! Where the database and the objects are: `DATABASE_URL` and `FLYSCAN_STORE_URL`, with
//! defaults inside the data folder so that a single machine needs no configuration.

use std::path::Path;

/// Environment variable naming the database.
pub const DATABASE_URL_VAR: &str = "DATABASE_URL";
/// Environment variable naming the object store.
pub const STORE_URL_VAR: &str = "FLYSCAN_STORE_URL";

/// The SQLite file used when no database is configured.
pub fn default_database_url(data_dir: &Path) -> String {
    format!("sqlite://{}", data_dir.join("flyscan.db").display())
}

/// The folder used when no object store is configured.
pub fn default_store_url(data_dir: &Path) -> String {
    data_dir.join("objects").display().to_string()
}

/// `DATABASE_URL` if set and not empty, else the default SQLite file in `data_dir`.
pub fn database_url(data_dir: &Path) -> String {
    non_empty_var(DATABASE_URL_VAR).unwrap_or_else(|| default_database_url(data_dir))
}

/// `FLYSCAN_STORE_URL` if set and not empty, else `<data_dir>/objects`.
pub fn store_url(data_dir: &Path) -> String {
    non_empty_var(STORE_URL_VAR).unwrap_or_else(|| default_store_url(data_dir))
}

fn non_empty_var(name: &str) -> Option<String> {
    std::env::var(name).ok().filter(|v| !v.trim().is_empty())
}

/// What a server or worker does about the schema on start: migrate when told to
/// (`--migrate`), or when its database is the embedded default (`configured_url` None: a
/// single machine's own SQLite file, so `flyscan serve` needs no extra step); otherwise a
/// database whose schema is behind is refused (a deployment runs `flyscan migrate` once).
pub fn schema_policy(migrate: bool, configured_url: Option<&str>) -> crate::SchemaPolicy {
    if migrate || configured_url.is_none_or(|u| u.trim().is_empty()) {
        crate::SchemaPolicy::Migrate
    } else {
        crate::SchemaPolicy::RequireCurrent
    }
}

/// Hides the password of a database URL, for logs.
pub fn redact_url(url: &str) -> String {
    match url::Url::parse(url) {
        Ok(mut u) if u.password().is_some() => {
            let _ = u.set_password(Some("***"));
            u.to_string()
        }
        _ => url.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_live_in_the_data_folder() {
        let d = Path::new("/srv/flyscan");
        assert_eq!(default_database_url(d), "sqlite:///srv/flyscan/flyscan.db");
        assert_eq!(default_store_url(d), "/srv/flyscan/objects");
    }

    #[test]
    fn only_a_configured_database_must_be_migrated_beforehand() {
        use crate::SchemaPolicy::*;
        assert_eq!(schema_policy(false, None), Migrate);
        assert_eq!(schema_policy(false, Some(" ")), Migrate);
        assert_eq!(
            schema_policy(false, Some("postgres://db/x")),
            RequireCurrent
        );
        assert_eq!(
            schema_policy(false, Some("sqlite:///srv/f.db")),
            RequireCurrent
        );
        assert_eq!(schema_policy(true, Some("postgres://db/x")), Migrate);
    }

    #[test]
    fn passwords_are_redacted() {
        assert_eq!(
            redact_url("postgres://u:secret@db:5432/x"),
            "postgres://u:***@db:5432/x"
        );
        assert_eq!(redact_url("sqlite:///a.db"), "sqlite:///a.db");
    }
}
