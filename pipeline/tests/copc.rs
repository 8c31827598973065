//! COPC files written by `flyscan_pipeline::formats::copc`, read back by our own LAS reader
//! (as the LAZ they are) and by `copc-reader` (the COPC info VLR, the hierarchy, the points
//! level by level): every point present once, coordinates within the scale, attributes kept;
//! and nothing left behind by a refusal or a stop.
#![allow(clippy::unwrap_used)]

use copc_reader::{BoundsSelection, CopcFile, CopcReader, LodSelection};
use flyscan_pipeline::Error;
use flyscan_pipeline::formats::copc::{copc_file_name, write};
use flyscan_pipeline::formats::las::{ADJUSTED_STANDARD_OFFSET_S, WRITE_SCALE_M, read_with_info};
use flyscan_pipeline::progress::{GO_ON, STOP};
use flyscan_pipeline::scan::Scan;
use std::collections::{BTreeMap, HashMap};

/// A cloud over a 40 m x 30 m x 12 m box, of uneven density, with a unique time per
/// point (so each point read back is found again), intensity and colour.
fn cloud(n: usize, color: bool) -> Scan {
    let mut points = Vec::with_capacity(n);
    let mut state = 0x2545_f491_4f6c_dd1d_u64;
    let mut unit = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    for _ in 0..n {
        let (u, v, w) = (unit(), unit(), unit());
        points.push([
            1234.5 + 40.0 * u * u,
            -567.25 + 30.0 * v,
            80.0 + 12.0 * w.sqrt(),
        ]);
    }
    Scan {
        name: "c".into(),
        points,
        intensity: Some((0..n).map(|i| (i % 1001) as f32 / 1000.0).collect()),
        time_s: Some((0..n).map(|i| 1.4e9 + 17.0 + i as f64 * 1e-4).collect()),
        color: color.then(|| {
            (0..n)
                .map(|i| [(i % 256) as u8, (i / 256 % 256) as u8, (i * 7 % 256) as u8])
                .collect()
        }),
        ..Default::default()
    }
}

/// Index of each point by its time.
fn by_time(scan: &Scan) -> HashMap<u64, usize> {
    let t = scan.time_s.as_ref().expect("time");
    t.iter()
        .enumerate()
        .map(|(i, v)| (v.to_bits(), i))
        .collect()
}

fn close(a: [f64; 3], b: [f64; 3]) -> bool {
    (0..3).all(|k| (a[k] - b[k]).abs() <= WRITE_SCALE_M / 2.0 + 1e-9)
}

#[test]
fn our_las_reader_reads_every_point_back_once_with_its_attributes() {
    let dir = tempfile::tempdir().expect("tempdir");
    for color in [true, false] {
        let scan = cloud(150_000, color);
        let path = dir
            .path()
            .join(copc_file_name(if color { "rgb" } else { "grey" }));
        write(&path, &scan, &|| GO_ON).expect("write");
        let (back, info) = read_with_info(&path).expect("the COPC file reads as LAZ");
        assert!(info.compressed);
        assert_eq!(info.version, (1, 4));
        assert_eq!(info.point_format, if color { 7 } else { 6 });
        assert_eq!(back.len(), scan.len());
        let index = by_time(&scan);
        let mut seen = vec![false; scan.len()];
        let bt = back.time_s.as_ref().expect("time");
        for (j, t) in bt.iter().enumerate() {
            let i = *index.get(&t.to_bits()).expect("a time that was written");
            assert!(!seen[i], "point {i} twice");
            seen[i] = true;
            assert!(close(scan.points[i], back.points[j]), "point {i}");
            // Intensity is stored in 16 bits.
            let sixteen = |v: f32| (v * 65535.0).round() as u16;
            assert_eq!(
                back.intensity.as_ref().map(|v| sixteen(v[j])),
                scan.intensity.as_ref().map(|v| sixteen(v[i]))
            );
            assert_eq!(
                back.color.as_ref().map(|c| c[j]),
                scan.color.as_ref().map(|c| c[i])
            );
        }
        assert!(seen.iter().all(|s| *s));
        // The points are in octree order, not in the scan's.
        assert!(bt.windows(2).any(|w| w[1] < w[0]));
    }
}

