//! The Qwen2.5-VL vision tower: a linear patch embedding (the checkpoint's Conv3d with stride
//! equal to its kernel), blocks that attend within windows or over the whole image, 2D rotary
//! positions (height and width halves), and the 2x2 patch merger into the decoder's width.
//!
//! Patches arrive in the image processor's block-major order; the tower reorders them window by
//! window (so a window is a contiguous run), and restores the order after the merger.

use candle_core::{DType, Device, IndexOp, Module, Tensor};
use candle_nn::{linear, Activation, Linear, VarBuilder};

use super::config::VisionConfig;
use super::lora::Proj;
use super::{Kernels, RmsNorm};

/// An image's patch grid: temporal, height and width patches.
pub type Grid = [usize; 3];

struct VisionMlp {
    gate_proj: Proj,
    up_proj: Proj,
    down_proj: Proj,
    act: Activation,
}

impl VisionMlp {
    fn new(cfg: &VisionConfig, vb: VarBuilder) -> candle_core::Result<VisionMlp> {
        Ok(VisionMlp {
            gate_proj: Proj::new(
                cfg.hidden_size,
                cfg.intermediate_size,
                true,
                vb.pp("gate_proj"),
            )?,
            up_proj: Proj::new(
                cfg.hidden_size,
                cfg.intermediate_size,
                true,
                vb.pp("up_proj"),
            )?,
            down_proj: Proj::new(
                cfg.intermediate_size,
                cfg.hidden_size,
                true,
                vb.pp("down_proj"),
            )?,
            act: cfg.hidden_act,
        })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let gate = self.gate_proj.forward(x)?.apply(&self.act)?;
        self.down_proj.forward(&(gate * self.up_proj.forward(x)?)?)
    }
}

struct VisionAttention {
    qkv: Proj,
    proj: Proj,
    heads: usize,
    head_dim: usize,
}

impl VisionAttention {
    fn new(cfg: &VisionConfig, vb: VarBuilder) -> candle_core::Result<VisionAttention> {
        Ok(VisionAttention {
            qkv: Proj::new(cfg.hidden_size, cfg.hidden_size * 3, true, vb.pp("qkv"))?,
            proj: Proj::new(cfg.hidden_size, cfg.hidden_size, true, vb.pp("proj"))?,
            heads: cfg.num_heads,
            head_dim: cfg.head_dim(),
        })
    }

    /// `x` is (patches, hidden) in window order; `spans` are the (start, len) runs that attend
    /// to each other.
    fn forward(
        &self,
        x: &Tensor,
        spans: &[(usize, usize)],
        cos: &Tensor,
        sin: &Tensor,
        kernels: Kernels,
    ) -> candle_core::Result<Tensor> {
        let n = x.dim(0)?;
        // (n, 3, heads, hd) -> 3 x (1, heads, n, hd)
        let qkv = self
            .qkv
            .forward(x)?
            .reshape((n, 3, self.heads, self.head_dim))?;
        let part = |i: usize| -> candle_core::Result<Tensor> {
            qkv.i((.., i))?.transpose(0, 1)?.unsqueeze(0)?.contiguous()
        };
        let q = kernels.rope(&part(0)?, cos, sin)?;
        let k = kernels.rope(&part(1)?, cos, sin)?;
        let v = part(2)?;
        let scale = (self.head_dim as f64).powf(-0.5);
        let mut outs = Vec::with_capacity(spans.len());
        for &(start, len) in spans {
            let q = q.narrow(2, start, len)?;
            let k = k.narrow(2, start, len)?;
            let v = v.narrow(2, start, len)?;
            let scores = (q.matmul(&k.t()?)? * scale)?;
            outs.push(kernels.softmax(&scores)?.matmul(&v)?);
        }
        let out = Tensor::cat(&outs, 2)?; // (1, heads, n, hd)
        let out = out
            .squeeze(0)?
            .transpose(0, 1)?
            .reshape((n, self.heads * self.head_dim))?;
        self.proj.forward(&out)
    }
}

struct VisionBlock {
    norm1: RmsNorm,
    norm2: RmsNorm,
    attn: VisionAttention,
    mlp: VisionMlp,
}

