//! The Qwen2 decoder of Qwen2.5-VL with multimodal rotary positions (M-RoPE), over a packed
//! batch: the tokens of several sequences are concatenated into one (tokens, hidden) tensor, so
//! every linear layer runs once for the whole batch, and attention runs per sequence against
//! that sequence's own KV cache. One forward can hold prefills of different lengths and
//! single-token decode steps at once, which is what continuous batching needs.

use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::{embedding, Activation, Embedding, Linear, VarBuilder};

use super::config::TextConfig;
use super::decode;
use super::lora::Proj;
use super::{Kernels, RmsNorm};

/// Tokens a preallocated cache grows by at least, and rounds its capacity up to.
pub const KV_CHUNK: usize = 64;

/// One layer's keys and values for one sequence, each (tokens, kv_heads, head_dim).
#[derive(Debug, Default)]
enum LayerKv {
    #[default]
    Empty,
    /// Grown by concatenation, so autograd sees every past token (the training path).
    Graph { k: Tensor, v: Tensor },
    /// Preallocated (capacity, kv_heads, head_dim) written in place: the first `tokens` rows
    /// hold the sequence, the rest is room to grow (the inference path).
    Slab { k: Tensor, v: Tensor },
}

impl LayerKv {
    /// The first `tokens` keys and values (views, no copy).
    fn valid(&self, tokens: usize) -> candle_core::Result<Option<(Tensor, Tensor)>> {
        match self {
            LayerKv::Empty => Ok(None),
            LayerKv::Graph { k, v } => Ok(Some((k.clone(), v.clone()))),
            LayerKv::Slab { k, v } => Ok(Some((k.narrow(0, 0, tokens)?, v.narrow(0, 0, tokens)?))),
        }
    }

    fn capacity(&self) -> candle_core::Result<usize> {
        match self {
            LayerKv::Empty => Ok(0),
            LayerKv::Graph { k, .. } | LayerKv::Slab { k, .. } => k.dim(0),
        }
    }
}

/// One sequence's keys and values, per layer. Inference ([`Kernels::Fused`]) writes new tokens
/// in place into preallocated storage that grows by doubling (rounded to [`KV_CHUNK`] tokens,
/// never past the sequence's limit unless it outgrows it), so a decode step copies only its
/// own token; training ([`Kernels::Differentiable`]) concatenates, so gradients reach the past.
#[derive(Debug, Default)]
pub struct KvCache {
    layers: Vec<LayerKv>,
    tokens: usize,
    /// The most tokens the sequence was admitted with (prompt and budget), if known.
    limit: Option<usize>,
}

impl KvCache {
    /// A cache of its own: preallocated storage is copied (it is written in place later), a
    /// concatenated one is shared (its tensors never change). A copy can fail where the device
    /// is out of memory.
    pub fn try_clone(&self) -> candle_core::Result<KvCache> {
        let layers = self
            .layers
            .iter()
            .map(|l| {
                Ok(match l {
                    LayerKv::Empty => LayerKv::Empty,
                    LayerKv::Graph { k, v } => LayerKv::Graph {
                        k: k.clone(),
                        v: v.clone(),
                    },
                    LayerKv::Slab { k, v } => LayerKv::Slab {
                        k: k.copy()?,
                        v: v.copy()?,
                    },
                })
            })
            .collect::<candle_core::Result<_>>()?;
        Ok(KvCache {
            layers,
            tokens: self.tokens,
            limit: self.limit,
        })
    }
}

impl KvCache {
    pub fn new(layers: usize) -> KvCache {
        KvCache {
            layers: (0..layers).map(|_| LayerKv::Empty).collect(),
            tokens: 0,
            limit: None,
        }
    }

    /// A cache for a sequence that will hold at most `limit` tokens: its storage never grows
    /// past that (unless the sequence does).
    pub fn with_limit(layers: usize, limit: usize) -> KvCache {
        KvCache {
            limit: Some(limit),
            ..KvCache::new(layers)
        }
    }

