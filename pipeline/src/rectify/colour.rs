//! Colouring from tracking's decode (issue 18): each panorama is decoded once, for tracking,
//! and the pixels colouring will read are kept from that decode instead of decoding every
//! frame again to RGB.
//!
//! Why a frame's pixels can be chosen before the motion is known: scanner and camera ride one
//! rig, so a point scanned at time t is seen by the camera at about that time through the
//! rig's extrinsic alone, and the frame that colours it is the one whose exposure midpoint is
//! nearest t (at most half a frame interval away). [`ColourKeeper`] projects each point of a
//! frame's time through the extrinsic and keeps the RGB of the small tiles around that
//! predicted pixel, the window growing with the point's time from the midpoint (the rig's
//! motion over that interval) and along u toward the poles. [`colorize_kept`] then colours
//! from the final poses: a frame all of whose points land in its kept tiles is coloured from
//! them; a frame where any point lands outside is decoded again and coloured wholly from that
//! decode, exactly as [`super::colorize`] does. A miss costs time, never a wrong colour, and
//! every miss is counted.

use super::points::{FrameColours, frame_bounds, frame_pixels, no_time_to_colour, set_colours};
use crate::error::Result;
use crate::frames::{FrameInfo, Panorama};
use crate::geometry::equirect_project;
use crate::pose::{Camera, Pose, Scanner};
use crate::scan::Scan;
use crate::trajectory::Trajectory;
use nalgebra::Point3;
use rayon::prelude::*;
use std::f64::consts::{FRAC_PI_2, PI, TAU};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Side of the square tiles a frame's colours are kept in, pixels: small enough that a
/// point's window wastes little, large enough that a tile's id costs little beside its pixels.
const TILE_PX: u32 = 4;
/// Bytes of one kept tile.
const TILE_BYTES: usize = (TILE_PX * TILE_PX * 3) as usize;
/// Slack in pixels added to every window (the estimated trajectory's interpolation, rounding).
const SLACK_PX: f64 = 1.0;

/// The RGB of the tiles of one frame that colouring is predicted to read.
#[derive(Debug, Clone)]
pub struct KeptTiles {
    width: u32,
    height: u32,
    tiles_x: u32,
    /// Tile ids `ty * tiles_x + tx`, increasing.
    ids: Vec<u32>,
    /// `TILE_PX²` RGB pixels per tile, row by row, in the order of `ids`; pixels of a tile
    /// beyond the image's right or bottom edge are zero.
    rgb: Vec<u8>,
}

impl KeptTiles {
    /// The tiles `ids` (any order, repeats allowed) of a decoded panorama.
    fn new(panorama: &Panorama, mut ids: Vec<u32>) -> KeptTiles {
        ids.sort_unstable();
        ids.dedup();
        let (width, height) = (panorama.width(), panorama.height());
        let tiles_x = width.div_ceil(TILE_PX);
        let mut rgb = vec![0u8; ids.len() * TILE_BYTES];
        for (tile, &id) in rgb.chunks_exact_mut(TILE_BYTES).zip(&ids) {
            let (x0, y0) = ((id % tiles_x) * TILE_PX, (id / tiles_x) * TILE_PX);
            for dy in 0..TILE_PX.min(height.saturating_sub(y0)) {
                for dx in 0..TILE_PX.min(width - x0) {
                    let at = 3 * (dy * TILE_PX + dx) as usize;
                    tile[at..at + 3].copy_from_slice(&panorama.rgb(x0 + dx, y0 + dy));
                }
            }
        }
        KeptTiles {
            width,
            height,
            tiles_x,
            ids,
            rgb,
        }
    }

    /// The colour of pixel (i, j) when its tile was kept.
    pub fn rgb(&self, i: u32, j: u32) -> Option<[u8; 3]> {
        if i >= self.width || j >= self.height {
            return None;
        }
        let id = (j / TILE_PX) * self.tiles_x + i / TILE_PX;
        let tile = self.ids.binary_search(&id).ok()?;
        let at = tile * TILE_BYTES + 3 * ((j % TILE_PX) * TILE_PX + i % TILE_PX) as usize;
        Some([self.rgb[at], self.rgb[at + 1], self.rgb[at + 2]])
    }

