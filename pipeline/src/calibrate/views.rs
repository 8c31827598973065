//! Perspective views of a panorama (or of a pinhole image) in several directions: the paper's
//! "wrap a panorama into several perspective images" (§3.2). Corners and patches are found on
//! these undistorted views, then lifted back to bearings. A view's "down" is toward the
//! sensor's nadir, so views of two roughly upright sensors show features the same way up.

use super::pinhole::Camera;
use nalgebra::{Matrix3, Vector3};

/// A grey image of f32 values; NaN marks "no data" (sky in a reflectance image, outside a
/// pinhole's field).
#[derive(Debug, Clone, PartialEq)]
pub struct Plane {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl Plane {
    /// An image of `width x height` filled with `value`.
    pub fn filled(width: usize, height: usize, value: f32) -> Plane {
        Plane {
            width,
            height,
            data: vec![value; width * height],
        }
    }

    /// Value at integer pixel (i, j); NaN outside.
    pub fn at(&self, i: isize, j: isize) -> f32 {
        if i < 0 || j < 0 || i as usize >= self.width || j as usize >= self.height {
            return f32::NAN;
        }
        self.data[j as usize * self.width + i as usize]
    }

    /// Bilinear value at continuous position (u, v) (pixel centres at +0.5); columns wrap when
    /// `wrap`. NaN if any of the four neighbours is NaN or outside.
    pub fn sample(&self, u: f64, v: f64, wrap: bool) -> f32 {
        let x = u - 0.5;
        let y = v - 0.5;
        if !(x.is_finite() && y.is_finite()) {
            return f32::NAN;
        }
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = ((x - x0) as f32, (y - y0) as f32);
        let (mut i0, j0) = (x0 as isize, y0 as isize);
        let w = self.width as isize;
        let mut i1 = i0 + 1;
        if wrap {
            i0 = i0.rem_euclid(w);
            i1 = i1.rem_euclid(w);
        }
        let a = self.at(i0, j0);
        let b = self.at(i1, j0);
        let c = self.at(i0, j0 + 1);
        let d = self.at(i1, j0 + 1);
        let top = a + (b - a) * fx;
        let bottom = c + (d - c) * fx;
        top + (bottom - top) * fy
    }

    /// A copy blurred by a separable [1 4 6 4 1]/16 kernel; NaN spreads (a window touching no
    /// data has none).
    pub fn blurred(&self) -> Plane {
        const K: [f32; 5] = [1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0];
        let (w, h) = (self.width as isize, self.height as isize);
        let mut tmp = Plane::filled(self.width, self.height, f32::NAN);
        for j in 0..h {
            for i in 0..w {
                let s: f32 = (0..5)
                    .map(|k| K[k] * self.at((i + k as isize - 2).clamp(0, w - 1), j))
                    .sum();
                tmp.data[(j * w + i) as usize] = s;
            }
        }
        let mut out = Plane::filled(self.width, self.height, f32::NAN);
        for j in 0..h {
            for i in 0..w {
                let s: f32 = (0..5)
                    .map(|k| K[k] * tmp.at(i, (j + k as isize - 2).clamp(0, h - 1)))
                    .sum();
                out.data[(j * w + i) as usize] = s;
            }
        }
        out
    }

    /// Grey image for pictures: values mapped from [lo, hi] to 0..255, NaN black.
    pub fn to_gray(&self, lo: f32, hi: f32) -> image::GrayImage {
        let span = (hi - lo).max(1e-6);
        image::GrayImage::from_fn(self.width as u32, self.height as u32, |i, j| {
            let v = self.data[j as usize * self.width + i as usize];
            image::Luma([if v.is_nan() {
                0
            } else {
                (255.0 * (v - lo) / span).round().clamp(0.0, 255.0) as u8
            }])
        })
    }
}

/// A virtual perspective camera inside a sensor's frame: square image of `size` pixels with
/// focal length `focal_px`, axes `right`, `down`, `forward` given in the sensor frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    /// Rows: right, down, forward (sensor frame → view frame).
    pub rot_view_sensor: Matrix3<f64>,
    pub focal_px: f64,
    pub size: usize,
}

impl View {
    /// A view looking along `forward`, its "down" as close to `nadir` as the geometry allows.
    pub fn looking(
        forward: &Vector3<f64>,
        nadir: &Vector3<f64>,
        focal_px: f64,
        size: usize,
    ) -> View {
        let f = forward.normalize();
        let mut down = nadir - f * nadir.dot(&f);
        if down.norm() < 1e-6 {
            down = f.cross(&Vector3::x());
            if down.norm() < 1e-6 {
                down = f.cross(&Vector3::y());
            }
        }
        let down = down.normalize();
        let right = down.cross(&f);
        View {
            rot_view_sensor: Matrix3::from_rows(&[
                right.transpose(),
                down.transpose(),
                f.transpose(),
            ]),
            focal_px,
            size,
        }
    }

    /// Bearing in the sensor frame of a view pixel position.
    pub fn bearing(&self, x: f64, y: f64) -> Vector3<f64> {
        let c = self.size as f64 * 0.5;
        let d = Vector3::new((x - c) / self.focal_px, (y - c) / self.focal_px, 1.0);
        (self.rot_view_sensor.transpose() * d).normalize()
    }

