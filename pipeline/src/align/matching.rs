//! Matching feature tracks between captures by their 256-bit descriptors (the paper's §3.4,
//! step 1): mutual nearest neighbours in Hamming distance, with a ratio test against the
//! second best, so that repeated texture (tiles, windows) does not vote.

use crate::track::hamming;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Settings of descriptor matching.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MatchConfig {
    /// Largest Hamming distance of a match, bits of 256.
    pub max_hamming: u32,
    /// Best / second-best distance must be below this (Lowe's ratio test).
    pub ratio: f64,
}

impl Default for MatchConfig {
    fn default() -> Self {
        MatchConfig {
            max_hamming: 80,
            ratio: 0.85,
        }
    }
}

/// One match: index into `a`, index into `b`, Hamming distance.
pub type DescriptorMatch = (usize, usize, u32);

fn best_two(q: &[u8; 32], set: &[[u8; 32]]) -> Option<(usize, u32, u32)> {
    let mut best = (usize::MAX, u32::MAX, u32::MAX);
    for (j, d) in set.iter().enumerate() {
        let h = hamming(q, d);
        if h < best.1 {
            best = (j, h, best.1);
        } else if h < best.2 {
            best.2 = h;
        }
    }
    (best.0 != usize::MAX).then_some(best)
}

/// Mutual best matches between descriptor sets `a` and `b` that pass the ratio test and the
/// distance limit, sorted by the index into `a`.
pub fn match_descriptors(
    a: &[[u8; 32]],
    b: &[[u8; 32]],
    config: &MatchConfig,
) -> Vec<DescriptorMatch> {
    let passes = |(j, h1, h2): (usize, u32, u32)| -> Option<(usize, u32)> {
        let ratio_ok = h2 == u32::MAX || f64::from(h1) < config.ratio * f64::from(h2);
        (h1 <= config.max_hamming && ratio_ok).then_some((j, h1))
    };
    let a_to_b: Vec<Option<(usize, u32)>> = a
        .par_iter()
        .map(|q| best_two(q, b).and_then(passes))
        .collect();
    let b_to_a: Vec<Option<usize>> = b
        .par_iter()
        .map(|q| best_two(q, a).map(|(i, _, _)| i))
        .collect();
    a_to_b
        .into_iter()
        .enumerate()
        .filter_map(|(i, m)| {
            let (j, h) = m?;
            (b_to_a[j] == Some(i)).then_some((i, j, h))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn descriptor(seed: u64) -> [u8; 32] {
        let mut d = [0u8; 32];
        let mut s = seed;
        for b in &mut d {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            *b = (s >> 56) as u8;
        }
        d
    }

    #[test]
    fn matches_perturbed_copies_and_nothing_else() {
        let a: Vec<[u8; 32]> = (0..100).map(descriptor).collect();
        // b: a's first 50 with 10 flipped bits each, in reverse order, plus 50 unrelated ones.
        let mut b: Vec<[u8; 32]> = a[..50]
            .iter()
            .rev()
            .map(|d| {
                let mut d = *d;
                for k in 0..10 {
                    d[k * 3] ^= 1 << (k % 8);
                }
                d
            })
            .collect();
        b.extend((1000..1050).map(descriptor));
        let m = match_descriptors(&a, &b, &MatchConfig::default());
        assert_eq!(m.len(), 50);
        for (i, j, h) in m {
            assert_eq!(j, 49 - i);
            assert_eq!(h, 10);
        }
        assert!(match_descriptors(&a, &[], &MatchConfig::default()).is_empty());
    }
}
