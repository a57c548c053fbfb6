//! The adaptive upper clipping bound of §4.2: ε_cur decays from ε_init to ε_end along a cosine
//! of the training progress k/K,
//!
//! ε_cur = ε_end + ½ (ε_init − ε_end) (1 + cos(π k / K)),
//!
//! recomputed at every optimizer step (the released SE-GA code evaluates it once, at step 0, so
//! its bound never moves; ours does). Progress past K holds at ε_end.

use serde::{Deserialize, Serialize};

/// The schedule's two end points and its length.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CosineSchedule {
    pub eps_init: f64,
    pub eps_end: f64,
    /// K: the optimizer steps the schedule spans.
    pub total_steps: u64,
}

impl CosineSchedule {
    /// The released code's end points (ε_init 0.3, ε_end 0.2) over `total_steps`.
    pub fn released(total_steps: u64) -> CosineSchedule {
        CosineSchedule {
            eps_init: 0.3,
            eps_end: 0.2,
            total_steps,
        }
    }

    /// ε_cur at optimizer step `k` (0-based: the first update uses k = 0).
    pub fn at(&self, k: u64) -> f64 {
        if self.total_steps == 0 {
            return self.eps_end;
        }
        let progress = (k.min(self.total_steps) as f64) / self.total_steps as f64;
        self.eps_end
            + 0.5 * (self.eps_init - self.eps_end) * (1.0 + (std::f64::consts::PI * progress).cos())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_points_of_the_cosine() {
        let s = CosineSchedule::released(100);
        // k = 0: cos 0 = 1, so ε_end + (ε_init − ε_end) = ε_init.
        assert!((s.at(0) - 0.3).abs() < 1e-12);
        // k = K/2: cos(π/2) = 0, the midpoint 0.25.
        assert!((s.at(50) - 0.25).abs() < 1e-12);
        // k = K: cos π = −1, ε_end.
        assert!((s.at(100) - 0.2).abs() < 1e-12);
        // k = K/4: 0.2 + 0.05 (1 + √2/2) = 0.235355…
        assert!((s.at(25) - (0.2 + 0.05 * (1.0 + 0.5f64.sqrt()))).abs() < 1e-12);
        // Past K it holds at ε_end; a zero-length schedule is ε_end throughout.
        assert!((s.at(250) - 0.2).abs() < 1e-12);
        assert!((CosineSchedule::released(0).at(0) - 0.2).abs() < 1e-12);
    }

    proptest::proptest! {
        #[test]
        fn monotone_and_within_the_end_points(total in 1u64..10_000, a in 0u64..12_000, b in 0u64..12_000) {
            let s = CosineSchedule::released(total);
            let (lo, hi) = (a.min(b), a.max(b));
            proptest::prop_assert!(s.at(lo) >= s.at(hi) - 1e-15);
            proptest::prop_assert!((0.2 - 1e-12..=0.3 + 1e-12).contains(&s.at(a)));
        }
    }
}
