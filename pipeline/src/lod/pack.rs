//! The viewer's files of an octree: `<stem>.lod.bin`, every node's points one record after
//! another, and `<stem>.lod.json`, the index ([`LodIndex`]) that says where each node's
//! record lies, so a viewer fetches the index once and then exactly the nodes it draws.
//!
//! A node's record, little-endian, its arrays one after another (every `u16` array before
//! every `u8` one, so each starts at an even offset):
//! - positions: `u16 × 3` per point, relative to the node's cube (`min + q / 65535 · size`);
//! - time (when the cloud has it): `u16`, over the index's `time_s` span;
//! - error (when given): `u16`, over the index's `error_m` span (from 0 for lengths,
//!   symmetric about 0 for signed distances);
//! - intensity (when the cloud has it): `u8`, `0..=255` for `0..=1`;
//! - colour (when the cloud has it): `u8 × 3` per point, RGB.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{LodConfig, NodeKey, Octree, build};
use crate::error::{Error, Result};
use crate::formats::write_atomically;
use crate::scan::Scan;

/// The index's `format` field.
pub const LOD_FORMAT: &str = "flyscan-lod-1";

const Q16: f64 = 65535.0;

/// Which attributes the records hold, with the spans their quantised values cover.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LodAttributes {
    /// Whether records hold RGB.
    pub rgb: bool,
    /// Whether records hold intensity.
    pub intensity: bool,
    /// The times' span, seconds (absent: no time).
    pub time_s: Option<[f64; 2]>,
    /// The per-point error's span, metres: from 0 to the largest for lengths (an error against
    /// the truth), from −m to m for signed distances (to a reference's surface: 0 in the
    /// middle); absent: no error.
    pub error_m: Option<[f64; 2]>,
}

impl LodAttributes {
    /// Bytes per point of a record.
    pub fn bytes_per_point(&self) -> usize {
        6 + 2 * usize::from(self.time_s.is_some())
            + 2 * usize::from(self.error_m.is_some())
            + usize::from(self.intensity)
            + 3 * usize::from(self.rgb)
    }
}

/// One node in the index.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LodNodeEntry {
    pub level: u32,
    pub x: u32,
    pub y: u32,
    pub z: u32,
    /// The node's cube: lowest corner and edge, metres.
    pub min: [f64; 3],
    pub size: f64,
    /// The thinning spacing of its level (a leaf keeps all its points, closer ones too).
    pub spacing: f64,
    /// Whether the node has children.
    pub children: bool,
    pub points: u64,
    /// Where its record lies in the `.lod.bin` file.
    pub offset: u64,
    pub length: u64,
}

impl LodNodeEntry {
    /// The node's key.
    pub fn key(&self) -> NodeKey {
        NodeKey {
            level: self.level,
            x: self.x,
            y: self.y,
            z: self.z,
        }
    }
}

/// The `.lod.json` index of a packed octree.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LodIndex {
    /// [`LOD_FORMAT`].
    pub format: String,
    /// The name of the data file beside it (`<stem>.lod.bin`).
    pub data: String,
    /// Points over all nodes (the whole cloud).
    pub points: u64,
    /// The octree's cube: lowest corner and edge, metres.
    pub min: [f64; 3],
    pub size: f64,
    /// The points' own bounding box (to frame the camera).
    pub bounds_min: [f64; 3],
    pub bounds_max: [f64; 3],
    pub cells_per_side: u32,
    pub attributes: LodAttributes,
    /// Every node, parents before children.
    pub nodes: Vec<LodNodeEntry>,
}

/// A decoded node record (the attributes the index says it has; empty vectors otherwise).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct NodeRecord {
    pub points: Vec<[f64; 3]>,
    pub time_s: Vec<f64>,
    pub error_m: Vec<f64>,
    pub intensity: Vec<f32>,
    pub rgb: Vec<[u8; 3]>,
}

fn q16(value: f64, lo: f64, span: f64) -> u16 {
    if span <= 0.0 {
        return 0;
    }
    ((value - lo) / span * Q16).round().clamp(0.0, Q16) as u16
}

