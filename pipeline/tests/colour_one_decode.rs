//! One decode per frame (issue 18): colouring from the pixels tracking kept gives the colours
//! of the two-decode path (tracking's luma, then every frame again to RGB), point for point,
//! on a tiny simulated capture, with the default margin and with none (the fallback on a miss
//! is exercised by the unit tests of `rectify::colour`).

use flyscan_pipeline::Config;
use flyscan_pipeline::capture::Capture;
use flyscan_pipeline::progress::GO_ON;
use flyscan_pipeline::rectify::{self, ExtrinsicSource, Rectification, RectifyRequest};
use flyscan_sim::{MotionKind, Scale, SceneKind, SimConfig};

fn rectify_with(capture: &Capture, from_tracking: bool, margin_deg_per_s: f64) -> Rectification {
    let mut config = Config::default();
    config.rectify.colour_from_tracking = from_tracking;
    config.rectify.colour_margin_deg_per_s = margin_deg_per_s;
    let request = RectifyRequest {
        capture,
        extrinsic: ExtrinsicSource::Rig,
        trajectory: None,
        baselines: false,
    };
    rectify::run(&request, &config, &|_, _| GO_ON)
        .expect("rectify")
        .expect_solved("rectify")
}

#[test]
fn colours_from_tracking_equal_the_two_decode_colours() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let config = SimConfig {
        give_extrinsic: true,
        ..SimConfig::new(SceneKind::Temple, MotionKind::Balloon, Scale::Tiny, 1)
    };
    flyscan_sim::simulate(&config, tmp.path(), &|_| {}).expect("simulate");
    let capture = Capture::open(tmp.path()).expect("open capture");

    let two_decodes = rectify_with(&capture, false, 0.0);
    let defaults = rectify::RectifyConfig::default();
    let one_decode = rectify_with(&capture, true, defaults.colour_margin_deg_per_s);
    let no_margin = rectify_with(&capture, true, 0.0);

    // Tracking saw the same luma: the same tracks, hence the same motion and points.
    let tracks = |r: &Rectification| {
        r.estimation
            .as_ref()
            .expect("estimated")
            .tracks
            .tracks
            .clone()
    };
    assert_eq!(tracks(&one_decode), tracks(&two_decodes));
    assert_eq!(one_decode.trajectory, two_decodes.trajectory);
    assert_eq!(one_decode.rectified.points, two_decodes.rectified.points);

    let (old, new, bare) = (
        &two_decodes.rectify,
        &one_decode.rectify,
        &no_margin.rectify,
    );
    eprintln!(
        "two decodes: {} coloured, {} frames decoded again; one decode: {} coloured ({} from \
         tracking's decode), {} misses, {} frames decoded again, {} kB kept; no margin: {} \
         misses, {} frames decoded again",
        old.coloured,
        old.colour_frames_decoded,
        new.coloured,
        new.coloured_from_tracking,
        new.colour_misses,
        new.colour_frames_decoded,
        new.colour_kept_bytes / 1000,
        bare.colour_misses,
        bare.colour_frames_decoded,
    );
    assert!(old.coloured > 0 && old.colour_frames_decoded > 0);
    for (name, run) in [("default margin", &one_decode), ("no margin", &no_margin)] {
        assert_eq!(
            run.rectified.color, two_decodes.rectified.color,
            "{name}: colours differ from the two-decode path"
        );
        assert_eq!(run.rectify.coloured, old.coloured, "{name}");
    }
    // The default margin holds nearly every point. With none (1 px of slack) a tiny capture
    // may or may not miss; either way a miss is a frame decoded again, never a wrong colour.
    assert!(
        new.colour_frames_decoded * 10 <= old.colour_frames_decoded,
        "{} of {} frames decoded again",
        new.colour_frames_decoded,
        old.colour_frames_decoded
    );
    assert!(new.coloured_from_tracking * 10 >= new.coloured * 9);
    assert_eq!(bare.colour_misses > 0, bare.colour_frames_decoded > 0);
}
