//! RANSAC over any minimal solver ([`Estimator`]): samples drawn from [`SplitMix64`] streams
//! fixed by the seed and each hypothesis' number, hypotheses scored in fixed blocks in
//! parallel and merged in order, so results do not depend on the thread count. A hypothesis
//! replaces the best only with strictly more inliers; the search stops early once a
//! hypothesis that good would have been drawn with the configured confidence.

use super::rng::SplitMix64;
use rayon::prelude::*;

/// A model that a minimal sample of data determines.
pub trait Estimator: Sync {
    type Model: Send;
    /// Data a minimal sample holds (at most [`MAX_SAMPLE`]).
    const SAMPLE_SIZE: usize;
    /// Number of data.
    fn len(&self) -> usize;
    /// Whether there are no data.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// A cheap test of a sample before it is solved (degenerate configurations).
    fn admissible(&self, _sample: &[usize]) -> bool {
        true
    }
    /// The model of a minimal sample, `None` when it has none.
    fn fit(&self, sample: &[usize]) -> Option<Self::Model>;
    /// The error of datum `i` under `model`, in the units of
    /// [`RansacSettings::threshold`].
    fn residual(&self, model: &Self::Model, i: usize) -> f64;
    /// The model fitted to a set of inliers (least squares); `None` when the estimator has
    /// no such fit or it fails.
    fn refit(&self, _inliers: &[usize]) -> Option<Self::Model> {
        None
    }
}

/// Largest minimal sample supported.
pub const MAX_SAMPLE: usize = 8;

/// Hypotheses scored per parallel block (fixed: it sets the order of the search).
const BLOCK: u32 = 256;

/// Which generator state hypothesis `k` draws its sample from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    /// A generator of its own, seeded with `seed ^ k · 0xA24B_AED4_963E_E407`.
    PerHypothesis,
    /// One generator over the whole search, hypothesis `k` taking draws `k s .. (k + 1) s`
    /// (`s` the sample size): what a sequential loop drawing each sample in turn gives.
    Sequential,
}

/// What is done with the best hypothesis.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refit {
    /// Taken as it is.
    None,
    /// Refitted once on its inliers, the refit taken when it succeeds.
    Once,
    /// Refitted on its inliers up to `rounds` times, each refit taken only when it keeps at
    /// least as many inliers.
    WhileNoLoss { rounds: usize },
}

/// Settings of a search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RansacSettings {
    /// A datum is an inlier when its residual is at most this.
    pub threshold: f64,
    /// Hypotheses at most.
    pub max_hypotheses: u32,
    /// Stop once the best hypothesis would have been drawn with this confidence (1 runs
    /// every hypothesis unless all data are inliers).
    pub confidence: f64,
    /// Fewer inliers than this, before or after the refit, is no solution.
    pub min_inliers: usize,
    pub seed: u64,
    pub stream: Stream,
    pub refit: Refit,
}

/// The winning model and its inliers.
#[derive(Debug, Clone, PartialEq)]
pub struct Consensus<M> {
    pub model: M,
    /// Indices of the inliers, ascending.
    pub inliers: Vec<usize>,
    /// Hypotheses drawn.
    pub hypotheses: u32,
}

/// The data within the threshold of `model`.
pub fn inliers_of<E: Estimator>(estimator: &E, model: &E::Model, threshold: f64) -> Vec<usize> {
    (0..estimator.len())
        .filter(|&i| estimator.residual(model, i) <= threshold)
        .collect()
}

fn count_inliers<E: Estimator>(estimator: &E, model: &E::Model, threshold: f64) -> usize {
    (0..estimator.len())
        .filter(|&i| estimator.residual(model, i) <= threshold)
        .count()
}

