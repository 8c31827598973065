//! KLT benchmark: flyscan's panoramic tracker, the `optical-flow-lk` crate and (from
//! `compare.py`) OpenCV's calcOpticalFlowPyrLK, on the same frames and the same initial points,
//! against exact truth.
//!
//! The frames are a real 8192x4096 panorama (tests/data/pano/atis) downscaled to the asked
//! width and re-rendered under two known camera orientations a small rig sway apart, so the
//! true position of every point in the second frame follows from rotating its bearing.
//!
//! ```text
//! flyscan-bench-klt prepare --width 2048 --out DIR [--features 2000] [--lat-limit 85] [--data DIR]
//! flyscan-bench-klt run DIR [--repeat 5]
//! flyscan-bench-klt sequence CAPTURE_DIR     (track_panoramas over a capture's frames)
//! ```
//! Positions in every file here use flyscan's convention (DESIGN §2: pixel (i, j) has its
//! centre at (i + 0.5, j + 0.5)); OpenCV and optical-flow-lk put centres at integers, so
//! their inputs are shifted by -0.5 and their outputs by +0.5 at the boundary.

use anyhow::{Context, Result, bail};
use flyscan_pipeline::geometry::{equirect_project, equirect_unproject};
use flyscan_pipeline::track::klt::{FlowStatus, track_parallel, track_serial};
use flyscan_pipeline::track::{TrackConfig, track_panoramas, wrapped_du};
use nalgebra::Rotation3;
use rayon::prelude::*;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

fn arg<T: std::str::FromStr>(args: &[String], name: &str, default: T) -> Result<T> {
    match args.iter().position(|a| a == name) {
        Some(i) => args
            .get(i + 1)
            .and_then(|s| s.parse().ok())
            .with_context(|| format!("{name} needs a value")),
        None => Ok(default),
    }
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    match args.get(1).map(String::as_str) {
        Some("prepare") => prepare(&args),
        Some("run") => {
            let dir = PathBuf::from(args.get(2).context("run DIR")?);
            run(&dir, arg(&args, "--repeat", 5usize)?)
        }
        Some("sequence") => sequence(Path::new(args.get(2).context("sequence CAPTURE_DIR")?)),
        _ => bail!(
            "usage: flyscan-bench-klt prepare --width W --out DIR | run DIR [--repeat N] \
             | sequence CAPTURE_DIR"
        ),
    }
}

/// Tracks a whole capture's frames with the default config, as the rectify stage does, and
/// prints per-frame timings and track statistics.
fn sequence(dir: &Path) -> Result<()> {
    let frames = flyscan_pipeline::frames::read_frames_csv(&dir.join("frames.csv"), 0.01)?;
    let load = |i: usize| flyscan_pipeline::frames::read_panorama_luma(&dir.join(&frames[i].file));
    let cfg = TrackConfig::default();
    let t = Instant::now();
    let set = track_panoramas(frames.len(), &load, &cfg, &|_| {})?;
    let wall_s = t.elapsed().as_secs_f64();
    let d = &set.diagnostics;
    let n = d.frames.len() as f64;
    let mean = |f: &dyn Fn(&flyscan_pipeline::track::FrameTrackStats) -> f64| {
        d.frames.iter().map(f).sum::<f64>() / n
    };
    let mut lengths: Vec<usize> = set.tracks.iter().map(|t| t.observations.len()).collect();
    lengths.sort_unstable();
    let pct = |p: f64| {
        lengths
            .get(((lengths.len().max(1) - 1) as f64 * p) as usize)
            .copied()
    };
    let mut fb: Vec<f64> = d.frames[1..].iter().map(|f| f.fb_error_median_px).collect();
    fb.sort_by(f64::total_cmp);
    println!(
        "{}: {} frames {}x{}, wall {:.2} s ({:.1} ms/frame, decode of the next frame overlapped)",
        dir.display(),
        frames.len(),
        set.width,
        set.height,
        wall_s,
        wall_s * 1e3 / n
    );
    println!(
        "per frame (mean): decode {:.1} ms, pyramid {:.1} ms, track+FB {:.1} ms, detect {:.1} ms; \
         alive {:.0}, new {:.1}, dropped fb {:.1}, dropped other {:.1}; FB error median {:.3} px",
        mean(&|f| f.decode_ms),
        mean(&|f| f.pyramid_ms),
        mean(&|f| f.track_ms),
        mean(&|f| f.detect_ms),
        mean(&|f| f64::from(f.alive)),
        mean(&|f| f64::from(f.new)),
        mean(&|f| f64::from(f.dropped_fb)),
        mean(&|f| f64::from(f.dropped_other)),
        fb.get(fb.len() / 2).copied().unwrap_or(0.0),
    );
    println!(
        "tracks: {} kept of {} started; length median {:?}, p90 {:?}, max {}, mean {:.1}",
        d.tracks_kept,
        d.tracks_started,
        pct(0.5),
        pct(0.9),
        d.max_track_length,
        d.mean_track_length
    );
    Ok(())
}

