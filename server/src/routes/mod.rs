//! The routers, one per resource; `crate::app` puts them together with their layers.

pub mod artifacts;
pub mod captures;
pub mod events;
pub mod job_query;
pub mod jobs;
pub mod me;
pub mod ops;
pub mod projects;
pub mod signin;
pub mod tokens;
pub mod uploads;