    /// View pixel position of a bearing in the sensor frame, if in front of the view.
    pub fn project(&self, b: &Vector3<f64>) -> Option<(f64, f64)> {
        let d = self.rot_view_sensor * b;
        if d.z <= 1e-6 {
            return None;
        }
        let c = self.size as f64 * 0.5;
        Some((c + self.focal_px * d.x / d.z, c + self.focal_px * d.y / d.z))
    }

    /// The view rendered from an image of `camera` (bilinear; NaN where the camera sees
    /// nothing).
    pub fn render(&self, image: &Plane, camera: &Camera) -> Plane {
        let mut out = Plane::filled(self.size, self.size, f32::NAN);
        for j in 0..self.size {
            for i in 0..self.size {
                let b = self.bearing(i as f64 + 0.5, j as f64 + 0.5);
                if let Some((u, v)) = camera.project(&b) {
                    out.data[j * self.size + i] = image.sample(u, v, camera.wraps());
                }
            }
        }
        out
    }
}

/// View directions covering a sensor's field: for a panorama a ring of yaws at three pitches
/// (and the camera's own axis for a pinhole), each view `fov_rad` wide at `pixel_rad` per
/// pixel. `nadir` is the sensor frame's "down".
pub fn view_set(camera: &Camera, nadir: &Vector3<f64>, pixel_rad: f64, fov_rad: f64) -> Vec<View> {
    let focal = 1.0 / pixel_rad.tan();
    let size = ((2.0 * focal * (0.5 * fov_rad).tan()).round() as usize).max(16);
    match camera {
        Camera::Pinhole(p) => {
            // One view along the optical axis, wide enough for the whole image.
            let half = (f64::from(p.width) / (2.0 * p.fx)).max(f64::from(p.height) / (2.0 * p.fy));
            let size = ((2.0 * focal * half).round() as usize).clamp(16, 4096);
            vec![View::looking(&Vector3::z(), nadir, focal, size)]
        }
        Camera::Equirect { .. } => sphere_views(nadir, focal, size, fov_rad),
    }
}

/// A ring of views around the sphere of a sensor whose down is `nadir`: yaw steps of about
/// 0.8 fov at pitches 0 and ±0.8 fov (within ±60°).
pub fn sphere_views(nadir: &Vector3<f64>, focal_px: f64, size: usize, fov_rad: f64) -> Vec<View> {
    let up = -nadir.normalize();
    let east = if up.cross(&Vector3::x()).norm() > 0.3 {
        up.cross(&Vector3::x()).cross(&up).normalize()
    } else {
        up.cross(&Vector3::y()).cross(&up).normalize()
    };
    let north = up.cross(&east);
    let step = 0.8 * fov_rad;
    let mut views = Vec::new();
    let pitch_max = 60f64.to_radians();
    let pitches: Vec<f64> = {
        let k = (pitch_max / step).floor() as i32;
        (-k..=k).map(|i| f64::from(i) * step).collect()
    };
    for pitch in pitches {
        let n = ((std::f64::consts::TAU * pitch.cos() / step).ceil() as usize).max(3);
        for y in 0..n {
            let yaw = std::f64::consts::TAU * y as f64 / n as f64;
            let f = (east * yaw.cos() + north * yaw.sin()) * pitch.cos() + up * pitch.sin();
            views.push(View::looking(&f, nadir, focal_px, size));
        }
    }
    views
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn view_round_trip_and_orientation() {
        let v = View::looking(&Vector3::new(1.0, 0.2, 0.1), &-Vector3::z(), 200.0, 128);
        let b = v.bearing(30.5, 90.25);
        let (x, y) = v.project(&b).expect("in front");
        assert!((x - 30.5).abs() < 1e-9 && (y - 90.25).abs() < 1e-9);
        // Down in the view is down in the sensor.
        let top = v.bearing(64.0, 10.0);
        let bottom = v.bearing(64.0, 118.0);
        assert!(top.z > bottom.z);
    }

    #[test]
    fn sphere_views_cover_the_horizon() {
        let views = sphere_views(&-Vector3::z(), 100.0, 100, 60f64.to_radians());
        for k in 0..36 {
            let a = f64::from(k) * 10f64.to_radians();
            let b = Vector3::new(a.cos(), a.sin(), 0.3);
            let seen = views.iter().any(|v| {
                v.project(&b)
                    .is_some_and(|(x, y)| (0.0..100.0).contains(&x) && (0.0..100.0).contains(&y))
            });
            assert!(seen, "direction {k} not covered");
        }
    }

    #[test]
    fn sampling_wraps_and_marks_holes() {
        let mut p = Plane::filled(4, 2, 1.0);
        p.data[3] = 3.0;
        assert!((p.sample(4.0, 0.5, true) - 2.0).abs() < 1e-6);
        assert!(p.sample(4.0, 0.5, false).is_nan());
        p.data[0] = f32::NAN;
        assert!(p.sample(0.5, 0.5, false).is_nan());
    }
}
