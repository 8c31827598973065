//! The routers, one per resource; `crate::app` puts them together with their layers.

pub mod artifacts;
pub mod captures;
pub mod jobs;
pub mod ops;
pub mod projects;
pub mod tokens;
pub mod uploads;
