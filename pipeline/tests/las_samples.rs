//! Every LAS/LAZ file in `tests/data/las` read through flyscan's reader, with the facts the
//! data README gives checked exactly, plus write/read round trips (LAS and LAZ).

use flyscan_pipeline::formats::las::{self, GpsTimeKind};
use flyscan_pipeline::formats::{ScanFormat, read_scans, write_scan};
use flyscan_pipeline::{Error, scan::Scan};
use proptest::prelude::*;
use std::path::{Path, PathBuf};

fn data() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/data"))
}

/// What a sample must give: `Ok((points, point format))` or an error containing the text.
type Expected = Result<(usize, u8), &'static str>;

const EXPECTED: &[(&str, Expected)] = &[
    ("las/las-rs/32-1-472-150-76.laz", Ok((5_658, 1))),
    ("las/las-rs/autzen.copc.laz", Ok((107, 7))),
    ("las/las-rs/autzen.laz", Ok((106, 3))),
    ("las/las-rs/extrabytes.laz", Ok((1_065, 3))),
    ("las/laspy/1_4_w_evlr.las", Ok((1_000, 6))),
    ("las/laspy/1_4_w_evlr.laz", Ok((1_000, 6))),
    ("las/laspy/append-bug.laz", Ok((37_805, 8))),
    ("las/laspy/autzen.las", Ok((106, 1))),
    ("las/laspy/autzen_geo_proj.las", Ok((106, 1))),
    ("las/laspy/autzen_trim.laz", Ok((110_000, 3))),
    ("las/laspy/extra.laz", Ok((1_065, 3))),
    ("las/laspy/extrabytes.las", Ok((1_065, 3))),
    (
        "las/laspy/file_with_both_wkt_and_geotiff_vlrs.las",
        Ok((25_408, 6)),
    ),
    ("las/laspy/fullwave.laz", Ok((10_750, 10))),
    ("las/laspy/plane.laz", Ok((28_185, 3))),
    ("las/laspy/simple.copc.laz", Ok((1_065, 7))),
    ("las/laspy/simple.las", Ok((1_065, 3))),
    ("las/laspy/simple.laz", Ok((1_065, 3))),
    ("las/laspy/simple1_1.las", Ok((1_065, 1))),
    ("las/laspy/simple1_3.las", Ok((999, 4))),
    ("las/laspy/simple1_4.las", Ok((22_600, 7))),
    ("las/laspy/simple_with_page.copc.laz", Ok((1_065, 7))),
    ("las/laspy/test1_4.las", Ok((1_000, 6))),
    ("las/laspy/unregistered_extra_bytes.las", Ok((4, 6))),
    ("las/laspy/vegetation_1_3.las", Ok((10_683, 1))),
    ("las/pdal/1.2-with-color.las", Ok((1_065, 3))),
    ("las/pdal/100-points.las", Ok((100, 3))),
    ("las/pdal/4_6_crop.las", Ok((23_875, 3))),
    ("las/pdal/autzen-bmx-2010.las", Ok((829, 7))),
    ("las/pdal/autzen-bmx-2023.las", Ok((687, 7))),
    ("las/pdal/autzen-point-format-3.las", Ok((106, 3))),
    ("las/pdal/autzen-thin.las", Ok((10_653, 3))),
    ("las/pdal/autzen-utm.las", Ok((1_065, 3))),
    ("las/pdal/autzen_trim.las", Ok((110_000, 3))),
    ("las/pdal/epsg_4326.las", Ok((5_380, 0))),
    (
        "las/pdal/gps-time-nan.las",
        Err("point 0 has a non-finite gps_time"),
    ),
    ("las/pdal/interesting.las", Ok((1_065, 3))),
    ("las/pdal/mvk-thin.las", Ok((6_280, 1))),
    ("las/pdal/prec3.las", Ok((110, 3))),
    ("las/pdal/sample_c.las", Ok((14_408, 3))),
    ("las/pdal/spurious.las", Ok((1_065, 3))),
    ("las/pdal/warsaw_small.las", Ok((3_000, 3))),
];

/// Every .las/.laz file below `tests/data`, relative to it.
fn all_las_files() -> Vec<String> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        for entry in std::fs::read_dir(dir).expect("readable data folder") {
            let path = entry.expect("entry").path();
            if path.is_dir() {
                walk(&path, out);
            } else if matches!(
                ScanFormat::from_extension(&path),
                Some(ScanFormat::Las | ScanFormat::Laz)
            ) {
                out.push(path);
            }
        }
    }
    let mut files = Vec::new();
    walk(&data(), &mut files);
    let mut rel: Vec<String> = files
        .iter()
        .map(|p| {
            p.strip_prefix(data())
                .expect("below data")
                .display()
                .to_string()
        })
        .collect();
    rel.sort();
    rel
}

