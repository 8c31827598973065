//! Feature tracking over the panoramic frame sequence (DESIGN §4 step 3; the paper's §3.3.1,
//! "2D feature tracking" with a KLT tracker).
//!
//! Owns: pyramids of equirectangular frames whose borders continue the sphere
//! ([`pyramid`]), the pyramidal Lucas–Kanade kernel ([`klt`]) and the f32 lanes it samples
//! a level through ([`window`]), Shi–Tomasi detection on an equal-area grid ([`detect`]) and
//! the per-track binary descriptor ([`descriptor`]).
//!
//! [`track_panoramas`] runs the sequence: detect on frame 0; then for every next frame track
//! the live features forward, track them back and drop those that do not return within
//! `fb_threshold_px` (forward–backward check), drop those that left the latitude band, and
//! re-detect in grid cells left empty, up to `max_features` live tracks. Tracks cross the
//! seam (u wraps, observations keep u in [0, W)). Features are kept within ±`lat_limit_deg`,
//! where a square window on the equirectangular image is still a fair model of the patch.
//!
//! Frames are decoded on demand and at most three pyramids are held at once; the next frame
//! is decoded while the current pair is tracked. Output is deterministic: the parallel and the
//! serial paths give the same tracks, ids in order of detection.

pub mod descriptor;
pub mod detect;
pub mod klt;
pub mod pyramid;
pub mod window;

use crate::error::{Error, Result};
use crate::geometry::equirect_unproject;
use descriptor::DESCRIPTOR_BYTES;
use detect::{CellGrid, detect_in_empty_cells};
use klt::{
    Flow, FlowStatus, KltParams, Template, refine_to_templates, track_parallel, track_serial,
};
use pyramid::Pyramid;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::time::Instant;

pub use descriptor::{describe, hamming};

/// Settings of the tracking stage. Pixel sizes are in the frames' own pixels; the defaults
/// suit the standard 2048 x 1024 panoramas and work down to the tiny 512 x 256 ones.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackConfig {
    /// Half window of the KLT patch: the patch is (2 r + 1)² pixels on every pyramid level.
    pub window_radius_px: u32,
    /// Pyramid levels including the full image (4 = OpenCV's maxLevel 3). Fewer are built when
    /// a level's width turns odd or it gets too small for the window.
    pub pyramid_levels: u32,
    /// KLT iterations per level.
    pub max_iterations: u32,
    /// A level's iterations stop when the update is shorter than this (that level's pixels).
    pub epsilon_px: f64,
    /// Smallest eigenvalue of the KLT patch's structure tensor per pixel, (grey levels/px)².
    pub min_eigenvalue: f64,
    /// Largest mean absolute intensity difference (grey levels) of a tracked patch.
    pub max_residual: f64,
    /// Cap on live tracks per frame; also sets the detection grid (twice this many cells, so
    /// that the cap can be met where parts of the view have no texture).
    pub max_features: u32,
    /// Smallest distance in pixels between a new feature and any live one.
    pub min_distance_px: f64,
    /// Smallest Shi–Tomasi score of a new corner, (grey levels/px)² (3x3-averaged tensor).
    pub detect_min_score: f64,
    /// Largest forward–backward error in pixels: tracking a point forward and then back must
    /// land within this of where it started.
    pub fb_threshold_px: f64,
    /// Features are detected and kept only within ±this latitude, degrees.
    pub lat_limit_deg: f64,
    /// A grid cell where detection found no corner is not searched again for this many
    /// frames (sky and blank walls would otherwise be re-scanned on every frame).
    pub barren_cell_cooldown_frames: u32,
    /// Re-detect only once at least this fraction of `max_features` is missing: a search
    /// scans every empty cell of the frame however few tracks it is to replace.
    pub redetect_min_fraction: f64,
    /// Tracks with fewer observations are left out of the result.
    pub min_track_length: u32,
    /// After each frame-to-frame step, refine the position against the feature's patch as
    /// first seen (its anchor template), so that a long track does not drift like a random
    /// walk. A refinement that moves more than `anchor_max_shift_px` from the frame-to-frame
    /// result, or does not match, means the appearance changed: the frame-to-frame position
    /// is kept and the template is taken anew there.
    pub anchor_template: bool,
    pub anchor_max_shift_px: f64,
    /// Compute a descriptor for every track at its first detection.
    pub descriptors: bool,
    /// Use rayon (results are identical either way).
    pub parallel: bool,
}

