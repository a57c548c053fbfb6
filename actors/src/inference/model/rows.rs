//! `y = x · Wᵀ` for serving on the CPU, with `W` in its checkpoint layout (out, in).
//!
//! candle 0.11's CPU matmul (the gemm crate) packs its operands on every call and picks a
//! 16-row micro-kernel, which wastes most of its work on the few rows a decode step has: on
//! sega-tiny's LM head (4096 x 256) four rows took 5.7x as long as one, and sixteen rows ran at
//! ~20 GFLOP/s on a core that does ~90 (README, "Inference speed"). This kernel reads each
//! weight row once per block of rows and dots it against every row of the block, in registers
//! (a tile of two input rows by four weight rows, eight accumulators of eight lanes), with
//! AVX2/FMA where the CPU has it and plain loops elsewhere.
//!
//! Every output element is summed in the same order whatever the number of rows, the tile it
//! falls in or the thread that computes it, so a sequence's logits do not depend on what else
//! is in its batch. candle's matmul has that property too (tested below), but sums in another
//! order: a projection must take one or the other for every row it is ever given, never choose
//! by the row count of the call, or a decode row's result changes on the step a prompt joins
//! the batch. Serving gives the LM head, whose rows are the ones sampled from (one a sequence,
//! a few at a time), to this kernel at any row count, and the decoder's layers to candle's
//! matmul (`Proj::serve_with_kernel`).

use candle_core::{CpuStorage, CustomOp2, Layout, Shape, Tensor};
use rayon::prelude::*;

/// Lanes of one accumulator (an AVX register of f32).
const LANES: usize = 8;
/// Weight rows per tile.
const COLS: usize = 4;
/// Multiply-adds below which a product runs on the calling thread.
const PARALLEL_WORK: usize = 1 << 18;

/// Whether `x` (rows, in) against a (in, out) weight can take [`linear`]: f32 on the CPU. On
/// sega-tiny's LM head (4096 x 256) the kernel is 1.4-3.3x as fast as candle's matmul from 2 to
/// 16 rows and 0.8-0.9x from 64 on; on the smaller layers it is 0.7-1.6x
/// (`cargo run --profile bench -p sega-actors --example rows`).
pub fn suits(x: &Tensor, wt: &Tensor) -> bool {
    x.device().is_cpu()
        && x.dtype() == candle_core::DType::F32
        && wt.dtype() == candle_core::DType::F32
}

/// `x` (m, in) times `w`ᵀ, `w` (out, in): (m, out). Both f32 on the CPU; no backward (serving
/// only, [`super::Kernels::Fused`]).
pub fn linear(x: &Tensor, w: &Tensor) -> candle_core::Result<Tensor> {
    x.contiguous()?
        .apply_op2_no_bwd(&w.contiguous()?, &RowLinear)
}

struct RowLinear;

impl CustomOp2 for RowLinear {
    fn name(&self) -> &'static str {
        "row-linear"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(x), CpuStorage::F32(w)) = (xs, ws) else {
            candle_core::bail!("row-linear takes f32 on both sides");
        };
        let ((m, k), (n, wk)) = (xl.shape().dims2()?, wl.shape().dims2()?);
        if k != wk {
            candle_core::bail!("row-linear: input ({m}, {k}) against weight ({n}, {wk})");
        }
        let (Some((x0, x1)), Some((w0, w1))) = (xl.contiguous_offsets(), wl.contiguous_offsets())
        else {
            candle_core::bail!("row-linear takes contiguous operands");
        };
        let out = product(&x[x0..x1], &w[w0..w1], m, k, n);
        Ok((CpuStorage::F32(out), Shape::from((m, n))))
    }
}

