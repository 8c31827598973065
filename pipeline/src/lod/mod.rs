//! Level-of-detail octrees of point clouds, for viewing a multi-million-point cloud in a
//! browser without sending it whole: the cloud's bounding cube is split into an octree whose
//! every node keeps a thinned sample of the points below it (at most one point per cell of a
//! grid of `cells_per_side`³ over the node), and passes the rest on to its children; a node
//! with few points, or at the deepest level, keeps them all. Every input point is in exactly
//! one node, so a viewer that draws the nodes it sees, coarse to fine, never draws a point
//! twice. [`pack`] writes the nodes as one file of quantised records and a small JSON index
//! (each node's key, bounds, point count and byte span), which a viewer reads by HTTP Range.
//!
//! Points are placed on an integer grid once (the finest cell of the deepest level), so the
//! node and cell of a point are exact bit operations: the result does not depend on rounding
//! or on the order in which threads finish.

mod pack;

pub use pack::{
    LOD_FORMAT, LodAttributes, LodIndex, LodNodeEntry, NodeRecord, decode_node, pack,
    write_lod_files,
};

use nalgebra::{Isometry3, Point3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::pose::{Camera, Pose, Scanner};
use crate::scan::Scan;

/// How the octree thins.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LodConfig {
    /// Cells per side of a node's thinning grid (a power of two, 2 to 256): a node keeps at
    /// most one point per cell, so its spacing is its edge over this.
    pub cells_per_side: u32,
    /// A node with at most this many points keeps them all (a leaf).
    pub leaf_points: usize,
    /// The deepest level (the root is 0); a node there keeps all its points.
    pub max_depth: u32,
}

impl Default for LodConfig {
    fn default() -> Self {
        LodConfig {
            cells_per_side: 128,
            leaf_points: 20_000,
            max_depth: 16,
        }
    }
}

impl LodConfig {
    fn cell_bits(&self) -> Result<u32> {
        let g = self.cells_per_side;
        if !(2..=256).contains(&g) || !g.is_power_of_two() {
            return Err(Error::config(
                "lod",
                format!("cells_per_side must be a power of two in 2..=256, not {g}"),
            ));
        }
        let bits = g.trailing_zeros();
        if self.max_depth + bits > 30 {
            return Err(Error::config(
                "lod",
                format!(
                    "max_depth {} is too deep for {g} cells per side (depth + log2(cells) <= 30)",
                    self.max_depth
                ),
            ));
        }
        if self.leaf_points == 0 {
            return Err(Error::config("lod", "leaf_points must be at least 1"));
        }
        Ok(bits)
    }
}

/// A node's place: its level (root 0) and its integer position among the `2^level` nodes per
/// side of that level.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
pub struct NodeKey {
    pub level: u32,
    pub x: u32,
    pub y: u32,
    pub z: u32,
}

impl NodeKey {
    /// The root.
    pub const ROOT: NodeKey = NodeKey {
        level: 0,
        x: 0,
        y: 0,
        z: 0,
    };

    /// The node one level up, `None` for the root.
    pub fn parent(&self) -> Option<NodeKey> {
        (self.level > 0).then(|| NodeKey {
            level: self.level - 1,
            x: self.x >> 1,
            y: self.y >> 1,
            z: self.z >> 1,
        })
    }

    fn child(&self, octant: usize) -> NodeKey {
        NodeKey {
            level: self.level + 1,
            x: (self.x << 1) | (octant as u32 & 1),
            y: (self.y << 1) | ((octant as u32 >> 1) & 1),
            z: (self.z << 1) | ((octant as u32 >> 2) & 1),
        }
    }
}

/// One node: where it is, and the indices (into the input) of the points it keeps.
#[derive(Debug, Clone, PartialEq)]
pub struct Node {
    pub key: NodeKey,
    /// Input indices of the points this node keeps, in input order.
    pub points: Vec<u32>,
    /// Whether the node passed points on to children (it is thinned), or keeps all it got.
    pub thinned: bool,
}

