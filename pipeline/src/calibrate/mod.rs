//! Target-free calibration of the rig (DESIGN §4 step 2, the paper's §3.2): the extrinsic
//! (R, T) with `p_C = R p_L + T` from a static capture, by matching the laser's reflectance
//! image against the camera's image.
//!
//! 1. The laser intensity is drawn as a panorama in L (z-buffered, pixel → point, [`reflectance`]).
//! 2. Both images are warped into perspective views in several directions ([`views`]), corners
//!    with normalised-patch descriptors are found on them and matched across the modalities
//!    ([`features`]); RANSAC on the rotation, then Huber LM on Eq. 2 over the 6 parameters
//!    ([`solve`]), then guided matching and LM again.
//! 3. Direct refinement ([`dense`]): the laser drawn as the camera sees it under the estimate,
//!    patches aligned to the image, Eq. 2 again, coarse to fine, until it stops moving.
//!
//! Works for an equirectangular panorama and for a pinhole camera with distortion
//! ([`pinhole`]). "No solution" (too few matches, ill-conditioned) is a
//! [`Verdict::NoSolution`] with its reason, never a wrong answer; errors are for bad input.
//!
//! The settings are in `config.rs`, the result and its diagnostics in `diagnostics.rs`, the
//! file I/O in `output.rs`; all are re-exported here.

pub mod compass;
mod config;
pub mod dense;
mod diagnostics;
pub mod features;
pub mod gradient_orientation;
mod output;
pub mod pictures;
pub mod pinhole;
pub mod reflectance;
pub mod run;
pub mod solve;
pub mod views;
pub mod yaw;

use crate::capture::Capture;
use crate::error::{Error, Result, Step};
use crate::pose::{self, Pose};
use crate::scan::Scan;
use crate::verdict::{NoSolutionReason, Verdict, no_solution, solved};
use dense::{AlignOptions, align_patches, downsample};
use features::{DetectOptions, Feature, detect_on_views, match_global, match_guided};
use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use pinhole::Camera;
use reflectance::ReflectanceImage;
use solve::{Correspondence, LmOptions, Solution, angular_error, ransac_rotation, solve_lm};
use std::time::Instant;
use views::{Plane, View, view_set};

pub use config::CalibrateConfig;
pub use diagnostics::{Calibration, CalibrationDiagnostics, MatchPicture};
pub use output::{average_frames, diagnostics_dir, write_calibration};
pub use run::{CalibrateRequest, CalibrationRun, run};

/// Calibrates the rig from a static capture: `init` refines a given extrinsic; without it, the
/// only prior is that the sensors are within about a metre and roughly upright.
pub fn calibrate(
    capture: &Capture,
    init: Option<&Pose<pose::Camera, pose::Scanner>>,
    config: &CalibrateConfig,
    progress: &dyn Fn(f64),
) -> Result<Verdict<Calibration>> {
    config.validate()?;
    if capture.frames.is_empty() {
        return Err(Error::invalid(
            &capture.dir,
            "calibration needs camera frames, and the capture has none",
        ));
    }
    let camera = Camera::from_model(capture.camera(Step::Calibrate)?);
    let n = config.frames_to_average.min(capture.frames.len());
    let paths: Vec<_> = capture.frames[..n]
        .iter()
        .map(|f| capture.frame_path(f))
        .collect();
    let image = average_frames(&paths, camera.size())?;
    progress(0.05);
    // The scanner's sample spacing from rig.json's grid when it gives one, else from the scan.
    let spacing = capture
        .rig
        .scanner
        .as_ref()
        .and_then(|s| s.sample_spacing_deg());
    let mut cal = solved!(calibrate_scan_image(
        &capture.scan,
        &image,
        &camera,
        spacing,
        init,
        config,
        progress,
    )?);
    cal.diagnostics.frames_averaged = n;
    Ok(Verdict::Solved(cal))
}