    /// Caps later growth at `limit` tokens (see [`KvCache::with_limit`]).
    pub fn set_limit(&mut self, limit: usize) {
        self.limit = Some(limit);
    }

    /// Tokens already cached.
    pub fn len(&self) -> usize {
        self.tokens
    }

    pub fn is_empty(&self) -> bool {
        self.tokens == 0
    }

    /// Tokens the first layer's storage holds room for (0 before the first forward).
    pub fn capacity(&self) -> usize {
        self.layers
            .first()
            .and_then(|l| l.capacity().ok())
            .unwrap_or(0)
    }

    /// Every layer's keys and values of tokens `start..start + len`, (len, kv_heads, head_dim)
    /// each, copied out of the cache (a prefix block to keep after this sequence is gone).
    pub fn copy_block(
        &self,
        start: usize,
        len: usize,
    ) -> candle_core::Result<Vec<(Tensor, Tensor)>> {
        if start + len > self.tokens {
            candle_core::bail!(
                "block {start}..{} of a {}-token cache",
                start + len,
                self.tokens
            );
        }
        self.layers
            .iter()
            .map(|l| match l.valid(self.tokens)? {
                Some((k, v)) => Ok((
                    k.narrow(0, start, len)?.copy()?,
                    v.narrow(0, start, len)?.copy()?,
                )),
                None => candle_core::bail!("copy a block of an empty layer"),
            })
            .collect()
    }

    /// Fills an empty cache with `blocks` (consecutive, from token 0; per layer (k, v), each
    /// (block, kv_heads, head_dim)), with room for `room` tokens before it grows again.
    pub fn load_prefix(
        &mut self,
        blocks: &[&[(Tensor, Tensor)]],
        room: usize,
    ) -> candle_core::Result<()> {
        if self.tokens != 0 {
            candle_core::bail!("a prefix loads only into an empty cache");
        }
        let Some(first) = blocks.first() else {
            return Ok(());
        };
        let lens = blocks
            .iter()
            .map(|b| b.first().map_or(Ok(0), |(k, _)| k.dim(0)));
        let total: usize = lens.collect::<candle_core::Result<Vec<_>>>()?.iter().sum();
        for layer in 0..self.layers.len() {
            let like = &first
                .get(layer)
                .ok_or_else(|| candle_core::Error::msg("a block lacks a layer"))?
                .0;
            let (sk, sv) = self.grow(&LayerKv::Empty, 0, room.max(total), like)?;
            let mut at = 0;
            for block in blocks {
                let (k, v) = block
                    .get(layer)
                    .ok_or_else(|| candle_core::Error::msg("a block lacks a layer"))?;
                sk.slice_set(k, 0, at)?;
                sv.slice_set(v, 0, at)?;
                at += k.dim(0)?;
            }
            self.layers[layer] = LayerKv::Slab { k: sk, v: sv };
        }
        self.tokens = total;
        Ok(())
    }

    /// Appends `k` and `v`, (new, kv_heads, head_dim), to `layer`; returns the layer's keys and
    /// values so far, (past + new, kv_heads, head_dim).
    fn append(
        &mut self,
        layer: usize,
        k: &Tensor,
        v: &Tensor,
        kernels: Kernels,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let past = self.tokens;
        let total = past + k.dim(0)?;
        let slot = std::mem::take(&mut self.layers[layer]);
        if kernels == Kernels::Differentiable {
            let (k, v) = match slot.valid(past)? {
                None => (k.clone(), v.clone()),
                Some((pk, pv)) => (Tensor::cat(&[&pk, k], 0)?, Tensor::cat(&[&pv, v], 0)?),
            };
            self.layers[layer] = LayerKv::Graph {
                k: k.clone(),
                v: v.clone(),
            };
            return Ok((k, v));
        }
        let (sk, sv) = match slot {
            LayerKv::Slab { k, v } if k.dim(0)? >= total => (k, v),
            old => self.grow(&old, past, total, k)?,
        };
        sk.slice_set(&k.contiguous()?, 0, past)?;
        sv.slice_set(&v.contiguous()?, 0, past)?;
        let kv = (sk.narrow(0, 0, total)?, sv.narrow(0, 0, total)?);
        self.layers[layer] = LayerKv::Slab { k: sk, v: sv };
        Ok(kv)
    }

