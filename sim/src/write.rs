//! Writing a simulated capture folder (DESIGN §3) and its `truth/`:
//!
//! ```text
//! DIR/rig.json            sensor models; the extrinsic only with give_extrinsic
//! DIR/scan.e57            raw points in L: x y z, intensity [0,1], timeStamp, row, column
//! DIR/frames.csv          index,file,t_start,exposure_s
//! DIR/frames/000000.jpg   equirectangular panoramas, JPEG quality 90
//! DIR/preview.png         the first frame above the raw scan's intensity panorama
//! DIR/truth/trajectory.tum  true T_SC (camera in the scene frame S) at 250 Hz
//! DIR/truth/rig.json      the rig with the true extrinsic
//! DIR/truth/scene.json    scene, motion, scale, seed, placement, timing, noise model
//! ```

use crate::error::{Error, Result};
use crate::{SimConfig, Simulation, camera};
use flyscan_pipeline::formats::write_atomically;
use flyscan_pipeline::frames::frames_csv;
use flyscan_pipeline::geometry::equirect_project;
use flyscan_pipeline::scan::Scan;
use image::{GrayImage, RgbImage};
use nalgebra::Vector3;
use rayon::prelude::*;
use std::path::Path;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

/// Sampling rate of `truth/trajectory.tum`.
pub const TRUTH_RATE_HZ: f64 = 250.0;
/// JPEG quality of the frames.
pub const JPEG_QUALITY: u8 = 90;
/// Format marker of truth/scene.json.
pub const TRUTH_FORMAT: &str = "flyscan-sim-truth/1";

/// What a simulation wrote, with timings.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Summary {
    pub points: usize,
    pub frames: usize,
    pub triangles: usize,
    pub scan_s: f64,
    pub frames_s: f64,
    pub total_s: f64,
}

fn mkdir(p: &Path) -> Result<()> {
    std::fs::create_dir_all(p).map_err(|e| Error::io(p, e))
}

/// Removes frames left by an earlier simulation into the same folder (only files named like
/// ours), so a smaller capture never keeps stale frames.
fn clear_old_frames(dir: &Path) -> Result<()> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Ok(());
    };
    for e in entries.flatten() {
        let name = e.file_name();
        let name = name.to_string_lossy();
        let ours = name.len() == 10
            && name.ends_with(".jpg")
            && name[..6].bytes().all(|b| b.is_ascii_digit());
        if ours {
            std::fs::remove_file(e.path()).map_err(|err| Error::io(e.path(), err))?;
        }
    }
    Ok(())
}

/// Simulates a capture into `dir` (created if needed). `progress` receives 0..1.
pub fn simulate(
    config: &SimConfig,
    dir: &Path,
    progress: &(dyn Fn(f64) + Sync),
) -> Result<Summary> {
    let start = Instant::now();
    let sim = Simulation::new(config.clone())?;
    let frames = sim.frames();
    let frames_dir = dir.join("frames");
    let truth_dir = dir.join("truth");
    mkdir(&frames_dir)?;
    mkdir(&truth_dir)?;
    clear_old_frames(&frames_dir)?;

    // Progress in rays: the scan's samples, then every frame's pixels.
    let scan_rays = u64::from(sim.pattern.points_per_profile) * u64::from(sim.pattern.profiles);
    let frame_rays = u64::from(sim.spec.width) * u64::from(sim.spec.height);
    let total = (scan_rays + frame_rays * frames.len() as u64) as f64;

    sim.rig(config.give_extrinsic)
        .write(&dir.join("rig.json"))?;
    sim.rig(true).write(&truth_dir.join("rig.json"))?;

    let t = Instant::now();
    let scan = sim.scan(&|f| progress(f * scan_rays as f64 / total));
    flyscan_pipeline::formats::e57::write(&dir.join("scan.e57"), std::slice::from_ref(&scan))?;
    let scan_s = t.elapsed().as_secs_f64();
    tracing::info!(points = scan.len(), seconds = scan_s, "scan simulated");

    let t = Instant::now();
    let done = AtomicU64::new(0);
    let first = Mutex::new(None::<RgbImage>);
    frames.par_iter().try_for_each(|f| -> Result<()> {
        let img = sim.render_frame(f);
        let path = dir.join(&f.file);
        let bytes = camera::encode_jpeg(&img, JPEG_QUALITY).map_err(|message| Error::Image {
            path: path.clone(),
            message,
        })?;
        write_atomically(&path, &bytes)?;
        if f.index == 0
            && let Ok(mut slot) = first.lock()
        {
            *slot = Some(img);
        }
        let n = done.fetch_add(1, Ordering::Relaxed) + 1;
        progress((scan_rays + n * frame_rays) as f64 / total);
        Ok(())
    })?;
    write_atomically(&dir.join("frames.csv"), frames_csv(&frames).as_bytes())?;
    let frames_s = t.elapsed().as_secs_f64();
    tracing::info!(frames = frames.len(), seconds = frames_s, "frames rendered");

    sim.truth_trajectory()
        .write_tum(&truth_dir.join("trajectory.tum"))?;
    write_truth_scene(&sim, &truth_dir.join("scene.json"))?;
    let first = first.into_inner().ok().flatten();
    write_preview(&sim, first.as_ref(), &scan, &dir.join("preview.png"))?;
    progress(1.0);
    Ok(Summary {
        points: scan.len(),
        frames: frames.len(),
        triangles: sim.scene.triangle_count(),
        scan_s,
        frames_s,
        total_s: start.elapsed().as_secs_f64(),
    })
}

