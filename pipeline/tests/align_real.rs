//! Alignment of real scans written by other software (`tests/data`), without a guess:
//! - PDAL's `A_B.e57` and `A_moved_B.e57` hold the same two scans, scan A moved by a known
//!   translation in the second; four of the six points move, so the registration must find the
//!   motion most points share.
//! - A real terrestrial scan of a pump room (`pumpAVisualReferenceImage.e57`, 155k points, a
//!   5 m room) cut into two parts of its sweep that share a third of their columns, the second
//!   turned by 110° and moved by 3.6 m: the geometric route must find that on real clutter
//!   (pipes, a pump, walls) in a scene a hundred times smaller than the simulated temple.

use flyscan_pipeline::Config;
use flyscan_pipeline::align::inputs::load_input;
use flyscan_pipeline::align::{AlignCloud, AlignConfig, Route, align_scans};
use flyscan_pipeline::formats::read_single_scan;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use std::path::PathBuf;

fn data(rel: &str) -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/data")).join(rel)
}

/// PDAL's test suite moved scan A by this (metres).
const A_MOVED_BY_M: [f64; 3] = [0.83276, 2.05460, 0.0];

#[test]
fn pdal_moved_scan_is_registered_without_a_guess() {
    let options = Config::default();
    for (fixed, moved) in [("A_B", "A_moved_B"), ("A4", "A4_moved")] {
        let inputs: Vec<_> = [fixed, moved]
            .iter()
            .map(|f| load_input(&data(&format!("e57/pdal/{f}.e57")), &options).expect("reads"))
            .collect();
        let clouds: Vec<_> = inputs.iter().map(|i| i.cloud.clone()).collect();
        let a = align_scans(&clouds, None, &AlignConfig::default(), &|_| {})
            .expect("aligned")
            .expect_solved("aligned");
        let (_, pair) = a.pairs[1].as_ref().expect("registered");
        assert_eq!(pair.route, Route::Geometric);
        // The moved file's frame maps back onto the fixed one by minus the move.
        let t = a.transforms[1].translation();
        for k in 0..3 {
            assert!((t[k] + A_MOVED_BY_M[k]).abs() < 1e-4, "{fixed}: {t:?}");
        }
        assert!(a.transforms[1].rotation().angle() < 1e-5);
        assert_eq!(pair.icp.pairs, 4, "the four points of scan A agree");
    }
}

#[test]
fn two_parts_of_a_real_room_scan_are_registered_without_a_guess() {
    let scan = read_single_scan(&data("e57/pye57/pumpAVisualReferenceImage.e57")).expect("reads");
    let columns = scan.column.as_ref().expect("a structured scan has columns");
    let last = *columns.iter().max().expect("points");
    // Columns [0, 60 %] and [40 %, 100 %] of the sweep: a third of each part is shared.
    let (a_end, b_start) = (last * 6 / 10, last * 4 / 10);
    let part = |keep: &dyn Fn(u32) -> bool| -> Vec<[f64; 3]> {
        scan.points
            .iter()
            .zip(columns)
            .filter(|(_, c)| keep(**c))
            .map(|(p, _)| *p)
            .collect()
    };
    let a = part(&|c| c <= a_end);
    let b = part(&|c| c >= b_start);
    let moved = Isometry3::from_parts(
        Translation3::new(3.0, -2.0, 0.5),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 110f64.to_radians()),
    );
    let b_moved: Vec<[f64; 3]> = b
        .iter()
        .map(|p| (moved * Point3::from(*p)).coords.into())
        .collect();
    let clouds = [
        AlignCloud {
            name: "columns 0-60 %".into(),
            points: a,
            ..Default::default()
        },
        AlignCloud {
            name: "columns 40-100 %, moved".into(),
            points: b_moved,
            viewpoint: moved.translation.vector.into(),
            ..Default::default()
        },
    ];
    let aligned = align_scans(&clouds, None, &AlignConfig::default(), &|_| {})
        .expect("aligned")
        .expect_solved("aligned");
    let (_, pair) = aligned.pairs[1].as_ref().expect("registered");
    assert_eq!(pair.route, Route::Geometric);
    // The moved part maps back by the inverse of the move.
    let error = aligned.transforms[1].isometry() * moved;
    let (t, r) = (
        error.translation.vector.norm(),
        error.rotation.angle().to_degrees(),
    );
    assert!(t < 0.01 && r < 0.1, "off by {:.1} mm, {r:.3} deg", t * 1e3);
}
