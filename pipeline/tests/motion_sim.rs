//! Association and motion on simulated captures (the simulator's tiny scale, generated here in
//! a tempdir), scored against the truth: the 2D-3D pairs must agree with the true motion, and
//! the rectified points must beat the raw ones by far. `FLYSCAN_CAPTURE=DIR` runs the same
//! measurement on an existing capture instead (for larger scales; tracks are cached in
//! `DIR/../<name>$FLYSCAN_TRACKS_TAG.tracks.json`), printing the numbers; `FLYSCAN_TRACK_CONFIG`
//! and `FLYSCAN_MOTION_CONFIG` (JSON) override the stages' settings.

use flyscan_pipeline::associate::{AssociateConfig, Associations, associate};
use flyscan_pipeline::capture::Capture;
use flyscan_pipeline::evaluate::{Truth, evaluate_trajectory};
use flyscan_pipeline::frames::read_panorama_luma;
use flyscan_pipeline::geometry::equirect_unproject;
use flyscan_pipeline::motion::{MotionConfig, estimate_motion, trajectory_residuals};
use flyscan_pipeline::pose::{Pose, Scene, World};
use flyscan_pipeline::track::{TrackConfig, TrackSet, track_panoramas};
use flyscan_pipeline::trajectory::Trajectory;
use flyscan_sim::{MotionKind, Scale, SceneKind, SimConfig};
use nalgebra::{Point3, Vector3};
use std::path::{Path, PathBuf};

struct Measured {
    pairs: usize,
    truth_reprojection_px: [f64; 2],
    method: [f64; 2],
    sequential: [f64; 2],
    raw: [f64; 2],
}

fn tracks_for(capture: &Capture, cache: Option<PathBuf>) -> TrackSet {
    if let Some(c) = &cache
        && let Ok(text) = std::fs::read_to_string(c)
        && let Ok(t) = serde_json::from_str::<TrackSet>(&text)
    {
        return t;
    }
    let frames = &capture.frames;
    let load = |k: usize| read_panorama_luma(&capture.frame_path(&frames[k]));
    let config: TrackConfig = std::env::var("FLYSCAN_TRACK_CONFIG")
        .ok()
        .and_then(|c| serde_json::from_str(&c).ok())
        .unwrap_or_default();
    let t = track_panoramas(frames.len(), &load, &config, &|_| {}).expect("track");
    if let Some(c) = cache
        && let Ok(text) = serde_json::to_string(&t)
    {
        let _ = std::fs::write(c, text);
    }
    t
}

/// Median and p95 of the angle (pixels) between each pair's point placed by the true pose at
/// its time and the feature's observations in every frame of its track.
fn truth_reprojection(
    capture: &Capture,
    tracks: &TrackSet,
    assoc: &Associations,
    truth: &Truth,
) -> [f64; 2] {
    let (w, h) = (f64::from(tracks.width), f64::from(tracks.height));
    let slot: std::collections::HashMap<u32, usize> = capture
        .frames
        .iter()
        .enumerate()
        .map(|(i, f)| (f.index, i))
        .collect();
    let mut e = Vec::new();
    // By the observation's distance in frames from the pair's own frame (tracking drift).
    let buckets = [0usize, 1, 5, 17, 65, usize::MAX];
    let mut by_age: Vec<Vec<f64>> = vec![Vec::new(); buckets.len() - 1];
    for p in &assoc.pairs {
        let Some(pose) = truth.t_scene_camera.pose_at(p.time_s) else {
            continue;
        };
        let world = pose * Point3::from(Vector3::from(p.point_camera));
        for o in &tracks.tracks[p.track as usize].observations {
            let Some(&s) = slot.get(&o.frame) else {
                continue;
            };
            let Some(po) = truth.t_scene_camera.pose_at(capture.frames[s].t_mid_s()) else {
                continue;
            };
            let q = po.inverse() * world;
            let err =
                q.coords.angle(&equirect_unproject(o.u, o.v, w, h)) / (std::f64::consts::PI / h);
            e.push(err);
            let age = s.abs_diff(p.frame_slot as usize);
            let b = buckets.windows(2).position(|w| age >= w[0] && age < w[1]);
            if let Some(b) = b {
                by_age[b].push(err);
            }
        }
    }
    for (k, v) in by_age.iter_mut().enumerate() {
        v.sort_by(f64::total_cmp);
        if !v.is_empty() {
            eprintln!(
                "  truth reprojection, observations {}..{} frames from the pair: n {}, median {:.3} px, p95 {:.3} px",
                buckets[k],
                buckets[k + 1],
                v.len(),
                v[v.len() / 2],
                v[(v.len() - 1) * 95 / 100]
            );
        }
    }
    e.sort_by(f64::total_cmp);
    let q = |f: f64| {
        e.get(((e.len().max(1) - 1) as f64 * f) as usize)
            .copied()
            .unwrap_or(f64::NAN)
    };
    [q(0.5), q(0.95)]
}

