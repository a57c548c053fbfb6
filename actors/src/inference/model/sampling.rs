//! Token sampling, kept apart from the model and seeded per sequence: temperature, top-k and
//! top-p (nucleus) over one row of logits. The log-probability returned is the model's own
//! (temperature 1, before any truncation), the quantity GRPO's ratio compares.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// How to pick each token.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamplingParams {
    /// 0 picks the most likely token (greedy).
    pub temperature: f32,
    /// Keep the smallest set of tokens whose probability reaches `top_p` (1 keeps all).
    pub top_p: f32,
    /// Keep the `top_k` most likely tokens (0 keeps all).
    pub top_k: usize,
    pub seed: u64,
}

impl SamplingParams {
    pub fn greedy() -> SamplingParams {
        SamplingParams {
            temperature: 0.0,
            top_p: 1.0,
            top_k: 0,
            seed: 0,
        }
    }
}

/// One sequence's sampler.
pub struct Sampler {
    params: SamplingParams,
    rng: ChaCha8Rng,
    /// (token, weight) of the row being sampled, kept between tokens so that a draw does not
    /// allocate a vocabulary's worth of pairs each time.
    scratch: Vec<(usize, f32)>,
}

impl Sampler {
    pub fn new(params: SamplingParams) -> Sampler {
        let rng = ChaCha8Rng::seed_from_u64(params.seed);
        Sampler {
            params,
            rng,
            scratch: Vec::new(),
        }
    }

    /// The next token and its log-probability under the model.
    pub fn sample(&mut self, logits: &[f32]) -> (u32, f32) {
        let max = row_max(logits);
        let (token, sum) = if self.params.temperature <= 0.0 {
            (argmax(logits), None)
        } else {
            self.draw(logits, max)
        };
        // At temperature 1 the draw's weights are the softmax's own terms: their sum is reused.
        let sum = sum.unwrap_or_else(|| exp_sum(logits, max));
        (token as u32, logits[token] - max - sum.ln())
    }

    /// The drawn token, and the sum of exp(logit - max) over the whole row when the draw
    /// computed it on the way (temperature 1).
    fn draw(&mut self, logits: &[f32], max: f32) -> (usize, Option<f32>) {
        let t = self.params.temperature;
        let probs = &mut self.scratch;
        probs.clear();
        probs.extend(
            logits
                .iter()
                .enumerate()
                .map(|(i, &l)| (i, ((l - max) / t).exp())),
        );
        let full = (t == 1.0).then(|| probs.iter().map(|p| p.1).sum::<f32>());
        // Most likely first; ties broken by token id so the order is total.
        let order = |a: &(usize, f32), b: &(usize, f32)| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0));
        let k = self.params.top_k;
        if k > 0 && k < probs.len() {
            // Only the top k need sorting: a partial selection first (vocabularies are large).
            probs.select_nth_unstable_by(k - 1, order);
            probs.truncate(k);
        }
        probs.sort_by(order);
        let total: f32 = probs.iter().map(|p| p.1).sum();
        if self.params.top_p < 1.0 {
            let mut acc = 0.0;
            let mut keep = probs.len();
            for (i, p) in probs.iter().enumerate() {
                acc += p.1 / total;
                if acc >= self.params.top_p {
                    keep = i + 1;
                    break;
                }
            }
            probs.truncate(keep);
        }
        let total: f32 = probs.iter().map(|p| p.1).sum();
        let mut u = self.rng.random::<f32>() * total;
        for &(i, p) in probs.iter() {
            if u < p {
                return (i, full);
            }
            u -= p;
        }
        (probs.last().map(|p| p.0).unwrap_or(0), full)
    }
}

fn row_max(logits: &[f32]) -> f32 {
    logits.iter().copied().fold(f32::NEG_INFINITY, f32::max)
}

/// The sum of exp(logit - max) over the row, in the row's order.
fn exp_sum(logits: &[f32], max: f32) -> f32 {
    logits.iter().map(|&l| (l - max).exp()).sum()
}

fn argmax(logits: &[f32]) -> usize {
    let mut best = 0;
    for (i, &l) in logits.iter().enumerate() {
        if l > logits[best] {
            best = i;
        }
    }
    best
}

/// log softmax(logits)[token], computed stably.
pub fn log_prob(logits: &[f32], token: usize) -> f32 {
    let max = row_max(logits);
    logits[token] - max - exp_sum(logits, max).ln()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn greedy_picks_the_argmax_and_reports_its_log_prob() {
        let mut s = Sampler::new(SamplingParams::greedy());
        let (t, lp) = s.sample(&[0.0, 2.0, 1.0]);
        assert_eq!(t, 1);
        let want = 2.0 - (1f32 + 2f32.exp() + 1f32.exp()).ln();
        assert!((lp - want).abs() < 1e-6);
    }

    #[test]
    fn every_draw_reports_the_models_log_softmax_whatever_the_truncation() {
        let logits: Vec<f32> = (0..300)
            .map(|i| (i * 37 % 101) as f32 / 17.0 - 3.0)
            .collect();
        for (temperature, top_k, top_p) in
            [(1.0, 0, 1.0), (1.0, 50, 0.95), (0.7, 0, 0.9), (0.0, 0, 1.0)]
        {
            let mut s = Sampler::new(SamplingParams {
                temperature,
                top_p,
                top_k,
                seed: 11,
            });
            for _ in 0..20 {
                let (token, lp) = s.sample(&logits);
                // Bit-equal: at temperature 1 the draw's own sum is reused.
                assert_eq!(
                    lp,
                    log_prob(&logits, token as usize),
                    "t {temperature} k {top_k}"
                );
            }
        }
    }

    #[test]
    fn top_k_and_top_p_restrict_the_support_and_seeds_repeat() {
        let logits = [3.0, 2.9, 0.0, -1.0, -2.0];
        let params = |top_k, top_p, seed| SamplingParams {
            temperature: 1.0,
            top_p,
            top_k,
            seed,
        };
        let mut s = Sampler::new(params(2, 1.0, 7));
        assert!((0..200).all(|_| s.sample(&logits).0 < 2));
        // p(0) + p(1) ~ 0.93: a 0.5 nucleus keeps only the top token.
        let mut s = Sampler::new(params(0, 0.5, 7));
        assert!((0..200).all(|_| s.sample(&logits).0 == 0));
        let draw = |seed| {
            let mut s = Sampler::new(params(0, 1.0, seed));
            (0..50).map(|_| s.sample(&logits).0).collect::<Vec<_>>()
        };
        assert_eq!(draw(3), draw(3));
        assert_ne!(draw(3), draw(4));
        // Unrestricted sampling reaches the tail.
        assert!(draw(5).iter().chain(draw(6).iter()).any(|&t| t >= 2));
    }
}
