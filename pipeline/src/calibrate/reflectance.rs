//! The reflectance image: the scan's laser intensity drawn as the camera (or any camera model)
//! would see it from a given pose, z-buffered, with a pixel → point index and an interpolated
//! scanner-frame point per pixel, so a feature found on it lifts to a 3D point p_L.
//!
//! A structured scan (row and column indices) is drawn as the triangle mesh of its grid, with
//! intensity and position interpolated across each triangle, so the image is smooth at any
//! resolution; triangles across depth edges or seen edge-on are dropped. An unstructured scan
//! is drawn as z-buffered discs.

use super::pinhole::Camera;
use super::views::Plane;
use crate::error::{Error, Result};
use crate::scan::Scan;
use nalgebra::{Isometry3, Point3, Vector3};

/// Largest ratio of the ranges of a triangle's corners: beyond it the triangle spans a depth
/// edge and is not drawn.
const MAX_RANGE_RATIO: f64 = 1.3;
/// Smallest |cos| between a triangle's normal and the line of sight: flatter is edge-on.
const MIN_GRAZING_COS: f64 = 0.08;

/// The scan as seen by `camera` placed at `t_target_scanner`.
#[derive(Debug, Clone)]
pub struct ReflectanceImage {
    pub camera: Camera,
    /// Intensity in [0, 1]; NaN where no point was drawn.
    pub intensity: Plane,
    /// Range from the camera, metres (infinite where empty).
    pub depth: Vec<f32>,
    /// Interpolated point in the scanner frame L at each pixel.
    pub point_l: Vec<[f32; 3]>,
    /// Index of the scan point nearest each pixel (u32::MAX where empty).
    pub index: Vec<u32>,
}

impl ReflectanceImage {
    /// Draws `scan` into `camera` at `t_target_scanner` (maps L into the camera frame).
    /// `splat_px` is the disc radius for unstructured scans.
    pub fn render(
        scan: &Scan,
        camera: &Camera,
        t_target_scanner: &Isometry3<f64>,
        splat_px: f64,
    ) -> Result<ReflectanceImage> {
        let Some(intensity) = scan.intensity.as_ref() else {
            return Err(Error::input(
                "scan",
                "calibration needs laser intensity, and the scan has none",
            ));
        };
        if intensity.len() != scan.points.len() {
            return Err(Error::input(
                "scan",
                "scan intensity and points differ in count",
            ));
        }
        let (w, h) = camera.size();
        let (w, h) = (w as usize, h as usize);
        let mut img = ReflectanceImage {
            camera: *camera,
            intensity: Plane::filled(w, h, f32::NAN),
            depth: vec![f32::INFINITY; w * h],
            point_l: vec![[f32::NAN; 3]; w * h],
            index: vec![u32::MAX; w * h],
        };
        match grid_of(scan) {
            Some(grid) => img.draw_mesh(scan, intensity, &grid, t_target_scanner),
            None => img.draw_discs(scan, intensity, t_target_scanner, splat_px),
        }
        Ok(img)
    }