/// [`calibrate`] on its parts: a scan in L, a grey camera image in [0, 1] and its camera.
/// `laser_spacing_deg` is the scanner's sample spacing (estimated from the scan when None).
pub fn calibrate_scan_image(
    scan: &Scan,
    image: &Plane,
    camera: &Camera,
    laser_spacing_deg: Option<f64>,
    init: Option<&Pose<pose::Camera, pose::Scanner>>,
    config: &CalibrateConfig,
    progress: &dyn Fn(f64),
) -> Result<Verdict<Calibration>> {
    config.validate()?;
    let init = init.map(Pose::isometry);
    let start = Instant::now();
    if scan.len() < 100 {
        return Err(Error::input(
            "scan",
            format!(
                "calibration needs a scan, this one has {} points",
                scan.len()
            ),
        ));
    }
    let (cw, ch) = camera.size();
    if (image.width, image.height) != (cw as usize, ch as usize) {
        return Err(Error::input(
            "camera image",
            format!(
                "the image is {}x{}, the camera model says {cw}x{ch}",
                image.width, image.height
            ),
        ));
    }
    solved!(check_has_texture(scan, image)?);
    let mut diag = CalibrationDiagnostics {
        camera_model: match camera {
            Camera::Equirect { .. } => "equirectangular".into(),
            Camera::Pinhole(_) => "pinhole".into(),
        },
        frames_averaged: 1,
        started_from_init: init.is_some(),
        ..Default::default()
    };
    let spacing_rad = laser_spacing_deg
        .map(f64::to_radians)
        .unwrap_or_else(|| estimate_spacing_rad(scan));
    let feature_pixel = config
        .feature_pixel_deg
        .map(f64::to_radians)
        .unwrap_or_else(|| (0.5 * spacing_rad).max(camera.pixel_rad()));
    diag.feature_pixel_deg = feature_pixel.to_degrees();
    // The reflectance panorama in L, drawn at twice the feature resolution.
    let pano_w =
        ((std::f64::consts::TAU / (0.5 * feature_pixel)).round() as u32 / 4 * 4).clamp(64, 8192);
    let pano_cam = Camera::Equirect {
        width: pano_w,
        height: pano_w / 2,
    };
    let splat = (0.6 * spacing_rad / (0.5 * feature_pixel)).max(0.7);
    let mut pano = ReflectanceImage::render(scan, &pano_cam, &Isometry3::identity(), splat)?;
    fill_holes(&mut pano, 2);
    if pano.coverage() < 1000 {
        no_solution!(
            diagnostics = &diag;
            Calibrate,
            TooFewLaserReturns,
            "the reflectance panorama covers only {} pixels: too few laser returns",
            pano.coverage()
        );
    }
    progress(0.15);
    let nadir_l = -Vector3::z();
    let nadir_c = match camera {
        Camera::Equirect { .. } => -Vector3::z(),
        Camera::Pinhole(_) => Vector3::y(),
    };
    let mut matches_pic = Vec::new();
    let mut estimate = match init {
        Some(t) => *t,
        None => {
            let (t, pics) = solved!(
                feature_solution(
                    &pano,
                    image,
                    camera,
                    feature_pixel,
                    &nadir_l,
                    &nadir_c,
                    config,
                    &mut diag,
                )?,
                diagnostics = &diag
            );
            matches_pic = pics;
            t
        }
    };
    progress(0.5);
    // Direct refinement, coarse to fine: the first level is the one at or above the feature
    // pixel (two levels coarser when starting from a given estimate).
    let mut levels = vec![(image.clone(), *camera)];
    while levels.len() < 6 {
        let (img, cam) = levels
            .last()
            .map(|(i, c)| downsample(i, c))
            .unwrap_or_else(|| (image.clone(), *camera));
        // Views of 100° must still be 80 pixels wide.
        if img.width < 128 || img.height < 64 || cam.pixel_rad() > 1.25f64.to_radians() * 1.01 {
            break;
        }
        levels.push((img, cam));
    }
    let mut first = levels
        .iter()
        .position(|(_, c)| c.pixel_rad() >= 0.99 * feature_pixel)
        .unwrap_or(levels.len() - 1);
    if init.is_some() {
        first = (first + 1).min(levels.len() - 1);
    }
    let patches = PatchRefinement {
        scan,
        levels: &levels,
        first,
        spacing_rad,
        nadir_c: &nadir_c,
        config,
        progress,
    };
    let (sol, inliers) = match patches.run(&mut estimate, &mut diag)? {
        Verdict::Solved(done) => done,
        // The patches do not agree under the estimate: search it densely by where the two
        // images have their edges (a wider basin, and no likeness of brightness needed), over
        // rotations about the estimate and, without a given one, about the prior (upright,
        // together); the searches' ends are refined again, best first, until the patches agree.
        Verdict::NoSolution(disagreement)
            if disagreement.reason == NoSolutionReason::ImagesDisagree =>
        {
            let mut coarse_to_fine: Vec<(Plane, Camera)> =
                levels[first..].iter().rev().cloned().collect();
            for _ in 0..2 {
                let (img, cam) = &coarse_to_fine[0];
                if img.width < 128 {
                    break;
                }
                let coarser = downsample(img, cam);
                coarse_to_fine.insert(0, coarser);
            }
            let mut centres = vec![estimate];
            if init.is_none() && matches!(camera, Camera::Equirect { .. }) {
                centres.push(Isometry3::identity());
            }
            let Some((candidates, mut search)) = gradient_orientation::search_by_gradients(
                scan,
                &pano,
                &coarse_to_fine,
                &centres,
                spacing_rad,
            ) else {
                return Ok(Verdict::NoSolution(disagreement).or_diagnostics(&diag));
            };
            tracing::info!(
                score_start = search.score_start,
                score_end = search.score_end,
                moved_deg = search.moved_deg,
                moved_m = search.moved_m,
                "patches disagreed: searched by gradient orientation"
            );
            let mut last = disagreement;
            let mut refined = None;
            for (k, candidate) in candidates.iter().enumerate() {
                let mut from = candidate.extrinsic_camera_scanner;
                match patches.run(&mut from, &mut diag)? {
                    Verdict::Solved(done) => {
                        search.chosen = k;
                        refined = Some(done);
                        break;
                    }
                    Verdict::NoSolution(n) => last = n,
                }
            }
            diag.gradient_search = Some(search);
            match refined {
                Some(done) => done,
                None => return Ok(Verdict::NoSolution(last).or_diagnostics(&diag)),
            }
        }
        Verdict::NoSolution(other) => {
            return Ok(Verdict::NoSolution(other).or_diagnostics(&diag));
        }
    };
    if matches_pic.is_empty() {
        matches_pic = inliers
            .iter()
            .filter_map(|c| {
                let l = pano_cam.project(&c.point_l)?;
                let m = camera.project(&c.bearing_c)?;
                Some(MatchPicture {
                    laser_uv: [l.0, l.1],
                    camera_uv: [m.0, m.1],
                    inlier: true,
                })
            })
            .collect();
    }
    let mut res: Vec<f64> = sol.residuals_rad.iter().map(|r| r.to_degrees()).collect();
    res.sort_by(f64::total_cmp);
    diag.residual_rms_deg =
        (res.iter().map(|r| r * r).sum::<f64>() / res.len().max(1) as f64).sqrt();
    diag.residual_median_deg = res.get(res.len() / 2).copied().unwrap_or(0.0);
    diag.sigma_rotation_deg = sol.sigma_rotation_deg();
    diag.sigma_translation_m = sol.sigma_translation_m();
    diag.condition = sol.condition;
    diag.seconds = start.elapsed().as_secs_f64();
    let t = sol.extrinsic_camera_scanner;
    if diag.sigma_rotation_deg.is_nan()
        || diag.sigma_translation_m.is_nan()
        || diag.sigma_rotation_deg > config.max_sigma_rotation_deg
        || diag.sigma_translation_m > config.max_sigma_translation_m
    {
        no_solution!(
            diagnostics = &diag;
            Calibrate,
            IllConditioned,
            "the solution is ill-conditioned: 1σ rotation {:.3}° (limit {}), translation {:.3} m \
             (limit {}), condition {:.3e}",
            diag.sigma_rotation_deg,
            config.max_sigma_rotation_deg,
            diag.sigma_translation_m,
            config.max_sigma_translation_m,
            diag.condition
        );
    }
    let baseline = t.translation.vector.norm();
    let t = Pose::from_isometry_unchecked(t);
    if baseline > config.max_baseline_m {
        no_solution!(
            diagnostics = &diag;
            Calibrate,
            ImplausibleSolution,
            "the solution puts the sensors {baseline:.2} m apart, beyond the {} m prior",
            config.max_baseline_m
        );
    }
    tracing::info!(
        rotation_sigma_deg = diag.sigma_rotation_deg,
        translation_sigma_m = diag.sigma_translation_m,
        patches = diag.refine_patches,
        "calibrated"
    );
    progress(1.0);
    Ok(Verdict::Solved(Calibration {
        extrinsic_camera_scanner: t,
        covariance: sol.covariance,
        diagnostics: diag,
        matches: matches_pic,
        reflectance_panorama: pano.intensity,
        camera_image: image.clone(),
        camera: *camera,
    }))
}