impl Default for TrackConfig {
    fn default() -> Self {
        TrackConfig {
            window_radius_px: 7,
            pyramid_levels: 4,
            max_iterations: 30,
            epsilon_px: 0.01,
            min_eigenvalue: 1.0,
            max_residual: 30.0,
            max_features: 2000,
            min_distance_px: 6.0,
            detect_min_score: 5.0,
            fb_threshold_px: 0.5,
            lat_limit_deg: 70.0,
            barren_cell_cooldown_frames: 5,
            redetect_min_fraction: 0.02,
            min_track_length: 2,
            anchor_template: true,
            anchor_max_shift_px: 1.0,
            descriptors: true,
            parallel: true,
        }
    }
}

impl TrackConfig {
    /// Checks every field's range; the message names the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::config("track", m));
        if !(1..=32).contains(&self.window_radius_px) {
            return bad(format!(
                "window_radius_px {} not in 1..=32",
                self.window_radius_px
            ));
        }
        if !(1..=10).contains(&self.pyramid_levels) {
            return bad(format!(
                "pyramid_levels {} not in 1..=10",
                self.pyramid_levels
            ));
        }
        if !(1..=1000).contains(&self.max_iterations) {
            return bad(format!(
                "max_iterations {} not in 1..=1000",
                self.max_iterations
            ));
        }
        if !(1..=1_000_000).contains(&self.max_features) {
            return bad(format!(
                "max_features {} not in 1..=1000000",
                self.max_features
            ));
        }
        for (name, value) in [
            ("epsilon_px", self.epsilon_px),
            ("fb_threshold_px", self.fb_threshold_px),
            ("anchor_max_shift_px", self.anchor_max_shift_px),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return bad(format!("{name} {value} must be positive"));
            }
        }
        for (name, value) in [
            ("min_eigenvalue", self.min_eigenvalue),
            ("max_residual", self.max_residual),
            ("min_distance_px", self.min_distance_px),
            ("detect_min_score", self.detect_min_score),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return bad(format!("{name} {value} must be finite and not negative"));
            }
        }
        if !(0.0..=1.0).contains(&self.redetect_min_fraction) {
            return bad(format!(
                "redetect_min_fraction {} not in [0, 1]",
                self.redetect_min_fraction
            ));
        }
        if !(self.lat_limit_deg > 0.0 && self.lat_limit_deg <= 89.0) {
            return bad(format!(
                "lat_limit_deg {} not in (0, 89]",
                self.lat_limit_deg
            ));
        }
        Ok(())
    }

    /// The kernel's settings.
    pub fn klt_params(&self) -> KltParams {
        KltParams {
            window_radius: self.window_radius_px as usize,
            max_iterations: self.max_iterations,
            epsilon_px: self.epsilon_px as f32,
            min_eigenvalue: self.min_eigenvalue as f32,
            max_residual: self.max_residual as f32,
        }
    }

    /// Builds a frame's pyramid with this config's levels and padding.
    pub fn build_pyramid(&self, image: &image::GrayImage) -> Pyramid {
        let r = self.window_radius_px as usize;
        Pyramid::build(
            image,
            self.pyramid_levels as usize,
            r + klt::MARGIN_BEYOND_RADIUS,
            2 * r + 2,
            self.parallel,
        )
    }
}

/// One observation of a track: frame index and DESIGN §2 pixel position (pixel (i, j) has its
/// centre at (i + 0.5, j + 0.5); u in [0, W)).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrackObservation {
    pub frame: u32,
    pub u: f64,
    pub v: f64,
}