#[test]
fn the_copc_info_and_hierarchy_are_valid_and_index_every_point() {
    let dir = tempfile::tempdir().expect("tempdir");
    let scan = cloud(250_000, true);
    let path = dir.path().join("merged.copc.laz");
    write(&path, &scan, &|| GO_ON).expect("write");

    // The first VLR, right after the 375-byte LAS 1.4 header, is the COPC info.
    let bytes = std::fs::read(&path).expect("read");
    assert_eq!(&bytes[0..4], b"LASF");
    assert_eq!(&bytes[377..382], b"copc\0");
    assert_eq!(u16::from_le_bytes([bytes[393], bytes[394]]), 1);

    let file = CopcFile::open(&path).expect("a COPC file");
    assert_eq!(file.header().number_of_points(), scan.len() as u64);
    let info = *file.copc_info();
    let t = scan.time_s.as_ref().expect("time");
    let adjusted = |v: f64| v - ADJUSTED_STANDARD_OFFSET_S;
    assert_eq!(info.gpstime_min, adjusted(t[0]));
    assert_eq!(info.gpstime_max, adjusted(t[t.len() - 1]));
    let (c, h) = (info.center, info.halfsize);
    assert!(h > 0.0 && info.spacing > 0.0);
    for p in &scan.points {
        let inside = [c.0, c.1, c.2]
            .iter()
            .zip(p)
            .all(|(c, v)| (c - h..=c + h).contains(v));
        assert!(inside, "{p:?} outside the root cube");
    }

    // A tree whose nodes hold every point once, in disjoint chunks after the header.
    let entries = file.hierarchy_walk();
    let nodes: BTreeMap<_, _> = entries
        .iter()
        .filter(|e| e.point_count > 0)
        .map(|e| ((e.key.level, e.key.x, e.key.y, e.key.z), *e))
        .collect();
    assert!(nodes.len() > 1, "one node: no levels of detail");
    assert!(nodes.contains_key(&(0, 0, 0, 0)));
    let total: i64 = nodes.values().map(|e| i64::from(e.point_count)).sum();
    assert_eq!(total, scan.len() as i64);
    for &(level, x, y, z) in nodes.keys() {
        let side = 1i32 << level;
        assert!([x, y, z].iter().all(|v| (0..side).contains(v)));
        if level > 0 {
            let parent = (level - 1, x >> 1, y >> 1, z >> 1);
            assert!(nodes.contains_key(&parent), "{parent:?} missing");
        }
    }
    let mut spans: Vec<(u64, u64)> = nodes
        .values()
        .map(|e| (e.offset, e.offset + e.byte_size as u64))
        .collect();
    spans.sort();
    assert!(spans[0].0 >= u64::from(file.header().offset_to_point_data));
    assert!(spans.windows(2).all(|w| w[0].1 <= w[1].0));
    assert!(spans[spans.len() - 1].1 <= file.header().offset_to_first_evlr);
    assert!(file.header().offset_to_first_evlr < bytes.len() as u64);

    // Level by level, each point lies in a node of that level, and the counts agree.
    let mut reader = CopcReader::from_path(&path).expect("open");
    let index = by_time(&scan);
    let mut seen = vec![false; scan.len()];
    let max_level = nodes.keys().map(|k| k.0).max().unwrap_or(0);
    for level in 0..=max_level {
        let cell = 2.0 * h / f64::from(1u32 << level);
        let mut n = 0i64;
        for point in reader
            .points(LodSelection::Level(level), BoundsSelection::All)
            .expect("points")
        {
            let point = point.expect("a point");
            let key = |v: f64, c: f64| (((v - (c - h)) / cell).floor() as i32).max(0);
            let k = (
                level,
                key(point.x, c.0),
                key(point.y, c.1),
                key(point.z, c.2),
            );
            let inside = nodes.contains_key(&k)
                || [point.x, point.y, point.z]
                    .iter()
                    .zip([c.0, c.1, c.2])
                    .any(|(v, c)| ((v - (c - h)) / cell).fract().abs() < 1e-6);
            assert!(inside, "point at {k:?} is in no node of level {level}");
            let gps = point.gps_time.expect("time");
            let i = index[&(gps + ADJUSTED_STANDARD_OFFSET_S).to_bits()];
            assert!(!seen[i], "point {i} twice");
            seen[i] = true;
            assert!(close(scan.points[i], [point.x, point.y, point.z]));
            let color = point.color.expect("colour");
            let rgb = scan.color.as_ref().expect("colour")[i].map(|v| u16::from(v) * 257);
            assert_eq!([color.red, color.green, color.blue], rgb);
            n += 1;
        }
        let expected: i64 = nodes
            .iter()
            .filter(|(k, _)| k.0 == level)
            .map(|(_, e)| i64::from(e.point_count))
            .sum();
        assert_eq!(n, expected, "level {level}");
    }
    assert!(seen.iter().all(|s| *s));
}

#[test]
fn an_empty_cloud_a_bad_one_and_a_stop_leave_no_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("x.copc.laz");
    let empty = Scan::default();
    assert!(matches!(
        write(&path, &empty, &|| GO_ON),
        Err(Error::Invalid { .. })
    ));
    let mut bad = cloud(10, false);
    bad.points[3][1] = f64::NAN;
    assert!(matches!(
        write(&path, &bad, &|| GO_ON),
        Err(Error::Invalid { .. })
    ));
    let scan = cloud(20_000, true);
    assert!(matches!(
        write(&path, &scan, &|| STOP),
        Err(Error::Cancelled)
    ));
    let left: Vec<_> = std::fs::read_dir(dir.path()).expect("dir").collect();
    assert!(left.is_empty(), "{left:?}");
    write(&path, &scan, &|| GO_ON).expect("write");
    assert!(path.exists());
}
