//! Robust losses for iteratively reweighted least squares. Each gives, for a residual of norm
//! `e`, the weight `ρ'(e) / 2e` its squared error enters the normal equations with, and the
//! cost `ρ(e)` (`e²` near zero, so an inlier costs what it would in plain least squares).

/// A robust loss and its scale (in the residual's units).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Loss {
    /// Plain least squares.
    Squared,
    /// [`huber`] with this threshold.
    Huber(f64),
    /// [`cauchy`] with this scale.
    Cauchy(f64),
}

impl Loss {
    /// IRLS weight and cost of a residual of norm `e`.
    pub fn weight_cost(self, e: f64) -> (f64, f64) {
        match self {
            Loss::Squared => (1.0, e * e),
            Loss::Huber(delta) => huber(e, delta),
            Loss::Cauchy(c) => cauchy(e, c),
        }
    }

    /// The cost `ρ(e)` alone.
    pub fn cost(self, e: f64) -> f64 {
        self.weight_cost(e).1
    }

    /// The IRLS weight alone.
    pub fn weight(self, e: f64) -> f64 {
        self.weight_cost(e).0
    }
}

/// IRLS weight and Huber cost `ρ(e)` of a residual of norm `e` for threshold `delta`:
/// `ρ = e²` inside, `2 δ e − δ²` outside; weight `ρ'(e) / 2e`.
pub fn huber(e: f64, delta: f64) -> (f64, f64) {
    if e <= delta {
        (1.0, e * e)
    } else {
        (delta / e, 2.0 * delta * e - delta * delta)
    }
}

/// IRLS weight and Cauchy cost `ρ(e) = c² ln(1 + e²/c²)` of a residual of norm `e` for scale
/// `c`: `e²` near zero like [`huber`], but an error well beyond `c` loses its pull, where
/// Huber's stays constant; errors that are coherent across many residuals (features sliding
/// alike on depth edges) then cannot add up to a bias.
pub fn cauchy(e: f64, c: f64) -> (f64, f64) {
    let r = (e / c).powi(2);
    (1.0 / (1.0 + r), c * c * r.ln_1p())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cauchy_weight_is_its_cost_slope_over_twice_the_error() {
        for e in [1e-4, 0.1, 0.3, 1.0, 10.0] {
            let (w, c) = cauchy(e, 0.3);
            let h = 1e-7;
            let slope = (cauchy(e + h, 0.3).1 - cauchy(e - h, 0.3).1) / (2.0 * h);
            assert!((w - slope / (2.0 * e)).abs() < 1e-5, "{e}: {w} vs {slope}");
            assert!(c <= e * e + 1e-15);
        }
        assert!((cauchy(1e-4, 0.3).1 - 1e-8).abs() < 1e-12);
    }

    #[test]
    fn huber_is_continuous() {
        let (w0, c0) = huber(1.0, 1.0);
        let (_, c1) = huber(1.0 + 1e-9, 1.0);
        assert_eq!(w0, 1.0);
        assert!((c1 - c0).abs() < 1e-8);
        assert!((huber(4.0, 1.0).0 - 0.25).abs() < 1e-12);
    }

    #[test]
    fn huber_weight_is_its_cost_slope_over_twice_the_error() {
        for e in [0.1, 0.5, 2.0, 9.0] {
            let (w, _) = Loss::Huber(1.0).weight_cost(e);
            let h = 1e-7;
            let l = Loss::Huber(1.0);
            let slope = (l.cost(e + h) - l.cost(e - h)) / (2.0 * h);
            assert!((w - slope / (2.0 * e)).abs() < 1e-5);
        }
        assert_eq!(Loss::Squared.weight_cost(3.0), (1.0, 9.0));
    }
}