impl VisionBlock {
    fn new(cfg: &VisionConfig, vb: VarBuilder) -> candle_core::Result<VisionBlock> {
        Ok(VisionBlock {
            norm1: RmsNorm::new(cfg.hidden_size, 1e-6, vb.pp("norm1"))?,
            norm2: RmsNorm::new(cfg.hidden_size, 1e-6, vb.pp("norm2"))?,
            attn: VisionAttention::new(cfg, vb.pp("attn"))?,
            mlp: VisionMlp::new(cfg, vb.pp("mlp"))?,
        })
    }

    fn forward(
        &self,
        x: &Tensor,
        spans: &[(usize, usize)],
        cos: &Tensor,
        sin: &Tensor,
        kernels: Kernels,
    ) -> candle_core::Result<Tensor> {
        let h = self.norm1.forward(x, kernels)?;
        let x = (x + self.attn.forward(&h, spans, cos, sin, kernels)?)?;
        let h = self.norm2.forward(&x, kernels)?;
        x.clone() + self.mlp.forward(&h)?
    }
}

struct PatchMerger {
    ln_q: RmsNorm,
    fc1: Linear,
    fc2: Linear,
    merged: usize,
}

impl PatchMerger {
    fn new(cfg: &VisionConfig, vb: VarBuilder) -> candle_core::Result<PatchMerger> {
        let merged = cfg.hidden_size * cfg.spatial_merge_size * cfg.spatial_merge_size;
        Ok(PatchMerger {
            ln_q: RmsNorm::new(cfg.hidden_size, 1e-6, vb.pp("ln_q"))?,
            fc1: linear(merged, merged, vb.pp("mlp.0"))?,
            fc2: linear(merged, cfg.out_hidden_size, vb.pp("mlp.2"))?,
            merged,
        })
    }

    fn forward(&self, x: &Tensor, kernels: Kernels) -> candle_core::Result<Tensor> {
        let x = self.ln_q.forward(x, kernels)?.reshape(((), self.merged))?;
        self.fc2.forward(&self.fc1.forward(&x)?.gelu_erf()?)
    }
}

/// The vision tower.
pub struct VisionModel {
    patch_embed: Tensor,
    blocks: Vec<VisionBlock>,
    merger: PatchMerger,
    cfg: VisionConfig,
    device: Device,
    dtype: DType,
}

impl VisionModel {
    pub fn new(cfg: &VisionConfig, vb: VarBuilder) -> candle_core::Result<VisionModel> {
        let w = vb.get(
            (
                cfg.hidden_size,
                cfg.in_channels,
                cfg.temporal_patch_size,
                cfg.patch_size,
                cfg.patch_size,
            ),
            "patch_embed.proj.weight",
        )?;
        // A Conv3d whose stride equals its kernel over one patch is a matmul with the kernel
        // flattened in the processor's (channel, time, row, column) order.
        let patch_embed = w.reshape((cfg.hidden_size, cfg.patch_dim()))?.t()?;
        let blocks = (0..cfg.depth)
            .map(|i| VisionBlock::new(cfg, vb.pp(format!("blocks.{i}"))))
            .collect::<candle_core::Result<_>>()?;
        Ok(VisionModel {
            patch_embed,
            blocks,
            merger: PatchMerger::new(cfg, vb.pp("merger"))?,
            cfg: cfg.clone(),
            device: vb.device().clone(),
            dtype: vb.dtype(),
        })
    }

    /// Every adaptable linear layer of the blocks.
    pub fn projs(&self) -> Vec<&Proj> {
        self.blocks
            .iter()
            .flat_map(|b| {
                [
                    &b.attn.qkv,
                    &b.attn.proj,
                    &b.mlp.gate_proj,
                    &b.mlp.up_proj,
                    &b.mlp.down_proj,
                ]
            })
            .collect()
    }

    pub fn projs_mut(&mut self) -> Vec<&mut Proj> {
        self.blocks
            .iter_mut()
            .flat_map(|b| {
                [
                    &mut b.attn.qkv,
                    &mut b.attn.proj,
                    &mut b.mlp.gate_proj,
                    &mut b.mlp.up_proj,
                    &mut b.mlp.down_proj,
                ]
            })
            .collect()
    }

    pub fn prepare_inference(&mut self) -> candle_core::Result<()> {
        for p in self.projs_mut() {
            p.prepare_inference()?;
        }
        Ok(())
    }

