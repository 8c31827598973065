//! The report's pictures, each drawn once through a backend-generic function and written as
//! `<stem>.png` (in-memory bitmap, encoded by `image`) and `<stem>.svg`.

use super::{FONT_FAMILY, font_available};
use crate::error::{Error, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::ops::Range;
use std::path::{Path, PathBuf};

/// The files one picture was written to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Figure {
    pub png: PathBuf,
    pub svg: PathBuf,
}

/// Most points of a cloud drawn in a PNG view, and in an SVG view (one element each).
const MAX_POINTS_PNG: usize = 60_000;
const MAX_POINTS_SVG: usize = 3_000;

/// Series colours, in order: the method first, then the baselines.
const COLOURS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

fn colour(i: usize) -> RGBColor {
    COLOURS[i % COLOURS.len()]
}

/// Whether the picture carries text (titles, ticks, legends) or only marks.
#[derive(Debug, Clone, Copy)]
struct Style {
    text: bool,
}

impl Style {
    fn font(&self, size: u32) -> TextStyle<'static> {
        (FONT_FAMILY, size).into_font().color(&BLACK)
    }
    fn label_area(&self, size: u32) -> u32 {
        if self.text { size } else { 0 }
    }
}

type DrawResult = std::result::Result<(), String>;

fn err<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

/// A picture that can be drawn on any plotters backend.
trait Draw {
    fn size(&self) -> (u32, u32);
    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        style: Style,
        max_points: usize,
    ) -> DrawResult;
}

fn stem_with(stem: &Path, ext: &str) -> PathBuf {
    let mut name = stem.as_os_str().to_owned();
    name.push(".");
    name.push(ext);
    PathBuf::from(name)
}

/// Draws a picture into `<stem>.png` and `<stem>.svg`.
fn render(stem: &Path, picture: &impl Draw, style: Style) -> Result<Figure> {
    let (w, h) = picture.size();
    let fail = |what: &str, e: String| {
        Error::io(stem, std::io::Error::other(format!("report: {what}: {e}")))
    };
    let mut pixels = vec![0u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| fail("drawing", err(e)))?;
        picture
            .draw(&root, style, MAX_POINTS_PNG)
            .map_err(|e| fail("drawing", e))?;
        root.present().map_err(|e| fail("drawing", err(e)))?;
    }
    let img = image::RgbImage::from_raw(w, h, pixels)
        .ok_or_else(|| fail("drawing", "bitmap size mismatch".into()))?;
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .map_err(|e| fail("encoding", err(e)))?;
    let png_path = stem_with(stem, "png");
    crate::formats::write_atomically(&png_path, &png)?;

    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| fail("drawing", err(e)))?;
        picture
            .draw(&root, style, MAX_POINTS_SVG)
            .map_err(|e| fail("drawing", e))?;
        root.present().map_err(|e| fail("drawing", err(e)))?;
    }
    let svg_path = stem_with(stem, "svg");
    crate::formats::write_atomically(&svg_path, svg.as_bytes())?;
    Ok(Figure {
        png: png_path,
        svg: svg_path,
    })
}

fn default_style() -> Style {
    Style {
        text: font_available(),
    }
}

/// Finite range of values with a margin; a unit range around a constant.
fn range_of(values: impl Iterator<Item = f64>) -> Range<f64> {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    if !lo.is_finite() {
        return 0.0..1.0;
    }
    let pad = ((hi - lo) * 0.05).max(1e-9);
    if hi - lo < 1e-12 {
        return lo - 0.5..hi + 0.5;
    }
    lo - pad..hi + pad
}

/// Every k-th point so that at most `max` remain.
fn subsample(points: &[[f64; 3]], max: usize) -> impl Iterator<Item = &[f64; 3]> {
    let step = points.len().div_ceil(max.max(1)).max(1);
    points.iter().step_by(step)
}

