//! A bounding volume hierarchy over triangles: a binned-SAH binary build collapsed into a
//! 4-wide tree, traversed in f32 with one SIMD step testing a node's four child boxes and one
//! testing a leaf's four triangles; the winning hit is re-intersected in f64 so laser ranges
//! keep sub-micrometre precision. Hand-written because no maintained crate offers f64 hits,
//! closest-point queries and a deterministic build with a small dependency footprint.

// Coordinates are indexed by axis throughout; index loops read like the maths.
#![allow(clippy::needless_range_loop)]

use crate::mesh::Triangle;
use nalgebra::Vector3;
use wide::f32x4;

const BINS: usize = 12;
const MAX_LEAF: usize = 4;
/// Children of a wide node, and triangles of a packet: the SIMD width.
const LANES: usize = 4;
/// Pending subtrees of one ray: three per level at most ([`Bvh::build`] checks the depth).
const STACK: usize = 64;

/// A node of the binary build, before it is collapsed.
#[derive(Debug, Clone, Copy)]
struct Node {
    min: [f32; 3],
    /// Leaf: first triangle. Interior: index of the left child (the right one follows it).
    first: u32,
    max: [f32; 3],
    /// Number of triangles of a leaf; 0 for an interior node.
    count: u32,
}

/// Four children side by side, so that one slab test checks all their boxes.
#[derive(Debug, Clone, Copy)]
struct WideNode {
    /// `bounds[0]`: the children's minima per axis (one lane per child); `bounds[1]`: maxima.
    bounds: [[f32x4; 3]; 2],
    /// Interior child: its node index. Leaf child: its first triangle packet.
    child: [u32; LANES],
    /// Number of packets of a leaf child; 0 for an interior child.
    packets: [u32; LANES],
    /// Bit i set when child i exists.
    valid: u32,
}

/// Up to four triangles of one leaf side by side; padding lanes are degenerate (never hit).
#[derive(Debug, Clone, Copy)]
struct TriPacket {
    v0: [f32x4; 3],
    e1: [f32x4; 3],
    e2: [f32x4; 3],
    /// Triangle index of each lane; `u32::MAX` on padding lanes.
    index: [u32; LANES],
}

/// The nearest hit of a ray.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    /// Distance along the (unit) ray direction.
    pub t: f64,
    /// Index into [`Bvh::triangles`].
    pub triangle: u32,
}

/// A BVH that owns its triangles (in BVH order).
#[derive(Debug, Clone)]
pub struct Bvh {
    nodes: Vec<WideNode>,
    packets: Vec<TriPacket>,
    triangles: Vec<Triangle>,
    /// Unit normal of each triangle (by winding), computed once.
    normals: Vec<Vector3<f64>>,
}

#[derive(Clone, Copy)]
struct Aabb {
    min: [f32; 3],
    max: [f32; 3],
}

impl Aabb {
    fn empty() -> Self {
        Aabb {
            min: [f32::INFINITY; 3],
            max: [f32::NEG_INFINITY; 3],
        }
    }
    fn grow(&mut self, p: [f32; 3]) {
        for k in 0..3 {
            self.min[k] = self.min[k].min(p[k]);
            self.max[k] = self.max[k].max(p[k]);
        }
    }
    fn merge(&mut self, o: &Aabb) {
        for k in 0..3 {
            self.min[k] = self.min[k].min(o.min[k]);
            self.max[k] = self.max[k].max(o.max[k]);
        }
    }
    fn area(&self) -> f32 {
        let d = [
            (self.max[0] - self.min[0]).max(0.0),
            (self.max[1] - self.min[1]).max(0.0),
            (self.max[2] - self.min[2]).max(0.0),
        ];
        2.0 * (d[0] * d[1] + d[1] * d[2] + d[2] * d[0])
    }
}

fn f32v(p: &Vector3<f64>) -> [f32; 3] {
    [p.x as f32, p.y as f32, p.z as f32]
}

