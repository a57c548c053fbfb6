//! Attention for the decode rows of a serving step, read straight from each sequence's KV
//! cache storage: one pass over the batch instead of a dozen candle ops per sequence and layer.
//!
//! A decode row is one new token of a sequence that already holds its past in a preallocated
//! cache ([`super::text::KvCache`]). Done with candle ops, each row's attention took views of
//! its keys and values, a reshape and transposes, two small matmuls, a scale and a softmax: a
//! few microseconds of dispatch each, which at batch 16 cost more than the batch's
//! projections. Here every row and query head is a dot product over its cached keys, a
//! softmax and a weighted sum of its cached values, in plain loops the compiler vectorises
//! (eight partial sums: the memory index's `dot`), rows spread over rayon's threads.
//!
//! Every decode row of every schedule takes this path (prompt rows take the candle ops, with
//! their causal mask), and a row's result depends only on its own query and cache, so a
//! sequence decodes the same bits alone or in any batch.

use candle_core::{CpuStorage, Layout, Storage, Tensor};
use rayon::prelude::*;

use crate::memory::index::dot;

/// Rows below which the batch runs on the calling thread.
const PARALLEL_ROWS: usize = 4;

/// The shape of the attention: query heads, kv heads (each serves `heads / kv_heads` query
/// heads), head dimension.
#[derive(Clone, Copy, Debug)]
pub struct Heads {
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
}

/// Decode attention of `q`, (rows, heads * head_dim) or (rows, heads, head_dim), against each
/// row's cached keys and values, (tokens, kv_heads, head_dim) contiguous views. Returns the
/// output as (rows, heads * head_dim) values, or `None` when an operand is not f32 on the CPU
/// (the caller then runs the candle ops).
pub fn attend(
    q: &Tensor,
    kv: &[(Tensor, Tensor)],
    h: Heads,
) -> candle_core::Result<Option<Vec<f32>>> {
    let width = h.heads * h.head_dim;
    let q_storage = q.storage_and_layout();
    let Some(q) = f32s(&q_storage.0, q_storage.1)? else {
        return Ok(None);
    };
    if q.len() != kv.len() * width {
        candle_core::bail!(
            "decode attention: {} query values for {} rows",
            q.len(),
            kv.len()
        );
    }
    // Read in place: the caches are held for reading only while the step's rows are computed.
    let guards: Vec<_> = kv
        .iter()
        .map(|(k, v)| (k.storage_and_layout(), v.storage_and_layout()))
        .collect();
    let mut caches = Vec::with_capacity(kv.len());
    for ((ks, kl), (vs, vl)) in &guards {
        let (Some(k), Some(v)) = (f32s(ks, kl)?, f32s(vs, vl)?) else {
            return Ok(None);
        };
        if k.len() != v.len() || k.len() % (h.kv_heads * h.head_dim) != 0 {
            candle_core::bail!("decode attention: keys and values of unequal or ragged length");
        }
        caches.push((k, v));
    }
    let mut out = vec![0f32; q.len()];
    let row = |(i, o): (usize, &mut [f32])| {
        let (k, v) = caches[i];
        attend_row(&q[i * width..(i + 1) * width], k, v, h, o);
    };
    if kv.len() < PARALLEL_ROWS || rayon::current_num_threads() == 1 {
        out.chunks_mut(width).enumerate().for_each(row);
    } else {
        out.par_chunks_mut(width).enumerate().for_each(row);
    }
    Ok(Some(out))
}

/// A contiguous f32 tensor's values on the CPU, in place, or `None` for any other dtype or
/// device.
fn f32s<'a>(storage: &'a Storage, layout: &Layout) -> candle_core::Result<Option<&'a [f32]>> {
    let Storage::Cpu(CpuStorage::F32(all)) = storage else {
        return Ok(None);
    };
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(Some(&all[start..end])),
        None => candle_core::bail!("decode attention takes contiguous operands"),
    }
}

