//! Procedural textures evaluated at a hit point: hashing, value noise, and box-filtered
//! patterns (lines, checkers, blocks, glyphs). Every pattern takes the footprint `fw` (metres
//! covered by one pixel or one laser sample) and fades detail finer than it, so frames do not
//! alias and the laser's intensity and the camera's brightness average the same reflectance.

/// A 32-bit hash of three lattice coordinates and a salt.
pub fn hash(a: i64, b: i64, c: i64, salt: u32) -> u32 {
    let mut h = (a as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (b as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (c as u64).wrapping_mul(0x1656_67B1_9E37_79F9)
        ^ u64::from(salt).wrapping_mul(0xD6E8_FEB8_6659_FD93);
    h ^= h >> 32;
    h = h.wrapping_mul(0xD6E8_FEB8_6659_FD93);
    h ^= h >> 29;
    h = h.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    h ^= h >> 32;
    h as u32
}

/// [`hash`] mapped to [0, 1].
pub fn hash01(a: i64, b: i64, c: i64, salt: u32) -> f32 {
    hash(a, b, c, salt) as f32 * (1.0 / u32::MAX as f32)
}

/// `x.floor()` as an integer, without the libm call that baseline x86-64 makes for `floor`.
#[inline]
pub fn floor_i(x: f64) -> i64 {
    let i = x as i64;
    if (i as f64) > x { i - 1 } else { i }
}

fn fade(t: f64) -> f64 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

/// The 32-bit finaliser of a lattice hash (a "lowbias32" mixer).
#[inline]
fn mix32(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb_352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846c_a68b);
    x ^ (x >> 16)
}

/// Value noise in [0, 1] with C2 (quintic) interpolation between lattice values. The lattice
/// hash xors per-axis products (computed once for both neighbours) before one mixing step:
/// this is the hottest texture function.
pub fn value_noise(p: [f64; 3], salt: u32) -> f32 {
    let i = [floor_i(p[0]), floor_i(p[1]), floor_i(p[2])];
    let f = [
        fade(p[0] - i[0] as f64) as f32,
        fade(p[1] - i[1] as f64) as f32,
        fade(p[2] - i[2] as f64) as f32,
    ];
    let salt = salt.wrapping_mul(0x9E37_79B9);
    let hx = [
        (i[0] as u32).wrapping_mul(0x8DA6_B343) ^ salt,
        (i[0] as u32).wrapping_add(1).wrapping_mul(0x8DA6_B343) ^ salt,
    ];
    let hy = [
        (i[1] as u32).wrapping_mul(0xD816_3841),
        (i[1] as u32).wrapping_add(1).wrapping_mul(0xD816_3841),
    ];
    let hz = [
        (i[2] as u32).wrapping_mul(0xCB1A_B31F),
        (i[2] as u32).wrapping_add(1).wrapping_mul(0xCB1A_B31F),
    ];
    let h = |x: usize, y: usize, z: usize| {
        mix32(hx[x] ^ hy[y] ^ hz[z]) as f32 * (1.0 / u32::MAX as f32)
    };
    let lerp = |a: f32, b: f32, t: f32| a + (b - a) * t;
    let x00 = lerp(h(0, 0, 0), h(1, 0, 0), f[0]);
    let x10 = lerp(h(0, 1, 0), h(1, 1, 0), f[0]);
    let x01 = lerp(h(0, 0, 1), h(1, 0, 1), f[0]);
    let x11 = lerp(h(0, 1, 1), h(1, 1, 1), f[0]);
    lerp(lerp(x00, x10, f[1]), lerp(x01, x11, f[1]), f[2])
}

/// Multi-scale noise in [0, 1]: `octaves` octaves from wavelength `base_m` down, each halving;
/// octaves finer than the footprint are replaced by their mean.
pub fn fbm(p: [f64; 3], base_m: f64, octaves: u32, fw: f64, salt: u32) -> f32 {
    let mut sum = 0.0f32;
    let mut norm = 0.0f32;
    let mut amp = 1.0f32;
    let mut freq = 1.0 / base_m;
    for o in 0..octaves {
        let s = (fw * freq) as f32;
        let keep = (1.5 - 2.0 * s).clamp(0.0, 1.0);
        let n = if keep > 0.0 {
            value_noise(
                [p[0] * freq, p[1] * freq, p[2] * freq],
                salt.wrapping_add(o * 7919),
            )
        } else {
            0.5
        };
        sum += amp * (0.5 + keep * (n - 0.5));
        norm += amp;
        amp *= 0.6;
        freq *= 2.0;
    }
    sum / norm
}

/// Fraction of the window [x - w/2, x + w/2] covered by lines of width `width` starting at
/// every multiple of `period` (an exact box filter of the pulse train).
pub fn filtered_lines(x: f64, period: f64, width: f64, w: f64) -> f32 {
    let g = |x: f64| {
        let k = floor_i(x / period) as f64;
        k * width + (x - k * period).min(width)
    };
    let w = w.max(1e-6);
    (((g(x + 0.5 * w) - g(x - 0.5 * w)) / w) as f32).clamp(0.0, 1.0)
}

/// Box-filtered checkerboard of unit squares in (x, y): the fraction of "odd" area in a window
/// of width `w` (in square units) — 0 or 1 when sharp, 0.5 when much finer than the window.
pub fn filtered_checker(x: f64, y: f64, w: f64) -> f32 {
    let a = filtered_lines(x, 2.0, 1.0, w);
    let b = filtered_lines(y, 2.0, 1.0, w);
    a + b - 2.0 * a * b
}

/// A 5 x 7 glyph grid ("text"): returns ink coverage in [0, 1] at (u, v) (in metres, v up) for
/// characters `char_m` high; `salt` picks the text.
pub fn glyphs(u: f64, v: f64, char_m: f64, fw: f64, salt: u32) -> f32 {
    // A character cell is 6 x 9 strokes: 5 x 7 ink area plus spacing.
    let stroke = char_m / 7.0;
    let su = floor_i(u / stroke);
    let sv = floor_i(v / stroke);
    let cu = su.div_euclid(6);
    let cv = sv.div_euclid(9);
    let (iu, iv) = (su.rem_euclid(6), sv.rem_euclid(9));
    let mean = 0.3;
    let keep = (1.5 - fw / stroke).clamp(0.0, 1.0) as f32;
    if keep <= 0.0 {
        return mean * 0.8;
    }
    // Words: some cells are spaces.
    let ink = if iu >= 5 || iv >= 7 || hash01(cu, cv, 0, salt ^ 0x51) < 0.18 {
        0.0
    } else {
        // Bias strokes toward verticals and horizontals, as in letters.
        let col = hash01(cu, cv, iu, salt) < 0.35;
        let row = hash01(cu, cv, 100 + iv, salt) < 0.3;
        let dot = hash01(cu * 64 + iu, cv * 64 + iv, 7, salt) < 0.2;
        if (col && (iu == 0 || iu == 4)) || (row && (iv == 0 || iv == 3 || iv == 6)) || dot {
            1.0
        } else {
            0.0
        }
    };
    mean * 0.8 + keep * (ink - mean * 0.8)
}

/// Stone-block masonry at surface coordinates (u, v) (v up): courses `course_m` high, blocks
/// about `block_m` long, staggered per course, with mortar joints `mortar_m` wide.
/// Returns (mortar coverage, block identifier, position inside the block in [0,1]²).
pub fn blocks(
    u: f64,
    v: f64,
    course_m: f64,
    block_m: f64,
    mortar_m: f64,
    fw: f64,
    salt: u32,
) -> (f32, (i64, i64), (f64, f64)) {
    let row = floor_i(v / course_m);
    let len = block_m * (0.75 + 0.5 * f64::from(hash01(row, 0, 1, salt)));
    let shift = len * f64::from(hash01(row, 0, 2, salt));
    let us = u + shift;
    let col = floor_i(us / len);
    let horiz = filtered_lines(v + 0.5 * mortar_m, course_m, mortar_m, fw);
    let vert = filtered_lines(us + 0.5 * mortar_m, len, mortar_m, fw);
    let mortar = horiz + vert - horiz * vert;
    let fu = us / len - col as f64;
    let fv = v / course_m - row as f64;
    (mortar, (row, col), (fu, fv))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn fast_floor_matches_floor(x in -1e6f64..1e6) {
            prop_assert_eq!(floor_i(x), x.floor() as i64);
            prop_assert_eq!(floor_i(x.floor()), x.floor() as i64);
        }

        #[test]
        fn filters_stay_in_range(x in -100.0f64..100.0, y in -100.0f64..100.0, w in 0.0f64..10.0) {
            let c = filtered_checker(x, y, w);
            prop_assert!((0.0..=1.0).contains(&c));
            let l = filtered_lines(x, 0.7, 0.05, w);
            prop_assert!((0.0..=1.0).contains(&l));
            let n = fbm([x, y, 0.3], 2.0, 5, w, 3);
            prop_assert!((0.0..=1.0).contains(&n));
        }
    }

    #[test]
    fn wide_filters_average_out() {
        // Far coarser than the pattern: the mean (checker 1/2, lines width/period).
        assert!((filtered_checker(0.3, 0.7, 200.0) - 0.5).abs() < 0.02);
        assert!((filtered_lines(1.234, 1.0, 0.1, 500.0) - 0.1).abs() < 0.01);
        // Sharp: exact values.
        assert_eq!(filtered_checker(0.5, 0.5, 1e-6), 0.0);
        assert_eq!(filtered_checker(1.5, 0.5, 1e-6), 1.0);
        assert_eq!(filtered_lines(0.05, 1.0, 0.1, 1e-6), 1.0);
        assert_eq!(filtered_lines(0.5, 1.0, 0.1, 1e-6), 0.0);
    }

    #[test]
    fn noise_is_uniform_enough() {
        // Lattice values spread over [0, 1] without a bias toward either end.
        let vals: Vec<f32> = (0..4000)
            .map(|k| {
                value_noise(
                    [
                        f64::from(k % 20),
                        f64::from(k / 20 % 20),
                        f64::from(k / 400),
                    ],
                    9,
                )
            })
            .collect();
        let mean = vals.iter().sum::<f32>() / vals.len() as f32;
        assert!((mean - 0.5).abs() < 0.03, "mean {mean}");
        assert!(vals.iter().any(|&v| v < 0.05) && vals.iter().any(|&v| v > 0.95));
    }

    #[test]
    fn noise_is_continuous_and_deterministic() {
        let a = value_noise([1.2, 3.4, 5.6], 1);
        assert_eq!(a, value_noise([1.2, 3.4, 5.6], 1));
        let b = value_noise([1.2 + 1e-7, 3.4, 5.6], 1);
        assert!((a - b).abs() < 1e-4);
    }
}
