//! Synthetic captures with ground truth (DESIGN §5): a scene of textured meshes, a 2-axis
//! scanner and an equirectangular camera riding a moving rig, written as a real capture folder.
//!
//! Invariant (what the truth means): a raw point `p_L` of `scan.e57` with timeStamp `t` truly
//! lies at `T_SC(t) · (R p_L + T)`, up to its range noise (σ = 2 mm + 0.1 mm/m along the
//! beam), where `T_SC` is `truth/trajectory.tum` (camera C in the scene frame S, sampled at
//! 250 Hz from the continuous model; linear/slerp interpolation adds < 0.1 mm) and (R, T) is
//! the extrinsic of `truth/rig.json` (`p_C = R p_L + T`).
//!
//! Also:
//! - each point is measured from the rig's pose at its own timestamp, and written in L;
//! - each frame is rendered at the pose of its exposure midpoint (`t_start + exposure/2`);
//! - scene geometry depends only on the scene, never on the seed, so captures of one scene
//!   share the frame S; the extrinsic depends only on the seed, so a static and a balloon
//!   capture with the same seed share one rig;
//! - the same configuration gives the same bytes: every profile and frame draws from its own
//!   seeded ChaCha stream, so rayon's scheduling does not matter.

pub mod bvh;
pub mod camera;
pub mod error;
pub mod material;
pub mod mesh;
pub mod motion;
pub mod rng;
pub mod scanner;
pub mod scene;
pub mod survey;
pub mod texture;
mod write;

pub use error::{Error, Result};
pub use motion::{Motion, MotionKind};
pub use scene::{Scene, SceneKind};
pub use write::{Summary, TRUTH_RATE_HZ, simulate};

use flyscan_pipeline::frames::FrameInfo;
use flyscan_pipeline::pose::{Camera, Pose, Scanner, Scene as SceneFrame};
use flyscan_pipeline::rig::{CameraModel, Extrinsic, RIG_FORMAT, Rig, ScannerModel};
use flyscan_pipeline::scan::Scan;
use flyscan_pipeline::trajectory::Trajectory;
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use rand::Rng;
use scanner::ScanPattern;
use std::fmt;
use std::str::FromStr;

/// Size presets (DESIGN §5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Scale {
    Tiny,
    Small,
    Standard,
    Full,
}

/// What a scale means in samples, frames and seconds.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ScaleSpec {
    pub points_per_profile: u32,
    pub profiles: u32,
    pub frames: u32,
    pub fps: f64,
    pub width: u32,
    pub height: u32,
    pub duration_s: f64,
}

impl Scale {
    /// The preset's numbers.
    pub fn spec(self) -> ScaleSpec {
        let (points_per_profile, profiles, frames, width, duration_s) = match self {
            Scale::Tiny => (256, 120, 80, 512, 5.0),
            Scale::Small => (1024, 400, 320, 1024, 20.0),
            Scale::Standard => (2544, 1111, 800, 2048, 50.0),
            Scale::Full => (2544, 1111, 800, 5400, 50.0),
        };
        ScaleSpec {
            points_per_profile,
            profiles,
            frames,
            fps: 16.0,
            width,
            height: width / 2,
            duration_s,
        }
    }
}

impl FromStr for Scale {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "tiny" => Ok(Scale::Tiny),
            "small" => Ok(Scale::Small),
            "standard" => Ok(Scale::Standard),
            "full" => Ok(Scale::Full),
            _ => Err(format!(
                "unknown scale {s:?} (tiny, small, standard or full)"
            )),
        }
    }
}

impl fmt::Display for Scale {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Scale::Tiny => "tiny",
            Scale::Small => "small",
            Scale::Standard => "standard",
            Scale::Full => "full",
        })
    }
}

/// Everything a simulation is made from; the same config gives the same capture, bytewise.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SimConfig {
    pub scene: SceneKind,
    pub motion: MotionKind,
    pub scale: Scale,
    pub seed: u64,
    /// Mean camera position in S; the scene's default for the motion when absent.
    pub origin_s: Option<[f64; 3]>,
    /// Mean heading of the camera's x axis, degrees counter-clockwise from S's x axis.
    pub heading_deg: f64,
    /// Whether the capture's rig.json carries the extrinsic (truth/rig.json always does).
    pub give_extrinsic: bool,
    /// Render only the first N frames (quick looks and benchmarks); all when absent.
    pub max_frames: Option<u32>,
    /// A scan grid other than the scale's, over the scale's duration; the scale's when absent.
    pub scan_grid: Option<ScanGrid>,
}