/// The octree of a cloud: its bounding cube and its nodes, sorted by key (level first, so a
/// parent always comes before its children).
#[derive(Debug, Clone, PartialEq)]
pub struct Octree {
    /// The cube's lowest corner, metres.
    pub min: [f64; 3],
    /// The cube's edge, metres.
    pub size: f64,
    /// The config it was built with.
    pub config: LodConfig,
    pub nodes: Vec<Node>,
}

impl Octree {
    /// The lowest corner and edge of a node's cube.
    pub fn node_bounds(&self, key: NodeKey) -> ([f64; 3], f64) {
        let edge = self.size / f64::from(1u32 << key.level);
        let min = [
            self.min[0] + f64::from(key.x) * edge,
            self.min[1] + f64::from(key.y) * edge,
            self.min[2] + f64::from(key.z) * edge,
        ];
        (min, edge)
    }

    /// The thinning spacing at a level: a thinned node of that level keeps at most one point
    /// per cube of this edge.
    pub fn spacing(&self, level: u32) -> f64 {
        self.size / f64::from(1u32 << level) / f64::from(self.config.cells_per_side)
    }

    /// Total points over all nodes.
    pub fn point_count(&self) -> usize {
        self.nodes.iter().map(|n| n.points.len()).sum()
    }
}

/// Builds the octree of `points` (finite coordinates; at least one point, at most `u32::MAX`).
pub fn build(points: &[[f64; 3]], config: &LodConfig) -> Result<Octree> {
    let cell_bits = config.cell_bits()?;
    if points.is_empty() {
        return Err(Error::input("scan", "the cloud has no points to view"));
    }
    if u32::try_from(points.len()).is_err() {
        return Err(Error::input(
            "scan",
            format!(
                "{} points are more than a viewer octree holds",
                points.len()
            ),
        ));
    }
    if let Some(i) = points.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
        return Err(Error::input(
            "scan",
            format!("point {i} has a non-finite coordinate {:?}", points[i]),
        ));
    }
    let mut min = [f64::INFINITY; 3];
    let mut max = [f64::NEG_INFINITY; 3];
    for p in points {
        for a in 0..3 {
            min[a] = min[a].min(p[a]);
            max[a] = max[a].max(p[a]);
        }
    }
    let extent = (0..3).map(|a| max[a] - min[a]).fold(0.0, f64::max);
    // A cloud of one point (or all alike) still gets a cube of some size.
    let size = if extent > 0.0 { extent } else { 1.0 };
    let bits = config.max_depth + cell_bits;
    let steps = f64::from(1u32 << bits);
    let top = (1u32 << bits) - 1;
    let grid: Vec<[u32; 3]> = points
        .par_iter()
        .map(|p| {
            let mut q = [0u32; 3];
            for a in 0..3 {
                let v = ((p[a] - min[a]) / size * steps).floor();
                q[a] = if v <= 0.0 { 0 } else { (v as u32).min(top) };
            }
            q
        })
        .collect();
    let all: Vec<u32> = (0..points.len() as u32).collect();
    let builder = Builder {
        grid: &grid,
        config,
        cell_bits,
        bits,
    };
    let mut nodes = builder.node(NodeKey::ROOT, all);
    nodes.sort_by_key(|n| n.key);
    Ok(Octree {
        min,
        size,
        config: *config,
        nodes,
    })
}

struct Builder<'a> {
    grid: &'a [[u32; 3]],
    config: &'a LodConfig,
    cell_bits: u32,
    bits: u32,
}

