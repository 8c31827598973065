//! The equirectangular panoramic camera (DESIGN §2): one ray per pixel centre through the
//! projection `lon = atan2(b.y, b.x)`, `lat = asin(b.z)`, `u = W(0.5 − lon/2π)`,
//! `v = H(0.5 − lat/π)`, shaded (reflectance × tint × (ambient + sun · cosine)), with Gaussian
//! sensor noise and sRGB encoding. A frame is rendered at the pose of its exposure midpoint
//! (no motion blur: exposures are a few milliseconds).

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
    // Bearings factor into a longitude part per column and a latitude part per row; both come
    // from the one projection of the pipeline.
    let lon: Vec<(f64, f64)> = (0..width)
        .map(|i| {
            let b = equirect_unproject(f64::from(i) + 0.5, 0.5 * h, w, h);
            let n = (b.x * b.x + b.y * b.y).sqrt();
            (b.x / n, b.y / n)
        })
        .collect();
    let lat: Vec<(f64, f64)> = (0..height)
        .map(|j| {
            let b = equirect_unproject(0.5 * w, f64::from(j) + 0.5, w, h);
            ((b.x * b.x + b.y * b.y).sqrt(), b.z)
        })
        .collect();
    let rot = t_scene_camera.rotation.to_rotation_matrix();
    let origin = t_scene_camera.translation.vector;
    let pixel_rad = std::f64::consts::TAU / w;
    let srgb = Srgb::new();
    let mut rng = stream(seed, Purpose::Frame, u64::from(index));
    let mut img = RgbImage::new(width, height);
    let buf: &mut [u8] = &mut img;
    for (j, &(cl, sl)) in lat.iter().enumerate() {
        let row = &mut buf[j * width as usize * 3..(j + 1) * width as usize * 3];
        for (i, &(cx, sx)) in lon.iter().enumerate() {
            let b = Vector3::new(cl * cx, cl * sx, sl);
            let dir = rot * b;
            let lin = match scene.cast(&origin, &dir, FAR_M) {
                Some(hit) => {
                    let cos = hit.normal.dot(&dir).abs();
                    let fw = (hit.t * pixel_rad / cos.max(0.2)).min(10.0);
                    let app = scene.appearance(&hit, fw);
                    let e = app.reflectance * scene.irradiance(&hit.normal) * GAIN;
                    [e * app.tint[0], e * app.tint[1], e * app.tint[2]]
                }
                None => scene.sky(&dir),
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
    fn jpeg_round_trips_size() {
        let img = RgbImage::from_fn(64, 32, |x, y| image::Rgb([x as u8 * 4, y as u8 * 8, 100]));
        let bytes = encode_jpeg(&img, 90).expect("encode");
        let back = image::load_from_memory(&bytes).expect("decode");
        assert_eq!((back.width(), back.height()), (64, 32));
    }
}