/// A feature followed over consecutive frames. `descriptor` describes its first observation
/// (see [`descriptor`]); None when descriptors are switched off.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureTrack {
    /// Unique within a [`TrackSet`], in order of detection (gaps where short tracks were
    /// left out).
    pub id: u32,
    /// One per frame, consecutive frames, in order.
    pub observations: Vec<TrackObservation>,
    pub descriptor: Option<[u8; DESCRIPTOR_BYTES]>,
}

/// What happened on one frame.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FrameTrackStats {
    pub frame: u32,
    /// Live tracks after this frame (tracked on + new).
    pub alive: u32,
    /// Tracks started on this frame.
    pub new: u32,
    /// Tracks ended here by the forward–backward check.
    pub dropped_fb: u32,
    /// Tracks ended here for other reasons: low texture, high residual, left the latitude band.
    pub dropped_other: u32,
    /// Tracks whose anchor template was taken anew here (see [`TrackConfig::anchor_template`]).
    pub reanchored: u32,
    /// Median shift in pixels the anchor refinement applied to the frame-to-frame positions.
    pub anchor_shift_median_px: f64,
    /// Median forward–backward error of the tracks kept, pixels (0 on frame 0).
    pub fb_error_median_px: f64,
    pub decode_ms: f64,
    pub pyramid_ms: f64,
    pub track_ms: f64,
    pub detect_ms: f64,
}

/// Counts and timings of a tracking run.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TrackDiagnostics {
    pub frames: Vec<FrameTrackStats>,
    /// Tracks started (before `min_track_length` filtering).
    pub tracks_started: u32,
    /// Tracks in the result.
    pub tracks_kept: u32,
    /// Mean and largest number of observations of the kept tracks.
    pub mean_track_length: f64,
    pub max_track_length: u32,
    pub total_ms: f64,
}

/// The tracking stage's output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackSet {
    pub width: u32,
    pub height: u32,
    pub tracks: Vec<FeatureTrack>,
    pub diagnostics: TrackDiagnostics,
}

/// Horizontal difference a - b taken the short way round a panorama of `width` columns.
pub fn wrapped_du(a: f64, b: f64, width: f64) -> f64 {
    let d = (a - b).rem_euclid(width);
    if d > 0.5 * width { d - width } else { d }
}

/// Distance between two pixel positions, the short way round the seam.
fn wrapped_distance(a: (f64, f64), b: (f64, f64), width: f64) -> f64 {
    wrapped_du(a.0, b.0, width).hypot(a.1 - b.1)
}

/// Live positions hashed into square buckets of the minimum distance, for spacing checks.
struct SpacingHash {
    cell: f64,
    cols: i64,
    width: f64,
    buckets: HashMap<(i64, i64), Vec<(f64, f64)>>,
}

impl SpacingHash {
    fn new(min_distance: f64, width: f64) -> SpacingHash {
        let cell = min_distance.max(1.0);
        SpacingHash {
            cell,
            cols: (width / cell).ceil().max(1.0) as i64,
            width,
            buckets: HashMap::new(),
        }
    }

    fn key(&self, p: (f64, f64)) -> (i64, i64) {
        (
            ((p.0 / self.cell).floor() as i64).rem_euclid(self.cols),
            (p.1 / self.cell).floor() as i64,
        )
    }

    fn insert(&mut self, p: (f64, f64)) {
        let k = self.key(p);
        self.buckets.entry(k).or_default().push(p);
    }

    fn clear_of(&self, p: (f64, f64), min_distance: f64) -> bool {
        let (kx, ky) = self.key(p);
        for dy in -1..=1 {
            for dx in -1..=1 {
                let k = ((kx + dx).rem_euclid(self.cols), ky + dy);
                if let Some(list) = self.buckets.get(&k)
                    && list
                        .iter()
                        .any(|&q| wrapped_distance(p, q, self.width) < min_distance)
                {
                    return false;
                }
            }
        }
        true
    }
}