fn tri_bounds(t: &Triangle) -> Aabb {
    let mut b = Aabb::empty();
    for p in &t.v {
        b.grow(f32v(p));
    }
    // Widen by a hair so f32 rounding never drops a ray that grazes an axis-aligned face.
    for k in 0..3 {
        let pad = 1e-5 * (1.0 + b.min[k].abs().max(b.max[k].abs()));
        b.min[k] -= pad;
        b.max[k] += pad;
    }
    b
}

/// The binary SAH hierarchy over `triangles` (leaves of at most [`MAX_LEAF`]) and the
/// triangle order its leaves refer to.
fn build_binary(triangles: &[Triangle]) -> (Vec<Node>, Vec<u32>) {
    let n = triangles.len();
    let bounds: Vec<Aabb> = triangles.iter().map(tri_bounds).collect();
    let centroid: Vec<[f32; 3]> = bounds
        .iter()
        .map(|b| {
            [
                0.5 * (b.min[0] + b.max[0]),
                0.5 * (b.min[1] + b.max[1]),
                0.5 * (b.min[2] + b.max[2]),
            ]
        })
        .collect();
    let mut idx: Vec<u32> = (0..n as u32).collect();
    let mut nodes = vec![Node {
        min: [0.0; 3],
        first: 0,
        max: [0.0; 3],
        count: 0,
    }];
    let mut work = vec![(0usize, 0usize, n)];
    while let Some((ni, start, end)) = work.pop() {
        let mut bb = Aabb::empty();
        let mut cb = Aabb::empty();
        for &i in &idx[start..end] {
            bb.merge(&bounds[i as usize]);
            cb.grow(centroid[i as usize]);
        }
        nodes[ni].min = bb.min;
        nodes[ni].max = bb.max;
        let count = end - start;
        let make_leaf = |nodes: &mut Vec<Node>| {
            nodes[ni].first = start as u32;
            nodes[ni].count = count as u32;
        };
        if count <= 2 {
            make_leaf(&mut nodes);
            continue;
        }
        // Binned SAH over the three axes.
        let mut best: Option<(f32, usize, usize)> = None;
        for axis in 0..3 {
            let (lo, hi) = (cb.min[axis], cb.max[axis]);
            if hi - lo <= 1e-12 {
                continue;
            }
            let scale = BINS as f32 / (hi - lo);
            let mut bin_box = [Aabb::empty(); BINS];
            let mut bin_n = [0usize; BINS];
            for &i in &idx[start..end] {
                let b = (((centroid[i as usize][axis] - lo) * scale) as usize).min(BINS - 1);
                bin_n[b] += 1;
                bin_box[b].merge(&bounds[i as usize]);
            }
            let mut right_area = [0.0f32; BINS];
            let mut right_n = [0usize; BINS];
            let mut acc = Aabb::empty();
            let mut accn = 0;
            for b in (1..BINS).rev() {
                acc.merge(&bin_box[b]);
                accn += bin_n[b];
                right_area[b] = acc.area();
                right_n[b] = accn;
            }
            let mut left = Aabb::empty();
            let mut leftn = 0;
            for b in 0..BINS - 1 {
                left.merge(&bin_box[b]);
                leftn += bin_n[b];
                if leftn == 0 || right_n[b + 1] == 0 {
                    continue;
                }
                let cost = left.area() * leftn as f32 + right_area[b + 1] * right_n[b + 1] as f32;
                if best.is_none_or(|(c, _, _)| cost < c) {
                    best = Some((cost, axis, b));
                }
            }
        }
        let parent_area = bb.area().max(1e-12);
        let split = best
            .filter(|&(cost, _, _)| count > MAX_LEAF || 0.5 + cost / parent_area < count as f32);
        let mid = match split {
            Some((_, axis, b)) => {
                let (lo, hi) = (cb.min[axis], cb.max[axis]);
                let scale = BINS as f32 / (hi - lo);
                let slice = &mut idx[start..end];
                let mut k = 0;
                for j in 0..slice.len() {
                    let c = centroid[slice[j] as usize][axis];
                    if (((c - lo) * scale) as usize).min(BINS - 1) <= b {
                        slice.swap(j, k);
                        k += 1;
                    }
                }
                start + k
            }
            None if count <= MAX_LEAF => {
                make_leaf(&mut nodes);
                continue;
            }
            None => {
                // All centroids coincide: split the list in half.
                start + count / 2
            }
        };
        let left = nodes.len();
        nodes.push(nodes[ni]);
        nodes.push(nodes[ni]);
        nodes[ni].first = left as u32;
        nodes[ni].count = 0;
        work.push((left + 1, mid, end));
        work.push((left, start, mid));
    }
    (nodes, idx)
}