    /// Scanner-frame point at a continuous pixel position (nearest pixel), if drawn.
    pub fn point_at(&self, u: f64, v: f64) -> Option<Vector3<f64>> {
        let (w, h) = (
            self.intensity.width as isize,
            self.intensity.height as isize,
        );
        let mut i = u.floor() as isize;
        let j = v.floor() as isize;
        if self.camera.wraps() {
            i = i.rem_euclid(w);
        }
        if i < 0 || j < 0 || i >= w || j >= h {
            return None;
        }
        let p = self.point_l[(j * w + i) as usize];
        p[0].is_finite()
            .then(|| Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])))
    }

    /// Number of drawn pixels.
    pub fn coverage(&self) -> usize {
        self.index.iter().filter(|&&k| k != u32::MAX).count()
    }

    fn draw_mesh(&mut self, scan: &Scan, intensity: &[f32], grid: &Grid, t: &Isometry3<f64>) {
        let q: Vec<Vector3<f64>> = scan
            .points
            .iter()
            .map(|p| (t * Point3::new(p[0], p[1], p[2])).coords)
            .collect();
        let px: Vec<Option<(f64, f64)>> = q.iter().map(|b| self.camera.project(b)).collect();
        let at = |r: usize, c: usize| grid.cells[r * grid.cols + c];
        for r in 0..grid.rows.saturating_sub(1) {
            for c in 0..grid.cols.saturating_sub(1) {
                let (a, b, cc, d) = (at(r, c), at(r + 1, c), at(r, c + 1), at(r + 1, c + 1));
                for tri in [[a, b, cc], [b, d, cc]] {
                    if tri.iter().all(|&k| k != u32::MAX) {
                        let tri = tri.map(|k| k as usize);
                        self.draw_triangle(scan, intensity, &q, &px, tri);
                    }
                }
            }
        }
    }

    fn draw_triangle(
        &mut self,
        scan: &Scan,
        intensity: &[f32],
        q: &[Vector3<f64>],
        px: &[Option<(f64, f64)>],
        tri: [usize; 3],
    ) {
        let ranges = tri.map(|k| q[k].norm());
        let (rmin, rmax) = (
            ranges.iter().copied().fold(f64::INFINITY, f64::min),
            ranges.iter().copied().fold(0.0, f64::max),
        );
        if !(rmin > 0.0 && rmax / rmin <= MAX_RANGE_RATIO) {
            return;
        }
        let n = (q[tri[1]] - q[tri[0]]).cross(&(q[tri[2]] - q[tri[0]]));
        let centre = (q[tri[0]] + q[tri[1]] + q[tri[2]]) / 3.0;
        if n.norm() == 0.0 || n.normalize().dot(&centre.normalize()).abs() < MIN_GRAZING_COS {
            return;
        }
        let (Some(p0), Some(p1), Some(p2)) = (px[tri[0]], px[tri[1]], px[tri[2]]) else {
            return;
        };
        let (w, h) = (self.intensity.width, self.intensity.height);
        let mut us = [p0.0, p1.0, p2.0];
        let vs = [p0.1, p1.1, p2.1];
        if self.camera.wraps() {
            let umax = us.iter().copied().fold(f64::MIN, f64::max);
            let umin = us.iter().copied().fold(f64::MAX, f64::min);
            if umax - umin > 0.5 * w as f64 {
                for u in &mut us {
                    if *u < 0.5 * w as f64 {
                        *u += w as f64;
                    }
                }
            }
        }
        let (umin, umax) = (
            us.iter().copied().fold(f64::MAX, f64::min),
            us.iter().copied().fold(f64::MIN, f64::max),
        );
        let (vmin, vmax) = (
            vs.iter().copied().fold(f64::MAX, f64::min),
            vs.iter().copied().fold(f64::MIN, f64::max),
        );
        if umax - umin > 0.25 * w as f64 || vmax - vmin > 0.25 * h as f64 {
            return;
        }
        let det = (us[1] - us[0]) * (vs[2] - vs[0]) - (us[2] - us[0]) * (vs[1] - vs[0]);
        if det.abs() < 1e-12 {
            return;
        }
        let i0 = (umin - 0.5).ceil() as isize;
        let i1 = (umax - 0.5).floor() as isize;
        let j0 = ((vmin - 0.5).ceil() as isize).max(0);
        let j1 = ((vmax - 0.5).floor() as isize).min(h as isize - 1);
        let pts = tri.map(|k| scan.points[k]);
        for j in j0..=j1 {
            let y = j as f64 + 0.5;
            for i in i0..=i1 {
                let x = i as f64 + 0.5;
                let l1 = ((x - us[0]) * (vs[2] - vs[0]) - (us[2] - us[0]) * (y - vs[0])) / det;
                let l2 = ((us[1] - us[0]) * (y - vs[0]) - (x - us[0]) * (vs[1] - vs[0])) / det;
                let l0 = 1.0 - l1 - l2;
                const EPS: f64 = -1e-9;
                if l0 < EPS || l1 < EPS || l2 < EPS {
                    continue;
                }
                let ii = if self.camera.wraps() {
                    i.rem_euclid(w as isize) as usize
                } else if i < 0 || i >= w as isize {
                    continue;
                } else {
                    i as usize
                };
                let k = j as usize * w + ii;
                let depth = (l0 * ranges[0] + l1 * ranges[1] + l2 * ranges[2]) as f32;
                if depth >= self.depth[k] {
                    continue;
                }
                self.depth[k] = depth;
                let lam = [l0, l1, l2];
                self.intensity.data[k] = (0..3).map(|m| lam[m] as f32 * intensity[tri[m]]).sum();
                let mut p = [0.0f32; 3];
                for (c, pc) in p.iter_mut().enumerate() {
                    *pc = (0..3).map(|m| lam[m] * pts[m][c]).sum::<f64>() as f32;
                }
                self.point_l[k] = p;
                let best = if l0 >= l1 && l0 >= l2 {
                    0
                } else if l1 >= l2 {
                    1
                } else {
                    2
                };
                self.index[k] = tri[best] as u32;
            }
        }
    }

    fn draw_discs(&mut self, scan: &Scan, intensity: &[f32], t: &Isometry3<f64>, radius_px: f64) {
        let (w, h) = (
            self.intensity.width as isize,
            self.intensity.height as isize,
        );
        let r = radius_px.max(0.5);
        let ri = r.ceil() as isize;
        for (k, p) in scan.points.iter().enumerate() {
            let q = (t * Point3::new(p[0], p[1], p[2])).coords;
            let Some((u, v)) = self.camera.project(&q) else {
                continue;
            };
            let depth = q.norm() as f32;
            let (ci, cj) = (u.floor() as isize, v.floor() as isize);
            for dj in -ri..=ri {
                for di in -ri..=ri {
                    let (x, y) = ((ci + di) as f64 + 0.5 - u, (cj + dj) as f64 + 0.5 - v);
                    if x * x + y * y > r * r {
                        continue;
                    }
                    let mut i = ci + di;
                    let j = cj + dj;
                    if self.camera.wraps() {
                        i = i.rem_euclid(w);
                    }
                    if i < 0 || j < 0 || i >= w || j >= h {
                        continue;
                    }
                    let idx = (j * w + i) as usize;
                    if depth < self.depth[idx] {
                        self.depth[idx] = depth;
                        self.intensity.data[idx] = intensity[k];
                        self.point_l[idx] = [p[0] as f32, p[1] as f32, p[2] as f32];
                        self.index[idx] = k as u32;
                    }
                }
            }
        }
    }
}

