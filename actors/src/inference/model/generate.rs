//! Batched generation with a KV cache per sequence. A [`Batch`] is stepped one iteration at a
//! time: sequences that have just joined are prefilled and running ones decode one token, all
//! in a single packed forward; a sequence leaves as soon as it meets its own end (a stop token,
//! a stop string, or its token budget). Adding sequences between steps is iteration-level
//! continuous batching; filling a batch once and stepping it empty is static batching. A batch
//! made with a prefix cache ([`Batch::with_prefix_cache`]) loads the cached blocks a joining
//! prompt starts with into its KV cache and prefills only the rest.

use rayon::prelude::*;
use tokenizers::Tokenizer;

use super::prefix::{block_keys, BlockKey, PrefixCache, PrefixStats};
use super::sampling::{Sampler, SamplingParams};
use super::text::{KvCache, Positions, Segment, TextModel};
use super::vlm::{Prompt, Qwen25Vl};
use super::{Kernels, ModelError};

const STEP: &str = "generation step";

/// What one sequence asks for.
pub struct GenerationRequest {
    pub prompt: Prompt,
    pub sampling: SamplingParams,
    pub max_new_tokens: usize,
    /// Tokens that end the sequence (kept as its last token); usually the config's EOS ids.
    pub stop_tokens: Vec<u32>,
    /// Text that ends the sequence once the decoded completion contains it.
    pub stop_strings: Vec<String>,
}

impl GenerationRequest {
    /// Tokens of KV cache the sequence may fill: its prompt and its whole budget.
    pub fn kv_tokens(&self) -> usize {
        self.prompt.ids.len() + self.max_new_tokens
    }
}

/// Why a sequence ended.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum FinishReason {
    StopToken(u32),
    StopString(String),
    Length,
}

/// A finished sequence: its new tokens, each token's log-probability under the model, and why
/// it ended.
#[derive(Clone, Debug, PartialEq)]
pub struct Generation {
    pub tokens: Vec<u32>,
    pub logprobs: Vec<f32>,
    pub finish: FinishReason,
}

struct Running<K> {
    key: K,
    request: GenerationRequest,
    cache: KvCache,
    sampler: Sampler,
    /// Position of the next token to feed; set by the prefill.
    next_position: u32,
    tokens: Vec<u32>,
    logprobs: Vec<f32>,
    prefilled: bool,
    /// Prefilled in the step under way (a sequence joining with the same prompt copies it).
    joined: bool,
    /// The prompt's prefix-cache keys (while it is being prefilled, with a prefix cache).
    prefix_keys: Vec<BlockKey>,
    /// Prompt tokens that came from the prefix cache.
    reused: usize,
}

impl<K> Running<K> {
    /// Whether this sequence is being prefilled in this step with `prompt`: the same token ids
    /// and the very same image tensors (one prompt cloned; its pixels are not compared).
    fn prefilled_now(&self, prompt: &Prompt) -> bool {
        let own = &self.request.prompt;
        self.joined
            && own.ids == prompt.ids
            && own.images.len() == prompt.images.len()
            && own
                .images
                .iter()
                .zip(&prompt.images)
                .all(|(a, b)| a.grid == b.grid && a.pixels.id() == b.pixels.id())
    }
}

/// One cached prompt block: every layer's (keys, values), (block, kv_heads, head_dim) each.
pub type PrefixBlock = std::sync::Arc<Vec<(candle_core::Tensor, candle_core::Tensor)>>;

/// The sequences being generated; `K` is the caller's key for each.
pub struct Batch<K> {
    running: Vec<Running<K>>,
    prefilled_tokens: usize,
    /// Prompt blocks shared across sequences and steps ([`super::prefix`]); `None` runs the
    /// reference path, every prompt prefilled whole.
    prefix: Option<PrefixCache<PrefixBlock>>,
}

impl<K> Default for Batch<K> {
    fn default() -> Self {
        Batch {
            running: Vec::new(),
            prefilled_tokens: 0,
            prefix: None,
        }
    }
}

impl<K> Batch<K> {
    pub fn new() -> Batch<K> {
        Batch::default()
    }

    /// A batch whose prompts reuse the keys and values of blocks cached in `prefix`.
    pub fn with_prefix_cache(prefix: PrefixCache<PrefixBlock>) -> Batch<K> {
        Batch {
            prefix: Some(prefix),
            ..Batch::default()
        }
    }

    /// The prefix cache's counters, if the batch has one.
    pub fn prefix_stats(&self) -> Option<PrefixStats> {
        self.prefix.as_ref().map(PrefixCache::stats)
    }

