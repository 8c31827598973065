//! A cloud seen from above, coloured by its signed distance to the reference (blue behind the
//! reference's surface, red in front, green on it) and light grey where it was not compared:
//! where the figures come from, and where an error sits, at a glance. The view is cropped to
//! the compared points (with a margin), since the far ground an aerial scan sees would
//! otherwise shrink them to a speck.

use crate::compare::surface::Exclusion;
use crate::error::{Error, Result};
use image::{ImageFormat, Rgb, RgbImage};
use std::io::Cursor;

/// Colour of a point that was not compared.
const NOT_COMPARED: [u8; 3] = [215, 215, 215];

/// Colours of a distance of 0, of +`scale_m` and beyond, of −`scale_m` and beyond.
const ON_SURFACE: [f64; 3] = [40.0, 170.0, 60.0];
const IN_FRONT: [f64; 3] = [220.0, 30.0, 30.0];
const BEHIND: [f64; 3] = [30.0, 60.0, 220.0];

/// The diverging colour of a signed distance, saturated at `scale_m`.
fn colour(d: f64, scale_m: f64) -> [u8; 3] {
    let t = (d / scale_m).clamp(-1.0, 1.0);
    let end = if t >= 0.0 { IN_FRONT } else { BEHIND };
    let a = t.abs();
    let mix = |k: usize| (ON_SURFACE[k] * (1.0 - a) + end[k] * a).round() as u8;
    [mix(0), mix(1), mix(2)]
}

/// Renders the points (x, y from above; higher points drawn last) into a PNG whose longer
/// side is `size_px`, with a colour bar from −`scale_m` to +`scale_m` along the bottom.
pub fn distance_map_png(
    points: &[[f64; 3]],
    outcomes: &[std::result::Result<f64, Exclusion>],
    scale_m: f64,
    size_px: u32,
) -> Result<Vec<u8>> {
    let size_px = size_px.clamp(64, 8192);
    let scale_m = if scale_m > 0.0 && scale_m.is_finite() {
        scale_m
    } else {
        0.01
    };
    let mut lo = [f64::INFINITY; 2];
    let mut hi = [f64::NEG_INFINITY; 2];
    let compared = points
        .iter()
        .zip(outcomes)
        .filter(|(_, o)| o.is_ok())
        .map(|(p, _)| p);
    let any_compared = outcomes.iter().any(|o| o.is_ok());
    let framed: Box<dyn Iterator<Item = &[f64; 3]>> = if any_compared {
        Box::new(compared)
    } else {
        Box::new(points.iter())
    };
    for p in framed {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    // A margin of a tenth of the view (at least a metre) shows the compared points' setting.
    let margin = (0.1 * (hi[0] - lo[0]).max(hi[1] - lo[1])).max(1.0);
    for k in 0..2 {
        lo[k] -= margin;
        hi[k] += margin;
    }
    let span = (hi[0] - lo[0]).max(hi[1] - lo[1]);
    let span = if span.is_finite() && span > 0.0 {
        span
    } else {
        1.0
    };
    let px = f64::from(size_px - 1) / span;
    let w = (((hi[0] - lo[0]).max(0.0) * px).ceil() as u32 + 1).clamp(64, size_px);
    let bar = 12;
    let map_h = (((hi[1] - lo[1]).max(0.0) * px).ceil() as u32 + 1).clamp(32, size_px);
    let h = map_h + bar + 4;
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let mut order: Vec<usize> = (0..points.len().min(outcomes.len())).collect();
    order.sort_by(|&a, &b| points[a][2].total_cmp(&points[b][2]));
    for i in order {
        let p = points[i];
        let x = ((p[0] - lo[0]) * px) as i64;
        let y = i64::from(map_h) - 1 - ((p[1] - lo[1]) * px) as i64;
        if !(0..i64::from(w)).contains(&x) || !(0..i64::from(map_h)).contains(&y) {
            continue;
        }
        match outcomes[i] {
            // Compared points as 2x2 dots, over the grey.
            Ok(d) => {
                let c = Rgb(colour(d, scale_m));
                for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    let (px, py) = (x as u32 + dx, y as u32 + dy);
                    if px < w && py < map_h {
                        img.put_pixel(px, py, c);
                    }
                }
            }
            Err(_) => img.put_pixel(x as u32, y as u32, Rgb(NOT_COMPARED)),
        }
    }
    for x in 0..w {
        let d = (f64::from(x) / f64::from(w - 1) * 2.0 - 1.0) * scale_m;
        for y in map_h + 4..h {
            img.put_pixel(x, y, Rgb(colour(d, scale_m)));
        }
    }
    let mut bytes = Vec::new();
    img.write_to(&mut Cursor::new(&mut bytes), ImageFormat::Png)
        .map_err(|e| Error::internal(format!("encoding the distance picture: {e}")))?;
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compared_points_take_their_colour_and_the_rest_grey() {
        let points: Vec<[f64; 3]> = (0..400)
            .map(|i| [f64::from(i % 20), f64::from(i / 20), 0.0])
            .collect();
        let outcomes: Vec<_> = (0..400)
            .map(|i| match i % 3 {
                0 => Ok(0.02),
                1 => Ok(-0.02),
                _ => Err(Exclusion::SparseReference),
            })
            .collect();
        let png = distance_map_png(&points, &outcomes, 0.01, 200).expect("png");
        let img = image::load_from_memory(&png).expect("decodes").into_rgb8();
        let seen: std::collections::HashSet<[u8; 3]> = img.pixels().map(|p| p.0).collect();
        assert!(seen.contains(&colour(1.0, 1.0)) && seen.contains(&colour(-1.0, 1.0)));
        assert!(seen.contains(&NOT_COMPARED));
        assert_eq!(colour(0.0, 1.0), [40, 170, 60]);
        assert_eq!(colour(5.0, 1.0), [220, 30, 30]);
    }
}
