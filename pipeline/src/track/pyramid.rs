//! Image pyramids of equirectangular panoramas, stored with a padded border that continues the
//! sphere: columns wrap (u and u + W are one direction) and rows past a pole continue on the
//! far side (row -1 - k at column i is row k at column i + W/2). Sampling near the seam or a
//! pole therefore needs no branches and sees the true neighbourhood.
//!
//! Coordinates follow DESIGN §2: pixel (i, j) has its centre at (i + 0.5, j + 0.5). Each level
//! halves the previous one with the [1 3 3 1]/8 binomial kernel, which is centred between two
//! fine pixels, so a coarse pixel centre lies exactly at twice its coordinates on the finer
//! level: `u_fine = 2 u_coarse` with no half-pixel shift (OpenCV's pyrDown, with centres at
//! integers, has one).

use rayon::prelude::*;

/// One level: `width` x `height` 8-bit grey pixels plus `margin` padded pixels on every side.
/// Eight bits, as OpenCV keeps them: level 0 is the camera's own data, coarse levels only seed
/// the finer ones, and a quarter of the memory traffic of f32 halves the pyramid's cost.
#[derive(Debug, Clone)]
pub struct Level {
    pub width: usize,
    pub height: usize,
    pub margin: usize,
    pub stride: usize,
    data: Vec<u8>,
}

impl Level {
    fn blank(width: usize, height: usize, margin: usize) -> Level {
        let stride = width + 2 * margin;
        Level {
            width,
            height,
            margin,
            stride,
            data: vec![0; stride * (height + 2 * margin)],
        }
    }

    /// Offset of the first padded element of row `j` (j may be negative, down to -margin).
    #[inline]
    fn row_offset(&self, j: isize) -> usize {
        (j + self.margin as isize) as usize * self.stride
    }

    /// Flat index of pixel (i, j), both possibly in the margin.
    #[inline]
    pub(crate) fn index(&self, i: isize, j: isize) -> usize {
        self.row_offset(j) + (i + self.margin as isize) as usize
    }

    /// `n` consecutive stored values from flat index `o`.
    #[inline]
    pub(crate) fn slice(&self, o: usize, n: usize) -> &[u8] {
        &self.data[o..o + n]
    }

    /// Pixel value at integer indices, `i` in [-margin, width + margin), `j` likewise.
    #[inline]
    pub fn at(&self, i: isize, j: isize) -> f32 {
        f32::from(self.data[self.row_offset(j) + (i + self.margin as isize) as usize])
    }

    /// Copies the spherical continuation into the margins: first rows past the poles (from
    /// the interior, half a turn round), then the wrapped columns of every row.
    fn fill_border(&mut self) {
        let (w, h, m) = (
            self.width as isize,
            self.height as isize,
            self.margin as isize,
        );
        let half = w / 2;
        for k in 0..m {
            // Row -1-k continues from row k (or the last row, for tiny images), half a turn on.
            let src_top = k.min(h - 1);
            let src_bottom = (h - 1 - k).max(0);
            for (dst, src) in [(-1 - k, src_top), (h + k, src_bottom)] {
                for i in 0..w {
                    let v = self.data[self.index((i + half).rem_euclid(w), src)];
                    let o = self.row_offset(dst) + (i + m) as usize;
                    self.data[o] = v;
                }
            }
        }
        for j in -m..h + m {
            let base = self.row_offset(j);
            for k in 0..m {
                // Left margin column -1-k is column w-1-k; right margin w+k is column k.
                let left = self.data[base + (m + w - 1 - k.min(w - 1)) as usize];
                let right = self.data[base + (m + k.min(w - 1)) as usize];
                self.data[base + (m - 1 - k) as usize] = left;
                self.data[base + (m + w + k) as usize] = right;
            }
        }
    }

    /// Bilinear sample at continuous (x, y) in pixel-index units (x = u - 0.5, y = v - 0.5).
    /// The caller keeps x within [-margin + 1, width + margin - 2] (the tracker reduces the
    /// patch centre modulo the width first); y is clamped to the padded rows.
    #[inline]
    pub fn sample_xy(&self, x: f32, y: f32) -> f32 {
        let lim = self.margin as f32 - 1.0;
        let y = y.clamp(-lim, self.height as f32 - 1.0 + lim - 1.0);
        let x0 = x.floor();
        let y0 = y.floor();
        let fx = x - x0;
        let fy = y - y0;
        let o = self.row_offset(y0 as isize) + (x0 as isize + self.margin as isize) as usize;
        let a = f32::from(self.data[o]);
        let b = f32::from(self.data[o + 1]);
        let c = f32::from(self.data[o + self.stride]);
        let d = f32::from(self.data[o + self.stride + 1]);
        let top = a + fx * (b - a);
        let bottom = c + fx * (d - c);
        top + fy * (bottom - top)
    }