fn sample(img: &image::GrayImage, u: f64, v: f64) -> f64 {
    let (w, h) = (i64::from(img.width()), i64::from(img.height()));
    let (x, y) = (u - 0.5, v - 0.5);
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let px = |i: i64, j: i64| {
        let (mut i, mut j) = (i, j);
        if j < 0 {
            j = -1 - j;
            i += w / 2;
        } else if j >= h {
            j = 2 * h - 1 - j;
            i += w / 2;
        }
        f64::from(
            img.get_pixel(i.rem_euclid(w) as u32, j.clamp(0, h - 1) as u32)
                .0[0],
        )
    };
    let (x0, y0) = (x0 as i64, y0 as i64);
    let top = px(x0, y0) * (1.0 - fx) + px(x0 + 1, y0) * fx;
    let bottom = px(x0, y0 + 1) * (1.0 - fx) + px(x0 + 1, y0 + 1) * fx;
    top * (1.0 - fy) + bottom * fy
}

/// The view of a camera with orientation `r_src_cam` (camera coordinates into the source's).
fn render(src: &image::GrayImage, r_src_cam: &Rotation3<f64>) -> image::GrayImage {
    let (w, h) = (src.width(), src.height());
    let (wf, hf) = (f64::from(w), f64::from(h));
    let rows: Vec<Vec<u8>> = (0..h)
        .into_par_iter()
        .map(|j| {
            (0..w)
                .map(|i| {
                    let b = equirect_unproject(f64::from(i) + 0.5, f64::from(j) + 0.5, wf, hf);
                    let (u, v) = equirect_project(&(r_src_cam * b), wf, hf);
                    sample(src, u, v).round().clamp(0.0, 255.0) as u8
                })
                .collect()
        })
        .collect();
    image::GrayImage::from_raw(w, h, rows.concat()).expect("buffer matches its size")
}

