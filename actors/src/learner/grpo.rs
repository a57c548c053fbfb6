//! The Stage II objective of §4.2 (GRPO with DAPO's token-level terms), for one group of G
//! completions of one context:
//!
//! J = 1/Σ|y_i| · Σ_i Σ_t [ min(ρ_{i,t} A_i, clip(ρ_{i,t}, 1−ε, 1+ε_cur) A_i) − β D_KL ]
//!
//! - A_i = (r_i − mean r) / std r over the group; std is the sample standard deviation (Bessel's
//!   n − 1, as TRL and verl compute it). A group whose rewards are all equal has no signal: it
//!   is counted ([`GroupAdvantages::zero_spread`]) and contributes nothing, KL included.
//! - ρ_{i,t} = π_θ(y_{i,t}) / π_old(y_{i,t}), from log-probabilities per token.
//! - D_KL is the per-token estimator of DeepSeekMath's GRPO (Schulman's k3, unbiased, ≥ 0):
//!   π_ref/π_θ − log(π_ref/π_θ) − 1.
//! - The clipped term is written as the value `min` picks: where the ratio is clipped and the
//!   advantage pushes it further out (ρ > 1+ε_cur with A > 0, ρ < 1−ε with A < 0) the term is
//!   the constant clip(ρ)·A, so its gradient is exactly zero; elsewhere it is ρ·A.
//! - The batch loss is −J averaged over the groups that carry a signal.

use candle_core::{Tensor, D};
use serde::{Deserialize, Serialize};

/// A group's advantages.
#[derive(Clone, Debug, PartialEq)]
pub struct GroupAdvantages {
    pub advantages: Vec<f32>,
    pub mean: f64,
    pub std: f64,
    /// All rewards equal: every advantage is 0 and the group is left out of the loss.
    pub zero_spread: bool,
}

/// Spreads below this are treated as zero (rewards are sums of a few weighted indicators).
pub const MIN_SPREAD: f64 = 1e-6;

/// A_i = (r_i − mean) / std, std with n − 1.
pub fn group_advantages(rewards: &[f64]) -> GroupAdvantages {
    let n = rewards.len();
    let mean = if n == 0 {
        0.0
    } else {
        rewards.iter().sum::<f64>() / n as f64
    };
    let std = if n < 2 {
        0.0
    } else {
        (rewards.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
    };
    let zero_spread = std < MIN_SPREAD;
    let advantages = rewards
        .iter()
        .map(|r| {
            if zero_spread {
                0.0
            } else {
                ((r - mean) / std) as f32
            }
        })
        .collect();
    GroupAdvantages {
        advantages,
        mean,
        std,
        zero_spread,
    }
}

/// The clip range of one step: [1 − ε_low, 1 + ε_high], ε_high being the schedule's ε_cur.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClipRange {
    pub low: f64,
    pub high: f64,
}

/// One completion as the loss needs it.
pub struct Completion<'a> {
    /// log π_θ per completion token, on the autograd graph: (len,).
    pub logp: &'a Tensor,
    /// log π_old per token, from the rollout.
    pub old_logp: &'a [f32],
    /// log π_ref per token (the frozen reference model).
    pub ref_logp: &'a [f32],
}

/// What one group's loss saw.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LossStats {
    pub tokens: usize,
    /// Tokens whose term was clipped at 1 − ε (A < 0) / at 1 + ε_cur (A > 0).
    pub clipped_low: usize,
    pub clipped_high: usize,
    /// Σ_t of the KL estimator.
    pub kl_sum: f64,
    /// Σ_t ρ.
    pub ratio_sum: f64,
}

impl LossStats {
    pub fn add(&mut self, o: &LossStats) {
        self.tokens += o.tokens;
        self.clipped_low += o.clipped_low;
        self.clipped_high += o.clipped_high;
        self.kl_sum += o.kl_sum;
        self.ratio_sum += o.ratio_sum;
    }

    pub fn kl_mean(&self) -> f64 {
        self.kl_sum / self.tokens.max(1) as f64
    }

    pub fn clip_fraction_low(&self) -> f64 {
        self.clipped_low as f64 / self.tokens.max(1) as f64
    }

    pub fn clip_fraction_high(&self) -> f64 {
        self.clipped_high as f64 / self.tokens.max(1) as f64
    }
}