/// One row: every query head against its kv head's cached keys, softmax, weighted values.
fn attend_row(q: &[f32], k: &[f32], v: &[f32], h: Heads, out: &mut [f32]) {
    let (hd, rep) = (h.head_dim, h.heads / h.kv_heads);
    let stride = h.kv_heads * hd;
    let tokens = k.len() / stride;
    let scale = (hd as f32).powf(-0.5);
    let mut scores = vec![0f32; tokens];
    for head in 0..h.heads {
        let g = head / rep;
        let qh = &q[head * hd..(head + 1) * hd];
        for (t, s) in scores.iter_mut().enumerate() {
            *s = dot(qh, &k[t * stride + g * hd..t * stride + (g + 1) * hd]) * scale;
        }
        let max = scores.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut sum = 0f32;
        for s in scores.iter_mut() {
            *s = (*s - max).exp();
            sum += *s;
        }
        let o = &mut out[head * hd..(head + 1) * hd];
        o.fill(0.0);
        for (t, &p) in scores.iter().enumerate() {
            let vt = &v[t * stride + g * hd..t * stride + (g + 1) * hd];
            for (a, b) in o.iter_mut().zip(vt) {
                *a += p * b;
            }
        }
        let inv = 1.0 / sum;
        o.iter_mut().for_each(|a| *a *= inv);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::inference::model::rows::tests::data;
    use candle_core::{Device, D};

    /// The candle ops the serving path ran before: per head, softmax(q kᵀ / √d) v.
    fn reference(q: &Tensor, k: &Tensor, v: &Tensor, h: Heads) -> Vec<f32> {
        let rep = h.heads / h.kv_heads;
        let q = q.reshape((h.heads, 1, h.head_dim)).unwrap();
        let k = k.transpose(0, 1).unwrap().repeat_interleave(rep);
        let v = v.transpose(0, 1).unwrap().repeat_interleave(rep);
        let s = (q.matmul(&k.t().unwrap()).unwrap() * (h.head_dim as f64).powf(-0.5)).unwrap();
        let p = candle_nn::ops::softmax(&s, D::Minus1).unwrap();
        p.matmul(&v)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    }

    trait RepeatInterleave {
        fn repeat_interleave(&self, n: usize) -> Tensor;
    }

    impl RepeatInterleave for Tensor {
        fn repeat_interleave(&self, n: usize) -> Tensor {
            let (g, t, d) = self.dims3().unwrap();
            self.unsqueeze(1)
                .unwrap()
                .broadcast_as((g, n, t, d))
                .unwrap()
                .reshape((g * n, t, d))
                .unwrap()
        }
    }

    #[test]
    fn matches_the_candle_ops_and_gives_a_row_the_same_bits_in_any_batch() {
        let d = Device::Cpu;
        let h = Heads {
            heads: 8,
            kv_heads: 4,
            head_dim: 32,
        };
        let width = h.heads * h.head_dim;
        let lens = [1usize, 7, 64, 129, 3, 40];
        let kv: Vec<(Tensor, Tensor)> = lens
            .iter()
            .enumerate()
            .map(|(i, &n)| {
                let shape = (n, h.kv_heads, h.head_dim);
                let k =
                    Tensor::from_vec(data(n * h.kv_heads * h.head_dim, 2 * i as u32), shape, &d);
                let v = Tensor::from_vec(
                    data(n * h.kv_heads * h.head_dim, 2 * i as u32 + 1),
                    shape,
                    &d,
                );
                (k.unwrap(), v.unwrap())
            })
            .collect();
        let q = Tensor::from_vec(data(lens.len() * width, 99), (lens.len(), width), &d).unwrap();
        let all = attend(&q, &kv, h).unwrap().unwrap();
        for (i, (k, v)) in kv.iter().enumerate() {
            let qi = q.narrow(0, i, 1).unwrap();
            let want = reference(&qi, k, v, h);
            for (a, b) in all[i * width..(i + 1) * width].iter().zip(&want) {
                assert!((a - b).abs() < 1e-5, "row {i}: {a} vs {b}");
            }
            let alone = attend(&qi, std::slice::from_ref(&kv[i]), h)
                .unwrap()
                .unwrap();
            assert_eq!(alone, all[i * width..(i + 1) * width], "row {i} alone");
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        assert_eq!(pool.install(|| attend(&q, &kv, h).unwrap().unwrap()), all);
    }

    #[test]
    fn other_dtypes_fall_back_and_a_wrong_shape_is_an_error() {
        let d = Device::Cpu;
        let h = Heads {
            heads: 2,
            kv_heads: 1,
            head_dim: 4,
        };
        let k = Tensor::zeros((3, 1, 4), candle_core::DType::F32, &d).unwrap();
        let q = Tensor::zeros((1, 8), candle_core::DType::F32, &d).unwrap();
        let half = q.to_dtype(candle_core::DType::F16).unwrap();
        assert!(attend(&half, &[(k.clone(), k.clone())], h)
            .unwrap()
            .is_none());
        let two = [(k.clone(), k.clone()), (k.clone(), k)];
        let err = attend(&q, &two, h).unwrap_err().to_string();
        assert!(err.contains("query values"), "{err}");
    }
}