fn prepare(args: &[String]) -> Result<()> {
    let width: u32 = arg(args, "--width", 2048)?;
    if width % 2 != 0 || width < 256 {
        bail!("--width must be even and at least 256");
    }
    let out = PathBuf::from(arg(args, "--out", String::new())?);
    if out.as_os_str().is_empty() {
        bail!("--out DIR is required");
    }
    let features: u32 = arg(args, "--features", 2000)?;
    let lat_limit: f64 = arg(args, "--lat-limit", 85.0)?;
    let min_score: f64 = arg(args, "--min-score", TrackConfig::default().detect_min_score)?;
    let data: String = arg(
        args,
        "--data",
        concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/data").to_string(),
    )?;
    std::fs::create_dir_all(&out)?;
    let src_path = Path::new(&data).join("pano/atis/image_atis_rcn_1.jpg");
    let src = image::open(&src_path)
        .with_context(|| format!("{}", src_path.display()))?
        .into_luma8();
    let src = image::imageops::resize(
        &src,
        width,
        width / 2,
        image::imageops::FilterType::Triangle,
    );
    // Two orientations a balloon's frame apart: 0.5° yaw, 0.3° pitch, 0.2° roll.
    let r_a = Rotation3::from_euler_angles(0.3f64.to_radians(), -0.2f64.to_radians(), 0.4);
    let step = Rotation3::from_euler_angles(
        0.2f64.to_radians(),
        0.3f64.to_radians(),
        0.5f64.to_radians(),
    );
    let r_b = r_a * step;
    let (a, b) = rayon::join(|| render(&src, &r_a), || render(&src, &r_b));
    a.save(out.join("a.png"))?;
    b.save(out.join("b.png"))?;
    let cfg = TrackConfig {
        max_features: features,
        lat_limit_deg: lat_limit,
        detect_min_score: min_score,
        min_track_length: 1,
        descriptors: false,
        ..Default::default()
    };
    let first = track_panoramas(1, &|_| Ok(a.clone()), &cfg, &|_| {})?;
    let (wf, hf) = (f64::from(width), f64::from(width / 2));
    let mut csv = String::from("u,v,truth_u,truth_v\n");
    for t in &first.tracks {
        let o = &t.observations[0];
        let d = r_a * equirect_unproject(o.u, o.v, wf, hf);
        let (tu, tv) = equirect_project(&(r_b.inverse() * d), wf, hf);
        writeln!(csv, "{},{},{},{}", o.u, o.v, tu, tv)?;
    }
    std::fs::write(out.join("points.csv"), csv)?;
    std::fs::write(
        out.join("config.json"),
        serde_json::to_string_pretty(&serde_json::json!({
            "width": width, "height": width / 2, "window": 2 * cfg.window_radius_px + 1,
            "levels": cfg.pyramid_levels, "max_iterations": cfg.max_iterations,
            "epsilon_px": cfg.epsilon_px, "points": first.tracks.len(),
        }))?,
    )?;
    println!(
        "prepared {}: {}x{}, {} points",
        out.display(),
        width,
        width / 2,
        first.tracks.len()
    );
    Ok(())
}

fn read_points(dir: &Path) -> Result<(Vec<(f64, f64)>, Vec<(f64, f64)>)> {
    let text = std::fs::read_to_string(dir.join("points.csv"))?;
    let mut pts = Vec::new();
    let mut truth = Vec::new();
    for line in text.lines().skip(1) {
        let f: Vec<f64> = line
            .split(',')
            .map(str::parse)
            .collect::<Result<_, _>>()
            .context("points.csv")?;
        if f.len() != 4 {
            bail!("points.csv: expected 4 columns");
        }
        pts.push((f[0], f[1]));
        truth.push((f[2], f[3]));
    }
    Ok((pts, truth))
}

