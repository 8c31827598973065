//! The two SQL backends of `Store`: SQLite (single machine, the default) and PostgreSQL
//! (scale-out). They share all SQL but the claim (`common.rs`).

pub(crate) mod common;
pub mod postgres;
pub(crate) mod rows;
pub mod sqlite;
