//! flyscan-store: persistence of the service (DESIGN §6).
pub mod clock;
pub mod error;
pub mod notify;
pub mod store;
pub mod types;
