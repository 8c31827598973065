//! A capture folder (DESIGN §3): rig.json, the scan, frames.csv and the panoramas. Opening one
//! validates the parts against each other, so later stages can rely on them, and fills in what
//! rig.json leaves out from what the data says (the camera's size from the first frame, a
//! structured scan's timing from its row/column grid and acquisition span). What neither says
//! is left unknown; the step that needs it asks through [`Capture::camera`],
//! [`Capture::point_times`], [`Capture::require_exposure`], naming the rig.json field.
//!
//! Opening checks nothing that depends on the capture's kind: a static rig does not move, so its
//! frames may be taken at any time; an aerial capture's frames must overlap its scan, which
//! [`Capture::check_frames_overlap_scan`] checks for the steps (and the service's validation)
//! that treat it as aerial.

use crate::error::{Error, Result, Step};
use crate::formats;
use crate::frames::{FrameInfo, read_frames_csv_partial};
use crate::rig::{CameraModel, Rig, ScanGrid};
use crate::scan::Scan;
use std::path::{Path, PathBuf};

/// File names inside a capture folder, defined once for the pipeline, the server and the
/// worker.
pub use flyscan_layout::{FRAMES_FILE, RIG_FILE, SCAN_FILES};

/// Where the scan's per-point times come from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PointTimes {
    /// The file stamps every point.
    Measured,
    /// Derived from the structured grid: `t = t0 + (column + row / rows) * period`.
    FromGrid(ScanGrid),
    /// A structured scan without time whose grid timing neither rig.json nor the file gives:
    /// the rig.json field that would complete it.
    Unknown { rig_field: &'static str },
    /// An unstructured scan without time (no row/column indices): nothing can date its points.
    Unstructured,
}

/// A validated capture in memory (frames stay on disk: they are decoded when a stage needs them).
#[derive(Debug, Clone)]
pub struct Capture {
    pub dir: PathBuf,
    /// rig.json as written (`{}` when the folder has none).
    pub rig: Rig,
    pub scan_path: PathBuf,
    /// The scan, sorted by time when it has times.
    pub scan: Scan,
    /// Where `scan.time_s` came from (or why it is absent).
    pub point_times: PointTimes,
    /// Frames with times on the scanner's clock (the rig's camera offset applied).
    pub frames: Vec<FrameInfo>,
    /// Size of the frames (all have the same), when there are frames.
    pub frame_size: Option<(u32, u32)>,
    /// The camera model: rig.json's, or an equirectangular panorama of the frames' size when
    /// rig.json gives none and the frames are 2:1. None otherwise.
    pub camera: Option<CameraModel>,
    /// Whether every frame's exposure is known (frames.csv's column or rig.json's
    /// `exposure_s`); unknown exposures are recorded as 0 (an instant).
    pub exposure_known: bool,
}

impl Capture {
    /// Opens and validates a capture folder. rig.json is optional (absent means `{}`); frames
    /// are optional (a capture with a given trajectory, or a static scan, needs none); when
    /// frames.csv exists, every listed image must exist, decode, and share one size (the
    /// camera's, when rig.json gives the camera).
    pub fn open(dir: &Path) -> Result<Capture> {
        let rig_path = dir.join(RIG_FILE);
        let rig = if rig_path.exists() {
            Rig::read(&rig_path)?
        } else {
            Rig::default()
        };
        let scan_path = SCAN_FILES
            .iter()
            .map(|f| dir.join(f))
            .find(|p| p.exists())
            .ok_or_else(|| {
                Error::invalid(
                    dir,
                    format!("no scan file (one of {})", SCAN_FILES.join(", ")),
                )
            })?;
        let mut scan = formats::read_single_scan(&scan_path)?;
        let point_times = assign_grid_times(&mut scan, &rig);
        if scan.first_time_reversal().is_some() {
            tracing::warn!(file = %scan_path.display(), "scan times are not sorted; sorting by time");
            scan.sort_by_time();
        }
        let frames_path = dir.join(FRAMES_FILE);
        let (frames, exposure_known) = if frames_path.exists() {
            let (mut frames, known) = read_frames_csv_partial(&frames_path, rig.exposure_s)?;
            for f in &mut frames {
                f.t_start_s += rig.camera_time_offset_s;
            }
            (frames, known)
        } else {
            (Vec::new(), true)
        };
        let frame_size = check_frames(dir, &rig, &frames)?;
        let camera = rig.camera.clone().or_else(|| {
            frame_size
                .filter(|&(w, h)| w == 2 * h)
                .map(|(width, height)| CameraModel::Equirectangular { width, height })
        });
        Ok(Capture {
            dir: dir.to_path_buf(),
            rig,
            scan_path,
            scan,
            point_times,
            frames,
            frame_size,
            camera,
            exposure_known,
        })
    }