/// The best model by RANSAC; `None` when there are fewer data than a sample or than
/// `min_inliers`, or no hypothesis gathers `min_inliers`.
pub fn ransac<E: Estimator>(
    estimator: &E,
    settings: &RansacSettings,
) -> Option<Consensus<E::Model>> {
    let n = estimator.len();
    let s = E::SAMPLE_SIZE;
    assert!((1..=MAX_SAMPLE).contains(&s), "sample size {s}");
    if n < s || n < settings.min_inliers {
        return None;
    }
    let hypothesis = |k: u32| -> Option<(usize, E::Model)> {
        let mut rng = match settings.stream {
            Stream::PerHypothesis => {
                SplitMix64::new(settings.seed ^ u64::from(k).wrapping_mul(0xA24B_AED4_963E_E407))
            }
            Stream::Sequential => {
                let mut r = SplitMix64::new(settings.seed);
                r.skip(u64::from(k) * s as u64);
                r
            }
        };
        let mut buf = [0usize; MAX_SAMPLE];
        for slot in buf.iter_mut().take(s) {
            *slot = rng.below(n);
        }
        let sample = &buf[..s];
        if (1..s).any(|a| sample[..a].contains(&sample[a])) || !estimator.admissible(sample) {
            return None;
        }
        let model = estimator.fit(sample)?;
        Some((count_inliers(estimator, &model, settings.threshold), model))
    };
    let mut best: Option<(usize, E::Model)> = None;
    let max = settings.max_hypotheses;
    let mut needed = max;
    let mut k = 0u32;
    while k < needed.min(max) {
        let end = k.saturating_add(BLOCK).min(max);
        let block: Vec<Option<(usize, E::Model)>> =
            (k..end).into_par_iter().map(hypothesis).collect();
        for (count, model) in block.into_iter().flatten() {
            if best.as_ref().is_none_or(|(c, _)| count > *c) {
                let p_good = (count as f64 / n as f64).powi(s as i32);
                best = Some((count, model));
                if p_good >= 1.0 {
                    needed = end;
                } else if p_good > 0.0 {
                    let need = (1.0 - settings.confidence).ln() / (1.0 - p_good).ln();
                    needed = needed.min(need.ceil().min(f64::from(u32::MAX)) as u32);
                }
            }
        }
        k = end;
    }
    let (count, mut model) = best?;
    if count < settings.min_inliers {
        return None;
    }
    let mut inliers = inliers_of(estimator, &model, settings.threshold);
    match settings.refit {
        Refit::None => {}
        Refit::Once => {
            if let Some(refit) = estimator.refit(&inliers) {
                model = refit;
            }
            inliers = inliers_of(estimator, &model, settings.threshold);
        }
        Refit::WhileNoLoss { rounds } => {
            for _ in 0..rounds {
                let Some(refit) = estimator.refit(&inliers) else {
                    break;
                };
                let again = inliers_of(estimator, &refit, settings.threshold);
                if again.len() < inliers.len() {
                    break;
                }
                model = refit;
                inliers = again;
            }
        }
    }
    if inliers.len() < settings.min_inliers {
        return None;
    }
    Some(Consensus {
        model,
        inliers,
        hypotheses: k,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Lines `y = a x + b` through 2D points, the residual the vertical distance.
    struct Line(Vec<(f64, f64)>);

    impl Estimator for Line {
        type Model = (f64, f64);
        const SAMPLE_SIZE: usize = 2;
        fn len(&self) -> usize {
            self.0.len()
        }
        fn admissible(&self, s: &[usize]) -> bool {
            (self.0[s[0]].0 - self.0[s[1]].0).abs() > 1e-9
        }
        fn fit(&self, s: &[usize]) -> Option<(f64, f64)> {
            let ((x0, y0), (x1, y1)) = (self.0[s[0]], self.0[s[1]]);
            let a = (y1 - y0) / (x1 - x0);
            Some((a, y0 - a * x0))
        }
        fn residual(&self, m: &(f64, f64), i: usize) -> f64 {
            let (x, y) = self.0[i];
            (y - m.0 * x - m.1).abs()
        }
        fn refit(&self, inliers: &[usize]) -> Option<(f64, f64)> {
            let n = inliers.len() as f64;
            let (sx, sy) = inliers
                .iter()
                .fold((0.0, 0.0), |a, &i| (a.0 + self.0[i].0, a.1 + self.0[i].1));
            let (mx, my) = (sx / n, sy / n);
            let (mut sxy, mut sxx) = (0.0, 0.0);
            for &i in inliers {
                let (x, y) = self.0[i];
                sxy += (x - mx) * (y - my);
                sxx += (x - mx) * (x - mx);
            }
            (sxx > 0.0).then(|| (sxy / sxx, my - sxy / sxx * mx))
        }
    }

    fn line_data(seed: u64, a: f64, b: f64) -> Vec<(f64, f64)> {
        let mut rng = SplitMix64::new(seed);
        (0..200)
            .map(|k| {
                let x = 20.0 * rng.uniform() - 10.0;
                if k % 5 < 2 {
                    (x, a * x + b + 0.01 * (rng.uniform() - 0.5))
                } else {
                    (x, 60.0 * rng.uniform() - 30.0)
                }
            })
            .collect()
    }

    fn settings(stream: Stream, refit: Refit) -> RansacSettings {
        RansacSettings {
            threshold: 0.05,
            max_hypotheses: 2000,
            confidence: 0.999,
            min_inliers: 10,
            seed: 7,
            stream,
            refit,
        }
    }

    #[test]
    fn finds_a_line_among_outliers_with_a_fixed_seed() {
        let data = Line(line_data(1, 0.7, -2.0));
        let c = ransac(&data, &settings(Stream::PerHypothesis, Refit::Once)).expect("a line");
        assert!(
            (c.model.0 - 0.7).abs() < 1e-3 && (c.model.1 + 2.0).abs() < 1e-2,
            "{c:?}"
        );
        assert!(c.inliers.len() >= 80, "{}", c.inliers.len());
        assert!(c.hypotheses < 2000, "stops early: {}", c.hypotheses);
        // The same seed, the same answer.
        let again = ransac(&data, &settings(Stream::PerHypothesis, Refit::Once)).expect("a line");
        assert_eq!(c, again);
    }

    #[test]
    fn the_sequential_stream_is_a_sequential_loop() {
        // Hypothesis k of a sequential stream draws what a single generator gives in turn.
        let data = Line(line_data(2, -1.5, 4.0));
        let mut rng = SplitMix64::new(7);
        let mut best: Option<(usize, (f64, f64))> = None;
        for _ in 0..2000 {
            let s = [rng.below(200), rng.below(200)];
            if s[0] == s[1] || !data.admissible(&s) {
                continue;
            }
            let m = data.fit(&s).expect("fit");
            let count = inliers_of(&data, &m, 0.05).len();
            if best.is_none_or(|b| count > b.0) {
                best = Some((count, m));
            }
        }
        let mut s = settings(Stream::Sequential, Refit::None);
        s.confidence = 1.0;
        let c = ransac(&data, &s).expect("a line");
        assert_eq!(c.model, best.expect("some").1);
        assert_eq!(c.hypotheses, 2000);
    }

    #[test]
    fn noise_alone_has_no_solution() {
        let mut rng = SplitMix64::new(5);
        let data = Line(
            (0..50)
                .map(|_| (rng.uniform() * 10.0, rng.uniform() * 1e3))
                .collect(),
        );
        let mut s = settings(Stream::PerHypothesis, Refit::WhileNoLoss { rounds: 2 });
        s.threshold = 1e-3;
        assert!(ransac(&data, &s).is_none());
        assert!(ransac(&Line(vec![(0.0, 0.0)]), &s).is_none());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(16))]
        #[test]
        fn any_line_is_found(a in -5.0f64..5.0, b in -10.0f64..10.0, seed in 0u64..1000) {
            let data = Line(line_data(seed, a, b));
            let c = ransac(&data, &settings(Stream::PerHypothesis, Refit::WhileNoLoss { rounds: 2 })).expect("a line");
            // Within the inlier band of the true line wherever the true inliers lie: the
            // threshold (0.05) plus their noise (±0.005). A refit that would lose inliers is
            // not kept, so the model may be a minimal sample's, tilted up to the band's edge.
            let worst = data.0.iter().enumerate().filter(|(k, _)| k % 5 < 2)
                .map(|(_, &(x, _))| ((c.model.0 - a) * x + c.model.1 - b).abs())
                .fold(0.0, f64::max);
            prop_assert!(worst < 0.055, "{worst} {c:?}");
            prop_assert!(c.inliers.len() >= 80);
        }
    }
}
