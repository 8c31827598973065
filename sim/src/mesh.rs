//! Triangle soups and the solids the scenes are built from (boxes, prisms, frusta, steps).
//! Winding does not matter: shading and intensity use the normal turned toward the ray.

use nalgebra::Vector3;

/// Index of a surface's material in its scene's material table.
pub type MaterialId = u16;

/// One triangle with the material of its surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Triangle {
    pub v: [Vector3<f64>; 3],
    pub material: MaterialId,
}

impl Triangle {
    /// Unit normal (by winding); zero for a degenerate triangle.
    pub fn normal(&self) -> Vector3<f64> {
        let n = (self.v[1] - self.v[0]).cross(&(self.v[2] - self.v[0]));
        let len = n.norm();
        if len > 0.0 { n / len } else { n }
    }

    /// Ray parameter of the hit of `origin + t dir` with this triangle (Möller–Trumbore, f64),
    /// if there is one with `t > 0`.
    pub fn intersect(&self, origin: &Vector3<f64>, dir: &Vector3<f64>) -> Option<f64> {
        let e1 = self.v[1] - self.v[0];
        let e2 = self.v[2] - self.v[0];
        let p = dir.cross(&e2);
        let det = e1.dot(&p);
        if det.abs() < 1e-300 {
            return None;
        }
        let inv = 1.0 / det;
        let s = origin - self.v[0];
        let u = s.dot(&p) * inv;
        if !(0.0..=1.0).contains(&u) {
            return None;
        }
        let q = s.cross(&e1);
        let v = dir.dot(&q) * inv;
        if v < 0.0 || u + v > 1.0 {
            return None;
        }
        let t = e2.dot(&q) * inv;
        (t > 0.0).then_some(t)
    }

    /// The point of the triangle closest to `p` (Ericson, Real-Time Collision Detection 5.1.5).
    pub fn closest_point(&self, p: &Vector3<f64>) -> Vector3<f64> {
        let [a, b, c] = self.v;
        let ab = b - a;
        let ac = c - a;
        let ap = p - a;
        let d1 = ab.dot(&ap);
        let d2 = ac.dot(&ap);
        if d1 <= 0.0 && d2 <= 0.0 {
            return a;
        }
        let bp = p - b;
        let d3 = ab.dot(&bp);
        let d4 = ac.dot(&bp);
        if d3 >= 0.0 && d4 <= d3 {
            return b;
        }
        let vc = d1 * d4 - d3 * d2;
        if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
            return a + ab * (d1 / (d1 - d3));
        }
        let cp = p - c;
        let d5 = ab.dot(&cp);
        let d6 = ac.dot(&cp);
        if d6 >= 0.0 && d5 <= d6 {
            return c;
        }
        let vb = d5 * d2 - d1 * d6;
        if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
            return a + ac * (d2 / (d2 - d6));
        }
        let va = d3 * d6 - d5 * d4;
        if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
            return b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6)));
        }
        let denom = 1.0 / (va + vb + vc);
        a + ab * (vb * denom) + ac * (vc * denom)
    }
}

/// A growing triangle soup with helpers for the solids scenes use.
#[derive(Debug, Clone, Default)]
pub struct MeshBuilder {
    pub triangles: Vec<Triangle>,
}

/// Longest side of a box face tile.
pub const MAX_EDGE_M: f64 = 4.0;

fn v(x: f64, y: f64, z: f64) -> Vector3<f64> {
    Vector3::new(x, y, z)
}

impl MeshBuilder {
    /// One triangle.
    pub fn tri(&mut self, a: Vector3<f64>, b: Vector3<f64>, c: Vector3<f64>, m: MaterialId) {
        self.triangles.push(Triangle {
            v: [a, b, c],
            material: m,
        });
    }

    /// A planar quad a-b-c-d (in order around its edge).
    pub fn quad(
        &mut self,
        a: Vector3<f64>,
        b: Vector3<f64>,
        c: Vector3<f64>,
        d: Vector3<f64>,
        m: MaterialId,
    ) {
        self.tri(a, b, c, m);
        self.tri(a, c, d, m);
    }

    /// An axis-aligned box between two corners (all six faces).
    pub fn cuboid(&mut self, lo: [f64; 3], hi: [f64; 3], m: MaterialId) {
        let [x0, y0, z0] = lo;
        let [x1, y1, z1] = hi;
        let p = [
            v(x0, y0, z0),
            v(x1, y0, z0),
            v(x1, y1, z0),
            v(x0, y1, z0),
            v(x0, y0, z1),
            v(x1, y0, z1),
            v(x1, y1, z1),
            v(x0, y1, z1),
        ];
        let faces = [
            [0, 3, 2, 1],
            [4, 5, 6, 7],
            [0, 1, 5, 4],
            [1, 2, 6, 5],
            [2, 3, 7, 6],
            [3, 0, 4, 7],
        ];
        for f in faces {
            self.quad_tiled(p[f[0]], p[f[1]], p[f[2]], p[f[3]], MAX_EDGE_M, m);
        }
    }