    /// Absolute path of a frame's image.
    pub fn frame_path(&self, frame: &FrameInfo) -> PathBuf {
        self.dir.join(&frame.file)
    }

    /// The camera model for a step that reads frames; the error says what rig.json lacks.
    pub fn camera(&self, step: Step) -> Result<&CameraModel> {
        if let Some(c) = &self.camera {
            return Ok(c);
        }
        Err(match self.frame_size {
            None => Error::rig_needs(step, "camera section", "or frames to read its size from"),
            Some((w, h)) => Error::rig_needs(
                step,
                "camera section",
                format!(
                    "the frames are {w}x{h}, not a 2:1 equirectangular panorama, so the model \
                     cannot be read from them"
                ),
            ),
        })
    }

    /// The scan's per-point times for a step that needs them; the error says which rig.json
    /// field would date the points, or that nothing can.
    pub fn point_times(&self, step: Step) -> Result<&[f64]> {
        if let Some(t) = self.scan.time_s.as_deref() {
            return Ok(t);
        }
        Err(match self.point_times {
            PointTimes::Unknown { rig_field } => Error::rig_needs(
                step,
                rig_field,
                "the scan has no per-point time and its file does not give the acquisition's \
                 start and end to date the row/column grid",
            ),
            _ => Error::invalid(
                &self.scan_path,
                format!(
                    "{step} needs per-point time, and the scan has neither times nor \
                     row/column indices to derive them from"
                ),
            ),
        })
    }

    /// Checks that every frame's exposure is known, for a step that uses frame times.
    pub fn require_exposure(&self, step: Step) -> Result<()> {
        if self.exposure_known {
            return Ok(());
        }
        Err(Error::rig_needs(
            step,
            "exposure_s",
            "or an exposure_s column in frames.csv",
        ))
    }

    /// The aerial rule: the frames must overlap the scan in time (a static capture's frames
    /// may be taken at any time, so only steps and checks of aerial captures call this).
    pub fn check_frames_overlap_scan(&self) -> Result<()> {
        if let (Some((s0, s1)), Some(first), Some(last)) = (
            self.scan.time_range(),
            self.frames.first(),
            self.frames.last(),
        ) && (last.t_start_s + last.exposure_s < s0 || first.t_start_s > s1)
        {
            return Err(Error::invalid(
                &self.dir,
                format!(
                    "frames ({:.3}..{:.3} s) and scan ({s0:.3}..{s1:.3} s) do not overlap in \
                     time (an aerial capture's frames must be taken during its scan; check \
                     camera_time_offset_s)",
                    first.t_start_s,
                    last.t_start_s + last.exposure_s
                ),
            ));
        }
        Ok(())
    }
}

/// Gives per-point times to a structured scan without them, from its grid (rig.json's scanner
/// section, else the row/column indices and the file's acquisition span); answers where the
/// times came from.
fn assign_grid_times(scan: &mut Scan, rig: &Rig) -> PointTimes {
    if scan.time_s.is_some() {
        return PointTimes::Measured;
    }
    let (Some(rows), Some(cols)) = (&scan.row, &scan.column) else {
        return PointTimes::Unstructured;
    };
    match ScanGrid::resolve(rig.scanner.as_ref(), rows, cols, scan.acquisition_s) {
        Ok(grid) => {
            scan.time_s = Some(
                rows.iter()
                    .zip(cols)
                    .map(|(&r, &c)| grid.time_of(r, c))
                    .collect(),
            );
            PointTimes::FromGrid(grid)
        }
        Err(rig_field) => PointTimes::Unknown { rig_field },
    }
}

