//! The E57 reader against real files written by other software (`tests/data/e57`, provenance
//! in `tests/data/MANIFEST.tsv`, facts in `tests/data/README.md`), and the writer against the
//! reader. Every `.e57` file there must have a declared outcome below: a new sample file fails
//! the suite until someone says what it should read as.

use flyscan_pipeline::Error;
use flyscan_pipeline::formats::e57::{self, E57ImageKind};
use flyscan_pipeline::formats::read_scans;
use flyscan_pipeline::scan::Scan;
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use std::path::{Path, PathBuf};

const DATA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/data");

fn sample(rel: &str) -> PathBuf {
    Path::new(DATA).join("e57").join(rel)
}

fn read_ok(rel: &str) -> Vec<Scan> {
    match e57::read(&sample(rel)) {
        Ok(s) => s,
        Err(e) => panic!("{rel} should read: {e}"),
    }
}

fn min_max<T: Copy + PartialOrd>(v: &[T]) -> (T, T) {
    let mut lo = v[0];
    let mut hi = v[0];
    for &x in v {
        if x < lo {
            lo = x;
        }
        if x > hi {
            hi = x;
        }
    }
    (lo, hi)
}

/// What reading a sample file must give.
enum Outcome {
    /// Reads; the point count of each scan, in file order.
    Scans(&'static [usize]),
    /// Fails with `Error::Invalid` whose message contains this text.
    Invalid(&'static str),
}

/// Every E57 sample file and its expected outcome (why, where it is not obvious).
const OUTCOMES: &[(&str, Outcome)] = &[
    ("cry-inc/bunnyDouble.e57", Outcome::Scans(&[30_571])),
    ("cry-inc/bunnyFloat.e57", Outcome::Scans(&[30_571])),
    ("cry-inc/bunnyInt19.e57", Outcome::Scans(&[30_571])),
    ("cry-inc/bunnyInt21.e57", Outcome::Scans(&[30_571])),
    ("cry-inc/bunnyInt24.e57", Outcome::Scans(&[30_571])),
    ("cry-inc/bunnyInt32.e57", Outcome::Scans(&[30_571])),
    // 3 records, cartesianInvalidState (stored as a float, as PDAL does) 0 for one of them.
    (
        "cry-inc/cartesian_invalid_state_single.e57",
        Outcome::Scans(&[1]),
    ),
    (
        "cry-inc/corrupt_crc.e57",
        Outcome::Invalid("CRC check failed"),
    ),
    // No data3D entry at all: a valid file with no scan.
    ("cry-inc/empty.e57", Outcome::Scans(&[])),
    ("cry-inc/empty_pc.e57", Outcome::Scans(&[0])),
    (
        "cry-inc/float_intensity_without_min_max.e57",
        Outcome::Scans(&[1]),
    ),
    ("cry-inc/integer_intensity.e57", Outcome::Scans(&[2])),
    ("cry-inc/las2e57_no_images_tag.e57", Outcome::Scans(&[153])),
    ("cry-inc/no_ext_namespace.e57", Outcome::Scans(&[1])),
    ("cry-inc/original_guids.e57", Outcome::Scans(&[1])),
    ("cry-inc/read_error.e57", Outcome::Scans(&[2_651])),
    ("cry-inc/scaled_integer_intensity.e57", Outcome::Scans(&[2])),
    (
        "cry-inc/tinyCartesianFloatRgb.e57",
        Outcome::Scans(&[2_090]),
    ),
    ("cry-inc/tiny_pc_and_images.e57", Outcome::Scans(&[2])),
    ("cry-inc/tiny_pc_with_extension.e57", Outcome::Scans(&[1])),
    ("cry-inc/tiny_spherical.e57", Outcome::Scans(&[180])),
    // Images only (a visual reference with a Leica distortion block), no scan.
    ("e57-js/file.e57", Outcome::Scans(&[])),
    ("e57-python/pipeSpherical.e57", Outcome::Scans(&[1_220])),
    (
        "libE57Format-test-data/3rdParty/las2e57/ColourRepresentation.e57",
        Outcome::Scans(&[153]),
    ),
    (
        "libE57Format-test-data/self/ColouredCubeDouble.e57",
        Outcome::Scans(&[7_680]),
    ),
    (
        "libE57Format-test-data/self/ColouredCubeFloat.e57",
        Outcome::Scans(&[7_680]),
    ),
    // recordCount 0: no record is read, so the broken section header is never reached.
    (
        "libE57Format-test-data/self/InvalidCVHeader.e57",
        Outcome::Scans(&[0]),
    ),
    // Three pinhole images with the Leica distortion extension, no scan.
    (
        "libE57Format-test-data/self/PinholeImageWithDistortionParameters.e57",
        Outcome::Scans(&[]),
    ),
    (
        "libE57Format-test-data/self/ZeroPoints.e57",
        Outcome::Scans(&[0]),
    ),
    // recordCount 0 with fileOffset 0 (an old libE57 bug): an empty scan, nothing to read.
    (
        "libE57Format-test-data/self/ZeroPointsInvalid.e57",
        Outcome::Scans(&[0]),
    ),
    (
        "libE57Format-test-data/self/bad-crc.e57",
        Outcome::Invalid("CRC check failed"),
    ),
    ("libE57Format-test-data/self/empty.e57", Outcome::Scans(&[])),
    (
        "libE57Format-test-data/self/test filename äöü.e57",
        Outcome::Scans(&[]),
    ),
    (
        "libE57Format-test-data/self/测试点云.e57",
        Outcome::Scans(&[]),
    ),
    ("pdal/A4.e57", Outcome::Scans(&[4])),
    ("pdal/A4_moved.e57", Outcome::Scans(&[4])),
    ("pdal/A_B.e57", Outcome::Scans(&[2, 4])),
    ("pdal/A_B_different_dims.e57", Outcome::Scans(&[1, 1])),
    ("pdal/A_merged_B.e57", Outcome::Scans(&[6])),
    ("pdal/A_moved_B.e57", Outcome::Scans(&[2, 4])),
    ("pdal/B2.e57", Outcome::Scans(&[2])),
    (
        "pye57/pumpAVisualReferenceImage.e57",
        Outcome::Scans(&[155_201]),
    ),
    ("pye57/testWithNormals.e57", Outcome::Scans(&[2])),
    ("pye57/translationWithoutRotation.e57", Outcome::Scans(&[4])),
];

fn e57_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let entries = std::fs::read_dir(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    for entry in entries {
        let path = entry.expect("directory entry").path();
        if path.is_dir() {
            e57_files(&path, out);
        } else if path
            .extension()
            .is_some_and(|x| x.eq_ignore_ascii_case("e57"))
        {
            out.push(path);
        }
    }
}

#[test]
fn every_sample_file_reads_as_declared() {
    let root = Path::new(DATA).join("e57");
    let mut files = Vec::new();
    e57_files(&root, &mut files);
    files.sort();
    assert!(files.len() >= OUTCOMES.len(), "sample folder incomplete");
    for path in &files {
        let rel = path
            .strip_prefix(&root)
            .expect("under the root")
            .to_string_lossy()
            .replace('\\', "/");
        let Some((_, outcome)) = OUTCOMES.iter().find(|(f, _)| *f == rel) else {
            panic!("{rel}: no declared outcome; add it to OUTCOMES");
        };
        let by_path = e57::read(path);
        // The in-memory entry point (what the fuzz targets call) must agree with the file one.
        let bytes = std::fs::read(path).expect("read sample bytes");
        let by_reader = e57::read_from_reader(std::io::Cursor::new(&bytes[..]), path);
        match (outcome, by_path, by_reader) {
            (Outcome::Scans(counts), Ok(scans), Ok(again)) => {
                let got: Vec<usize> = scans.iter().map(Scan::len).collect();
                assert_eq!(got, *counts, "{rel}: point counts");
                assert_eq!(scans, again, "{rel}: file and reader paths differ");
                for s in &scans {
                    s.check_consistent()
                        .unwrap_or_else(|m| panic!("{rel}: inconsistent scan: {m}"));
                }
            }
            (Outcome::Invalid(text), Err(Error::Invalid { message, .. }), Err(again)) => {
                assert!(message.contains(text), "{rel}: message {message:?}");
                assert!(again.to_string().contains(text), "{rel}: {again}");
            }
            (_, by_path, _) => panic!("{rel}: unexpected outcome {by_path:?}"),
        }
    }
}

#[test]
fn pump_scan_has_the_documented_structure() {
    let path = "pye57/pumpAVisualReferenceImage.e57";
    let scans = read_ok(path);
    assert_eq!(scans.len(), 1);
    let s = &scans[0];
    assert_eq!(s.name, "pumpA");
    assert_eq!(s.len(), 155_201);
    assert!(s.time_s.is_none(), "the pump scan has no timestamps");
    // intensityLimits are 0..32767 in units of 1/32767: normalising maps the raw values onto
    // themselves, so the documented raw range 0.384–0.698 is what we see.
    let (lo, hi) = min_max(s.intensity.as_ref().expect("intensity"));
    assert!(
        (lo - 0.384).abs() < 1e-3 && (hi - 0.698).abs() < 1e-3,
        "{lo}..{hi}"
    );
    assert_eq!(min_max(s.row.as_ref().expect("rows")), (0, 1073));
    assert_eq!(min_max(s.column.as_ref().expect("columns")), (0, 344));
    let color = s.color.as_ref().expect("colour");
    assert_eq!(color.len(), s.len());
    assert!(color.iter().any(|c| c[0] > 200) && color.iter().any(|c| c[0] < 50));
    // The grid steps: about 0.25° of azimuth per column and 0.068° of elevation per row.
    let (az_per_col, el_per_row) = grid_steps_deg(s);
    eprintln!("pump grid: {az_per_col:.4}° azimuth per column, {el_per_row:.4}° elevation per row");
    assert!(
        (az_per_col.abs() - 0.25).abs() < 0.02,
        "{az_per_col}° per column"
    );
    assert!(
        (el_per_row.abs() - 0.068).abs() < 0.005,
        "{el_per_row}° per row"
    );

    let images = e57::list_images(&sample(path)).expect("images");
    assert_eq!(images.len(), 1);
    let img = &images[0];
    assert_eq!(img.name, "pumpVisual");
    assert_eq!(img.kind, E57ImageKind::VisualReference);
    assert_eq!((img.width, img.height, img.format), (3072, 2304, "jpeg"));
    assert_eq!(img.pose, None);
    let jpeg = e57::read_image_bytes(&sample(path), 0).expect("image bytes");
    assert_eq!(jpeg.len() as u64, img.byte_len);
    let dims = image::ImageReader::new(std::io::Cursor::new(&jpeg))
        .with_guessed_format()
        .expect("guess")
        .into_dimensions()
        .expect("JPEG header");
    assert_eq!(dims, (3072, 2304));
}

/// Least-squares slopes of azimuth against column (with the row fixed) and elevation against
/// row (with the column fixed), in degrees, from neighbouring grid points.
fn grid_steps_deg(s: &Scan) -> (f64, f64) {
    let (rows, cols) = (
        s.row.as_ref().expect("rows"),
        s.column.as_ref().expect("columns"),
    );
    let mut at = std::collections::HashMap::new();
    for (i, (r, c)) in rows.iter().zip(cols).enumerate() {
        at.insert((*r, *c), i);
    }
    let angles = |i: usize| {
        let [x, y, z] = s.points[i];
        (y.atan2(x), z.atan2(x.hypot(y)))
    };
    let (mut d_az, mut n_az, mut d_el, mut n_el) = (0.0, 0, 0.0, 0);
    for (&(r, c), &i) in &at {
        if let Some(&j) = at.get(&(r, c + 1)) {
            let d = angles(j).0 - angles(i).0;
            if d.abs() < 0.1 {
                d_az += d;
                n_az += 1;
            }
        }
        if let Some(&j) = at.get(&(r + 1, c)) {
            let d = angles(j).1 - angles(i).1;
            if d.abs() < 0.1 {
                d_el += d;
                n_el += 1;
            }
        }
    }
    (
        (d_az / f64::from(n_az)).to_degrees(),
        (d_el / f64::from(n_el)).to_degrees(),
    )
}

#[test]
fn cloudcompare_segment_and_faro_subsample() {
    let pipe = &read_ok("e57-python/pipeSpherical.e57")[0];
    assert_eq!(pipe.len(), 1_220);
    assert!(pipe.row.is_none() && pipe.column.is_none() && pipe.time_s.is_none());
    // intensityLimits are the data's own 0.3935–0.5555: normalised they span exactly 0..1.
    assert_eq!(
        min_max(pipe.intensity.as_ref().expect("intensity")),
        (0.0, 1.0)
    );
    assert!(pipe.color.is_some());

    let faro = &read_ok("cry-inc/tinyCartesianFloatRgb.e57")[0];
    assert_eq!(faro.len(), 2_090);
    let (zlo, zhi) = min_max(&faro.points.iter().map(|p| p[2]).collect::<Vec<_>>());
    assert!(zlo > 295.0 && zhi < 299.0, "z {zlo}..{zhi}");
    assert!(faro.color.is_some() && faro.intensity.is_none());

    let err = e57::read(&sample("cry-inc/corrupt_crc.e57")).expect_err("corrupt CRC");
    let message = err.to_string();
    assert!(matches!(err, Error::Invalid { .. }), "{message}");
    assert!(
        message.contains("corrupt_crc.e57") && message.contains("checksum"),
        "{message}"
    );
}

#[test]
fn six_bunny_encodings_agree_within_their_quantisation() {
    let reference = read_ok("cry-inc/bunnyDouble.e57").remove(0);
    // Scaled integers use a 1e-6 m step (error ≤ half of it); singles keep 24 bits of
    // mantissa on coordinates below 0.2 m.
    for (file, tolerance) in [
        ("cry-inc/bunnyFloat.e57", 2e-8),
        ("cry-inc/bunnyInt19.e57", 5.1e-7),
        ("cry-inc/bunnyInt21.e57", 5.1e-7),
        ("cry-inc/bunnyInt24.e57", 5.1e-7),
        ("cry-inc/bunnyInt32.e57", 5.1e-7),
    ] {
        let other = read_ok(file).remove(0);
        assert_eq!(other.len(), reference.len(), "{file}");
        let worst = reference
            .points
            .iter()
            .zip(&other.points)
            .flat_map(|(a, b)| (0..3).map(move |k| (a[k] - b[k]).abs()))
            .fold(0.0_f64, f64::max);
        assert!(worst <= tolerance, "{file}: worst difference {worst}");
    }
}

#[test]
fn image_kinds_and_their_parameters() {
    let path = sample("cry-inc/tiny_pc_and_images.e57");
    assert_eq!(read_ok("cry-inc/tiny_pc_and_images.e57")[0].len(), 2);
    let images = e57::list_images(&path).expect("images");
    let kinds: Vec<(&str, &E57ImageKind, u32, u32, &str)> = images
        .iter()
        .map(|i| (i.name.as_str(), &i.kind, i.width, i.height, i.format))
        .collect();
    assert_eq!(
        kinds,
        vec![
            ("visual", &E57ImageKind::VisualReference, 100, 100, "jpeg"),
            (
                "spherical",
                &E57ImageKind::Spherical {
                    pixel_width_rad: 0.0314,
                    pixel_height_rad: 0.0314
                },
                100,
                100,
                "png"
            ),
            (
                "pinhole",
                &E57ImageKind::Pinhole {
                    focal_length_m: 123.0,
                    pixel_width_m: 0.044,
                    pixel_height_m: 0.033,
                    principal_point_px: [23.0, 42.0],
                },
                100,
                100,
                "png"
            ),
            (
                "cylindrical",
                &E57ImageKind::Cylindrical {
                    radius_m: 666.0,
                    principal_y_px: 42.0,
                    pixel_width_rad: 0.044,
                    pixel_height_m: 0.033,
                },
                100,
                100,
                "png"
            ),
        ]
    );
    // The spherical image has a pose (its quaternion w=0.5, x=1 normalised) and names its scan.
    let pose = images[1].pose.expect("spherical pose");
    assert_eq!(pose.translation.vector.as_slice(), &[1.0, 2.0, 3.0]);
    assert!((pose.rotation.angle() - 2.0 * (1.0_f64 / 0.5).atan()).abs() < 1e-12);
    assert!(images[1].scan_guid.is_some());
    // The blobs are the PNG and JPEG they claim to be.
    let png = e57::read_image_bytes(&path, 1).expect("png");
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let jpeg = e57::read_image_bytes(&path, 0).expect("jpeg");
    assert_eq!(&jpeg[..2], &[0xff, 0xd8]);
    assert!(e57::read_image_bytes(&path, 4).is_err());
}

#[test]
fn packing_regression_file_is_all_zero() {
    let s = &read_ok("cry-inc/read_error.e57")[0];
    assert_eq!(s.len(), 2_651);
    assert!(s.points.iter().all(|p| *p == [0.0; 3]));
    assert!(
        s.intensity
            .as_ref()
            .expect("intensity")
            .iter()
            .all(|v| *v == 0.0)
    );
    assert!(
        s.color
            .as_ref()
            .expect("colour")
            .iter()
            .all(|c| *c == [0; 3])
    );
    assert!(s.row.as_ref().expect("rows").iter().all(|v| *v == 0));
    assert!(s.column.as_ref().expect("columns").iter().all(|v| *v == 0));
}

#[test]
fn pdal_multi_scan_files_and_the_moved_translation() {
    let ab = read_ok("pdal/A_B.e57");
    let moved = read_ok("pdal/A_moved_B.e57");
    let names: Vec<&str> = ab.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["B2 - Cloud", "A4 - Cloud"]);
    assert_eq!(ab[0].points, moved[0].points, "B is not moved");
    // A moved: every point shifted by the same vector (to the float precision of the file).
    let shift = |a: &Scan, b: &Scan| -> [f64; 3] {
        let d: Vec<[f64; 3]> = a
            .points
            .iter()
            .zip(&b.points)
            .map(|(p, q)| [q[0] - p[0], q[1] - p[1], q[2] - p[2]])
            .collect();
        for v in &d {
            for k in 0..3 {
                assert!(
                    (v[k] - d[0][k]).abs() < 1e-5,
                    "not a pure translation: {d:?}"
                );
            }
        }
        d[0]
    };
    let t = shift(&ab[1], &moved[1]);
    eprintln!("A_moved_B moves A by {t:?} m");
    assert!(
        (t[0] - 0.8328).abs() < 1e-3 && (t[1] - 2.0546).abs() < 1e-3,
        "{t:?}"
    );
    assert!(t[2].abs() < 1e-6, "{t:?}");
    let t_single = shift(&read_ok("pdal/A4.e57")[0], &read_ok("pdal/A4_moved.e57")[0]);
    for k in 0..3 {
        assert!((t_single[k] - t[k]).abs() < 1e-5, "{t_single:?} vs {t:?}");
    }
    // Different fields per scan.
    let dims = read_ok("pdal/A_B_different_dims.e57");
    assert!(dims[0].intensity.is_some() && dims[0].color.is_none());
    assert!(dims[1].intensity.is_none() && dims[1].color.is_some());
    // A merged file holds the union of both scans' points.
    assert_eq!(
        read_ok("pdal/A_merged_B.e57")[0].len(),
        ab[0].len() + ab[1].len()
    );
}

#[test]
fn poses_spherical_and_invalid_points() {
    let s = &read_ok("pye57/translationWithoutRotation.e57")[0];
    assert_eq!(s.pose.translation.vector.as_slice(), &[4.0, 5.0, 6.0]);
    assert_eq!(s.pose.rotation.angle(), 0.0);
    // Points stay in the scan frame: the pose is carried, not applied.
    assert_eq!(s.points[1], [1.0, 0.0, 0.0]);

    // Spherical coordinates become Cartesian ones: every tiny_spherical point is on the unit
    // sphere's upper half.
    let sph = &read_ok("cry-inc/tiny_spherical.e57")[0];
    for p in &sph.points {
        let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        assert!((r - 1.0).abs() < 1e-6 && p[2] >= -1e-9, "{p:?}");
    }

    let single = &read_ok("cry-inc/cartesian_invalid_state_single.e57")[0];
    assert_eq!(single.points, vec![[-1.0, -2.0, -3.0]]);
}

#[test]
fn written_scan_reads_back_exactly() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("capture scan.e57");
    let n = 20_000;
    let t0 = 1_712_345_678.000_001;
    let scan = Scan {
        name: "aerial scan 1".into(),
        points: (0..n)
            .map(|i| {
                let a = i as f64 * 1e-3;
                [12.5 * a.cos(), 12.5 * a.sin(), -3.0 + 1e-4 * i as f64]
            })
            .collect(),
        intensity: Some((0..n).map(|i| ((i * 7) % 256) as f32 / 255.0).collect()),
        time_s: Some((0..n).map(|i| t0 + i as f64 * 2.5e-5).collect()),
        row: Some((0..n).map(|i| (i % 1440) as u32).collect()),
        column: Some((0..n).map(|i| (i / 1440) as u32).collect()),
        color: Some(
            (0..n)
                .map(|i| [(i % 256) as u8, 128, (255 - i % 256) as u8])
                .collect(),
        ),
        pose: Isometry3::from_parts(
            Translation3::new(-4.0, 2.25, 31.0),
            UnitQuaternion::from_euler_angles(0.02, -0.05, 1.2),
        ),
        acquisition_s: None,
    };
    e57::write(&path, std::slice::from_ref(&scan)).expect("write");
    let back = read_scans(&path).expect("read through the dispatcher");
    assert_eq!(back.len(), 1);
    let b = &back[0];
    assert_eq!(b.name, scan.name);
    assert_eq!(b.points, scan.points);
    let (t, t_back) = (
        scan.time_s.as_ref().expect("t"),
        b.time_s.as_ref().expect("t back"),
    );
    let worst = t
        .iter()
        .zip(t_back)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(worst < 1e-6, "times differ by up to {worst} s");
    assert_eq!(b.time_s, scan.time_s, "Double timeStamps are exact");
    assert_eq!(b.intensity, scan.intensity);
    assert_eq!(b.row, scan.row);
    assert_eq!(b.column, scan.column);
    assert_eq!(b.color, scan.color);
    assert!((b.pose.translation.vector - scan.pose.translation.vector).norm() < 1e-12);
    assert!(b.pose.rotation.angle_to(&scan.pose.rotation) < 1e-12);
    assert!(e57::list_images(&path).expect("no images").is_empty());
}