    /// Memory held, bytes.
    pub fn bytes(&self) -> usize {
        self.ids.len() * std::mem::size_of::<u32>() + self.rgb.len()
    }
}

/// Every frame's kept tiles, as tracking left them (None for a frame it did not load).
#[derive(Debug, Clone, Default)]
pub struct KeptColours {
    pub frames: Vec<Option<KeptTiles>>,
}

impl KeptColours {
    /// Memory held, bytes.
    pub fn bytes(&self) -> usize {
        self.frames.iter().flatten().map(KeptTiles::bytes).sum()
    }
}

/// Chooses and keeps, as tracking decodes each frame, the tiles its points will be coloured
/// from (see the module's comment). Shared by the frame loader's threads.
pub struct ColourKeeper<'a> {
    scan: &'a Scan,
    times: &'a [f64],
    frames: &'a [FrameInfo],
    bounds: Vec<usize>,
    extrinsic_camera_scanner: Pose<Camera, Scanner>,
    margin_rad_per_s: f64,
    kept: Mutex<Vec<Option<KeptTiles>>>,
}

impl<'a> ColourKeeper<'a> {
    /// A keeper for the raw scan (in L, sorted by time) and its frames; None when the scan
    /// has no times or there are no frames (nothing will be coloured from tracking).
    pub fn new(
        scan: &'a Scan,
        frames: &'a [FrameInfo],
        extrinsic_camera_scanner: &Pose<Camera, Scanner>,
        margin_deg_per_s: f64,
    ) -> Option<ColourKeeper<'a>> {
        let times = scan.time_s.as_deref()?;
        if frames.is_empty() {
            return None;
        }
        Some(ColourKeeper {
            scan,
            times,
            frames,
            bounds: frame_bounds(times, frames),
            extrinsic_camera_scanner: *extrinsic_camera_scanner,
            margin_rad_per_s: margin_deg_per_s.to_radians(),
            kept: Mutex::new(vec![None; frames.len()]),
        })
    }

    /// Keeps the tiles of frame `k` its points are predicted to fall in.
    pub fn keep(&self, k: usize, panorama: &Panorama) {
        let Some(range) = self.bounds.get(k).zip(self.bounds.get(k + 1)) else {
            return;
        };
        let ids = self.predicted_tiles(*range.0..*range.1, k, panorama.width(), panorama.height());
        let tiles = KeptTiles::new(panorama, ids);
        if let Ok(mut kept) = self.kept.lock() {
            kept[k] = Some(tiles);
        }
    }

    /// What was kept, frame by frame.
    pub fn into_kept(self) -> KeptColours {
        KeptColours {
            frames: self
                .kept
                .into_inner()
                .unwrap_or_else(std::sync::PoisonError::into_inner),
        }
    }

    /// Ids of the tiles within each point's window around its pixel predicted through the
    /// extrinsic alone (repeats included).
    fn predicted_tiles(
        &self,
        points: std::ops::Range<usize>,
        k: usize,
        width: u32,
        height: u32,
    ) -> Vec<u32> {
        let (w, h) = (f64::from(width), f64::from(height));
        let px_per_rad = w / TAU;
        let mid = self.frames[k].t_mid_s();
        let tiles_x = width.div_ceil(TILE_PX);
        let mut ids = Vec::new();
        let mut push_columns = |j0: u32, j1: u32, c0: u32, c1: u32| {
            for ty in j0 / TILE_PX..=j1 / TILE_PX {
                for tx in c0 / TILE_PX..=c1 / TILE_PX {
                    ids.push(ty * tiles_x + tx);
                }
            }
        };
        for (p, &t) in self.scan.points[points.clone()]
            .iter()
            .zip(&self.times[points])
        {
            let c = &self.extrinsic_camera_scanner * Point3::new(p[0], p[1], p[2]);
            let (u, v) = equirect_project(&c.coords, w, h);
            if !(u.is_finite() && v.is_finite()) {
                continue;
            }
            let reach_px = SLACK_PX + self.margin_rad_per_s * (t - mid).abs() * px_per_rad;
            let j0 = (v - reach_px).floor().clamp(0.0, h - 1.0) as u32;
            let j1 = (v + reach_px).floor().clamp(0.0, h - 1.0) as u32;
            // Along u the same angle spans 1 / cos(latitude) more pixels; take the latitude
            // of the window's row furthest from the equator.
            let lat = ((0.5 - v / h) * PI).abs() + reach_px / px_per_rad;
            let reach_u = if lat < FRAC_PI_2 {
                reach_px / lat.cos()
            } else {
                w
            };
            if 2.0 * reach_u + 1.0 >= w {
                push_columns(j0, j1, 0, width - 1);
                continue;
            }
            let (a, b) = ((u - reach_u).floor() as i64, (u + reach_u).floor() as i64);
            let wi = i64::from(width);
            let column = |x: i64| x.rem_euclid(wi) as u32;
            if a < 0 || b >= wi {
                push_columns(j0, j1, column(a), width - 1);
                push_columns(j0, j1, 0, column(b));
            } else {
                push_columns(j0, j1, a as u32, b as u32);
            }
        }
        ids
    }
}