    /// Image tokens after merging, one row per merged 2x2 block, for all images in order:
    /// `pixels` is (patches, patch_dim) as the processor emits them for `grids`.
    pub fn forward(
        &self,
        pixels: &Tensor,
        grids: &[Grid],
        kernels: Kernels,
    ) -> candle_core::Result<Tensor> {
        let layout = WindowLayout::new(&self.cfg, grids);
        let n = pixels.dim(0)?;
        if n != layout.patches {
            candle_core::bail!(
                "{n} pixel rows for grids {grids:?} that need {}",
                layout.patches
            );
        }
        let unit = self.cfg.spatial_merge_size * self.cfg.spatial_merge_size;
        let order = Tensor::new(layout.window_index.as_slice(), &self.device)?;
        let to_windows = |t: &Tensor| -> candle_core::Result<Tensor> {
            let d = t.dim(1)?;
            t.reshape((n / unit, unit * d))?
                .index_select(&order, 0)?
                .reshape((n, d))
        };
        let x = pixels.to_dtype(self.dtype)?.matmul(&self.patch_embed)?;
        let mut x = to_windows(&x)?;
        let (cos, sin) = self.rotary(grids)?;
        let cos = to_windows(&cos)?.to_dtype(self.dtype)?;
        let sin = to_windows(&sin)?.to_dtype(self.dtype)?;
        for (i, block) in self.blocks.iter().enumerate() {
            let spans = if self.cfg.fullatt_block_indexes.contains(&i) {
                &layout.images
            } else {
                &layout.windows
            };
            x = block.forward(&x, spans, &cos, &sin, kernels)?;
        }
        let merged = self.merger.forward(&x, kernels)?;
        let back = Tensor::new(layout.inverse_index.as_slice(), &self.device)?;
        merged.index_select(&back, 0)
    }

    /// cos and sin, (patches, head_dim / 2): the first half rotates by the patch's row, the
    /// second by its column, in the processor's block-major patch order.
    fn rotary(&self, grids: &[Grid]) -> candle_core::Result<(Tensor, Tensor)> {
        let quarter = self.cfg.head_dim() / 4;
        let spatial = (self.cfg.head_dim() / 2) as f32;
        let inv_freq: Vec<f32> = (0..quarter)
            .map(|i| 1.0 / (self.cfg.rope_theta as f32).powf((2 * i) as f32 / spatial))
            .collect();
        let m = self.cfg.spatial_merge_size;
        let mut cos = Vec::new();
        let mut sin = Vec::new();
        for &[t, h, w] in grids {
            for _ in 0..t {
                for (row, col) in block_major(h, w, m) {
                    for pos in [row, col] {
                        for f in &inv_freq {
                            let angle = pos as f32 * f;
                            cos.push(angle.cos());
                            sin.push(angle.sin());
                        }
                    }
                }
            }
        }
        let rows = cos.len() / (2 * quarter);
        Ok((
            Tensor::from_vec(cos, (rows, 2 * quarter), &self.device)?,
            Tensor::from_vec(sin, (rows, 2 * quarter), &self.device)?,
        ))
    }
}

/// (row, column) of each patch in block-major order: the m x m patches of a merge block are
/// consecutive, blocks run row by row.
pub fn block_major(h: usize, w: usize, m: usize) -> impl Iterator<Item = (usize, usize)> {
    (0..h / m).flat_map(move |bh| {
        (0..w / m).flat_map(move |bw| {
            (0..m).flat_map(move |ih| (0..m).map(move |iw| (bh * m + ih, bw * m + iw)))
        })
    })
}

/// Where the windows are: the permutation of merge blocks into window order, and the patch
/// spans that attend together in windowed and in full blocks.
struct WindowLayout {
    patches: usize,
    window_index: Vec<u32>,
    inverse_index: Vec<u32>,
    windows: Vec<(usize, usize)>,
    images: Vec<(usize, usize)>,
}