/// A scan grid (mirror samples per profile, profiles per scan) that replaces a scale's: a
/// test that needs a survey's geometry at a finer point spacing than `tiny` gives, but none of
/// the images or frames of a larger scale, keeps `tiny` and asks for a denser grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct ScanGrid {
    pub points_per_profile: u32,
    pub profiles: u32,
}

/// Largest side of a [`ScanGrid`] (above `standard`'s, below what a test can afford).
pub const MAX_SCAN_GRID_SIDE: u32 = 8192;

impl SimConfig {
    /// A config with the defaults: scene origin, heading 0, no extrinsic, all frames.
    pub fn new(scene: SceneKind, motion: MotionKind, scale: Scale, seed: u64) -> Self {
        SimConfig {
            scene,
            motion,
            scale,
            seed,
            origin_s: None,
            heading_deg: 0.0,
            give_extrinsic: false,
            max_frames: None,
            scan_grid: None,
        }
    }
}

/// Exposure of every frame: 8 ms, typical of a panoramic camera outdoors.
pub const EXPOSURE_S: f64 = 0.008;
/// Largest mirror angle either side of the zenith.
pub const MIRROR_LIMIT_DEG: f64 = 160.0;
/// Head rotation over a scan.
pub const HEAD_SWEEP_DEG: f64 = 180.0;

/// A prepared simulation: scene, true motion, true extrinsic and timing.
#[derive(Debug, Clone)]
pub struct Simulation {
    pub config: SimConfig,
    pub spec: ScaleSpec,
    pub scene: Scene,
    pub motion: Motion,
    /// The true extrinsic (R, T): `p_C = R p_L + T`.
    pub extrinsic_camera_scanner: Pose<Camera, Scanner>,
    /// Time of the first point (and of the first frame's exposure start), absolute seconds.
    pub t0_s: f64,
    pub pattern: ScanPattern,
}

/// The true extrinsic for a seed: the camera beside the scanner on one board, tens of
/// centimetres away and turned by a few degrees. It depends on the seed only.
pub fn extrinsic_for_seed(seed: u64) -> Pose<Camera, Scanner> {
    let mut rng = rng::stream(seed, rng::Purpose::Extrinsic, 0);
    let side = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
    let t = Translation3::new(
        rng.random_range(-0.1..0.1),
        side * rng.random_range(0.2..0.35),
        rng.random_range(-0.25..-0.1),
    );
    let r = UnitQuaternion::from_euler_angles(
        rng.random_range(-2.0f64..2.0).to_radians(),
        rng.random_range(-2.0f64..2.0).to_radians(),
        rng.random_range(-5.0f64..5.0).to_radians(),
    );
    Pose::from_isometry_unchecked(Isometry3::from_parts(t, r))
}

impl Simulation {
    /// Prepares a simulation, checking the arguments.
    pub fn new(config: SimConfig) -> Result<Simulation> {
        let mut spec = config.scale.spec();
        if let Some(grid) = config.scan_grid {
            let side = 2..=MAX_SCAN_GRID_SIDE;
            if !side.contains(&grid.points_per_profile) || !side.contains(&grid.profiles) {
                return Err(Error::Argument(format!(
                    "scan grid {grid:?}: each side must be 2 to {MAX_SCAN_GRID_SIDE}"
                )));
            }
            spec.points_per_profile = grid.points_per_profile;
            spec.profiles = grid.profiles;
        }
        if let Some(o) = config.origin_s
            && o.iter().any(|v| !v.is_finite() || v.abs() > 1e5)
        {
            return Err(Error::Argument(format!(
                "origin {o:?} must be finite and within 100 km"
            )));
        }
        if !config.heading_deg.is_finite() {
            return Err(Error::Argument("heading must be finite".into()));
        }
        if config.max_frames == Some(0) {
            return Err(Error::Argument("max_frames must be at least 1".into()));
        }
        let origin = config
            .origin_s
            .unwrap_or_else(|| Scene::default_origin(config.scene, config.motion.hangs()));
        let mut clock = rng::stream(config.seed, rng::Purpose::Clock, 0);
        // A GPS/Unix-like start time with a seed-dependent offset and a fractional second.
        let t0_s = 1.7e9 + f64::from(clock.random_range(0u32..30_000_000)) + 0.25;
        let pattern = ScanPattern {
            points_per_profile: spec.points_per_profile,
            profiles: spec.profiles,
            profile_period_s: spec.duration_s / f64::from(spec.profiles),
            mirror_limit_deg: MIRROR_LIMIT_DEG,
            head_sweep_deg: HEAD_SWEEP_DEG,
        };
        let motion = Motion::new(
            config.motion,
            config.seed,
            origin,
            config.heading_deg.to_radians(),
            t0_s,
            spec.duration_s,
        );
        let scene = Scene::build(config.scene);
        if let Some(d) = scene.distance_to_surface(&origin.into(), 0.5) {
            tracing::warn!(
                ?origin,
                distance_m = d,
                "the rig's mean position is within 0.5 m of a surface; its sway may pass through it"
            );
        }
        Ok(Simulation {
            scene,
            extrinsic_camera_scanner: extrinsic_for_seed(config.seed),
            spec,
            motion,
            t0_s,
            pattern,
            config,
        })
    }