#[test]
fn reference_library_edge_cases_have_their_content() {
    let dir = "libE57Format-test-data/self";
    let double = read_ok(&format!("{dir}/ColouredCubeDouble.e57")).remove(0);
    let single = read_ok(&format!("{dir}/ColouredCubeFloat.e57")).remove(0);
    for cube in [&double, &single] {
        assert!(
            cube.points
                .iter()
                .all(|p| p.iter().all(|c| (-0.5..=0.5).contains(c)))
        );
        assert_eq!(cube.color.as_ref().map(Vec::len), Some(7_680));
    }
    assert_eq!(double.color, single.color);
    let worst = double
        .points
        .iter()
        .zip(&single.points)
        .flat_map(|(a, b)| (0..3).map(move |k| (a[k] - b[k]).abs()))
        .fold(0.0_f64, f64::max);
    assert!(worst < 1e-7, "single vs double cube: {worst}");

    // Three 1x1 pinhole JPEGs carrying the Leica distortion extension (which we ignore).
    let images = e57::list_images(&sample(&format!(
        "{dir}/PinholeImageWithDistortionParameters.e57"
    )))
    .expect("images");
    let names: Vec<&str> = images.iter().map(|i| i.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "JPEG Image Test 1",
            "JPEG Image Test 2",
            "JPEG Image Test 3"
        ]
    );
    assert!(
        images.iter().all(
            |i| matches!(i.kind, E57ImageKind::Pinhole { .. }) && (i.width, i.height) == (1, 1)
        )
    );
    // Non-ASCII file names open like any other (both are valid files without scans).
    for name in ["test filename äöü.e57", "测试点云.e57"] {
        assert!(read_ok(&format!("{dir}/{name}")).is_empty());
    }
}
