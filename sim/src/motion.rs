//! The rig's true motion as a continuous-time model: the camera pose `T_SC(t)` in the scene
//! frame is a mean pose times sums of sinusoids and smooth gust responses (every term C∞, so
//! the truth is C2 and never piecewise linear). Parameters are drawn from the seed's motion
//! stream; `static` is the mean pose at every time.

use crate::rng::{Purpose, stream};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use std::f64::consts::TAU;
use std::fmt;
use std::str::FromStr;

/// Which motion the rig makes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MotionKind {
    /// Tethered balloon: pendulum sway of 0.2–1 m, 1–4° tilt, gusts, yaw drift.
    Balloon,
    /// Crane hook: 2–10 cm shaking at 0.5–2 Hz with a twist.
    Crane,
    /// A ground scan: the rig does not move.
    Static,
}

impl MotionKind {
    /// Whether the rig hangs (balloon, crane) rather than standing on the ground.
    pub fn hangs(self) -> bool {
        !matches!(self, MotionKind::Static)
    }
}

impl FromStr for MotionKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "balloon" => Ok(MotionKind::Balloon),
            "crane" => Ok(MotionKind::Crane),
            "static" => Ok(MotionKind::Static),
            _ => Err(format!("unknown motion {s:?} (balloon, crane or static)")),
        }
    }
}

impl fmt::Display for MotionKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            MotionKind::Balloon => "balloon",
            MotionKind::Crane => "crane",
            MotionKind::Static => "static",
        })
    }
}

/// `amp * sin(omega * tau + phase)`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
struct Wave {
    amp: f64,
    omega: f64,
    phase: f64,
}

/// A gust: a sharp but smooth push of width `width_s` at `at_s`, decaying over `decay_s`.
/// Its profile `σ(x) · exp(−softplus(x) · width/decay)`, `x = (τ − at)/width`, is C∞.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
struct Gust {
    at_s: f64,
    width_s: f64,
    decay_s: f64,
    /// Offsets at full strength: x, y, z (m), roll, pitch, yaw (rad).
    amp: [f64; 6],
}

fn softplus(x: f64) -> f64 {
    if x > 30.0 { x } else { x.exp().ln_1p() }
}

fn logistic(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

impl Gust {
    fn profile(&self, tau: f64) -> f64 {
        let x = (tau - self.at_s) / self.width_s;
        logistic(x) * (-softplus(x) * self.width_s / self.decay_s).exp()
    }
}

/// The true motion of the camera frame C in the scene frame S.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Motion {
    pub kind: MotionKind,
    /// Mean camera position in S.
    pub origin_s: [f64; 3],
    /// Mean heading: yaw of C's x axis from S's x axis, radians.
    pub heading_rad: f64,
    /// Time the offsets are measured from (the scan start).
    pub t0_s: f64,
    /// Per axis (x, y, z, roll, pitch, yaw): the waves.
    waves: [Vec<Wave>; 6],
    gusts: Vec<Gust>,
    /// Yaw drift rate, rad/s.
    yaw_rate: f64,
}

fn deg(d: f64) -> f64 {
    d.to_radians()
}

