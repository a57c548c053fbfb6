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
///
/// Sequences that share a prompt (a GRPO group: G completions of one context) share its
/// forward: the prompt runs once, image and all, and every completion attends to its keys and
/// values through a clone of its cache, so a group costs one prompt plus G completions rather
/// than G prompts (the math is the packed causal forward's; gradients from every completion
/// reach the shared prompt states).
pub fn completion_logprobs(
    model: &Qwen25Vl,
    batch: &[Scored],
    kernels: Kernels,
) -> Result<Vec<Tensor>, ModelError> {
    // Batch indices grouped by prompt, in first-appearance order.
    let mut groups: Vec<Vec<usize>> = Vec::new();
    for (i, s) in batch.iter().enumerate() {
        if s.completion.is_empty() {
            return Err(ModelError::Input {
                op: SCORE,
                detail: "a sequence has an empty completion".into(),
            });
        }
        match groups
            .iter_mut()
            .find(|g| same(&batch[g[0]].prompt, &s.prompt))
        {
            Some(g) => g.push(i),
            None => groups.push(vec![i]),
        }
    }
    let mut out: Vec<Option<Tensor>> = vec![None; batch.len()];
    for group in &groups {
        for (i, logp) in group
            .iter()
            .zip(shared_prompt_logprobs(model, batch, group, kernels)?)
        {
            out[*i] = Some(logp);
        }
    }
    Ok(out
        .into_iter()
        .map(|t| t.expect("every sequence is in exactly one group"))
        .collect())
}

/// The completions `group` of `batch`, all of one prompt: the prompt's forward once, then every
/// completion's tokens but the last (the last predicts nothing) over a clone of its cache.
fn shared_prompt_logprobs(
    model: &Qwen25Vl,
    batch: &[Scored],
    group: &[usize],
    kernels: Kernels,
) -> Result<Vec<Tensor>, ModelError> {
    let text = model.text();
    let prompt = &batch[group[0]].prompt;
    let (embeds, pos, next) = model.embed_prompt(prompt, kernels)?;
    let mut cache = model.new_cache();
    let segment = text.segment(&pos).map_err(ModelError::candle(SCORE))?;
    let hidden = text
        .forward(&embeds, &[segment], &mut [&mut cache], kernels)
        .map_err(ModelError::candle(SCORE))?;
    // The prompt's last row predicts every completion's first token.
    let last = hidden
        .narrow(0, prompt.ids.len() - 1, 1)
        .map_err(ModelError::candle(SCORE))?;
    let mut embeds = Vec::with_capacity(group.len());
    let mut segments = Vec::with_capacity(group.len());
    let mut caches = Vec::with_capacity(group.len());
    for &i in group {
        let c = &batch[i].completion;
        if c.len() > 1 {
            let inputs = &c[..c.len() - 1];
            embeds.push(text.embed(inputs).map_err(ModelError::candle(SCORE))?);
            segments.push(
                text.segment(&Positions::text(next, inputs.len()))
                    .map_err(ModelError::candle(SCORE))?,
            );
            caches.push(cache.try_clone().map_err(ModelError::candle(SCORE))?);
        }
    }
    let completions = if embeds.is_empty() {
        None
    } else {
        let packed = Tensor::cat(&embeds, 0).map_err(ModelError::candle(SCORE))?;
        let mut refs: Vec<_> = caches.iter_mut().collect();
        Some(
            text.forward(&packed, &segments, &mut refs, kernels)
                .map_err(ModelError::candle(SCORE))?,
        )
    };
    let mut rows = Vec::with_capacity(2 * group.len());
    let mut at = 0;
    for &i in group {
        let c = batch[i].completion.len();
        rows.push(last.clone());
        if let Some(h) = completions.as_ref().filter(|_| c > 1) {
            rows.push(h.narrow(0, at, c - 1).map_err(ModelError::candle(SCORE))?);
            at += c - 1;
        }
    }
    let targets: Vec<u32> = group
        .iter()
        .flat_map(|&i| batch[i].completion.iter().copied())
        .collect();
    let targets = Tensor::new(targets.as_slice(), model.device())
        .and_then(|t| t.unsqueeze(1))
        .map_err(ModelError::candle(SCORE))?;
    let logp = Tensor::cat(&rows, 0)
        .and_then(|h| text.logits(&h))
        .and_then(|l| candle_nn::ops::log_softmax(&l, D::Minus1))
        .and_then(|l| l.contiguous())
        .and_then(|l| l.gather(&targets, 1))
        .and_then(|l| l.squeeze(1))
        .map_err(ModelError::candle(SCORE))?;
    let mut out = Vec::with_capacity(group.len());
    let mut at = 0;
    for &i in group {
        let c = batch[i].completion.len();
        out.push(logp.narrow(0, at, c).map_err(ModelError::candle(SCORE))?);
        at += c;
    }
    Ok(out)
}

/// Whether two prompts are the same input: the same tokens and the very same image tensors
/// (clones of one prompt; equal pixels in distinct tensors are embedded separately).
fn same(a: &Prompt, b: &Prompt) -> bool {
    a.ids == b.ids
        && a.images.len() == b.images.len()
        && a.images
            .iter()
            .zip(&b.images)
            .all(|(x, y)| x.pixels.id() == y.pixels.id() && x.grid == y.grid)
}
