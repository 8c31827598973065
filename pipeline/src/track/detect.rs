//! Shi–Tomasi corner detection in the empty cells of a grid laid evenly over the sphere.
//!
//! The grid's rows are bands of equal height in v between the latitude limits; each band has
//! as many cells as fit its circumference (W cos(lat) / cell), so cells cover about the same
//! solid angle everywhere and features spread evenly over the sphere rather than crowding
//! where the equirectangular image stretches. A cell that holds a live track is skipped, so
//! re-detection fills only the holes left as tracks die.

use super::pyramid::Level;
use rayon::prelude::*;

/// A corner: its pixel centre (DESIGN §2) and Shi–Tomasi score (smallest eigenvalue of the
/// 3x3-averaged structure tensor, (grey levels / pixel)²).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    /// The grid cell it was found in.
    pub cell: usize,
    pub u: f64,
    pub v: f64,
    pub score: f32,
}

#[derive(Debug, Clone)]
struct Band {
    j0: usize,
    j1: usize,
    cols: usize,
    first_cell: usize,
}

/// The detection grid of a `width` x `height` panorama.
#[derive(Debug, Clone)]
pub struct CellGrid {
    width: usize,
    bands: Vec<Band>,
    cells: usize,
}

impl CellGrid {
    /// A grid of about `cell_px`-sized cells (at the equator) between latitudes ±`lat_limit_rad`,
    /// keeping `border_px` rows away from the image's top and bottom.
    pub fn new(
        width: usize,
        height: usize,
        cell_px: f64,
        lat_limit_rad: f64,
        border_px: usize,
    ) -> CellGrid {
        let h = height as f64;
        let lim = lat_limit_rad.clamp(0.0, std::f64::consts::FRAC_PI_2);
        let v_min = (h * (0.5 - lim / std::f64::consts::PI)).max(border_px as f64);
        let v_max = (h * (0.5 + lim / std::f64::consts::PI)).min(h - border_px as f64);
        let (j_min, j_max) = (v_min.ceil() as usize, v_max.floor() as usize);
        let cell = cell_px.max(2.0);
        let mut bands = Vec::new();
        let mut cells = 0;
        let mut j0 = j_min;
        while j0 < j_max {
            let j1 = ((j0 as f64 + cell).round() as usize).min(j_max);
            let v_mid = 0.5 * (j0 + j1) as f64;
            let lat = (0.5 - v_mid / h) * std::f64::consts::PI;
            let cols = ((width as f64 * lat.cos() / cell).round() as usize).max(1);
            bands.push(Band {
                j0,
                j1,
                cols,
                first_cell: cells,
            });
            cells += cols;
            j0 = j1;
        }
        CellGrid {
            width,
            bands,
            cells,
        }
    }

    /// Number of cells.
    pub fn len(&self) -> usize {
        self.cells
    }

    /// Whether the grid has no cells (latitude limit of zero, or a tiny image).
    pub fn is_empty(&self) -> bool {
        self.cells == 0
    }

    /// The cell holding pixel position (u, v), or None outside the latitude band.
    pub fn cell_of(&self, u: f64, v: f64) -> Option<usize> {
        if !(u.is_finite() && v.is_finite()) {
            return None;
        }
        let j = v.floor();
        let k = self
            .bands
            .partition_point(|b| (b.j1 as f64) <= j)
            .min(self.bands.len().checked_sub(1)?);
        let b = &self.bands[k];
        if j < b.j0 as f64 || j >= b.j1 as f64 {
            return None;
        }
        let u = u.rem_euclid(self.width as f64);
        let c = ((u * b.cols as f64 / self.width as f64) as usize).min(b.cols - 1);
        Some(b.first_cell + c)
    }

    /// Pixel index bounds `(i0, i1, j0, j1)` (half-open) of a cell.
    fn bounds(&self, cell: usize) -> (usize, usize, usize, usize) {
        let k = self
            .bands
            .partition_point(|b| b.first_cell + b.cols <= cell);
        let b = &self.bands[k];
        let c = cell - b.first_cell;
        let i0 = c * self.width / b.cols;
        let i1 = (c + 1) * self.width / b.cols;
        (i0, i1, b.j0, b.j1)
    }
}