    /// Tokens the prefix cache holds now (0 without one).
    pub fn prefix_cached_tokens(&self) -> usize {
        self.prefix.as_ref().map_or(0, PrefixCache::cached_tokens)
    }

    /// Caps the prefix cache at `tokens` (what the KV budget leaves after the running
    /// sequences' reservations), evicting the least recently used blocks beyond it.
    pub fn set_prefix_capacity(&mut self, tokens: usize) {
        if let Some(p) = &mut self.prefix {
            p.set_capacity(tokens);
        }
    }

    /// Serves weights `version` from now on: cached prefixes of any other version are dropped.
    pub fn set_weights_version(&mut self, version: u64) {
        if let Some(p) = &mut self.prefix {
            p.set_version(version);
        }
    }

    /// Drops the running sequences (after a failed step), keeping the prefix cache: what it
    /// holds came from steps that succeeded.
    pub fn clear_running(&mut self) {
        self.running.clear();
    }

    /// Joins a sequence; it is prefilled at the next step.
    pub fn add(&mut self, model: &Qwen25Vl, key: K, request: GenerationRequest) {
        let sampler = Sampler::new(request.sampling.clone());
        self.running.push(Running {
            key,
            cache: model.new_cache_for(request.kv_tokens()),
            request,
            sampler,
            next_position: 0,
            tokens: Vec::new(),
            logprobs: Vec::new(),
            prefilled: false,
            joined: false,
            prefix_keys: Vec::new(),
            reused: 0,
        });
    }

    pub fn len(&self) -> usize {
        self.running.len()
    }

    pub fn is_empty(&self) -> bool {
        self.running.is_empty()
    }

    /// Tokens of KV cache the running sequences may fill ([`GenerationRequest::kv_tokens`]):
    /// what admission counts against the budget.
    pub fn reserved_tokens(&self) -> usize {
        self.running.iter().map(|r| r.request.kv_tokens()).sum()
    }

    /// Prompt tokens run through the model so far (a prompt shared by sequences joining
    /// together counts once; blocks loaded from the prefix cache do not count).
    pub fn prefilled_tokens(&self) -> usize {
        self.prefilled_tokens
    }

    /// Tokens the next step will feed at most (prompts of joining sequences, one per running
    /// one; joining sequences that share a prompt feed it once).
    pub fn pending_tokens(&self) -> usize {
        self.running
            .iter()
            .map(|r| {
                if r.prefilled {
                    1
                } else {
                    r.request.prompt.ids.len()
                }
            })
            .sum()
    }

    /// One iteration over every sequence; returns those that finished, in batch order.
    /// `tokenizer` decodes completions for stop strings (needed only when some are set).
    pub fn step(
        &mut self,
        model: &Qwen25Vl,
        tokenizer: Option<&Tokenizer>,
    ) -> Result<Vec<(K, Generation)>, ModelError> {
        let mut done = self.retire_zero_budgets();
        if self.running.is_empty() {
            return Ok(done);
        }
        let input = self.gather(model)?;
        let text = model.text();
        let packed =
            candle_core::Tensor::cat(&input.embeds, 0).map_err(ModelError::candle(STEP))?;
        let copies = &input.copies;
        let mut caches: Vec<&mut KvCache> = self
            .running
            .iter_mut()
            .enumerate()
            .filter(|(i, _)| copies.iter().all(|(f, _)| f != i))
            .map(|(_, r)| &mut r.cache)
            .collect();
        let logits = text
            .forward(&packed, &input.segments, &mut caches, Kernels::Fused)
            .and_then(|h| TextModel::last_rows(&h, &input.segments))
            .and_then(|h| text.logits(&h))
            .and_then(|l| l.to_vec2::<f32>())
            .map_err(ModelError::candle(STEP))?;
        self.remember_prefixes()?;
        self.fork_followers(copies)?;
        self.sample(&logits, &input.row, tokenizer, &mut done)?;
        Ok(done)
    }

    /// Sequences with a zero budget finish before any compute.
    fn retire_zero_budgets(&mut self) -> Vec<(K, Generation)> {
        let mut done = Vec::new();
        let mut i = 0;
        while i < self.running.len() {
            if self.running[i].request.max_new_tokens == 0 {
                let r = self.running.remove(i);
                done.push((r.key, finish(r.tokens, r.logprobs, FinishReason::Length)));
            } else {
                i += 1;
            }
        }
        done
    }