/// The scan's structured grid: point index per (row, column), u32::MAX where no return.
struct Grid {
    rows: usize,
    cols: usize,
    cells: Vec<u32>,
}

/// The grid of a structured scan, or None (no indices, or an implausibly large grid).
fn grid_of(scan: &Scan) -> Option<Grid> {
    let (rows_idx, cols_idx) = (scan.row.as_ref()?, scan.column.as_ref()?);
    if rows_idx.len() != scan.points.len() || cols_idx.len() != scan.points.len() {
        return None;
    }
    let rows = *rows_idx.iter().max()? as usize + 1;
    let cols = *cols_idx.iter().max()? as usize + 1;
    if rows.checked_mul(cols)? > 64_000_000 || scan.points.len() > u32::MAX as usize {
        return None;
    }
    let mut cells = vec![u32::MAX; rows * cols];
    for (k, (&r, &c)) in rows_idx.iter().zip(cols_idx).enumerate() {
        cells[r as usize * cols + c as usize] = k as u32;
    }
    Some(Grid { rows, cols, cells })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A structured scan of a wall at x = 5 with a bright square on it.
    fn wall() -> Scan {
        let mut s = Scan::default();
        let (mut int, mut row, mut col) = (Vec::new(), Vec::new(), Vec::new());
        for c in 0..60u32 {
            for r in 0..60u32 {
                let (y, z) = (-1.5 + f64::from(c) * 0.05, -1.5 + f64::from(r) * 0.05);
                s.points.push([5.0, y, z]);
                int.push(if y.abs() < 0.5 && z.abs() < 0.5 {
                    0.9
                } else {
                    0.2
                });
                row.push(r);
                col.push(c);
            }
        }
        s.intensity = Some(int);
        s.row = Some(row);
        s.column = Some(col);
        s
    }

    #[test]
    fn mesh_and_discs_draw_the_wall_where_it_is() {
        let cam = Camera::Equirect {
            width: 512,
            height: 256,
        };
        let scan = wall();
        let img =
            ReflectanceImage::render(&scan, &cam, &Isometry3::identity(), 1.0).expect("render");
        // Straight ahead (x axis) is the centre column, equator: the bright square.
        let p = img.point_at(256.0, 128.0).expect("drawn");
        assert!((p.x - 5.0).abs() < 1e-4 && p.y.abs() < 0.05 && p.z.abs() < 0.05);
        assert!(img.intensity.sample(256.0, 128.0, true) > 0.8);
        assert!(img.intensity.sample(256.0 + 14.0, 128.0, true) < 0.3);
        assert!(img.coverage() > 300);
        // Unstructured: same place, via discs.
        let mut loose = scan.clone();
        loose.row = None;
        let img2 =
            ReflectanceImage::render(&loose, &cam, &Isometry3::identity(), 1.5).expect("render");
        assert!(img2.point_at(256.0, 128.0).is_some());
        // A pose moves the image: the wall seen from 1 m to the left (+y) shifts right.
        let t = Isometry3::translation(0.0, -1.0, 0.0);
        let img3 = ReflectanceImage::render(&scan, &cam, &t, 1.0).expect("render");
        let b = Vector3::new(5.0, -1.0, 0.0);
        let (u, v) = cam.project(&b).expect("proj");
        assert!(img3.intensity.sample(u, v, true) > 0.8);
        assert!(scan.intensity.is_some());
        let mut none = scan;
        none.intensity = None;
        assert!(ReflectanceImage::render(&none, &cam, &Isometry3::identity(), 1.0).is_err());
    }
}
