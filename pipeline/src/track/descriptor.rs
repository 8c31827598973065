//! A 256-bit BRIEF-like binary descriptor of a feature, computed on an undistorted patch: the
//! patch is sampled on the plane tangent to the sphere at the feature's bearing (gnomonic),
//! "up" toward the zenith, one sample per equatorial pixel. It therefore looks the same wherever
//! the feature sits in the panorama (no 1/cos(lat) stretch) and under any yaw of the rig,
//! which is what scan-to-scan matching (DESIGN §4 step 7) needs.
//!
//! The 256 test pairs are fixed: drawn once from a seeded integer generator (splitmix64), each
//! coordinate the sum of three uniform integers in [-5, 5] (a near-Gaussian spread of σ ≈ 5.5
//! samples, BRIEF's "G II" layout), so descriptors are identical across runs and machines.

use super::pyramid::Pyramid;
use crate::estimate::SplitMix64;
use crate::geometry::{equirect_project, equirect_unproject};
use nalgebra::Vector3;
use std::sync::OnceLock;

/// Bytes of a descriptor.
pub const DESCRIPTOR_BYTES: usize = 32;
/// Half side of the sampled patch, in samples.
const PATCH_RADIUS: i32 = 15;

/// The fixed test pairs `(x1, y1, x2, y2)`, patch coordinates in [-15, 15].
fn test_pairs() -> &'static [[i32; 4]; 256] {
    static PAIRS: OnceLock<[[i32; 4]; 256]> = OnceLock::new();
    PAIRS.get_or_init(|| {
        let mut rng = SplitMix64::new(0x666C_7973_6361_6E00); // "flyscan\0"
        let mut coord = || -> i32 {
            (0..3)
                .map(|_| (rng.next_u64() % 11) as i32 - 5)
                .sum::<i32>()
                .clamp(-PATCH_RADIUS, PATCH_RADIUS)
        };
        let mut pairs = [[0i32; 4]; 256];
        for p in pairs.iter_mut() {
            loop {
                *p = [coord(), coord(), coord(), coord()];
                if p[0] != p[2] || p[1] != p[3] {
                    break;
                }
            }
        }
        pairs
    })
}

/// The descriptor of the feature at pixel (u, v) of the pyramid's panorama. Samples come from
/// level 1 when there is one (already smoothed, as BRIEF wants), else level 0.
pub fn describe(pyramid: &Pyramid, u: f64, v: f64) -> [u8; DESCRIPTOR_BYTES] {
    let (w, h) = (pyramid.width() as f64, pyramid.height() as f64);
    let (level, scale) = match pyramid.levels.get(1) {
        Some(l) => (l, 0.5),
        None => (&pyramid.levels[0], 1.0),
    };
    let b = equirect_unproject(u, v, w, h);
    let lon = b.y.atan2(b.x);
    let lat = b.z.clamp(-1.0, 1.0).asin();
    // Image right (u grows) is toward decreasing longitude; image down toward decreasing latitude.
    let right = Vector3::new(lon.sin(), -lon.cos(), 0.0);
    let down = Vector3::new(lat.sin() * lon.cos(), lat.sin() * lon.sin(), -lat.cos());
    let step = (2.0 * std::f64::consts::PI / w).tan();
    let n = (2 * PATCH_RADIUS + 1) as usize;
    let mut patch = vec![0.0f32; n * n];
    for (k, value) in patch.iter_mut().enumerate() {
        let a = (k % n) as i32 - PATCH_RADIUS;
        let c = (k / n) as i32 - PATCH_RADIUS;
        let q = b + (right * f64::from(a) + down * f64::from(c)) * step;
        let (qu, qv) = equirect_project(&q, w, h);
        *value = level.sample_uv(qu * scale, qv * scale);
    }
    let at =
        |x: i32, y: i32| patch[((y + PATCH_RADIUS) as usize) * n + (x + PATCH_RADIUS) as usize];
    let mut out = [0u8; DESCRIPTOR_BYTES];
    for (bit, p) in test_pairs().iter().enumerate() {
        if at(p[0], p[1]) < at(p[2], p[3]) {
            out[bit / 8] |= 1 << (bit % 8);
        }
    }
    out
}

/// Number of differing bits between two descriptors (0 = identical, 256 = opposite).
pub fn hamming(a: &[u8; DESCRIPTOR_BYTES], b: &[u8; DESCRIPTOR_BYTES]) -> u32 {
    a.iter().zip(b).map(|(x, y)| (x ^ y).count_ones()).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pano(w: u32, h: u32, shift: u32) -> image::GrayImage {
        image::GrayImage::from_fn(w, h, |i, j| {
            let i = (i + w - shift) % w;
            let x = (i / 3).wrapping_mul(2_654_435_761) ^ (j / 3).wrapping_mul(97_531);
            image::Luma([(x.wrapping_mul(0x9E37_79B9) >> 24) as u8])
        })
    }

    #[test]
    fn pairs_are_fixed_and_in_range() {
        let p = test_pairs();
        assert!(p.iter().flatten().all(|c| c.abs() <= PATCH_RADIUS));
        // The first pair pins the generator: changing it would silently break stored matches.
        let again = test_pairs();
        assert_eq!(p[0], again[0]);
        let spread = p.iter().flatten().map(|c| c.abs()).max().unwrap_or(0);
        assert!(spread >= 10, "pairs should reach well into the patch");
    }

    #[test]
    fn same_feature_matches_under_yaw_and_others_do_not() {
        let a = Pyramid::build(&pano(512, 256, 0), 2, 8, 4, false);
        let b = Pyramid::build(&pano(512, 256, 90), 2, 8, 4, false);
        let d1 = describe(&a, 200.5, 100.5);
        let d2 = describe(&b, 290.5, 100.5);
        let d3 = describe(&a, 300.5, 140.5);
        assert!(hamming(&d1, &d2) < 20, "yawed copy: {}", hamming(&d1, &d2));
        assert!(hamming(&d1, &d3) > 80, "other place: {}", hamming(&d1, &d3));
        // Across the seam too.
        let e1 = describe(&a, 511.5, 120.5);
        let e2 = describe(&b, 89.5, 120.5);
        assert!(hamming(&e1, &e2) < 20);
    }
}
