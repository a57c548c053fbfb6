//! The training forward: prompt + completion through the model with differentiable kernels,
//! returning the log-probability of every completion token (SFT maximises their sum; GRPO
//! takes their ratio against the rollout's). All sequences are packed into one forward.

use candle_core::{Tensor, D};

use super::text::Positions;
use super::vlm::{Prompt, Qwen25Vl};
use super::{Kernels, ModelError};

const SCORE: &str = "score completions";

/// A sequence to score.
#[derive(Clone, Debug)]
pub struct Scored {
    pub prompt: Prompt,
    pub completion: Vec<u32>,
}

/// Per sequence, the (completion,) log-probabilities of its completion tokens, recorded on the
/// autograd graph of whatever `Var`s the model was built from.
pub fn completion_logprobs(
    model: &Qwen25Vl,
    batch: &[Scored],
    kernels: Kernels,
) -> Result<Vec<Tensor>, ModelError> {
    let text = model.text();
    let mut embeds = Vec::with_capacity(batch.len());
    let mut segments = Vec::with_capacity(batch.len());
    let mut rows = Vec::new();
    let mut start = 0u32;
    for s in batch {
        if s.completion.is_empty() {
            return Err(ModelError::Input {
                op: SCORE,
                detail: "a sequence has an empty completion".into(),
            });
        }
        let (prompt, mut pos, next) = model.embed_prompt(&s.prompt, kernels)?;
        let c = s.completion.len();
        let completion = text
            .embed(&s.completion)
            .map_err(ModelError::candle(SCORE))?;
        let tail = Positions::text(next, c);
        for (p, t) in pos.0.iter_mut().zip(tail.0) {
            p.extend(t);
        }
        embeds.push(Tensor::cat(&[&prompt, &completion], 0).map_err(ModelError::candle(SCORE))?);
        segments.push(text.segment(&pos).map_err(ModelError::candle(SCORE))?);
        // Row p predicts token p + 1: the completion is predicted by rows P-1 .. P+C-2.
        let p = s.prompt.ids.len() as u32;
        rows.extend((start + p - 1)..(start + p - 1 + c as u32));
        start += (s.prompt.ids.len() + c) as u32;
    }
    let device = model.device();
    let packed = Tensor::cat(&embeds, 0).map_err(ModelError::candle(SCORE))?;
    let mut caches: Vec<_> = batch.iter().map(|_| model.new_cache()).collect();
    let mut cache_refs: Vec<_> = caches.iter_mut().collect();
    let hidden = text
        .forward(&packed, &segments, &mut cache_refs, kernels)
        .map_err(ModelError::candle(SCORE))?;
    let rows = Tensor::new(rows.as_slice(), device).map_err(ModelError::candle(SCORE))?;
    let targets: Vec<u32> = batch
        .iter()
        .flat_map(|s| s.completion.iter().copied())
        .collect();
    let targets = Tensor::new(targets.as_slice(), device)
        .and_then(|t| t.unsqueeze(1))
        .map_err(ModelError::candle(SCORE))?;
    let logp = hidden
        .index_select(&rows, 0)
        .and_then(|h| text.logits(&h))
        .and_then(|l| candle_nn::ops::log_softmax(&l, D::Minus1))
        .and_then(|l| l.contiguous())
        .and_then(|l| l.gather(&targets, 1))
        .and_then(|l| l.squeeze(1))
        .map_err(ModelError::candle(SCORE))?;
    let mut out = Vec::with_capacity(batch.len());
    let mut at = 0;
    for s in batch {
        out.push(
            logp.narrow(0, at, s.completion.len())
                .map_err(ModelError::candle(SCORE))?,
        );
        at += s.completion.len();
    }
    Ok(out)
}
