//! Op timings, run by hand on a quiet machine (speed targets live in docs/BENCHMARKS.md,
//! not in tests):
//!
//! ```text
//! cargo bench -p dap-runtime --bench ops                 # everything
//! cargo bench -p dap-runtime --bench ops -- sgemm conv   # some groups
//! ```
//!
//! Groups: `winograd` (interleaved A/B of the fp32 conv algorithms on the layers they apply
//! to), `sgemm` (GFLOP/s of the fp32 kernel with packed / row-major B, the bf16 kernel,
//! the gemm crate), `conv` (the paper's FlowNetS layers and the inertial Conv1d layers,
//! fp32 and bf16, one pair and a batch of `DAP_B`, default 10), `blocking` (interleaved A/B
//! of (kc, nc) settings on the paper layers), `attention` (MultiheadAttention at the
//! shapes DAP-Pose runs: 10-51 long sequences, single queries). Every figure is the best of
//! several runs; the rayon pool has RAYON_NUM_THREADS threads.

use std::time::Instant;

use dap_runtime::ops::gemm::{self, bf16, Epilogue, Lhs, Out, PackedLhs, PackedRhs, Precision, Rhs};
use dap_runtime::ops::{matmul_into, Activation, AttnMask, Conv1d, Conv2d, Linear, MultiheadAttention, RhsLayout};
use dap_runtime::Tensor;

/// FlowNetS at 256 x 512: (cin, cout, k, stride, input h, input w).
const PAPER_LAYERS: [(usize, usize, usize, usize, usize, usize); 9] = [
    (6, 64, 7, 2, 256, 512),
    (64, 128, 5, 2, 128, 256),
    (128, 256, 5, 2, 64, 128),
    (256, 256, 3, 1, 32, 64),
    (256, 512, 3, 2, 32, 64),
    (512, 512, 3, 1, 16, 32),
    (512, 512, 3, 2, 16, 32),
    (512, 512, 3, 1, 8, 16),
    (512, 1024, 3, 2, 8, 16),
];

fn best(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::MAX, f64::min)
}

fn sgemm() {
    println!("## sgemm (GFLOP/s, best of 5)");
    for &(m, k, n) in &[(2048usize, 2048usize, 2048usize), (128, 1600, 8192), (512, 4608, 512), (1024, 4608, 32)] {
        let a: Vec<f32> = (0..m * k).map(|i| (i % 7) as f32 * 0.1).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.1).collect();
        let bt: Vec<f32> = (0..n * k).map(|i| b[(i % k) * n + i / k]).collect();
        let mut c = vec![0.0f32; m * n];
        let gf = |s: f64| 2.0 * (m * n * k) as f64 / s / 1e9;
        let crate_s = best(5, || matmul_into(&a, &b, &mut c, m, k, n, RhsLayout::RowMajor, false).unwrap_or(()));
        let mut line = format!("{m}x{k}x{n}: gemm crate {:.1}", gf(crate_s));
        if gemm::enabled() {
            let pa = PackedLhs::new(&a, m, k);
            let pb = PackedRhs::from_transposed(&bt, n, k);
            let epi = Epilogue::default();
            // SAFETY: the AVX-512 backend runs; a, b, c hold (m, k), (k, n), (m, n).
            let row = best(5, || unsafe { gemm::gemm(m, n, k, Lhs::Packed(&pa), Rhs::RowMajor { data: &b, ldb: n }, Out::matrix(c.as_mut_ptr(), n), &epi, true) });
            let packed = best(5, || unsafe { gemm::gemm(m, n, k, Lhs::Packed(&pa), Rhs::Packed(&pb), Out::matrix(c.as_mut_ptr(), n), &epi, true) });
            line += &format!(", fp32 kernel {:.1} (both packed {:.1})", gf(row), gf(packed));
            if let Some(kern) = bf16::kernel() {
                let pa16 = bf16::PackedLhsBf16::new(&a, m, k);
                // SAFETY: as above, with a bf16 kernel.
                let s = best(5, || unsafe { gemm::gemm(m, n, k, Lhs::PackedBf16(&pa16), Rhs::RowMajor { data: &b, ldb: n }, Out::matrix(c.as_mut_ptr(), n), &epi, true) });
                line += &format!(", bf16 {} {:.1}", kern.name(), gf(s));
            }
        }
        println!("{line}");
    }
}

