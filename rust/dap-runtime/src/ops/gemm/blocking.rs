//! The blocked driver of [`gemm()`]: task split, k-blocks, operand packing per block, the
//! micro-kernel sweep and the epilogue on the last k-block; its left operand [`Lhs`] (the
//! fp32 or bf16 packed weights, or a plain matrix), and `linear_into`, the dispatch of
//! every `x @ W^T` between the backends. The top of `ops::gemm`: it uses the other parts.

use rayon::prelude::*;

use super::kernel::{gemm_nt_small, kernel, KernelArgs, SMALL_M};
use super::pack::{pack_b_block, pack_lhs_rows, pack_rhs_shared, with_pack, LazyPacked, PackedLhs, Rhs};
use super::{bf16, cpu_avx512, kc_target, nc_target, strip_rows, Backend, Epilogue, Out, MR, NR};
use crate::error::{Error, Result};
use crate::ops::activation::Activation;

/// The left operand of [`gemm()`].
#[derive(Clone, Copy)]
pub enum Lhs<'a> {
    Packed(&'a PackedLhs),
    /// bf16 weights ([`bf16::PackedLhsBf16`]): the product runs on the bf16 kernels, B is
    /// rounded to bf16 as it is packed.
    PackedBf16(&'a bf16::PackedLhsBf16),
    /// Row-major (m, k) with row stride `lda`.
    RowMajor { data: &'a [f32], lda: usize },
}

/// Below this many multiply-adds a product runs on the calling thread.
pub(super) const PARALLEL_MIN_MACS: usize = 1 << 20;

/// Task blocking: (row strips per task, column strips per task).
fn blocking(ms: usize, ns: usize, parallel: bool) -> (usize, usize) {
    // A block of up to 32 strips (384 rows) stays in L2 next to the B block; columns in
    // blocks of 16 strips (512 columns, a 512 KiB B block at KC = 256).
    let mut mc = ms;
    let mut nc = ns.min(nc_target());
    if parallel {
        let threads = rayon::current_num_threads().max(1);
        let want = 4 * threads;
        let tasks = |mc: usize, nc: usize| ms.div_ceil(mc) * ns.div_ceil(nc);
        while tasks(mc, nc) < want {
            if nc > 4 {
                nc = nc.div_ceil(2);
            } else if mc > 4 {
                mc = mc.div_ceil(2);
            } else if nc > 1 {
                nc = nc.div_ceil(2);
            } else {
                break;
            }
        }
    }
    (mc, nc)
}

/// `C = epilogue(A @ B)` for A (m, k), B (k, n), C per `out`.
///
/// # Safety
/// Requires [`super::enabled`] (and a bf16 kernel, [`bf16::kernel`], for bf16 weights). `out` must be valid for writes (and reads when accumulating) of
/// every element (i < m, j < n) it maps to, exclusively for this call; `lhs`/`rhs` must
/// hold at least (m, k) / (k, n) elements with their strides; biases at least m / n.
#[allow(clippy::too_many_arguments)]
pub unsafe fn gemm(m: usize, n: usize, k: usize, lhs: Lhs, rhs: Rhs, out: Out, epi: &Epilogue, parallel: bool) {
    if m == 0 || n == 0 {
        return;
    }
    debug_assert!(out.plane == usize::MAX || out.plane.is_multiple_of(NR) || n <= out.plane);
    match lhs {
        Lhs::Packed(p) => debug_assert!(p.m == m && p.k == k),
        Lhs::PackedBf16(p) => debug_assert!(p.rows() == m && p.depth() == k),
        Lhs::RowMajor { .. } => {}
    }
    if let Rhs::Packed(p) = rhs {
        debug_assert!(p.n == n && p.k == k);
    }
    if k == 0 {
        for i in 0..m {
            for j in 0..n {
                let c = out.at(i, j);
                let mut v = if epi.accumulate { *c } else { 0.0 };
                v += epi.bias_rows.map_or(0.0, |b| b[i]) + epi.bias_cols.map_or(0.0, |b| b[j]);
                *c = epi.activation.apply(v);
            }
        }
        return;
    }
    let parallel = parallel && rayon::current_num_threads() > 1 && m * n * k >= PARALLEL_MIN_MACS;
    debug_assert!(epi.scale_rows.is_none() || (matches!(lhs, Lhs::PackedBf16(_)) && !epi.accumulate));
    // Row unit of a task: an MR strip (fp32) or a 32-row pair of AMX tiles (bf16).
    let unit = if matches!(lhs, Lhs::PackedBf16(_)) { bf16::ROWS } else { MR };
    let (ms, ns) = (m.div_ceil(unit), n.div_ceil(NR));
    let (mc, nc) = blocking(ms, ns, parallel);
    let (tm, tn) = (ms.div_ceil(mc), ns.div_ceil(nc));
    // Split over row blocks (few columns: a single pair's deep convs), every task would
    // pack the same columns: pack B once, in parallel, and share it.
    let shared;
    let rhs = if parallel && tm > 1 && !matches!(rhs, Rhs::Packed(_)) {
        shared = pack_rhs_shared(k, n, rhs);
        Rhs::Packed(&shared)
    } else {
        rhs
    };
    let task = |t: usize| {
        let (bi, bj) = (t / tn, t % tn);
        let (s0, s1) = (bi * mc, ((bi + 1) * mc).min(ms));
        let (q0, q1) = (bj * nc, ((bj + 1) * nc).min(ns));
        // SAFETY: forwarded from the caller; tasks own disjoint (row block, column block) tiles.
        unsafe {
            match lhs {
                Lhs::PackedBf16(p) => bf16::run_block(m, n, k, p, rhs, out, epi, s0, s1, q0, q1),
                _ => run_block(m, n, k, lhs, rhs, out, epi, s0, s1, q0, q1),
            }
        }
    };
    if parallel && tm * tn > 1 {
        // One stealable job per task: a worker preempted by another process (shared
        // machines) then holds up one task, not an unsplit half of the range.
        (0..tm * tn).into_par_iter().with_max_len(1).for_each(task);
    } else {
        (0..tm * tn).for_each(task);
    }
}


/// Row strips s0..s1, column strips q0..q1, all of k.
#[allow(clippy::too_many_arguments)]
unsafe fn run_block(m: usize, n: usize, k: usize, lhs: Lhs, rhs: Rhs, out: Out, epi: &Epilogue, s0: usize, s1: usize, q0: usize, q1: usize) {
    // Balanced k-blocks (294 = 147 + 147, not 256 + 38).
    let kc_max = k.div_ceil(k.div_ceil(kc_target()));
    let a_len = if matches!(lhs, Lhs::RowMajor { .. }) { (s1 - s0) * MR * kc_max } else { 0 };
    let b_len = if matches!(rhs, Rhs::Packed(_)) { 0 } else { (q1 - q0) * NR * kc_max };
    with_pack(a_len, b_len, |abuf, bbuf| {
        let mut k0 = 0;
        while k0 < k {
            let kc = kc_max.min(k - k0);
            // A strips: pointer to strip s (relative to s0) at depth k0, and the strip stride.
            let (a_base, a_stride) = match lhs {
                Lhs::Packed(p) => (p.buf.as_slice().as_ptr().add((s0 * k + k0) * MR), k * MR),
                Lhs::RowMajor { data, lda } => {
                    pack_lhs_rows(data, lda, m, s0, s1, k0, kc, abuf);
                    (abuf.as_ptr(), kc * MR)
                }
                Lhs::PackedBf16(_) => unreachable!("bf16 products run in bf16::run_block"),
            };
            let (b_base, b_stride) = pack_b_block(rhs, n, k, k0, kc, q0, q1, bbuf);
            let first = k0 == 0;
            let last = k0 + kc == k;
            for s in s0..s1 {
                let (i0, mr) = strip_rows(m, s);
                for q in q0..q1 {
                    let j0 = q * NR;
                    let nr = NR.min(n - j0);
                    let b = b_base.add((q - q0) * b_stride);
                    let args = KernelArgs {
                        kc,
                        a: a_base.add((s - s0) * a_stride),
                        b,
                        c: out.at(i0, j0),
                        ldc: out.ldc,
                        nr,
                        load_c: !first || epi.accumulate,
                        finish: last,
                        bias_rows: if last { epi.bias_rows.map_or(std::ptr::null(), |b| b.as_ptr().add(i0)) } else { std::ptr::null() },
                        bias_cols: if last { epi.bias_cols.map_or(std::ptr::null(), |b| b.as_ptr().add(j0)) } else { std::ptr::null() },
                        act: epi.activation,
                    };
                    kernel(mr, &args);
                }
            }
            k0 += kc;
        }
    });
}

/// `y (rows, out) = act(x (rows, inp) @ w^T + bias)` for torch's (out, inp) weight: the one
/// dispatch of every `x @ W^T` product (Linear, attention projections), on `backend` (the
/// op's, chosen when it was built). AVX-512: few rows
/// read `w` in place ([`gemm_nt_small`]), more rows use `w` packed (once, in `packed`, or
/// per call without it) with bias and activation in the kernel's epilogue; portable: the
/// `gemm` crate, bias seeded into `y`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn linear_into(backend: Backend, x: &[f32], w: &[f32], bias: Option<&[f32]>, act: Activation, rows: usize, inp: usize, out: usize, y: &mut [f32], packed: Option<&LazyPacked>) -> Result<()> {
    if x.len() != rows * inp || w.len() != out * inp || y.len() != rows * out || bias.is_some_and(|b| b.len() != out) {
        return Err(Error::shape("linear", format!("x {} ({rows}x{inp}), w {} ({out}x{inp}), y {}, bias {:?}", x.len(), w.len(), y.len(), bias.map(|b| b.len()))));
    }
    // An Avx512 backend was checked against the CPU when the op was built (with_backend
    // and process_backend only hand it out with AVX-512F); checked again, the unsafe
    // kernels below stay sound even for a caller that made one up.
    match if backend == Backend::Avx512 && cpu_avx512() { Backend::Avx512 } else { Backend::Portable } {
        Backend::Avx512 => {
            let epi = Epilogue { bias_cols: bias, activation: act, ..Default::default() };
            // SAFETY: the AVX-512 backend holds; the slices have the extents checked above.
            unsafe {
                if rows <= SMALL_M {
                    gemm_nt_small(rows, out, inp, x, w, bias, act, y, out);
                } else {
                    let rhs = match packed {
                        Some(p) => Rhs::Packed(p.get(w, out, inp)),
                        None => Rhs::Transposed { data: w, ldb: inp },
                    };
                    gemm(rows, out, inp, Lhs::RowMajor { data: x, lda: inp }, rhs, Out::matrix(y.as_mut_ptr(), out), &epi, true);
                }
            }
        }
        Backend::Portable => {
            // Seeding the output with the bias and accumulating saves a separate pass.
            let accumulate = match bias {
                Some(b) => {
                    y.chunks_exact_mut(out.max(1)).for_each(|r| r.copy_from_slice(b));
                    true
                }
                None => false,
            };
            crate::ops::matmul::matmul_into(x, w, y, rows, inp, out, crate::ops::RhsLayout::Transposed, accumulate)?;
            if act != Activation::Identity {
                act.apply_slice(y);
            }
        }
    }
    Ok(())
}
