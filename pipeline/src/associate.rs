//! 2D-3D association (DESIGN §4 step 4, the paper's Eq. 3 and its outlier removal): for each
//! tracked feature, the scan point that was looking at it while the camera saw it.
//!
//! A scan point `X(t)` measured at time `t` lies, in the camera frame of that same instant, at
//! `p_C = R X + T`; so association needs no pose at all, only the feature's pixel position at
//! `t`. In [`AssociationWindow::Exposure`] mode (the paper) that is the observed pixel and `t`
//! ranges over the frame's exposure; in [`AssociationWindow::FrameInterval`] mode (the
//! default, which measures better: every scan point belongs to some window, so far more
//! features are anchored) `t` ranges over the whole interval between two consecutive frames and
//! the feature's pixel is interpolated linearly between them.
//!
//! The scan's structure keeps this fast: points are sorted by time, so a window is one slice,
//! and only that slice is projected and put into a small pixel grid.

use crate::error::{Error, Result};
use crate::frames::FrameInfo;
use crate::geometry::{equirect_project, equirect_unproject};
use crate::pose::{Camera, Pose, Scanner};
use crate::scan::Scan;
use crate::track::TrackSet;
use nalgebra::{Isometry3, Point3, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::f64::consts::PI;

/// Which scan points may anchor a feature observed in a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AssociationWindow {
    /// Points measured during the frame's exposure, compared with the observed pixel (Eq. 3).
    Exposure,
    /// Points measured between two consecutive frames' exposure midpoints, compared with the
    /// feature's pixel interpolated to each point's own time.
    FrameInterval,
}

/// Settings of the association stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AssociateConfig {
    pub window: AssociationWindow,
    /// Largest angular distance between a feature and its scan point, in pixels of the
    /// panorama's row spacing (π / height radians).
    pub max_distance_px: f64,
    /// Features whose scan point reflects less than this (intensity in [0, 1]) are dropped.
    pub min_intensity: f32,
    /// Largest range slope `|Δr| / (r Δθ)` between a point's neighbours along its profile and
    /// across to the next profiles (the paper's `∂‖X(t)‖/∂t > T_o`, scaled by the constant beam
    /// rate): beyond it the point sits on a depth edge or in foliage. 3.7 = tan 75°.
    pub max_range_slope: f64,
    /// How many points either side along the profile (and rows across to the neighbouring
    /// profiles) the range-slope and gap tests look at: a feature's tracking window spans
    /// several pixels, so a depth step a few points away already moves it.
    pub edge_window: u32,
    /// Points closer than this are the rig itself or noise.
    pub min_range_m: f64,
    /// Interpolate the 3D point along the profile to the feature's exact direction.
    pub subpixel: bool,
    /// Features closer to a pole than this (degrees of latitude from it) are not associated:
    /// the equirectangular grid degenerates there.
    pub pole_margin_deg: f64,
}

impl Default for AssociateConfig {
    fn default() -> Self {
        AssociateConfig {
            window: AssociationWindow::FrameInterval,
            max_distance_px: 1.5,
            min_intensity: 0.03,
            max_range_slope: 3.7,
            edge_window: 3,
            min_range_m: 0.3,
            subpixel: true,
            pole_margin_deg: 5.0,
        }
    }
}

/// One 2D-3D pair: feature track `track` (an index into `TrackSet::tracks`) was seen by the
/// scanner at `time_s`, at `point_camera` in the camera frame of that instant.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pair {
    pub track: u32,
    pub time_s: f64,
    pub point_camera: [f64; 3],
    /// The scan point nearest to the feature.
    pub scan_index: u32,
    /// Frame slot (index into the frames slice) whose window held the point.
    pub frame_slot: u32,
    /// Angular distance from the feature to the nearest scan point, in pixels.
    pub distance_px: f64,
}

/// Counts that say how association went.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct AssociateDiagnostics {
    pub scan_points_in_windows: usize,
    /// Feature windows with a scan point within the distance threshold.
    pub candidates: usize,
    pub rejected_intensity: usize,
    pub rejected_range_slope: usize,
    pub rejected_edge: usize,
    pub pairs: usize,
    /// Pairs per frame slot.
    pub pairs_per_frame: Vec<u32>,
    pub median_distance_px: f64,
}