/// Ranges of two axes widened to the same metres per pixel on a panel of `w` x `h`.
fn equal_aspect(x: Range<f64>, y: Range<f64>, w: f64, h: f64) -> (Range<f64>, Range<f64>) {
    let per_px = ((x.end - x.start) / w).max((y.end - y.start) / h);
    let (cx, cy) = (0.5 * (x.start + x.end), 0.5 * (y.start + y.end));
    let (hx, hy) = (0.5 * per_px * w, 0.5 * per_px * h);
    (cx - hx..cx + hx, cy - hy..cy + hy)
}

struct CloudViews<'a> {
    raw: &'a [[f64; 3]],
    rectified: &'a [[f64; 3]],
}

impl Draw for CloudViews<'_> {
    fn size(&self) -> (u32, u32) {
        (1400, 1100)
    }

    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        style: Style,
        max_points: usize,
    ) -> DrawResult {
        let both = || self.raw.iter().chain(self.rectified.iter());
        let panels = root.split_evenly((2, 2));
        // Rows: top view (x-y), side view (x-z); columns: raw, rectified.
        for (row, (axis, axis_name)) in [(1usize, "y"), (2usize, "z")].into_iter().enumerate() {
            let x = range_of(both().map(|p| p[0]));
            let y = range_of(both().map(|p| p[axis]));
            for (col, (name, cloud)) in [("raw", self.raw), ("rectified", self.rectified)]
                .into_iter()
                .enumerate()
            {
                let area = &panels[row * 2 + col];
                let (pw, ph) = area.dim_in_pixel();
                let (xr, yr) = equal_aspect(
                    x.clone(),
                    y.clone(),
                    f64::from(pw.saturating_sub(70).max(1)),
                    f64::from(ph.saturating_sub(70).max(1)),
                );
                let mut builder = ChartBuilder::on(area);
                builder
                    .margin(12)
                    .x_label_area_size(style.label_area(40))
                    .y_label_area_size(style.label_area(55));
                if style.text {
                    let view = if axis == 1 { "top view" } else { "side view" };
                    builder.caption(format!("{name}: {view}"), style.font(22));
                }
                let mut chart = builder.build_cartesian_2d(xr, yr).map_err(err)?;
                let mut mesh = chart.configure_mesh();
                mesh.light_line_style(WHITE.mix(0.0));
                if style.text {
                    mesh.x_desc("x (m)")
                        .y_desc(format!("{axis_name} (m)"))
                        .label_style(style.font(14));
                } else {
                    mesh.x_labels(0).y_labels(0);
                }
                mesh.draw().map_err(err)?;
                let c = colour(col).mix(0.6);
                chart
                    .draw_series(
                        subsample(cloud, max_points).map(|p| Pixel::new((p[0], p[axis]), c)),
                    )
                    .map_err(err)?;
            }
        }
        Ok(())
    }
}

/// Raw vs rectified clouds from above (x-y) and from the side (x-z), subsampled, each view on
/// the same axes for both clouds so their shapes compare directly.
pub fn plot_top_and_side_views(
    raw: &[[f64; 3]],
    rectified: &[[f64; 3]],
    path_stem: &Path,
) -> Result<Figure> {
    render(path_stem, &CloudViews { raw, rectified }, default_style())
}

/// A trajectory as plain series: time, position (m) and rotation (degrees, e.g. roll, pitch,
/// yaw or a rotation vector) per pose.
#[derive(Debug, Clone, Copy)]
pub struct TrajectorySeries<'a> {
    pub times_s: &'a [f64],
    pub positions_m: &'a [[f64; 3]],
    pub rotations_deg: &'a [[f64; 3]],
}

struct TrajectoryPlot<'a> {
    estimate: TrajectorySeries<'a>,
    truth: Option<TrajectorySeries<'a>>,
}