impl Motion {
    /// Draws a motion of `kind` for a scan starting at `t0_s` lasting `duration_s`.
    pub fn new(
        kind: MotionKind,
        seed: u64,
        origin_s: [f64; 3],
        heading_rad: f64,
        t0_s: f64,
        duration_s: f64,
    ) -> Motion {
        let mut rng = stream(seed, Purpose::Motion, kind as u64);
        let mut waves: [Vec<Wave>; 6] = Default::default();
        let mut gusts = Vec::new();
        let mut yaw_rate = 0.0;
        fn wave(rng: &mut rand_chacha::ChaCha8Rng, amp: f64, omega: f64) -> Wave {
            Wave {
                amp,
                omega,
                phase: rng.random_range(0.0..TAU),
            }
        }
        match kind {
            MotionKind::Static => {}
            MotionKind::Balloon => {
                let omega = TAU / rng.random_range(5.0..9.0);
                let sway = rng.random_range(0.2..1.0);
                let tilt = deg(rng.random_range(1.0..4.0));
                for axis in 0..2 {
                    let a = sway
                        * if axis == 0 {
                            1.0
                        } else {
                            rng.random_range(0.4..1.0)
                        };
                    let w1 = omega * rng.random_range(0.95..1.05);
                    waves[axis].push(wave(&mut rng, a, w1));
                    let w2 = w1 * rng.random_range(1.7..2.3);
                    waves[axis].push(wave(&mut rng, 0.25 * a, w2));
                    let w3 = w1 * rng.random_range(3.3..4.1);
                    waves[axis].push(wave(&mut rng, 0.08 * a, w3));
                    // Tilt follows the pendulum, with a faster wobble.
                    let t = tilt
                        * if axis == 0 {
                            1.0
                        } else {
                            rng.random_range(0.5..1.0)
                        };
                    waves[3 + axis].push(wave(&mut rng, t, w1));
                    let fast = TAU * rng.random_range(1.5..3.0);
                    waves[3 + axis].push(wave(&mut rng, deg(0.15), fast));
                }
                let bob = rng.random_range(0.05..0.15);
                let w = TAU / rng.random_range(3.0..6.0);
                waves[2].push(wave(&mut rng, bob, w));
                waves[2].push(wave(&mut rng, 0.3 * bob, 2.3 * w));
                let yaw = deg(rng.random_range(1.0..4.0));
                let w = TAU / rng.random_range(8.0..20.0);
                waves[5].push(wave(&mut rng, yaw, w));
                let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                yaw_rate = sign * deg(rng.random_range(0.1..0.5));
                let n = (duration_s / 10.0).ceil().max(1.0) as usize;
                for k in 0..n {
                    let slot = duration_s / n as f64;
                    let at_s = slot * (k as f64 + rng.random_range(0.2..0.8));
                    let dir = rng.random_range(0.0..TAU);
                    let push = rng.random_range(0.1..0.35);
                    let lean = deg(rng.random_range(0.3..1.2));
                    gusts.push(Gust {
                        at_s,
                        width_s: rng.random_range(0.25..0.6),
                        decay_s: rng.random_range(1.5..3.0),
                        amp: [
                            push * dir.cos(),
                            push * dir.sin(),
                            0.1 * push,
                            lean * dir.sin(),
                            -lean * dir.cos(),
                            0.5 * lean,
                        ],
                    });
                }
            }
            MotionKind::Crane => {
                let shake = rng.random_range(0.02..0.10);
                for (axis, scale) in [(0, 1.0), (1, 1.0), (2, 0.4)] {
                    for share in [0.7, 0.3] {
                        let w = TAU * rng.random_range(0.5..2.0);
                        waves[axis].push(wave(&mut rng, shake * share * scale, w));
                    }
                }
                let twist = deg(rng.random_range(0.5..2.0));
                let w = TAU * rng.random_range(0.2..0.6);
                waves[5].push(wave(&mut rng, twist, w));
                for tilt in &mut waves[3..5] {
                    let w = TAU * rng.random_range(0.5..2.0);
                    let a = deg(rng.random_range(0.1..0.5));
                    tilt.push(wave(&mut rng, a, w));
                }
                let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                yaw_rate = sign * deg(rng.random_range(0.02..0.1));
            }
        }
        Motion {
            kind,
            origin_s,
            heading_rad,
            t0_s,
            waves,
            gusts,
            yaw_rate,
        }
    }

    /// Offsets from the mean pose at `t`: x, y, z (m) and roll, pitch, yaw (rad).
    pub fn offsets(&self, t: f64) -> [f64; 6] {
        let tau = t - self.t0_s;
        let mut out = [0.0; 6];
        for (axis, waves) in self.waves.iter().enumerate() {
            out[axis] = waves
                .iter()
                .map(|w| w.amp * (w.omega * tau + w.phase).sin())
                .sum();
        }
        for g in &self.gusts {
            let p = g.profile(tau);
            for (o, a) in out.iter_mut().zip(g.amp) {
                *o += a * p;
            }
        }
        out[5] += self.yaw_rate * tau;
        out
    }