/// What [`colorize_kept`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct KeptColouring {
    /// Points that received a colour.
    pub coloured: usize,
    /// Of those, the points coloured from kept tiles.
    pub from_tracking: usize,
    /// Points whose pixel was not kept.
    pub misses: usize,
    /// Frames decoded again because of a miss.
    pub frames_redecoded: usize,
}

/// Colours a rectified scan (points in W, sorted by time) as [`super::colorize`] does, from
/// the tiles tracking kept; a frame where a point's pixel was not kept is decoded again with
/// `load_rgb` and coloured wholly from that decode.
pub fn colorize_kept(
    scan_w: &mut Scan,
    frames: &[FrameInfo],
    t_world_camera: &Trajectory,
    kept: &KeptColours,
    load_rgb: &(dyn Fn(usize) -> Result<image::RgbImage> + Sync),
    progress: &(dyn Fn(f64) + Sync),
) -> Result<KeptColouring> {
    let Some(times) = scan_w.time_s.as_ref() else {
        return Err(no_time_to_colour());
    };
    if frames.is_empty() {
        return Ok(KeptColouring::default());
    }
    let bounds = frame_bounds(times, frames);
    let done = AtomicUsize::new(0);
    let misses = AtomicUsize::new(0);
    let redecoded = AtomicUsize::new(0);
    let from_tracking = AtomicUsize::new(0);
    let colours: Vec<Result<FrameColours>> = (0..frames.len())
        .into_par_iter()
        .map(|k| {
            let points = &scan_w.points[bounds[k]..bounds[k + 1]];
            if points.is_empty() {
                return Ok(Vec::new());
            }
            let Some(pose) = t_world_camera.pose_at_clamped(frames[k].t_mid_s()) else {
                return Ok(vec![None; points.len()]);
            };
            let from_tiles = kept.frames.get(k).and_then(Option::as_ref).map(|tiles| {
                // Outer None: the pixel was not kept; inner None: the point does not project.
                frame_pixels(points, &pose, tiles.width, tiles.height)
                    .into_iter()
                    .map(|px| match px {
                        None => Some(None),
                        Some((i, j)) => tiles.rgb(i, j).map(Some),
                    })
                    .collect::<Vec<Option<Option<[u8; 3]>>>>()
            });
            let missed = from_tiles
                .as_ref()
                .map_or(points.len(), |f| f.iter().filter(|c| c.is_none()).count());
            let out = match from_tiles {
                Some(found) if missed == 0 => {
                    let out: FrameColours = found.into_iter().flatten().collect();
                    from_tracking.fetch_add(out.iter().flatten().count(), Ordering::Relaxed);
                    out
                }
                _ => {
                    misses.fetch_add(missed, Ordering::Relaxed);
                    redecoded.fetch_add(1, Ordering::Relaxed);
                    let img = load_rgb(k)?;
                    frame_pixels(points, &pose, img.width(), img.height())
                        .into_iter()
                        .map(|px| px.map(|(i, j)| img.get_pixel(i, j).0))
                        .collect()
                }
            };
            let n = done.fetch_add(1, Ordering::Relaxed) + 1;
            progress(n as f64 / frames.len() as f64);
            Ok(out)
        })
        .collect();
    let coloured = set_colours(scan_w, colours)?;
    Ok(KeptColouring {
        coloured,
        from_tracking: from_tracking.into_inner(),
        misses: misses.into_inner(),
        frames_redecoded: redecoded.into_inner(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rectify::{RectifyConfig, colorize, move_points};
    use nalgebra::{Isometry3, UnitQuaternion, Vector3};

    const W: u32 = 128;
    const H: u32 = 64;

    /// Every pixel a different colour.
    fn picture() -> image::RgbImage {
        image::RgbImage::from_fn(W, H, |i, j| {
            image::Rgb([(i * 2) as u8, (j * 4) as u8, ((i * 7 + j * 13) % 256) as u8])
        })
    }

    fn frames(n: u32) -> Vec<FrameInfo> {
        (0..n)
            .map(|k| FrameInfo {
                index: k,
                file: format!("{k}.jpg").into(),
                t_start_s: 0.1 * f64::from(k),
                exposure_s: 0.01,
            })
            .collect()
    }

    /// Points in every direction (poles and seam included), times spread over the frames.
    fn raw_scan(n: usize, duration_s: f64) -> Scan {
        let golden = PI * (3.0 - 5f64.sqrt());
        let points = (0..n)
            .map(|i| {
                let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let r = (1.0 - z * z).sqrt();
                let lon = golden * i as f64;
                [4.0 * r * lon.cos(), 4.0 * r * lon.sin(), 4.0 * z]
            })
            .collect();
        Scan {
            points,
            time_s: Some((0..n).map(|i| duration_s * i as f64 / n as f64).collect()),
            ..Default::default()
        }
    }

    /// The camera turning about its z axis at `rate_rad_s`.
    fn turning(rate_rad_s: f64, duration_s: f64) -> Trajectory {
        let times: Vec<f64> = (0..=100)
            .map(|i| duration_s * f64::from(i) / 100.0)
            .collect();
        let poses = times
            .iter()
            .map(|&t| {
                Pose::from_isometry_unchecked(Isometry3::from_parts(
                    Vector3::zeros().into(),
                    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), rate_rad_s * t),
                ))
            })
            .collect();
        Trajectory::new(times, poses).expect("trajectory")
    }

    /// Colours from the keeper (with `margin_deg_per_s`) and from full decodes, for a rig
    /// turning at `rate_deg_s`.
    fn both_ways(rate_deg_s: f64, margin_deg_per_s: f64) -> (Scan, Scan, KeptColouring, usize) {
        let frames = frames(10);
        let raw = raw_scan(3000, 1.0);
        let extrinsic = Pose::from_isometry_unchecked(Isometry3::from_parts(
            Vector3::new(0.1, 0.0, -0.05).into(),
            UnitQuaternion::from_euler_angles(0.05, -0.1, 0.3),
        ));
        let traj = turning(rate_deg_s.to_radians(), 1.0);
        let img = picture();
        let keeper =
            ColourKeeper::new(&raw, &frames, &extrinsic, margin_deg_per_s).expect("keeper");
        let panorama = Panorama::from_image(image::DynamicImage::ImageRgb8(img.clone()));
        for k in 0..frames.len() {
            keeper.keep(k, &panorama);
        }
        let kept = keeper.into_kept();
        let (mut by_tiles, _) =
            move_points(&raw, &traj, &extrinsic, &RectifyConfig::default()).expect("move");
        let mut by_decode = by_tiles.clone();
        let loads = AtomicUsize::new(0);
        let load = |_: usize| -> Result<image::RgbImage> {
            loads.fetch_add(1, Ordering::Relaxed);
            Ok(img.clone())
        };
        let done =
            colorize_kept(&mut by_tiles, &frames, &traj, &kept, &load, &|_| {}).expect("kept");
        let redecoded = loads.swap(0, Ordering::Relaxed);
        colorize(&mut by_decode, &frames, &traj, &load, &|_| {}).expect("decoded");
        assert!(kept.bytes() < (W * H * 3) as usize * frames.len());
        (by_tiles, by_decode, done, redecoded)
    }

    #[test]
    fn kept_tiles_colour_as_the_full_decode_does() {
        // 20 °/s over at most 50 ms is 1 degree: within a 40 °/s margin.
        let (by_tiles, by_decode, done, redecoded) = both_ways(20.0, 40.0);
        assert_eq!(by_tiles.color, by_decode.color);
        assert_eq!(done.misses, 0);
        assert_eq!((done.frames_redecoded, redecoded), (0, 0));
        assert_eq!(done.coloured, by_tiles.len());
        assert_eq!(done.from_tracking, done.coloured);
    }

    #[test]
    fn a_point_outside_its_tiles_decodes_its_frame_again_and_is_counted() {
        // 400 °/s against no margin: most points land outside their 1 px window.
        let (by_tiles, by_decode, done, redecoded) = both_ways(400.0, 0.0);
        assert_eq!(by_tiles.color, by_decode.color);
        assert!(done.misses > 0);
        assert_eq!(done.frames_redecoded, redecoded);
        assert!(redecoded > 0);
        assert_eq!(done.coloured, by_tiles.len());
        assert!(done.from_tracking < done.coloured);
    }

    #[test]
    fn tiles_wrap_across_the_seam_and_stop_at_the_edges() {
        let img = picture();
        let panorama = Panorama::from_image(image::DynamicImage::ImageRgb8(img.clone()));
        let tiles_x = W.div_ceil(TILE_PX);
        // The last tile of row 0 and the first tile of the last row.
        let last_row = (H - 1) / TILE_PX;
        let tiles = KeptTiles::new(
            &panorama,
            vec![tiles_x - 1, last_row * tiles_x, tiles_x - 1],
        );
        assert_eq!(tiles.bytes(), 2 * (4 + TILE_BYTES));
        assert_eq!(tiles.rgb(W - 1, 0), Some(img.get_pixel(W - 1, 0).0));
        assert_eq!(tiles.rgb(1, H - 1), Some(img.get_pixel(1, H - 1).0));
        assert_eq!(tiles.rgb(0, 0), None);
        assert_eq!(tiles.rgb(W, 0), None);
        assert_eq!(tiles.rgb(0, H), None);
        // A point on the seam keeps pixels on both sides of it.
        let frames = frames(1);
        let raw = Scan {
            points: vec![[-4.0, -1e-3, 0.0]],
            time_s: Some(vec![frames[0].t_mid_s()]),
            ..Default::default()
        };
        let keeper = ColourKeeper::new(&raw, &frames, &Pose::identity(), 0.0).expect("keeper");
        keeper.keep(0, &panorama);
        let kept = keeper.into_kept();
        let tiles = kept.frames[0].as_ref().expect("kept");
        assert!(tiles.rgb(0, H / 2).is_some() && tiles.rgb(W - 1, H / 2).is_some());
        assert!(tiles.rgb(W / 2, H / 2).is_none());
        // No times, or no frames: nothing to keep.
        assert!(ColourKeeper::new(&Scan::default(), &frames, &Pose::identity(), 1.0).is_none());
        assert!(ColourKeeper::new(&raw, &[], &Pose::identity(), 1.0).is_none());
    }
}