fn write_truth_scene(sim: &Simulation, path: &Path) -> Result<()> {
    let doc = serde_json::json!({
        "format": TRUTH_FORMAT,
        "generator": concat!("flyscan-sim ", env!("CARGO_PKG_VERSION")),
        "config": sim.config,
        "scale": sim.spec,
        "scene_frame": "S: x east, y north, z up, ground at z = 0; geometry depends on the scene only",
        "invariant": "a raw point p_L with time t lies at T_SC(t) * (R p_L + T) up to its range noise; \
                      T_SC from trajectory.tum, (R, T) from rig.json (p_C = R p_L + T)",
        "frames_rendered_at": "exposure midpoint t_start + exposure_s / 2",
        "t0_s": sim.t0_s,
        "origin_s": sim.motion.origin_s,
        "heading_deg": sim.motion.heading_rad.to_degrees(),
        "trajectory_rate_hz": TRUTH_RATE_HZ,
        "range_noise": {
            "sigma_m": crate::scanner::RANGE_NOISE_M,
            "sigma_per_m": crate::scanner::RANGE_NOISE_PER_M,
            "along": "beam"
        },
        "range_limits_m": [crate::scanner::RANGE_LIMITS_M.0, crate::scanner::RANGE_LIMITS_M.1],
        "intensity_noise_sigma": crate::scanner::INTENSITY_NOISE,
        "sensor_noise_dn": camera::SENSOR_NOISE_DN,
        "mirror_angle": "a = -limit + 2 limit (row + 0.5) / rows",
        "markers": sim.scene.markers.iter().map(|m| serde_json::json!({
            "corner_s": m.corner_s, "normal_s": m.normal_s, "square_m": m.square_m
        })).collect::<Vec<_>>(),
        "motion": sim.motion,
    });
    let text = serde_json::to_string_pretty(&doc)
        .map_err(|e| Error::Argument(format!("cannot serialise truth: {e}")))?;
    write_atomically(path, text.as_bytes())?;
    Ok(())
}

/// An equirectangular image of the raw scan's intensity in L (mean per pixel, holes filled
/// from their neighbours), `width x width/2`.
pub fn intensity_panorama(scan: &Scan, width: u32) -> GrayImage {
    let height = (width / 2).max(1);
    let (w, h) = (f64::from(width), f64::from(height));
    let mut sum = vec![0.0f32; (width * height) as usize];
    let mut count = vec![0u32; (width * height) as usize];
    if let Some(int) = &scan.intensity {
        for (p, &i) in scan.points.iter().zip(int) {
            let (u, v) = equirect_project(&Vector3::from(*p), w, h);
            if !(u.is_finite() && v.is_finite()) {
                continue;
            }
            let x = (u as u32).min(width - 1);
            let y = (v as u32).min(height - 1);
            let k = (y * width + x) as usize;
            sum[k] += i;
            count[k] += 1;
        }
    }
    let mut val: Vec<Option<f32>> = sum
        .iter()
        .zip(&count)
        .map(|(&s, &c)| (c > 0).then(|| s / c as f32))
        .collect();
    for _ in 0..4 {
        let prev = val.clone();
        for y in 0..height as i64 {
            for x in 0..width as i64 {
                let k = (y * i64::from(width) + x) as usize;
                if prev[k].is_some() {
                    continue;
                }
                let mut acc = 0.0;
                let mut n = 0;
                for (dx, dy) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                    let xx = (x + dx).rem_euclid(i64::from(width));
                    let yy = y + dy;
                    if !(0..i64::from(height)).contains(&yy) {
                        continue;
                    }
                    if let Some(v) = prev[(yy * i64::from(width) + xx) as usize] {
                        acc += v;
                        n += 1;
                    }
                }
                if n > 0 {
                    val[k] = Some(acc / n as f32);
                }
            }
        }
    }
    GrayImage::from_fn(width, height, |x, y| {
        let v = val[(y * width + x) as usize].unwrap_or(0.0);
        image::Luma([(255.0 * v.clamp(0.0, 1.0).powf(1.0 / 2.2)).round() as u8])
    })
}

fn write_preview(
    sim: &Simulation,
    frame: Option<&RgbImage>,
    scan: &Scan,
    path: &Path,
) -> Result<()> {
    let width = sim.spec.width.min(1024);
    let height = width / 2;
    let top = match frame {
        Some(f) => image::imageops::resize(f, width, height, image::imageops::FilterType::Triangle),
        None => RgbImage::new(width, height),
    };
    // The scan's own panorama at about its sampling density, then scaled to the preview.
    let native = (2 * sim.pattern.profiles).clamp(64, 4096);
    let pano = intensity_panorama(scan, native);
    let pano = image::imageops::resize(&pano, width, height, image::imageops::FilterType::Triangle);
    let mut out = RgbImage::new(width, 2 * height);
    image::imageops::replace(&mut out, &top, 0, 0);
    let pano_rgb = RgbImage::from_fn(width, height, |x, y| {
        let v = pano.get_pixel(x, y)[0];
        image::Rgb([v, v, v])
    });
    image::imageops::replace(&mut out, &pano_rgb, 0, i64::from(height));
    let mut bytes = Vec::new();
    out.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .map_err(|e| Error::Image {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    write_atomically(path, &bytes)?;
    Ok(())
}
