//! The equirectangular panoramic camera (DESIGN §2): rays through the projection
//! `lon = atan2(b.y, b.x)`, `lat = asin(b.z)`, `u = W(0.5 − lon/2π)`, `v = H(0.5 − lat/π)`,
//! shaded (reflectance × tint × (ambient + sun · cosine)), with Gaussian sensor noise and sRGB
//! encoding. A frame is rendered at the pose of its exposure midpoint (no motion blur:
//! exposures are a few milliseconds).
//!
//! Rows away from the equator are rendered at the angular pitch the sphere needs rather than
//! one ray per pixel: the projection stretches a row at latitude φ by 1/cos φ, so beyond ±30°
//! a row gets `ceil(W · cos φ)` rays (as many per radian as the equator's pixels) and its
//! pixels are interpolated between them, as a stitched multi-camera panorama (the paper's
//! Ladybug) is resampled from its lenses. Rows within ±30° keep one ray per pixel.
//! Noise is added per output pixel.

use crate::rng::{Purpose, stream};
use crate::scene::Scene;
use flyscan_pipeline::geometry::equirect_unproject;
use image::RgbImage;
use nalgebra::{Isometry3, Vector3};
use rand::Rng;
use rand_distr::StandardNormal;

/// Standard deviation of the sensor noise, in 8-bit steps.
pub const SENSOR_NOISE_DN: f32 = 2.0;
/// Exposure gain from radiance to the sensor's linear scale.
const GAIN: f32 = 1.15;
/// Farthest visible surface, metres.
const FAR_M: f64 = 2000.0;

/// Lookup from linear [0, 1] (in 1/LUT_STEPS steps) to sRGB in 8-bit units.
struct Srgb {
    lut: Vec<f32>,
}

const LUT_STEPS: usize = 4096;

impl Srgb {
    fn new() -> Self {
        let lut = (0..=LUT_STEPS)
            .map(|k| {
                let l = k as f32 / LUT_STEPS as f32;
                let s = if l <= 0.003_130_8 {
                    12.92 * l
                } else {
                    1.055 * l.powf(1.0 / 2.4) - 0.055
                };
                255.0 * s
            })
            .collect();
        Srgb { lut }
    }

    fn encode(&self, l: f32) -> f32 {
        let x = l.clamp(0.0, 1.0) * LUT_STEPS as f32;
        let i = (x as usize).min(LUT_STEPS - 1);
        let f = x - i as f32;
        self.lut[i] + (self.lut[i + 1] - self.lut[i]) * f
    }
}

/// Rows whose latitude's cosine is at least this (within ±30°) are rendered pixel by pixel.
const EXACT_ROW_COS: f64 = 0.866_025_403_784_438_6;
/// Fewest rays of a row (the rows at the poles).
const MIN_ROW_RAYS: usize = 8;

/// Number of rays rendered for a row of `width` pixels whose latitude has cosine `cos_lat`:
/// every pixel within ±30°, beyond that the equator's angular pitch.
fn row_rays(width: usize, cos_lat: f64) -> usize {
    if cos_lat >= EXACT_ROW_COS {
        return width;
    }
    ((width as f64 * cos_lat).ceil() as usize).clamp(MIN_ROW_RAYS.min(width), width)
}