impl Draw for TrajectoryPlot<'_> {
    fn size(&self) -> (u32, u32) {
        (1200, 900)
    }

    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        style: Style,
        _max_points: usize,
    ) -> DrawResult {
        let t0 = self.estimate.times_s.first().copied().unwrap_or(0.0);
        let panels = root.split_evenly((2, 1));
        let all = || std::iter::once(self.estimate).chain(self.truth);
        let t_range = range_of(all().flat_map(|s| s.times_s.iter().map(|t| t - t0)));
        for (row, (what, unit, pick)) in [("position", "m", 0usize), ("rotation", "deg", 1usize)]
            .into_iter()
            .enumerate()
        {
            let get = |s: &TrajectorySeries<'_>| -> Vec<[f64; 3]> {
                if pick == 0 {
                    s.positions_m.to_vec()
                } else {
                    s.rotations_deg.to_vec()
                }
            };
            let y_range = range_of(all().flat_map(|s| get(&s).into_iter().flatten()));
            let mut builder = ChartBuilder::on(&panels[row]);
            builder
                .margin(12)
                .x_label_area_size(style.label_area(40))
                .y_label_area_size(style.label_area(65));
            if style.text {
                builder.caption(format!("{what} over time"), style.font(22));
            }
            let mut chart = builder
                .build_cartesian_2d(t_range.clone(), y_range)
                .map_err(err)?;
            let mut mesh = chart.configure_mesh();
            if style.text {
                mesh.x_desc("time since the first frame (s)")
                    .y_desc(format!("{what} ({unit})"))
                    .label_style(style.font(14));
            } else {
                mesh.x_labels(0).y_labels(0);
            }
            mesh.draw().map_err(err)?;
            let axes = if pick == 0 {
                ["x", "y", "z"]
            } else {
                ["rx", "ry", "rz"]
            };
            for (series, (s, light)) in all().zip([false, true]).enumerate() {
                let values = get(&s);
                for (k, axis) in axes.iter().enumerate() {
                    let c = colour(k);
                    let line_style = if light {
                        c.mix(0.45).stroke_width(1)
                    } else {
                        c.stroke_width(2)
                    };
                    let points: Vec<(f64, f64)> = s
                        .times_s
                        .iter()
                        .zip(&values)
                        .filter(|(t, v)| t.is_finite() && v[k].is_finite())
                        .map(|(t, v)| (t - t0, v[k]))
                        .collect();
                    let drawn = chart
                        .draw_series(std::iter::once(PathElement::new(points, line_style)))
                        .map_err(err)?;
                    if style.text {
                        let label = if series == 0 {
                            (*axis).to_string()
                        } else {
                            format!("{axis} truth")
                        };
                        drawn.label(label).legend(move |(x, y)| {
                            PathElement::new(vec![(x, y), (x + 20, y)], line_style)
                        });
                    }
                }
            }
            if style.text {
                chart
                    .configure_series_labels()
                    .label_font(style.font(13))
                    .background_style(WHITE.mix(0.85))
                    .border_style(BLACK)
                    .draw()
                    .map_err(err)?;
            }
        }
        Ok(())
    }
}

/// The trajectory over time: position and rotation components, with the truth (lighter
/// lines) when known.
pub fn plot_trajectory(
    estimate: TrajectorySeries<'_>,
    truth: Option<TrajectorySeries<'_>>,
    path_stem: &Path,
) -> Result<Figure> {
    for s in std::iter::once(&estimate).chain(truth.as_ref()) {
        if s.times_s.len() != s.positions_m.len() || s.times_s.len() != s.rotations_deg.len() {
            return Err(Error::input(
                "trajectory series",
                format!(
                    "report: {} times, {} positions and {} rotations",
                    s.times_s.len(),
                    s.positions_m.len(),
                    s.rotations_deg.len()
                ),
            ));
        }
    }
    render(
        path_stem,
        &TrajectoryPlot { estimate, truth },
        default_style(),
    )
}

struct PerFrame<'a> {
    pairs: &'a [u32],
    residual_px: &'a [f64],
}