fn pseudo(shape: &[usize], seed: usize) -> Tensor {
    Tensor::from_fn(shape, |i| (((i * 2654435761 + seed * 97) % 1000) as f32 / 500.0) - 1.0)
}

fn conv_layer(p: Precision, cin: usize, cout: usize, k: usize, s: usize) -> Conv2d {
    gemm::with_precision(p, || Conv2d::new(pseudo(&[cout, cin, k, k], 2), Some(vec![0.1; cout]), [s, s], [k / 2, k / 2]))
        .unwrap_or_else(|e| panic!("{e}"))
        .with_activation(Activation::LeakyRelu(0.1))
}

fn conv() {
    let b: usize = std::env::var("DAP_B").ok().and_then(|v| v.parse().ok()).unwrap_or(10);
    let precisions: Vec<Precision> = [Precision::Fp32, Precision::Bf16].into_iter().filter(|p| p.check().is_ok()).collect();
    for batch in [1, b] {
        println!("## conv, paper layers, batch {batch} (ms, best of 5; GFLOP/s)");
        let mut tot = vec![0.0; precisions.len()];
        for &(cin, cout, k, s, h, w) in &PAPER_LAYERS {
            let x = pseudo(&[batch, cin, h, w], 1);
            let mut line = format!("{cin:>4}->{cout:<4} k{k} s{s} {h}x{w}:");
            for (pi, &p) in precisions.iter().enumerate() {
                let c = conv_layer(p, cin, cout, k, s);
                let (ho, wo) = c.geom().output_hw(h, w).unwrap_or((0, 0));
                let t = best(5, || drop(c.forward(&x)));
                tot[pi] += t;
                let flops = 2.0 * (batch * cout * cin * k * k * ho * wo) as f64;
                line += &format!("  {} {:7.2} ms ({:5.0})", p.name(), t * 1e3, flops / t / 1e9);
            }
            println!("{line}");
        }
        let tl: Vec<String> = precisions.iter().zip(&tot).map(|(p, t)| format!("{} {:.1} ms", p.name(), t * 1e3)).collect();
        println!("total: {}", tl.join(", "));
    }
    println!("## conv1d, the inertial encoder's batch (510 windows of 11 samples)");
    for &(cin, cout) in &[(6, 64), (64, 128), (128, 256)] {
        let x = pseudo(&[510, cin, 11], 1);
        let c = Conv1d::new(pseudo(&[cout, cin, 3], 2), Some(vec![0.1; cout]), 1, 1).unwrap_or_else(|e| panic!("{e}"));
        let t = best(5, || drop(c.forward(&x)));
        println!("conv1d {cin}->{cout}: {:.2} ms", t * 1e3);
    }
}

/// Interleaved A/B of the fp32 conv algorithms on the paper layers they apply to: direct
/// (im2col packing + GEMM) vs Winograd F(2x2) / F(4x4), and F(4x4) at two V/M block sizes;
/// medians of 9 rounds, one pair and a batch of DAP_B.
fn winograd() {
    use dap_runtime::ops::winograd::{set_block_bytes, WinogradTile, BLOCK_BYTES};
    if !gemm::enabled() {
        println!("## winograd: skipped (no AVX-512 backend)");
        return;
    }
    let b: usize = std::env::var("DAP_B").ok().and_then(|v| v.parse().ok()).unwrap_or(10);
    let variants: [(&str, Option<WinogradTile>, usize); 4] =
        [("direct", None, 0), ("f2", Some(WinogradTile::F2), 0), ("f4", Some(WinogradTile::F4), 0), ("f4/6MiB", Some(WinogradTile::F4), 6 << 20)];
    for batch in [1, b] {
        println!("## winograd A/B, paper layers, batch {batch} (ms, median of 9 interleaved rounds): {:?} (default block {} MiB)", variants.map(|v| v.0), BLOCK_BYTES >> 20);
        for &(cin, cout, k, s, h, w) in PAPER_LAYERS.iter().filter(|l| (l.2 == 3 && l.3 == 1) || (l.2 == 5 && l.3 == 2)) {
            let x = pseudo(&[batch, cin, h, w], 1);
            let wt = pseudo(&[cout, cin, k, k], 2);
            let convs: Vec<Conv2d> = variants
                .iter()
                .map(|v| Conv2d::new_with_tile(wt.clone(), Some(vec![0.1; cout]), [s, s], [k / 2, k / 2], v.1).unwrap_or_else(|e| panic!("{e}")).with_activation(Activation::LeakyRelu(0.1)))
                .collect();
            let mut times = vec![Vec::new(); variants.len()];
            for round in 0..10 {
                for (i, c) in convs.iter().enumerate() {
                    set_block_bytes(variants[i].2);
                    let t = Instant::now();
                    drop(c.forward(&x));
                    if round > 0 {
                        times[i].push(t.elapsed().as_secs_f64());
                    }
                }
            }
            set_block_bytes(0);
            let med: Vec<String> = times
                .iter_mut()
                .map(|t| {
                    t.sort_by(f64::total_cmp);
                    format!("{:8.2}", t[t.len() / 2] * 1e3)
                })
                .collect();
            println!("{cin:>4}->{cout:<4} k{k} s{s} {h}x{w}: {}", med.join(" "));
        }
    }
}

