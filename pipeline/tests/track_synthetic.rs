//! Tracking on real panoramas re-rendered under known camera rotations: the true position of
//! every feature in every frame follows from rotating its bearing, so sub-pixel accuracy, the
//! seam, the poles and the forward–backward check can be asserted against exact truth.
//!
//! Source: `e57/e57-js/image_1.jpg` (1960x980 equirectangular, tests/data).

use flyscan_pipeline::geometry::{equirect_project, equirect_unproject};
use flyscan_pipeline::track::{TrackConfig, TrackSet, track_panoramas, wrapped_du};
use nalgebra::Rotation3;
use rayon::prelude::*;

const DATA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/data");

fn source() -> image::GrayImage {
    let path = format!("{DATA}/e57/e57-js/image_1.jpg");
    image::open(&path)
        .expect("shared sample panorama")
        .into_luma8()
}

/// Bilinear sample of an equirectangular image at DESIGN §2 (u, v), wrapping columns and
/// continuing past the poles.
fn sample(img: &image::GrayImage, u: f64, v: f64) -> f64 {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let (x, y) = (u - 0.5, v - 0.5);
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let px = |i: i64, j: i64| {
        let (mut i, mut j) = (i, j);
        if j < 0 {
            j = -1 - j;
            i += w / 2;
        } else if j >= h {
            j = 2 * h - 1 - j;
            i += w / 2;
        }
        f64::from(
            img.get_pixel(i.rem_euclid(w) as u32, j.clamp(0, h - 1) as u32)
                .0[0],
        )
    };
    let (x0, y0) = (x0 as i64, y0 as i64);
    let top = px(x0, y0) * (1.0 - fx) + px(x0 + 1, y0) * fx;
    let bottom = px(x0, y0 + 1) * (1.0 - fx) + px(x0 + 1, y0 + 1) * fx;
    top * (1.0 - fy) + bottom * fy
}

/// The view of a camera whose orientation is `r_src_cam` (camera coordinates into the
/// source camera's).
fn render(src: &image::GrayImage, r_src_cam: &Rotation3<f64>) -> image::GrayImage {
    let (w, h) = (src.width(), src.height());
    let (wf, hf) = (f64::from(w), f64::from(h));
    let rows: Vec<Vec<u8>> = (0..h)
        .into_par_iter()
        .map(|j| {
            (0..w)
                .map(|i| {
                    let b = equirect_unproject(f64::from(i) + 0.5, f64::from(j) + 0.5, wf, hf);
                    let (u, v) = equirect_project(&(r_src_cam * b), wf, hf);
                    sample(src, u, v).round().clamp(0.0, 255.0) as u8
                })
                .collect()
        })
        .collect();
    image::GrayImage::from_raw(w, h, rows.concat()).expect("size")
}

/// Where a feature seen at (u, v) by camera `a` appears to camera `b`.
fn truth(u: f64, v: f64, a: &Rotation3<f64>, b: &Rotation3<f64>, w: f64, h: f64) -> (f64, f64) {
    let d = a * equirect_unproject(u, v, w, h);
    equirect_project(&(b.inverse() * d), w, h)
}