impl Draw for PerFrame<'_> {
    fn size(&self) -> (u32, u32) {
        (1200, 800)
    }

    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        style: Style,
        _max_points: usize,
    ) -> DrawResult {
        let panels = root.split_evenly((2, 1));
        let n = self.pairs.len().max(self.residual_px.len()).max(1);
        let frames = -0.5..n as f64 - 0.5;
        let panel = |area: &DrawingArea<DB, Shift>,
                     title: &str,
                     y_desc: &str,
                     values: Vec<f64>,
                     c: RGBColor|
         -> DrawResult {
            let top = values
                .iter()
                .copied()
                .filter(|v| v.is_finite())
                .fold(0.0, f64::max);
            let mut builder = ChartBuilder::on(area);
            builder
                .margin(12)
                .x_label_area_size(style.label_area(40))
                .y_label_area_size(style.label_area(60));
            if style.text {
                builder.caption(title, style.font(22));
            }
            let mut chart = builder
                .build_cartesian_2d(frames.clone(), 0.0..(top * 1.1).max(1e-6))
                .map_err(err)?;
            let mut mesh = chart.configure_mesh();
            if style.text {
                mesh.x_desc("frame")
                    .y_desc(y_desc)
                    .label_style(style.font(14));
            } else {
                mesh.x_labels(0).y_labels(0);
            }
            mesh.draw().map_err(err)?;
            chart
                .draw_series(
                    values
                        .iter()
                        .enumerate()
                        .filter(|(_, v)| v.is_finite())
                        .map(|(i, v)| {
                            let x = i as f64;
                            Rectangle::new([(x - 0.4, 0.0), (x + 0.4, *v)], c.filled())
                        }),
                )
                .map_err(err)?;
            Ok(())
        };
        panel(
            &panels[0],
            "2D-3D pairs per frame",
            "pairs",
            self.pairs.iter().map(|&p| f64::from(p)).collect(),
            colour(0),
        )?;
        panel(
            &panels[1],
            "bearing residual per frame (RMS)",
            "residual (px)",
            self.residual_px.to_vec(),
            colour(1),
        )
    }
}

/// Per-frame 2D-3D pair counts and RMS residuals (pixels) as bars; NaN residuals (frames
/// without residuals) are left blank.
pub fn plot_per_frame(
    pairs_per_frame: &[u32],
    residual_px_per_frame: &[f64],
    path_stem: &Path,
) -> Result<Figure> {
    render(
        path_stem,
        &PerFrame {
            pairs: pairs_per_frame,
            residual_px: residual_px_per_frame,
        },
        default_style(),
    )
}

/// Number of histogram bins.
const BINS: usize = 50;

struct Histograms<'a> {
    series: &'a [(String, Vec<f64>)],
    x_label: &'a str,
}

impl Histograms<'_> {
    /// Common bin edges: from 0 (or the smallest value, if negative) to the largest series'
    /// 99th percentile, so one far outlier does not squash the others.
    fn x_range(&self) -> Range<f64> {
        let mut lo = 0.0f64;
        let mut hi = 0.0f64;
        for (_, v) in self.series {
            let mut f: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
            if f.is_empty() {
                continue;
            }
            f.sort_by(f64::total_cmp);
            lo = lo.min(f[0]);
            hi = hi.max(f[((f.len() - 1) as f64 * 0.99) as usize]);
        }
        if hi <= lo {
            hi = lo + 1.0;
        }
        lo..hi
    }

    /// Percentage of each series' values per bin (values beyond the range in the last bin).
    fn fractions(&self, range: &Range<f64>) -> Vec<Vec<f64>> {
        let width = (range.end - range.start) / BINS as f64;
        self.series
            .iter()
            .map(|(_, v)| {
                let mut counts = vec![0usize; BINS];
                let mut n = 0usize;
                for x in v.iter().filter(|x| x.is_finite()) {
                    let b = (((x - range.start) / width).floor().max(0.0) as usize).min(BINS - 1);
                    counts[b] += 1;
                    n += 1;
                }
                counts
                    .iter()
                    .map(|&c| 100.0 * c as f64 / n.max(1) as f64)
                    .collect()
            })
            .collect()
    }
}