impl Builder<'_> {
    /// The node `key` over the points `indices` (all inside it) and every node below it.
    fn node(&self, key: NodeKey, indices: Vec<u32>) -> Vec<Node> {
        if indices.len() <= self.config.leaf_points || key.level >= self.config.max_depth {
            return vec![Node {
                key,
                points: indices,
                thinned: false,
            }];
        }
        let g = 1usize << self.cell_bits;
        let cell_shift = self.bits - key.level - self.cell_bits;
        let octant_shift = self.bits - key.level - 1;
        let mask = (g - 1) as u32;
        let mut taken = vec![0u64; (g * g * g).div_ceil(64)];
        let mut kept = Vec::new();
        let mut children: [Vec<u32>; 8] = Default::default();
        for i in indices {
            let q = self.grid[i as usize];
            let c = [
                ((q[0] >> cell_shift) & mask) as usize,
                ((q[1] >> cell_shift) & mask) as usize,
                ((q[2] >> cell_shift) & mask) as usize,
            ];
            let cell = (c[2] * g + c[1]) * g + c[0];
            let (word, bit) = (cell / 64, 1u64 << (cell % 64));
            if taken[word] & bit == 0 {
                taken[word] |= bit;
                kept.push(i);
            } else {
                let octant = ((q[0] >> octant_shift) & 1)
                    | (((q[1] >> octant_shift) & 1) << 1)
                    | (((q[2] >> octant_shift) & 1) << 2);
                children[octant as usize].push(i);
            }
        }
        let below: Vec<Node> = children
            .into_par_iter()
            .enumerate()
            .filter(|(_, list)| !list.is_empty())
            .flat_map_iter(|(octant, list)| self.node(key.child(octant), list))
            .collect();
        let mut nodes = Vec::with_capacity(below.len() + 1);
        nodes.push(Node {
            key,
            points: kept,
            thinned: true,
        });
        nodes.extend(below);
        nodes
    }
}