    /// A planar parallelogram a-b-c-d cut into tiles no longer than `max_edge` a side, so long
    /// walls and beams do not give the BVH huge overlapping boxes.
    pub fn quad_tiled(
        &mut self,
        a: Vector3<f64>,
        b: Vector3<f64>,
        c: Vector3<f64>,
        d: Vector3<f64>,
        max_edge: f64,
        m: MaterialId,
    ) {
        let nu = ((b - a).norm() / max_edge).ceil().max(1.0) as u32;
        let nv = ((d - a).norm() / max_edge).ceil().max(1.0) as u32;
        if nu == 1 && nv == 1 {
            self.quad(a, b, c, d, m);
            return;
        }
        // Bilinear corners keep the tiles exactly on the quad (which is planar).
        let at = |i: u32, j: u32| {
            let s = f64::from(i) / f64::from(nu);
            let t = f64::from(j) / f64::from(nv);
            a * ((1.0 - s) * (1.0 - t)) + b * (s * (1.0 - t)) + c * (s * t) + d * ((1.0 - s) * t)
        };
        for i in 0..nu {
            for j in 0..nv {
                self.quad(at(i, j), at(i + 1, j), at(i + 1, j + 1), at(i, j + 1), m);
            }
        }
    }

    /// An axis-aligned box given by its centre (x, y), half sizes and vertical extent.
    #[allow(clippy::too_many_arguments)]
    pub fn block(&mut self, cx: f64, cy: f64, hx: f64, hy: f64, z0: f64, z1: f64, m: MaterialId) {
        self.cuboid([cx - hx, cy - hy, z0], [cx + hx, cy + hy, z1], m);
    }

    /// A square frustum centred on (cx, cy): half size `h0` at `z0` narrowing to `h1` at `z1`
    /// (a pyramid when `h1` is 0), with its bottom face.
    #[allow(clippy::too_many_arguments)]
    pub fn frustum(&mut self, cx: f64, cy: f64, h0: f64, h1: f64, z0: f64, z1: f64, m: MaterialId) {
        let corners = |h: f64, z: f64| {
            [
                v(cx - h, cy - h, z),
                v(cx + h, cy - h, z),
                v(cx + h, cy + h, z),
                v(cx - h, cy + h, z),
            ]
        };
        let lo = corners(h0, z0);
        let hi = corners(h1, z1);
        for i in 0..4 {
            let j = (i + 1) % 4;
            if h1 > 0.0 {
                self.quad(lo[i], lo[j], hi[j], hi[i], m);
            } else {
                self.tri(lo[i], lo[j], hi[i], m);
            }
        }
        self.quad(lo[0], lo[3], lo[2], lo[1], m);
        if h1 > 0.0 {
            self.quad(hi[0], hi[1], hi[2], hi[3], m);
        }
    }

    /// A vertical prism of `sides` sides (a cylinder for many) around (cx, cy), with caps.
    #[allow(clippy::too_many_arguments)]
    pub fn prism(&mut self, cx: f64, cy: f64, r: f64, z0: f64, z1: f64, sides: u32, m: MaterialId) {
        let sides = sides.max(3);
        let ring = |z: f64| -> Vec<Vector3<f64>> {
            (0..sides)
                .map(|k| {
                    let a = std::f64::consts::TAU * f64::from(k) / f64::from(sides);
                    v(cx + r * a.cos(), cy + r * a.sin(), z)
                })
                .collect()
        };
        let lo = ring(z0);
        let hi = ring(z1);
        let c0 = v(cx, cy, z0);
        let c1 = v(cx, cy, z1);
        let n = sides as usize;
        for i in 0..n {
            let j = (i + 1) % n;
            self.quad(lo[i], lo[j], hi[j], hi[i], m);
            self.tri(c0, lo[j], lo[i], m);
            self.tri(c1, hi[i], hi[j], m);
        }
    }

    /// A horizontal cylinder along x from `x0` to `x1` at (y, z) of radius `r`.
    #[allow(clippy::too_many_arguments)]
    pub fn cylinder_x(
        &mut self,
        x0: f64,
        x1: f64,
        y: f64,
        z: f64,
        r: f64,
        sides: u32,
        m: MaterialId,
    ) {
        let sides = sides.max(3) as usize;
        let ring = |x: f64| -> Vec<Vector3<f64>> {
            (0..sides)
                .map(|k| {
                    let a = std::f64::consts::TAU * k as f64 / sides as f64;
                    v(x, y + r * a.cos(), z + r * a.sin())
                })
                .collect()
        };
        let lo = ring(x0);
        let hi = ring(x1);
        for i in 0..sides {
            let j = (i + 1) % sides;
            self.quad(lo[i], lo[j], hi[j], hi[i], m);
            self.tri(v(x0, y, z), lo[j], lo[i], m);
            self.tri(v(x1, y, z), hi[i], hi[j], m);
        }
    }

