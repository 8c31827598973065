//! flyscan's science as a pure synchronous library: sensor models and frames, file formats,
//! and (as they land) calibration, tracking, motion, rectification, alignment and evaluation.
//!
//! No tokio, SQL or HTTP here: every stage is a plain function from typed inputs and a config
//! to a typed output with diagnostics, so the CLI, the worker and the tests call the same code.
//!
//! Conventions (DESIGN §2), written down once:
//! - metres, radians, seconds; timestamps are absolute f64 seconds on one timeline;
//! - transforms are typed by their frames ([`pose::Pose`]): `t_world_camera: Pose<World,
//!   Camera>` maps camera coordinates into the world (`p_W = t_world_camera * p_C`); the
//!   extrinsic `extrinsic_camera_scanner: Pose<Camera, Scanner>` maps scanner coordinates into
//!   the camera (`p_C = R p_L + T`), and only poses whose frames chain compose;
//! - the world frame W is the camera frame at the first frame's exposure midpoint
//!   ([`pose::world_frame_time`], [`pose::World`]);
//! - a 6-vector pose increment is `[ωx, ωy, ωz, vx, vy, vz]`: a rotation vector first, then a
//!   translation; see [`geometry::apply_increment`].

pub mod align;
pub mod associate;
pub mod baselines;
pub mod calibrate;
pub mod capture;
pub mod compare;
pub mod config;
pub mod error;
pub mod estimate;
pub mod eval_run;
pub mod evaluate;
pub mod formats;
pub mod frames;
pub mod geometry;
pub mod landmarks;
pub mod lod;
pub mod motion;
pub mod outputs;
pub mod pose;
pub mod progress;
pub mod rectify;
pub mod report;
pub mod rig;
pub mod rigid_fit;
pub mod scan;
pub mod track;
pub mod trajectory;
pub mod verdict;

pub use config::Config;
pub use error::{Error, Result, Step};
pub use verdict::{NoSolution, NoSolutionReason, Verdict};
