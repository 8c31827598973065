//! Tracking on a tiny simulated balloon capture (temple scene, frames JPEG-encoded as the
//! simulator writes them). Truth without depth: a tracked feature's first and last bearings
//! must satisfy the epipolar constraint of the true relative camera pose, so the angle between
//! the last bearing and the epipolar plane, in pixels, measures tracking error (in the one
//! direction the constraint sees). Also checks forward–backward errors and track lengths.

use flyscan_pipeline::geometry::equirect_unproject;
use flyscan_pipeline::track::{TrackConfig, TrackObservation, track_panoramas};
use flyscan_sim::camera::encode_jpeg;
use flyscan_sim::{MotionKind, Scale, SceneKind, SimConfig, Simulation};

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

#[test]
fn tracks_a_tiny_balloon_capture() {
    let sim = Simulation::new(SimConfig::new(
        SceneKind::Temple,
        MotionKind::Balloon,
        Scale::Tiny,
        1,
    ))
    .expect("sim");
    let frames = sim.frames();
    // Encode as the capture does, decode on demand as the pipeline does.
    let jpegs: Vec<Vec<u8>> = frames
        .iter()
        .map(|f| encode_jpeg(&sim.render_frame(f), 90).expect("jpeg"))
        .collect();
    let load = |i: usize| {
        image::load_from_memory(&jpegs[i])
            .map(|img| img.into_luma8())
            .map_err(|e| flyscan_pipeline::Error::invalid(format!("frame {i}"), e.to_string()))
    };
    let cfg = TrackConfig::default();
    let set = track_panoramas(frames.len(), &load, &cfg, &|_| {}).expect("tracking");
    let d = &set.diagnostics;
    let (w, h) = (f64::from(set.width), f64::from(set.height));

    // Epipolar error (pixels) between two observations of a track, None when the baseline
    // is too short or the feature lies almost along it.
    let epipolar = |a: &TrackObservation, b: &TrackObservation| -> Option<f64> {
        let pa = sim.t_scene_camera(frames[a.frame as usize].t_mid_s());
        let pb = sim.t_scene_camera(frames[b.frame as usize].t_mid_s());
        let rel = pb.inverse() * pa; // camera a into camera b
        let baseline = rel.translation();
        let ba = rel.rotation() * equirect_unproject(a.u, a.v, w, h);
        let normal = baseline.cross(&ba);
        if baseline.norm() < 0.02 || normal.norm() < 0.2 * baseline.norm() {
            return None;
        }
        let bb = equirect_unproject(b.u, b.v, w, h);
        Some(normal.normalize().dot(&bb).abs().asin() * w / (2.0 * std::f64::consts::PI))
    };
    // Per gap between the observations compared: (median, p90) in pixels.
    let mut by_gap = Vec::new();
    for gap in [5usize, 10, 20, 40] {
        let mut e: Vec<f64> = set
            .tracks
            .iter()
            .filter_map(|t| {
                t.observations
                    .get(gap)
                    .and_then(|b| epipolar(&t.observations[0], b))
            })
            .collect();
        assert!(
            e.len() >= 100,
            "gap {gap}: only {} tracks with baseline",
            e.len()
        );
        let (m, p90) = (percentile(&mut e, 0.5), percentile(&mut e, 0.9));
        eprintln!(
            "gap {gap}: {} tracks, epipolar error median {m:.3} px, p90 {p90:.3} px",
            e.len()
        );
        by_gap.push((gap, m, p90));
    }
    let mut epi: Vec<f64> = set
        .tracks
        .iter()
        .filter_map(|t| {
            epipolar(
                &t.observations[0],
                &t.observations[t.observations.len() - 1],
            )
        })
        .collect();
    let lengths: Vec<usize> = set.tracks.iter().map(|t| t.observations.len()).collect();
    let mut sorted = lengths.iter().map(|&l| l as f64).collect::<Vec<_>>();
    let median_len = percentile(&mut sorted, 0.5);
    let mut fb: Vec<f64> = d.frames[1..].iter().map(|f| f.fb_error_median_px).collect();
    let fb_med = percentile(&mut fb, 0.5);
    let n_epi = epi.len();
    let (e_med, e_95) = (percentile(&mut epi, 0.5), percentile(&mut epi, 0.95));
    let alive: Vec<u32> = d.frames.iter().map(|f| f.alive).collect();
    eprintln!(
        "tiny temple/balloon seed 1: {} tracks kept of {} started, length median {median_len} \
         mean {:.1} max {}; alive per frame min {} max {}; FB error median {fb_med:.3} px; \
         epipolar error over {n_epi} tracks median {e_med:.3} px p95 {e_95:.3} px; \
         dropped fb {} other {}",
        d.tracks_kept,
        d.tracks_started,
        d.mean_track_length,
        d.max_track_length,
        alive.iter().min().unwrap_or(&0),
        alive.iter().max().unwrap_or(&0),
        d.frames.iter().map(|f| f.dropped_fb).sum::<u32>(),
        d.frames.iter().map(|f| f.dropped_other).sum::<u32>(),
    );
    assert_eq!(d.frames.len(), frames.len());
    assert!(d.tracks_kept >= 200, "too few tracks: {}", d.tracks_kept);
    assert!(
        alive.iter().all(|&a| a >= 100),
        "a frame with few live tracks: {alive:?}"
    );
    assert!(median_len >= 10.0, "tracks too short: median {median_len}");
    assert!(fb_med < 0.1, "forward-backward error median {fb_med}");
    assert!(n_epi >= 50, "only {n_epi} tracks with baseline");
    // Most features are static points tracked to a fraction of a pixel; the tail is corners
    // that are not points (the ground's far edge against the sky, statue silhouettes), which
    // slide with parallax: association's depth-edge test is what removes them.
    for (gap, m, p90) in by_gap {
        assert!(
            m < 0.5 && p90 < 2.0,
            "gap {gap}: epipolar median {m} p90 {p90}"
        );
    }
    assert!(e_med < 0.6, "first-to-last epipolar error median {e_med}");
}