/// The output of association.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Associations {
    pub pairs: Vec<Pair>,
    pub diagnostics: AssociateDiagnostics,
}

/// One feature observation reduced to what association needs.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Obs2d {
    pub slot: usize,
    pub u: f64,
    pub v: f64,
}

/// Maps each track's observations to frame slots (positions in `frames`), sorted by slot;
/// observations of frames not in the list are dropped.
pub(crate) fn track_observations(frames: &[FrameInfo], tracks: &TrackSet) -> Vec<Vec<Obs2d>> {
    let slot_of: HashMap<u32, usize> = frames
        .iter()
        .enumerate()
        .map(|(s, f)| (f.index, s))
        .collect();
    tracks
        .tracks
        .iter()
        .map(|t| {
            let mut obs: Vec<Obs2d> = t
                .observations
                .iter()
                .filter(|o| o.u.is_finite() && o.v.is_finite())
                .filter_map(|o| {
                    slot_of.get(&o.frame).map(|&slot| Obs2d {
                        slot,
                        u: o.u,
                        v: o.v,
                    })
                })
                .collect();
            obs.sort_by_key(|o| o.slot);
            obs.dedup_by_key(|o| o.slot);
            obs
        })
        .collect()
}

/// Eq. 3 plus outlier removal: anchors tracked features to scan points. The scan must be in
/// the scanner frame L, carry per-point time and be sorted by time (as `Capture::open` leaves
/// it); frames' times must be on the scanner's clock. Windows are associated in parallel;
/// the result is that of [`associate_serial`] exactly (windows are independent and merged in
/// order).
pub fn associate(
    scan: &Scan,
    frames: &[FrameInfo],
    tracks: &TrackSet,
    extrinsic_camera_scanner: &Pose<Camera, Scanner>,
    config: &AssociateConfig,
) -> Result<Associations> {
    associate_tracks(
        scan,
        frames,
        tracks,
        extrinsic_camera_scanner.isometry(),
        config,
        Exec::Parallel,
    )
}

/// The serial reference of [`associate`]: one window after the other on the calling thread.
pub fn associate_serial(
    scan: &Scan,
    frames: &[FrameInfo],
    tracks: &TrackSet,
    extrinsic_camera_scanner: &Pose<Camera, Scanner>,
    config: &AssociateConfig,
) -> Result<Associations> {
    associate_tracks(
        scan,
        frames,
        tracks,
        extrinsic_camera_scanner.isometry(),
        config,
        Exec::Serial,
    )
}

/// [`associate`] and [`associate_serial`]: the tracks' observations, associated as `exec` says.
fn associate_tracks(
    scan: &Scan,
    frames: &[FrameInfo],
    tracks: &TrackSet,
    extrinsic_camera_scanner: &Isometry3<f64>,
    config: &AssociateConfig,
    exec: Exec,
) -> Result<Associations> {
    let obs = track_observations(frames, tracks);
    let size = (f64::from(tracks.width), f64::from(tracks.height));
    associate_observations(
        scan,
        frames,
        &obs,
        size,
        extrinsic_camera_scanner,
        config,
        exec,
    )
}

/// How the windows of one association run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Exec {
    Serial,
    Parallel,
}