fn read(rel: &str) -> (Scan, las::LasInfo) {
    las::read_with_info(&data().join(rel)).unwrap_or_else(|e| panic!("{rel}: {e}"))
}

fn span_s(scan: &Scan) -> f64 {
    let (a, b) = scan.time_range().expect("has time");
    b - a
}

#[test]
fn every_sample_reads_or_fails_as_expected() {
    let files = all_las_files();
    let listed: Vec<&str> = EXPECTED.iter().map(|(f, _)| *f).collect();
    assert_eq!(files, listed, "the table must list every LAS/LAZ sample");
    for (rel, expected) in EXPECTED {
        let path = data().join(rel);
        match (las::read_with_info(&path), expected) {
            (Ok((scan, info)), Ok((n, format))) => {
                assert_eq!((scan.len(), info.point_format), (*n, *format), "{rel}");
                assert_eq!(info.number_of_points, *n as u64, "{rel}");
                assert_eq!(info.compressed, rel.ends_with(".laz"), "{rel}");
                scan.check_consistent()
                    .unwrap_or_else(|m| panic!("{rel}: {m}"));
                // The dispatcher gives the same scan.
                let via_dispatch = read_scans(&path).expect("dispatch");
                assert_eq!(via_dispatch, vec![scan], "{rel}");
            }
            (Err(e), Err(text)) => {
                assert!(matches!(e, Error::Invalid { .. }), "{rel}: {e:?}");
                let message = e.to_string();
                assert!(message.contains(text), "{rel}: {message}");
                assert!(message.contains("gps-time-nan.las"), "{rel}: {message}");
            }
            (got, want) => panic!(
                "{rel}: got {:?}, expected {want:?}",
                got.map(|(s, _)| s.len())
            ),
        }
    }
}

#[test]
fn autzen_trim_las_and_laz_match_the_readme() {
    let (las_scan, las_info) = read("las/pdal/autzen_trim.las");
    let (laz_scan, laz_info) = read("las/laspy/autzen_trim.laz");
    for (scan, info) in [(&las_scan, &las_info), (&laz_scan, &laz_info)] {
        assert_eq!(scan.len(), 110_000);
        assert_eq!(info.version, (1, 2));
        assert_eq!(info.point_format, 3);
        assert_eq!(info.time_kind, Some(GpsTimeKind::Week));
        assert!((span_s(scan) - 6.513).abs() < 0.0005, "{}", span_s(scan));
        assert_eq!(info.first_time_reversal, None, "monotonic");
        let color = scan.color.as_ref().expect("RGB");
        assert!(color.iter().any(|c| c != &color[0]), "colour varies");
        // Intensity 0..254 in the file, on the 16-bit LAS scale here.
        let max = scan
            .intensity
            .as_ref()
            .expect("intensity")
            .iter()
            .copied()
            .fold(0.0, f32::max);
        assert_eq!((max * 65535.0).round(), 254.0);
        // Week time stays week-relative.
        let (t0, t1) = scan.time_range().expect("time");
        assert!(t0 >= 0.0 && t1 < 604_800.0);
    }
    assert_eq!(las_scan.points, laz_scan.points);
    assert_eq!(las_scan.time_s, laz_scan.time_s);
    assert_eq!(las_scan.color, laz_scan.color);
}

#[test]
fn fullwave_format_10_reads() {
    let (scan, info) = read("las/laspy/fullwave.laz");
    assert_eq!(
        (scan.len(), info.version, info.point_format),
        (10_750, (1, 4), 10)
    );
    assert!((span_s(&scan) - 0.989).abs() < 0.0005, "{}", span_s(&scan));
}

#[test]
fn vegetation_is_reported_unsorted_and_kept_in_file_order() {
    let (mut scan, info) = read("las/laspy/vegetation_1_3.las");
    assert_eq!(scan.len(), 10_683);
    assert!((span_s(&scan) - 1.533).abs() < 0.0005, "{}", span_s(&scan));
    assert_eq!(info.first_time_reversal, Some(1));
    assert_eq!(scan.first_time_reversal(), Some(1));
    scan.sort_by_time();
    assert_eq!(scan.first_time_reversal(), None);
}

