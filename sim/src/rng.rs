//! Seeded random streams. Every independent piece of work (one profile, one frame, the
//! extrinsic, the motion) draws from its own ChaCha stream keyed by (seed, purpose, index), so
//! results do not depend on rayon's scheduling and one part can be regenerated alone.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// What a random stream is used for; part of the stream key.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u64)]
pub enum Purpose {
    /// The camera-scanner extrinsic: keyed by the seed alone, shared by every motion.
    Extrinsic = 1,
    /// The parameters of the rig's motion.
    Motion = 2,
    /// Range and intensity noise of one profile (index = column).
    Profile = 3,
    /// Sensor noise of one frame (index = frame).
    Frame = 4,
    /// The scan's start time.
    Clock = 5,
}

/// The random stream for `purpose` and `index` under `seed`.
pub fn stream(seed: u64, purpose: Purpose, index: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(((purpose as u64) << 48) ^ index);
    rng
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: u64 = stream(7, Purpose::Profile, 3).random();
        let b: u64 = stream(7, Purpose::Profile, 3).random();
        let c: u64 = stream(7, Purpose::Profile, 4).random();
        let d: u64 = stream(7, Purpose::Frame, 3).random();
        let e: u64 = stream(8, Purpose::Profile, 3).random();
        assert_eq!(a, b);
        assert!(a != c && a != d && a != e);
    }
}
