//! A capture's landmarks: every feature track that was anchored to the scan (DESIGN §4 step 4),
//! placed in the capture's world frame W by the pose at each pair's time, with the track's
//! descriptor. These are the 3D correspondences the paper's §3.4 aligns scans with, kept in
//! the rectify output folder (`landmarks.bin`) so that `align` needs no re-tracking.
//!
//! A static capture's landmarks come from a few tracked frames: the rig does not move, so a
//! feature's pixel holds for the whole scan, and association runs over every frame with an
//! identity trajectory (W = C).
//!
//! File format (little-endian): the magic `FLYLMK\0\0`, a u32 version (1), a u32 count, then
//! per landmark 3 f64 (point in W, metres), 32 descriptor bytes, a u32 pair count and an f32
//! spread (metres): 64 bytes each.

use crate::associate::{AssociateConfig, Associations, associate};
use crate::capture::Capture;
use crate::error::{Error, Result};
use crate::frames::read_panorama_luma;
use crate::pose::{Camera, Pose, Scanner};
use crate::track::descriptor::DESCRIPTOR_BYTES;
use crate::track::{FeatureTrack, TrackConfig, TrackObservation, TrackSet, track_panoramas};
use crate::trajectory::Trajectory;
use nalgebra::{Isometry3, Point3};
use std::collections::BTreeMap;
use std::path::Path;

/// The file name in a rectify output folder.
pub const LANDMARKS_FILE: &str = "landmarks.bin";
const MAGIC: &[u8; 8] = b"FLYLMK\0\0";
const VERSION: u32 = 1;
const RECORD_BYTES: usize = 64;
const HEADER_BYTES: usize = 16;
/// More landmarks than this in a file is a corrupt count, not a capture.
const MAX_LANDMARKS: usize = 50_000_000;

/// One anchored, described feature.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Landmark {
    /// Position in the capture's world frame W (component-wise median over its pairs).
    pub point_world: [f64; 3],
    pub descriptor: [u8; DESCRIPTOR_BYTES],
    /// 2D-3D pairs that placed it.
    pub pairs: u32,
    /// Largest distance of a pair's point from the median: a large spread means the track
    /// slid along a depth edge, or the motion there is poor.
    pub spread_m: f32,
}

/// Places every described, associated track in W. `t_world_camera(t)` is the pose at a pair's
/// time (None drops the pair).
pub fn landmarks_from_pairs(
    tracks: &TrackSet,
    associations: &Associations,
    t_world_camera: &dyn Fn(f64) -> Option<Isometry3<f64>>,
) -> Vec<Landmark> {
    let mut by_track: BTreeMap<u32, Vec<[f64; 3]>> = BTreeMap::new();
    for pair in &associations.pairs {
        let Some(pose) = t_world_camera(pair.time_s) else {
            continue;
        };
        let p = pose * Point3::from(pair.point_camera);
        by_track
            .entry(pair.track)
            .or_default()
            .push([p.x, p.y, p.z]);
    }
    by_track
        .into_iter()
        .filter_map(|(track, points)| {
            let descriptor = tracks.tracks.get(track as usize)?.descriptor?;
            let median = |k: usize| {
                let mut v: Vec<f64> = points.iter().map(|p| p[k]).collect();
                v.sort_by(f64::total_cmp);
                v[v.len() / 2]
            };
            let m = [median(0), median(1), median(2)];
            let spread = points
                .iter()
                .map(|p| (0..3).map(|k| (p[k] - m[k]).powi(2)).sum::<f64>().sqrt())
                .fold(0.0, f64::max);
            Some(Landmark {
                point_world: m,
                descriptor,
                pairs: points.len() as u32,
                spread_m: spread as f32,
            })
        })
        .collect()
}

/// Landmarks of a rectification, placed by its trajectory (the refined spline when the
/// motion was estimated); None when it did not track (a given trajectory).
pub fn landmarks_of_output(output: &crate::rectify::Rectification) -> Option<Vec<Landmark>> {
    let e = output.estimation.as_ref()?;
    let pose = |t: f64| Some(e.motion.spline.pose(t));
    Some(landmarks_from_pairs(&e.tracks, &e.associations, &pose))
}

/// Tracks and associates a capture's frames and places the landmarks with a known trajectory
/// (`t_world_camera`, e.g. the one a rectification used).
pub fn landmarks_with_trajectory(
    capture: &Capture,
    extrinsic_camera_scanner: &Pose<Camera, Scanner>,
    t_world_camera: &Trajectory,
    track: &TrackConfig,
    associate_config: &AssociateConfig,
) -> Result<Vec<Landmark>> {
    if capture.frames.len() < 2 {
        return Err(Error::invalid(
            &capture.dir,
            "landmarks need at least 2 frames",
        ));
    }
    let load = |k: usize| read_panorama_luma(&capture.frame_path(&capture.frames[k]));
    let tracks = track_panoramas(capture.frames.len(), &load, track, &|_| {})?;
    let associations = associate(
        &capture.scan,
        &capture.frames,
        &tracks,
        extrinsic_camera_scanner,
        associate_config,
    )?;
    Ok(landmarks_from_pairs(&tracks, &associations, &|t| {
        t_world_camera.pose_at_clamped(t).map(|p| *p.isometry())
    }))
}