fn blocking() {
    if !gemm::enabled() {
        println!("## blocking: skipped (no AVX-512 backend)");
        return;
    }
    let settings = [(256usize, 16usize), (512, 8), (384, 8), (192, 16)];
    println!("## blocking A/B, paper layers, one pair (ms, best of 6, interleaved): {settings:?}");
    let mut tot = vec![0.0f64; settings.len()];
    for &(cin, cout, k, s, h, w) in &PAPER_LAYERS {
        let x = pseudo(&[1, cin, h, w], 1);
        let c = conv_layer(Precision::Fp32, cin, cout, k, s);
        let mut bestv = vec![f64::MAX; settings.len()];
        for _ in 0..6 {
            for (i, &(kc, nc)) in settings.iter().enumerate() {
                gemm::set_blocking(kc, nc);
                let t = Instant::now();
                drop(c.forward(&x));
                bestv[i] = bestv[i].min(t.elapsed().as_secs_f64());
            }
        }
        let line: Vec<String> = bestv.iter().map(|b| format!("{:.2}", b * 1e3)).collect();
        println!("{cin}->{cout} k{k} s{s}: {}", line.join("  "));
        bestv.iter().enumerate().for_each(|(i, b)| tot[i] += b);
    }
    gemm::set_blocking(0, 0);
    println!("totals {:?} ms", tot.iter().map(|t| (t * 1e4).round() / 10.0).collect::<Vec<_>>());
}

fn attention() {
    println!("## attention (us per call, best of 50)");
    for &(e, h, lq, lk) in &[(128usize, 4usize, 10usize, 10usize), (512, 8, 10, 10), (128, 4, 1, 51), (512, 8, 1, 51), (128, 4, 16, 16), (128, 4, 51, 51), (256, 8, 64, 64)] {
        let out = Linear::new(pseudo(&[e, e], 3), Some(vec![0.0; e])).unwrap_or_else(|err| panic!("{err}"));
        let m = MultiheadAttention::new(pseudo(&[3 * e, e], 1), Some(vec![0.0; 3 * e]), out, h).unwrap_or_else(|err| panic!("{err}"));
        let q = pseudo(&[1, lq, e], 7);
        let kv = pseudo(&[1, lk, e], 8);
        let t = best(50, || drop(m.cross_attention(&q, &kv, AttnMask::None, None)));
        println!("E={e} H={h} Lq={lq} Lk={lk}: {:.1} us", t * 1e6);
    }
}

fn main() {
    // `cargo bench` passes `--bench`; anything else names groups.
    let groups: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with('-')).collect();
    let want = |g: &str| groups.is_empty() || groups.iter().any(|x| x == g);
    println!("cpu: {}; threads {}", bf16::cpu_summary(), rayon::current_num_threads());
    if want("sgemm") {
        sgemm();
    }
    if want("conv") {
        conv();
    }
    if want("winograd") {
        winograd();
    }
    if want("blocking") {
        blocking();
    }
    if want("attention") {
        attention();
    }
}