/// (m, n) = x (m, k) · w (n, k)ᵀ, split by weight rows over rayon's threads when large.
pub fn product(x: &[f32], w: &[f32], m: usize, k: usize, n: usize) -> Vec<f32> {
    let threads = rayon::current_num_threads();
    if threads == 1 || m * n * k < PARALLEL_WORK || n < 2 * COLS * threads {
        let mut out = vec![0f32; m * n];
        block(x, w, m, k, 0..n, &mut out, n);
        return out;
    }
    let per = n.div_ceil(threads).div_ceil(COLS) * COLS;
    let parts: Vec<(usize, Vec<f32>)> = (0..n.div_ceil(per))
        .into_par_iter()
        .map(|c| {
            let cols = c * per..((c + 1) * per).min(n);
            let mut part = vec![0f32; m * cols.len()];
            let stride = cols.len();
            block(x, w, m, k, cols.clone(), &mut part, stride);
            (cols.start, part)
        })
        .collect();
    let mut out = vec![0f32; m * n];
    for (start, part) in parts {
        let width = part.len() / m.max(1);
        for (row, chunk) in part.chunks_exact(width).enumerate() {
            out[row * n + start..row * n + start + width].copy_from_slice(chunk);
        }
    }
    out
}

/// Output columns `cols` of every row into `out` (row stride `stride`, column `cols.start` at
/// offset 0).
fn block(
    x: &[f32],
    w: &[f32],
    m: usize,
    k: usize,
    cols: std::ops::Range<usize>,
    out: &mut [f32],
    stride: usize,
) {
    let row = |r: usize| &x[r * k..(r + 1) * k];
    let mut c = cols.start;
    while c < cols.end {
        let width = COLS.min(cols.end - c);
        let ws: [&[f32]; COLS] = std::array::from_fn(|j| {
            let at = c + j.min(width - 1);
            &w[at * k..(at + 1) * k]
        });
        let at = |r: usize| r * stride + (c - cols.start);
        let mut r = 0;
        while r + 1 < m {
            store(
                tile([row(r), row(r + 1)], ws),
                out,
                [at(r), at(r + 1)],
                width,
            );
            r += 2;
        }
        if r < m {
            store(tile([row(r)], ws), out, [at(r)], width);
        }
        c += width;
    }
}

/// Writes the first `width` sums of each tile row at its offset.
fn store<const R: usize>(sums: [[f32; COLS]; R], out: &mut [f32], at: [usize; R], width: usize) {
    for (sum, o) in sums.iter().zip(at) {
        out[o..o + width].copy_from_slice(&sum[..width]);
    }
}

/// Dot products of `R` input rows with [`COLS`] weight rows.
fn tile<const R: usize>(xs: [&[f32]; R], ws: [&[f32]; COLS]) -> [[f32; COLS]; R] {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features `tile_avx2` is compiled for.
        return unsafe { tile_avx2(xs, ws) };
    }
    tile_portable(xs, ws)
}

/// The portable tile: the same lane-wise order of additions as [`tile_avx2`] (eight partial
/// sums, then the same pairwise reduction), without fusing.
fn tile_portable<const R: usize>(xs: [&[f32]; R], ws: [&[f32]; COLS]) -> [[f32; COLS]; R] {
    let k = xs[0].len();
    let body = k / LANES * LANES;
    let mut out = [[0f32; COLS]; R];
    for (i, x) in xs.iter().enumerate() {
        for (j, w) in ws.iter().enumerate() {
            let mut acc = [0f32; LANES];
            for at in (0..body).step_by(LANES) {
                for l in 0..LANES {
                    acc[l] = x[at + l].mul_add(w[at + l], acc[l]);
                }
            }
            out[i][j] = reduce(acc) + tail(&x[body..], &w[body..]);
        }
    }
    out
}

/// The reduction [`hsum`] does: halves, then quarters, then the last pair.
fn reduce(a: [f32; LANES]) -> f32 {
    let h: [f32; 4] = std::array::from_fn(|i| a[i] + a[i + 4]);
    let q = [h[0] + h[2], h[1] + h[3]];
    q[0] + q[1]
}