fn measure(dir: &Path, cache: Option<PathBuf>) -> Measured {
    let capture = Capture::open(dir).expect("open capture");
    let truth = Truth::read(&dir.join("truth")).expect("truth");
    let extrinsic = truth.extrinsic_camera_scanner;
    let tracks = tracks_for(&capture, cache);
    let assoc = associate(
        &capture.scan,
        &capture.frames,
        &tracks,
        &extrinsic,
        &AssociateConfig::default(),
    )
    .expect("associate");
    let truth_reprojection_px = truth_reprojection(&capture, &tracks, &assoc, &truth);
    let started = std::time::Instant::now();
    let config: MotionConfig = std::env::var("FLYSCAN_MOTION_CONFIG")
        .ok()
        .and_then(|c| serde_json::from_str(&c).ok())
        .unwrap_or_default();
    let est = estimate_motion(&capture.frames, &tracks, &assoc, &config, &|_| {
        flyscan_pipeline::progress::GO_ON
    })
    .expect("motion")
    .expect_solved("motion");
    let motion_s = started.elapsed().as_secs_f64();
    // The truth on the estimate's constraints, in W = C at the first frame.
    let t0 = capture.frames[0].t_mid_s();
    let base = Pose::<World, Scene>::world_at(
        &truth
            .t_scene_camera
            .pose_at(t0)
            .expect("truth covers frames"),
    );
    let truth_w = Trajectory::new(
        truth.t_scene_camera.times_s.clone(),
        truth
            .t_scene_camera
            .poses
            .iter()
            .map(|p| base * p)
            .collect(),
    )
    .expect("truth");
    for (name, t) in [
        ("truth", &truth_w),
        ("sequential", &est.sequential),
        ("refined", &est.refined),
    ] {
        let r = trajectory_residuals(&capture.frames, &tracks, &assoc, t, &config, 4.0)
            .expect("residuals");
        eprintln!(
            "  residuals of {name}: rms {:.3} px, inliers {:.3}",
            r.0, r.1
        );
    }
    let score = |t: &Trajectory| {
        let m =
            evaluate_trajectory(&capture.scan, t, &extrinsic, &truth, 200_000).expect("evaluate");
        [m.point_error_m.median, m.point_error_m.p95]
    };
    let raw_traj = Trajectory::new(
        vec![
            capture.frames[0].t_mid_s(),
            capture.frames[capture.frames.len() - 1].t_mid_s(),
        ],
        vec![Pose::identity(); 2],
    )
    .expect("raw");
    let m = Measured {
        pairs: assoc.pairs.len(),
        truth_reprojection_px,
        method: score(&est.refined),
        sequential: score(&est.sequential),
        raw: score(&raw_traj),
    };
    eprintln!(
        "{}: {} tracks, {} pairs (truth reprojection median {:.3} px, p95 {:.3} px); motion {motion_s:.1} s, \
         rms {:.3} -> {:.3} px, failed {} (seq {:.1} s, refine {:.1} s, {} iterations); point error median/p95 m: refined {:.4}/{:.4}, sequential {:.4}/{:.4}, raw {:.4}/{:.4}",
        dir.display(),
        tracks.tracks.len(),
        m.pairs,
        m.truth_reprojection_px[0],
        m.truth_reprojection_px[1],
        est.diagnostics.sequential_global_rms_px,
        est.diagnostics.refined_global_rms_px,
        est.diagnostics.failed_frames.len(),
        est.diagnostics.seconds_sequential,
        est.diagnostics.seconds_refine,
        est.diagnostics.refine.iterations,
        m.method[0],
        m.method[1],
        m.sequential[0],
        m.sequential[1],
        m.raw[0],
        m.raw[1]
    );
    m
}

fn simulate(scene: SceneKind, motion: MotionKind, seed: u64, dir: &Path) {
    let config = SimConfig {
        give_extrinsic: true,
        ..SimConfig::new(scene, motion, Scale::Tiny, seed)
    };
    flyscan_sim::simulate(&config, dir, &|_| {}).expect("simulate");
}

#[test]
fn existing_capture_if_given() {
    let Ok(dir) = std::env::var("FLYSCAN_CAPTURE") else {
        return;
    };
    let dir = PathBuf::from(dir);
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tag = std::env::var("FLYSCAN_TRACKS_TAG").unwrap_or_default();
    let cache = dir
        .parent()
        .map(|p| p.join(format!("{name}{tag}.tracks.json")));
    measure(&dir, cache);
}

#[test]
fn tiny_temple_balloon_beats_raw_by_far() {
    let tmp = tempfile::tempdir().expect("tempdir");
    simulate(SceneKind::Temple, MotionKind::Balloon, 11, tmp.path());
    let m = measure(tmp.path(), None);
    assert!(m.pairs > 200, "{} pairs", m.pairs);
    assert!(
        m.truth_reprojection_px[0] < 0.5,
        "{:?}",
        m.truth_reprojection_px
    );
    assert!(
        m.method[0] * 5.0 < m.raw[0],
        "method {:?} raw {:?}",
        m.method,
        m.raw
    );
}