/// The direct refinement by aligned patches, coarse to fine, over the camera image's levels
/// (`levels[0]` full resolution; `first` the coarsest level refined).
struct PatchRefinement<'a> {
    scan: &'a Scan,
    levels: &'a [(Plane, Camera)],
    first: usize,
    spacing_rad: f64,
    nadir_c: &'a Vector3<f64>,
    config: &'a CalibrateConfig,
    progress: &'a dyn Fn(f64),
}

type Refined = (Solution, Vec<Correspondence>);

impl PatchRefinement<'_> {
    /// Refines `estimate` in place; the last round's solution and its inliers, or no
    /// solution (`images_disagree` when too few patches aligned under the estimate).
    fn run(
        &self,
        estimate: &mut Isometry3<f64>,
        diag: &mut CalibrationDiagnostics,
    ) -> Result<Verdict<Refined>> {
        let config = self.config;
        let mut last_solution: Option<Refined> = None;
        let total_levels = self.first + 1;
        for (step, level) in (0..=self.first).rev().enumerate() {
            let (img, cam) = &self.levels[level];
            for _ in 0..config.refine_rounds {
                diag.refine_rounds += 1;
                let pixel = cam.pixel_rad();
                let splat_px = (0.6 * self.spacing_rad / pixel).max(0.7);
                let mut laser = ReflectanceImage::render(self.scan, cam, estimate, splat_px)?;
                fill_holes(&mut laser, 2);
                let opts = AlignOptions {
                    pixel_rad: pixel,
                    cell_px: 6,
                    max_shift_px: 4.0,
                    min_ncc: 0.8,
                    relative_score: 0.01,
                };
                let (corr, tried) = align_patches(&laser, img, cam, self.nadir_c, &opts);
                let fraction = corr.len() as f64 / tried.max(1) as f64;
                diag.refine_aligned_fraction = fraction;
                if corr.len() < config.min_refine_patches || fraction < config.min_aligned_fraction
                {
                    no_solution!(
                        Calibrate,
                        ImagesDisagree,
                        "refinement aligned only {} of {} patches (need {} and {:.0}%): the \
                         laser and camera images do not agree under the estimate",
                        corr.len(),
                        tried,
                        config.min_refine_patches,
                        100.0 * config.min_aligned_fraction
                    );
                }
                let lm = LmOptions {
                    max_iterations: 30,
                    huber_rad: pixel,
                };
                let Some((sol, keep)) = solve_robust(estimate, &corr, &lm, 3.0 * pixel) else {
                    no_solution!(
                        Calibrate,
                        IllConditioned,
                        "refinement: the normal equations are singular"
                    );
                };
                let next = sol.extrinsic_camera_scanner;
                let moved = next.rotation.angle_to(&estimate.rotation)
                    + (next.translation.vector - estimate.translation.vector).norm() / 10.0;
                *estimate = next;
                diag.refine_patches = keep.len();
                last_solution = Some((sol, keep));
                if moved < 0.05 * pixel {
                    break;
                }
            }
            (self.progress)(0.5 + 0.5 * (step + 1) as f64 / total_levels as f64);
        }
        match last_solution {
            Some(done) => Ok(Verdict::Solved(done)),
            // The loop runs at least once (refine_rounds >= 1, checked by the config).
            None => Err(Error::internal("calibration: the refinement did not run")),
        }
    }
}