    /// Bilinear sample at a DESIGN §2 position (u, v), wrapping u into [0, width).
    pub fn sample_uv(&self, u: f64, v: f64) -> f32 {
        let u = u.rem_euclid(self.width as f64);
        self.sample_xy((u - 0.5) as f32, (v - 0.5) as f32)
    }

    /// Level 0 straight from an 8-bit image.
    fn from_gray(image: &image::GrayImage, margin: usize, parallel: bool) -> Level {
        let (w, h) = (image.width() as usize, image.height() as usize);
        let mut level = Level::blank(w, h, margin);
        let stride = level.stride;
        let raw = image.as_raw();
        let start = margin * stride;
        let body = &mut level.data[start..start + h * stride];
        let fill = |(j, row): (usize, &mut [u8])| {
            row[margin..margin + w].copy_from_slice(&raw[j * w..(j + 1) * w]);
        };
        if parallel {
            body.par_chunks_mut(stride).enumerate().for_each(fill);
        } else {
            body.chunks_mut(stride).enumerate().for_each(fill);
        }
        level.fill_border();
        level
    }

    /// Halves the level with the [1 3 3 1]/8 kernel in both directions (separable: for each
    /// coarse row, a vertical pass over four fine rows, then a horizontal one). Requires an
    /// even width (the seam must stay exact); an odd height takes its last coarse row half
    /// from beyond the pole. Integer arithmetic, rounded to nearest.
    fn downsample(&self, margin: usize, parallel: bool) -> Level {
        let (w2, h2) = (self.width / 2, self.height.div_ceil(2));
        let mut out = Level::blank(w2, h2, margin);
        let stride = out.stride;
        // Fine columns -1 ..= 2 w2 feed coarse columns 0 .. w2.
        let span = 2 * w2 + 2;
        let row_of = |j: isize| {
            let o = self.row_offset(j) + self.margin - 1;
            &self.data[o..o + span]
        };
        let coarse_row = |scratch: &mut Vec<u16>, (j, row): (usize, &mut [u8])| {
            // Fine rows 2j-1, 2j, 2j+1, 2j+2 feed coarse row j.
            let j = 2 * j as isize;
            let (a, b, c, d) = (row_of(j - 1), row_of(j), row_of(j + 1), row_of(j + 2));
            scratch.clear();
            scratch.extend(a.iter().zip(b).zip(c).zip(d).map(|(((&a, &b), &c), &d)| {
                u16::from(a) + 3 * (u16::from(b) + u16::from(c)) + u16::from(d)
            }));
            for (dst, t) in row[margin..margin + w2]
                .iter_mut()
                .zip(scratch.windows(4).step_by(2))
            {
                let sum =
                    u32::from(t[0]) + 3 * (u32::from(t[1]) + u32::from(t[2])) + u32::from(t[3]);
                *dst = ((sum + 32) >> 6) as u8;
            }
        };
        let start = margin * stride;
        let body = &mut out.data[start..start + h2 * stride];
        if parallel {
            body.par_chunks_mut(stride)
                .enumerate()
                .for_each_init(|| Vec::with_capacity(span), coarse_row);
        } else {
            let mut scratch = Vec::with_capacity(span);
            body.chunks_mut(stride)
                .enumerate()
                .for_each(|item| coarse_row(&mut scratch, item));
        }
        out.fill_border();
        out
    }
}

/// A panorama's pyramid: level 0 is the full image; level l has coordinates `u / 2^l`.
#[derive(Debug, Clone)]
pub struct Pyramid {
    pub levels: Vec<Level>,
}