/// A decoded frame's pyramid with the time its decoding and building took.
struct BuiltFrame {
    pyramid: Pyramid,
    decode_ms: f64,
    pyramid_ms: f64,
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Tracks features over `n_frames` equirectangular panoramas, decoding each with
/// `load_frame(index)` when it is needed. `progress` receives the fraction done (0–1).
///
/// Errors: an invalid config, a frame that does not load, frames of differing sizes, or
/// frames too small or of odd width (the seam must fall between two columns).
pub fn track_panoramas(
    n_frames: usize,
    load_frame: &(dyn Fn(usize) -> Result<image::GrayImage> + Sync),
    config: &TrackConfig,
    progress: &dyn Fn(f64),
) -> Result<TrackSet> {
    config.validate()?;
    let started = Instant::now();
    if n_frames == 0 {
        return Err(Error::input(
            "frames",
            "tracking needs frames, none were given",
        ));
    }
    let n_frames_u32 = u32::try_from(n_frames).map_err(|_| {
        Error::unsupported(
            "frames",
            format!("tracking: {n_frames} frames are too many"),
        )
    })?;
    let r = config.window_radius_px as usize;
    let load = |index: usize, size: (u32, u32)| -> Result<BuiltFrame> {
        let t = Instant::now();
        let img = load_frame(index)?;
        let decode_ms = ms_since(t);
        if (img.width(), img.height()) != size {
            return Err(Error::input(
                "frames",
                format!(
                    "tracking: frame {index} is {}x{}, frame 0 is {}x{}",
                    img.width(),
                    img.height(),
                    size.0,
                    size.1
                ),
            ));
        }
        let t = Instant::now();
        let pyramid = config.build_pyramid(&img);
        Ok(BuiltFrame {
            pyramid,
            decode_ms,
            pyramid_ms: ms_since(t),
        })
    };

    // Frame 0 fixes the size.
    let t = Instant::now();
    let first = load_frame(0)?;
    let first_decode_ms = ms_since(t);
    let (w, h) = (first.width(), first.height());
    let min_h = (4 * r + 4) as u32;
    if w % 2 != 0 || h < min_h || w < 2 * min_h {
        return Err(Error::input(
            "frames",
            format!(
                "tracking: frame 0 is {w}x{h}: need an even width and at least {}x{min_h} \
                 pixels for a {}-pixel window",
                2 * min_h,
                2 * r + 1
            ),
        ));
    }
    let size = (w, h);
    let t = Instant::now();
    let mut prev = BuiltFrame {
        pyramid: config.build_pyramid(&first),
        decode_ms: first_decode_ms,
        pyramid_ms: 0.0,
    };
    prev.pyramid_ms = ms_since(t);
    drop(first);

    let (wf, hf) = (f64::from(w), f64::from(h));
    let lat_limit = config.lat_limit_deg.to_radians();
    let band_area = wf * hf * (2.0 / std::f64::consts::PI) * lat_limit.sin();
    let cell_px = (band_area / (2.0 * f64::from(config.max_features)))
        .sqrt()
        .max(config.min_distance_px);
    let grid = CellGrid::new(w as usize, h as usize, cell_px, lat_limit, r + 2);
    let params = config.klt_params();
    let run_klt = |a: &Pyramid, b: &Pyramid, pts: &[(f64, f64)]| -> Vec<Flow> {
        if config.parallel {
            track_parallel(a, b, pts, None, &params)
        } else {
            track_serial(a, b, pts, None, &params)
        }
    };
    let in_band = |v: f64| ((0.5 - v / hf) * std::f64::consts::PI).abs() <= lat_limit;

    let mut tracks: Vec<FeatureTrack> = Vec::new();
    // Anchor templates of the live tracks, by index into `tracks`.
    let mut templates: HashMap<usize, Template> = HashMap::new();
    // Live tracks: index into `tracks` and current position.
    let mut alive: Vec<(usize, (f64, f64))> = Vec::new();
    let mut stats: Vec<FrameTrackStats> = (0..n_frames_u32)
        .map(|frame| FrameTrackStats {
            frame,
            ..Default::default()
        })
        .collect();
    stats[0].decode_ms = prev.decode_ms;
    stats[0].pyramid_ms = prev.pyramid_ms;

    // Re-detection in empty cells of `pyr`, spaced from the live tracks, up to the cap.
    let redetect = |pyr: &Pyramid,
                    frame: u32,
                    alive: &mut Vec<(usize, (f64, f64))>,
                    tracks: &mut Vec<FeatureTrack>,
                    templates: &mut HashMap<usize, Template>,
                    barren_until: &mut Vec<u32>|
     -> u32 {
        let budget = (config.max_features as usize).saturating_sub(alive.len());
        let min_batch = (config.redetect_min_fraction * f64::from(config.max_features)).ceil();
        if budget == 0 || (budget as f64) < min_batch {
            return 0;
        }
        // Cells cooling down after a barren search count as occupied for this search.
        let mut occupied: Vec<bool> = barren_until.iter().map(|&f| frame < f).collect();
        let mut spacing = SpacingHash::new(config.min_distance_px, wf);
        for &(_, p) in alive.iter() {
            if let Some(c) = grid.cell_of(p.0, p.1) {
                occupied[c] = true;
            }
            spacing.insert(p);
        }
        let mut candidates = detect_in_empty_cells(
            &pyr.levels[0],
            &grid,
            &occupied,
            config.detect_min_score as f32,
            config.parallel,
        );
        let mut searched = occupied.iter().map(|o| !o).collect::<Vec<bool>>();
        for c in &candidates {
            searched[c.cell] = false;
        }
        for (cell, barren) in searched.into_iter().enumerate() {
            if barren {
                barren_until[cell] = frame.saturating_add(config.barren_cell_cooldown_frames);
            }
        }
        // Strongest first; ties by position, so the order never depends on threads.
        candidates.sort_by(|a, b| {
            b.score
                .total_cmp(&a.score)
                .then(a.v.total_cmp(&b.v))
                .then(a.u.total_cmp(&b.u))
        });
        let mut chosen = Vec::new();
        for c in candidates {
            if chosen.len() == budget {
                break;
            }
            if spacing.clear_of((c.u, c.v), config.min_distance_px) {
                spacing.insert((c.u, c.v));
                chosen.push((c.u, c.v));
            }
        }
        let describe_one = |&(u, v): &(f64, f64)| describe(pyr, u, v);
        let descriptors: Vec<Option<[u8; DESCRIPTOR_BYTES]>> = if !config.descriptors {
            vec![None; chosen.len()]
        } else if config.parallel {
            chosen.par_iter().map(|p| Some(describe_one(p))).collect()
        } else {
            chosen.iter().map(|p| Some(describe_one(p))).collect()
        };
        for (&(u, v), descriptor) in chosen.iter().zip(descriptors) {
            if config.anchor_template {
                templates.insert(tracks.len(), Template::sample(pyr, (u, v), r));
            }
            alive.push((tracks.len(), (u, v)));
            tracks.push(FeatureTrack {
                id: tracks.len() as u32,
                observations: vec![TrackObservation { frame, u, v }],
                descriptor,
            });
        }
        chosen.len() as u32
    };

    let mut barren_until = vec![0u32; grid.len()];
    let t = Instant::now();
    stats[0].new = redetect(
        &prev.pyramid,
        0,
        &mut alive,
        &mut tracks,
        &mut templates,
        &mut barren_until,
    );
    stats[0].detect_ms = ms_since(t);
    stats[0].alive = alive.len() as u32;
    progress(if n_frames == 1 { 1.0 } else { 0.0 });

    let mut cur = if n_frames > 1 {
        Some(load(1, size)?)
    } else {
        None
    };
    for (i, st) in stats.iter_mut().enumerate().skip(1) {
        let Some(this) = cur.take() else { break };
        st.decode_ms = this.decode_ms;
        st.pyramid_ms = this.pyramid_ms;
        let step = |alive: &mut Vec<(usize, (f64, f64))>,
                    tracks: &mut Vec<FeatureTrack>,
                    templates: &mut HashMap<usize, Template>,
                    barren_until: &mut Vec<u32>,
                    st: &mut FrameTrackStats| {
            let t = Instant::now();
            let pts: Vec<(f64, f64)> = alive.iter().map(|a| a.1).collect();
            let fwd = run_klt(&prev.pyramid, &this.pyramid, &pts);
            let fwd_pts: Vec<(f64, f64)> = fwd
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
            let bwd = run_klt(&this.pyramid, &prev.pyramid, &fwd_pts);
            // Anchor refinement of every forward result against its track's first patch.
            let anchored: Option<Vec<Flow>> = config.anchor_template.then(|| {
                let tpls: Vec<&Template> = alive.iter().map(|(ti, _)| &templates[ti]).collect();
                refine_to_templates(&this.pyramid, &tpls, &fwd_pts, &params)
            });
            let mut kept = Vec::with_capacity(alive.len());
            let mut fb_errors = Vec::with_capacity(alive.len());
            let mut shifts = Vec::with_capacity(alive.len());
            for (k, &(ti, p)) in alive.iter().enumerate() {
                let (f, b) = (&fwd[k], &bwd[k]);
                if f.status != FlowStatus::Tracked || !in_band(f.v) {
                    st.dropped_other += 1;
                    continue;
                }
                let fb = if b.status == FlowStatus::Tracked {
                    wrapped_distance((b.u, b.v), p, wf)
                } else {
                    f64::INFINITY
                };
                if fb > config.fb_threshold_px {
                    st.dropped_fb += 1;
                    continue;
                }
                fb_errors.push(fb);
                let mut pos = (f.u, f.v);
                if let Some(anchored) = &anchored {
                    let g = &anchored[k];
                    let shift = wrapped_distance((g.u, g.v), pos, wf);
                    if g.status == FlowStatus::Tracked
                        && shift <= config.anchor_max_shift_px
                        && in_band(g.v)
                    {
                        shifts.push(shift);
                        pos = (g.u, g.v);
                    } else {
                        st.reanchored += 1;
                        templates.insert(ti, Template::sample(&this.pyramid, pos, r));
                    }
                }
                tracks[ti].observations.push(TrackObservation {
                    frame: st.frame,
                    u: pos.0,
                    v: pos.1,
                });
                kept.push((ti, pos));
            }
            if config.anchor_template {
                let live: std::collections::HashSet<usize> =
                    kept.iter().map(|&(ti, _)| ti).collect();
                templates.retain(|ti, _| live.contains(ti));
            }
            st.anchor_shift_median_px = median(&mut shifts);
            *alive = kept;
            st.fb_error_median_px = median(&mut fb_errors);
            st.track_ms = ms_since(t);
            let t = Instant::now();
            st.new = redetect(
                &this.pyramid,
                st.frame,
                alive,
                tracks,
                templates,
                barren_until,
            );
            st.detect_ms = ms_since(t);
            st.alive = alive.len() as u32;
        };
        let next = if config.parallel {
            let (next, ()) = rayon::join(
                || (i + 1 < n_frames).then(|| load(i + 1, size)),
                || {
                    step(
                        &mut alive,
                        &mut tracks,
                        &mut templates,
                        &mut barren_until,
                        st,
                    )
                },
            );
            next
        } else {
            step(
                &mut alive,
                &mut tracks,
                &mut templates,
                &mut barren_until,
                st,
            );
            (i + 1 < n_frames).then(|| load(i + 1, size))
        };
        cur = next.transpose()?;
        prev = this;
        progress(i as f64 / (n_frames - 1) as f64);
        tracing::trace!(frame = i, alive = alive.len(), "tracked");
    }

    let tracks_started = tracks.len() as u32;
    tracks.retain(|t| t.observations.len() >= config.min_track_length as usize);
    let lengths: Vec<usize> = tracks.iter().map(|t| t.observations.len()).collect();
    let diagnostics = TrackDiagnostics {
        frames: stats,
        tracks_started,
        tracks_kept: tracks.len() as u32,
        mean_track_length: if lengths.is_empty() {
            0.0
        } else {
            lengths.iter().sum::<usize>() as f64 / lengths.len() as f64
        },
        max_track_length: lengths.iter().copied().max().unwrap_or(0) as u32,
        total_ms: ms_since(started),
    };
    tracing::debug!(
        tracks = diagnostics.tracks_kept,
        mean_length = diagnostics.mean_track_length,
        ms = diagnostics.total_ms,
        "tracking done"
    );
    Ok(TrackSet {
        width: w,
        height: h,
        tracks,
        diagnostics,
    })
}

/// Median of a list (0 for an empty one); reorders the list.
fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mid = values.len() / 2;
    let (_, m, _) = values.select_nth_unstable_by(mid, f64::total_cmp);
    *m
}