/// Solves, drops pairs whose error exceeds `gate_rad`, and solves again on the rest.
fn solve_robust(
    init: &Isometry3<f64>,
    corr: &[Correspondence],
    lm: &LmOptions,
    gate_rad: f64,
) -> Option<(Solution, Vec<Correspondence>)> {
    let first = solve_lm(init, corr, lm)?;
    let keep: Vec<Correspondence> = corr
        .iter()
        .zip(&first.residuals_rad)
        .filter(|(_, r)| **r <= gate_rad)
        .map(|(c, _)| *c)
        .collect();
    let second = solve_lm(&first.extrinsic_camera_scanner, &keep, lm)?;
    Some((second, keep))
}

/// Step 2: features on views of both images, global matching, RANSAC on the rotation, LM,
/// guided matching and LM again. Returns the estimate and the matches to draw.
#[allow(clippy::too_many_arguments)]
fn feature_solution(
    pano: &ReflectanceImage,
    image: &Plane,
    camera: &Camera,
    pixel: f64,
    nadir_l: &Vector3<f64>,
    nadir_c: &Vector3<f64>,
    config: &CalibrateConfig,
    diag: &mut CalibrationDiagnostics,
) -> Result<Verdict<(Isometry3<f64>, Vec<MatchPicture>)>> {
    let fov = config.view_fov_deg.to_radians();
    let opts = DetectOptions {
        cell_px: 8,
        relative_score: 0.01,
        max_per_view: 200,
    };
    // The camera image at about the feature resolution (box-downsampled, no aliasing).
    let (mut img, mut cam) = (image.clone(), *camera);
    while cam.pixel_rad() * 2.0 <= pixel * 1.01 && img.width >= 128 {
        (img, cam) = downsample(&img, &cam);
    }
    let laser_views = match camera {
        Camera::Equirect { .. } => view_set(&pano.camera, nadir_l, pixel, fov),
        // A pinhole sees one direction: look for it all around the scanner.
        Camera::Pinhole(_) => views::sphere_views(
            nadir_l,
            1.0 / pixel.tan(),
            ((2.0 / pixel.tan()) * (0.5 * fov).tan()) as usize,
            fov,
        ),
    };
    let camera_views = view_set(&cam, nadir_c, pixel, fov);
    let laser = detect_on_views(
        &laser_views,
        &|v: &View| v.render(&pano.intensity, &pano.camera),
        &opts,
    );
    let laser: Vec<Feature> = laser
        .into_iter()
        .filter(|f| {
            pano.camera
                .project(&f.bearing)
                .and_then(|(u, v)| pano.point_at(u, v))
                .is_some()
        })
        .collect();
    let camf = detect_on_views(&camera_views, &|v: &View| v.render(&img, &cam), &opts);
    diag.laser_features = laser.len();
    diag.camera_features = camf.len();
    let points: Vec<Vector3<f64>> = laser
        .iter()
        .map(|f| {
            pano.camera
                .project(&f.bearing)
                .and_then(|(u, v)| pano.point_at(u, v))
                .unwrap_or_else(|| f.bearing * 10.0)
        })
        .collect();
    // Yaw candidates by correlating upright panoramas (at most 512 columns), then for each
    // the matches near where it predicts and RANSAC; the candidate with most inliers wins.
    let (mut laser_small, mut small_cam) = (pano.intensity.clone(), pano.camera);
    while laser_small.width > 512 {
        (laser_small, small_cam) = downsample(&laser_small, &small_cam);
    }
    let _ = small_cam;
    let cam_up = yaw::upright_panorama(&img, &cam, laser_small.width);
    let lat = 60f64.to_radians();
    let yaws = yaw::best_yaws(
        &yaw::locally_normalised(&laser_small, 3, lat),
        &yaw::locally_normalised(&cam_up, 3, lat),
        6,
        15f64.to_radians(),
    );
    if yaws.is_empty() {
        no_solution!(
            Calibrate,
            PanoramasDoNotOverlap,
            "the laser and camera panoramas correlate under no yaw"
        );
    }
    let mut best: Option<YawCandidate> = None;
    // Each yaw candidate, and global matching without any yaw prior (for scenes whose
    // panoramas correlate weakly or repeat under a turn).
    let candidates: Vec<Option<(f64, f64)>> =
        yaws.iter().copied().map(Some).chain([None]).collect();
    for candidate in candidates {
        let putative = match candidate {
            Some((yaw_rad, _)) if config.prior_radius_deg < 180.0 => {
                let r0 = yaw::rotation_of_yaw(camera, yaw_rad);
                let predicted: Vec<Option<Vector3<f64>>> =
                    points.iter().map(|p| Some(r0 * p.normalize())).collect();
                match_guided(
                    &laser,
                    &predicted,
                    &camf,
                    config.prior_radius_deg.to_radians(),
                    config.min_match_ncc,
                )
            }
            Some(_) => continue,
            None => match_global(&laser, &camf, config.min_match_ncc, 0.02),
        };
        let (yaw_rad, yaw_score) = candidate.unwrap_or((f64::NAN, f64::NAN));
        let corr: Vec<Correspondence> = putative
            .iter()
            .map(|m| Correspondence {
                point_l: points[m.laser],
                bearing_c: camf[m.camera].bearing,
            })
            .collect();
        let Some((rotation, inliers)) = ransac_rotation(
            &corr,
            config.ransac_threshold_deg.to_radians(),
            config.ransac_iterations,
        ) else {
            continue;
        };
        tracing::debug!(
            yaw_deg = yaw_rad.to_degrees(),
            yaw_score,
            putative = putative.len(),
            inliers = inliers.len(),
            "yaw candidate"
        );
        if best.as_ref().is_none_or(|b| inliers.len() > b.5.len()) {
            best = Some((yaw_rad, yaw_score, putative, corr, rotation, inliers));
        }
    }
    let Some((yaw_rad, yaw_score, putative, corr, rotation, inliers)) = best else {
        no_solution!(
            Calibrate,
            TooFewMatches,
            "too few cross-modal matches to calibrate: {} laser and {} camera features gave no \
             consistent rotation",
            laser.len(),
            camf.len()
        );
    };
    diag.yaw_deg = yaw_rad.to_degrees();
    diag.yaw_score = yaw_score;
    diag.matches_before_ransac = putative.len();
    diag.matches_after_ransac = inliers.len();
    if inliers.len() < config.min_matches {
        no_solution!(
            Calibrate,
            TooFewMatches,
            "too few consistent matches to calibrate: {} RANSAC inliers of {} putative (need {})",
            inliers.len(),
            putative.len(),
            config.min_matches
        );
    }
    let mut estimate = Isometry3::from_parts(Default::default(), rotation);
    let mut current: Vec<Correspondence> = inliers.iter().map(|&k| corr[k]).collect();
    let mut final_matches = putative.clone();
    for round in 0..3 {
        let lm = LmOptions {
            max_iterations: 50,
            huber_rad: pixel,
        };
        let Some(sol) = solve_lm(&estimate, &current, &lm) else {
            no_solution!(
                Calibrate,
                IllConditioned,
                "feature solve: singular normal equations"
            );
        };
        estimate = sol.extrinsic_camera_scanner;
        if round == 2 {
            break;
        }
        let predicted: Vec<Option<Vector3<f64>>> = points
            .iter()
            .map(|p| Some((estimate * Point3::from(*p)).coords.normalize()))
            .collect();
        let guided = match_guided(&laser, &predicted, &camf, 3.0 * pixel, config.min_match_ncc);
        let gate = 2.0 * pixel;
        let next: Vec<_> = guided
            .into_iter()
            .filter(|m| {
                let c = Correspondence {
                    point_l: points[m.laser],
                    bearing_c: camf[m.camera].bearing,
                };
                angular_error(&estimate, &c) <= gate
            })
            .collect();
        if next.len() < config.min_matches {
            break;
        }
        current = next
            .iter()
            .map(|m| Correspondence {
                point_l: points[m.laser],
                bearing_c: camf[m.camera].bearing,
            })
            .collect();
        final_matches = next;
    }
    diag.matches_final = current.len();
    let pics = final_matches
        .iter()
        .filter_map(|m| {
            let c = Correspondence {
                point_l: points[m.laser],
                bearing_c: camf[m.camera].bearing,
            };
            let l = pano.camera.project(&laser[m.laser].bearing)?;
            let r = camera.project(&camf[m.camera].bearing)?;
            Some(MatchPicture {
                laser_uv: [l.0, l.1],
                camera_uv: [r.0, r.1],
                inlier: angular_error(&estimate, &c) <= 2.0 * pixel,
            })
        })
        .collect();
    Ok(Verdict::Solved((estimate, pics)))
}