/// [`associate`] on observations already mapped to frame slots.
pub(crate) fn associate_observations(
    scan: &Scan,
    frames: &[FrameInfo],
    obs: &[Vec<Obs2d>],
    (width, height): (f64, f64),
    extrinsic: &Isometry3<f64>,
    config: &AssociateConfig,
    exec: Exec,
) -> Result<Associations> {
    config.validate()?;
    if !(width > 0.0 && height > 0.0) {
        return Err(Error::input(
            "tracks",
            format!("association: the tracks' image size {width}x{height} is empty"),
        ));
    }
    let Some(times) = scan.time_s.as_deref() else {
        return Err(Error::input(
            "scan",
            "association: the scan has no per-point time",
        ));
    };
    if scan.first_time_reversal().is_some() {
        return Err(Error::input(
            "scan",
            "association: scan points are not sorted by time",
        ));
    }
    if frames.len() < 2 {
        return Err(Error::input(
            "frames",
            format!(
                "association: {} frame(s); motion needs at least 2",
                frames.len()
            ),
        ));
    }
    let (Some(&s0), Some(&s1)) = (times.first(), times.last()) else {
        return Err(Error::input("scan", "association: the scan is empty"));
    };
    let f0 = frames[0].t_start_s;
    let f1 = frames[frames.len() - 1].t_start_s + frames[frames.len() - 1].exposure_s;
    if f1 < s0 || f0 > s1 {
        return Err(Error::input(
            "frames and scan",
            format!(
                "association: frames ({f0:.3}..{f1:.3} s) and scan ({s0:.3}..{s1:.3} s) do not \
                 overlap in time"
            ),
        ));
    }
    let ctx = Context::new(scan, times, extrinsic, width, height, config);

    // Windows: (slot, t_begin, t_end); in interval mode, slot i covers [mid_i, mid_{i+1}).
    let windows: Vec<(usize, f64, f64)> = match config.window {
        AssociationWindow::Exposure => frames
            .iter()
            .enumerate()
            .map(|(i, f)| (i, f.t_start_s, f.t_start_s + f.exposure_s))
            .collect(),
        AssociationWindow::FrameInterval => frames
            .windows(2)
            .enumerate()
            .map(|(i, w)| (i, w[0].t_mid_s(), w[1].t_mid_s()))
            .collect(),
    };
    // Tracks present in each window: interval mode needs the track at both ends.
    let mut by_slot: Vec<Vec<(u32, Obs2d, Obs2d)>> = vec![Vec::new(); frames.len()];
    for (k, o) in obs.iter().enumerate() {
        for (j, a) in o.iter().enumerate() {
            match config.window {
                AssociationWindow::Exposure => by_slot[a.slot].push((k as u32, *a, *a)),
                AssociationWindow::FrameInterval => {
                    if let Some(b) = o.get(j + 1)
                        && b.slot == a.slot + 1
                    {
                        by_slot[a.slot].push((k as u32, *a, *b));
                    }
                }
            }
        }
    }
    let one = |&(slot, tb, te): &(usize, f64, f64)| {
        let lo = times.partition_point(|&t| t < tb);
        let hi = times.partition_point(|&t| t < te);
        ctx.window(slot, lo, hi, tb, te, &by_slot[slot])
    };
    let results: Vec<(Vec<Pair>, Counts)> = match exec {
        Exec::Serial => windows.iter().map(one).collect(),
        Exec::Parallel => windows.par_iter().map(one).collect(),
    };
    let mut pairs = Vec::new();
    let mut diag = AssociateDiagnostics {
        pairs_per_frame: vec![0; frames.len()],
        ..Default::default()
    };
    for (p, c) in results {
        diag.scan_points_in_windows += c.points;
        diag.candidates += c.candidates;
        diag.rejected_intensity += c.intensity;
        diag.rejected_range_slope += c.slope;
        diag.rejected_edge += c.edge;
        for q in &p {
            diag.pairs_per_frame[q.frame_slot as usize] += 1;
        }
        pairs.extend(p);
    }
    diag.pairs = pairs.len();
    let mut d: Vec<f64> = pairs.iter().map(|p| p.distance_px).collect();
    d.sort_by(f64::total_cmp);
    diag.median_distance_px = d.get(d.len() / 2).copied().unwrap_or(f64::NAN);
    tracing::info!(
        pairs = diag.pairs,
        candidates = diag.candidates,
        rejected_slope = diag.rejected_range_slope,
        rejected_intensity = diag.rejected_intensity,
        "association done"
    );
    Ok(Associations {
        pairs,
        diagnostics: diag,
    })
}

impl AssociateConfig {
    /// Checks every setting; the error names it.
    pub fn validate(&self) -> Result<()> {
        let r = crate::config::Rules::new("associate");
        r.positive("max_distance_px", self.max_distance_px)?;
        r.positive("max_range_slope", self.max_range_slope)?;
        if !self.min_range_m.is_finite() {
            return Err(r.fail(format!(
                "min_range_m must be finite, got {}",
                self.min_range_m
            )));
        }
        if !(0.0..90.0).contains(&self.pole_margin_deg) {
            return Err(r.fail(format!(
                "pole_margin_deg must be in [0, 90), got {}",
                self.pole_margin_deg
            )));
        }
        if !self.min_intensity.is_finite() {
            return Err(r.fail(format!(
                "min_intensity must be finite, got {}",
                self.min_intensity
            )));
        }
        Ok(())
    }
}