/// Collapses the binary tree into 4-wide nodes: each wide node takes a binary node's two
/// children and keeps opening its largest interior child until it has four. Leaves become
/// triangle packets (`triangles` already in leaf order).
fn collapse(bin: &[Node], triangles: &[Triangle]) -> (Vec<WideNode>, Vec<TriPacket>) {
    let empty = WideNode {
        bounds: [[f32x4::ZERO; 3]; 2],
        child: [0; LANES],
        packets: [0; LANES],
        valid: 0,
    };
    let mut nodes = vec![empty];
    let mut packets = Vec::new();
    let mut work = vec![(0usize, 0usize)];
    while let Some((wi, bi)) = work.pop() {
        let root = &bin[bi];
        let mut kids: Vec<usize> = if root.count > 0 {
            vec![bi]
        } else {
            vec![root.first as usize, root.first as usize + 1]
        };
        while kids.len() < LANES {
            let widest = kids
                .iter()
                .enumerate()
                .filter(|&(_, &k)| bin[k].count == 0)
                .max_by(|a, b| {
                    let area = |k: usize| {
                        Aabb {
                            min: bin[k].min,
                            max: bin[k].max,
                        }
                        .area()
                    };
                    area(*a.1).total_cmp(&area(*b.1))
                })
                .map(|(pos, _)| pos);
            let Some(pos) = widest else { break };
            let open = kids.remove(pos);
            kids.push(bin[open].first as usize);
            kids.push(bin[open].first as usize + 1);
        }
        let mut lo = [[0.0f32; LANES]; 3];
        let mut hi = [[0.0f32; LANES]; 3];
        let mut node = empty;
        for (lane, &k) in kids.iter().enumerate() {
            let b = &bin[k];
            for axis in 0..3 {
                lo[axis][lane] = b.min[axis];
                hi[axis][lane] = b.max[axis];
            }
            node.valid |= 1 << lane;
            if b.count > 0 {
                let first = b.first as usize;
                let leaf = &triangles[first..first + b.count as usize];
                node.child[lane] = packets.len() as u32;
                node.packets[lane] = leaf.len().div_ceil(LANES) as u32;
                for (c, chunk) in leaf.chunks(LANES).enumerate() {
                    packets.push(pack(chunk, (first + c * LANES) as u32));
                }
            } else {
                node.child[lane] = nodes.len() as u32;
                nodes.push(empty);
                work.push((nodes.len() - 1, k));
            }
        }
        node.bounds = [lo.map(f32x4::new), hi.map(f32x4::new)];
        nodes[wi] = node;
    }
    (nodes, packets)
}

/// Levels of the wide tree below and including the root.
fn wide_depth(nodes: &[WideNode]) -> usize {
    let mut deepest = 0;
    let mut work = vec![(0usize, 1usize)];
    while let Some((ni, depth)) = work.pop() {
        deepest = deepest.max(depth);
        let n = &nodes[ni];
        for lane in (0..LANES).filter(|&l| n.valid & (1 << l) != 0 && n.packets[l] == 0) {
            work.push((n.child[lane] as usize, depth + 1));
        }
    }
    deepest
}

/// Up to four consecutive triangles (the first has index `first`) as one packet.
fn pack(tris: &[Triangle], first: u32) -> TriPacket {
    let mut v0 = [[0.0f32; LANES]; 3];
    let mut e1 = [[0.0f32; LANES]; 3];
    let mut e2 = [[0.0f32; LANES]; 3];
    let mut index = [u32::MAX; LANES];
    for (lane, t) in tris.iter().enumerate() {
        let (a, b, c) = (
            f32v(&t.v[0]),
            f32v(&(t.v[1] - t.v[0])),
            f32v(&(t.v[2] - t.v[0])),
        );
        for k in 0..3 {
            v0[k][lane] = a[k];
            e1[k][lane] = b[k];
            e2[k][lane] = c[k];
        }
        index[lane] = first + lane as u32;
    }
    TriPacket {
        v0: v0.map(f32x4::new),
        e1: e1.map(f32x4::new),
        e2: e2.map(f32x4::new),
        index,
    }
}