/// One yaw hypothesis of the feature stage: yaw, its correlation, the matches it predicts,
/// their pairs, and the RANSAC rotation with its inliers.
type YawCandidate = (
    f64,
    f64,
    Vec<features::Match>,
    Vec<Correspondence>,
    UnitQuaternion<f64>,
    Vec<usize>,
);

/// Fills empty pixels from their nearest drawn neighbour (the nearer surface wins), up to
/// `passes` pixels out: closes the gaps between sparse laser samples.
fn fill_holes(img: &mut ReflectanceImage, passes: usize) {
    let (w, h) = (img.intensity.width as isize, img.intensity.height as isize);
    let wraps = img.camera.wraps();
    for _ in 0..passes {
        let src = img.clone();
        for j in 0..h {
            for i in 0..w {
                let k = (j * w + i) as usize;
                if src.index[k] != u32::MAX {
                    continue;
                }
                let mut best: Option<usize> = None;
                for (di, dj) in [
                    (-1, 0),
                    (1, 0),
                    (0, -1),
                    (0, 1),
                    (-1, -1),
                    (1, 1),
                    (-1, 1),
                    (1, -1),
                ] {
                    let (mut x, y) = (i + di, j + dj);
                    if wraps {
                        x = x.rem_euclid(w);
                    }
                    if x < 0 || y < 0 || x >= w || y >= h {
                        continue;
                    }
                    let n = (y * w + x) as usize;
                    if src.index[n] != u32::MAX && best.is_none_or(|b| src.depth[n] < src.depth[b])
                    {
                        best = Some(n);
                    }
                }
                if let Some(n) = best {
                    img.index[k] = src.index[n];
                    img.depth[k] = src.depth[n];
                    img.point_l[k] = src.point_l[n];
                    img.intensity.data[k] = src.intensity.data[n];
                }
            }
        }
    }
}

