//! The two SQL backends of `Store`: SQLite (single machine, the default) and PostgreSQL
//! (scale-out). They share all SQL but the claim: one file per noun (`projects.rs`,
//! `uploads.rs`, `captures.rs`, `jobs.rs`, `queue.rs`, `artifacts.rs`, `retention.rs`,
//! `deletes.rs`), assembled into the
//! `Store` implementation by `common.rs`.

pub(crate) mod artifacts;
pub(crate) mod captures;
pub(crate) mod common;
pub(crate) mod deletes;
pub(crate) mod jobs;
pub mod postgres;
pub(crate) mod projects;
pub(crate) mod queue;
pub(crate) mod retention;
pub(crate) mod rows;
pub mod sqlite;
pub(crate) mod uploads;