impl Pyramid {
    /// Builds up to `max_levels` levels (at least one), stopping early when a width turns odd
    /// or a level gets smaller than `min_size` pixels high. `margin` is the padding of every
    /// level and must exceed the tracking window's radius by 2.
    pub fn build(
        image: &image::GrayImage,
        max_levels: usize,
        margin: usize,
        min_size: usize,
        parallel: bool,
    ) -> Pyramid {
        let mut levels = vec![Level::from_gray(image, margin, parallel)];
        while levels.len() < max_levels.max(1) {
            let last = &levels[levels.len() - 1];
            if last.width % 2 != 0 || last.height.div_ceil(2) < min_size.max(2) {
                break;
            }
            let next = last.downsample(margin, parallel);
            levels.push(next);
        }
        Pyramid { levels }
    }

    /// Width of level 0.
    pub fn width(&self) -> usize {
        self.levels[0].width
    }

    /// Height of level 0.
    pub fn height(&self) -> usize {
        self.levels[0].height
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn noise_image(w: u32, h: u32, seed: u32) -> image::GrayImage {
        image::GrayImage::from_fn(w, h, |i, j| {
            let x = i.wrapping_mul(2_654_435_761) ^ j.wrapping_mul(40_503) ^ seed;
            image::Luma([(x.wrapping_mul(0x9E37_79B9) >> 24) as u8])
        })
    }

    #[test]
    fn border_continues_the_sphere() {
        let img = noise_image(16, 8, 3);
        let p = Pyramid::build(&img, 1, 4, 2, false);
        let l = &p.levels[0];
        for j in 0..8isize {
            assert_eq!(l.at(-1, j), l.at(15, j));
            assert_eq!(l.at(16, j), l.at(0, j));
        }
        // Row -1 at column 2 is row 0 half a turn round (column 10).
        assert_eq!(l.at(2, -1), l.at(10, 0));
        assert_eq!(l.at(3, 8), l.at(11, 7));
    }

    #[test]
    fn coarse_centres_sit_at_half_coordinates() {
        // A linear ramp in v is kept exactly by the centred kernel: the coarse value at
        // v_c equals the fine value at 2 v_c.
        let img = image::GrayImage::from_fn(64, 32, |_, j| image::Luma([(j * 4 + 10) as u8]));
        let p = Pyramid::build(&img, 3, 4, 2, false);
        let (fine, coarse) = (&p.levels[0], &p.levels[1]);
        for v in [4.0, 7.25, 11.5] {
            let a = coarse.sample_uv(10.0, v);
            let b = fine.sample_uv(20.0, 2.0 * v);
            assert!((a - b).abs() < 1e-3, "v={v}: {a} vs {b}");
        }
        assert_eq!(p.levels.len(), 3);
        assert_eq!((p.levels[2].width, p.levels[2].height), (16, 8));
    }

    #[test]
    fn stops_at_odd_width() {
        let img = noise_image(6 * 4 * 2, 24, 1);
        let p = Pyramid::build(&img, 6, 4, 2, false);
        // 48 -> 24 -> 12 -> 6 -> 3 (odd: no further level).
        assert_eq!(
            p.levels.iter().map(|l| l.width).collect::<Vec<_>>(),
            [48, 24, 12, 6, 3]
        );
    }

    #[test]
    fn parallel_build_matches_serial() {
        let img = noise_image(128, 64, 9);
        let a = Pyramid::build(&img, 4, 6, 2, false);
        let b = Pyramid::build(&img, 4, 6, 2, true);
        for (x, y) in a.levels.iter().zip(&b.levels) {
            assert_eq!(x.data, y.data);
        }
    }

    proptest! {
        #[test]
        fn sampling_wraps_columns(u in 0.0f64..64.0, v in 0.5f64..31.5, turns in -2i32..3) {
            let img = noise_image(64, 32, 5);
            let p = Pyramid::build(&img, 2, 4, 2, false);
            for l in &p.levels {
                let s = (l.width as f64) / 64.0;
                let a = l.sample_uv(u * s, v * s);
                let b = l.sample_uv((u + 64.0 * f64::from(turns)) * s, v * s);
                prop_assert!((a - b).abs() < 1e-3);
            }
        }

        #[test]
        fn sampling_at_centres_returns_pixels(i in 0u32..64, j in 0u32..32) {
            let img = noise_image(64, 32, 7);
            let p = Pyramid::build(&img, 1, 4, 2, false);
            let s = p.levels[0].sample_uv(f64::from(i) + 0.5, f64::from(j) + 0.5);
            prop_assert_eq!(s, f32::from(img.get_pixel(i, j).0[0]));
        }
    }
}