    /// The true camera pose `T_SC(t)`: maps camera coordinates into the scene frame.
    pub fn t_scene_camera(&self, t: f64) -> Isometry3<f64> {
        let o = self.offsets(t);
        let rot = UnitQuaternion::from_euler_angles(o[3], o[4], self.heading_rad + o[5]);
        let p = Vector3::from(self.origin_s) + Vector3::new(o[0], o[1], o[2]);
        Isometry3::from_parts(Translation3::from(p), rot)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn span(m: &Motion, t0: f64, dur: f64) -> (f64, f64) {
        let mut max_d: f64 = 0.0;
        let mut max_a: f64 = 0.0;
        let p0 = m.t_scene_camera(t0);
        for k in 0..=500 {
            let p = m.t_scene_camera(t0 + dur * f64::from(k) / 500.0);
            max_d = max_d.max((p.translation.vector - p0.translation.vector).norm());
            max_a = max_a.max(p.rotation.angle_to(&p0.rotation));
        }
        (max_d, max_a.to_degrees())
    }

    #[test]
    fn motions_have_their_magnitudes() {
        let t0 = 1.7e9;
        for seed in 0..8 {
            let b = Motion::new(MotionKind::Balloon, seed, [0.0, 0.0, 17.0], 0.3, t0, 20.0);
            let (d, a) = span(&b, t0, 20.0);
            assert!((0.15..3.5).contains(&d), "balloon sway {d} m");
            assert!((0.5..12.0).contains(&a), "balloon tilt {a} deg");
            let c = Motion::new(MotionKind::Crane, seed, [0.0, 0.0, 17.0], 0.3, t0, 20.0);
            let (d, a) = span(&c, t0, 20.0);
            assert!((0.005..0.35).contains(&d), "crane shake {d} m");
            assert!(a < 5.0, "crane twist {a} deg");
            let s = Motion::new(MotionKind::Static, seed, [1.0, 2.0, 1.6], 0.3, t0, 20.0);
            assert_eq!(span(&s, t0, 20.0), (0.0, 0.0));
            assert!((s.t_scene_camera(t0 + 3.0).translation.vector.z - 1.6).abs() < 1e-12);
        }
    }

    #[test]
    fn balloon_velocity_is_far_from_constant_and_smooth() {
        let t0 = 1.7e9;
        let m = Motion::new(MotionKind::Balloon, 3, [0.0; 3], 0.0, t0, 20.0);
        let h = 1e-3;
        let vel = |t: f64| {
            (m.t_scene_camera(t + h).translation.vector
                - m.t_scene_camera(t - h).translation.vector)
                / (2.0 * h)
        };
        let speeds: Vec<f64> = (0..200)
            .map(|k| vel(t0 + 0.1 * f64::from(k)).norm())
            .collect();
        let max = speeds.iter().copied().fold(0.0, f64::max);
        let min = speeds.iter().copied().fold(f64::INFINITY, f64::min);
        assert!(max > 3.0 * min.max(0.01), "speeds {min}..{max}");
        // C2: finite-difference acceleration changes little between close samples.
        let acc = |t: f64| (vel(t + h) - vel(t - h)) / (2.0 * h);
        for k in 0..100 {
            let t = t0 + 0.2 * f64::from(k);
            assert!((acc(t) - acc(t + 1e-3)).norm() < 0.2);
        }
    }

    #[test]
    fn parses_names() {
        assert_eq!("crane".parse::<MotionKind>(), Ok(MotionKind::Crane));
        assert!("boat".parse::<MotionKind>().is_err());
        assert_eq!(MotionKind::Balloon.to_string(), "balloon");
    }
}
