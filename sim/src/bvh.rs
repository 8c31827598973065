//! A bounding volume hierarchy over triangles: binned-SAH build, iterative traversal in f32,
//! and the winning hit re-intersected in f64 so laser ranges keep sub-micrometre precision.
//! Hand-written because no maintained crate offers f64 hits, closest-point queries and a
//! deterministic build with a small dependency footprint.

// Coordinates are indexed by axis throughout; index loops read like the maths.
#![allow(clippy::needless_range_loop)]

use crate::mesh::Triangle;
use nalgebra::Vector3;

const BINS: usize = 12;
const MAX_LEAF: usize = 4;
const STACK: usize = 96;

#[derive(Debug, Clone, Copy)]
struct Node {
    min: [f32; 3],
    /// Leaf: first triangle. Interior: index of the left child (the right one follows it).
    first: u32,
    max: [f32; 3],
    /// Number of triangles of a leaf; 0 for an interior node.
    count: u32,
}

#[derive(Debug, Clone, Copy)]
struct TriF32 {
    v0: [f32; 3],
    e1: [f32; 3],
    e2: [f32; 3],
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
    nodes: Vec<Node>,
    fast: Vec<TriF32>,
    triangles: Vec<Triangle>,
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

impl Bvh {
    /// Builds the hierarchy (binned SAH, deterministic).
    pub fn build(triangles: Vec<Triangle>) -> Bvh {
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
                    let cost =
                        left.area() * leftn as f32 + right_area[b + 1] * right_n[b + 1] as f32;
                    if best.is_none_or(|(c, _, _)| cost < c) {
                        best = Some((cost, axis, b));
                    }
                }
            }
            let parent_area = bb.area().max(1e-12);
            let split = best.filter(|&(cost, _, _)| {
                count > MAX_LEAF || 0.5 + cost / parent_area < count as f32
            });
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
        let triangles: Vec<Triangle> = idx.iter().map(|&i| triangles[i as usize]).collect();
        let fast = triangles
            .iter()
            .map(|t| TriF32 {
                v0: f32v(&t.v[0]),
                e1: f32v(&(t.v[1] - t.v[0])),
                e2: f32v(&(t.v[2] - t.v[0])),
            })
            .collect();
        Bvh {
            nodes,
            fast,
            triangles,
        }
    }

    /// The triangles, in the order hits refer to.
    pub fn triangles(&self) -> &[Triangle] {
        &self.triangles
    }

    /// Nearest hit of the ray `origin + t dir` (dir of unit length) with `0 < t < t_max`.
    pub fn intersect(&self, origin: &Vector3<f64>, dir: &Vector3<f64>, t_max: f64) -> Option<Hit> {
        if self.triangles.is_empty() {
            return None;
        }
        let o = f32v(origin);
        let d = f32v(dir);
        // No exact zeros: keeps 1/d finite, so the slab test below never meets inf − inf and
        // plain comparisons (one instruction each, unlike NaN-aware f32::min) suffice.
        let nz = |x: f32| {
            if x.abs() < 1e-20 {
                1e-20f32.copysign(x)
            } else {
                x
            }
        };
        let inv = [1.0 / nz(d[0]), 1.0 / nz(d[1]), 1.0 / nz(d[2])];
        let oinv = [o[0] * inv[0], o[1] * inv[1], o[2] * inv[2]];
        let mut best_t = t_max as f32;
        let mut best = u32::MAX;
        // Entry distance of the ray into a node's box, or infinity when it misses or enters
        // beyond the best hit so far.
        let slab = |n: &Node, best_t: f32| -> f32 {
            let mut t0 = 0.0f32;
            let mut t1 = best_t;
            for k in 0..3 {
                let a = n.min[k] * inv[k] - oinv[k];
                let b = n.max[k] * inv[k] - oinv[k];
                let (near, far) = if a < b { (a, b) } else { (b, a) };
                t0 = if near > t0 { near } else { t0 };
                t1 = if far < t1 { far } else { t1 };
            }
            if t0 <= t1 { t0 } else { f32::INFINITY }
        };
        if slab(&self.nodes[0], best_t) == f32::INFINITY {
            return None;
        }
        // Far children still to visit, with their entry distances.
        let mut stack = [(0u32, 0.0f32); STACK];
        let mut sp = 0usize;
        let mut node = 0usize;
        loop {
            let n = &self.nodes[node];
            if n.count > 0 {
                let first = n.first as usize;
                for (k, tri) in self.fast[first..first + n.count as usize]
                    .iter()
                    .enumerate()
                {
                    if let Some(t) = intersect_f32(tri, &o, &d)
                        && t < best_t
                    {
                        best_t = t;
                        best = (first + k) as u32;
                    }
                }
            } else {
                let l = n.first as usize;
                let tl = slab(&self.nodes[l], best_t);
                let tr = slab(&self.nodes[l + 1], best_t);
                let (near, far, tn, tf) = if tl <= tr {
                    (l, l + 1, tl, tr)
                } else {
                    (l + 1, l, tr, tl)
                };
                if tn != f32::INFINITY {
                    if tf != f32::INFINITY && sp < STACK {
                        stack[sp] = (far as u32, tf);
                        sp += 1;
                    }
                    node = near;
                    continue;
                }
            }
            // Pop the next subtree still worth visiting.
            loop {
                if sp == 0 {
                    return self.finish(best, origin, dir, best_t);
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

    fn finish(
        &self,
        best: u32,
        origin: &Vector3<f64>,
        dir: &Vector3<f64>,
        t32: f32,
    ) -> Option<Hit> {
        let tri = self.triangles.get(best as usize)?;
        let t = tri.intersect(origin, dir).unwrap_or(f64::from(t32));
        Some(Hit { t, triangle: best })
    }

    /// Distance from `p` to the nearest triangle, if one lies within `max_dist`.
    pub fn distance_to(&self, p: &Vector3<f64>, max_dist: f64) -> Option<f64> {
        if self.triangles.is_empty() {
            return None;
        }
        let mut best2 = max_dist * max_dist;
        let mut found = false;
        let box_d2 = |n: &Node| -> f64 {
            let mut d2 = 0.0;
            for k in 0..3 {
                let c = p[k];
                let lo = f64::from(n.min[k]);
                let hi = f64::from(n.max[k]);
                let e = if c < lo {
                    lo - c
                } else if c > hi {
                    c - hi
                } else {
                    0.0
                };
                d2 += e * e;
            }
            d2
        };
        let mut stack = vec![0usize];
        while let Some(ni) = stack.pop() {
            let n = &self.nodes[ni];
            if box_d2(n) > best2 {
                continue;
            }
            if n.count > 0 {
                let first = n.first as usize;
                for tri in &self.triangles[first..first + n.count as usize] {
                    let d2 = (tri.closest_point(p) - p).norm_squared();
                    if d2 <= best2 {
                        best2 = d2;
                        found = true;
                    }
                }
            } else {
                stack.push(n.first as usize);
                stack.push(n.first as usize + 1);
            }
        }
        found.then(|| best2.sqrt())
    }
}

#[inline]
fn intersect_f32(t: &TriF32, o: &[f32; 3], d: &[f32; 3]) -> Option<f32> {
    let cross = |a: &[f32; 3], b: &[f32; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let dot = |a: &[f32; 3], b: &[f32; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let p = cross(d, &t.e2);
    let det = dot(&t.e1, &p);
    if det.abs() < 1e-12 {
        return None;
    }
    let inv = 1.0 / det;
    let s = [o[0] - t.v0[0], o[1] - t.v0[1], o[2] - t.v0[2]];
    let u = dot(&s, &p) * inv;
    if !(-1e-6..=1.0 + 1e-6).contains(&u) {
        return None;
    }
    let q = cross(&s, &t.e1);
    let v = dot(d, &q) * inv;
    if v < -1e-6 || u + v > 1.0 + 1e-6 {
        return None;
    }
    let tt = dot(&t.e2, &q) * inv;
    (tt > 1e-4).then_some(tt)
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