impl Draw for Histograms<'_> {
    fn size(&self) -> (u32, u32) {
        (1200, 750)
    }

    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
        style: Style,
        _max_points: usize,
    ) -> DrawResult {
        let range = self.x_range();
        let fractions = self.fractions(&range);
        let top = fractions.iter().flatten().copied().fold(0.0, f64::max);
        let width = (range.end - range.start) / BINS as f64;
        let mut builder = ChartBuilder::on(root);
        builder
            .margin(15)
            .x_label_area_size(style.label_area(45))
            .y_label_area_size(style.label_area(60));
        if style.text {
            builder.caption("error distribution", style.font(24));
        }
        let mut chart = builder
            .build_cartesian_2d(range.clone(), 0.0..(top * 1.1).max(1e-6))
            .map_err(err)?;
        let mut mesh = chart.configure_mesh();
        if style.text {
            mesh.x_desc(self.x_label)
                .y_desc("share of points (%)")
                .label_style(style.font(15));
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw().map_err(err)?;
        // Step outlines, not bars: every series stays visible on the shared axes.
        for (i, ((name, _), f)) in self.series.iter().zip(&fractions).enumerate() {
            let c = colour(i);
            let mut points = vec![(range.start, 0.0)];
            for (b, v) in f.iter().enumerate() {
                let x0 = range.start + b as f64 * width;
                points.push((x0, *v));
                points.push((x0 + width, *v));
            }
            points.push((range.end, 0.0));
            let line_style = c.stroke_width(if i == 0 { 3 } else { 2 });
            let drawn = chart
                .draw_series(std::iter::once(PathElement::new(points, line_style)))
                .map_err(err)?;
            if style.text {
                drawn
                    .label(name.as_str())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], line_style));
            }
        }
        if style.text {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .label_font(style.font(15))
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .draw()
                .map_err(err)?;
        }
        Ok(())
    }
}

/// Histograms of several error series (the method and the baselines) on the same axes and
/// bins, as shares of each series' points: the paper's Fig. 8.
pub fn plot_error_histograms(
    series: &[(String, Vec<f64>)],
    path_stem: &Path,
    x_label: &str,
) -> Result<Figure> {
    if series.is_empty() {
        return Err(Error::input("error series", "report: none to draw"));
    }
    render(path_stem, &Histograms { series, x_label }, default_style())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn distinct_colours(path: &Path) -> usize {
        let img = image::open(path).expect("png decodes").into_rgb8();
        let mut seen: Vec<[u8; 3]> = img.pixels().map(|p| p.0).collect();
        seen.sort_unstable();
        seen.dedup();
        seen.len()
    }

    #[test]
    fn pictures_without_text_still_draw_their_marks() {
        let dir = tempfile::tempdir().expect("tempdir");
        let series = vec![
            (
                "a".to_string(),
                (0..500).map(|i| f64::from(i) * 0.001).collect(),
            ),
            (
                "b".to_string(),
                (0..500).map(|i| f64::from(i % 50) * 0.004).collect(),
            ),
        ];
        let stem = dir.path().join("hist");
        let fig = render(
            &stem,
            &Histograms {
                series: &series,
                x_label: "m",
            },
            Style { text: false },
        )
        .expect("render");
        assert!(distinct_colours(&fig.png) >= 3);
        let svg = std::fs::read_to_string(&fig.svg).expect("svg");
        assert!(svg.contains("<svg") && !svg.contains("<text"));
    }

    #[test]
    fn ranges_and_subsampling() {
        assert_eq!(range_of([f64::NAN].into_iter()), 0.0..1.0);
        let r = range_of([2.0, 2.0].into_iter());
        assert!(r.start < 2.0 && r.end > 2.0);
        let pts = vec![[0.0; 3]; 1000];
        assert_eq!(subsample(&pts, 100).count(), 100);
        let (x, y) = equal_aspect(0.0..10.0, 0.0..1.0, 100.0, 100.0);
        assert!(((x.end - x.start) - (y.end - y.start)).abs() < 1e-12);
    }
}
