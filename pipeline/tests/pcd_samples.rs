//! The PCD sample in `tests/data` (a real street lidar cloud) through flyscan's reader.

use flyscan_pipeline::formats::{pcd, read_scans};
use std::path::PathBuf;

fn sample() -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../tests/data/calib/pjlab/lidar2camera/manual_calib/data/0.pcd"
    ))
}

#[test]
fn street_cloud_matches_the_readme() {
    let scans = read_scans(&sample()).expect("read");
    assert_eq!(scans.len(), 1);
    let s = &scans[0];
    assert_eq!(s.len(), 78_238);
    assert_eq!(s.name, "0");
    // First line of the ascii data: 21.647913 0.19822195 -1.8524752 11.
    // Ascii values are parsed as written (f64), not rounded to the declared 4-byte float.
    assert_eq!(s.points[0], [21.647913, 0.19822195, -1.8524752]);
    let intensity = s.intensity.as_ref().expect("intensity");
    // 8-bit intensities (max 254 in the file) map by /255.
    assert_eq!(intensity[0], 11.0 / 255.0);
    let max = intensity.iter().copied().fold(0.0, f32::max);
    assert_eq!(max, 254.0 / 255.0);
    assert_eq!(
        (s.time_s.is_none(), s.color.is_none(), s.row.is_none()),
        (true, true, true)
    );
    assert_eq!(s.pose, nalgebra::Isometry3::identity());
}

#[test]
fn truncated_sample_fails_cleanly() {
    let bytes = std::fs::read(sample()).expect("sample");
    let cut = &bytes[..bytes.len() / 2];
    let err = pcd::read_from_reader(std::io::Cursor::new(cut), std::path::Path::new("half.pcd"))
        .expect_err("truncated");
    assert!(err.to_string().contains("half.pcd"), "{err}");
}
