//! The in-memory point cloud every reader produces and every writer and stage consumes:
//! columnar, so that a 3 M-point scan is one allocation per field, and optional fields stay
//! absent rather than filled with placeholders.

use nalgebra::Isometry3;

/// One scan: points in the frame its source says (the scanner frame L for raw scans, the world
/// frame W for rectified ones), with per-point attributes of the same length.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Scan {
    /// Name of the scan inside its file (E57 scan name, file stem otherwise).
    pub name: String,
    /// Coordinates in metres.
    pub points: Vec<[f64; 3]>,
    /// Reflectance normalised to [0, 1] (from the file's intensity limits where it has them).
    pub intensity: Option<Vec<f32>>,
    /// Absolute time of each point in seconds.
    pub time_s: Option<Vec<f64>>,
    /// Row (index within a profile) of a structured scan.
    pub row: Option<Vec<u32>>,
    /// Column (profile index) of a structured scan.
    pub column: Option<Vec<u32>>,
    /// 8-bit RGB colour.
    pub color: Option<Vec<[u8; 3]>>,
    /// The file's own pose of this scan (E57 scan pose, PTX transform): maps scan coordinates
    /// into the file's common frame. Identity when the file gives none.
    pub pose: Isometry3<f64>,
    /// The acquisition's start and end time in seconds, when the file records them (E57
    /// `acquisitionStart`/`acquisitionEnd`): with the row/column grid, this dates the points of
    /// a structured scan that has no per-point time.
    pub acquisition_s: Option<(f64, f64)>,
}

impl Scan {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether the scan has no points.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Checks that every present attribute has one value per point, coordinates and times are
    /// finite, and intensities lie in [0, 1]. The message names the first offending index.
    pub fn check_consistent(&self) -> Result<(), String> {
        let n = self.points.len();
        let lens = [
            ("intensity", self.intensity.as_ref().map(Vec::len)),
            ("time", self.time_s.as_ref().map(Vec::len)),
            ("row", self.row.as_ref().map(Vec::len)),
            ("column", self.column.as_ref().map(Vec::len)),
            ("color", self.color.as_ref().map(Vec::len)),
        ];
        for (field, len) in lens {
            if let Some(len) = len
                && len != n
            {
                return Err(format!("{field} has {len} values for {n} points"));
            }
        }
        if let Some(i) = self
            .points
            .iter()
            .position(|p| p.iter().any(|c| !c.is_finite()))
        {
            return Err(format!(
                "point {i} has a non-finite coordinate {:?}",
                self.points[i]
            ));
        }
        if let Some(t) = &self.time_s
            && let Some(i) = t.iter().position(|v| !v.is_finite())
        {
            return Err(format!("point {i} has a non-finite time {}", t[i]));
        }
        if let Some(v) = &self.intensity
            && let Some(i) = v.iter().position(|v| !(0.0..=1.0).contains(v))
        {
            return Err(format!("point {i} has intensity {} outside [0, 1]", v[i]));
        }
        Ok(())
    }

    /// Index of the first point whose time is earlier than its predecessor's, if any.
    pub fn first_time_reversal(&self) -> Option<usize> {
        let t = self.time_s.as_ref()?;
        t.windows(2).position(|w| w[1] < w[0]).map(|i| i + 1)
    }

    /// Reorders all fields by time (stable), for formats whose points arrive unsorted.
    pub fn sort_by_time(&mut self) {
        let Some(t) = &self.time_s else { return };
        let mut order: Vec<usize> = (0..t.len()).collect();
        order.sort_by(|&a, &b| t[a].total_cmp(&t[b]));
        fn permute<T: Copy>(v: &mut Vec<T>, order: &[usize]) {
            let out: Vec<T> = order.iter().map(|&i| v[i]).collect();
            *v = out;
        }
        permute(&mut self.points, &order);
        if let Some(v) = &mut self.intensity {
            permute(v, &order);
        }
        if let Some(v) = &mut self.time_s {
            permute(v, &order);
        }
        if let Some(v) = &mut self.row {
            permute(v, &order);
        }
        if let Some(v) = &mut self.column {
            permute(v, &order);
        }
        if let Some(v) = &mut self.color {
            permute(v, &order);
        }
    }

    /// The time span `(first, last)` of the points, if they carry time.
    pub fn time_range(&self) -> Option<(f64, f64)> {
        let t = self.time_s.as_ref()?;
        let lo = t.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = t.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        (lo <= hi).then_some((lo, hi))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sorting_keeps_attributes_together() {
        let mut s = Scan {
            points: vec![[1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0]],
            time_s: Some(vec![3.0, 1.0, 2.0]),
            intensity: Some(vec![0.3, 0.1, 0.2]),
            ..Default::default()
        };
        assert_eq!(s.first_time_reversal(), Some(1));
        s.sort_by_time();
        assert_eq!(s.points[0][0], 2.0);
        assert_eq!(s.intensity.as_ref().map(|v| v[2]), Some(0.3));
        assert_eq!(s.first_time_reversal(), None);
    }

    #[test]
    fn consistency_names_the_problem() {
        let s = Scan {
            points: vec![[f64::NAN, 0.0, 0.0]],
            ..Default::default()
        };
        assert!(s.check_consistent().unwrap_err().contains("point 0"));
        let s = Scan {
            points: vec![[0.0; 3]],
            time_s: Some(vec![]),
            ..Default::default()
        };
        assert!(
            s.check_consistent()
                .unwrap_err()
                .contains("time has 0 values")
        );
    }
}