/// Landmarks of a static capture: features tracked over its first `tracked_frames` frames
/// (the checks of tracking weed out unstable corners), each held at its first pixel for the
/// whole scan, associated over every frame, placed with the identity (W = C). A static rig does
/// not move, so when its frames were taken does not matter: the scan's points are spread over
/// the frames' span in their measuring order (each frame window then holds one slice of the
/// scan, as when the frames are taken during it), whatever the scan's own times, or without
/// any.
pub fn landmarks_of_static_capture(
    capture: &Capture,
    extrinsic_camera_scanner: &Pose<Camera, Scanner>,
    tracked_frames: usize,
    track: &TrackConfig,
    associate_config: &AssociateConfig,
) -> Result<Vec<Landmark>> {
    let frames = &capture.frames;
    if frames.is_empty() {
        return Err(Error::invalid(
            &capture.dir,
            "a static capture needs its frames for landmarks",
        ));
    }
    let n = tracked_frames
        .clamp(2, frames.len().max(2))
        .min(frames.len());
    let load = |k: usize| read_panorama_luma(&capture.frame_path(&frames[k]));
    let config = TrackConfig {
        min_track_length: n.min(2) as u32,
        ..track.clone()
    };
    let tracked = track_panoramas(n, &load, &config, &|_| {})?;
    let held = TrackSet {
        tracks: tracked
            .tracks
            .iter()
            .filter_map(|t| {
                let first = t.observations.first()?;
                Some(FeatureTrack {
                    id: t.id,
                    observations: frames
                        .iter()
                        .map(|f| TrackObservation {
                            frame: f.index,
                            u: first.u,
                            v: first.v,
                        })
                        .collect(),
                    descriptor: t.descriptor,
                })
            })
            .collect(),
        ..tracked
    };
    let scan = restamped_over_frames(&capture.scan, frames);
    let associations = associate(
        &scan,
        frames,
        &held,
        extrinsic_camera_scanner,
        associate_config,
    )?;
    Ok(landmarks_from_pairs(&held, &associations, &|_| {
        Some(Isometry3::identity())
    }))
}

/// A copy of a static scan whose point times run evenly, in the points' order, from the first
/// frame's exposure midpoint to the last one's.
fn restamped_over_frames(
    scan: &crate::scan::Scan,
    frames: &[crate::frames::FrameInfo],
) -> crate::scan::Scan {
    let (Some(first), Some(last)) = (frames.first(), frames.last()) else {
        return scan.clone();
    };
    let (t0, t1) = (first.t_mid_s(), last.t_mid_s());
    let n = scan.len().max(2) - 1;
    let mut out = scan.clone();
    out.time_s = Some(
        (0..scan.len())
            .map(|i| t0 + (t1 - t0) * i as f64 / n as f64)
            .collect(),
    );
    out
}

/// Encodes landmarks in the file format above.
pub fn encode_landmarks(landmarks: &[Landmark]) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEADER_BYTES + RECORD_BYTES * landmarks.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&VERSION.to_le_bytes());
    out.extend_from_slice(&(landmarks.len() as u32).to_le_bytes());
    for l in landmarks {
        for c in l.point_world {
            out.extend_from_slice(&c.to_le_bytes());
        }
        out.extend_from_slice(&l.descriptor);
        out.extend_from_slice(&l.pairs.to_le_bytes());
        out.extend_from_slice(&l.spread_m.to_le_bytes());
    }
    out
}