#[test]
fn adjusted_standard_time_becomes_absolute_gps_seconds() {
    let (scan, info) = read("las/las-rs/32-1-472-150-76.laz");
    assert_eq!(scan.len(), 5_658);
    assert_eq!(info.time_kind, Some(GpsTimeKind::AdjustedStandard));
    let (t0, t1) = scan.time_range().expect("time");
    // Stored values are around 2.9e7 (GPS seconds − 1e9); absolute GPS seconds are ~1.03e9
    // (a 2012 flight).
    assert!(t0 > 1.0e9 && t1 < 1.1e9, "{t0} {t1}");
}

#[test]
fn truncated_copies_fail_cleanly() {
    let bytes = std::fs::read(data().join("las/pdal/100-points.las")).expect("sample");
    for cut in [0, 10, 100, 226, 227, 300, bytes.len() - 1] {
        let cursor = std::io::Cursor::new(bytes[..cut].to_vec());
        let err = las::read_from_reader(cursor, Path::new("cut.las")).expect_err("truncated");
        assert!(err.to_string().starts_with("cut.las: "), "{err}");
    }
}

fn scan_strategy() -> impl Strategy<Value = (Scan, bool)> {
    (1usize..40, any::<bool>(), any::<bool>()).prop_flat_map(|(n, with_color, compressed)| {
        (
            prop::collection::vec(prop::array::uniform3(-5_000.0f64..5_000.0), n),
            prop::collection::vec(0.0f32..=1.0, n),
            prop::collection::vec(0.0f64..3_600.0, n),
            prop::collection::vec(any::<[u8; 3]>(), n),
        )
            .prop_map(move |(points, intensity, dt, color)| {
                let scan = Scan {
                    name: "p".into(),
                    points,
                    intensity: Some(intensity),
                    // Absolute (Unix/GPS-scale) times, on whole microseconds.
                    time_s: Some(dt.iter().map(|d| 1.7e9 + (d * 1e6).round() / 1e6).collect()),
                    color: with_color.then_some(color),
                    ..Default::default()
                };
                (scan, compressed)
            })
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]
    #[test]
    fn write_then_read_keeps_points_times_intensity_colour((scan, compressed) in scan_strategy()) {
        let dir = tempfile::tempdir().expect("tempdir");
        let (name, format) = if compressed { ("p.laz", ScanFormat::Laz) } else { ("p.las", ScanFormat::Las) };
        let path = dir.path().join(name);
        write_scan(&path, &scan, format).expect("write");
        let back = read_scans(&path).expect("read").remove(0);
        prop_assert_eq!(back.len(), scan.len());
        for (a, b) in scan.points.iter().zip(&back.points) {
            for k in 0..3 {
                prop_assert!((a[k] - b[k]).abs() <= 0.5e-4 + 1e-9, "{:?} vs {:?}", a, b);
            }
        }
        let (t, u) = (scan.time_s.as_ref().expect("t"), back.time_s.as_ref().expect("t"));
        for (a, b) in t.iter().zip(u) {
            prop_assert!((a - b).abs() < 1e-6, "{} vs {}", a, b);
        }
        let (i, j) = (scan.intensity.as_ref().expect("i"), back.intensity.as_ref().expect("i"));
        for (a, b) in i.iter().zip(j) {
            prop_assert!((a - b).abs() <= 0.5 / 65535.0 + 1e-7, "{} vs {}", a, b);
        }
        prop_assert_eq!(&back.color, &scan.color);
        // No temporary file left beside the output.
        prop_assert_eq!(std::fs::read_dir(dir.path()).expect("dir").count(), 1);
    }
}

/// Regression (found by `fuzz/` in its first minute): three bytes changed in fullwave.laz made
/// the laz decoder's `debug_assert!(sym < 1 << 16)` panic. The reader must report it instead.
#[test]
fn fullwave_with_three_changed_bytes_does_not_panic() {
    let mut bytes = std::fs::read(data().join("las/laspy/fullwave.laz")).expect("sample");
    for (offset, value) in [(10_811, 0o144), (56_591, 0o64), (112_287, 0o60)] {
        bytes[offset] = value;
    }
    let result = las::read_from_reader(std::io::Cursor::new(bytes), Path::new("mutated.laz"));
    if cfg!(debug_assertions) {
        // Test builds keep the decoder's assertion: it fires, and the reader reports it.
        let e = result.expect_err("corrupt");
        assert!(matches!(e, Error::Invalid { .. }), "{e:?}");
        assert!(
            e.to_string().contains("decoder failed on corrupt data"),
            "{e}"
        );
    } else if let Err(e) = result {
        // Without debug assertions the decoder may run on and return (garbage) points.
        assert!(matches!(e, Error::Invalid { .. }), "{e:?}");
    }
}