impl Bvh {
    /// Builds the hierarchy (binned SAH, deterministic).
    pub fn build(triangles: Vec<Triangle>) -> Bvh {
        if triangles.is_empty() {
            return Bvh {
                nodes: Vec::new(),
                packets: Vec::new(),
                triangles,
                normals: Vec::new(),
            };
        }
        let (binary, idx) = build_binary(&triangles);
        let triangles: Vec<Triangle> = idx.iter().map(|&i| triangles[i as usize]).collect();
        let (nodes, packets) = collapse(&binary, &triangles);
        let depth = wide_depth(&nodes);
        // A deeper tree would need a larger traversal stack; the meshes here stay far below.
        assert!(
            3 * depth < STACK,
            "BVH depth {depth} exceeds the traversal stack"
        );
        let normals = triangles.iter().map(Triangle::normal).collect();
        Bvh {
            nodes,
            packets,
            triangles,
            normals,
        }
    }

    /// Unit normal (by winding) of triangle `index` of [`Bvh::triangles`].
    pub fn normal(&self, index: u32) -> Vector3<f64> {
        self.normals[index as usize]
    }

    /// The triangles, in the order hits refer to.
    pub fn triangles(&self) -> &[Triangle] {
        &self.triangles
    }

    /// Nearest hit of the ray `origin + t dir` (dir of unit length) with `0 < t < t_max`, its
    /// distance re-intersected in f64 (laser ranges).
    pub fn intersect(&self, origin: &Vector3<f64>, dir: &Vector3<f64>, t_max: f64) -> Option<Hit> {
        let (best, t32) = self.nearest(origin, dir, t_max)?;
        let tri = &self.triangles[best as usize];
        let t = tri.intersect(origin, dir).unwrap_or(f64::from(t32));
        Some(Hit { t, triangle: best })
    }

    /// [`Bvh::intersect`] with the distance as the f32 traversal found it (micrometres at the
    /// ranges here): enough to texture a camera pixel.
    pub fn intersect_coarse(
        &self,
        origin: &Vector3<f64>,
        dir: &Vector3<f64>,
        t_max: f64,
    ) -> Option<Hit> {
        let (triangle, t) = self.nearest(origin, dir, t_max)?;
        Some(Hit {
            t: f64::from(t),
            triangle,
        })
    }