/// Checks the listed frames (present, decodable, one size, the rig's camera size and 2:1 for
/// an equirectangular model) and answers their size.
fn check_frames(dir: &Path, rig: &Rig, frames: &[FrameInfo]) -> Result<Option<(u32, u32)>> {
    let mut size: Option<(u32, u32)> = None;
    for f in frames {
        let path = dir.join(&f.file);
        if !path.exists() {
            return Err(Error::invalid(
                &path,
                format!("frame {} is listed in frames.csv but missing", f.index),
            ));
        }
        let (fw, fh) = image::image_dimensions(&path).map_err(|e| {
            Error::invalid(&path, format!("frame {} does not decode: {e}", f.index))
        })?;
        if let Some(camera) = &rig.camera {
            let (w, h) = camera.size();
            if (fw, fh) != (w, h) {
                return Err(Error::invalid(
                    &path,
                    format!(
                        "frame {} is {fw}x{fh}, rig.json says the camera is {w}x{h}",
                        f.index
                    ),
                ));
            }
            if matches!(camera, CameraModel::Equirectangular { .. }) && fw != 2 * fh {
                return Err(Error::invalid(
                    &path,
                    format!("panorama is {fw}x{fh}, not 2:1"),
                ));
            }
        }
        match size {
            Some((w, h)) if (w, h) != (fw, fh) => {
                return Err(Error::invalid(
                    &path,
                    format!(
                        "frame {} is {fw}x{fh}, the first frame is {w}x{h}: every frame has \
                         the camera's size",
                        f.index
                    ),
                ));
            }
            _ => size = Some((fw, fh)),
        }
    }
    Ok(size)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::{ScanFormat, write_scan};
    use crate::frames::frames_csv;

    /// A 4-row, 3-column structured scan without times.
    fn grid_scan(acquisition_s: Option<(f64, f64)>) -> Scan {
        let mut s = Scan {
            name: "grid".into(),
            acquisition_s,
            ..Default::default()
        };
        let (mut rows, mut cols) = (Vec::new(), Vec::new());
        for c in 0..3u32 {
            for r in 0..4u32 {
                let a = f64::from(c) * 0.3;
                let e = f64::from(r) * 0.2 - 0.3;
                s.points.push([
                    5.0 * e.cos() * a.cos(),
                    5.0 * e.cos() * a.sin(),
                    5.0 * e.sin(),
                ]);
                rows.push(r);
                cols.push(c);
            }
        }
        s.row = Some(rows);
        s.column = Some(cols);
        s
    }

    fn write_frames(dir: &Path, size: (u32, u32), times: &[f64]) {
        std::fs::create_dir_all(dir.join("frames")).expect("frames dir");
        let mut frames = Vec::new();
        for (k, &t) in times.iter().enumerate() {
            let file = PathBuf::from(format!("frames/{k:06}.png"));
            image::GrayImage::from_fn(size.0, size.1, |x, y| {
                image::Luma([((x * 7 + y * 3) % 256) as u8])
            })
            .save(dir.join(&file))
            .expect("frame");
            frames.push(FrameInfo {
                index: k as u32,
                file,
                t_start_s: t,
                exposure_s: 0.01,
            });
        }
        std::fs::write(dir.join(FRAMES_FILE), frames_csv(&frames)).expect("frames.csv");
    }

    #[test]
    fn an_empty_rig_or_none_opens_and_steps_say_what_they_need() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let dir = tmp.path();
        write_scan(&dir.join("scan.e57"), &grid_scan(None), ScanFormat::E57).expect("scan");
        // No rig.json at all, then `{}`: both open.
        for rig in [None, Some("{}")] {
            if let Some(text) = rig {
                std::fs::write(dir.join(RIG_FILE), text).expect("rig");
            }
            let c = Capture::open(dir).expect("opens");
            assert_eq!(c.rig, Rig::default());
            assert!(c.scan.time_s.is_none());
            assert_eq!(
                c.point_times,
                PointTimes::Unknown {
                    rig_field: "scanner.start_time_s"
                }
            );
            let e = c.point_times(Step::Rectify).unwrap_err().to_string();
            assert!(
                e.starts_with("rectify needs rig.json's scanner.start_time_s"),
                "{e}"
            );
            let e = c.camera(Step::Calibrate).unwrap_err().to_string();
            assert_eq!(
                e,
                "calibrate needs rig.json's camera section (or frames to read its size from)"
            );
        }
    }

    #[test]
    fn grid_times_come_from_the_acquisition_span() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let dir = tmp.path();
        // Three profiles over 30 s.
        let scan = grid_scan(Some((1000.0, 1030.0)));
        write_scan(&dir.join("scan.e57"), &scan, ScanFormat::E57).expect("scan");
        let c = Capture::open(dir).expect("opens");
        let PointTimes::FromGrid(g) = c.point_times else {
            panic!("times from the grid, got {:?}", c.point_times);
        };
        assert_eq!((g.rows, g.profiles), (4, 3));
        assert!((g.profile_period_s - 10.0).abs() < 1e-12);
        let t = c.point_times(Step::Rectify).expect("times");
        assert_eq!(t[0], 1000.0);
        // Row 3 of column 2: 1000 + (2 + 3/4) * 10.
        assert!((t[11] - 1027.5).abs() < 1e-9);
        // The rig's period wins over the span's.
        std::fs::write(
            dir.join(RIG_FILE),
            r#"{"scanner": {"profile_period_s": 1.0}}"#,
        )
        .expect("rig");
        let c = Capture::open(dir).expect("opens");
        assert!((c.point_times(Step::Rectify).expect("times")[11] - 1002.75).abs() < 1e-9);
    }

    #[test]
    fn an_unstructured_scan_without_time_opens_but_cannot_be_rectified() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let dir = tmp.path();
        let mut scan = grid_scan(None);
        scan.row = None;
        scan.column = None;
        write_scan(&dir.join("scan.ply"), &scan, ScanFormat::Ply).expect("scan");
        let c = Capture::open(dir).expect("opens: a static scan needs no time");
        assert_eq!(c.point_times, PointTimes::Unstructured);
        let e = c.point_times(Step::Rectify).unwrap_err().to_string();
        assert!(e.contains("neither times nor row/column"), "{e}");
    }

    #[test]
    fn camera_from_the_first_frame_and_frames_at_any_time() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let dir = tmp.path();
        let mut scan = grid_scan(None);
        scan.time_s = Some((0..scan.len()).map(|k| 100.0 + k as f64).collect());
        write_scan(&dir.join("scan.e57"), &scan, ScanFormat::E57).expect("scan");
        // Frames an hour before the scan, with no exposure anywhere.
        write_frames(dir, (64, 32), &[-3600.0, -3599.0]);
        let text = "index,file,t_start\n0,frames/000000.png,-3600\n1,frames/000001.png,-3599\n";
        std::fs::write(dir.join(FRAMES_FILE), text).expect("frames.csv");
        let c = Capture::open(dir).expect("a static capture's frames may be taken at any time");
        assert_eq!(
            c.camera(Step::Calibrate).expect("camera"),
            &CameraModel::Equirectangular {
                width: 64,
                height: 32
            }
        );
        assert!(!c.exposure_known);
        let e = c.require_exposure(Step::Rectify).unwrap_err().to_string();
        assert!(e.starts_with("rectify needs rig.json's exposure_s"), "{e}");
        // As an aerial capture it is refused.
        let e = c.check_frames_overlap_scan().unwrap_err().to_string();
        assert!(e.contains("do not overlap"), "{e}");
    }

    #[test]
    fn frames_that_are_not_panoramas_need_the_camera_section() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let dir = tmp.path();
        write_scan(&dir.join("scan.e57"), &grid_scan(None), ScanFormat::E57).expect("scan");
        write_frames(dir, (40, 30), &[0.0, 1.0]);
        let c = Capture::open(dir).expect("opens");
        assert_eq!(c.frame_size, Some((40, 30)));
        let e = c.camera(Step::Calibrate).unwrap_err().to_string();
        assert!(e.contains("40x30, not a 2:1"), "{e}");
        // Frames of different sizes are refused at opening.
        image::GrayImage::new(64, 32)
            .save(dir.join("frames/000001.png"))
            .expect("frame");
        let e = Capture::open(dir).unwrap_err().to_string();
        assert!(e.contains("the first frame is 40x30"), "{e}");
    }
}
