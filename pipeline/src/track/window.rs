//! The pixels a KLT patch's bilinear samples read, held as f32 lanes ([`Window`]): converted
//! from a pyramid level's bytes once per integer origin and interpolated eight columns at a
//! time with `wide`'s portable SIMD (SSE2 on every x86-64). Each lane computes the scalar
//! bilinear sum `w00 p00 + w01 p01 + w10 p10 + w11 p11` term for term, with no fused
//! multiply-add, so a window's samples are bit-identical to a plain loop's.

use super::pyramid::Level;
use wide::f32x8;

/// Lanes of one SIMD vector.
pub const LANES: usize = 8;

/// A patch row's length rounded up to whole lanes.
pub fn padded(n: usize) -> usize {
    n.div_ceil(LANES) * LANES
}

/// The (n + 1) rows by (padded(n) + 1) columns of level pixels under an n x n patch whose
/// top-left sample sits at integer index (x0, y0) (the bilinear neighbours included), as
/// vectors: `at` holds columns `8 c .. 8 c + 8` of each row, `right` the same one column on.
#[derive(Debug, Clone)]
pub struct Window {
    capacity: usize,
    n: usize,
    chunks: usize,
    at: Vec<f32x8>,
    right: Vec<f32x8>,
    /// What the window holds: the level (by address, only compared), origin and patch width.
    key: Option<(usize, isize, isize, usize)>,
}

impl Window {
    /// A window for patches up to `capacity` samples wide.
    pub fn new(capacity: usize) -> Window {
        let chunks = padded(capacity) / LANES;
        Window {
            capacity,
            n: 0,
            chunks: 0,
            at: vec![f32x8::ZERO; (capacity + 1) * chunks],
            right: vec![f32x8::ZERO; (capacity + 1) * chunks],
            key: None,
        }
    }

    /// Forgets what the window holds (its level may be gone or changed).
    pub fn invalidate(&mut self) {
        self.key = None;
    }

    /// Vectors per row of the patch loaded last.
    pub fn chunks(&self) -> usize {
        self.chunks
    }

    /// Makes the window hold the pixels under the n x n patch at index origin (x0, y0) of
    /// `level`; nothing to do when it holds them already. The caller keeps the patch within
    /// the level's padding (as [`Level::index`] requires). Panics if `n` exceeds the capacity.
    pub fn load(&mut self, level: &Level, x0: isize, y0: isize, n: usize) {
        assert!(
            n <= self.capacity,
            "patch of {n} in a window of {}",
            self.capacity
        );
        let key = (std::ptr::from_ref(level) as usize, x0, y0, n);
        if self.key == Some(key) {
            return;
        }
        let chunks = padded(n) / LANES;
        let cols = padded(n) + 1;
        for b in 0..=n {
            let src = level.slice(level.index(x0, y0 + b as isize), cols);
            for c in 0..chunks {
                let px = &src[c * LANES..c * LANES + LANES + 1];
                self.at[b * chunks + c] = f32x8::new(std::array::from_fn(|l| f32::from(px[l])));
                self.right[b * chunks + c] =
                    f32x8::new(std::array::from_fn(|l| f32::from(px[l + 1])));
            }
        }
        self.n = n;
        self.chunks = chunks;
        self.key = Some(key);
    }

    /// Bilinear samples of patch row `b`, columns `8 c .. 8 c + 8`, with weights
    /// `[w00, w01, w10, w11]` (top-left, top-right, bottom-left, bottom-right) splatted.
    #[inline]
    pub fn sample(&self, b: usize, c: usize, w: &[f32x8; 4]) -> f32x8 {
        let i = b * self.chunks + c;
        let j = i + self.chunks;
        w[0] * self.at[i] + w[1] * self.right[i] + w[2] * self.at[j] + w[3] * self.right[j]
    }

    /// Writes the n x n bilinear samples, row-major, into `out`.
    pub fn sample_all(&self, weights: [f32; 4], out: &mut [f32]) {
        let w = weights.map(f32x8::splat);
        let n = self.n;
        for (b, row) in out.chunks_exact_mut(n).take(n).enumerate() {
            for (c, dst) in row.chunks_mut(LANES).enumerate() {
                let v = self.sample(b, c, &w).to_array();
                for (d, v) in dst.iter_mut().zip(v) {
                    *d = v;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::track::pyramid::Pyramid;
    use proptest::prelude::*;

    fn noise(w: u32, h: u32) -> image::GrayImage {
        image::GrayImage::from_fn(w, h, |i, j| {
            let x = i.wrapping_mul(2_654_435_761) ^ j.wrapping_mul(40_503);
            image::Luma([(x.wrapping_mul(0x9E37_79B9) >> 24) as u8])
        })
    }

    proptest! {
        #[test]
        fn samples_equal_the_scalar_formula(x0 in -8isize..60, y0 in -8isize..20, n in 1usize..18,
                                            fx in 0.0f32..1.0, fy in 0.0f32..1.0) {
            let p = Pyramid::build(&noise(64, 32), 1, 28, 2, false);
            let level = &p.levels[0];
            let weights = [(1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy];
            let mut win = Window::new(17);
            win.load(level, x0, y0, n);
            let mut got = vec![0.0; n * n];
            win.sample_all(weights, &mut got);
            for b in 0..n {
                for a in 0..n {
                    let (i, j) = (x0 + a as isize, y0 + b as isize);
                    let want = weights[0] * level.at(i, j)
                        + weights[1] * level.at(i + 1, j)
                        + weights[2] * level.at(i, j + 1)
                        + weights[3] * level.at(i + 1, j + 1);
                    prop_assert_eq!(got[b * n + a].to_bits(), want.to_bits());
                }
            }
            // Loading the same patch again keeps it; another origin replaces it.
            win.load(level, x0, y0, n);
            let mut again = vec![0.0; n * n];
            win.sample_all(weights, &mut again);
            prop_assert_eq!(&again, &got);
            win.load(level, x0 + 1, y0, n);
            win.sample_all(weights, &mut again);
            let want = weights[0] * level.at(x0 + 1, y0)
                + weights[1] * level.at(x0 + 2, y0)
                + weights[2] * level.at(x0 + 1, y0 + 1)
                + weights[3] * level.at(x0 + 2, y0 + 1);
            prop_assert_eq!(again[0].to_bits(), want.to_bits());
        }
    }
}