    /// The f32 traversal: nearest triangle and its distance.
    fn nearest(&self, origin: &Vector3<f64>, dir: &Vector3<f64>, t_max: f64) -> Option<(u32, f32)> {
        if self.nodes.is_empty() {
            return None;
        }
        let o = f32v(origin);
        let d = f32v(dir);
        // No exact zeros: keeps 1/d finite, so the slab test never meets inf − inf and plain
        // min/max (no NaN handling) suffice.
        let nz = |x: f32| {
            if x.abs() < 1e-20 {
                1e-20f32.copysign(x)
            } else {
                x
            }
        };
        let inv = [1.0 / nz(d[0]), 1.0 / nz(d[1]), 1.0 / nz(d[2])];
        // Per axis, which of a box's bounds the ray meets first.
        let near_side = inv.map(|x| usize::from(x < 0.0));
        let inv4 = inv.map(f32x4::splat);
        let oinv4 = [0, 1, 2].map(|k| f32x4::splat(o[k] * inv[k]));
        let o4 = o.map(f32x4::splat);
        let d4 = d.map(f32x4::splat);
        let mut best_t = t_max as f32;
        let mut best = u32::MAX;
        // Subtrees still to visit, with their entry distances.
        let mut stack = [(0u32, 0.0f32); STACK];
        let mut sp = 0usize;
        let mut node = 0usize;
        loop {
            let n = &self.nodes[node];
            let mut t0 = f32x4::ZERO;
            let mut t1 = f32x4::splat(best_t);
            for k in 0..3 {
                let near = n.bounds[near_side[k]][k] * inv4[k] - oinv4[k];
                let far = n.bounds[1 - near_side[k]][k] * inv4[k] - oinv4[k];
                t0 = t0.fast_max(near);
                t1 = t1.fast_min(far);
            }
            let mut hits = t0.simd_le(t1).to_bitmask() & n.valid;
            let entry = t0.to_array();
            // Interior children to descend into, nearest first once sorted.
            let mut next = [(0u32, 0.0f32); LANES];
            let mut count = 0;
            while hits != 0 {
                let lane = hits.trailing_zeros() as usize;
                hits &= hits - 1;
                let first = n.child[lane] as usize;
                if n.packets[lane] > 0 {
                    for p in &self.packets[first..first + n.packets[lane] as usize] {
                        if let Some((t, tri)) = intersect_packet(p, &o4, &d4, best_t) {
                            best_t = t;
                            best = tri;
                        }
                    }
                } else {
                    next[count] = (n.child[lane], entry[lane]);
                    count += 1;
                }
            }
            // Insertion sort by entry distance, then drop what lies beyond a leaf's hit.
            for i in 1..count {
                let mut j = i;
                while j > 0 && next[j - 1].1 > next[j].1 {
                    next.swap(j - 1, j);
                    j -= 1;
                }
            }
            while count > 0 && next[count - 1].1 >= best_t {
                count -= 1;
            }
            if count > 0 {
                for &far in next[1..count].iter().rev() {
                    if sp < STACK {
                        stack[sp] = far;
                        sp += 1;
                    }
                }
                node = next[0].0 as usize;
                continue;
            }
            // Pop the next subtree still worth visiting.
            loop {
                if sp == 0 {
                    return (best != u32::MAX).then_some((best, best_t));
                }
                sp -= 1;
                let (cand, entry) = stack[sp];
                if entry < best_t {
                    node = cand as usize;
                    break;
                }
            }
        }
    }

    /// Distance from `p` to the nearest triangle, if one lies within `max_dist`.
    pub fn distance_to(&self, p: &Vector3<f64>, max_dist: f64) -> Option<f64> {
        if self.nodes.is_empty() {
            return None;
        }
        let mut best2 = max_dist * max_dist;
        let mut found = false;
        let mut stack = vec![0usize];
        while let Some(ni) = stack.pop() {
            let n = &self.nodes[ni];
            let lo = n.bounds[0].map(f32x4::to_array);
            let hi = n.bounds[1].map(f32x4::to_array);
            for lane in (0..LANES).filter(|&l| n.valid & (1 << l) != 0) {
                let mut d2 = 0.0;
                for k in 0..3 {
                    let (a, b) = (f64::from(lo[k][lane]), f64::from(hi[k][lane]));
                    let e = (a - p[k]).max(p[k] - b).max(0.0);
                    d2 += e * e;
                }
                if d2 > best2 {
                    continue;
                }
                let first = n.child[lane] as usize;
                if n.packets[lane] == 0 {
                    stack.push(first);
                    continue;
                }
                for packet in &self.packets[first..first + n.packets[lane] as usize] {
                    for &i in packet.index.iter().filter(|&&i| i != u32::MAX) {
                        let d2 = (self.triangles[i as usize].closest_point(p) - p).norm_squared();
                        if d2 <= best2 {
                            best2 = d2;
                            found = true;
                        }
                    }
                }
            }
        }
        found.then(|| best2.sqrt())
    }
}