    /// This step's input: a prompt for each sequence joining, the last token for each one
    /// decoding. Sequences joining with one prompt (a GRPO group's G clones of it, or `n`
    /// samples of one request) are prefilled once, image and all: the first one of them (the
    /// leader) runs it, the others start from clones of its cache and sample their own first
    /// token from its logits.
    fn gather(&mut self, model: &Qwen25Vl) -> Result<StepInput, ModelError> {
        let text = model.text();
        let n = self.running.len();
        let mut input = StepInput {
            embeds: Vec::with_capacity(n),
            segments: Vec::with_capacity(n),
            row: Vec::with_capacity(n),
            copies: Vec::new(),
        };
        for r in &mut self.running {
            r.joined = false;
        }
        for i in 0..n {
            let leader = (!self.running[i].prefilled)
                .then(|| {
                    (0..i).find(|&j| self.running[j].prefilled_now(&self.running[i].request.prompt))
                })
                .flatten();
            match leader {
                Some(j) => {
                    input.copies.push((i, j));
                    input.row.push(input.row[j]);
                }
                None => input.row.push(input.segments.len()),
            }
            let r = &mut self.running[i];
            if leader.is_some() {
                r.prefilled = true;
            } else if r.prefilled {
                let last = *r
                    .tokens
                    .last()
                    .expect("a prefilled sequence has sampled a token");
                input
                    .embeds
                    .push(text.embed(&[last]).map_err(ModelError::candle(STEP))?);
                input.segments.push(
                    text.segment(&Positions::text(r.next_position, 1))
                        .map_err(ModelError::candle(STEP))?,
                );
                r.next_position += 1;
            } else {
                let (e, seg) = Self::prefill(model, r, self.prefix.as_mut())?;
                self.prefilled_tokens += seg.len;
                input.embeds.push(e);
                input.segments.push(seg);
            }
        }
        Ok(input)
    }

    /// A joining sequence's prompt input: the blocks found in the prefix cache go straight
    /// into its KV cache, the rest of the prompt (at least its last token, whose logits give
    /// the first sample) is fed to the model.
    fn prefill(
        model: &Qwen25Vl,
        r: &mut Running<K>,
        prefix: Option<&mut PrefixCache<PrefixBlock>>,
    ) -> Result<(candle_core::Tensor, Segment), ModelError> {
        let prompt = &r.request.prompt;
        r.reused = 0;
        if let Some(cache) = prefix {
            let salts = model.prefix_salts(prompt)?;
            r.prefix_keys = block_keys(&prompt.ids, &salts, cache.block());
            let most = prompt.ids.len().saturating_sub(1) / cache.block();
            let found = cache.lookup(&r.prefix_keys, most);
            if !found.is_empty() {
                let blocks: Vec<&[_]> = found.iter().map(|b| b.as_slice()).collect();
                r.cache
                    .load_prefix(&blocks, prompt.ids.len())
                    .map_err(ModelError::candle("load a cached prompt prefix"))?;
                r.reused = found.len() * cache.block();
            }
        }
        let (e, pos, next) = model.embed_prompt_from(prompt, r.reused, Kernels::Fused)?;
        let seg = model
            .text()
            .segment(&pos)
            .map_err(ModelError::candle(STEP))?;
        r.next_position = next;
        r.prefilled = true;
        r.joined = true;
        Ok((e, seg))
    }

    /// Caches the full prompt blocks that the sequences prefilled in this step computed.
    fn remember_prefixes(&mut self) -> Result<(), ModelError> {
        let Some(cache) = self.prefix.as_mut() else {
            return Ok(());
        };
        let block = cache.block();
        for r in self.running.iter_mut().filter(|r| r.joined) {
            let keys = std::mem::take(&mut r.prefix_keys);
            let first = r.reused / block;
            let values = (first..keys.len())
                .map(|b| {
                    r.cache
                        .copy_block(b * block, block)
                        .map(std::sync::Arc::new)
                })
                .collect::<candle_core::Result<Vec<_>>>()
                .map_err(ModelError::candle("cache a prompt block"))?;
            cache.insert(&keys, first, values);
        }
        Ok(())
    }

    /// Gives each follower a copy of its leader's prompt keys and values (each sequence
    /// writes its own in place), limited to the follower's own budget.
    fn fork_followers(&mut self, copies: &[(usize, usize)]) -> Result<(), ModelError> {
        for &(f, j) in copies {
            let mut cache = self.running[j]
                .cache
                .try_clone()
                .map_err(ModelError::candle(STEP))?;
            cache.set_limit(self.running[f].request.kv_tokens());
            self.running[f].cache = cache;
            self.running[f].next_position = self.running[j].next_position;
        }
        Ok(())
    }