    /// A flight of `n` steps rising along +x (dir = 1) or -x (dir = -1) from `x_start`, or
    /// along y when `along_y`; each step `rise` high and `run` deep, `half_width` either side.
    #[allow(clippy::too_many_arguments)]
    pub fn stairs(
        &mut self,
        x_start: f64,
        centre: f64,
        half_width: f64,
        n: u32,
        rise: f64,
        run: f64,
        dir: f64,
        along_y: bool,
        m: MaterialId,
    ) {
        for k in 0..n {
            // Step k spans from its front edge to the wall, so treads are solid blocks.
            let a = x_start + dir * run * f64::from(k);
            let b = x_start + dir * run * f64::from(n);
            let (lo, hi) = (a.min(b), a.max(b));
            let z1 = rise * f64::from(k + 1);
            let z0 = rise * f64::from(k);
            if along_y {
                self.cuboid(
                    [centre - half_width, lo, z0],
                    [centre + half_width, hi, z1],
                    m,
                );
            } else {
                self.cuboid(
                    [lo, centre - half_width, z0],
                    [hi, centre + half_width, z1],
                    m,
                );
            }
        }
    }

    /// A flat rectangle in the plane x = `x` (facing ±x), spanning y0..y1, z0..z1.
    pub fn panel_x(&mut self, x: f64, y0: f64, y1: f64, z0: f64, z1: f64, m: MaterialId) {
        self.quad(v(x, y0, z0), v(x, y1, z0), v(x, y1, z1), v(x, y0, z1), m);
    }

    /// A flat rectangle in the plane y = `y` (facing ±y), spanning x0..x1, z0..z1.
    pub fn panel_y(&mut self, y: f64, x0: f64, x1: f64, z0: f64, z1: f64, m: MaterialId) {
        self.quad(v(x0, y, z0), v(x1, y, z0), v(x1, y, z1), v(x0, y, z1), m);
    }

    /// A flat rectangle in the plane z = `z` spanning x0..x1, y0..y1.
    pub fn panel_z(&mut self, z: f64, x0: f64, x1: f64, y0: f64, y1: f64, m: MaterialId) {
        self.quad(v(x0, y0, z), v(x1, y0, z), v(x1, y1, z), v(x0, y1, z), m);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn cuboid_has_twelve_triangles_facing_out_or_in_consistently() {
        let mut b = MeshBuilder::default();
        b.cuboid([0.0; 3], [1.0, 2.0, 3.0], 0);
        assert_eq!(b.triangles.len(), 12);
        let mut long = MeshBuilder::default();
        long.cuboid([0.0; 3], [10.0, 1.0, 1.0], 0);
        assert_eq!(long.triangles.len(), 2 * (2 + 4 * 3));
        let area: f64 = b
            .triangles
            .iter()
            .map(|t| 0.5 * (t.v[1] - t.v[0]).cross(&(t.v[2] - t.v[0])).norm())
            .sum();
        assert!((area - 2.0 * (2.0 + 3.0 + 6.0)).abs() < 1e-9);
    }

    proptest! {
        #[test]
        fn ray_hit_lies_on_triangle(ox in -5.0f64..5.0, oy in -5.0f64..5.0, s in 0.05f64..0.45, r in 0.05f64..0.45) {
            let t = Triangle { v: [v(0.0, 0.0, 1.0), v(2.0, 0.0, 1.0), v(0.0, 2.0, 1.0)], material: 0 };
            let target = v(2.0 * s, 2.0 * r, 1.0);
            let origin = v(ox, oy, 5.0);
            let dir = (target - origin).normalize();
            let hit = t.intersect(&origin, &dir);
            prop_assert!(hit.is_some());
            let p = origin + dir * hit.unwrap_or(0.0);
            prop_assert!((p - target).norm() < 1e-9);
            prop_assert!((t.closest_point(&p) - p).norm() < 1e-9);
        }

        #[test]
        fn closest_point_is_no_farther_than_vertices(px in -3.0f64..3.0, py in -3.0f64..3.0, pz in -3.0f64..3.0) {
            let t = Triangle { v: [v(0.0, 0.0, 0.0), v(1.0, 0.0, 0.0), v(0.0, 1.0, 0.5)], material: 0 };
            let p = v(px, py, pz);
            let c = t.closest_point(&p);
            let d = (c - p).norm();
            for q in t.v {
                prop_assert!(d <= (q - p).norm() + 1e-12);
            }
            // Small steps inside the triangle never get closer.
            for (a, b) in [(0.2, 0.2), (0.6, 0.1), (0.1, 0.7), (0.33, 0.33)] {
                let q = t.v[0] + (t.v[1] - t.v[0]) * a + (t.v[2] - t.v[0]) * b;
                prop_assert!(d <= (q - p).norm() + 1e-12);
            }
        }
    }
}