    /// The rig file: with the true extrinsic when `with_extrinsic`.
    pub fn rig(&self, with_extrinsic: bool) -> Rig {
        Rig {
            format: RIG_FORMAT.into(),
            camera: Some(CameraModel::Equirectangular {
                width: self.spec.width,
                height: self.spec.height,
            }),
            scanner: Some(ScannerModel {
                points_per_profile: Some(self.pattern.points_per_profile),
                profiles: Some(self.pattern.profiles),
                profile_period_s: Some(self.pattern.profile_period_s),
                start_time_s: None,
                mirror_limit_deg: Some(self.pattern.mirror_limit_deg),
                head_sweep_deg: Some(self.pattern.head_sweep_deg),
            }),
            extrinsic: with_extrinsic.then(|| Extrinsic::from_pose(&self.extrinsic_camera_scanner)),
            camera_time_offset_s: 0.0,
            exposure_s: Some(EXPOSURE_S),
        }
    }

    /// The frames: exposure starts at t0 + k / fps.
    pub fn frames(&self) -> Vec<FrameInfo> {
        let n = self
            .config
            .max_frames
            .map_or(self.spec.frames, |m| m.min(self.spec.frames));
        (0..n)
            .map(|k| FrameInfo {
                index: k,
                file: format!("frames/{k:06}.jpg").into(),
                t_start_s: self.t0_s + f64::from(k) / self.spec.fps,
                exposure_s: EXPOSURE_S,
            })
            .collect()
    }

    /// The true camera pose `T_SC(t)`.
    pub fn t_scene_camera(&self, t: f64) -> Pose<SceneFrame, Camera> {
        Pose::from_isometry_unchecked(self.motion.t_scene_camera(t))
    }

    /// The true scanner pose `T_SL(t) = T_SC(t) · (R, T)`.
    pub fn t_scene_scanner(&self, t: f64) -> Pose<SceneFrame, Scanner> {
        self.t_scene_camera(t) * self.extrinsic_camera_scanner
    }

    /// The raw scan (points in L, with time, intensity, row, column).
    pub fn scan(&self, progress: &(dyn Fn(f64) + Sync)) -> Scan {
        scanner::scan(
            &self.scene,
            &self.motion,
            self.extrinsic_camera_scanner.isometry(),
            &self.pattern,
            self.t0_s,
            self.config.seed,
            progress,
        )
    }

    /// Renders one frame at its exposure midpoint.
    pub fn render_frame(&self, frame: &FrameInfo) -> image::RgbImage {
        camera::render(
            &self.scene,
            self.t_scene_camera(frame.t_mid_s()).isometry(),
            self.spec.width,
            self.spec.height,
            self.config.seed,
            frame.index,
        )
    }

    /// Time span the truth trajectory covers: every point and frame time, with a margin.
    pub fn truth_span(&self) -> (f64, f64) {
        let end = self.t0_s
            + self
                .spec
                .duration_s
                .max(f64::from(self.spec.frames.saturating_sub(1)) / self.spec.fps + EXPOSURE_S);
        (self.t0_s - 0.2, end + 0.2)
    }