fn span_of(values: impl Iterator<Item = f64>) -> [f64; 2] {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    if lo.is_finite() { [lo, hi] } else { [0.0, 0.0] }
}

/// Packs `scan`'s points (with its colour, intensity and time, and `error_m` per point when
/// given) into an octree's data file and index named after `stem`.
pub fn pack(
    scan: &Scan,
    error_m: Option<&[f32]>,
    config: &LodConfig,
    stem: &str,
) -> Result<(LodIndex, Vec<u8>)> {
    scan.check_consistent()
        .map_err(|m| Error::input("scan", m))?;
    if let Some(e) = error_m {
        if e.len() != scan.len() {
            return Err(Error::input(
                "error",
                format!("{} errors for {} points", e.len(), scan.len()),
            ));
        }
        if let Some(i) = e.iter().position(|v| !v.is_finite()) {
            return Err(Error::input(
                "error",
                format!("point {i} has an error of {} m", e[i]),
            ));
        }
    }
    let tree = build(&scan.points, config)?;
    let attributes = LodAttributes {
        rgb: scan.color.is_some(),
        intensity: scan.intensity.is_some(),
        time_s: scan.time_s.as_ref().map(|t| span_of(t.iter().copied())),
        error_m: error_m.map(|e| {
            let [lo, hi] = span_of(e.iter().map(|&v| f64::from(v)));
            if lo < 0.0 {
                // Signed: symmetric, so that 0 is the middle of a viewer's colour ramp.
                let m = hi.max(-lo);
                [-m, m]
            } else {
                [0.0, hi]
            }
        }),
    };
    let (bounds_min, bounds_max) = bounds(&scan.points);
    let has_children: std::collections::HashSet<NodeKey> =
        tree.nodes.iter().filter_map(|n| n.key.parent()).collect();
    let mut data = Vec::with_capacity(scan.len() * attributes.bytes_per_point());
    let mut nodes = Vec::with_capacity(tree.nodes.len());
    for node in &tree.nodes {
        let offset = data.len() as u64;
        encode_node(
            &tree,
            node.key,
            &node.points,
            scan,
            error_m,
            &attributes,
            &mut data,
        );
        let (min, size) = tree.node_bounds(node.key);
        nodes.push(LodNodeEntry {
            level: node.key.level,
            x: node.key.x,
            y: node.key.y,
            z: node.key.z,
            min,
            size,
            spacing: tree.spacing(node.key.level),
            children: has_children.contains(&node.key),
            points: node.points.len() as u64,
            offset,
            length: data.len() as u64 - offset,
        });
    }
    let index = LodIndex {
        format: LOD_FORMAT.into(),
        data: format!("{stem}.lod.bin"),
        points: scan.len() as u64,
        min: tree.min,
        size: tree.size,
        bounds_min,
        bounds_max,
        cells_per_side: tree.config.cells_per_side,
        attributes,
        nodes,
    };
    Ok((index, data))
}

fn bounds(points: &[[f64; 3]]) -> ([f64; 3], [f64; 3]) {
    let mut min = [f64::INFINITY; 3];
    let mut max = [f64::NEG_INFINITY; 3];
    for p in points {
        for a in 0..3 {
            min[a] = min[a].min(p[a]);
            max[a] = max[a].max(p[a]);
        }
    }
    (min, max)
}

fn encode_node(
    tree: &Octree,
    key: NodeKey,
    indices: &[u32],
    scan: &Scan,
    error_m: Option<&[f32]>,
    attributes: &LodAttributes,
    out: &mut Vec<u8>,
) {
    let (min, size) = tree.node_bounds(key);
    for &i in indices {
        let p = scan.points[i as usize];
        for a in 0..3 {
            out.extend_from_slice(&q16(p[a], min[a], size).to_le_bytes());
        }
    }
    if let (Some(times), Some([lo, hi])) = (&scan.time_s, attributes.time_s) {
        for &i in indices {
            out.extend_from_slice(&q16(times[i as usize], lo, hi - lo).to_le_bytes());
        }
    }
    if let (Some(errors), Some([lo, hi])) = (error_m, attributes.error_m) {
        for &i in indices {
            out.extend_from_slice(&q16(f64::from(errors[i as usize]), lo, hi - lo).to_le_bytes());
        }
    }
    if let Some(intensity) = &scan.intensity {
        for &i in indices {
            out.push(
                (f64::from(intensity[i as usize]) * 255.0)
                    .round()
                    .clamp(0.0, 255.0) as u8,
            );
        }
    }
    if let Some(color) = &scan.color {
        for &i in indices {
            out.extend_from_slice(&color[i as usize]);
        }
    }
}

