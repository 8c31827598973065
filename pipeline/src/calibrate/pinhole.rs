//! The perspective camera with Brown–Conrady distortion (`rig::CameraModel::Pinhole`), and the
//! one camera projection type the calibration works through, so the same code calibrates an
//! equirectangular panorama and a pinhole image.
//!
//! A pinhole camera's frame C is the usual optical frame: x right, y down, z forward (the
//! extrinsic maps the scanner frame into it); an equirectangular camera's frame is DESIGN §2's.

use crate::geometry::{equirect_project, equirect_unproject};
use crate::rig::CameraModel;
use nalgebra::Vector3;

/// Intrinsics of a perspective camera; distortion `[k1, k2, p1, p2, k3]` (OpenCV order).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pinhole {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub distortion: [f64; 5],
}

impl Pinhole {
    /// Distorts normalised image coordinates (x/z, y/z).
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let [k1, k2, p1, p2, k3] = self.distortion;
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        (
            x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
        )
    }

    /// Inverts [`Pinhole::distort`] by Newton iterations (numerical 2x2 Jacobian); None when it
    /// does not converge (far outside the calibrated field).
    pub fn undistort(&self, xd: f64, yd: f64) -> Option<(f64, f64)> {
        let (mut x, mut y) = (xd, yd);
        for _ in 0..30 {
            let (fx, fy) = self.distort(x, y);
            let (ex, ey) = (fx - xd, fy - yd);
            if ex.abs() < 1e-12 && ey.abs() < 1e-12 {
                return Some((x, y));
            }
            let h = 1e-7;
            let (ax, ay) = self.distort(x + h, y);
            let (bx, by) = self.distort(x, y + h);
            let (j00, j10, j01, j11) = ((ax - fx) / h, (ay - fy) / h, (bx - fx) / h, (by - fy) / h);
            let det = j00 * j11 - j01 * j10;
            if !det.is_finite() || det.abs() < 1e-12 {
                return None;
            }
            x -= (j11 * ex - j01 * ey) / det;
            y -= (-j10 * ex + j00 * ey) / det;
        }
        let (fx, fy) = self.distort(x, y);
        ((fx - xd).abs() < 1e-9 && (fy - yd).abs() < 1e-9).then_some((x, y))
    }

    /// Pixel position of a direction in C, or None behind the camera or off the image.
    pub fn project(&self, b: &Vector3<f64>) -> Option<(f64, f64)> {
        if b.z <= 1e-9 * b.norm() {
            return None;
        }
        let (x, y) = (b.x / b.z, b.y / b.z);
        // Far outside the field the polynomial folds back: refuse rather than alias.
        if x * x + y * y > self.max_r2() {
            return None;
        }
        let (xd, yd) = self.distort(x, y);
        let (u, v) = (self.fx * xd + self.cx, self.fy * yd + self.cy);
        (u >= 0.0 && v >= 0.0 && u <= f64::from(self.width) && v <= f64::from(self.height))
            .then_some((u, v))
    }

    /// Unit bearing in C of a pixel position.
    pub fn unproject(&self, u: f64, v: f64) -> Option<Vector3<f64>> {
        let (x, y) = self.undistort((u - self.cx) / self.fx, (v - self.cy) / self.fy)?;
        Some(Vector3::new(x, y, 1.0).normalize())
    }

    /// Squared normalised radius within which the distortion is trusted: the image corners'
    /// undistorted radius with some margin.
    fn max_r2(&self) -> f64 {
        let (w, h) = (f64::from(self.width), f64::from(self.height));
        let corner = ((w.max(self.cx) - self.cx.min(0.0)) / self.fx)
            .hypot((h.max(self.cy) - self.cy.min(0.0)) / self.fy);
        (1.5 * corner).powi(2)
    }
}

/// A camera's projection, the only thing calibration needs to know of its model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Camera {
    /// Equirectangular panorama (DESIGN §2), `width x height`.
    Equirect {
        width: u32,
        height: u32,
    },
    Pinhole(Pinhole),
}

impl Camera {
    /// The projection of a rig's camera model.
    pub fn from_model(model: &CameraModel) -> Camera {
        match *model {
            CameraModel::Equirectangular { width, height } => Camera::Equirect { width, height },
            CameraModel::Pinhole {
                width,
                height,
                fx,
                fy,
                cx,
                cy,
                distortion,
            } => Camera::Pinhole(Pinhole {
                width,
                height,
                fx,
                fy,
                cx,
                cy,
                distortion,
            }),
        }
    }

    /// Image size (width, height).
    pub fn size(&self) -> (u32, u32) {
        match self {
            Camera::Equirect { width, height } => (*width, *height),
            Camera::Pinhole(p) => (p.width, p.height),
        }
    }

    /// Pixel position (continuous, pixel centres at +0.5) of a direction in C.
    pub fn project(&self, b: &Vector3<f64>) -> Option<(f64, f64)> {
        match self {
            Camera::Equirect { width, height } => {
                let (u, v) = equirect_project(b, f64::from(*width), f64::from(*height));
                (u.is_finite() && v.is_finite()).then_some((u, v))
            }
            Camera::Pinhole(p) => p.project(b),
        }
    }

    /// Unit bearing in C of a pixel position.
    pub fn unproject(&self, u: f64, v: f64) -> Option<Vector3<f64>> {
        match self {
            Camera::Equirect { width, height } => Some(equirect_unproject(
                u,
                v,
                f64::from(*width),
                f64::from(*height),
            )),
            Camera::Pinhole(p) => p.unproject(u, v),
        }
    }

    /// Angle one pixel spans near the image centre, radians.
    pub fn pixel_rad(&self) -> f64 {
        match self {
            Camera::Equirect { width, .. } => std::f64::consts::TAU / f64::from(*width),
            Camera::Pinhole(p) => 1.0 / p.fx.max(p.fy),
        }
    }

    /// Whether image columns wrap around (a full panorama).
    pub fn wraps(&self) -> bool {
        matches!(self, Camera::Equirect { .. })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn cam() -> Pinhole {
        Pinhole {
            width: 1920,
            height: 1200,
            fx: 2109.75,
            fy: 2071.72,
            cx: 949.828,
            cy: 576.237,
            distortion: [-0.108, 0.1387, -0.0038, -0.0048, 0.0],
        }
    }

    proptest! {
        #[test]
        fn pinhole_round_trip(u in 1.0f64..1919.0, v in 1.0f64..1199.0) {
            let c = cam();
            let b = c.unproject(u, v).expect("unproject");
            let (u2, v2) = c.project(&b).expect("project");
            prop_assert!((u - u2).abs() < 1e-6 && (v - v2).abs() < 1e-6, "{u} {v} -> {u2} {v2}");
        }
    }

    #[test]
    fn pinhole_centre_and_behind() {
        let c = cam();
        let (u, v) = c.project(&Vector3::z()).expect("centre");
        assert!((u - c.cx).abs() < 1e-9 && (v - c.cy).abs() < 1e-9);
        assert!(c.project(&-Vector3::z()).is_none());
        assert!(c.project(&Vector3::x()).is_none());
        let e = Camera::Equirect {
            width: 512,
            height: 256,
        };
        let (u, _) = e.project(&Vector3::x()).expect("equirect");
        assert!((u - 256.0).abs() < 1e-9);
    }
}