    /// The true trajectory `T_SC` sampled at [`TRUTH_RATE_HZ`] over [`Self::truth_span`].
    pub fn truth_trajectory(&self) -> Trajectory<SceneFrame, Camera> {
        let (a, b) = self.truth_span();
        let n = ((b - a) * TRUTH_RATE_HZ).ceil() as usize + 1;
        let times: Vec<f64> = (0..n).map(|k| a + k as f64 / TRUTH_RATE_HZ).collect();
        let poses = times.iter().map(|&t| self.t_scene_camera(t)).collect();
        Trajectory {
            times_s: times,
            poses,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scales_follow_the_design_table() {
        let s = Scale::Standard.spec();
        assert_eq!(
            (s.points_per_profile, s.profiles, s.frames),
            (2544, 1111, 800)
        );
        assert_eq!((s.width, s.height), (2048, 1024));
        assert_eq!(Scale::Full.spec().width, 5400);
        assert_eq!("tiny".parse::<Scale>(), Ok(Scale::Tiny));
        assert!("huge".parse::<Scale>().is_err());
        for sc in [Scale::Tiny, Scale::Small, Scale::Standard, Scale::Full] {
            let s = sc.spec();
            assert!(
                (f64::from(s.frames) / s.fps - s.duration_s).abs() < 1e-9,
                "{sc}"
            );
        }
    }

    #[test]
    fn extrinsic_is_realistic_and_seed_only() {
        for seed in 0..20 {
            let e = extrinsic_for_seed(seed);
            let t = e.translation().norm();
            assert!((0.2..0.5).contains(&t), "{t}");
            let a = e.rotation().angle().to_degrees();
            assert!((0.0..6.0).contains(&a), "{a}");
            assert_eq!(e, extrinsic_for_seed(seed));
        }
        assert_ne!(extrinsic_for_seed(1), extrinsic_for_seed(2));
    }

    #[test]
    fn bad_arguments_are_errors() {
        let mut c = SimConfig::new(SceneKind::Hall, MotionKind::Static, Scale::Tiny, 1);
        c.origin_s = Some([f64::NAN, 0.0, 0.0]);
        assert!(Simulation::new(c.clone()).is_err());
        c.origin_s = None;
        c.heading_deg = f64::INFINITY;
        assert!(Simulation::new(c.clone()).is_err());
        c.heading_deg = 0.0;
        c.max_frames = Some(0);
        assert!(Simulation::new(c.clone()).is_err());
        c.max_frames = None;
        for (points_per_profile, profiles) in [(1, 100), (100, 0), (100, MAX_SCAN_GRID_SIDE + 1)] {
            c.scan_grid = Some(ScanGrid {
                points_per_profile,
                profiles,
            });
            assert!(Simulation::new(c.clone()).is_err(), "{:?}", c.scan_grid);
        }
    }

    #[test]
    fn a_scan_grid_replaces_the_scales_over_its_duration() {
        let c = SimConfig {
            scan_grid: Some(ScanGrid {
                points_per_profile: 600,
                profiles: 250,
            }),
            ..SimConfig::new(SceneKind::Temple, MotionKind::Balloon, Scale::Tiny, 5)
        };
        let sim = Simulation::new(c).expect("sim");
        let tiny = Scale::Tiny.spec();
        assert_eq!(
            (sim.pattern.points_per_profile, sim.pattern.profiles),
            (600, 250)
        );
        assert_eq!((sim.spec.points_per_profile, sim.spec.profiles), (600, 250));
        assert!((sim.pattern.profile_period_s * 250.0 - tiny.duration_s).abs() < 1e-9);
        assert_eq!((sim.spec.frames, sim.spec.width), (tiny.frames, tiny.width));
        let scanner = sim.rig(false).scanner.expect("a scanner model");
        assert_eq!(scanner.points_per_profile, Some(600));
        assert_eq!(scanner.profiles, Some(250));
    }

    #[test]
    fn truth_covers_points_and_frames() {
        let sim = Simulation::new(SimConfig::new(
            SceneKind::Temple,
            MotionKind::Balloon,
            Scale::Tiny,
            5,
        ))
        .expect("sim");
        let traj = sim.truth_trajectory();
        let (a, b) = traj.time_range().expect("poses");
        let last = sim
            .frames()
            .last()
            .map(|f| f.t_start_s + f.exposure_s)
            .unwrap_or(0.0);
        assert!(a < sim.t0_s && b > sim.t0_s + sim.spec.duration_s && b > last);
        let rate = (traj.len() - 1) as f64 / (b - a);
        assert!(rate >= 200.0);
        // Interpolated truth matches the continuous model to well below the range noise.
        let t = sim.t0_s + 1.2345;
        let d = sim.t_scene_camera(t);
        let i = traj.pose_at(t).expect("inside");
        assert!((d.translation() - i.translation()).norm() < 1e-4);
        assert!(d.rotation().angle_to(i.rotation()) < 1e-5);
    }
}