/// The raw scan as a viewer shows it beside the rectified one: every point moved by the
/// extrinsic alone (no motion correction, the `raw` baseline), into the camera frame at the
/// first frame, which is the rectified cloud's frame W. Attributes travel with their points.
pub fn raw_view(raw: &Scan, extrinsic_camera_scanner: &Pose<Camera, Scanner>) -> Scan {
    let points = raw
        .points
        .par_iter()
        .map(|p| {
            let q = extrinsic_camera_scanner * Point3::new(p[0], p[1], p[2]);
            [q.x, q.y, q.z]
        })
        .collect();
    Scan {
        name: raw.name.clone(),
        points,
        intensity: raw.intensity.clone(),
        time_s: raw.time_s.clone(),
        row: raw.row.clone(),
        column: raw.column.clone(),
        color: raw.color.clone(),
        pose: Isometry3::identity(),
        acquisition_s: raw.acquisition_s,
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::collections::{HashMap, HashSet};

    fn small() -> LodConfig {
        LodConfig {
            cells_per_side: 4,
            leaf_points: 8,
            max_depth: 6,
        }
    }

    fn cloud() -> impl Strategy<Value = Vec<[f64; 3]>> {
        prop::collection::vec(
            prop_oneof![
                // Spread points, clusters and exact duplicates, so that nodes reach max_depth.
                prop::array::uniform3(-50.0f64..50.0),
                prop::array::uniform3(0.0f64..0.01),
                Just([1.0, 2.0, 3.0]),
            ],
            1..600,
        )
    }

    fn check(points: &[[f64; 3]], config: &LodConfig) {
        let tree = build(points, config).unwrap();
        // Every input point exactly once.
        let mut seen = vec![0u32; points.len()];
        for n in &tree.nodes {
            for &i in &n.points {
                seen[i as usize] += 1;
            }
        }
        assert!(
            seen.iter().all(|&c| c == 1),
            "a point is missing or repeated"
        );
        assert_eq!(tree.point_count(), points.len());
        let keys: HashSet<NodeKey> = tree.nodes.iter().map(|n| n.key).collect();
        assert_eq!(keys.len(), tree.nodes.len(), "node keys are unique");
        assert_eq!(tree.nodes[0].key, NodeKey::ROOT);
        let tolerance = tree.size * 1e-9;
        for n in &tree.nodes {
            // A node's parent exists and was thinned (it passed points down).
            if let Some(parent) = n.key.parent() {
                let p = tree.nodes.iter().find(|m| m.key == parent).unwrap();
                assert!(p.thinned, "{:?} has an unthinned parent", n.key);
            }
            // Its cube holds its points.
            let (min, edge) = tree.node_bounds(n.key);
            for &i in &n.points {
                let p = points[i as usize];
                for a in 0..3 {
                    assert!(
                        p[a] >= min[a] - tolerance && p[a] <= min[a] + edge + tolerance,
                        "point {p:?} outside {:?} ({min:?} + {edge})",
                        n.key
                    );
                }
            }
            if n.thinned {
                // At most one point per cell of the level's spacing: the level thins.
                let spacing = tree.spacing(n.key.level);
                let mut cells = HashSet::new();
                for &i in &n.points {
                    let p = points[i as usize];
                    let cell: Vec<i64> = (0..3)
                        .map(|a| ((p[a] - min[a]) / spacing).floor() as i64)
                        .collect();
                    // Cells on the cube's far faces fold into the last one.
                    let g = i64::from(config.cells_per_side);
                    let cell: Vec<i64> = cell.into_iter().map(|c| c.clamp(0, g - 1)).collect();
                    assert!(cells.insert(cell), "two points share a cell in {:?}", n.key);
                }
                assert!(n.points.len() <= (config.cells_per_side as usize).pow(3));
            } else {
                assert!(
                    n.points.len() <= config.leaf_points || n.key.level == config.max_depth,
                    "leaf {:?} holds {} points",
                    n.key,
                    n.points.len()
                );
            }
        }
        // The same input gives the same octree.
        assert_eq!(build(points, config).unwrap(), tree);
    }

    proptest! {
        #[test]
        fn every_point_once_in_bounds_thinned_by_spacing_and_deterministic(points in cloud()) {
            check(&points, &small());
        }
    }

    #[test]
    fn a_large_cloud_thins_coarse_to_fine() {
        // A 200 m x 200 m ground with 300k points: the root keeps a coarse sample, levels
        // below keep more, every point once.
        let n = 300_000usize;
        let points: Vec<[f64; 3]> = (0..n)
            .map(|i| {
                let u = (i as f64 * 0.618_033_988_75).fract();
                let v = (i as f64 * 0.754_877_666_25).fract();
                [u * 200.0, v * 200.0, (u * 7.0).sin()]
            })
            .collect();
        let config = LodConfig {
            cells_per_side: 64,
            leaf_points: 5_000,
            max_depth: 12,
        };
        check(&points, &config);
        let tree = build(&points, &config).unwrap();
        let mut per_level: HashMap<u32, usize> = HashMap::new();
        for n in &tree.nodes {
            *per_level.entry(n.key.level).or_default() += n.points.len();
        }
        // A flat ground fills about 64 x 64 cells of the root.
        let root = tree.nodes[0].points.len();
        assert!((2_000..=64 * 64 * 2).contains(&root), "root keeps {root}");
        assert!(per_level.len() >= 3, "{per_level:?}");
    }

    #[test]
    fn bad_input_and_settings_are_refused() {
        assert!(build(&[], &LodConfig::default()).is_err());
        assert!(build(&[[0.0, f64::NAN, 0.0]], &LodConfig::default()).is_err());
        for bad in [
            LodConfig {
                cells_per_side: 3,
                ..LodConfig::default()
            },
            LodConfig {
                cells_per_side: 512,
                ..LodConfig::default()
            },
            LodConfig {
                max_depth: 40,
                ..LodConfig::default()
            },
            LodConfig {
                leaf_points: 0,
                ..LodConfig::default()
            },
        ] {
            assert!(build(&[[0.0; 3]], &bad).is_err(), "{bad:?}");
        }
        // One point, or all at one place: a root of unit size holding them.
        let tree = build(&[[5.0, 5.0, 5.0]; 3], &LodConfig::default()).unwrap();
        assert_eq!(tree.nodes.len(), 1);
        assert_eq!(tree.size, 1.0);
    }
}
