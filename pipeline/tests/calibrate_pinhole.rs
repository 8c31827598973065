//! The pinhole path on a real sample (PJLab SensorsCalibration, `tests/data/calib/`): a
//! street lidar scan (PCD) and a 1920x1200 camera image with intrinsics and the published
//! lidar-to-camera extrinsic. Draws the scan over the image with that extrinsic, and measures
//! how close the calibration comes to it (refinement from a perturbed extrinsic; from scratch
//! it is reported, not asserted: one frame, a sparse 40-beam lidar).

use flyscan_pipeline::Verdict;
use flyscan_pipeline::calibrate::pictures::{overlay_picture, save_png};
use flyscan_pipeline::calibrate::pinhole::{Camera, Pinhole};
use flyscan_pipeline::calibrate::views::Plane;
use flyscan_pipeline::calibrate::{CalibrateConfig, calibrate_scan_image};
use flyscan_pipeline::pose::{Camera as PoseCamera, Pose, Scanner};
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion};
use serde_json::Value;
use std::path::{Path, PathBuf};

fn data() -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../tests/data/calib/pjlab/lidar2camera/manual_calib/data"
    ))
}

/// Intrinsics from the sample's JSON, sized to the real image; the warning if they disagree.
fn camera(path: &Path, width: u32, height: u32) -> (Pinhole, Option<String>) {
    let v: Value =
        serde_json::from_str(&std::fs::read_to_string(path).expect("read")).expect("json");
    let p = &v["center_camera-intrinsic"]["param"];
    let k = &p["cam_K"]["data"];
    let d = &p["cam_dist"]["data"][0];
    let f = |x: &Value| x.as_f64().expect("number");
    let (w_file, h_file) = (
        p["img_dist_w"].as_u64().unwrap_or(0),
        p["img_dist_h"].as_u64().unwrap_or(0),
    );
    let warning = ((w_file, h_file) != (u64::from(width), u64::from(height))).then(|| {
        format!("intrinsics say the image is {w_file}x{h_file}, the image is {width}x{height}: using the image's size")
    });
    let dist: Vec<f64> = d
        .as_array()
        .map(|a| a.iter().map(f).collect())
        .unwrap_or_default();
    let mut distortion = [0.0; 5];
    for (k, v) in dist.iter().take(4).enumerate() {
        distortion[k] = *v;
    }
    if let Some(k3) = dist.get(4) {
        distortion[4] = *k3;
    }
    let cam = Pinhole {
        width,
        height,
        fx: f(&k[0][0]),
        fy: f(&k[1][1]),
        cx: f(&k[0][2]),
        cy: f(&k[1][2]),
        distortion,
    };
    (cam, warning)
}

fn extrinsic(path: &Path) -> Pose<PoseCamera, Scanner> {
    let v: Value =
        serde_json::from_str(&std::fs::read_to_string(path).expect("read")).expect("json");
    let m = &v["top_center_lidar-to-center_camera-extrinsic"]["param"]["sensor_calib"]["data"];
    let g = |i: usize, j: usize| m[i][j].as_f64().expect("number");
    let r = Matrix3::from_fn(&g);
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&r));
    Pose::from_isometry_unchecked(Isometry3::from_parts(
        Translation3::new(g(0, 3), g(1, 3), g(2, 3)),
        rot,
    ))
}

fn errors(a: &Pose<PoseCamera, Scanner>, b: &Pose<PoseCamera, Scanner>) -> (f64, f64) {
    (
        a.rotation().angle_to(b.rotation()).to_degrees(),
        (a.translation() - b.translation()).norm(),
    )
}

#[test]
fn real_lidar_over_real_image_and_refinement() {
    let dir = data();
    let scan = flyscan_pipeline::formats::pcd::read(&dir.join("0.pcd"))
        .expect("pcd")
        .remove(0);
    assert_eq!(scan.len(), 78_238);
    let rgb = image::open(dir.join("0.png")).expect("png").into_luma8();
    let (w, h) = rgb.dimensions();
    let (pin, warning) = camera(&dir.join("center_camera-intrinsic.json"), w, h);
    let warning = warning.expect("the sample's intrinsics disagree with its image");
    assert!(
        warning.contains("1080") && warning.contains("1200"),
        "{warning}"
    );
    let image = Plane {
        width: w as usize,
        height: h as usize,
        data: rgb.as_raw().iter().map(|v| f32::from(*v) / 255.0).collect(),
    };
    let cam = Camera::Pinhole(pin);
    let t = extrinsic(&dir.join("top_center_lidar-to-center_camera-extrinsic.json"));
    // The published extrinsic puts thousands of points in the image, in front of the camera.
    let seen = scan
        .points
        .iter()
        .filter(|p| {
            cam.project(&(t * Point3::new(p[0], p[1], p[2])).coords)
                .is_some()
        })
        .count();
    assert!(seen > 5_000, "{seen} points in view");
    let out = std::env::var_os("FLYSCAN_KEEP_PICTURES").map(PathBuf::from);
    let tmp = tempfile::tempdir().expect("tempdir");
    let pics = out.unwrap_or_else(|| tmp.path().to_path_buf());
    std::fs::create_dir_all(&pics).expect("dir");
    save_png(
        &pics.join("pjlab_overlay_published.png"),
        &overlay_picture(&scan, &cam, &image, &t),
    )
    .expect("png");

    // Refinement from a perturbed extrinsic (0.6°, 8 cm off).
    let config = CalibrateConfig {
        min_refine_patches: 20,
        min_aligned_fraction: 0.1,
        ..CalibrateConfig::default()
    };
    let init = t.apply_increment(&[0.006, -0.005, 0.007, 0.05, -0.04, 0.05]);
    let (r0, t0) = errors(&init, &t);
    let refined = calibrate_scan_image(&scan, &image, &cam, None, Some(&init), &config, &|_| {});
    match &refined {
        Ok(Verdict::Solved(cal)) => {
            let (r1, t1) = errors(&cal.extrinsic_camera_scanner, &t);
            eprintln!(
                "pjlab refinement: from {r0:.3}° / {t0:.3} m to {r1:.3}° / {t1:.3} m; {:?}",
                cal.diagnostics
            );
            save_png(
                &pics.join("pjlab_overlay_refined.png"),
                &overlay_picture(&scan, &cam, &image, &cal.extrinsic_camera_scanner),
            )
            .expect("png");
            assert!(
                r1 < r0,
                "refinement must move the rotation toward the published one"
            );
        }
        Ok(Verdict::NoSolution(n)) => eprintln!("pjlab refinement found no solution: {n}"),
        Err(e) => panic!("pjlab refinement refused its input: {e}"),
    }
    let scratch = calibrate_scan_image(&scan, &image, &cam, None, None, &config, &|_| {});
    match scratch {
        Ok(Verdict::Solved(cal)) => {
            let (r, tr) = errors(&cal.extrinsic_camera_scanner, &t);
            eprintln!("pjlab from scratch: {r:.3}° / {tr:.3} m off the published extrinsic");
        }
        Ok(Verdict::NoSolution(n)) => eprintln!("pjlab from scratch: no solution ({n})"),
        Err(e) => panic!("pjlab from scratch refused its input: {e}"),
    }
}
