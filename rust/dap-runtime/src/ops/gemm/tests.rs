//! Tests of the fp32 driver and packing (bf16: `bf16.rs`).

use super::pack::pack_rhs_rowmajor;
use super::*;
use crate::ops::activation::Activation;

fn naive(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> Vec<f32> {
    let mut c = vec![0.0f32; m * n];
    for i in 0..m {
        for j in 0..n {
            let mut s = 0.0f64;
            for p in 0..k {
                s += a[i * k + p] as f64 * b[p * n + j] as f64;
            }
            c[i * n + j] = s as f32;
        }
    }
    c
}

fn pseudo(len: usize, seed: usize) -> Vec<f32> {
    (0..len).map(|i| (((i * 2654435761 + seed * 97) % 1000) as f32 / 500.0) - 1.0).collect()
}

#[test]
fn all_operand_forms_match_naive() {
    // The CPU, not the process's backend: the driver is tested also under DAP_SGEMM=gemm.
    if !cpu_avx512() {
        crate::test_support::skip("ops::gemm::tests::all_operand_forms_match_naive", "no AVX-512F on this CPU (these are the AVX-512 kernels)");
        return;
    }
    let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap();
    for &(m, k, n) in &[(1, 1, 1), (5, 7, 3), (12, 256, 32), (13, 257, 33), (40, 600, 100), (70, 30, 1000), (200, 513, 70)] {
        let a = pseudo(m * k, 1);
        let b = pseudo(k * n, 2);
        let bt: Vec<f32> = (0..n * k).map(|i| b[(i % k) * n + i / k]).collect();
        let want = naive(&a, &b, m, k, n);
        let pa = PackedLhs::new(&a, m, k);
        let pb = PackedRhs::from_transposed(&bt, n, k);
        let packer = |k0: usize, kc: usize, n0: usize, nc: usize, dst: &mut [f32]| {
            for s in 0..nc.div_ceil(NR) {
                pack_rhs_rowmajor(&b, n, k0, kc, n0 + s * NR, NR.min(nc - s * NR), &mut dst[s * kc * NR..]);
            }
        };
        let lhss = [Lhs::Packed(&pa), Lhs::RowMajor { data: &a, lda: k }];
        let rhss = [Rhs::Packed(&pb), Rhs::RowMajor { data: &b, ldb: n }, Rhs::Transposed { data: &bt, ldb: k }, Rhs::Packer(&packer)];
        for lhs in lhss {
            for rhs in rhss {
                for par in [false, true] {
                    let mut c = vec![f32::NAN; m * n];
                    pool.install(|| unsafe { gemm(m, n, k, lhs, rhs, Out::matrix(c.as_mut_ptr(), n), &Epilogue::default(), par) });
                    let d = c.iter().zip(&want).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
                    assert!(d < 1e-3, "{m}x{k}x{n}: {d}");
                }
            }
        }
        // epilogue: accumulate + row bias + col bias + leaky relu
        let br = pseudo(m, 3);
        let bc = pseudo(n, 4);
        let c0 = pseudo(m * n, 5);
        let mut c = c0.clone();
        let epi = Epilogue { accumulate: true, bias_rows: Some(&br), bias_cols: Some(&bc), activation: Activation::LeakyRelu(0.1), ..Default::default() };
        unsafe { gemm(m, n, k, Lhs::Packed(&pa), Rhs::Packed(&pb), Out::matrix(c.as_mut_ptr(), n), &epi, true) };
        for i in 0..m {
            for j in 0..n {
                let v = want[i * n + j] + c0[i * n + j] + br[i] + bc[j];
                let v = if v < 0.0 { 0.1 * v } else { v };
                assert!((c[i * n + j] - v).abs() < 1e-3);
            }
        }
    }
}

#[test]
fn pack_run_matches_scalar() {
    let row: Vec<f32> = (0..37).map(|i| i as f32 + 1.0).collect();
    for stride in [1usize, 2] {
        for len in [1usize, 5, 16, 17, 31, 32] {
            for ix0 in -5isize..45 {
                let mut got = vec![f32::NAN; len];
                let shift = if len % 2 == 0 { -0.5 } else { 0.0 };
                pack_run(&mut got, &row, ix0, stride, shift);
                for (t, &g) in got.iter().enumerate() {
                    let ix = ix0 + (t * stride) as isize;
                    let want = if ix >= 0 && (ix as usize) < row.len() { row[ix as usize] + shift } else { 0.0 };
                    assert_eq!(g, want, "stride {stride} len {len} ix0 {ix0} t {t}");
                }
            }
        }
    }
}

#[test]
fn batched_planes() {
    // The CPU, not the process's backend: the driver is tested also under DAP_SGEMM=gemm.
    if !cpu_avx512() {
        crate::test_support::skip("ops::gemm::tests::batched_planes", "no AVX-512F on this CPU (these are the AVX-512 kernels)");
        return;
    }
    // 3 "images" of plane 64 (two strips each), C laid out (b, m, plane).
    let (m, k, plane, bn) = (20, 50, 64, 3);
    let n = plane * bn;
    let a = pseudo(m * k, 1);
    let b = pseudo(k * n, 2);
    let want = naive(&a, &b, m, k, n);
    let pa = PackedLhs::new(&a, m, k);
    let mut c = vec![0.0f32; bn * m * plane];
    let out = Out { ptr: c.as_mut_ptr(), ldc: plane, plane, batch_stride: m * plane };
    unsafe { gemm(m, n, k, Lhs::Packed(&pa), Rhs::RowMajor { data: &b, ldb: n }, out, &Epilogue::default(), true) };
    for bi in 0..bn {
        for i in 0..m {
            for p in 0..plane {
                let d = (c[(bi * m + i) * plane + p] - want[i * n + bi * plane + p]).abs();
                assert!(d < 1e-3);
            }
        }
    }
}

/// `x @ W^T + b` (the entry of every Linear and attention projection) on every backend this
/// CPU runs, the portable one always: rows on both sides of SMALL_M (AVX-512: the in-place
/// dot kernel and the packed driver), with and without a packed copy, bias and activation.
#[test]
fn linear_into_matches_naive_on_every_backend() {
    let backends = available_backends();
    assert_eq!(backends.first(), Some(&Backend::Portable), "the portable backend runs everywhere");
    assert_eq!(backends.contains(&Backend::Avx512), cpu_avx512());
    for backend in backends {
        for &(rows, inp, out) in &[(1, 1, 1), (1, 37, 5), (SMALL_M, 64, 33), (SMALL_M + 1, 64, 33), (40, 129, 70), (200, 300, 17)] {
            let x = pseudo(rows * inp, 1);
            let w = pseudo(out * inp, 2);
            let wt: Vec<f32> = (0..inp * out).map(|i| w[(i % out) * inp + i / out]).collect();
            let base = naive(&x, &wt, rows, inp, out);
            let bias = pseudo(out, 3);
            for (with_bias, act) in [(false, Activation::Identity), (true, Activation::Identity), (true, Activation::LeakyRelu(0.1))] {
                let want: Vec<f32> = base
                    .iter()
                    .enumerate()
                    .map(|(i, &v)| {
                        let v = if with_bias { v + bias[i % out] } else { v };
                        if act == Activation::Identity || v >= 0.0 { v } else { 0.1 * v }
                    })
                    .collect();
                let packed = LazyPacked::default();
                for lazy in [None, Some(&packed), Some(&packed)] {
                    let mut y = vec![f32::NAN; rows * out];
                    linear_into(backend, &x, &w, with_bias.then_some(&bias[..]), act, rows, inp, out, &mut y, lazy).unwrap();
                    let d = y.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
                    assert!(d < 1e-4, "{backend:?} {rows}x{inp}x{out} bias {with_bias} {act:?} packed {}: {d}", lazy.is_some());
                }
            }
        }
    }
}

/// `with_backend` sets what ops built inside it ask for, restores the previous setting
/// afterwards (also nested and on error), and refuses AVX-512 on a CPU without it.
#[test]
fn with_backend_is_scoped_and_checked() {
    let outer = backend();
    let got = with_backend(Backend::Portable, || {
        let inner = with_backend(Backend::Portable, || Ok(backend()))?;
        Ok((backend(), inner))
    });
    assert_eq!(got.ok(), Some((Backend::Portable, Backend::Portable)));
    assert_eq!(backend(), outer);
    let failed: Result<()> = with_backend(Backend::Portable, || Err(Error::invalid("test", "fails inside")));
    assert!(failed.is_err());
    assert_eq!(backend(), outer);
    match with_backend(Backend::Avx512, || Ok(backend())) {
        Ok(b) => assert!(cpu_avx512() && b == Backend::Avx512),
        Err(e) => assert!(!cpu_avx512() && e.to_string().contains("AVX-512F"), "{e}"),
    }
    assert_eq!(backend(), outer);
}
