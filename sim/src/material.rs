//! Surface materials: one reflectance function per surface, evaluated at the hit point with the
//! footprint of the sample. The same reflectance drives the camera (times a colour tint and
//! the lighting) and the laser (times the incidence cosine), so the intensity panorama and the
//! frames share their structure.

use crate::texture::{
    blocks, fbm, filtered_checker, filtered_lines, floor_i, glyphs, hash01, value_noise,
};
use nalgebra::Vector3;

/// A surface's look. Every variant carries multi-scale noise so that no large area is blank.
#[derive(Debug, Clone, PartialEq)]
pub enum Material {
    /// Masonry: staggered blocks with mortar joints, per-block shade, weathering, and carved
    /// motifs (rings, lattices) on a fraction of the blocks.
    Stone {
        course_m: f64,
        block_m: f64,
        mortar_m: f64,
        albedo: f32,
        variation: f32,
        carve_prob: f32,
        tint: [f32; 3],
        salt: u32,
    },
    /// The temple grounds: flagstones inside `court_half_m` of the origin, earth and grass
    /// outside.
    Ground { court_half_m: f64 },
    /// A checkerboard target whose square corners lie at `origin + k * square_m` in the board's
    /// plane; a white margin surrounds `cols x rows` squares.
    Checker {
        square_m: f64,
        origin: [f64; 3],
        cols: u32,
        rows: u32,
    },
    /// A sign board: dark text on a light background with a dark border.
    Sign { char_m: f64, salt: u32 },
    /// A concrete floor with joints every `joint_m`, stains and painted lane lines.
    Concrete { joint_m: f64, salt: u32 },
    /// Painted metal: panels with seams, bolts, labels and hazard stripes near the floor.
    Painted {
        color: [f32; 3],
        panel_m: [f64; 2],
        salt: u32,
    },
}

/// What a surface looks like at one point: reflectance in [0, 1] and a colour tint of mean ~1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Appearance {
    pub reflectance: f32,
    pub tint: [f32; 3],
}

/// Surface coordinates (u, v) of a point on a surface with normal `n`: the two world axes
/// across the dominant normal axis, v vertical on walls.
pub fn surface_uv(p: &Vector3<f64>, n: &Vector3<f64>) -> (f64, f64) {
    let (ax, ay, az) = (n.x.abs(), n.y.abs(), n.z.abs());
    if az >= ax && az >= ay {
        (p.x, p.y)
    } else if ax >= ay {
        (p.y, p.z)
    } else {
        (p.x, p.z)
    }
}

/// Stretches a noise value of mean ½ into a factor of mean 1: `1 + k (n − ½)`, kept positive.
fn contrast(n: f32, k: f32) -> f32 {
    (1.0 + k * (n - 0.5)).clamp(0.2, 2.0)
}

fn mix(a: f32, b: f32, t: f32) -> f32 {
    a + (b - a) * t
}

fn brightness_of(c: [f32; 3]) -> (f32, [f32; 3]) {
    let m = (c[0] + c[1] + c[2]) / 3.0;
    if m <= 1e-6 {
        (0.0, [1.0; 3])
    } else {
        (m, [c[0] / m, c[1] / m, c[2] / m])
    }
}