/// Unit bearing in the camera frame of an observation (for the stages that consume tracks).
pub fn observation_bearing(
    obs: &TrackObservation,
    width: u32,
    height: u32,
) -> nalgebra::Vector3<f64> {
    equirect_unproject(obs.u, obs.v, f64::from(width), f64::from(height))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn default_config_is_valid_and_bad_ones_are_named() {
        TrackConfig::default().validate().expect("default");
        let c = TrackConfig {
            fb_threshold_px: -1.0,
            ..Default::default()
        };
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("fb_threshold_px"), "{e}");
        let c = TrackConfig {
            lat_limit_deg: f64::NAN,
            ..Default::default()
        };
        assert!(c.validate().is_err());
        let json = serde_json::to_string(&TrackConfig::default()).expect("json");
        let back: TrackConfig = serde_json::from_str(&json).expect("parse");
        assert_eq!(back, TrackConfig::default());
        let partial: TrackConfig = serde_json::from_str(r#"{"max_features": 50}"#).expect("parse");
        assert_eq!(partial.max_features, 50);
        assert!(serde_json::from_str::<TrackConfig>(r#"{"max_feature": 50}"#).is_err());
    }

    #[test]
    fn bad_frames_are_errors() {
        let cfg = TrackConfig::default();
        let e = track_panoramas(0, &|_| unreachable!(), &cfg, &|_| {});
        assert!(e.is_err());
        let odd = |_: usize| Ok(image::GrayImage::new(257, 128));
        assert!(track_panoramas(2, &odd, &cfg, &|_| {}).is_err());
        let sizes = |i: usize| Ok(image::GrayImage::new(256 + 2 * i as u32, 128));
        let e = track_panoramas(2, &sizes, &cfg, &|_| {})
            .unwrap_err()
            .to_string();
        assert!(e.contains("frame 1"), "{e}");
        let failing = |i: usize| {
            if i == 0 {
                Ok(image::GrayImage::new(256, 128))
            } else {
                Err(Error::invalid("frame 1", "does not decode"))
            }
        };
        let e = track_panoramas(3, &failing, &cfg, &|_| {})
            .unwrap_err()
            .to_string();
        assert!(e.contains("does not decode"), "{e}");
    }

    proptest! {
        #[test]
        fn wrapped_du_is_short_and_consistent(a in 0.0f64..512.0, b in 0.0f64..512.0, k in -3i32..3) {
            let d = wrapped_du(a, b, 512.0);
            prop_assert!(d.abs() <= 256.0 + 1e-9);
            let d2 = wrapped_du(a + 512.0 * f64::from(k), b, 512.0);
            prop_assert!((d - d2).abs() < 1e-6 || (d.abs() - 256.0).abs() < 1e-6);
            prop_assert!(((b + d) - a).rem_euclid(512.0).min((a - (b + d)).rem_euclid(512.0)) < 1e-6);
        }

        #[test]
        fn spacing_hash_sees_neighbours_across_the_seam(u in 0.0f64..512.0, v in 10.0f64..100.0,
                                                        du in -5.0f64..5.0, dv in -5.0f64..5.0) {
            let mut h = SpacingHash::new(8.0, 512.0);
            h.insert((u, v));
            let q = ((u + du).rem_euclid(512.0), v + dv);
            let close = du.hypot(dv) < 8.0;
            prop_assert_eq!(h.clear_of(q, 8.0), !close);
        }
    }
}
