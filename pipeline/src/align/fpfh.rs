//! Fast Point Feature Histograms (Rusu, Blodow & Beetz, ICRA 2009), the geometric fallback's
//! local descriptor when the images of two captures do not match: for every point and each
//! neighbour within a radius, the Darboux-frame angles (α, φ, θ) between their normals are
//! binned into three 11-bin histograms (the SPFH); a point's FPFH adds its neighbours' SPFHs
//! weighted by inverse distance. Each 11-bin part is normalised to sum 100, as in PCL/Open3D.

use super::knn::{FeatureIndex, PointIndex};
use nalgebra::Vector3;
use rayon::prelude::*;
use std::f64::consts::PI;

/// Bins per angle.
pub const BINS: usize = 11;
/// Length of a feature.
pub const FPFH_DIM: usize = 3 * BINS;

/// One FPFH.
pub type Fpfh = [f32; FPFH_DIM];

fn bin(value: f64, lo: f64, hi: f64) -> usize {
    let b = ((value - lo) / (hi - lo) * BINS as f64).floor();
    if b.is_finite() {
        (b.max(0.0) as usize).min(BINS - 1)
    } else {
        0
    }
}

/// The (α, φ, θ) bins of one oriented pair (Rusu 2009, Eq. 1–3, the source chosen as the
/// point whose normal makes the smaller angle with the connecting line).
fn pair_bins(
    p1: &Vector3<f64>,
    n1: &Vector3<f64>,
    p2: &Vector3<f64>,
    n2: &Vector3<f64>,
) -> Option<[usize; 3]> {
    let d = p2 - p1;
    let len = d.norm();
    if len <= 0.0 {
        return None;
    }
    let d = d / len;
    let (ns, nt, d) = if n1.dot(&d).abs() >= n2.dot(&d).abs() {
        (n1, n2, d)
    } else {
        (n2, n1, -d)
    };
    let u = *ns;
    let v = u.cross(&d);
    let vn = v.norm();
    if vn <= 1e-12 {
        return None;
    }
    let v = v / vn;
    let w = u.cross(&v);
    let alpha = v.dot(nt);
    let phi = u.dot(&d);
    let theta = w.dot(nt).atan2(u.dot(nt));
    Some([
        bin(alpha, -1.0, 1.0),
        BINS + bin(phi, -1.0, 1.0),
        2 * BINS + bin(theta, -PI, PI),
    ])
}

fn normalise(h: &mut [f64; FPFH_DIM]) {
    for part in h.chunks_mut(BINS) {
        let s: f64 = part.iter().sum();
        if s > 0.0 {
            for v in part {
                *v *= 100.0 / s;
            }
        }
    }
}

/// FPFH of every point that has a normal (None elsewhere, or where no neighbour has one).
/// `index` is built over `points`.
pub fn compute_fpfh(
    points: &[[f64; 3]],
    normals: &[Option<[f64; 3]>],
    index: &PointIndex,
    radius_m: f64,
    max_neighbours: usize,
) -> Vec<Option<Fpfh>> {
    let neighbours: Vec<Vec<(usize, f64)>> = points
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            if normals[i].is_none() {
                return Vec::new();
            }
            let mut near: Vec<(usize, f64)> = index
                .within(p, radius_m)
                .into_iter()
                .filter(|&(j, _)| j != i && normals[j].is_some())
                .collect();
            if near.len() > max_neighbours {
                near.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
                near.truncate(max_neighbours);
            }
            near
        })
        .collect();
    let spfh: Vec<Option<[f64; FPFH_DIM]>> = (0..points.len())
        .into_par_iter()
        .map(|i| {
            let n1 = Vector3::from(normals[i]?);
            let p1 = Vector3::from(points[i]);
            let mut h = [0.0; FPFH_DIM];
            let mut any = false;
            for &(j, _) in &neighbours[i] {
                let Some(n2) = normals[j] else { continue };
                if let Some(b) = pair_bins(&p1, &n1, &Vector3::from(points[j]), &Vector3::from(n2))
                {
                    for k in b {
                        h[k] += 1.0;
                    }
                    any = true;
                }
            }
            if !any {
                return None;
            }
            normalise(&mut h);
            Some(h)
        })
        .collect();
    (0..points.len())
        .into_par_iter()
        .map(|i| {
            let own = spfh[i]?;
            let mut h = own;
            let mut total_w = 0.0;
            let mut acc = [0.0; FPFH_DIM];
            for &(j, d2) in &neighbours[i] {
                let (Some(s), true) = (spfh[j], d2 > 0.0) else {
                    continue;
                };
                let w = 1.0 / d2.sqrt();
                total_w += w;
                for k in 0..FPFH_DIM {
                    acc[k] += w * s[k];
                }
            }
            if total_w > 0.0 {
                for k in 0..FPFH_DIM {
                    h[k] += acc[k] / total_w;
                }
            }
            normalise(&mut h);
            let mut out = [0f32; FPFH_DIM];
            for k in 0..FPFH_DIM {
                out[k] = h[k] as f32;
            }
            Some(out)
        })
        .collect()
}

