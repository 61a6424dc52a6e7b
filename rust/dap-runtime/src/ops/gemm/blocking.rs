//! The blocked driver of [`gemm`]: task split, k-blocks, operand packing per block, the
//! micro-kernel sweep and the epilogue on the last k-block.

use rayon::prelude::*;

use super::kernel::{kernel, KernelArgs, MR, NR};
use super::pack::{pack_lhs_rows, pack_rhs_rowmajor, pack_rhs_shared, pack_rhs_transposed, with_pack};
use super::{bf16, Epilogue, Lhs, Out, Rhs};
/// Depth of one k-block: a B micro-panel is KC x NR floats (32 KiB), L1-resident.
pub const KC: usize = 256;


/// Blocking in use: (k-block depth, column strips per B block). Defaults KC and 16
/// (a 512 KiB B block); `DAP_SGEMM_KC` / `DAP_SGEMM_NC` override them (tuning on other
/// machines), read once.
static BLOCKING: [std::sync::atomic::AtomicUsize; 2] = [std::sync::atomic::AtomicUsize::new(0), std::sync::atomic::AtomicUsize::new(0)];

fn tuned(i: usize, var: &str, default: usize) -> usize {
    use std::sync::atomic::Ordering::Relaxed;
    let v = BLOCKING[i].load(Relaxed);
    if v != 0 {
        return v;
    }
    let v = std::env::var(var).ok().and_then(|s| s.parse().ok()).filter(|&v: &usize| v > 0).unwrap_or(default);
    BLOCKING[i].store(v, Relaxed);
    v
}

pub(super) fn kc_target() -> usize {
    tuned(0, "DAP_SGEMM_KC", KC)
}

fn nc_target() -> usize {
    tuned(1, "DAP_SGEMM_NC", 16)
}

/// Overrides the blocking (kc, nc) for A/B timing in one process (`benches/ops.rs`);
/// 0 restores the defaults (read again from the environment).
#[doc(hidden)]
pub fn set_blocking(kc: usize, nc: usize) {
    BLOCKING[0].store(kc, std::sync::atomic::Ordering::Relaxed);
    BLOCKING[1].store(nc, std::sync::atomic::Ordering::Relaxed);
}

/// Below this many multiply-adds a product runs on the calling thread.
pub(super) const PARALLEL_MIN_MACS: usize = 1 << 20;


/// Strip `s` of an m-row operand: (first row, rows). m is split into `ceil(m / MR)` strips
/// of balanced height (64 = 11+11+11+11+10+10, not 5 x 12 + 4: a short strip streams B at
/// the same cost for a fraction of the FMAs).
#[inline]
pub(crate) fn strip_rows(m: usize, s: usize) -> (usize, usize) {
    let q = m.div_ceil(MR);
    let (base, rem) = (m / q, m % q);
    (s * base + s.min(rem), base + usize::from(s < rem))
}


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


/// Packs the B block of column strips q0..q1 at depth k0..k0+kc (fp32, [`NR`]-strips)
/// unless `rhs` is already packed: (pointer to strip q0, strip stride).
///
/// # Safety
/// As [`gemm`]; `bbuf` holds `(q1 - q0) * kc * NR` floats unless `rhs` is packed.
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn pack_b_block(rhs: Rhs, n: usize, k: usize, k0: usize, kc: usize, q0: usize, q1: usize, bbuf: &mut [f32]) -> (*const f32, usize) {
    let (c0, c1) = (q0 * NR, (q1 * NR).min(n));
    match rhs {
        Rhs::Packed(p) => (p.buf.as_slice().as_ptr().add((q0 * k + k0) * NR), k * NR),
        Rhs::RowMajor { data, ldb } => {
            for q in q0..q1 {
                let n0 = q * NR;
                let d = &mut bbuf[(q - q0) * kc * NR..(q - q0 + 1) * kc * NR];
                pack_rhs_rowmajor(data, ldb, k0, kc, n0, NR.min(n - n0), d);
            }
            (bbuf.as_ptr(), kc * NR)
        }
        Rhs::Transposed { data, ldb } => {
            for q in q0..q1 {
                let n0 = q * NR;
                let d = &mut bbuf[(q - q0) * kc * NR..(q - q0 + 1) * kc * NR];
                pack_rhs_transposed(data, ldb, n, k0, kc, n0, NR.min(n - n0), d);
            }
            (bbuf.as_ptr(), kc * NR)
        }
        Rhs::Packer(f) => {
            f(k0, kc, c0, c1 - c0, &mut bbuf[..(q1 - q0) * kc * NR]);
            (bbuf.as_ptr(), kc * NR)
        }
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