//! Alignment of real multi-scan files written by other software (`../shared/data`), without a
//! guess: PDAL's `A_B.e57` and `A_moved_B.e57` hold the same two scans, scan A moved by a known
//! translation in the second; four of the six points move, so the registration must find the
//! motion most points share.

use flyscan_pipeline::align::inputs::{LoadOptions, load_input};
use flyscan_pipeline::align::{AlignConfig, Route, align_scans};
use std::path::PathBuf;

fn data(rel: &str) -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data")).join(rel)
}

/// PDAL's test suite moved scan A by this (metres).
const A_MOVED_BY_M: [f64; 3] = [0.83276, 2.05460, 0.0];

#[test]
fn pdal_moved_scan_is_registered_without_a_guess() {
    let options = LoadOptions::default();
    for (fixed, moved) in [("A_B", "A_moved_B"), ("A4", "A4_moved")] {
        let inputs: Vec<_> = [fixed, moved]
            .iter()
            .map(|f| load_input(&data(&format!("e57/pdal/{f}.e57")), &options).expect("reads"))
            .collect();
        let clouds: Vec<_> = inputs.iter().map(|i| i.cloud.clone()).collect();
        let a = align_scans(&clouds, None, &AlignConfig::default(), &|_| {}).expect("aligned");
        let (_, pair) = a.pairs[1].as_ref().expect("registered");
        assert_eq!(pair.route, Route::Geometric);
        // The moved file's frame maps back onto the fixed one by minus the move.
        let t = a.transforms[1].translation.vector;
        for k in 0..3 {
            assert!((t[k] + A_MOVED_BY_M[k]).abs() < 1e-4, "{fixed}: {t:?}");
        }
        assert!(a.transforms[1].rotation.angle() < 1e-5);
        assert_eq!(pair.icp.pairs, 4, "the four points of scan A agree");
    }
}