    /// New storage with room for at least `total` tokens, the first `past` copied from `old`
    /// (once per doubling: amortised O(1) a token).
    fn grow(
        &self,
        old: &LayerKv,
        past: usize,
        total: usize,
        like: &Tensor,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let (_, heads, dim) = like.dims3()?;
        let want = (2 * old.capacity()?).max(total).div_ceil(KV_CHUNK) * KV_CHUNK;
        let cap = match self.limit {
            Some(limit) if limit >= total => want.min(limit),
            _ => want,
        };
        let k = Tensor::zeros((cap, heads, dim), like.dtype(), like.device())?;
        let v = Tensor::zeros((cap, heads, dim), like.dtype(), like.device())?;
        if let Some((pk, pv)) = old.valid(past)? {
            k.slice_set(&pk.contiguous()?, 0, 0)?;
            v.slice_set(&pv.contiguous()?, 0, 0)?;
        }
        Ok((k, v))
    }
}

/// The rotary positions of one sequence's new tokens: temporal, height and width, each as long
/// as the tokens (text tokens carry the same value in all three).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Positions(pub [Vec<u32>; 3]);

impl Positions {
    /// Text positions `start..start + len` in all three sections.
    pub fn text(start: u32, len: usize) -> Positions {
        let p: Vec<u32> = (start..start + len as u32).collect();
        Positions([p.clone(), p.clone(), p])
    }

    pub fn len(&self) -> usize {
        self.0[0].len()
    }

    pub fn is_empty(&self) -> bool {
        self.0[0].is_empty()
    }

    /// The positions from token `start` on.
    pub fn tail(&self, start: usize) -> Positions {
        Positions(self.0.clone().map(|p| p[start.min(p.len())..].to_vec()))
    }
}

/// The M-RoPE frequencies: which section each of the head_dim / 2 frequencies reads.
pub struct MRope {
    inv_freq: Vec<f32>,
    section_of: Vec<usize>,
}

impl MRope {
    pub fn new(cfg: &TextConfig) -> MRope {
        let dim = cfg.head_dim();
        let inv_freq = (0..dim / 2)
            .map(|i| 1.0 / (cfg.rope_theta as f32).powf((2 * i) as f32 / dim as f32))
            .collect();
        let mut section_of = Vec::with_capacity(dim / 2);
        for (s, &n) in cfg.mrope_section.iter().enumerate() {
            section_of.extend(std::iter::repeat_n(s, n));
        }
        MRope {
            inv_freq,
            section_of,
        }
    }

    /// cos and sin, (tokens, head_dim / 2).
    pub fn cos_sin(
        &self,
        pos: &Positions,
        device: &Device,
        dtype: DType,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let n = pos.len();
        let half = self.inv_freq.len();
        let mut cos = Vec::with_capacity(n * half);
        let mut sin = Vec::with_capacity(n * half);
        for t in 0..n {
            for (f, &s) in self.inv_freq.iter().zip(&self.section_of) {
                let angle = pos.0[s][t] as f32 * f;
                cos.push(angle.cos());
                sin.push(angle.sin());
            }
        }
        Ok((
            Tensor::from_vec(cos, (n, half), device)?.to_dtype(dtype)?,
            Tensor::from_vec(sin, (n, half), device)?.to_dtype(dtype)?,
        ))
    }
}