#[derive(Default)]
struct Counts {
    points: usize,
    candidates: usize,
    intensity: usize,
    slope: usize,
    edge: usize,
}

struct Context<'a> {
    scan: &'a Scan,
    times: &'a [f64],
    extrinsic: &'a Isometry3<f64>,
    width: f64,
    height: f64,
    rad_per_px: f64,
    config: &'a AssociateConfig,
    /// Start index of each column run (points of one profile), for cross-profile neighbours.
    column_runs: Vec<(u32, usize, usize)>,
}

impl<'a> Context<'a> {
    fn new(
        scan: &'a Scan,
        times: &'a [f64],
        extrinsic: &'a Isometry3<f64>,
        width: f64,
        height: f64,
        config: &'a AssociateConfig,
    ) -> Self {
        let mut column_runs = Vec::new();
        if let Some(cols) = &scan.column {
            let mut start = 0;
            for i in 1..=cols.len() {
                if i == cols.len() || cols[i] != cols[start] {
                    column_runs.push((cols[start], start, i));
                    start = i;
                }
            }
        }
        Context {
            scan,
            times,
            extrinsic,
            width,
            height,
            rad_per_px: PI / height,
            config,
            column_runs,
        }
    }

    fn camera_point(&self, i: usize) -> Vector3<f64> {
        let p = self.scan.points[i];
        (self.extrinsic * Point3::new(p[0], p[1], p[2])).coords
    }

    /// Whether `j` and `i` are neighbours along one profile.
    fn same_profile_neighbour(&self, i: usize, j: usize) -> bool {
        match (&self.scan.row, &self.scan.column) {
            (Some(r), Some(c)) => c[i] == c[j] && r[i].abs_diff(r[j]) == 1,
            _ => {
                // Without a grid, consecutive points close in time are neighbours.
                let dt = (self.times[i] - self.times[j]).abs();
                let k = i.min(j);
                let typical = if k >= 1 {
                    self.times[k] - self.times[k - 1]
                } else {
                    dt
                };
                dt <= 3.0 * typical.max(1e-9)
            }
        }
    }

    /// Range slope `|Δr| / (r Δθ)` between two points around a centre of range `r`.
    fn slope(&self, a: usize, b: usize, r: f64) -> f64 {
        let pa = self.camera_point(a);
        let pb = self.camera_point(b);
        let (ra, rb) = (pa.norm(), pb.norm());
        let angle = pa.angle(&pb).max(1e-9);
        (ra - rb).abs() / (r * angle)
    }

    /// The point of the same row in column `col`, if that column exists.
    fn point_in_column(&self, col: u32, row: u32) -> Option<usize> {
        let rows = self.scan.row.as_ref()?;
        let k = self.column_runs.partition_point(|c| c.0 < col);
        let &(c, s, e) = self.column_runs.get(k)?;
        if c != col {
            return None;
        }
        let r = &rows[s..e];
        let idx = r.partition_point(|&x| x < row);
        (idx < r.len() && r[idx] == row).then_some(s + idx)
    }

