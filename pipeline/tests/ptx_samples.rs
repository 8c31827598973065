//! Every PTX (and PTS) file in `tests/data` through flyscan's readers: scan counts, grids,
//! missing points and transforms (row-vector convention) checked per file.

use flyscan_pipeline::formats::{ptx, read_scans};
use flyscan_pipeline::{Error, scan::Scan};
use nalgebra::{Point3, Vector3};
use std::path::PathBuf;

fn data(sub: &str) -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/data")).join(sub)
}

fn ptx(file: &str) -> Vec<Scan> {
    let path = data("ptx/pdal").join(file);
    read_scans(&path).unwrap_or_else(|e| panic!("{file}: {e}"))
}

fn names(sub: &str, ext: &str) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(data(sub))
        .expect("samples")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(ext))
        .collect();
    v.sort();
    v
}

#[test]
fn the_samples_are_the_ones_checked_here() {
    assert_eq!(
        names("ptx/pdal", ".ptx"),
        [
            "1.2-with-color.ptx",
            "complex-transform.ptx",
            "multiple-and-transform.ptx",
            "no-color.ptx"
        ]
    );
    assert_eq!(
        names("pts/pdal", ".pts"),
        ["autzen.pts", "bunny_8.pts", "site_56_8.pts", "test.pts"]
    );
}

#[test]
fn coloured_grid_is_column_major() {
    let scans = ptx("1.2-with-color.ptx");
    assert_eq!(scans.len(), 1);
    let s = &scans[0];
    // 15 columns x 71 rows, no missing points.
    assert_eq!(s.len(), 15 * 71);
    assert_eq!(s.points[0], [637012.24, 849028.31, 431.66]);
    assert_eq!(s.color.as_ref().map(|c| c[0]), Some([68, 77, 88]));
    assert_eq!(s.intensity.as_ref().map(|v| v[0]), Some(0.034912));
    let (row, column) = (
        s.row.as_ref().expect("rows"),
        s.column.as_ref().expect("columns"),
    );
    assert_eq!((row[0], column[0]), (0, 0));
    assert_eq!((row[70], column[70]), (70, 0));
    assert_eq!((row[71], column[71]), (0, 1));
    assert_eq!((row[1064], column[1064]), (70, 14));
    assert_eq!(s.pose, nalgebra::Isometry3::identity());
}

#[test]
fn no_colour_file_has_intensity_only() {
    let s = &ptx("no-color.ptx")[0];
    assert_eq!(s.len(), 15);
    assert_eq!(s.color, None);
    assert_eq!(s.row, Some(vec![0; 15]));
    assert_eq!(s.column, Some((0..15).collect()));
}

#[test]
fn complex_transform_becomes_the_pose_and_missing_points_are_skipped() {
    let s = &ptx("complex-transform.ptx")[0];
    // 2 columns x 6 rows; the first four and last four of the twelve are `0 0 0 0.5`.
    assert_eq!(s.len(), 4);
    assert_eq!(s.row, Some(vec![4, 5, 0, 1]));
    assert_eq!(s.column, Some(vec![0, 0, 1, 1]));
    assert_eq!(
        s.pose.translation.vector,
        Vector3::new(-3.028748, -3.819741, -1.384333)
    );
    // Row-vector convention: p' = p M, so the first matrix row is where the x axis goes.
    let x_axis = s.pose.rotation * Vector3::x();
    assert!(
        (x_axis - Vector3::new(0.999979, -0.003604, -0.005365)).norm() < 1e-5,
        "{x_axis}"
    );
    let p = s.pose * Point3::from(s.points[0]);
    let expected = Point3::new(
        -0.005630 * 0.999979 + 0.645218 * 0.003613 + -0.440506 * 0.005359 - 3.028748,
        -0.005630 * -0.003604 + 0.645218 * 0.999992 + -0.440506 * -0.001650 - 3.819741,
        -0.005630 * -0.005365 + 0.645218 * 0.001630 + -0.440506 * 0.999984 - 1.384333,
    );
    assert!((p - expected).norm() < 1e-5, "{p} vs {expected}");
}

#[test]
fn two_scans_one_with_a_scaling_transform_land_on_the_same_points() {
    let scans = ptx("multiple-and-transform.ptx");
    assert_eq!(scans.len(), 2);
    assert_eq!(
        scans.iter().map(|s| s.name.as_str()).collect::<Vec<_>>(),
        ["multiple-and-transform-0", "multiple-and-transform-1"]
    );
    // Scan 0 is 2x2 with z scaled by 2 and a translation (not rigid: applied to the points);
    // scan 1 is 4x1 with identity. Both describe the same four points.
    assert_eq!(scans[0].pose, nalgebra::Isometry3::identity());
    assert_eq!(scans[0].row, Some(vec![0, 1, 0, 1]));
    assert_eq!(scans[1].column, Some(vec![0, 1, 2, 3]));
    for (a, b) in scans[0].points.iter().zip(&scans[1].points) {
        for k in 0..3 {
            assert!((a[k] - b[k]).abs() < 1e-6, "{a:?} vs {b:?}");
        }
    }
}

#[test]
fn pts_samples_read_or_fail_cleanly() {
    let pts = |f: &str| ptx::read_pts(&data("pts/pdal").join(f));
    let autzen = pts("autzen.pts").expect("autzen").remove(0);
    assert_eq!(autzen.len(), 10);
    assert_eq!(autzen.color.as_ref().map(|c| c[0]), Some([52, 70, 64]));
    // Leica intensity −2048..2047 maps linearly to [0, 1]: −1613 → 435/4095.
    assert_eq!(
        autzen.intensity.as_ref().map(|v| v[0]),
        Some(435.0 / 4095.0)
    );
    let site = pts("site_56_8.pts").expect("site").remove(0);
    assert_eq!((site.len(), site.color.is_none()), (8, true));
    let test = pts("test.pts").expect("test").remove(0);
    assert_eq!(test.len(), 19);
    // bunny_8.pts declares 8 points and holds 9: counts that disagree are an error.
    let err = pts("bunny_8.pts").expect_err("count mismatch");
    assert!(matches!(err, Error::Invalid { .. }));
    assert!(err.to_string().contains("line 10"), "{err}");
}
