//! The Qwen2 decoder of Qwen2.5-VL with multimodal rotary positions (M-RoPE), over a packed
//! batch: the tokens of several sequences are concatenated into one (tokens, hidden) tensor, so
//! every linear layer runs once for the whole batch, and attention runs per sequence against
//! that sequence's own KV cache. One forward can hold prefills of different lengths and
//! single-token decode steps at once, which is what continuous batching needs.

use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::{embedding, Activation, Embedding, Linear, VarBuilder};

use super::config::TextConfig;
use super::lora::Proj;
use super::{Kernels, RmsNorm};

/// One sequence's keys and values, per layer: (kv_heads, tokens, head_dim).
#[derive(Clone, Debug, Default)]
pub struct KvCache {
    layers: Vec<Option<(Tensor, Tensor)>>,
    tokens: usize,
}

impl KvCache {
    pub fn new(layers: usize) -> KvCache {
        KvCache {
            layers: vec![None; layers],
            tokens: 0,
        }
    }

    /// Tokens already cached.
    pub fn len(&self) -> usize {
        self.tokens
    }

    pub fn is_empty(&self) -> bool {
        self.tokens == 0
    }

    fn append(
        &mut self,
        layer: usize,
        k: &Tensor,
        v: &Tensor,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let kv = match &self.layers[layer] {
            None => (k.clone(), v.clone()),
            Some((pk, pv)) => (Tensor::cat(&[pk, k], 1)?, Tensor::cat(&[pv, v], 1)?),
        };
        self.layers[layer] = Some(kv.clone());
        Ok(kv)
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

    fn forward(
        &self,
        x: &Tensor,
        segments: &[Segment],
        caches: &mut [&mut KvCache],
        layer: usize,
        kernels: Kernels,
    ) -> candle_core::Result<Tensor> {
        let q = self.q_proj.forward(x)?;
        let k = self.k_proj.forward(x)?;
        let v = self.v_proj.forward(x)?;
        let rep = self.heads / self.kv_heads;
        let scale = (self.head_dim as f64).powf(-0.5);
        let mut outs = Vec::with_capacity(segments.len());
        let mut start = 0;
        for (seg, cache) in segments.iter().zip(caches.iter_mut()) {
            let l = seg.len;
            // (l, heads*hd) -> (1, heads, l, hd)
            let heads = |t: &Tensor, n: usize| -> candle_core::Result<Tensor> {
                t.narrow(0, start, l)?
                    .reshape((l, n, self.head_dim))?
                    .transpose(0, 1)?
                    .unsqueeze(0)?
                    .contiguous()
            };
            let qs = kernels.rope(&heads(&q, self.heads)?, &seg.cos, &seg.sin)?;
            let ks = kernels.rope(&heads(&k, self.kv_heads)?, &seg.cos, &seg.sin)?;
            let vs = heads(&v, self.kv_heads)?;
            let past = cache.tokens;
            let (ks, vs) = cache.append(layer, &ks.squeeze(0)?, &vs.squeeze(0)?)?;
            let total = past + l;
            let repeat = |t: &Tensor| -> candle_core::Result<Tensor> {
                // (kv, total, hd) -> (1, heads, total, hd), each kv head serving `rep` heads.
                t.unsqueeze(1)?
                    .expand((self.kv_heads, rep, total, self.head_dim))?
                    .reshape((1, self.heads, total, self.head_dim))
            };
            let (ks, vs) = (repeat(&ks)?, repeat(&vs)?);
            let mut scores = (qs.matmul(&ks.t()?)? * scale)?;
            if l > 1 {
                scores =
                    scores.broadcast_add(&causal_mask(l, past, x.device(), scores.dtype())?)?;
            }
            let out = kernels.softmax(&scores)?.matmul(&vs)?; // (1, heads, l, hd)
            outs.push(
                out.squeeze(0)?
                    .transpose(0, 1)?
                    .reshape((l, self.heads * self.head_dim))?,
            );
            start += l;
        }
        let out = Tensor::cat(&outs, 0)?;
        self.o_proj.forward(&out)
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
        };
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
        let mut x = embeds.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            let h = layer.input_layernorm.forward(&x, kernels)?;
            x = (x + layer.self_attn.forward(&h, segments, caches, i, kernels)?)?;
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