    /// Outlier tests of the paper at scan point `j`; a rejection is counted by its reason.
    fn check_point(&self, j: usize, c: &mut Counts) -> bool {
        let n = self.scan.points.len();
        if let Some(int) = &self.scan.intensity
            && int[j] < self.config.min_intensity
        {
            c.intensity += 1;
            return false;
        }
        let r = self.camera_point(j).norm();
        if r < self.config.min_range_m {
            c.edge += 1;
            return false;
        }
        // Temporal neighbours along the profile, `edge_window` either side: all must exist (a
        // dropped ray is an edge) and lie on a surface without a depth step.
        let k = self.config.edge_window.max(1) as usize;
        if j < k || j + k >= n {
            c.edge += 1;
            return false;
        }
        let mut slope: f64 = 0.0;
        for d in 1..=k {
            for i in [j - d, j + d] {
                if !self.same_profile_neighbour(i, if i < j { i + 1 } else { i - 1 }) {
                    c.edge += 1;
                    return false;
                }
                slope = slope.max(self.slope(j, i, r));
            }
        }
        // Across profiles: the same rows in the neighbouring columns, where they exist.
        if let (Some(rows), Some(cols)) = (&self.scan.row, &self.scan.column) {
            for dc in [-1i64, 1] {
                let col = i64::from(cols[j]) + dc;
                for dr in -(k as i64)..=(k as i64) {
                    let row = i64::from(rows[j]) + dr;
                    if col >= 0
                        && row >= 0
                        && let Some(i) = self.point_in_column(col as u32, row as u32)
                    {
                        slope = slope.max(self.slope(j, i, r));
                    }
                }
            }
        }
        if !slope.is_finite() || slope > self.config.max_range_slope {
            c.slope += 1;
            return false;
        }
        true
    }

    /// Associates every track of one window `[lo, hi)` of scan points; the feature moves
    /// linearly from `a` at `tf0` to `b` at `tf1`.
    fn window(
        &self,
        slot: usize,
        lo: usize,
        hi: usize,
        tf0: f64,
        tf1: f64,
        tracks: &[(u32, Obs2d, Obs2d)],
    ) -> (Vec<Pair>, Counts) {
        let mut counts = Counts {
            points: hi - lo,
            ..Default::default()
        };
        let mut pairs = Vec::new();
        if hi <= lo || tracks.is_empty() {
            return (pairs, counts);
        }
        let thr = self.config.max_distance_px;
        let cell = (2.0 * thr).max(2.0);
        let (w, h) = (self.width, self.height);
        let ncu = (w / cell).ceil() as i64;
        // Bearings and grid of the window's points.
        let bearings: Vec<Vector3<f64>> = (lo..hi).map(|i| self.camera_point(i)).collect();
        let mut grid: HashMap<(i64, i64), Vec<u32>> = HashMap::new();
        for (k, b) in bearings.iter().enumerate() {
            if b.norm() < self.config.min_range_m {
                continue;
            }
            let (u, v) = equirect_project(b, w, h);
            let key = (
                ((u / cell).floor() as i64).rem_euclid(ncu),
                (v / cell).floor() as i64,
            );
            grid.entry(key).or_default().push(k as u32);
        }
        let pole = (90.0 - self.config.pole_margin_deg).to_radians();
        let span = (tf1 - tf0).max(1e-12);
        for &(track, a, b) in tracks {
            // Unwrap b's column next to a's.
            let mut bu = b.u;
            if bu - a.u > w / 2.0 {
                bu -= w;
            } else if a.u - bu > w / 2.0 {
                bu += w;
            }
            let lat_a = (0.5 - a.v / h) * PI;
            let lat_b = (0.5 - b.v / h) * PI;
            if lat_a.abs() > pole || lat_b.abs() > pole {
                continue;
            }
            let feature_at = |t: f64| {
                let s = ((t - tf0) / span).clamp(0.0, 1.0);
                equirect_unproject(a.u + s * (bu - a.u), a.v + s * (b.v - a.v), w, h)
            };
            let coslat = lat_a.abs().max(lat_b.abs()).cos().max(0.05);
            let du = thr / coslat;
            let (u0, u1) = (a.u.min(bu) - du, a.u.max(bu) + du);
            let (v0, v1) = (a.v.min(b.v) - thr, a.v.max(b.v) + thr);
            let mut best: Option<(usize, f64)> = None;
            let (cu0, cu1) = ((u0 / cell).floor() as i64, (u1 / cell).floor() as i64);
            let (cv0, cv1) = ((v0 / cell).floor() as i64, (v1 / cell).floor() as i64);
            for cu in cu0..=cu1.min(cu0 + ncu - 1) {
                for cv in cv0..=cv1 {
                    let Some(list) = grid.get(&(cu.rem_euclid(ncu), cv)) else {
                        continue;
                    };
                    for &k in list {
                        let i = lo + k as usize;
                        let f = feature_at(self.times[i]);
                        let d = bearings[k as usize].angle(&f) / self.rad_per_px;
                        if d <= thr && best.is_none_or(|(_, bd)| d < bd) {
                            best = Some((i, d));
                        }
                    }
                }
            }
            let Some((j, dist)) = best else { continue };
            counts.candidates += 1;
            if !self.check_point(j, &mut counts) {
                continue;
            }
            let (time_s, point) = if self.config.subpixel {
                self.subpixel(j, &feature_at)
            } else {
                (self.times[j], self.camera_point(j))
            };
            if !point.iter().all(|c| c.is_finite()) {
                counts.edge += 1;
                continue;
            }
            pairs.push(Pair {
                track,
                time_s,
                point_camera: [point.x, point.y, point.z],
                scan_index: j as u32,
                frame_slot: slot as u32,
                distance_px: dist,
            });
        }
        (pairs, counts)
    }