    /// Samples each sequence's next token from its row of `logits`; the finished ones move
    /// to `done`.
    fn sample(
        &mut self,
        logits: &[Vec<f32>],
        row: &[usize],
        tokenizer: Option<&Tokenizer>,
        done: &mut Vec<(K, Generation)>,
    ) -> Result<(), ModelError> {
        let mut finished = vec![None; self.running.len()];
        let picks = sample_rows(&mut self.running, logits, row);
        for ((r, (token, lp)), slot) in self.running.iter_mut().zip(picks).zip(&mut finished) {
            r.tokens.push(token);
            r.logprobs.push(lp);
            *slot = end_of(r, token, tokenizer)?;
        }
        let mut kept = Vec::with_capacity(self.running.len());
        for (r, why) in std::mem::take(&mut self.running).into_iter().zip(finished) {
            match why {
                Some(why) => done.push((r.key, finish(r.tokens, r.logprobs, why))),
                None => kept.push(r),
            }
        }
        self.running = kept;
        Ok(())
    }
}

/// Rows a step samples before they are spread over rayon's threads.
const PARALLEL_SAMPLES: usize = 4;

/// Each running sequence's next token and log-probability from its row of `logits`; rows are
/// sampled side by side when there are several (each sampler is seeded on its own, so the
/// draws do not depend on the threads).
fn sample_rows<K>(
    running: &mut [Running<K>],
    logits: &[Vec<f32>],
    row: &[usize],
) -> Vec<(u32, f32)> {
    let mut samplers: Vec<(&mut Sampler, &[f32])> = running
        .iter_mut()
        .zip(row)
        .map(|(r, &i)| (&mut r.sampler, logits[i].as_slice()))
        .collect();
    if samplers.len() < PARALLEL_SAMPLES || rayon::current_num_threads() == 1 {
        return samplers.iter_mut().map(|(s, l)| s.sample(l)).collect();
    }
    samplers.par_iter_mut().map(|(s, l)| s.sample(l)).collect()
}

/// What one step of a running batch feeds the model.
struct StepInput {
    embeds: Vec<candle_core::Tensor>,
    segments: Vec<Segment>,
    /// `row[i]`: sequence i's row of the logits (a follower shares its leader's).
    row: Vec<usize>,
    /// (follower, leader): sequences that start from a leader's prefill this step.
    copies: Vec<(usize, usize)>,
}

fn finish(tokens: Vec<u32>, logprobs: Vec<f32>, finish: FinishReason) -> Generation {
    Generation {
        tokens,
        logprobs,
        finish,
    }
}

fn end_of<K>(
    r: &Running<K>,
    token: u32,
    tokenizer: Option<&Tokenizer>,
) -> Result<Option<FinishReason>, ModelError> {
    if r.request.stop_tokens.contains(&token) {
        return Ok(Some(FinishReason::StopToken(token)));
    }
    if !r.request.stop_strings.is_empty() {
        let tokenizer = tokenizer.ok_or_else(|| ModelError::Input {
            op: STEP,
            detail: "stop strings need a tokenizer to decode the completion".into(),
        })?;
        let text = tokenizer
            .decode(&r.tokens, false)
            .map_err(|e| ModelError::Input {
                op: STEP,
                detail: format!("decoding the completion: {e}"),
            })?;
        if let Some(s) = r
            .request
            .stop_strings
            .iter()
            .find(|s| text.contains(s.as_str()))
        {
            return Ok(Some(FinishReason::StopString(s.clone())));
        }
    }
    if r.tokens.len() >= r.request.max_new_tokens {
        return Ok(Some(FinishReason::Length));
    }
    Ok(None)
}

/// Generates every request in one static batch; results in request order.
pub fn generate(
    model: &Qwen25Vl,
    tokenizer: Option<&Tokenizer>,
    requests: Vec<GenerationRequest>,
) -> Result<Vec<Generation>, ModelError> {
    let n = requests.len();
    let mut batch = Batch::new();
    for (i, r) in requests.into_iter().enumerate() {
        batch.add(model, i, r);
    }
    let mut out: Vec<Option<Generation>> = vec![None; n];
    while !batch.is_empty() {
        for (i, g) in batch.step(model, tokenizer)? {
            out[i] = Some(g);
        }
    }
    Ok(out
        .into_iter()
        .map(|g| g.expect("every sequence finishes"))
        .collect())
}
