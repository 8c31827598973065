//! The job kinds this worker runs today. Pipeline stages (rectify, calibrate, align,
//! evaluate, survey) join here as they land, each a [`crate::JobKind`].

pub mod noop;
pub mod rectify;
pub mod validate;

use crate::Registry;

/// Every kind the `flyscan worker` runs.
pub fn default_registry() -> Registry {
    let mut r = Registry::new();
    r.register(validate::Validate);
    r.register(noop::Noop);
    r.register(rectify::Rectify);
    r
}