/// Renders frame `index` (its noise stream) of `width x height` from camera pose
/// `t_scene_camera`.
pub fn render(
    scene: &Scene,
    t_scene_camera: &Isometry3<f64>,
    width: u32,
    height: u32,
    seed: u64,
    index: u32,
) -> RgbImage {
    let (w, h) = (f64::from(width), f64::from(height));
    let wu = width as usize;
    // Bearings factor into a longitude part per ray and a latitude part per row; both come
    // from the one projection of the pipeline. Rows with the same ray count share longitudes.
    let lat: Vec<(f64, f64)> = (0..height)
        .map(|j| {
            let b = equirect_unproject(0.5 * w, f64::from(j) + 0.5, w, h);
            ((b.x * b.x + b.y * b.y).sqrt(), b.z)
        })
        .collect();
    let mut lon_by_rays: std::collections::BTreeMap<usize, Vec<(f64, f64)>> = Default::default();
    for &(cl, _) in &lat {
        let n = row_rays(wu, cl);
        lon_by_rays.entry(n).or_insert_with(|| {
            (0..n)
                .map(|k| {
                    // Ray k sits at the centre of its 1/n of the row.
                    let u = (k as f64 + 0.5) * w / n as f64;
                    let b = equirect_unproject(u, 0.5 * h, w, h);
                    let r = (b.x * b.x + b.y * b.y).sqrt();
                    (b.x / r, b.y / r)
                })
                .collect()
        });
    }
    let rot = t_scene_camera.rotation.to_rotation_matrix();
    let origin = t_scene_camera.translation.vector;
    let pixel_rad = std::f64::consts::TAU / w;
    let srgb = Srgb::new();
    let mut rng = stream(seed, Purpose::Frame, u64::from(index));
    let mut img = RgbImage::new(width, height);
    let buf: &mut [u8] = &mut img;
    let mut samples: Vec<[f32; 3]> = Vec::with_capacity(wu);
    for (j, &(cl, sl)) in lat.iter().enumerate() {
        let lon = &lon_by_rays[&row_rays(wu, cl)];
        samples.clear();
        samples.extend(lon.iter().map(|&(cx, sx)| {
            let dir = rot * Vector3::new(cl * cx, cl * sx, sl);
            match scene.cast_view(&origin, &dir, FAR_M) {
                Some(hit) => {
                    let cos = hit.normal.dot(&dir).abs();
                    let fw = (hit.t * pixel_rad / cos.max(0.2)).min(10.0);
                    let app = scene.appearance(&hit, fw);
                    let e = app.reflectance * scene.irradiance(&hit.normal) * GAIN;
                    [e * app.tint[0], e * app.tint[1], e * app.tint[2]]
                }
                None => scene.sky(&dir),
            }
        }));
        let n = samples.len();
        let row = &mut buf[j * wu * 3..(j + 1) * wu * 3];
        for i in 0..wu {
            let lin = if n == wu {
                samples[i]
            } else {
                // Pixel centre i + 0.5 in ray units, around the row (it wraps at the seam).
                let s = (i as f64 + 0.5) * n as f64 / w - 0.5;
                let k = s.floor();
                let f = (s - k) as f32;
                let a = samples[(k as i64).rem_euclid(n as i64) as usize];
                let b = samples[(k as i64 + 1).rem_euclid(n as i64) as usize];
                [0, 1, 2].map(|c| a[c] + (b[c] - a[c]) * f)
            };
            for k in 0..3 {
                let noise: f32 = rng.sample(StandardNormal);
                let v = srgb.encode(lin[k]) + SENSOR_NOISE_DN * noise;
                // Round half up without libm's roundf (the value is clamped to [0, 255] first).
                row[3 * i + k] = (v.clamp(0.0, 255.0) + 0.5) as u8;
            }
        }
    }
    img
}

/// Encodes an RGB image as JPEG at `quality`.
pub fn encode_jpeg(img: &RgbImage, quality: u8) -> Result<Vec<u8>, String> {
    let (w, h) = img.dimensions();
    let (w16, h16) = (
        u16::try_from(w).map_err(|_| format!("width {w} too large for JPEG"))?,
        u16::try_from(h).map_err(|_| format!("height {h} too large for JPEG"))?,
    );
    let mut out = Vec::with_capacity((w * h / 4) as usize);
    let enc = jpeg_encoder::Encoder::new(&mut out, quality);
    enc.encode(img.as_raw(), w16, h16, jpeg_encoder::ColorType::Rgb)
        .map_err(|e| e.to_string())?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn srgb_lut_matches_formula() {
        let s = Srgb::new();
        assert!(s.encode(0.0).abs() < 1e-6);
        assert!((s.encode(1.0) - 255.0).abs() < 1e-3);
        let l = 0.2f32;
        let exact = 255.0 * (1.055 * l.powf(1.0 / 2.4) - 0.055);
        assert!((s.encode(l) - exact).abs() < 0.05);
    }

    #[test]
    fn rows_keep_the_equator_pitch() {
        // Within ±30° every pixel is a ray; beyond, no fewer rays per radian than the equator.
        assert_eq!(row_rays(1024, 1.0), 1024);
        assert_eq!(row_rays(1024, 29.9f64.to_radians().cos()), 1024);
        for deg in [45.0f64, 60.0, 80.0, 89.9] {
            let c = deg.to_radians().cos();
            let n = row_rays(1024, c);
            assert!(n < 1024 && n as f64 >= 1024.0 * c, "{deg}: {n}");
        }
        assert_eq!(row_rays(1024, 0.0), MIN_ROW_RAYS);
    }

    #[test]
    fn jpeg_round_trips_size() {
        let img = RgbImage::from_fn(64, 32, |x, y| image::Rgb([x as u8 * 4, y as u8 * 8, 100]));
        let bytes = encode_jpeg(&img, 90).expect("encode");
        let back = image::load_from_memory(&bytes).expect("decode");
        assert_eq!((back.width(), back.height()), (64, 32));
    }
}
