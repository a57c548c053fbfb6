//! The serving kernel for few rows (`inference::model::rows`) against candle's matmul on the
//! contiguous transposed weight, on sega-tiny's projection shapes, in one run:
//! `RAYON_NUM_THREADS=1 cargo run --profile bench -p sega-actors --example rows`.

use std::time::Instant;

use candle_core::{Device, Tensor};
use sega_actors::inference::model::rows;

/// Microseconds a call of `f` takes, over `iters` calls after one warm-up.
fn micros<F: FnMut() -> Tensor>(iters: usize, mut f: F) -> f64 {
    let _ = f();
    let t = Instant::now();
    for _ in 0..iters {
        std::hint::black_box(f());
    }
    t.elapsed().as_secs_f64() * 1e6 / iters as f64
}

fn main() -> candle_core::Result<()> {
    let d = Device::Cpu;
    println!("threads: {}", candle_core::utils::get_num_threads());
    for (name, n, k) in [
        ("lm_head", 4096, 256),
        ("gate/up", 768, 256),
        ("down", 256, 768),
        ("q/o", 256, 256),
    ] {
        let w = Tensor::randn(0f32, 1.0, (n, k), &d)?;
        let wt = w.t()?.contiguous()?;
        for m in [1usize, 2, 4, 8, 16, 64, 256] {
            let x = Tensor::randn(0f32, 1.0, (m, k), &d)?;
            let iters = 2000 / m.max(4);
            let gemm = micros(iters, || x.matmul(&wt).expect("matmul"));
            let ours = micros(iters, || rows::linear(&x, &w).expect("rows"));
            let gflops = 2.0 * (m * n * k) as f64 / ours / 1e3;
            println!(
                "{name:<8} ({n}x{k}) rows {m:>3}: gemm {gemm:>8.1} us, rows kernel {ours:>8.1} us \
                 ({:.2}x, {gflops:.1} GFLOP/s)",
                gemm / ours
            );
        }
    }
    Ok(())
}