impl Material {
    /// Reflectance and tint at `p` (normal `n`) for a sample covering `fw` metres.
    pub fn appearance(&self, p: &Vector3<f64>, n: &Vector3<f64>, fw: f64) -> Appearance {
        let pa = [p.x, p.y, p.z];
        let (u, v) = surface_uv(p, n);
        match *self {
            Material::Stone {
                course_m,
                block_m,
                mortar_m,
                albedo,
                variation,
                carve_prob,
                tint,
                salt,
            } => {
                let r = stone(
                    u, v, pa, fw, course_m, block_m, mortar_m, albedo, variation, carve_prob, salt,
                );
                Appearance {
                    reflectance: r,
                    tint,
                }
            }
            Material::Ground { court_half_m } => {
                let inside = p.x.abs() < court_half_m && p.y.abs() < court_half_m;
                if inside {
                    let r = stone(u, v, pa, fw, 0.9, 1.1, 0.03, 0.42, 0.45, 0.03, 77);
                    Appearance {
                        reflectance: r,
                        tint: [1.08, 1.0, 0.9],
                    }
                } else {
                    // Earth with grass patches at several scales, and scattered stones.
                    let g = fbm(pa, 9.0, 6, fw, 11);
                    let grass = ((g - 0.45) * 5.0).clamp(0.0, 1.0);
                    let fine = contrast(fbm(pa, 0.6, 4, fw, 12), 3.0) * 0.5;
                    let earth = [0.42, 0.34, 0.26];
                    let green = [0.2, 0.32, 0.12];
                    let mut c = [0.0f32; 3];
                    for k in 0..3 {
                        c[k] = mix(earth[k], green[k], grass) * 2.0 * fine;
                    }
                    let (r, tint) = brightness_of(c);
                    Appearance {
                        reflectance: r.clamp(0.02, 1.0),
                        tint,
                    }
                }
            }
            Material::Checker {
                square_m,
                origin,
                cols,
                rows,
            } => {
                let (u0, v0) = surface_uv(&Vector3::new(origin[0], origin[1], origin[2]), n);
                let (x, y) = ((u - u0) / square_m, (v - v0) / square_m);
                let inside = x >= 0.0 && y >= 0.0 && x < f64::from(cols) && y < f64::from(rows);
                let r = if inside {
                    let c = filtered_checker(x, y, fw / square_m);
                    mix(0.85, 0.05, c)
                } else {
                    0.85
                };
                Appearance {
                    reflectance: r,
                    tint: [1.0; 3],
                }
            }
            Material::Sign { char_m, salt } => {
                let ink = glyphs(u, v, char_m, fw, salt);
                let border = filtered_lines(u, char_m * 6.0 * 7.0, char_m * 0.6, fw)
                    .max(filtered_lines(v, char_m * 1.3 * 5.0, char_m * 0.4, fw));
                let paper = 0.8 + 0.1 * fbm(pa, 0.5, 3, fw, salt);
                let r = mix(paper, 0.08, ink.max(border));
                let hue = hash01(i64::from(salt), 0, 0, 5);
                let tint = if hue < 0.3 {
                    [1.2, 0.9, 0.9]
                } else if hue < 0.6 {
                    [0.95, 1.0, 1.1]
                } else {
                    [1.05, 1.05, 0.9]
                };
                Appearance {
                    reflectance: r,
                    tint,
                }
            }
            Material::Concrete { joint_m, salt } => {
                let stains = fbm(pa, 6.0, 6, fw, salt);
                let grain = fbm(pa, 0.3, 3, fw, salt + 1);
                let joints = filtered_lines(u + 0.005, joint_m, 0.012, fw).max(filtered_lines(
                    v + 0.005,
                    joint_m,
                    0.012,
                    fw,
                ));
                let mut r = 0.4 * contrast(stains, 4.0) * contrast(grain, 2.0);
                r = mix(r, 0.1, joints);
                // Painted lanes along x at y = ±3 m and a hazard band at y = ±4 m.
                let lane = filtered_lines(p.y + 3.06, 6.0, 0.12, fw);
                let hazard_zone = filtered_lines(p.y + 4.3, 8.6, 0.6, fw);
                let stripes = filtered_lines(p.x + p.y, 0.6, 0.3, fw * 1.4);
                let mut tint = [1.0, 1.0, 1.0];
                let paint = lane.max(hazard_zone * stripes);
                if paint > 0.0 {
                    r = mix(r, 0.75, paint);
                    tint = [
                        mix(1.0, 1.35, paint),
                        mix(1.0, 1.15, paint),
                        mix(1.0, 0.5, paint),
                    ];
                }
                // Stencilled floor text in a few joint cells.
                let cell = (floor_i(u / joint_m), floor_i(v / joint_m));
                if hash01(cell.0, cell.1, 3, salt) < 0.2 {
                    let ink = glyphs(u - 0.5, v - 0.5, 0.35, fw, salt ^ cell.0 as u32);
                    let fu = u / joint_m - cell.0 as f64;
                    let fv = v / joint_m - cell.1 as f64;
                    if (0.1..0.9).contains(&fu) && (0.3..0.45).contains(&fv) {
                        r = mix(r, 0.8, ink);
                    }
                }
                Appearance {
                    reflectance: r.clamp(0.0, 1.0),
                    tint,
                }
            }
            Material::Painted {
                color,
                panel_m,
                salt,
            } => painted(u, v, p, pa, fw, color, panel_m, salt),
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn stone(
    u: f64,
    v: f64,
    pa: [f64; 3],
    fw: f64,
    course_m: f64,
    block_m: f64,
    mortar_m: f64,
    albedo: f32,
    variation: f32,
    carve_prob: f32,
    salt: u32,
) -> f32 {
    let (mortar, (row, col), (fu, fv)) = blocks(u, v, course_m, block_m, mortar_m, fw, salt);
    let shade = 1.0 + variation * (2.0 * hash01(row, col, 3, salt) - 1.0);
    // Weathering at several scales, and patches of a darker or lighter stone (repairs).
    let weather = contrast(fbm(pa, 6.0, 6, fw, salt + 1), 4.0);
    let patch = value_noise([pa[0] / 3.0, pa[1] / 3.0, pa[2] / 3.0], salt + 2);
    let zone = ((patch - 0.4) * 5.0).clamp(0.0, 1.0);
    let mut r = albedo * shade * weather * mix(0.65, 1.3, zone);
    let h = hash01(row, col, 4, salt);
    if h < carve_prob {
        // A carved motif: dark grooves of rings or a lattice, inside a margin.
        let len_u = block_m;
        let (du, dv) = ((fu - 0.5) * len_u, (fv - 0.5) * course_m);
        let groove = if h < 0.5 * carve_prob {
            let rr = (du * du + dv * dv).sqrt();
            filtered_lines(rr, course_m * 0.18, course_m * 0.06, fw)
        } else {
            filtered_lines(du + dv, course_m * 0.25, course_m * 0.08, fw).max(filtered_lines(
                du - dv,
                course_m * 0.25,
                course_m * 0.08,
                fw,
            ))
        };
        let inside = (0.12..0.88).contains(&fu) && (0.15..0.85).contains(&fv);
        if inside {
            r = mix(r, r * 0.35, groove);
        }
    }
    mix(r, 0.16, mortar).clamp(0.0, 1.0)
}

#[allow(clippy::too_many_arguments)]
fn painted(
    u: f64,
    v: f64,
    p: &Vector3<f64>,
    pa: [f64; 3],
    fw: f64,
    color: [f32; 3],
    panel_m: [f64; 2],
    salt: u32,
) -> Appearance {
    let (pw, ph) = (panel_m[0], panel_m[1]);
    let seams =
        filtered_lines(u + 0.006, pw, 0.012, fw).max(filtered_lines(v + 0.006, ph, 0.012, fw));
    let pu = floor_i(u / pw);
    let pv = floor_i(v / ph);
    let fu = u / pw - pu as f64;
    let fv = v / ph - pv as f64;
    let grime = contrast(fbm(pa, 3.0, 5, fw, salt), 3.0);
    let (base, tint) = brightness_of(color);
    let mut r = base * grime * (0.8 + 0.4 * hash01(pu, pv, 1, salt));
    // Bolts near panel corners.
    let bu = (fu * pw).min((1.0 - fu) * pw);
    let bv = (fv * ph).min((1.0 - fv) * ph);
    let bolt_d = ((bu - 0.05).powi(2) + (bv - 0.05).powi(2)).sqrt();
    if bolt_d < 0.02 && fw < 0.02 {
        r *= 0.4;
    }
    // Labels on some panels.
    let lh = hash01(pu, pv, 2, salt);
    if lh < 0.35 && (0.15..0.85).contains(&fu) && (0.55..0.8).contains(&fv) {
        let ink = glyphs(
            u,
            v,
            (ph * 0.05).clamp(0.04, 0.2),
            fw,
            salt ^ (pu as u32) ^ 0x77,
        );
        r = mix(0.85, 0.08, ink);
    } else if lh > 0.85 && (0.3..0.7).contains(&fu) && (0.2..0.5).contains(&fv) {
        // A warning square with a checker corner mark.
        let c = filtered_checker(u / (pw * 0.1), v / (pw * 0.1), fw / (pw * 0.1));
        r = mix(0.8, 0.06, c);
    }
    // Hazard stripes near the floor.
    if p.z < 0.35 {
        let s = filtered_lines(u + v, 0.3, 0.15, fw * 1.4);
        r = mix(0.7, 0.06, s);
    }
    Appearance {
        reflectance: mix(r, 0.05, seams).clamp(0.0, 1.0),
        tint,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_material_stays_in_range_and_varies() {
        let mats = [
            Material::Stone {
                course_m: 0.45,
                block_m: 1.0,
                mortar_m: 0.03,
                albedo: 0.55,
                variation: 0.3,
                carve_prob: 0.3,
                tint: [1.1, 1.0, 0.9],
                salt: 1,
            },
            Material::Ground { court_half_m: 5.0 },
            Material::Checker {
                square_m: 0.4,
                origin: [0.0; 3],
                cols: 4,
                rows: 4,
            },
            Material::Sign {
                char_m: 0.1,
                salt: 3,
            },
            Material::Concrete {
                joint_m: 4.0,
                salt: 4,
            },
            Material::Painted {
                color: [0.3, 0.5, 0.3],
                panel_m: [1.0, 2.0],
                salt: 5,
            },
        ];
        let n = Vector3::new(1.0, 0.0, 0.0);
        for m in &mats {
            let mut lo = f32::INFINITY;
            let mut hi = f32::NEG_INFINITY;
            for i in 0..400 {
                let p = Vector3::new(0.0, f64::from(i) * 0.0137, f64::from(i % 20) * 0.05 + 0.4);
                let a = m.appearance(&p, &n, 0.005);
                assert!((0.0..=1.0).contains(&a.reflectance), "{m:?}");
                lo = lo.min(a.reflectance);
                hi = hi.max(a.reflectance);
            }
            assert!(hi - lo > 0.1, "{m:?} is blank: {lo}..{hi}");
        }
    }
}