/// −J of one group (a scalar on the graph) and its statistics. `advantages` has one entry per
/// completion; a zero-spread group should not reach here (see [`group_advantages`]).
pub fn group_loss(
    completions: &[Completion<'_>],
    advantages: &[f32],
    clip: ClipRange,
    beta: f64,
) -> candle_core::Result<(Tensor, LossStats)> {
    if completions.len() != advantages.len() || completions.is_empty() {
        candle_core::bail!(
            "group loss: {} completions for {} advantages",
            completions.len(),
            advantages.len()
        );
    }
    let device = completions[0].logp.device();
    let mut old = Vec::new();
    let mut reference = Vec::new();
    let mut adv = Vec::new();
    let mut logps = Vec::with_capacity(completions.len());
    for (c, &a) in completions.iter().zip(advantages) {
        let n = c.logp.dims1()?;
        if c.old_logp.len() != n || c.ref_logp.len() != n {
            candle_core::bail!(
                "group loss: a completion has {n} tokens but {} old and {} reference log-probs",
                c.old_logp.len(),
                c.ref_logp.len()
            );
        }
        old.extend_from_slice(c.old_logp);
        reference.extend_from_slice(c.ref_logp);
        adv.extend(std::iter::repeat_n(a, n));
        logps.push(c.logp.clone());
    }
    let logp = Tensor::cat(&logps, 0)?;
    let values: Vec<f32> = logp.detach().to_vec1()?;
    let tokens = values.len();
    // Host side: which tokens the min clips, and the constant those take.
    let (lo, hi) = (1.0 - clip.low, 1.0 + clip.high);
    let mut keep = vec![1f32; tokens];
    let mut constant = vec![0f32; tokens];
    let mut stats = LossStats {
        tokens,
        ..LossStats::default()
    };
    for t in 0..tokens {
        let ratio = ((values[t] - old[t]) as f64).exp();
        stats.ratio_sum += ratio;
        let a = adv[t] as f64;
        if a > 0.0 && ratio > hi {
            stats.clipped_high += 1;
            keep[t] = 0.0;
            constant[t] = (hi * a) as f32;
        } else if a < 0.0 && ratio < lo {
            stats.clipped_low += 1;
            keep[t] = 0.0;
            constant[t] = (lo * a) as f32;
        }
        let d = (reference[t] - values[t]) as f64;
        stats.kl_sum += d.exp() - d - 1.0;
    }
    let t = |v: Vec<f32>| Tensor::from_vec(v, tokens, device);
    let (old, reference, adv) = (t(old)?, t(reference)?, t(adv)?);
    let (keep, constant) = (t(keep)?, t(constant)?);
    let ratio = (&logp - &old)?.exp()?;
    let surrogate = ((ratio * &adv)? * keep)?.add(&constant)?;
    let d = (reference - &logp)?;
    let kl = ((d.exp()? - &d)? - 1.0)?;
    let objective = (surrogate - (kl * beta)?)?;
    let loss = (objective.sum(D::Minus1)? * (-1.0 / tokens as f64))?;
    Ok((loss, stats))
}

/// The same −J in f64 on the host, straight from the formula with `min` and `clip` (tests and
/// diagnostics check [`group_loss`] against it).
pub fn group_loss_reference(
    logp: &[Vec<f32>],
    old: &[Vec<f32>],
    reference: &[Vec<f32>],
    advantages: &[f32],
    clip: ClipRange,
    beta: f64,
) -> f64 {
    let mut sum = 0.0;
    let mut tokens = 0usize;
    for i in 0..logp.len() {
        let a = advantages[i] as f64;
        for t in 0..logp[i].len() {
            let ratio = ((logp[i][t] - old[i][t]) as f64).exp();
            let clipped = ratio.clamp(1.0 - clip.low, 1.0 + clip.high);
            let d = (reference[i][t] - logp[i][t]) as f64;
            sum += (ratio * a).min(clipped * a) - beta * (d.exp() - d - 1.0);
            tokens += 1;
        }
    }
    -sum / tokens as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use proptest::prelude::*;

    #[test]
    fn advantages_by_hand() {
        // r = [1, 0, 0, 1]: mean 0.5, sample std √(4·0.25/3) = 0.57735; A = ±0.866025.
        let g = group_advantages(&[1.0, 0.0, 0.0, 1.0]);
        assert!(!g.zero_spread);
        assert!((g.mean - 0.5).abs() < 1e-12);
        assert!((g.std - (1.0f64 / 3.0).sqrt()).abs() < 1e-12);
        let a = 0.5 / (1.0f64 / 3.0).sqrt();
        for (got, want) in g.advantages.iter().zip([a, -a, -a, a]) {
            assert!((*got as f64 - want).abs() < 1e-6);
        }
        // r = [0.75, 0.25, 1.0]: mean 2/3, std √((1/144 + 25/144 + 16/144)/2) = √(42/288).
        let g = group_advantages(&[0.75, 0.25, 1.0]);
        let s = (42.0f64 / 288.0).sqrt();
        assert!((g.advantages[1] as f64 - (0.25 - 2.0 / 3.0) / s).abs() < 1e-6);
        // Zero spread: all 0 and flagged; one completion has no spread either.
        let g = group_advantages(&[0.5; 16]);
        assert!(g.zero_spread && g.advantages.iter().all(|a| *a == 0.0));
        assert!(group_advantages(&[1.0]).zero_spread);
    }

    fn loss_of(
        logp: &[f32],
        old: &[f32],
        reference: &[f32],
        adv: f32,
        clip: ClipRange,
        beta: f64,
    ) -> (f64, LossStats, Vec<f32>) {
        let var = Var::from_vec(logp.to_vec(), logp.len(), &Device::Cpu).unwrap();
        let c = Completion {
            logp: var.as_tensor(),
            old_logp: old,
            ref_logp: reference,
        };
        let (loss, stats) = group_loss(&[c], &[adv], clip, beta).unwrap();
        let grads = loss.backward().unwrap();
        let g = grads
            .get(var.as_tensor())
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        (loss.to_scalar::<f32>().unwrap() as f64, stats, g)
    }

    const CLIP: ClipRange = ClipRange {
        low: 0.2,
        high: 0.3,
    };

    #[test]
    fn ratio_and_clipping_at_both_bounds_by_hand() {
        let ln = |x: f64| x.ln() as f32;
        // Three tokens with old log-prob 0 and ratios 1.1 (inside), 1.5 (above 1.3), 0.5 (below 0.8).
        let logp = [ln(1.1), ln(1.5), ln(0.5)];
        let old = [0.0; 3];
        // A = +1: ρ·A for 1.1 and 0.5 (the min picks the unclipped term below the range), 1.3 for 1.5.
        let (loss, stats, g) = loss_of(&logp, &old, &logp, 1.0, CLIP, 0.0);
        assert!((loss - -(1.1 + 1.3 + 0.5) / 3.0).abs() < 1e-6, "{loss}");
        assert_eq!((stats.clipped_high, stats.clipped_low), (1, 0));
        // d(−ρA/3)/dlogp = −ρA/3; zero where clipped.
        assert!((g[0] as f64 - -1.1 / 3.0).abs() < 1e-6);
        assert_eq!(g[1], 0.0);
        assert!((g[2] as f64 - -0.5 / 3.0).abs() < 1e-6);
        // A = −1: the lower bound clips 0.5 to 0.8 (−0.8); 1.5 stays −1.5 (min of −1.5, −1.3).
        let (loss, stats, g) = loss_of(&logp, &old, &logp, -1.0, CLIP, 0.0);
        assert!((loss - (1.1 + 1.5 + 0.8) / 3.0).abs() < 1e-6, "{loss}");
        assert_eq!((stats.clipped_high, stats.clipped_low), (0, 1));
        assert!((g[1] as f64 - 1.5 / 3.0).abs() < 1e-6);
        assert_eq!(g[2], 0.0);
    }

    #[test]
    fn kl_estimator_and_token_normalisation_by_hand() {
        // π_ref/π_θ = 2 on the first token: k3 = 2 − ln 2 − 1 = 0.306853; 1 on the second: 0.
        let logp = [0.5f32.ln(), 0.25f32.ln()];
        let reference = [1.0f32.ln(), 0.25f32.ln()];
        let (loss, stats, g) = loss_of(&logp, &logp, &reference, 0.0, CLIP, 0.1);
        let k3 = 2.0 - 2f64.ln() - 1.0;
        assert!((stats.kl_sum - k3).abs() < 1e-6);
        assert!((loss - 0.1 * k3 / 2.0).abs() < 1e-6);
        // d(β·k3/T)/dlogp = β(1 − π_ref/π_θ)/T = 0.1·(1 − 2)/2.
        assert!((g[0] as f64 - -0.05).abs() < 1e-6);
        // Two completions of 1 and 3 tokens: the sum is over 4 tokens (not a mean of means).
        let ones = [0.0f32; 3];
        let a = Var::from_vec(vec![0.0f32], 1, &Device::Cpu).unwrap();
        let b = Var::from_vec(vec![0.0f32; 3], 3, &Device::Cpu).unwrap();
        let cs = [
            Completion {
                logp: a.as_tensor(),
                old_logp: &ones[..1],
                ref_logp: &ones[..1],
            },
            Completion {
                logp: b.as_tensor(),
                old_logp: &ones,
                ref_logp: &ones,
            },
        ];
        let (loss, stats) = group_loss(&cs, &[1.0, -1.0], CLIP, 0.0).unwrap();
        assert_eq!(stats.tokens, 4);
        // −(1·1 + 3·(−1)) / 4 = 0.5 (a mean of per-sequence means would give 0).
        assert!((loss.to_scalar::<f32>().unwrap() - 0.5).abs() < 1e-6);
    }

    #[test]
    fn mismatched_inputs_are_errors() {
        let v = Var::from_vec(vec![0.0f32; 2], 2, &Device::Cpu).unwrap();
        let c = Completion {
            logp: v.as_tensor(),
            old_logp: &[0.0],
            ref_logp: &[0.0, 0.0],
        };
        assert!(group_loss(&[c], &[1.0], CLIP, 0.0).is_err());
    }

    proptest! {
        #[test]
        fn advantages_have_zero_mean_and_unit_sample_std(rewards in proptest::collection::vec(0f64..1.0, 2..32)) {
            let g = group_advantages(&rewards);
            let n = rewards.len() as f64;
            let mean = g.advantages.iter().map(|a| *a as f64).sum::<f64>() / n;
            prop_assert!(mean.abs() < 1e-5);
            if !g.zero_spread {
                let var = g.advantages.iter().map(|a| (*a as f64 - mean).powi(2)).sum::<f64>() / (n - 1.0);
                prop_assert!((var - 1.0).abs() < 1e-4);
            }
        }

        /// Autograd agrees with the formula, and the gradient vanishes exactly where the ratio is
        /// clipped with the advantage pushing outward (β = 0), leaving only the KL part (β > 0).
        #[test]
        fn gradient_is_zero_where_clipped_outward(
            tokens in proptest::collection::vec((-1.0f32..1.0, -1.0f32..1.0, -1.0f32..1.0), 1..12),
            adv in -2.0f32..2.0,
            beta in prop_oneof![Just(0.0f64), 0.001f64..0.5],
        ) {
            let logp: Vec<f32> = tokens.iter().map(|t| t.0 - 2.0).collect();
            let old: Vec<f32> = tokens.iter().map(|t| t.0 - 2.0 + t.1).collect();
            let reference: Vec<f32> = tokens.iter().map(|t| t.0 - 2.0 + t.2).collect();
            let (loss, _, g) = loss_of(&logp, &old, &reference, adv, CLIP, beta);
            let want = group_loss_reference(std::slice::from_ref(&logp), std::slice::from_ref(&old), std::slice::from_ref(&reference), &[adv], CLIP, beta);
            prop_assert!((loss - want).abs() < 1e-4 * want.abs().max(1.0), "{loss} vs {want}");
            let n = logp.len() as f64;
            for t in 0..logp.len() {
                let ratio = ((logp[t] - old[t]) as f64).exp();
                let outward = (adv > 0.0 && ratio > 1.3) || (adv < 0.0 && ratio < 0.8);
                let kl_grad = beta * (1.0 - ((reference[t] - logp[t]) as f64).exp()) / n;
                let pg_grad = if outward { 0.0 } else { -ratio * adv as f64 / n };
                let want = pg_grad + kl_grad;
                prop_assert!((g[t] as f64 - want).abs() < 1e-4, "token {t}: {} vs {want}", g[t]);
                if outward && beta == 0.0 {
                    prop_assert_eq!(g[t], 0.0);
                }
            }
        }
    }
}