impl WindowLayout {
    fn new(cfg: &VisionConfig, grids: &[Grid]) -> WindowLayout {
        let m = cfg.spatial_merge_size;
        let unit = m * m;
        let win = cfg.window_size / m / cfg.patch_size;
        let mut window_index = Vec::new();
        let mut windows = Vec::new();
        let mut images = Vec::new();
        let mut patch_start = 0;
        let mut block_offset = 0;
        for &[t, h, w] in grids {
            let (lh, lw) = (h / m, w / m);
            for ti in 0..t {
                for wy in 0..lh.div_ceil(win) {
                    for wx in 0..lw.div_ceil(win) {
                        let before = window_index.len();
                        for y in wy * win..((wy + 1) * win).min(lh) {
                            for x in wx * win..((wx + 1) * win).min(lw) {
                                window_index
                                    .push((block_offset + ti * lh * lw + y * lw + x) as u32);
                            }
                        }
                        let len = (window_index.len() - before) * unit;
                        windows.push((patch_start, len));
                        patch_start += len;
                    }
                }
            }
            block_offset += t * lh * lw;
        }
        // Full attention spans each frame of each image (HF's cu_seqlens), in window order:
        // a frame's blocks stay contiguous after the permutation.
        let mut start = 0;
        for &[t, h, w] in grids {
            for _ in 0..t {
                images.push((start, h * w));
                start += h * w;
            }
        }
        let mut inverse_index = vec![0u32; window_index.len()];
        for (pos, &block) in window_index.iter().enumerate() {
            inverse_index[block as usize] = pos as u32;
        }
        WindowLayout {
            patches: patch_start,
            window_index,
            inverse_index,
            windows,
            images,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> VisionConfig {
        VisionConfig {
            depth: 1,
            hidden_size: 8,
            intermediate_size: 8,
            num_heads: 2,
            in_channels: 3,
            patch_size: 14,
            spatial_merge_size: 2,
            temporal_patch_size: 2,
            window_size: 56,
            fullatt_block_indexes: vec![],
            out_hidden_size: 8,
            hidden_act: Activation::Silu,
            rope_theta: 10000.0,
            tokens_per_second: 2.0,
        }
    }

    #[test]
    fn window_layout_matches_the_reference_permutation() {
        // HF get_vision_window_index for grid (1, 8, 6), merge 2, window 56, patch 14:
        // merged grid 4x3, windows of 2x2 blocks, the right column padded.
        let l = WindowLayout::new(&config(), &[[1, 8, 6]]);
        assert_eq!(l.window_index, vec![0, 1, 3, 4, 2, 5, 6, 7, 9, 10, 8, 11]);
        assert_eq!(l.windows, vec![(0, 16), (16, 8), (24, 16), (40, 8)]);
        assert_eq!(l.images, vec![(0, 48)]);
        for (pos, &b) in l.window_index.iter().enumerate() {
            assert_eq!(l.inverse_index[b as usize] as usize, pos);
        }
    }

    #[test]
    fn window_layout_pads_both_axes_like_the_reference() {
        // HF get_vision_window_index for grid (1, 10, 6): merged 5x3, so the last window row
        // (one merged row) and the right window column (one merged column) are padded; the
        // -100 pads are dropped and cu_window_seqlens is [0, 16, 24, 40, 48, 56, 60].
        let l = WindowLayout::new(&config(), &[[1, 10, 6]]);
        assert_eq!(
            l.window_index,
            vec![0, 1, 3, 4, 2, 5, 6, 7, 9, 10, 8, 11, 12, 13, 14]
        );
        assert_eq!(
            l.windows,
            vec![(0, 16), (16, 8), (24, 16), (40, 8), (48, 8), (56, 4)]
        );
        assert_eq!(l.images, vec![(0, 60)]);
        for (pos, &b) in l.window_index.iter().enumerate() {
            assert_eq!(l.inverse_index[b as usize] as usize, pos);
        }
        // The tiny2 fixture's grid (merged 15x9): 8 x 5 windows, the last row and column
        // partial (HF: 40 windows, the fifth of 8 patches at 64, the corner of 4 at 536), every
        // block once.
        let l = WindowLayout::new(&config(), &[[1, 30, 18]]);
        assert_eq!(l.windows.len(), 40);
        assert_eq!(
            l.windows[4],
            (64, 8),
            "the end of the first window row: 2x1"
        );
        assert_eq!(l.windows[39], (536, 4), "the corner: 1x1");
        let mut seen = l.window_index.clone();
        seen.sort_unstable();
        assert_eq!(seen, (0..135).collect::<Vec<u32>>());
    }
}