/// Smallest spread (between the 1st and 99th percentile) of the laser intensity, or of the
/// camera image's grey levels, that can carry features: below it the picture is uniform.
pub const MIN_TEXTURE_SPREAD: f32 = 2.0 / 255.0;

/// The verdict on inputs with nothing to match: a scan with one intensity everywhere, a
/// camera image that is black or uniform (no solution), a scan without intensity (bad input).
/// Without it these end as "too few matches", which hides the cause.
fn check_has_texture(scan: &Scan, image: &Plane) -> Result<Verdict<()>> {
    let Some(intensity) = scan.intensity.as_deref() else {
        return Err(Error::input(
            "scan",
            "calibration needs laser intensity, and the scan has none",
        ));
    };
    let spread = |values: &[f32]| -> Option<(f32, f32, f32)> {
        let step = (values.len() / 100_000).max(1);
        let mut v: Vec<f32> = values
            .iter()
            .step_by(step)
            .copied()
            .filter(|x| x.is_finite())
            .collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f32::total_cmp);
        let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
        Some((at(0.01), at(0.5), at(0.99)))
    };
    match spread(intensity) {
        Some((lo, _, hi)) if hi - lo >= MIN_TEXTURE_SPREAD => {}
        Some((_, mid, _)) => {
            no_solution!(
                Calibrate,
                ConstantIntensity,
                "the scan's intensity is constant ({mid:.3} on 98% of the points): the \
                 reflectance panorama has no texture to match against the camera"
            );
        }
        None => {
            no_solution!(
                Calibrate,
                ConstantIntensity,
                "the scan's intensity holds no finite value"
            );
        }
    }
    match spread(&image.data) {
        Some((lo, _, hi)) if hi - lo >= MIN_TEXTURE_SPREAD => {}
        Some((_, mid, _)) if mid < 1.0 / 255.0 => no_solution!(
            Calibrate,
            UniformPanorama,
            "the camera image is black: nothing to match the laser's reflectance against"
        ),
        Some((_, mid, _)) => no_solution!(
            Calibrate,
            UniformPanorama,
            "the camera image is uniform (grey {:.0} of 255 on 98% of its pixels): nothing to \
             match the laser's reflectance against",
            mid * 255.0
        ),
        None => no_solution!(
            Calibrate,
            UniformPanorama,
            "the camera image holds no finite value"
        ),
    }
    Ok(Verdict::Solved(()))
}

/// Median angle between each of a sample of points and its nearest neighbour in bearing.
fn estimate_spacing_rad(scan: &Scan) -> f64 {
    let dirs: Vec<Vector3<f64>> = scan
        .points
        .iter()
        .filter_map(|p| {
            let v = Vector3::new(p[0], p[1], p[2]);
            (v.norm() > 1e-6).then(|| v.normalize())
        })
        .collect();
    if dirs.len() < 2 {
        return 0.01;
    }
    let step = (dirs.len() / 500).max(1);
    let mut nn: Vec<f64> = dirs
        .iter()
        .step_by(step)
        .map(|a| {
            dirs.iter()
                .map(|b| a.dot(b))
                .filter(|d| *d < 1.0 - 1e-12)
                .fold(-1.0f64, f64::max)
                .clamp(-1.0, 1.0)
                .acos()
        })
        .collect();
    nn.sort_by(f64::total_cmp);
    nn[nn.len() / 2].max(1e-4)
}