    /// Along the profile through `j`: the interpolated point closest in direction to `f`, as
    /// (time, range, angle to `f`).
    fn closest_on_profile(&self, j: usize, f: &Vector3<f64>) -> (f64, f64, f64) {
        let pj = self.camera_point(j);
        let mut best = (self.times[j], pj.norm(), pj.angle(f));
        let n = self.scan.points.len();
        for k in [j.wrapping_sub(1), j + 1] {
            if k >= n || !self.same_profile_neighbour(j, k) {
                continue;
            }
            let pk = self.camera_point(k);
            let (d0, d1) = (pj.normalize(), pk.normalize());
            let e = d1 - d0;
            let s = ((f - d0).dot(&e) / e.norm_squared().max(1e-18)).clamp(0.0, 1.0);
            let ang = (d0 + s * e).normalize().angle(f);
            if ang < best.2 {
                let t = self.times[j] + s * (self.times[k] - self.times[j]);
                let r = pj.norm() + s * (pk.norm() - pj.norm());
                best = (t, r, ang);
            }
        }
        best
    }

    /// The point of column `col` nearest in direction to `f`, searched around row `row`.
    fn nearest_in_column(&self, col: u32, row: u32, f: &Vector3<f64>) -> Option<usize> {
        let rows = self.scan.row.as_ref()?;
        let k = self.column_runs.partition_point(|c| c.0 < col);
        let &(c, s, e) = self.column_runs.get(k)?;
        if c != col {
            return None;
        }
        let idx = s + rows[s..e].partition_point(|&x| x < row);
        let lo = idx.saturating_sub(4).max(s);
        let hi = (idx + 4).min(e);
        (lo..hi).min_by(|&a, &b| {
            let da = self.camera_point(a).angle(f);
            let db = self.camera_point(b).angle(f);
            da.total_cmp(&db)
        })
    }

    /// The feature's 3D point: on the feature's own ray, at the range interpolated along the
    /// profile through `j` and, when the feature lies between it and a neighbouring profile,
    /// across to that profile; the time is that of the nearest profile's closest point.
    fn subpixel(&self, j: usize, feature_at: &dyn Fn(f64) -> Vector3<f64>) -> (f64, Vector3<f64>) {
        let f = feature_at(self.times[j]);
        let (t, r, ang) = self.closest_on_profile(j, &f);
        let mut range = r;
        if let (Some(rows), Some(cols)) = (&self.scan.row, &self.scan.column) {
            let mut other: Option<(f64, f64, Vector3<f64>)> = None;
            for dc in [-1i64, 1] {
                let col = i64::from(cols[j]) + dc;
                if col < 0 {
                    continue;
                }
                let Some(k) = self.nearest_in_column(col as u32, rows[j], &f) else {
                    continue;
                };
                let fk = feature_at(self.times[k]);
                let (_, rk, ak) = self.closest_on_profile(k, &fk);
                if other.is_none_or(|o| ak < o.0) {
                    other = Some((ak, rk, self.camera_point(k)));
                }
            }
            // Between the two profiles when the angles add up to their separation.
            if let Some((ak, rk, pk)) = other {
                let sep = self.camera_point(j).angle(&pk);
                if ang + ak > 0.0
                    && (ang + ak) < 1.5 * sep
                    && (rk - r).abs() <= self.config.max_range_slope * r * sep
                {
                    range = (r * ak + rk * ang) / (ang + ak);
                }
            }
        }
        (t, feature_at(t) * range)
    }
}