fn median_ms(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

struct EngineResult {
    name: &'static str,
    pyramid_ms: f64,
    track_ms: f64,
    positions: Vec<Option<(f64, f64)>>,
}

fn run(dir: &Path, repeat: usize) -> Result<()> {
    let repeat = repeat.max(1);
    let a = image::open(dir.join("a.png"))?.into_luma8();
    let b = image::open(dir.join("b.png"))?.into_luma8();
    let (pts, _truth) = read_points(dir)?;
    let cfg = TrackConfig::default();
    let params = cfg.klt_params();
    let mut results = Vec::new();

    for (name, parallel, fb) in [
        ("flyscan (rayon)", true, false),
        ("flyscan (serial)", false, false),
        ("flyscan + FB check (rayon)", true, true),
    ] {
        let c = TrackConfig {
            parallel,
            ..cfg.clone()
        };
        let (mut pyr_t, mut trk_t) = (Vec::new(), Vec::new());
        let mut positions = Vec::new();
        for _ in 0..repeat {
            let t = Instant::now();
            let (pa, pb) = if parallel {
                rayon::join(|| c.build_pyramid(&a), || c.build_pyramid(&b))
            } else {
                (c.build_pyramid(&a), c.build_pyramid(&b))
            };
            pyr_t.push(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            let track = if parallel {
                track_parallel
            } else {
                track_serial
            };
            let fwd = track(&pa, &pb, &pts, None, &params);
            let keep: Vec<bool> = if fb {
                let starts: Vec<(f64, f64)> = fwd
                    .iter()
                    .zip(&pts)
                    .map(|(f, p)| {
                        if f.status == FlowStatus::Tracked {
                            (f.u, f.v)
                        } else {
                            *p
                        }
                    })
                    .collect();
                let bwd = track(&pb, &pa, &starts, None, &params);
                bwd.iter()
                    .zip(&pts)
                    .map(|(k, p)| {
                        k.status == FlowStatus::Tracked
                            && wrapped_du(k.u, p.0, f64::from(a.width())).hypot(k.v - p.1)
                                <= cfg.fb_threshold_px
                    })
                    .collect()
            } else {
                vec![true; pts.len()]
            };
            trk_t.push(t.elapsed().as_secs_f64() * 1e3);
            positions = fwd
                .iter()
                .zip(&keep)
                .map(|(f, &k)| (f.status == FlowStatus::Tracked && k).then_some((f.u, f.v)))
                .collect();
        }
        results.push(EngineResult {
            name,
            pyramid_ms: median_ms(pyr_t),
            track_ms: median_ms(trk_t),
            positions,
        });
    }

    // optical-flow-lk: integer pixel centres, so shift by -0.5 in and +0.5 out.
    {
        use optical_flow_lk::{
            DEFAULT_MIN_EIGEN_THRESHOLD, TrackParams, TrackStatus, build_pyramid,
            calc_optical_flow_ex,
        };
        let pts32: Vec<(f32, f32)> = pts
            .iter()
            .map(|p| ((p.0 - 0.5) as f32, (p.1 - 0.5) as f32))
            .collect();
        let p = TrackParams {
            window_size: 2 * params.window_radius + 1,
            max_iterations: params.max_iterations as usize,
            min_eigen_threshold: DEFAULT_MIN_EIGEN_THRESHOLD,
        };
        let (mut pyr_t, mut trk_t) = (Vec::new(), Vec::new());
        let mut positions = Vec::new();
        for _ in 0..repeat {
            let t = Instant::now();
            let pa = build_pyramid(&a, cfg.pyramid_levels as usize);
            let pb = build_pyramid(&b, cfg.pyramid_levels as usize);
            pyr_t.push(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            let out = calc_optical_flow_ex(&pa, &pb, &pts32, None, p);
            trk_t.push(t.elapsed().as_secs_f64() * 1e3);
            positions = out
                .iter()
                .map(|r| {
                    (r.status == TrackStatus::Tracked)
                        .then_some((f64::from(r.pos.0) + 0.5, f64::from(r.pos.1) + 0.5))
                })
                .collect();
        }
        results.push(EngineResult {
            name: "optical-flow-lk 0.6 (serial)",
            pyramid_ms: median_ms(pyr_t),
            track_ms: median_ms(trk_t),
            positions,
        });
    }

    let mut json = Vec::new();
    for r in &results {
        let mut csv = String::from("u,v,ok\n");
        for p in &r.positions {
            match p {
                Some((u, v)) => writeln!(csv, "{u},{v},1")?,
                None => writeln!(csv, "nan,nan,0")?,
            }
        }
        let file = format!("out_{}.csv", json.len());
        std::fs::write(dir.join(&file), csv)?;
        json.push(serde_json::json!({
            "name": r.name, "file": file, "pyramid_ms": r.pyramid_ms, "track_ms": r.track_ms,
            "threads": if r.name.contains("rayon") { rayon::current_num_threads() } else { 1 },
        }));
    }
    std::fs::write(
        dir.join("rust_results.json"),
        serde_json::to_string_pretty(&json)?,
    )?;
    println!("ran {} engines on {} points", results.len(), pts.len());
    Ok(())
}
