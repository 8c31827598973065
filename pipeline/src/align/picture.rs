//! A top view of aligned scans, each in its own colour, so a person sees at a glance whether
//! they line up (walls doubled or smeared mean they do not).

use crate::error::{Error, Result};
use image::{ImageFormat, Rgb, RgbImage};
use std::io::Cursor;

/// Distinct colours for up to eight sources (then they repeat).
const PALETTE: [[u8; 3]; 8] = [
    [230, 25, 75],
    [60, 180, 75],
    [0, 130, 200],
    [245, 130, 48],
    [145, 30, 180],
    [70, 240, 240],
    [240, 50, 230],
    [210, 245, 60],
];

/// Renders the clouds (all in one frame) seen from above (+z) into a PNG whose longer side is
/// `size_px`, coloured by source; later sources are drawn over earlier ones.
pub fn top_view_png(clouds: &[&[[f64; 3]]], size_px: u32) -> Result<Vec<u8>> {
    let size_px = size_px.clamp(16, 8192);
    let mut lo = [f64::INFINITY; 2];
    let mut hi = [f64::NEG_INFINITY; 2];
    for p in clouds.iter().flat_map(|c| c.iter()) {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let span = (hi[0] - lo[0]).max(hi[1] - lo[1]);
    let (w, h) = if span.is_finite() && span > 0.0 {
        let sx = ((hi[0] - lo[0]) / span * f64::from(size_px))
            .ceil()
            .max(1.0) as u32;
        let sy = ((hi[1] - lo[1]) / span * f64::from(size_px))
            .ceil()
            .max(1.0) as u32;
        (sx.max(16), sy.max(16))
    } else {
        (size_px, size_px)
    };
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let scale = if span > 0.0 {
        f64::from(size_px - 1) / span
    } else {
        1.0
    };
    for (k, cloud) in clouds.iter().enumerate() {
        let c = Rgb(PALETTE[k % PALETTE.len()]);
        for p in cloud.iter() {
            let x = ((p[0] - lo[0]) * scale) as i64;
            let y = i64::from(h) - 1 - ((p[1] - lo[1]) * scale) as i64;
            if (0..i64::from(w)).contains(&x) && (0..i64::from(h)).contains(&y) {
                img.put_pixel(x as u32, y as u32, c);
            }
        }
    }
    let mut bytes = Vec::new();
    img.write_to(&mut Cursor::new(&mut bytes), ImageFormat::Png)
        .map_err(|e| Error::internal(format!("encoding the top view: {e}")))?;
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_each_source_in_its_colour() {
        let a = [[0.0, 0.0, 0.0], [10.0, 5.0, 1.0]];
        let b = [[5.0, 2.5, 0.0]];
        let png = top_view_png(&[&a, &b], 64).expect("encodes");
        let img = image::load_from_memory(&png).expect("decodes").to_rgb8();
        assert_eq!(img.width(), 64);
        assert_eq!(img.get_pixel(0, img.height() - 1).0, PALETTE[0]);
        let has_b = img.pixels().any(|p| p.0 == PALETTE[1]);
        assert!(has_b);
        assert!(top_view_png(&[], 64).is_ok());
    }
}