/// Decodes the file format; `name` is used in error messages.
pub fn decode_landmarks(bytes: &[u8], name: &Path) -> Result<Vec<Landmark>> {
    if bytes.len() < HEADER_BYTES || &bytes[..8] != MAGIC {
        return Err(Error::invalid(
            name,
            "not a flyscan landmarks file (bad magic)",
        ));
    }
    let word =
        |at: usize| u32::from_le_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]]);
    let version = word(8);
    if version != VERSION {
        return Err(Error::unsupported(
            name,
            format!("landmarks file version {version} (this build reads {VERSION})"),
        ));
    }
    let count = word(12) as usize;
    if count > MAX_LANDMARKS || bytes.len() != HEADER_BYTES + count * RECORD_BYTES {
        return Err(Error::invalid(
            name,
            format!(
                "the header says {count} landmarks but the file has {} bytes (expected {})",
                bytes.len(),
                HEADER_BYTES + count.min(MAX_LANDMARKS) * RECORD_BYTES
            ),
        ));
    }
    let mut out = Vec::with_capacity(count);
    for (i, r) in bytes[HEADER_BYTES..].chunks_exact(RECORD_BYTES).enumerate() {
        let f = |k: usize| {
            let mut b = [0u8; 8];
            b.copy_from_slice(&r[8 * k..8 * k + 8]);
            f64::from_le_bytes(b)
        };
        let point_world = [f(0), f(1), f(2)];
        if point_world.iter().any(|c| !c.is_finite()) {
            return Err(Error::invalid(
                name,
                format!("landmark {i} has a non-finite coordinate"),
            ));
        }
        let mut descriptor = [0u8; DESCRIPTOR_BYTES];
        descriptor.copy_from_slice(&r[24..56]);
        let pairs = u32::from_le_bytes([r[56], r[57], r[58], r[59]]);
        let spread_m = f32::from_le_bytes([r[60], r[61], r[62], r[63]]);
        out.push(Landmark {
            point_world,
            descriptor,
            pairs,
            spread_m,
        });
    }
    Ok(out)
}

/// Reads a landmarks file.
pub fn read_landmarks(path: &Path) -> Result<Vec<Landmark>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode_landmarks(&bytes, path)
}

/// Writes a landmarks file atomically.
pub fn write_landmarks(path: &Path, landmarks: &[Landmark]) -> Result<()> {
    crate::formats::write_atomically(path, &encode_landmarks(landmarks))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::associate::Pair;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn file_round_trip(points in proptest::collection::vec((-1e4f64..1e4, -1e4f64..1e4, -1e3f64..1e3, 0u8..255, 0u32..100), 0..50)) {
            let lm: Vec<Landmark> = points.iter().map(|&(x, y, z, d, n)| Landmark {
                point_world: [x, y, z], descriptor: [d; 32], pairs: n, spread_m: (n as f32) * 0.01,
            }).collect();
            let bytes = encode_landmarks(&lm);
            prop_assert_eq!(bytes.len(), 16 + 64 * lm.len());
            let back = decode_landmarks(&bytes, Path::new("x")).expect("round trip");
            prop_assert_eq!(back, lm);
        }
    }

    #[test]
    fn corrupt_files_are_rejected() {
        let lm = vec![Landmark {
            point_world: [1.0, 2.0, 3.0],
            descriptor: [7; 32],
            pairs: 2,
            spread_m: 0.0,
        }];
        let bytes = encode_landmarks(&lm);
        assert!(decode_landmarks(&bytes[..bytes.len() - 1], Path::new("x")).is_err());
        assert!(decode_landmarks(b"FLYLMK", Path::new("x")).is_err());
        let mut wrong = bytes.clone();
        wrong[8] = 9;
        assert!(matches!(
            decode_landmarks(&wrong, Path::new("x")),
            Err(Error::Unsupported { .. })
        ));
        let mut huge = bytes.clone();
        huge[12..16].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(decode_landmarks(&huge, Path::new("x")).is_err());
        let mut nan = bytes;
        nan[16..24].copy_from_slice(&f64::NAN.to_le_bytes());
        assert!(decode_landmarks(&nan, Path::new("x")).is_err());
    }

    #[test]
    fn pairs_are_placed_by_the_pose_at_their_time() {
        let tracks = TrackSet {
            width: 8,
            height: 4,
            tracks: vec![
                FeatureTrack {
                    id: 0,
                    observations: vec![],
                    descriptor: Some([1; 32]),
                },
                FeatureTrack {
                    id: 1,
                    observations: vec![],
                    descriptor: None,
                },
            ],
            diagnostics: Default::default(),
        };
        let pair = |track, time_s, x| Pair {
            track,
            time_s,
            point_camera: [x, 0.0, 0.0],
            scan_index: 0,
            frame_slot: 0,
            distance_px: 0.0,
        };
        let associations = Associations {
            pairs: vec![
                pair(0, 0.0, 5.0),
                pair(0, 1.0, 4.0),
                pair(0, 2.0, 3.0),
                pair(1, 0.0, 1.0),
            ],
            diagnostics: Default::default(),
        };
        // The camera moves +1 m in x per second: every pair sees the same world point x = 5.
        let pose = |t: f64| Some(Isometry3::translation(t, 0.0, 0.0));
        let lm = landmarks_from_pairs(&tracks, &associations, &pose);
        assert_eq!(lm.len(), 1, "the undescribed track is left out");
        assert_eq!(lm[0].pairs, 3);
        assert!((lm[0].point_world[0] - 5.0).abs() < 1e-12 && lm[0].spread_m < 1e-6);
    }
}