/// The last `k % 8` products, in order.
fn tail(x: &[f32], w: &[f32]) -> f32 {
    x.iter().zip(w).fold(0f32, |s, (a, b)| a.mul_add(*b, s))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn tile_avx2<const R: usize>(xs: [&[f32]; R], ws: [&[f32]; COLS]) -> [[f32; COLS]; R] {
    use std::arch::x86_64::*;
    let k = xs[0].len();
    let body = k / LANES * LANES;
    let mut acc = [[_mm256_setzero_ps(); COLS]; R];
    let mut at = 0;
    while at < body {
        for (j, w) in ws.iter().enumerate() {
            // SAFETY: `at + 8 <= body <= k`, the length of every row.
            let w = unsafe { _mm256_loadu_ps(w.as_ptr().add(at)) };
            for (i, x) in xs.iter().enumerate() {
                // SAFETY: as above.
                let x = unsafe { _mm256_loadu_ps(x.as_ptr().add(at)) };
                acc[i][j] = _mm256_fmadd_ps(x, w, acc[i][j]);
            }
        }
        at += LANES;
    }
    let mut out = [[0f32; COLS]; R];
    for i in 0..R {
        for j in 0..COLS {
            out[i][j] = hsum(acc[i][j]) + tail(&xs[i][body..], &ws[j][body..]);
        }
    }
    out
}

/// The eight lanes' sum: halves, then quarters, then the last pair (as [`reduce`]).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn hsum(v: std::arch::x86_64::__m256) -> f32 {
    use std::arch::x86_64::*;
    let h = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
    let q = _mm_add_ps(h, _mm_movehl_ps(h, h));
    _mm_cvtss_f32(_mm_add_ss(q, _mm_shuffle_ps(q, q, 1)))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use candle_core::Device;

    /// `len` values in [-1, 1] spread by `seed` (shared with the decode attention's tests).
    pub(crate) fn data(len: usize, seed: u32) -> Vec<f32> {
        (0..len)
            .map(|i| {
                ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) % 2001) as f32 / 1000.0
                    - 1.0
            })
            .collect()
    }

    fn reference(x: &[f32], w: &[f32], m: usize, k: usize, n: usize) -> Vec<f64> {
        (0..m * n)
            .map(|o| {
                let (r, c) = (o / n, o % n);
                (0..k)
                    .map(|i| x[r * k + i] as f64 * w[c * k + i] as f64)
                    .sum()
            })
            .collect()
    }

    #[test]
    fn matches_a_plain_dot_product_on_awkward_shapes() {
        for (m, k, n) in [
            (1, 8, 4),
            (1, 3, 1),
            (2, 13, 5),
            (3, 256, 7),
            (7, 30, 9),
            (16, 64, 33),
        ] {
            let (x, w) = (data(m * k, 1), data(n * k, 2));
            let got = product(&x, &w, m, k, n);
            for (g, want) in got.iter().zip(reference(&x, &w, m, k, n)) {
                assert!(
                    (*g as f64 - want).abs() < 1e-4,
                    "({m},{k},{n}): {g} vs {want}"
                );
            }
        }
    }

    #[test]
    fn a_row_gives_the_same_bits_alone_in_a_batch_and_across_threads() {
        let (k, n) = (264, 600);
        let x = data(9 * k, 3);
        let w = data(n * k, 4);
        let all = product(&x, &w, 9, k, n);
        for r in 0..9 {
            let alone = product(&x[r * k..(r + 1) * k], &w, 1, k, n);
            assert_eq!(alone, all[r * n..(r + 1) * n], "row {r}");
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        assert_eq!(pool.install(|| product(&x, &w, 9, k, n)), all);
    }

    #[test]
    fn the_portable_tile_adds_in_the_same_order() {
        let k = 77;
        let x = data(2 * k, 5);
        let w = data(COLS * k, 6);
        let xs = [&x[..k], &x[k..]];
        let ws: [&[f32]; COLS] = std::array::from_fn(|j| &w[j * k..(j + 1) * k]);
        assert_eq!(tile(xs, ws), tile_portable(xs, ws));
    }

    #[test]
    fn the_op_agrees_with_candles_matmul_and_refuses_other_dtypes() {
        let d = Device::Cpu;
        let x = Tensor::new(data(5 * 40, 7), &d)
            .unwrap()
            .reshape((5, 40))
            .unwrap();
        let w = Tensor::new(data(12 * 40, 8), &d)
            .unwrap()
            .reshape((12, 40))
            .unwrap();
        let ours = linear(&x, &w).unwrap();
        let theirs = x.matmul(&w.t().unwrap()).unwrap();
        let diff = (ours - theirs).unwrap().abs().unwrap().max_all().unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() < 1e-5);
        let half = |t: &Tensor| t.to_dtype(candle_core::DType::F16).unwrap();
        let err = linear(&half(&x), &half(&w)).unwrap_err().to_string();
        assert!(err.contains("f32"), "{err}");
    }
}