fn rotations(n: usize) -> Vec<Rotation3<f64>> {
    // Yaw 1.5° per frame with a small wobble in roll and pitch, as a swaying rig.
    (0..n)
        .map(|k| {
            let k = k as f64;
            Rotation3::from_euler_angles(
                (0.4 * k).sin() * 0.8f64.to_radians(),
                (0.7 * k).cos() * 0.6f64.to_radians() - 0.6f64.to_radians(),
                1.5f64.to_radians() * k,
            )
        })
        .collect()
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// Frame-to-frame errors (each observation against the truth carried from the previous one)
/// and the drift (against the truth carried from the first observation).
fn errors(set: &TrackSet, rots: &[Rotation3<f64>]) -> (Vec<f64>, Vec<f64>) {
    let (w, h) = (f64::from(set.width), f64::from(set.height));
    let (mut step, mut drift) = (Vec::new(), Vec::new());
    for t in &set.tracks {
        let first = &t.observations[0];
        for pair in t.observations.windows(2) {
            let (a, b) = (&pair[0], &pair[1]);
            let (tu, tv) = truth(
                a.u,
                a.v,
                &rots[a.frame as usize],
                &rots[b.frame as usize],
                w,
                h,
            );
            step.push(wrapped_du(b.u, tu, w).hypot(b.v - tv));
            let (fu, fv) = truth(
                first.u,
                first.v,
                &rots[first.frame as usize],
                &rots[b.frame as usize],
                w,
                h,
            );
            drift.push(wrapped_du(b.u, fu, w).hypot(b.v - fv));
        }
    }
    (step, drift)
}

#[test]
fn tracks_a_rotating_panorama_to_sub_pixel_accuracy() {
    let src = source();
    let rots = rotations(6);
    let frames: Vec<image::GrayImage> = rots.iter().map(|r| render(&src, r)).collect();
    let cfg = TrackConfig {
        max_features: 1500,
        ..Default::default()
    };
    let set =
        track_panoramas(frames.len(), &|i| Ok(frames[i].clone()), &cfg, &|_| {}).expect("tracking");
    assert_eq!((set.width, set.height), (1960, 980));
    let d = &set.diagnostics;
    assert!(d.frames[0].new > 800, "too few features: {:?}", d.frames[0]);
    let (mut step, mut drift) = errors(&set, &rots);
    let (med, p95) = (percentile(&mut step, 0.5), percentile(&mut step, 0.95));
    let drift95 = percentile(&mut drift, 0.95);
    eprintln!(
        "frame-to-frame error: median {med:.4} px, p95 {p95:.4} px over {} observations; \
         drift p95 {drift95:.4} px; mean length {:.2}",
        step.len(),
        d.mean_track_length
    );
    assert!(med < 0.1, "median error {med}");
    assert!(p95 < 0.3, "p95 error {p95}");
    assert!(drift95 < 0.6, "drift p95 {drift95}");
    // Most features survive this gentle motion to the end.
    let full = set
        .tracks
        .iter()
        .filter(|t| t.observations.len() == 6)
        .count();
    assert!(
        full as f64 > 0.6 * f64::from(d.frames[0].new),
        "{full} full-length tracks"
    );
    // Every observation is in [0, W) and within the latitude band.
    let lim = cfg.lat_limit_deg.to_radians();
    for t in &set.tracks {
        assert!(t.descriptor.is_some());
        for o in &t.observations {
            assert!((0.0..1960.0).contains(&o.u));
            assert!(((0.5 - o.v / 980.0) * std::f64::consts::PI).abs() <= lim + 1e-9);
        }
    }
    // Tracks cross the seam (yaw moves everything by 8 px a frame) and stay accurate there:
    // the error list above includes them, and here they are counted.
    let crossing = set
        .tracks
        .iter()
        .filter(|t| {
            t.observations
                .windows(2)
                .any(|p| (p[0].u - p[1].u).abs() > 980.0)
        })
        .count();
    assert!(crossing >= 3, "only {crossing} tracks crossed the seam");
}

#[test]
fn parallel_and_serial_runs_agree_exactly() {
    let src = source();
    let rots = rotations(3);
    let frames: Vec<image::GrayImage> = rots.iter().map(|r| render(&src, r)).collect();
    let load = |i: usize| Ok(frames[i].clone());
    let par = TrackConfig {
        max_features: 400,
        ..Default::default()
    };
    let ser = TrackConfig {
        parallel: false,
        ..par.clone()
    };
    let a = track_panoramas(3, &load, &par, &|_| {}).expect("parallel");
    let b = track_panoramas(3, &load, &ser, &|_| {}).expect("serial");
    assert_eq!(a.tracks, b.tracks);
    assert!(!a.tracks.is_empty());
}

#[test]
fn forward_backward_check_drops_an_occluded_patch() {
    let src = source();
    let rots = rotations(2);
    let a = render(&src, &rots[0]);
    let mut b = render(&src, &rots[1]);
    // Occlude a 120x120 block of frame 1 with texture copied from elsewhere in the image.
    let (x0, y0) = (900u32, 380u32);
    for j in 0..120 {
        for i in 0..120 {
            let p = *a.get_pixel(200 + i, 560 + j);
            b.put_pixel(x0 + i, y0 + j, p);
        }
    }
    let frames = [a, b];
    // Keep one-observation tracks, to see the features that the occluder ended.
    let cfg = TrackConfig {
        min_track_length: 1,
        ..Default::default()
    };
    let set = track_panoramas(2, &|i| Ok(frames[i].clone()), &cfg, &|_| {}).expect("tracking");
    let (w, h) = (1960.0, 980.0);
    let inside = |u: f64, v: f64| {
        let m = 4.0;
        u > f64::from(x0) + m
            && u < f64::from(x0 + 120) - m
            && v > f64::from(y0) + m
            && v < f64::from(y0 + 120) - m
    };
    // No track continues into the occluder with a wrong position.
    let mut hidden = 0;
    for t in set.tracks.iter().filter(|t| t.observations[0].frame == 0) {
        let o0 = &t.observations[0];
        let (tu, tv) = truth(o0.u, o0.v, &rots[0], &rots[1], w, h);
        if inside(tu, tv) {
            hidden += 1;
            if let Some(o1) = t.observations.get(1) {
                let err = wrapped_du(o1.u, tu, w).hypot(o1.v - tv);
                assert!(
                    err < 0.5,
                    "track {} continued into the occluder, error {err}",
                    t.id
                );
            }
        }
    }
    assert!(
        hidden >= 5,
        "only {hidden} features under the occluder: the test proves nothing"
    );
    let f1 = &set.diagnostics.frames[1];
    assert!(f1.dropped_fb + f1.dropped_other >= 5, "{f1:?}");
    // Those drops happen at the occluder: the same pair without it loses far fewer tracks.
    let clean = [frames[0].clone(), render(&src, &rots[1])];
    let base = track_panoramas(2, &|i| Ok(clean[i].clone()), &cfg, &|_| {}).expect("tracking");
    let b1 = &base.diagnostics.frames[1];
    assert!(
        f1.dropped_fb + f1.dropped_other >= b1.dropped_fb + b1.dropped_other + 5,
        "occluded {f1:?} vs clean {b1:?}"
    );
}

#[test]
fn descriptors_match_under_a_large_yaw() {
    // Scan-to-scan matching sees the same place from a rig turned by tens of degrees: the
    // gnomonic, zenith-up descriptor of a feature must survive that (and a small tilt).
    use flyscan_pipeline::track::{describe, hamming};
    let src = source();
    let a_rot = Rotation3::identity();
    let b_rot = Rotation3::from_euler_angles(0.02, -0.015, 40f64.to_radians());
    let (a, b) = (render(&src, &a_rot), render(&src, &b_rot));
    let cfg = TrackConfig {
        max_features: 600,
        min_track_length: 1,
        ..Default::default()
    };
    let set = track_panoramas(1, &|_| Ok(a.clone()), &cfg, &|_| {}).expect("detect");
    let pb = cfg.build_pyramid(&b);
    let (w, h) = (1960.0, 980.0);
    let (mut same, mut other) = (Vec::new(), Vec::new());
    for (k, t) in set.tracks.iter().enumerate() {
        let o = &t.observations[0];
        let da = t.descriptor.expect("descriptor");
        let (tu, tv) = truth(o.u, o.v, &a_rot, &b_rot, w, h);
        same.push(hamming(&da, &describe(&pb, tu, tv)));
        // Another feature's true position: an unrelated patch.
        let q = &set.tracks[(k + 97) % set.tracks.len()].observations[0];
        let (qu, qv) = truth(q.u, q.v, &a_rot, &b_rot, w, h);
        other.push(hamming(&da, &describe(&pb, qu, qv)));
    }
    same.sort_unstable();
    other.sort_unstable();
    let (sm, om) = (same[same.len() / 2], other[other.len() / 2]);
    eprintln!("hamming median: same feature {sm}, other feature {om} (of 256 bits)");
    assert!(sm < 40, "same-feature distance median {sm}");
    assert!(om > 90, "other-feature distance median {om}");
}
