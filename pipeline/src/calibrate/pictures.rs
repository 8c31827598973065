//! Pictures of a calibration, for people to judge it: the matches drawn on both images, and
//! the laser points drawn over the camera image with the estimated extrinsic.

use super::pinhole::Camera;
use super::views::Plane;
use super::{Calibration, MatchPicture};
use crate::error::{Error, Result};
use crate::pose::{self, Pose};
use crate::scan::Scan;
use image::{Rgb, RgbImage};
use nalgebra::Point3;
use std::path::Path;

fn gray_rgb(p: &Plane) -> RgbImage {
    let g = p.to_gray(0.0, 1.0);
    RgbImage::from_fn(g.width(), g.height(), |i, j| {
        let v = g.get_pixel(i, j)[0];
        Rgb([v, v, v])
    })
}

fn resize_to_width(img: &RgbImage, width: u32) -> (RgbImage, f64) {
    let s = f64::from(width) / f64::from(img.width().max(1));
    let h = ((f64::from(img.height()) * s).round() as u32).max(1);
    (
        image::imageops::resize(img, width, h, image::imageops::FilterType::Triangle),
        s,
    )
}

fn line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), c: Rgb<u8>) {
    let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
    for k in 0..=n {
        let t = k as f64 / n as f64;
        let (x, y) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
        if x >= 0.0 && y >= 0.0 && (x as u32) < img.width() && (y as u32) < img.height() {
            img.put_pixel(x as u32, y as u32, c);
        }
    }
}

fn dot(img: &mut RgbImage, x: f64, y: f64, r: i64, c: Rgb<u8>) {
    for dy in -r..=r {
        for dx in -r..=r {
            let (px, py) = (x.floor() as i64 + dx, y.floor() as i64 + dy);
            if px >= 0 && py >= 0 && (px as u32) < img.width() && (py as u32) < img.height() {
                img.put_pixel(px as u32, py as u32, c);
            }
        }
    }
}

/// The reflectance panorama above the camera image, each match a line between them (green
/// inliers, red rejected).
pub fn matches_picture(
    reflectance: &Plane,
    camera_image: &Plane,
    matches: &[MatchPicture],
) -> RgbImage {
    let width = 1024u32
        .min(reflectance.width.max(camera_image.width) as u32)
        .max(256);
    let (top, st) = resize_to_width(&gray_rgb(reflectance), width);
    let (bottom, sb) = resize_to_width(&gray_rgb(camera_image), width);
    let mut out = RgbImage::new(width, top.height() + bottom.height());
    image::imageops::replace(&mut out, &top, 0, 0);
    image::imageops::replace(&mut out, &bottom, 0, i64::from(top.height()));
    let off = f64::from(top.height());
    for m in matches {
        let a = (m.laser_uv[0] * st, m.laser_uv[1] * st);
        let b = (m.camera_uv[0] * sb, m.camera_uv[1] * sb + off);
        let c = if m.inlier {
            Rgb([40, 220, 60])
        } else {
            Rgb([230, 40, 40])
        };
        if m.inlier || matches.len() < 400 {
            line(&mut out, a, b, c);
        }
        dot(&mut out, a.0, a.1, 1, c);
        dot(&mut out, b.0, b.1, 1, c);
    }
    out
}

/// The camera image in grey with every (sampled) laser point drawn where the extrinsic puts
/// it, coloured by range (near red → far blue).
pub fn overlay_picture(
    scan: &Scan,
    camera: &Camera,
    camera_image: &Plane,
    t_cs: &Pose<pose::Camera, pose::Scanner>,
) -> RgbImage {
    let mut img = gray_rgb(camera_image);
    let step = (scan.len() / 300_000).max(1);
    let mut ranges: Vec<f64> = scan
        .points
        .iter()
        .step_by(step)
        .map(|p| (t_cs * Point3::new(p[0], p[1], p[2])).coords.norm())
        .collect();
    ranges.sort_by(f64::total_cmp);
    let lo = ranges.get(ranges.len() / 50).copied().unwrap_or(0.0);
    let hi = ranges
        .get(ranges.len() * 49 / 50)
        .copied()
        .unwrap_or(1.0)
        .max(lo + 1e-3);
    let r = if img.width() > 1500 { 1 } else { 0 };
    for p in scan.points.iter().step_by(step) {
        let q = t_cs * Point3::new(p[0], p[1], p[2]);
        let Some((u, v)) = camera.project(&q.coords) else {
            continue;
        };
        let t = ((q.coords.norm() - lo) / (hi - lo)).clamp(0.0, 1.0);
        let c = Rgb([
            (255.0 * (1.0 - t)) as u8,
            (255.0 * (1.0 - (2.0 * t - 1.0).abs())) as u8,
            (255.0 * t) as u8,
        ]);
        dot(&mut img, u, v, r, c);
    }
    img
}

/// Writes `matches.png` and `overlay.png` of a calibration into `dir` (created if needed).
pub fn write_pictures(dir: &Path, cal: &Calibration, scan: &Scan) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let m = matches_picture(&cal.reflectance_panorama, &cal.camera_image, &cal.matches);
    save_png(&dir.join("matches.png"), &m)?;
    let o = overlay_picture(
        scan,
        &cal.camera,
        &cal.camera_image,
        &cal.extrinsic_camera_scanner,
    );
    save_png(&dir.join("overlay.png"), &o)
}

/// Saves an RGB image as PNG atomically.
pub fn save_png(path: &Path, img: &RgbImage) -> Result<()> {
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .map_err(|e| Error::invalid(path, format!("cannot encode PNG: {e}")))?;
    crate::formats::write_atomically(path, &bytes)
}