/// Möller–Trumbore of one ray against a packet's four triangles: the nearest hit closer than
/// `best_t`, with its triangle index.
#[inline]
fn intersect_packet(
    t: &TriPacket,
    o: &[f32x4; 3],
    d: &[f32x4; 3],
    best_t: f32,
) -> Option<(f32, u32)> {
    let cross = |a: &[f32x4; 3], b: &[f32x4; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let dot = |a: &[f32x4; 3], b: &[f32x4; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let p = cross(d, &t.e2);
    let det = dot(&t.e1, &p);
    let inv = f32x4::ONE / det;
    let s = [o[0] - t.v0[0], o[1] - t.v0[1], o[2] - t.v0[2]];
    let u = dot(&s, &p) * inv;
    let q = cross(&s, &t.e1);
    let v = dot(d, &q) * inv;
    let tt = dot(&t.e2, &q) * inv;
    // Degenerate (padding) lanes have det = 0 and fail the first test; NaNs fail every one.
    let ok = det.abs().simd_ge(f32x4::splat(1e-12))
        & u.simd_ge(f32x4::splat(-1e-6))
        & u.simd_le(f32x4::splat(1.0 + 1e-6))
        & v.simd_ge(f32x4::splat(-1e-6))
        & (u + v).simd_le(f32x4::splat(1.0 + 1e-6))
        & tt.simd_gt(f32x4::splat(1e-4))
        & tt.simd_lt(f32x4::splat(best_t));
    let mut mask = ok.to_bitmask();
    if mask == 0 {
        return None;
    }
    let ts = tt.to_array();
    let mut found = (best_t, u32::MAX);
    while mask != 0 {
        let lane = mask.trailing_zeros() as usize;
        mask &= mask - 1;
        if ts[lane] < found.0 {
            found = (ts[lane], t.index[lane]);
        }
    }
    Some(found)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::MeshBuilder;
    use proptest::prelude::*;

    fn scene() -> Vec<Triangle> {
        let mut b = MeshBuilder::default();
        b.panel_z(0.0, -50.0, 50.0, -50.0, 50.0, 0);
        for i in 0..6 {
            let x = f64::from(i) * 4.0 - 10.0;
            b.block(x, 3.0, 1.0, 0.5, 0.0, 2.0 + f64::from(i), 1);
            b.prism(x, -4.0, 0.7, 0.0, 3.0, 12, 2);
        }
        b.frustum(0.0, 12.0, 4.0, 0.0, 0.0, 9.0, 3);
        b.triangles
    }

    /// Serial reference: every triangle tested in f64.
    fn brute(tris: &[Triangle], o: &Vector3<f64>, d: &Vector3<f64>) -> Option<f64> {
        tris.iter()
            .filter_map(|t| t.intersect(o, d))
            .filter(|&t| t > 1e-4)
            .min_by(f64::total_cmp)
    }

    proptest! {
        #[test]
        fn bvh_matches_brute_force(ox in -20.0f64..20.0, oy in -20.0f64..20.0, oz in 0.5f64..15.0,
                                   az in 0.0f64..6.2, el in -1.5f64..1.5) {
            let tris = scene();
            let bvh = Bvh::build(tris.clone());
            let o = Vector3::new(ox, oy, oz);
            let d = Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
            let a = bvh.intersect(&o, &d, 1e4).map(|h| h.t);
            let b = brute(&tris, &o, &d);
            match (a, b) {
                (Some(a), Some(b)) => prop_assert!((a - b).abs() < 1e-6, "bvh {a} brute {b}"),
                (None, None) => {}
                // A ray exactly along an edge may be decided differently by f32 and f64.
                (a, b) => prop_assert!(false, "bvh {a:?} brute {b:?}"),
            }
        }

        #[test]
        fn distance_matches_brute_force(px in -20.0f64..20.0, py in -20.0f64..20.0, pz in -2.0f64..15.0) {
            let tris = scene();
            let bvh = Bvh::build(tris.clone());
            let p = Vector3::new(px, py, pz);
            let brute = tris.iter().map(|t| (t.closest_point(&p) - p).norm()).fold(f64::INFINITY, f64::min);
            let got = bvh.distance_to(&p, 100.0).unwrap_or(f64::NAN);
            prop_assert!((got - brute).abs() < 1e-9);
        }
    }

    #[test]
    fn empty_and_missing() {
        let bvh = Bvh::build(Vec::new());
        assert!(
            bvh.intersect(&Vector3::zeros(), &Vector3::z(), 10.0)
                .is_none()
        );
        let bvh = Bvh::build(scene());
        assert!(
            bvh.intersect(&Vector3::new(0.0, 0.0, 100.0), &Vector3::z(), 1e4)
                .is_none()
        );
        assert!(
            bvh.distance_to(&Vector3::new(0.0, 0.0, 100.0), 1.0)
                .is_none()
        );
    }
}