/// Decodes one node's record (`bytes`, exactly its span of the data file) as the index says.
pub fn decode_node(index: &LodIndex, node: &LodNodeEntry, bytes: &[u8]) -> Result<NodeRecord> {
    let n = usize::try_from(node.points).map_err(|_| Error::input("lod", "node too large"))?;
    let a = &index.attributes;
    if bytes.len() != n * a.bytes_per_point() {
        return Err(Error::input(
            "lod",
            format!(
                "node {:?} has {} bytes, {} points need {}",
                node.key(),
                bytes.len(),
                n,
                n * a.bytes_per_point()
            ),
        ));
    }
    let u16_at = |k: usize| f64::from(u16::from_le_bytes([bytes[2 * k], bytes[2 * k + 1]]));
    let mut record = NodeRecord::default();
    for i in 0..n {
        let mut p = [0.0; 3];
        for (axis, value) in p.iter_mut().enumerate() {
            *value = node.min[axis] + u16_at(3 * i + axis) / Q16 * node.size;
        }
        record.points.push(p);
    }
    let mut at = 3 * n;
    if let Some([lo, hi]) = a.time_s {
        record.time_s = (0..n)
            .map(|i| lo + u16_at(at + i) / Q16 * (hi - lo))
            .collect();
        at += n;
    }
    if let Some([lo, hi]) = a.error_m {
        record.error_m = (0..n)
            .map(|i| lo + u16_at(at + i) / Q16 * (hi - lo))
            .collect();
        at += n;
    }
    let mut byte = 2 * at;
    if a.intensity {
        record.intensity = bytes[byte..byte + n]
            .iter()
            .map(|&v| f32::from(v) / 255.0)
            .collect();
        byte += n;
    }
    if a.rgb {
        record.rgb = bytes[byte..byte + 3 * n]
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
    }
    Ok(record)
}

