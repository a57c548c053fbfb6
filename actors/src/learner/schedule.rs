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

/// How the learning rate decays after its warm-up.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LrDecay {
    /// The peak learning rate throughout (the paper's runs state no schedule).
    #[default]
    Constant,
    /// A half cosine from the peak down to `min_ratio` × peak at the run's last step.
    Cosine,
}

impl LrDecay {
    pub fn as_str(self) -> &'static str {
        match self {
            LrDecay::Constant => "constant",
            LrDecay::Cosine => "cosine",
        }
    }
}

impl std::str::FromStr for LrDecay {
    type Err = String;
    fn from_str(s: &str) -> Result<LrDecay, String> {
        [LrDecay::Constant, LrDecay::Cosine]
            .into_iter()
            .find(|d| d.as_str() == s)
            .ok_or_else(|| format!("{s:?} is not `constant` or `cosine`"))
    }
}

/// The learning rate along a run, as a factor of the peak: a linear warm-up over
/// `warmup_steps` (from 1/(warm-up + 1) of the peak), then [`LrDecay`] until `total_steps`.
/// A function of the step alone, so a resumed run uses exactly the rates the uninterrupted one
/// used.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LrSchedule {
    pub warmup_steps: u64,
    pub decay: LrDecay,
    /// The floor of the cosine, as a share of the peak.
    pub min_ratio: f64,
    /// The run's length in optimizer steps (the cosine reaches its floor there).
    pub total_steps: u64,
}

impl Default for LrSchedule {
    fn default() -> LrSchedule {
        LrSchedule {
            warmup_steps: 0,
            decay: LrDecay::Constant,
            min_ratio: 0.1,
            total_steps: 0,
        }
    }
}

impl LrSchedule {
    /// The factor on the peak learning rate at optimizer step `k` (0-based).
    pub fn factor(&self, k: u64) -> f64 {
        if k < self.warmup_steps {
            return (k + 1) as f64 / (self.warmup_steps + 1) as f64;
        }
        match self.decay {
            LrDecay::Constant => 1.0,
            LrDecay::Cosine => {
                let span = self.total_steps.saturating_sub(self.warmup_steps).max(1);
                let progress = ((k - self.warmup_steps) as f64 / span as f64).min(1.0);
                let floor = self.min_ratio.clamp(0.0, 1.0);
                floor + 0.5 * (1.0 - floor) * (1.0 + (std::f64::consts::PI * progress).cos())
            }
        }
    }

    /// Refuses a floor outside 0..=1.
    pub fn validate(&self) -> Result<(), String> {
        if !(0.0..=1.0).contains(&self.min_ratio) {
            return Err(format!("min_ratio {} is not in 0..=1", self.min_ratio));
        }
        Ok(())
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

    #[test]
    fn the_learning_rate_warms_up_linearly_then_follows_its_cosine_to_the_floor() {
        let s = LrSchedule {
            warmup_steps: 4,
            decay: LrDecay::Cosine,
            min_ratio: 0.1,
            total_steps: 104,
        };
        // Warm-up: (k + 1) / 5 of the peak, never zero.
        assert!((s.factor(0) - 0.2).abs() < 1e-12);
        assert!((s.factor(3) - 0.8).abs() < 1e-12);
        // The peak right after the warm-up, the midpoint halfway down, the floor at the end.
        assert!((s.factor(4) - 1.0).abs() < 1e-12);
        assert!((s.factor(54) - 0.55).abs() < 1e-12);
        assert!((s.factor(104) - 0.1).abs() < 1e-12);
        assert!((s.factor(500) - 0.1).abs() < 1e-12);
        // Constant holds the peak after its warm-up; the default is the plain constant rate.
        let c = LrSchedule {
            decay: LrDecay::Constant,
            ..s
        };
        assert!((c.factor(2) - 0.6).abs() < 1e-12);
        assert!((c.factor(90) - 1.0).abs() < 1e-12);
        assert_eq!(LrSchedule::default().factor(0), 1.0);
        assert!(LrSchedule {
            min_ratio: 1.5,
            ..s
        }
        .validate()
        .is_err());
        assert_eq!("cosine".parse::<LrDecay>(), Ok(LrDecay::Cosine));
        assert!("linear".parse::<LrDecay>().unwrap_err().contains("linear"));
    }
}