/// Mutual nearest neighbours between two feature sets in feature space: `(index in a,
/// index in b)`, sorted by the index into `a`.
pub fn match_features(a: &[Fpfh], b: &[Fpfh]) -> Vec<(usize, usize)> {
    let index_b = FeatureIndex::new(b);
    let index_a = FeatureIndex::new(a);
    let a_to_b: Vec<Option<usize>> = a
        .par_iter()
        .map(|f| index_b.nearest(f).map(|r| r.0))
        .collect();
    let b_to_a: Vec<Option<usize>> = b
        .par_iter()
        .map(|f| index_a.nearest(f).map(|r| r.0))
        .collect();
    a_to_b
        .iter()
        .enumerate()
        .filter_map(|(i, j)| {
            let j = (*j)?;
            (b_to_a[j] == Some(i)).then_some((i, j))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::align::normals::{NormalParams, estimate_normals};
    use crate::geometry::apply_increment;
    use nalgebra::{Isometry3, Point3};

    fn corner_scene() -> Vec<[f64; 3]> {
        let mut pts = Vec::new();
        for i in 0..40 {
            for j in 0..40 {
                let (a, b) = (f64::from(i) * 0.25, f64::from(j) * 0.25);
                pts.push([a, b, 0.0]);
                if a < 5.0 {
                    pts.push([a, 0.0, b * 0.5]);
                }
                pts.push([0.0, a, b * 0.3]);
                // a ball
                let (th, ph) = (f64::from(i) / 40.0 * PI, f64::from(j) / 40.0 * 2.0 * PI);
                pts.push([
                    6.0 + th.sin() * ph.cos(),
                    6.0 + th.sin() * ph.sin(),
                    1.0 + th.cos(),
                ]);
            }
        }
        // A millimetre of jitter, as a scanner has: a perfect grid makes neighbourhoods tie.
        let mut s = 11u64;
        for p in &mut pts {
            for c in p.iter_mut() {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                *c += ((s >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 0.002;
            }
        }
        pts
    }

    #[test]
    fn features_are_invariant_to_a_rigid_motion() {
        let pts = corner_scene();
        let t = apply_increment(&Isometry3::identity(), &[0.2, -0.1, 1.3, 5.0, -2.0, 1.0]);
        let moved: Vec<[f64; 3]> = pts
            .iter()
            .map(|p| {
                let q = t * Point3::from(*p);
                [q.x, q.y, q.z]
            })
            .collect();
        let params = NormalParams {
            radius_m: 0.6,
            max_neighbours: 30,
            min_neighbours: 5,
        };
        let run = |p: &[[f64; 3]], view: [f64; 3]| {
            let index = PointIndex::new(p);
            let n = estimate_normals(p, &index, &params, &view);
            compute_fpfh(p, &n, &index, 1.2, 100)
        };
        let view = t * Point3::new(3.0, 3.0, 3.0);
        let a = run(&pts, [3.0, 3.0, 3.0]);
        let b = run(&moved, [view.x, view.y, view.z]);
        // Neighbourhood ties on the grid may flip a few bins; the features must still
        // identify their points.
        let mut diffs = Vec::new();
        for (fa, fb) in a.iter().zip(&b) {
            if let (Some(fa), Some(fb)) = (fa, fb) {
                diffs.push(fa.iter().zip(fb).map(|(x, y)| (x - y).abs()).sum::<f32>());
            }
        }
        assert!(diffs.len() > 1000);
        diffs.sort_by(f32::total_cmp);
        assert!(
            diffs[diffs.len() / 2] < 1.0,
            "median change {}",
            diffs[diffs.len() / 2]
        );
        let fa: Vec<Fpfh> = a.iter().flatten().copied().collect();
        let fb: Vec<Fpfh> = b.iter().flatten().copied().collect();
        let m = match_features(&fa, &fb);
        let right = m.iter().filter(|(i, j)| i == j).count();
        assert!(
            right * 2 > m.len() && m.len() > 100,
            "{right} of {} matches right",
            m.len()
        );
    }
}
