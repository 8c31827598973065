//! The report's pictures and page, rendered into a tempdir from plain synthetic data: every
//! PNG must decode and show more than a blank canvas, every SVG must be an SVG document, and
//! the page must reference the pictures relatively and carry the metrics table.
//! `FLYSCAN_REPORT_DIR=DIR` keeps the output in DIR for a look.

use flyscan_pipeline::report::{
    ReportSection, TrajectorySeries, font_available, plot_error_histograms, plot_per_frame,
    plot_top_and_side_views, plot_trajectory, write_report_html,
};
use std::path::{Path, PathBuf};

fn out_dir() -> (Option<tempfile::TempDir>, PathBuf) {
    match std::env::var_os("FLYSCAN_REPORT_DIR") {
        Some(d) => {
            let p = PathBuf::from(d);
            std::fs::create_dir_all(&p).expect("report dir");
            (None, p)
        }
        None => {
            let t = tempfile::tempdir().expect("tempdir");
            let p = t.path().to_path_buf();
            (Some(t), p)
        }
    }
}

/// Distinct colours of a PNG, after checking it decodes with the right size.
fn check_png(path: &Path, min_colours: usize) {
    let img = image::open(path)
        .unwrap_or_else(|e| panic!("{} does not decode: {e}", path.display()))
        .into_rgb8();
    assert!(
        img.width() >= 600 && img.height() >= 400,
        "{}",
        path.display()
    );
    let mut colours: Vec<[u8; 3]> = img.pixels().map(|p| p.0).collect();
    colours.sort_unstable();
    colours.dedup();
    assert!(
        colours.len() >= min_colours,
        "{} has only {} colours",
        path.display(),
        colours.len()
    );
    // Not blank: a fair share of the canvas is not the white background.
    let ink = img.pixels().filter(|p| p.0 != [255, 255, 255]).count();
    assert!(
        ink * 200 > (img.width() * img.height()) as usize,
        "{} is nearly blank",
        path.display()
    );
}

fn check_svg(path: &Path) -> String {
    let text = std::fs::read_to_string(path).expect("svg is text");
    assert!(
        text.contains("<svg") && text.contains("</svg>"),
        "{}",
        path.display()
    );
    text
}

/// A bent cloud (the raw one, swaying) and its straightened twin.
fn clouds() -> (Vec<[f64; 3]>, Vec<[f64; 3]>) {
    let mut raw = Vec::new();
    let mut rect = Vec::new();
    for i in 0..20_000 {
        let a = f64::from(i) * 0.0031;
        let z = f64::from(i % 100) * 0.2 - 5.0;
        let p = [12.0 * a.cos(), 9.0 * a.sin(), z];
        let bend = 0.4 * (a * 3.0).sin();
        rect.push(p);
        raw.push([p[0] + bend, p[1] - bend, p[2] + 0.5 * bend]);
    }
    (raw, rect)
}

#[test]
fn every_picture_renders_as_png_and_svg() {
    let (_keep, dir) = out_dir();
    let text = font_available();

    let (raw, rect) = clouds();
    let views = plot_top_and_side_views(&raw, &rect, &dir.join("views")).expect("views");
    check_png(&views.png, 3);
    check_svg(&views.svg);

    let times: Vec<f64> = (0..80).map(|i| 1.7e9 + f64::from(i) / 16.0).collect();
    let pos: Vec<[f64; 3]> = times
        .iter()
        .map(|t| {
            let s = t - times[0];
            [0.3 * s.sin(), 0.2 * (1.3 * s).cos(), 0.05 * s]
        })
        .collect();
    let rot: Vec<[f64; 3]> = times
        .iter()
        .map(|t| {
            let s = t - times[0];
            [2.0 * s.sin(), -s.cos(), 5.0 * s]
        })
        .collect();
    let truth_pos: Vec<[f64; 3]> = pos
        .iter()
        .map(|p| [p[0] + 0.01, p[1], p[2] - 0.01])
        .collect();
    let est = TrajectorySeries {
        times_s: &times,
        positions_m: &pos,
        rotations_deg: &rot,
    };
    let truth = TrajectorySeries {
        positions_m: &truth_pos,
        ..est
    };
    let traj = plot_trajectory(est, Some(truth), &dir.join("trajectory")).expect("trajectory");
    check_png(&traj.png, 5);
    check_svg(&traj.svg);
    assert!(
        plot_trajectory(
            TrajectorySeries {
                times_s: &times[..3],
                ..est
            },
            None,
            &dir.join("bad")
        )
        .is_err(),
        "mismatched series lengths are refused"
    );

    let pairs: Vec<u32> = (0..80).map(|i| 40 + (i * 7 % 23)).collect();
    let mut residual: Vec<f64> = (0..80).map(|i| 0.3 + 0.01 * f64::from(i % 11)).collect();
    residual[5] = f64::NAN;
    let per_frame = plot_per_frame(&pairs, &residual, &dir.join("per_frame")).expect("per frame");
    check_png(&per_frame.png, 3);
    check_svg(&per_frame.svg);

    let series: Vec<(String, Vec<f64>)> = [
        ("method", 0.01),
        ("raw", 0.3),
        ("constant_velocity", 0.12),
        ("smooth_c2", 0.05),
        ("visual_odometry", 0.08),
    ]
    .iter()
    .map(|(name, scale)| {
        let v = (0..5000)
            .map(|i| scale * (f64::from(i % 97) / 97.0).powi(2) * 2.0)
            .collect();
        (name.to_string(), v)
    })
    .collect();
    let hist = plot_error_histograms(
        &series,
        &dir.join("c2c_histogram"),
        "closest-point distance (m)",
    )
    .expect("histograms");
    check_png(&hist.png, 6);
    let svg = check_svg(&hist.svg);
    if text {
        // The legend names every series.
        for (name, _) in &series {
            assert!(svg.contains(name.as_str()), "legend lacks {name}");
        }
    }
    assert!(plot_error_histograms(&[], &dir.join("none"), "m").is_err());

    let sections = vec![
        ReportSection {
            title: "Raw vs rectified".into(),
            text: Some("Top and side views <subsampled>.".into()),
            images: vec![views.png.clone()],
            table: None,
        },
        ReportSection {
            title: "Accuracy".into(),
            images: vec![hist.png.clone(), traj.svg.clone()],
            table: Some(serde_json::json!({
                "method": {"point_error_m": {"median": 0.004, "p95": 0.011}, "ate_m": 0.003},
                "raw": {"point_error_m": {"median": 0.21, "p95": 0.6}},
            })),
            ..Default::default()
        },
    ];
    let page = write_report_html(&dir, "flyscan report", &sections).expect("html");
    let html = std::fs::read_to_string(&page).expect("page");
    assert!(html.starts_with("<!DOCTYPE html>"));
    assert!(html.contains("src=\"views.png\"") && html.contains("href=\"views.svg\""));
    assert!(html.contains("src=\"trajectory.svg\""));
    assert!(html.contains("method.point_error_m.median") && html.contains("0.004"));
    assert!(html.contains("&lt;subsampled&gt;"));
    assert!(
        !html.contains(dir.to_string_lossy().as_ref()),
        "absolute paths leak into the page"
    );
}