/// Writes `<stem>.lod.bin` and `<stem>.lod.json` into `dir` (each atomically; the index
/// last, so an index never names a data file that is not whole) and returns the index.
pub fn write_lod_files(
    dir: &Path,
    stem: &str,
    scan: &Scan,
    error_m: Option<&[f32]>,
    config: &LodConfig,
) -> Result<LodIndex> {
    let (index, data) = pack(scan, error_m, config, stem)?;
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    write_atomically(&dir.join(&index.data), &data)?;
    let json = dir.join(format!("{stem}.lod.json"));
    let text = serde_json::to_vec(&index).map_err(|e| Error::invalid(&json, e.to_string()))?;
    write_atomically(&json, &text)?;
    Ok(index)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn scan_of(points: Vec<[f64; 3]>, all: bool) -> Scan {
        let n = points.len();
        Scan {
            name: "t".into(),
            intensity: all.then(|| (0..n).map(|i| (i % 256) as f32 / 255.0).collect()),
            time_s: all.then(|| (0..n).map(|i| 100.0 + i as f64 * 0.01).collect()),
            color: all.then(|| (0..n).map(|i| [i as u8, (i / 3) as u8, 7]).collect()),
            points,
            ..Scan::default()
        }
    }

    proptest! {
        #[test]
        fn records_decode_to_the_points_within_quantisation(
            points in prop::collection::vec(prop::array::uniform3(-20.0f64..20.0), 1..400),
            all in any::<bool>(),
        ) {
            let scan = scan_of(points, all);
            // Signed (distances to a reference's surface) for some clouds, lengths for others.
            let below = if scan.len().is_multiple_of(2) { 0.03 } else { 0.0 };
            let errors: Vec<f32> = (0..scan.len()).map(|i| (i % 10) as f32 * 0.01 - below).collect();
            let config = LodConfig { cells_per_side: 4, leaf_points: 16, max_depth: 5 };
            let (index, data) = pack(&scan, all.then_some(&errors[..]), &config, "c").unwrap();
            let tree = build(&scan.points, &config).unwrap();
            prop_assert_eq!(index.points as usize, scan.len());
            prop_assert_eq!(index.nodes.len(), tree.nodes.len());
            let mut end = 0;
            for (entry, node) in index.nodes.iter().zip(&tree.nodes) {
                prop_assert_eq!(entry.key(), node.key);
                prop_assert_eq!(entry.offset, end);
                end = entry.offset + entry.length;
                let span = &data[entry.offset as usize..end as usize];
                let record = decode_node(&index, entry, span).unwrap();
                prop_assert_eq!(record.points.len(), node.points.len());
                for (k, &i) in node.points.iter().enumerate() {
                    let i = i as usize;
                    for a in 0..3 {
                        prop_assert!((record.points[k][a] - scan.points[i][a]).abs() <= entry.size / Q16);
                    }
                    if all {
                        prop_assert!((record.time_s[k] - scan.time_s.as_ref().unwrap()[i]).abs() < 1e-4 * (1.0 + scan.len() as f64));
                        prop_assert!((record.error_m[k] - f64::from(errors[i])).abs() < 1e-5);
                        prop_assert!((record.intensity[k] - scan.intensity.as_ref().unwrap()[i]).abs() < 0.5 / 255.0 + 1e-6);
                        prop_assert_eq!(record.rgb[k], scan.color.as_ref().unwrap()[i]);
                    } else {
                        prop_assert!(record.time_s.is_empty() && record.rgb.is_empty());
                    }
                }
            }
            prop_assert_eq!(end as usize, data.len());
            // Deterministic, byte for byte.
            let again = pack(&scan, all.then_some(&errors[..]), &config, "c").unwrap();
            prop_assert_eq!(again.1, data);
        }
    }

    #[test]
    fn files_are_written_and_read_back() {
        let dir = tempfile::tempdir().unwrap();
        let scan = scan_of(
            (0..5000)
                .map(|i| [i as f64 * 0.01, (i % 70) as f64, 1.0])
                .collect(),
            true,
        );
        let index =
            write_lod_files(dir.path(), "rectified", &scan, None, &LodConfig::default()).unwrap();
        let data = std::fs::read(dir.path().join("rectified.lod.bin")).unwrap();
        let json: LodIndex =
            serde_json::from_slice(&std::fs::read(dir.path().join("rectified.lod.json")).unwrap())
                .unwrap();
        assert_eq!(json, index);
        assert_eq!(json.format, LOD_FORMAT);
        assert_eq!(json.attributes.error_m, None);
        assert_eq!(data.len(), 5000 * json.attributes.bytes_per_point());
    }

    #[test]
    fn an_error_span_starts_at_zero_for_lengths_and_is_symmetric_for_signed_distances() {
        let scan = scan_of(vec![[0.0; 3], [1.0; 3], [2.0; 3]], false);
        let config = LodConfig::default();
        let lengths = pack(&scan, Some(&[0.5, 0.25, 1.0]), &config, "x")
            .unwrap()
            .0;
        assert_eq!(lengths.attributes.error_m, Some([0.0, 1.0]));
        let signed = pack(&scan, Some(&[-0.5, 0.25, 1.0]), &config, "x")
            .unwrap()
            .0;
        assert_eq!(signed.attributes.error_m, Some([-1.0, 1.0]));
    }

    #[test]
    fn mismatched_or_bad_errors_are_refused() {
        let scan = scan_of(vec![[0.0; 3], [1.0; 3]], false);
        let config = LodConfig::default();
        assert!(pack(&scan, Some(&[0.1]), &config, "x").is_err());
        assert!(pack(&scan, Some(&[0.1, f32::NAN]), &config, "x").is_err());
        assert!(pack(&scan, Some(&[0.1, f32::INFINITY]), &config, "x").is_err());
        let (index, data) = pack(&scan, None, &config, "x").unwrap();
        let node = &index.nodes[0];
        assert!(decode_node(&index, node, &data[1..]).is_err());
    }
}