/// The best corner of one cell, if any scores at least `min_score`.
fn best_in_cell(level: &Level, grid: &CellGrid, cell: usize, min_score: f32) -> Option<Candidate> {
    let (i0, i1, j0, j1) = grid.bounds(cell);
    let (i0, i1, j0, j1) = (i0 as isize, i1 as isize, j0 as isize, j1 as isize);
    let gw = (i1 - i0 + 2) as usize;
    let gh = (j1 - j0 + 2) as usize;
    // Sobel gradients (grey levels / pixel) over the cell plus a one-pixel ring.
    let mut xx = vec![0.0f32; gw * gh];
    let mut xy = vec![0.0f32; gw * gh];
    let mut yy = vec![0.0f32; gw * gh];
    for (b, j) in (j0 - 1..j1 + 1).enumerate() {
        for (a, i) in (i0 - 1..i1 + 1).enumerate() {
            let p = |di: isize, dj: isize| level.at(i + di, j + dj);
            let gx = (p(1, -1) + 2.0 * p(1, 0) + p(1, 1) - p(-1, -1) - 2.0 * p(-1, 0) - p(-1, 1))
                * 0.125;
            let gy = (p(-1, 1) + 2.0 * p(0, 1) + p(1, 1) - p(-1, -1) - 2.0 * p(0, -1) - p(1, -1))
                * 0.125;
            let k = b * gw + a;
            xx[k] = gx * gx;
            xy[k] = gx * gy;
            yy[k] = gy * gy;
        }
    }
    let mut best: Option<Candidate> = None;
    for b in 1..gh - 1 {
        for a in 1..gw - 1 {
            let (mut sxx, mut sxy, mut syy) = (0.0f32, 0.0f32, 0.0f32);
            for db in b - 1..=b + 1 {
                for da in a - 1..=a + 1 {
                    let k = db * gw + da;
                    sxx += xx[k];
                    sxy += xy[k];
                    syy += yy[k];
                }
            }
            let (sxx, sxy, syy) = (sxx / 9.0, sxy / 9.0, syy / 9.0);
            let score = 0.5 * (sxx + syy - ((sxx - syy).powi(2) + 4.0 * sxy * sxy).sqrt());
            if score >= min_score && best.is_none_or(|c| score > c.score) {
                best = Some(Candidate {
                    cell,
                    u: (i0 + a as isize - 1) as f64 + 0.5,
                    v: (j0 + b as isize - 1) as f64 + 0.5,
                    score,
                });
            }
        }
    }
    best
}

/// The best corner of every cell not marked `occupied` (indexed by cell), in cell order.
/// `parallel` picks the rayon twin; both give the same list.
pub fn detect_in_empty_cells(
    level: &Level,
    grid: &CellGrid,
    occupied: &[bool],
    min_score: f32,
    parallel: bool,
) -> Vec<Candidate> {
    let run = |cell: usize| {
        if occupied.get(cell).copied().unwrap_or(false) {
            None
        } else {
            best_in_cell(level, grid, cell, min_score)
        }
    };
    if parallel {
        (0..grid.len()).into_par_iter().filter_map(run).collect()
    } else {
        (0..grid.len()).filter_map(run).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_cells_cover_the_band_evenly() {
        let g = CellGrid::new(2048, 1024, 32.0, 70f64.to_radians(), 4);
        assert!(!g.is_empty());
        // Equator band has about W/32 cells, high bands fewer.
        let eq = g.cell_of(0.5, 512.0).expect("equator");
        let eq_next = g.cell_of(2047.5, 512.0).expect("equator");
        assert!(eq_next - eq + 1 >= 60);
        assert!(
            g.cell_of(10.0, 10.0).is_none(),
            "polar cap is outside the grid"
        );
        for cell in 0..g.len() {
            let (i0, i1, j0, j1) = g.bounds(cell);
            let centre = ((i0 + i1) as f64 * 0.5, (j0 + j1) as f64 * 0.5);
            assert_eq!(g.cell_of(centre.0, centre.1), Some(cell));
        }
        // Wrapped u maps to the same cell.
        assert_eq!(g.cell_of(100.0, 300.0), g.cell_of(100.0 + 2048.0, 300.0));
    }

    #[test]
    fn finds_a_corner_and_skips_occupied_cells() {
        let img = image::GrayImage::from_fn(256, 128, |i, j| {
            image::Luma([if (100..140).contains(&i) && (50..80).contains(&j) {
                200
            } else {
                40
            }])
        });
        let p = super::super::pyramid::Pyramid::build(&img, 1, 8, 2, false);
        let g = CellGrid::new(256, 128, 16.0, 80f64.to_radians(), 8);
        let occ = vec![false; g.len()];
        let c = detect_in_empty_cells(&p.levels[0], &g, &occ, 50.0, false);
        // The rectangle's four corners, nothing on its straight edges.
        assert_eq!(c.len(), 4, "{c:?}");
        for k in &c {
            let near = |a: f64, b: f64| (a - b).abs() <= 2.0;
            assert!((near(k.u, 100.0) || near(k.u, 140.0)) && (near(k.v, 50.0) || near(k.v, 80.0)));
        }
        let cell = g.cell_of(c[0].u, c[0].v).expect("cell");
        let mut occ = occ;
        occ[cell] = true;
        let c2 = detect_in_empty_cells(&p.levels[0], &g, &occ, 50.0, true);
        assert_eq!(c2.len(), 3);
        assert_eq!(&c2[..], &c[1..]);
    }
}
