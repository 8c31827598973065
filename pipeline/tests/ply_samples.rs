//! Every PLY file in `tests/data/ply` through flyscan's reader (each reads or fails with a
//! clear error, asserted per file), and write/read round trips with absolute times.

use flyscan_pipeline::formats::{ScanFormat, ply, read_scans, write_scan};
use flyscan_pipeline::{Error, scan::Scan};
use proptest::prelude::*;
use std::path::PathBuf;

fn data() -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../tests/data/ply/pdal"
    ))
}

/// Point count and first point, or the error text, for each sample.
#[allow(clippy::type_complexity)]
const EXPECTED: &[(&str, Result<(usize, [f64; 3]), &str>)] = &[
    (
        "issue_2421.ply",
        Ok((1, [1.23457, 12345.6789, 1234567890.12345])),
    ),
    ("mesh.ply", Ok((4, [1.0, 1.0, 0.0]))),
    ("mesh_fixed.ply", Ok((4, [1.0, 1.0, 0.0]))),
    ("no_vertex.ply", Err("no vertex element")),
    ("simple_binary.ply", Ok((3, [-1.0, 0.0, 0.0]))),
    ("simple_text.ply", Ok((3, [-1.0, 0.0, 0.0]))),
    // x, y and two other properties: no z.
    ("sized_dims.ply", Err("no z property")),
    (
        "text_extradim.ply",
        Ok((
            1,
            [
                -2.649440050125122,
                -13.095499992370605,
                0.006401150021702051,
            ],
        )),
    ),
    ("unsized_dims.ply", Err("no z property")),
];

#[test]
fn every_sample_reads_or_fails_as_expected() {
    let mut files: Vec<String> = std::fs::read_dir(data())
        .expect("ply samples")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".ply"))
        .collect();
    files.sort();
    let listed: Vec<&str> = EXPECTED.iter().map(|(f, _)| *f).collect();
    assert_eq!(files, listed, "the table must list every PLY sample");
    for (file, expected) in EXPECTED {
        let path = data().join(file);
        match (read_scans(&path), expected) {
            (Ok(scans), Ok((n, first))) => {
                assert_eq!(scans.len(), 1, "{file}");
                assert_eq!(scans[0].len(), *n, "{file}");
                assert_eq!(scans[0].points[0], *first, "{file}");
                assert_eq!(scans[0].time_s, None, "{file}");
            }
            (Err(e), Err(text)) => {
                assert!(matches!(e, Error::Invalid { .. }), "{file}: {e:?}");
                let m = e.to_string();
                assert!(m.contains(text) && m.contains(*file), "{file}: {m}");
            }
            (got, want) => panic!("{file}: got {:?}, expected {want:?}", got.map(|s| s.len())),
        }
    }
}

#[test]
fn extra_dimensions_are_ignored_and_colour_kept() {
    let s = ply::read(&data().join("text_extradim.ply"))
        .expect("read")
        .remove(0);
    assert_eq!(s.color, Some(vec![[63, 200, 64]]));
    assert_eq!(s.intensity, None);
}

#[test]
fn binary_and_text_samples_agree() {
    let a = ply::read(&data().join("simple_binary.ply"))
        .expect("binary")
        .remove(0);
    let b = ply::read(&data().join("simple_text.ply"))
        .expect("text")
        .remove(0);
    assert_eq!(a.points, b.points);
}

fn scan_strategy() -> impl Strategy<Value = Scan> {
    (0usize..50, any::<bool>(), any::<bool>()).prop_flat_map(|(n, with_color, with_grid)| {
        (
            prop::collection::vec(prop::array::uniform3(-1e6f64..1e6), n),
            prop::collection::vec(0.0f32..=1.0, n),
            prop::collection::vec(0.0f64..86_400.0, n),
            prop::collection::vec(any::<[u8; 3]>(), n),
            prop::collection::vec((0u32..5000, 0u32..5000), n),
        )
            .prop_map(move |(points, intensity, dt, color, grid)| Scan {
                name: "p".into(),
                points,
                intensity: Some(intensity),
                time_s: Some(dt.iter().map(|d| 1.7e9 + d).collect()),
                color: with_color.then_some(color),
                row: with_grid.then(|| grid.iter().map(|g| g.0).collect()),
                column: with_grid.then(|| grid.iter().map(|g| g.1).collect()),
                ..Default::default()
            })
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(32))]
    /// PLY stores doubles and the other fields natively: the round trip is exact.
    #[test]
    fn write_then_read_is_exact(scan in scan_strategy()) {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("p.ply");
        write_scan(&path, &scan, ScanFormat::Ply).expect("write");
        let back = read_scans(&path).expect("read").remove(0);
        prop_assert_eq!(back, scan);
        prop_assert_eq!(std::fs::read_dir(dir.path()).expect("dir").count(), 1);
    }
}