struct Mlp {
    gate_proj: Proj,
    up_proj: Proj,
    down_proj: Proj,
    act: Activation,
}

impl Mlp {
    fn new(cfg: &TextConfig, vb: VarBuilder) -> candle_core::Result<Mlp> {
        let (h, i) = (cfg.hidden_size, cfg.intermediate_size);
        Ok(Mlp {
            gate_proj: Proj::new(h, i, false, vb.pp("gate_proj"))?,
            up_proj: Proj::new(h, i, false, vb.pp("up_proj"))?,
            down_proj: Proj::new(i, h, false, vb.pp("down_proj"))?,
            act: cfg.hidden_act,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let gate = self.gate_proj.forward(x)?.apply(&self.act)?;
        self.down_proj.forward(&(gate * self.up_proj.forward(x)?)?)
    }
}

/// A packed sequence inside one forward: its token count and rotary tables.
pub struct Segment {
    pub len: usize,
    pub cos: Tensor,
    pub sin: Tensor,
}

struct Attention {
    q_proj: Proj,
    k_proj: Proj,
    v_proj: Proj,
    o_proj: Proj,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
}

impl Attention {
    fn new(cfg: &TextConfig, vb: VarBuilder) -> candle_core::Result<Attention> {
        let hd = cfg.head_dim();
        let (h, nh, nkv) = (
            cfg.hidden_size,
            cfg.num_attention_heads,
            cfg.num_key_value_heads,
        );
        Ok(Attention {
            q_proj: Proj::new(h, nh * hd, true, vb.pp("q_proj"))?,
            k_proj: Proj::new(h, nkv * hd, true, vb.pp("k_proj"))?,
            v_proj: Proj::new(h, nkv * hd, true, vb.pp("v_proj"))?,
            o_proj: Proj::new(nh * hd, h, false, vb.pp("o_proj"))?,
            heads: nh,
            kv_heads: nkv,
            head_dim: hd,
        })
    }

    /// `x` is the packed batch, (tokens, hidden); `cos` and `sin` its rotary tables, (tokens,
    /// head_dim / 2); `lens` each sequence's share of the tokens, in order.
    fn forward(
        &self,
        x: &Tensor,
        (cos, sin): (&Tensor, &Tensor),
        lens: &[usize],
        caches: &mut [&mut KvCache],
        layer: usize,
        kernels: Kernels,
    ) -> candle_core::Result<Tensor> {
        let (t, hd) = (x.dim(0)?, self.head_dim);
        // (tokens, heads, hd) for the whole batch: one projection and one rotary call each.
        let q = self.q_proj.forward(x)?.reshape((1, t, self.heads, hd))?;
        let k = self.k_proj.forward(x)?.reshape((1, t, self.kv_heads, hd))?;
        let v = self.v_proj.forward(x)?.reshape((t, self.kv_heads, hd))?;
        let q = kernels.rope_thd(&q, cos, sin)?.squeeze(0)?;
        let k = kernels.rope_thd(&k, cos, sin)?.squeeze(0)?;
        // Serving's decode rows (one new token after a cached past) wait to be attended
        // together, straight from their caches (`decode`); prompt rows take the candle ops.
        let mut outs = Vec::with_capacity(lens.len());
        // (slot in outs, row in q) of each decode row, and its keys and values.
        let (mut decoding, mut kv) = (Vec::new(), Vec::new());
        let mut start = 0;
        for (&l, cache) in lens.iter().zip(caches.iter_mut()) {
            let past = cache.tokens;
            let (ks, vs) = cache.append(
                layer,
                &k.narrow(0, start, l)?,
                &v.narrow(0, start, l)?,
                kernels,
            )?;
            if kernels == Kernels::Fused && l == 1 && past > 0 {
                decoding.push((outs.len(), start));
                kv.push((ks, vs));
                outs.push(None);
            } else {
                outs.push(Some(self.attend(
                    &q.narrow(0, start, l)?,
                    &ks,
                    &vs,
                    past,
                    kernels,
                )?));
            }
            start += l;
        }
        if !decoding.is_empty() {
            if let Some(all) = self.attend_decoding(&q, &decoding, &kv, &mut outs)? {
                return self.o_proj.forward(&all);
            }
        }
        let mut outs: Vec<Tensor> = outs.into_iter().flatten().collect();
        let out = match outs.len() {
            1 => outs.pop().expect("one output"),
            _ => Tensor::cat(&outs, 0)?,
        };
        self.o_proj.forward(&out)
    }

    /// The decode rows of a step, `(slot in outs, row in q)` with their keys and values, attended in one
    /// pass over their caches ([`decode::attend`]) into their slots of `outs`, or returned
    /// whole when every row of the step decodes; rows of another dtype or device take the
    /// candle ops one by one.
    fn attend_decoding(
        &self,
        q: &Tensor,
        decoding: &[(usize, usize)],
        kv: &[(Tensor, Tensor)],
        outs: &mut [Option<Tensor>],
    ) -> candle_core::Result<Option<Tensor>> {
        let rows: Vec<u32> = decoding.iter().map(|&(_, row)| row as u32).collect();
        let every = rows.len() == q.dim(0)?;
        let q = match every {
            true => q.contiguous()?,
            false => q.index_select(&Tensor::new(rows.as_slice(), q.device())?, 0)?,
        };
        let heads = decode::Heads {
            heads: self.heads,
            kv_heads: self.kv_heads,
            head_dim: self.head_dim,
        };
        let width = self.heads * self.head_dim;
        match decode::attend(&q, kv, heads)? {
            Some(all) => {
                let all = Tensor::from_vec(all, (rows.len(), width), q.device())?;
                if every {
                    return Ok(Some(all));
                }
                for (i, &(slot, _)) in decoding.iter().enumerate() {
                    outs[slot] = Some(all.narrow(0, i, 1)?);
                }
            }
            None => {
                for (i, (&(slot, _), (k, v))) in decoding.iter().zip(kv).enumerate() {
                    let past = k.dim(0)? - 1;
                    outs[slot] =
                        Some(self.attend(&q.narrow(0, i, 1)?, k, v, past, Kernels::Fused)?);
                }
            }
        }
        Ok(None)
    }

    /// One sequence's attention: `q` (new, heads, hd) against its cached `k` and `v`, (past +
    /// new, kv_heads, hd), read in place. Each kv head's `rep` query heads go through one
    /// matmul as rows, so the keys are never repeated. Returns (new, heads * hd).
    fn attend(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        past: usize,
        kernels: Kernels,
    ) -> candle_core::Result<Tensor> {
        let (l, hd, kv) = (q.dim(0)?, self.head_dim, self.kv_heads);
        let rep = self.heads / kv;
        // (kv, rep * l, hd): query head g * rep + r at row r * l + i of group g.
        let q = match l {
            1 => q.reshape((kv, rep, hd))?,
            _ => q
                .reshape((l, kv, rep, hd))?
                .permute((1, 2, 0, 3))?
                .reshape((kv, rep * l, hd))?,
        };
        let (k, v) = (k.transpose(0, 1)?, v.transpose(0, 1)?); // (kv, total, hd) views
        let scale = (hd as f64).powf(-0.5);
        let mut scores = (q.matmul(&k.t()?)? * scale)?;
        if l > 1 {
            let total = past + l;
            scores = scores
                .reshape((kv, rep, l, total))?
                .broadcast_add(&causal_mask(l, past, q.device(), scores.dtype())?)?
                .reshape((kv, rep * l, total))?;
        }
        let out = kernels.softmax(&scores)?.matmul(&v)?; // (kv, rep * l, hd)
        match l {
            1 => out.reshape((1, self.heads * hd)),
            _ => out
                .reshape((kv, rep, l, hd))?
                .permute((2, 0, 1, 3))?
                .reshape((l, self.heads * hd)),
        }
    }
}

/// (l, past + l): query i (at absolute position past + i) sees keys 0..=past + i.
fn causal_mask(
    l: usize,
    past: usize,
    device: &Device,
    dtype: DType,
) -> candle_core::Result<Tensor> {
    let total = past + l;
    let mask: Vec<f32> = (0..l)
        .flat_map(|i| {
            (0..total).map(move |j| {
                if j <= past + i {
                    0.0
                } else {
                    f32::NEG_INFINITY
                }
            })
        })
        .collect();
    Tensor::from_vec(mask, (l, total), device)?.to_dtype(dtype)
}

struct DecoderLayer {
    self_attn: Attention,
    mlp: Mlp,
    input_layernorm: RmsNorm,
    post_attention_layernorm: RmsNorm,
}

impl DecoderLayer {
    fn new(cfg: &TextConfig, vb: VarBuilder) -> candle_core::Result<DecoderLayer> {
        Ok(DecoderLayer {
            self_attn: Attention::new(cfg, vb.pp("self_attn"))?,
            mlp: Mlp::new(cfg, vb.pp("mlp"))?,
            input_layernorm: RmsNorm::new(
                cfg.hidden_size,
                cfg.rms_norm_eps,
                vb.pp("input_layernorm"),
            )?,
            post_attention_layernorm: RmsNorm::new(
                cfg.hidden_size,
                cfg.rms_norm_eps,
                vb.pp("post_attention_layernorm"),
            )?,
        })
    }
}

/// The decoder: embeddings, layers, final norm and the LM head.
pub struct TextModel {
    embed_tokens: Embedding,
    layers: Vec<DecoderLayer>,
    norm: RmsNorm,
    lm_head: Proj,
    rope: MRope,
    device: Device,
    dtype: DType,
}

impl TextModel {
    /// `vb` is the decoder's root (`model` or `model.language_model`), `head` the LM head's.
    pub fn new(
        cfg: &TextConfig,
        tie: bool,
        vb: VarBuilder,
        head: VarBuilder,
    ) -> candle_core::Result<TextModel> {
        let embed_tokens = embedding(cfg.vocab_size, cfg.hidden_size, vb.pp("embed_tokens"))?;
        let lm_head = if tie {
            Proj::from_linear(
                Linear::new(embed_tokens.embeddings().clone(), None),
                head.prefix(),
            )
        } else {
            Proj::new(cfg.hidden_size, cfg.vocab_size, false, head)?
        }
        .serve_with_kernel();
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| DecoderLayer::new(cfg, vb.pp(format!("layers.{i}"))))
            .collect::<candle_core::Result<_>>()?;
        Ok(TextModel {
            embed_tokens,
            layers,
            norm: RmsNorm::new(cfg.hidden_size, cfg.rms_norm_eps, vb.pp("norm"))?,
            lm_head,
            rope: MRope::new(cfg),
            device: vb.device().clone(),
            dtype: vb.dtype(),
        })
    }

    /// Every adaptable linear layer (all but the LM head).
    pub fn projs(&self) -> Vec<&Proj> {
        self.layers
            .iter()
            .flat_map(|l| {
                let (a, m) = (&l.self_attn, &l.mlp);
                [
                    &a.q_proj,
                    &a.k_proj,
                    &a.v_proj,
                    &a.o_proj,
                    &m.gate_proj,
                    &m.up_proj,
                    &m.down_proj,
                ]
            })
            .collect()
    }

    pub fn projs_mut(&mut self) -> Vec<&mut Proj> {
        self.layers
            .iter_mut()
            .flat_map(|l| {
                let (a, m) = (&mut l.self_attn, &mut l.mlp);
                [
                    &mut a.q_proj,
                    &mut a.k_proj,
                    &mut a.v_proj,
                    &mut a.o_proj,
                    &mut m.gate_proj,
                    &mut m.up_proj,
                    &mut m.down_proj,
                ]
            })
            .collect()
    }

    /// Transposed weight copies for fast batched inference (see [`Proj::prepare_inference`]).
    pub fn prepare_inference(&mut self) -> candle_core::Result<()> {
        for p in self.projs_mut() {
            p.prepare_inference()?;
        }
        self.lm_head.prepare_inference()
    }

    pub fn num_layers(&self) -> usize {
        self.layers.len()
    }

    /// Bytes of KV cache one token takes: keys and values of every layer.
    pub fn kv_bytes_per_token(&self) -> usize {
        let per_layer: usize = self
            .layers
            .iter()
            .map(|l| 2 * l.self_attn.kv_heads * l.self_attn.head_dim)
            .sum();
        per_layer * self.dtype.size_in_bytes()
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Token embeddings, (tokens, hidden).
    pub fn embed(&self, ids: &[u32]) -> candle_core::Result<Tensor> {
        let ids = Tensor::new(ids, &self.device)?;
        self.embed_tokens.forward(&ids)
    }

    /// Rotary tables for a sequence's new tokens.
    pub fn segment(&self, pos: &Positions) -> candle_core::Result<Segment> {
        let (cos, sin) = self.rope.cos_sin(pos, &self.device, self.dtype)?;
        Ok(Segment {
            len: pos.len(),
            cos,
            sin,
        })
    }

    /// Final hidden states, (tokens, hidden), for the packed `embeds` of `segments`; each
    /// segment's keys and values are appended to its cache.
    pub fn forward(
        &self,
        embeds: &Tensor,
        segments: &[Segment],
        caches: &mut [&mut KvCache],
        kernels: Kernels,
    ) -> candle_core::Result<Tensor> {
        if segments.len() != caches.len() {
            candle_core::bail!("{} segments but {} caches", segments.len(), caches.len());
        }
        let lens: Vec<usize> = segments.iter().map(|s| s.len).collect();
        let (cos, sin) = match segments {
            [one] => (one.cos.clone(), one.sin.clone()),
            _ => (
                Tensor::cat(&segments.iter().map(|s| &s.cos).collect::<Vec<_>>(), 0)?,
                Tensor::cat(&segments.iter().map(|s| &s.sin).collect::<Vec<_>>(), 0)?,
            ),
        };
        let mut x = embeds.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            let h = layer.input_layernorm.forward(&x, kernels)?;
            let a = layer
                .self_attn
                .forward(&h, (&cos, &sin), &lens, caches, i, kernels)?;
            x = (x + a)?;
            let h = layer.post_attention_layernorm.forward(&x, kernels)?;
            x = (&x + layer.mlp.forward(&h)?)?;
        }
        for (seg, cache) in segments.iter().zip(caches.iter_mut()) {
            cache.tokens += seg.len;
        }
        self.norm.forward(&x, kernels)
    }

    /// Logits over the vocabulary, (rows, vocab), in f32 (f64 models keep f64, for gradient
    /// checks).
    pub fn logits(&self, hidden: &Tensor) -> candle_core::Result<Tensor> {
        let logits = self.lm_head.forward(hidden)?;
        match logits.dtype() {
            DType::F64 => Ok(logits),
            _ => logits.to_dtype(DType::F32),
        }
    }

    /// The last row of each segment, as (segments, hidden).
    pub fn last_rows(hidden: &Tensor, segments: &[Segment]) -> candle_core::Result<Tensor> {
        let mut idx = Vec::with_capacity(segments.len());
        let mut end = 0u32;
        for s in segments {
            end += s.len as u32;
            idx.push(end - 1);
        }
        let idx = Tensor::new(idx.as_slice(), hidden.device())?;
        hidden.index_select(&idx, 0)
    }
}

/// Log-softmax over the last dimension, in f32 (differentiable).
pub fn log_softmax(logits: &Tensor) -> candle_core::Result<Tensor> {
    candle_nn::ops::log_softmax(logits, D::Minus1)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(rope_theta: f64, mrope_section: [usize; 3]) -> TextConfig {
        TextConfig {
            vocab_size: 8,
            hidden_size: 96,
            intermediate_size: 8,
            num_hidden_layers: 1,
            num_attention_heads: 4,
            num_key_value_heads: 2,
            hidden_act: Activation::Silu,
            max_position_embeddings: 64,
            rms_norm_eps: 1e-6,
            rope_theta,
            mrope_section,
        }
    }

    /// cos and sin of one token at (t, h, w).
    fn tables(cfg: &TextConfig, [t, h, w]: [u32; 3]) -> (Vec<f32>, Vec<f32>) {
        let pos = Positions([vec![t], vec![h], vec![w]]);
        let (cos, sin) = MRope::new(cfg)
            .cos_sin(&pos, &Device::Cpu, DType::F32)
            .unwrap();
        let row = |x: Tensor| x.squeeze(0).unwrap().to_vec1::<f32>().unwrap();
        (row(cos), row(sin))
    }

    /// Our tables for `cfg` at `pos` against the reference's `[cos, sin]`, within 1e-6.
    fn assert_tables(cfg: &TextConfig, pos: [u32; 3], want: [[f32; 12]; 2]) {
        let (cos, sin) = tables(cfg, pos);
        for (name, got, want) in [("cos", cos, want[0]), ("sin", sin, want[1])] {
            assert_eq!(got.len(), want.len(), "{name}");
            for (i, (g, w)) in got.iter().zip(want).enumerate() {
                assert!((g - w).abs() < 1e-6, "{name}[{i}] at {pos:?}: {g} vs {w}");
            }
        }
    }

    #[test]
    fn mrope_tables_match_the_reference_for_unequal_height_and_width_sections() {
        // HF Qwen2_5_VLRotaryEmbedding (head_dim 24, sections [4, 6, 2], theta 1e4) at
        // t=3, h=5, w=7: frequencies 0-3 rotate by t, 4-9 by h, 10-11 by w, the same in both
        // halves of the head (which is why the tables are head_dim / 2 wide).
        #[rustfmt::skip]
        let want = [
            [-0.9899925, 0.1773761, 0.7982993, 0.9553365, 0.9731902, 0.9942036, 0.9987503,
             0.9997307, 0.999942, 0.9999875, 0.9999948, 0.9999989],
            [0.14112, 0.9841431, 0.602261, 0.2955202, 0.2300017, 0.1075135, 0.04997917,
             0.02320587, 0.01077196, 0.004999979, 0.003249107, 0.001508103],
        ];
        assert_tables(&config(1e4, [4, 6, 2]), [3, 5, 7], want);
        // Swapping the height and width section sizes ([4, 2, 6]) must not pass.
        let (_, swapped) = tables(&config(1e4, [4, 2, 6]), [3, 5, 7]);
        assert!((swapped[6] - want[1][6]).abs() > 1e-3);
    }

    #[test]
    fn mrope_tables_match_the_reference_at_theta_1e6() {
        // As above with theta 1e6 at t=3, h=50, w=700.
        #[rustfmt::skip]
        let want = [
            [-0.9899925, 0.5827537, 0.9553365, 0.9955034, 0.8775826, 0.987526, 0.9987503,
             0.999875, 0.9999875, 0.9999987, 0.9999755, 0.9999976],
            [0.14112, 0.8126489, 0.2955202, 0.09472609, 0.4794255, 0.1574559, 0.04997917,
             0.01581073, 0.004999978, 0.001581138, 0.006999945, 0.002213592],
        ];
        assert_tables(&config(1e6, [4, 6, 2]), [3, 50, 700], want);
    }
}
