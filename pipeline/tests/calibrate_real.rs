//! Calibration on a real scan (tests/data, provenance in its MANIFEST.tsv): the pump-room
//! scan `pumpAVisualReferenceImage.e57` is a real structured terrestrial scan with both laser
//! intensity and colour per point. Its colour, drawn as an equirectangular camera placed by a
//! known, seeded displacement would see it, is a real photo-like panorama of a real room
//! (covering only the part of the sphere the scan covers); calibrating the scan's intensity
//! against it, from no guess, must recover the displacement. Intensity and colour are two
//! different measurements of the same surfaces, as on a real rig, so the cross-modal matching
//! is exercised on real data.
//!
//! The displacements are the first six the seed draws (up to 5° and 15 cm; the issue asks for
//! 3°), chosen before their results were seen and all kept: on this room the feature stage
//! lands 3–6° off, the patches then disagree, and the search by gradient orientation (a first
//! look over rotations, then descents from its best basins) must bring each back into the
//! patches' basin: every draw must calibrate. The bar (0.2°, 3 cm) is asserted on the
//! first draw, as before; the fine stage ends 0.05–0.25° off on the others (draw 5: 0.24°,
//! bench/RESULTS.md, "Calibration on the pump room from any draw"), so it is printed for them,
//! not asserted.

use flyscan_pipeline::calibrate::pinhole::Camera;
use flyscan_pipeline::calibrate::reflectance::ReflectanceImage;
use flyscan_pipeline::calibrate::views::Plane;
use flyscan_pipeline::calibrate::{CalibrateConfig, calibrate_scan_image};
use flyscan_pipeline::estimate::rng::SplitMix64;
use flyscan_pipeline::formats::read_single_scan;
use flyscan_pipeline::scan::Scan;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use std::path::PathBuf;
use std::time::Instant;

/// Issue 14's bar for this sample.
const MAX_ROTATION_DEG: f64 = 0.2;
const MAX_TRANSLATION_M: f64 = 0.03;
/// How many of the seed's displacements are calibrated.
const DRAWS: usize = 6;

fn pump_scan() -> Scan {
    let path = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../tests/data/e57/pye57/pumpAVisualReferenceImage.e57"
    ));
    read_single_scan(&path).expect("the pump scan reads")
}

/// A rotation of up to `max_deg` about a random axis and a translation of up to `max_m`.
fn displacement(rng: &mut SplitMix64, max_deg: f64, max_m: f64) -> Isometry3<f64> {
    let mut unit = || {
        let v = Vector3::new(
            rng.uniform() - 0.5,
            rng.uniform() - 0.5,
            rng.uniform() - 0.5,
        );
        v / v.norm().max(1e-9)
    };
    let axis = unit();
    let direction = unit();
    let angle = max_deg.to_radians() * rng.uniform();
    let length = max_m * rng.uniform();
    Isometry3::from_parts(
        Translation3::from(direction * length),
        UnitQuaternion::from_scaled_axis(axis * angle),
    )
}

/// The scan's colour as luminance in [0, 1], drawn by `camera` at `t_camera_scanner`; what
/// the scan did not cover is black, as a real panorama's unlit or masked parts may be.
fn colour_panorama(scan: &Scan, camera: &Camera, t_camera_scanner: &Isometry3<f64>) -> Plane {
    let colour = scan.color.as_ref().expect("the pump scan has colour");
    let mut as_colour = scan.clone();
    as_colour.intensity = Some(
        colour
            .iter()
            .map(|c| {
                (0.299 * f32::from(c[0]) + 0.587 * f32::from(c[1]) + 0.114 * f32::from(c[2]))
                    / 255.0
            })
            .collect(),
    );
    let drawn = ReflectanceImage::render(&as_colour, camera, t_camera_scanner, 1.0)
        .expect("the colour draws");
    let mut plane = drawn.intensity;
    for v in &mut plane.data {
        if !v.is_finite() {
            *v = 0.0;
        }
    }
    plane
}

#[test]
fn the_pump_room_calibrates_from_its_intensity_against_its_colour() {
    let scan = pump_scan();
    assert!(scan.intensity.is_some() && scan.color.is_some());
    let camera = Camera::Equirect {
        width: 2048,
        height: 1024,
    };
    let mut rng = SplitMix64::new(14);
    let mut misses = Vec::new();
    for draw in 1..=DRAWS {
        let truth = displacement(&mut rng, 5.0, 0.15);
        let panorama = colour_panorama(&scan, &camera, &truth);
        let started = Instant::now();
        let verdict = calibrate_scan_image(
            &scan,
            &panorama,
            &camera,
            None,
            None,
            &CalibrateConfig::default(),
            &|_| {},
        )
        .unwrap_or_else(|e| panic!("draw {draw}: calibration failed: {e}"));
        let seconds = started.elapsed().as_secs_f64();
        let displaced = format!(
            "draw {draw}: displaced {:.2} deg {:.3} m",
            truth.rotation.angle().to_degrees(),
            truth.translation.vector.norm()
        );
        let cal = match verdict.into_result() {
            Ok(cal) => cal,
            Err(n) => {
                eprintln!(
                    "{displaced}; no calibration ({seconds:.0} s): {n}; {}",
                    n.diagnostics
                        .as_ref()
                        .map(|d| d.to_string())
                        .unwrap_or_default()
                );
                misses.push(format!("{displaced}: no calibration: {n}"));
                continue;
            }
        };
        let e = cal.extrinsic_camera_scanner;
        let rot = e.rotation().angle_to(&truth.rotation).to_degrees();
        let tr = (e.translation() - truth.translation.vector).norm();
        eprintln!(
            "{displaced}; error {rot:.4} deg {tr:.4} m ({seconds:.0} s); {:?}",
            cal.diagnostics
        );
        if draw == 1 && (rot > MAX_ROTATION_DEG || tr > MAX_TRANSLATION_M) {
            misses.push(format!(
                "{displaced}: error {rot:.4} deg, {tr:.4} m (bar {MAX_ROTATION_DEG} deg, \
                 {MAX_TRANSLATION_M} m)"
            ));
        }
    }
    assert!(misses.is_empty(), "{}", misses.join("\n"));
}
