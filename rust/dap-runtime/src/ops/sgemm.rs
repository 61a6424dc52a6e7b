//! AVX-512 single-precision GEMM on stable Rust (`std::arch` AVX-512 intrinsics are stable
//! since 1.89; the `gemm` crate only enables its AVX-512 kernels with its `nightly` feature,
//! so on stable it runs its AVX2/FMA kernels at about half the machine's fp32 peak).
//!
//! `C (m, n) = A (m, k) @ B (k, n)`, all row-major, in the GotoBLAS layout:
//!
//! - A is packed in strips of [`MR`] rows, `[strip][k][MR]` ([`PackedLhs`]): conv weights
//!   are packed once at load, other left operands per call.
//! - B is packed in strips of [`NR`] columns, `[strip][k][NR]`, by a packer per (k-block,
//!   column block); a conv packs its im2col columns straight into that layout (no separate
//!   column matrix), `Linear` weights are packed once on first use ([`PackedRhs`]).
//! - the micro-kernel keeps an MR x NR = 12 x 32 tile of C in 24 zmm registers; per k it
//!   loads 2 vectors of B and broadcasts 12 values of A (24 FMAs). The last k-block applies
//!   the epilogue (bias per row or per column, activation) before the one store of C.
//! - work is split into tasks of (row block, column block), run on rayon; each task packs
//!   its own B block (KC x NC, in L2) and sweeps its rows over every NR strip (in L1).
//!
//! [`enabled`] says whether this path runs (x86-64 with AVX-512F, and `DAP_SGEMM` not set to
//! `gemm`, which forces the `gemm` crate path for A/B comparisons). Callers fall back to the
//! `gemm` crate otherwise.

use std::cell::RefCell;
use std::sync::OnceLock;

use rayon::prelude::*;

use crate::ops::activation::Activation;

/// Rows of the C tile (broadcast operand A).
pub const MR: usize = 12;
/// Columns of the C tile (two 16-lane vectors of B).
pub const NR: usize = 32;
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

fn kc_target() -> usize {
    tuned(0, "DAP_SGEMM_KC", KC)
}

fn nc_target() -> usize {
    tuned(1, "DAP_SGEMM_NC", 16)
}

#[cfg(test)]
pub(crate) fn set_blocking(kc: usize, nc: usize) {
    BLOCKING[0].store(kc, std::sync::atomic::Ordering::Relaxed);
    BLOCKING[1].store(nc, std::sync::atomic::Ordering::Relaxed);
}

/// Below this many multiply-adds a product runs on the calling thread.
const PARALLEL_MIN_MACS: usize = 1 << 20;

/// Whether the AVX-512 path is used (decided once per process).
pub fn enabled() -> bool {
    static ON: OnceLock<bool> = OnceLock::new();
    *ON.get_or_init(|| {
        let forced_off = std::env::var("DAP_SGEMM").map(|v| v.eq_ignore_ascii_case("gemm")).unwrap_or(false);
        !forced_off && detect()
    })
}

#[cfg(target_arch = "x86_64")]
fn detect() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
}

#[cfg(not(target_arch = "x86_64"))]
fn detect() -> bool {
    false
}

/// A 64-byte aligned f32 buffer (vector loads never split cache lines).
#[derive(Clone, Default)]
pub(crate) struct AlignedBuf {
    v: Vec<f32>,
    off: usize,
    len: usize,
}

impl AlignedBuf {
    fn with_len(len: usize) -> Self {
        let mut b = Self::default();
        b.resize(len);
        b
    }

    /// At least `len` floats (contents unspecified after growth).
    fn resize(&mut self, len: usize) {
        if self.v.len() < len + 16 {
            self.v = vec![0.0; len + 16];
            self.off = (64 - (self.v.as_ptr() as usize % 64)) % 64 / 4;
        }
        self.len = len;
    }

    fn as_mut_slice(&mut self) -> &mut [f32] {
        &mut self.v[self.off..self.off + self.len]
    }

    fn as_slice(&self) -> &[f32] {
        &self.v[self.off..self.off + self.len]
    }
}

/// Strip `s` of an m-row operand: (first row, rows). m is split into `ceil(m / MR)` strips
/// of balanced height (64 = 11+11+11+11+10+10, not 5 x 12 + 4: a short strip streams B at
/// the same cost for a fraction of the FMAs).
#[inline]
fn strip_rows(m: usize, s: usize) -> (usize, usize) {
    let q = m.div_ceil(MR);
    let (base, rem) = (m / q, m % q);
    (s * base + s.min(rem), base + usize::from(s < rem))
}

/// A left operand (m, k) packed in strips (see `strip_rows`) of at most [`MR`] rows: row
/// i of strip s, depth kk at `(s*k + kk)*MR + i`, zero-padded to MR rows. Conv weights
/// (cout, cin*kh*kw) are packed once at load.
#[derive(Clone)]
pub struct PackedLhs {
    buf: AlignedBuf,
    m: usize,
    k: usize,
}

impl std::fmt::Debug for PackedLhs {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "PackedLhs({}x{})", self.m, self.k)
    }
}

impl PackedLhs {
    /// Packs row-major `a` (m, k).
    pub fn new(a: &[f32], m: usize, k: usize) -> Self {
        assert_eq!(a.len(), m * k, "PackedLhs: {} elements for {m}x{k}", a.len());
        let strips = m.div_ceil(MR);
        let mut buf = AlignedBuf::with_len(strips * k * MR);
        pack_lhs_rows(a, k, m, 0, strips, 0, k, buf.as_mut_slice());
        Self { buf, m, k }
    }

    pub fn rows(&self) -> usize {
        self.m
    }
    pub fn depth(&self) -> usize {
        self.k
    }
}

/// A right operand (k, n) packed in strips of [`NR`] columns: element (kk, s*NR + j) at
/// `(s*k + kk)*NR + j`, zero columns past `n`. `Linear` packs its (out, in) weight as
/// (k = in, n = out).
#[derive(Clone)]
pub struct PackedRhs {
    buf: AlignedBuf,
    k: usize,
    n: usize,
}

impl std::fmt::Debug for PackedRhs {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "PackedRhs({}x{})", self.k, self.n)
    }
}

impl PackedRhs {
    /// Packs `w` (n, k) row-major used transposed, i.e. B = w^T (torch's Linear weight).
    pub fn from_transposed(w: &[f32], n: usize, k: usize) -> Self {
        assert_eq!(w.len(), n * k, "PackedRhs: {} elements for {n}x{k}", w.len());
        let strips = n.div_ceil(NR);
        let mut buf = AlignedBuf::with_len(strips * k * NR);
        let dst = buf.as_mut_slice();
        for s in 0..strips {
            pack_rhs_transposed(w, k, n, 0, k, s * NR, NR.min(n - s * NR), &mut dst[s * k * NR..(s + 1) * k * NR]);
        }
        Self { buf, k, n }
    }

    pub fn depth(&self) -> usize {
        self.k
    }
    pub fn cols(&self) -> usize {
        self.n
    }
}

/// Fills packed A strips `s0..s1` of an m-row operand, depth `k0..k0+kc`, from row-major
/// `a` with row stride `lda`: row i of strip s at `dst[((s - s0)*kc + kk)*MR + i]`.
#[allow(clippy::too_many_arguments)]
fn pack_lhs_rows(a: &[f32], lda: usize, m: usize, s0: usize, s1: usize, k0: usize, kc: usize, dst: &mut [f32]) {
    for s in s0..s1 {
        let d = &mut dst[(s - s0) * kc * MR..(s - s0 + 1) * kc * MR];
        let (r0, rows) = strip_rows(m, s);
        if rows < MR {
            d.fill(0.0);
        }
        for i in 0..rows {
            let src = &a[(r0 + i) * lda + k0..][..kc];
            for (kk, &v) in src.iter().enumerate() {
                d[kk * MR + i] = v;
            }
        }
    }
}

/// One B strip from `w` (n, k) row-major read transposed: columns `n0..n0+cnt` (cnt <= NR),
/// depth `k0..k0+kc`, into `dst[kk*NR + j]` (zero for j >= cnt).
#[allow(clippy::too_many_arguments)]
fn pack_rhs_transposed(w: &[f32], ldw: usize, _n: usize, k0: usize, kc: usize, n0: usize, cnt: usize, dst: &mut [f32]) {
    if cnt < NR {
        dst[..kc * NR].fill(0.0);
    }
    for j in 0..cnt {
        let src = &w[(n0 + j) * ldw + k0..][..kc];
        for (kk, &v) in src.iter().enumerate() {
            dst[kk * NR + j] = v;
        }
    }
}

/// One B strip from row-major `b` (k, n) with row stride `ldb`.
fn pack_rhs_rowmajor(b: &[f32], ldb: usize, k0: usize, kc: usize, n0: usize, cnt: usize, dst: &mut [f32]) {
    for kk in 0..kc {
        let d = &mut dst[kk * NR..(kk + 1) * NR];
        d[..cnt].copy_from_slice(&b[(k0 + kk) * ldb + n0..][..cnt]);
        d[cnt..].fill(0.0);
    }
}

/// A B packer: `(k0, kc, n0, nc, dst)` fills `ceil(nc / NR)` strips `dst[(s*kc + kk)*NR + j]`
/// = B(k0 + kk, n0 + s*NR + j), zero for columns >= n0 + nc.
pub type RhsPacker<'a> = dyn Fn(usize, usize, usize, usize, &mut [f32]) + Sync + 'a;

/// The left operand of [`gemm`].
#[derive(Clone, Copy)]
pub enum Lhs<'a> {
    Packed(&'a PackedLhs),
    /// Row-major (m, k) with row stride `lda`.
    RowMajor { data: &'a [f32], lda: usize },
}

/// The right operand of [`gemm`].
#[derive(Clone, Copy)]
pub enum Rhs<'a> {
    Packed(&'a PackedRhs),
    /// Row-major (k, n) with row stride `ldb`.
    RowMajor { data: &'a [f32], ldb: usize },
    /// (n, k) row-major with row stride `ldb`, used transposed.
    Transposed { data: &'a [f32], ldb: usize },
    /// Columns produced on demand (a conv's im2col), see [`RhsPacker`].
    Packer(&'a RhsPacker<'a>),
}

/// Where C lives: element (i, j) at `ptr + (j / plane) * batch_stride + i * ldc + j % plane`.
/// `plane = usize::MAX` is a plain (m, n) matrix with row stride `ldc`; a conv over a batch
/// uses plane = ho*wo, ldc = plane, batch_stride = cout*plane (columns of all images in
/// one product). An NR strip must not cross a plane: `plane % NR == 0` or n <= plane.
#[derive(Clone, Copy)]
pub struct Out {
    pub ptr: *mut f32,
    pub ldc: usize,
    pub plane: usize,
    pub batch_stride: usize,
}

impl Out {
    pub fn matrix(ptr: *mut f32, ldc: usize) -> Self {
        Self { ptr, ldc, plane: usize::MAX, batch_stride: 0 }
    }

    #[inline]
    fn at(&self, i: usize, j: usize) -> *mut f32 {
        let (b, p) = if self.plane == usize::MAX { (0, j) } else { (j / self.plane, j % self.plane) };
        self.ptr.wrapping_add(b * self.batch_stride + i * self.ldc + p)
    }
}

// SAFETY: tasks write disjoint C tiles; the caller guarantees the pointee outlives the call.
unsafe impl Send for Out {}
unsafe impl Sync for Out {}

/// What happens to C besides the product.
#[derive(Clone, Copy, Debug)]
pub struct Epilogue<'a> {
    /// `C = A B + C` instead of `C = A B`.
    pub accumulate: bool,
    /// Added to every element of row i (conv bias, per output channel).
    pub bias_rows: Option<&'a [f32]>,
    /// Added to every element of column j (Linear bias, per output feature).
    pub bias_cols: Option<&'a [f32]>,
    pub activation: Activation,
}

impl Default for Epilogue<'_> {
    fn default() -> Self {
        Self { accumulate: false, bias_rows: None, bias_cols: None, activation: Activation::Identity }
    }
}

thread_local! {
    /// Per-thread packing buffers (A block, B block); they only grow.
    static PACK: RefCell<(AlignedBuf, AlignedBuf)> = RefCell::new(Default::default());
}

fn with_pack<R>(a_len: usize, b_len: usize, f: impl FnOnce(&mut [f32], &mut [f32]) -> R) -> R {
    let mut f = Some(f);
    let mut run = |bufs: &mut (AlignedBuf, AlignedBuf)| {
        bufs.0.resize(a_len);
        bufs.1.resize(b_len);
        let (a, b) = (&mut bufs.0, &mut bufs.1);
        (f.take().expect("called once"))(a.as_mut_slice(), b.as_mut_slice())
    };
    PACK.with(|cell| match cell.try_borrow_mut() {
        Ok(mut bufs) => run(&mut bufs),
        Err(_) => run(&mut Default::default()),
    })
}

/// Task blocking: (row strips per task, column strips per task).
fn blocking(m: usize, n: usize, k: usize, parallel: bool) -> (usize, usize) {
    let ms = m.div_ceil(MR);
    let ns = n.div_ceil(NR);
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
    let _ = k;
    (mc, nc)
}

/// `C = epilogue(A @ B)` for A (m, k), B (k, n), C per `out`.
///
/// # Safety
/// Requires [`enabled`]. `out` must be valid for writes (and reads when accumulating) of
/// every element (i < m, j < n) it maps to, exclusively for this call; `lhs`/`rhs` must
/// hold at least (m, k) / (k, n) elements with their strides; biases at least m / n.
#[allow(clippy::too_many_arguments)]
pub unsafe fn gemm(m: usize, n: usize, k: usize, lhs: Lhs, rhs: Rhs, out: Out, epi: &Epilogue, parallel: bool) {
    if m == 0 || n == 0 {
        return;
    }
    debug_assert!(out.plane == usize::MAX || out.plane.is_multiple_of(NR) || n <= out.plane);
    if let Lhs::Packed(p) = lhs {
        debug_assert!(p.m == m && p.k == k);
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
    let (mc, nc) = blocking(m, n, k, parallel);
    let (ms, ns) = (m.div_ceil(MR), n.div_ceil(NR));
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
        unsafe { run_block(m, n, k, lhs, rhs, out, epi, s0, s1, q0, q1) };
    };
    if parallel && tm * tn > 1 {
        // One stealable job per task: a worker preempted by another process (shared
        // machines) then holds up one task, not an unsplit half of the range.
        (0..tm * tn).into_par_iter().with_max_len(1).for_each(task);
    } else {
        (0..tm * tn).for_each(task);
    }
}

/// All of B (k, n) in the [`PackedRhs`] layout, packed in parallel (strip x k-block jobs).
fn pack_rhs_shared(k: usize, n: usize, rhs: Rhs) -> PackedRhs {
    let ns = n.div_ceil(NR);
    let kb = k.div_ceil(KC);
    let mut buf = AlignedBuf::with_len(ns * k * NR);
    let dst = SendMut(buf.as_mut_slice().as_mut_ptr());
    (0..ns * kb).into_par_iter().with_max_len(1).for_each(|t| {
        let (q, b) = (t / kb, t % kb);
        let (k0, n0) = (b * KC, q * NR);
        let kc = KC.min(k - k0);
        let cnt = NR.min(n - n0);
        // SAFETY: job (q, b) owns rows k0..k0+kc of strip q: a disjoint kc*NR range.
        let d = unsafe { std::slice::from_raw_parts_mut(dst.ptr().add((q * k + k0) * NR), kc * NR) };
        match rhs {
            Rhs::RowMajor { data, ldb } => pack_rhs_rowmajor(data, ldb, k0, kc, n0, cnt, d),
            Rhs::Transposed { data, ldb } => pack_rhs_transposed(data, ldb, n, k0, kc, n0, cnt, d),
            Rhs::Packer(f) => f(k0, kc, n0, cnt, d),
            Rhs::Packed(_) => unreachable!("already packed"),
        }
    });
    PackedRhs { buf, k, n }
}

/// Row strips s0..s1, column strips q0..q1, all of k.
#[allow(clippy::too_many_arguments)]
unsafe fn run_block(m: usize, n: usize, k: usize, lhs: Lhs, rhs: Rhs, out: Out, epi: &Epilogue, s0: usize, s1: usize, q0: usize, q1: usize) {
    // Balanced k-blocks (294 = 147 + 147, not 256 + 38).
    let kc_max = k.div_ceil(k.div_ceil(kc_target()));
    let a_len = if matches!(lhs, Lhs::Packed(_)) { 0 } else { (s1 - s0) * MR * kc_max };
    let b_len = if matches!(rhs, Rhs::Packed(_)) { 0 } else { (q1 - q0) * NR * kc_max };
    let (c0, c1) = (q0 * NR, (q1 * NR).min(n));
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
            };
            let (b_base, b_stride) = match rhs {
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
            };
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

struct KernelArgs {
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    ldc: usize,
    nr: usize,
    load_c: bool,
    finish: bool,
    bias_rows: *const f32,
    bias_cols: *const f32,
    act: Activation,
}

#[inline]
unsafe fn kernel(mr: usize, a: &KernelArgs) {
    #[cfg(target_arch = "x86_64")]
    {
        use avx512::tile;
        match mr {
            12 => tile::<12>(a),
            11 => tile::<11>(a),
            10 => tile::<10>(a),
            9 => tile::<9>(a),
            8 => tile::<8>(a),
            7 => tile::<7>(a),
            6 => tile::<6>(a),
            5 => tile::<5>(a),
            4 => tile::<4>(a),
            3 => tile::<3>(a),
            2 => tile::<2>(a),
            1 => tile::<1>(a),
            _ => unreachable!("tile rows {mr}"),
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (mr, a);
        unreachable!("sgemm without AVX-512");
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::{KernelArgs, MR, NR};

    /// Prefetch distance for the streamed B panel, in floats.
    const PF_B: usize = 32 * NR;
    use crate::ops::activation::Activation;

    /// `out[i][j] = dot(x[i], w[j])` over k for i < mm, j < nn (<= 4 each); rows of x and
    /// w are k apart.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn dot_block(x: *const f32, w: *const f32, k: usize, mm: usize, nn: usize, out: &mut [[f32; 4]; 4]) {
        let mut acc = [[_mm512_setzero_ps(); 4]; 4];
        let mut p = 0;
        // rows beyond mm / nn repeat row 0 (in bounds), their results are dropped
        let xr: [*const f32; 4] = std::array::from_fn(|i| x.add(if i < mm { i * k } else { 0 }));
        let wr: [*const f32; 4] = std::array::from_fn(|j| w.add(if j < nn { j * k } else { 0 }));
        while p + 16 <= k {
            let wv: [__m512; 4] = std::array::from_fn(|j| _mm512_loadu_ps(wr[j].add(p)));
            for i in 0..4 {
                let xv = _mm512_loadu_ps(xr[i].add(p));
                for j in 0..4 {
                    acc[i][j] = _mm512_fmadd_ps(xv, wv[j], acc[i][j]);
                }
            }
            p += 16;
        }
        if p < k {
            let m = lanes(0, (k - p) as isize);
            let wv: [__m512; 4] = std::array::from_fn(|j| _mm512_maskz_loadu_ps(m, wr[j].add(p)));
            for i in 0..4 {
                let xv = _mm512_maskz_loadu_ps(m, xr[i].add(p));
                for j in 0..4 {
                    acc[i][j] = _mm512_fmadd_ps(xv, wv[j], acc[i][j]);
                }
            }
        }
        for i in 0..4 {
            for j in 0..4 {
                out[i][j] = _mm512_reduce_add_ps(acc[i][j]);
            }
        }
    }

    /// Lanes `[a, b)` of a 16-lane mask (clamped to 0..16).
    #[inline(always)]
    fn lanes(a: isize, b: isize) -> __mmask16 {
        let a = a.clamp(0, 16) as u32;
        let b = b.clamp(0, 16) as u32;
        if b <= a {
            0
        } else {
            (((1u32 << b) - 1) & !((1u32 << a) - 1)) as __mmask16
        }
    }

    /// `dst[t] = row[ix0 + t * stride]` for t < len (<= 32), 0 where the index is outside
    /// `[0, w)` (zero padding); stride 1 or 2. Only in-row addresses are dereferenced
    /// (masked lanes are never read).
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn pack_run(dst: *mut f32, row: *const f32, w: usize, ix0: isize, len: usize, stride: usize, shift: f32) {
        let w = w as isize;
        let mut t0 = 0usize;
        while t0 < len {
            let n = (len - t0).min(16) as isize;
            let store = lanes(0, n);
            let (mut v, valid) = if stride == 1 {
                let base = ix0 + t0 as isize;
                let m = lanes(-base, (w - base).min(n));
                (_mm512_maskz_loadu_ps(m, row.wrapping_offset(base)), m)
            } else {
                let base = ix0 + 2 * t0 as isize;
                let need = 2 * n - 1; // source elements 0..need of the 32 loaded
                let lo = _mm512_maskz_loadu_ps(lanes(-base, (w - base).min(need)), row.wrapping_offset(base));
                let hi = _mm512_maskz_loadu_ps(lanes(-base - 16, (w - base - 16).min(need - 16)), row.wrapping_offset(base + 16));
                let idx = _mm512_set_epi32(30, 28, 26, 24, 22, 20, 18, 16, 14, 12, 10, 8, 6, 4, 2, 0);
                // output lane t is valid iff 0 <= base + 2t < w
                let t_lo = if base >= 0 { 0 } else { (1 - base) / 2 };
                let t_hi = if w > base { (w - base + 1) / 2 } else { 0 };
                (_mm512_permutex2var_ps(lo, idx, hi), lanes(t_lo, t_hi.min(n)))
            };
            if shift != 0.0 {
                // x + shift on real pixels only: padding stays 0 (torch pads after `x - 0.5`)
                v = _mm512_mask_add_ps(v, valid, v, _mm512_set1_ps(shift));
            }
            _mm512_mask_storeu_ps(dst.add(t0), store, v);
            t0 += 16;
        }
    }

    /// One segment of im2col columns for rows `k0..k0+kc` of the kernel (see
    /// [`super::Im2colSegment`]): row kk goes to `dst + kk * NR`.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn im2col_segment(p: &super::Im2colSegment, dst: *mut f32) {
        let (mut ci, mut ky, mut kx) = (p.k0 / (p.kh * p.kw), (p.k0 / p.kw) % p.kh, p.k0 % p.kw);
        let iy0 = (p.oy * p.sh) as isize - p.ph as isize;
        let zero = _mm512_setzero_ps();
        let even = _mm512_set_epi32(30, 28, 26, 24, 22, 20, 18, 16, 14, 12, 10, 8, 6, 4, 2, 0);
        // A full strip starts on a 64-byte boundary of the (aligned) packed block.
        let full = p.len == NR && (dst as usize).is_multiple_of(64);
        let shift = _mm512_set1_ps(p.shift);
        let shifted = p.shift != 0.0;
        for kk in 0..p.kc {
            let d = dst.add(kk * NR);
            let iy = iy0 + ky as isize;
            if iy < 0 || iy >= p.h as isize {
                let m = lanes(0, p.len as isize);
                _mm512_mask_storeu_ps(d, m, zero);
                if p.len > 16 {
                    _mm512_mask_storeu_ps(d.add(16), lanes(0, p.len as isize - 16), zero);
                }
            } else {
                let row = p.img.add((ci * p.h + iy as usize) * p.w);
                let base = p.ix_base + kx as isize;
                if full && base >= 0 && base as usize + NR * p.sw <= p.w {
                    // interior run of a full strip: plain loads and stores
                    let src = row.add(base as usize);
                    let (mut v0, mut v1) = if p.sw == 1 {
                        (_mm512_loadu_ps(src), _mm512_loadu_ps(src.add(16)))
                    } else {
                        (
                            _mm512_permutex2var_ps(_mm512_loadu_ps(src), even, _mm512_loadu_ps(src.add(16))),
                            _mm512_permutex2var_ps(_mm512_loadu_ps(src.add(32)), even, _mm512_loadu_ps(src.add(48))),
                        )
                    };
                    if shifted {
                        v0 = _mm512_add_ps(v0, shift);
                        v1 = _mm512_add_ps(v1, shift);
                    }
                    _mm512_store_ps(d, v0);
                    _mm512_store_ps(d.add(16), v1);
                } else {
                    pack_run(d, row, p.w, base, p.len, p.sw, p.shift);
                }
            }
            kx += 1;
            if kx == p.kw {
                kx = 0;
                ky += 1;
                if ky == p.kh {
                    ky = 0;
                    ci += 1;
                }
            }
        }
    }

    /// The R x 32 micro-kernel (R <= MR rows of the packed A strip).
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn tile<const R: usize>(p: &KernelArgs) {
        let mut c0 = [_mm512_setzero_ps(); R];
        let mut c1 = [_mm512_setzero_ps(); R];
        let mut a = p.a;
        let mut b = p.b;
        for _ in 0..p.kc {
            _mm_prefetch::<_MM_HINT_T0>(b.add(PF_B) as *const i8);
            _mm_prefetch::<_MM_HINT_T0>(b.add(PF_B + 16) as *const i8);
            let b0 = _mm512_load_ps(b);
            let b1 = _mm512_load_ps(b.add(16));
            for i in 0..R {
                let ai = _mm512_set1_ps(*a.add(i));
                c0[i] = _mm512_fmadd_ps(ai, b0, c0[i]);
                c1[i] = _mm512_fmadd_ps(ai, b1, c1[i]);
            }
            a = a.add(MR);
            b = b.add(NR);
        }
        let n0 = p.nr.min(16);
        let n1 = p.nr - n0;
        let m0: __mmask16 = if n0 == 16 { 0xffff } else { (1u16 << n0) - 1 };
        let m1: __mmask16 = if n1 == 16 { 0xffff } else { (1u16 << n1) - 1 };
        let (bc0, bc1) = if p.finish && !p.bias_cols.is_null() {
            (_mm512_maskz_loadu_ps(m0, p.bias_cols), _mm512_maskz_loadu_ps(m1, p.bias_cols.add(16)))
        } else {
            (_mm512_setzero_ps(), _mm512_setzero_ps())
        };
        let zero = _mm512_setzero_ps();
        for i in 0..R {
            let row = p.c.add(i * p.ldc);
            let mut v0 = c0[i];
            let mut v1 = c1[i];
            if p.load_c {
                v0 = _mm512_add_ps(v0, _mm512_maskz_loadu_ps(m0, row));
                v1 = _mm512_add_ps(v1, _mm512_maskz_loadu_ps(m1, row.add(16)));
            }
            if p.finish {
                if !p.bias_rows.is_null() {
                    let bi = _mm512_set1_ps(*p.bias_rows.add(i));
                    v0 = _mm512_add_ps(v0, bi);
                    v1 = _mm512_add_ps(v1, bi);
                }
                if !p.bias_cols.is_null() {
                    v0 = _mm512_add_ps(v0, bc0);
                    v1 = _mm512_add_ps(v1, bc1);
                }
                match p.act {
                    Activation::Identity => {}
                    // max(x, 0) returns the second operand for NaN, as f32::max(x, 0.0).
                    Activation::Relu => {
                        v0 = _mm512_max_ps(v0, zero);
                        v1 = _mm512_max_ps(v1, zero);
                    }
                    // x * slope where x < 0 (ordered: NaN passes through, as torch).
                    Activation::LeakyRelu(s) => {
                        let sv = _mm512_set1_ps(s);
                        let k0 = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(v0, zero);
                        let k1 = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(v1, zero);
                        v0 = _mm512_mask_mul_ps(v0, k0, v0, sv);
                        v1 = _mm512_mask_mul_ps(v1, k1, v1, sv);
                    }
                }
            }
            _mm512_mask_storeu_ps(row, m0, v0);
            _mm512_mask_storeu_ps(row.add(16), m1, v1);
        }
    }
}

/// A (n, k) weight packed on first use ([`PackedRhs::from_transposed`]): `Linear` and the
/// attention projections pack only if a large-M product needs it.
#[derive(Default)]
pub struct LazyPacked(OnceLock<PackedRhs>);

impl LazyPacked {
    pub fn get(&self, w: &[f32], n: usize, k: usize) -> &PackedRhs {
        self.0.get_or_init(|| PackedRhs::from_transposed(w, n, k))
    }
}

impl Clone for LazyPacked {
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl std::fmt::Debug for LazyPacked {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.get().is_some() { "LazyPacked(packed)" } else { "LazyPacked(empty)" })
    }
}

/// Up to this many rows a `x @ W^T` product reads W (n, k) in place with dot products
/// ([`gemm_nt_small`]); more rows amortise packing W once.
pub const SMALL_M: usize = 16;

/// `y (m, n) = x (m, k) @ w^T + bias` with torch's (n, k) weight read in place: 4 x 4
/// blocks of dot products over k (AVX-512), for few rows (the stream's single pair, the
/// window's 10 pairs). Memory-bound on w, which is read once per 4 rows of x. `y` rows are
/// `ldy` apart.
///
/// # Safety
/// Requires [`enabled`]; slices hold (m, k), (n, k), (m, ldy >= n) and bias n elements.
#[allow(clippy::too_many_arguments)]
pub unsafe fn gemm_nt_small(m: usize, n: usize, k: usize, x: &[f32], w: &[f32], bias: Option<&[f32]>, act: Activation, y: &mut [f32], ldy: usize) {
    debug_assert!(x.len() >= m * k && w.len() >= n * k && y.len() >= (m.max(1) - 1) * ldy + n);
    let nb = n.div_ceil(4);
    let yp = SendMut(y.as_mut_ptr());
    let block = |j: usize| {
        let n0 = j * 4;
        let nn = 4.min(n - n0);
        let mut i0 = 0;
        while i0 < m {
            let mm = 4.min(m - i0);
            let mut out = [[0.0f32; 4]; 4];
            // SAFETY: indices within the checked extents.
            unsafe { avx512::dot_block(x.as_ptr().add(i0 * k), w.as_ptr().add(n0 * k), k, mm, nn, &mut out) };
            for (i, row) in out.iter().enumerate().take(mm) {
                for (jj, &v) in row.iter().enumerate().take(nn) {
                    let v = v + bias.map_or(0.0, |b| b[n0 + jj]);
                    // SAFETY: (i0 + i, n0 + jj) is inside y; blocks write disjoint columns.
                    unsafe { *yp.ptr().add((i0 + i) * ldy + n0 + jj) = act.apply(v) };
                }
            }
            i0 += 4;
        }
    };
    // Parallel only when w is big (visual.fc: 64 MB): the dot blocks are memory-bound.
    if n * k >= 1 << 20 && rayon::current_num_threads() > 1 && rayon::current_thread_index().is_none() {
        let chunk = nb.div_ceil(8 * rayon::current_num_threads()).max(1);
        (0..nb.div_ceil(chunk)).into_par_iter().with_max_len(1).for_each(|c| (c * chunk..((c + 1) * chunk).min(nb)).for_each(block));
    } else {
        (0..nb).for_each(block);
    }
}

#[derive(Clone, Copy)]
struct SendMut(*mut f32);
// SAFETY: used for disjoint writes only.
unsafe impl Send for SendMut {}
unsafe impl Sync for SendMut {}

impl SendMut {
    /// Via a method so closures capture the `Send` wrapper, not its raw field.
    fn ptr(self) -> *mut f32 {
        self.0
    }
}

/// `dst[t] = row[ix0 + t * stride]` for t < dst.len() (<= 32), zero where `ix0 + t * stride`
/// is outside the row (a conv's zero padding).
#[inline]
pub(crate) fn pack_run(dst: &mut [f32], row: &[f32], ix0: isize, stride: usize, shift: f32) {
    #[cfg(target_arch = "x86_64")]
    if (stride == 1 || stride == 2) && dst.len() <= 32 && enabled() {
        // SAFETY: AVX-512F available; dst holds len elements; pack_run reads only indices
        // in [0, row.len()).
        unsafe { avx512::pack_run(dst.as_mut_ptr(), row.as_ptr(), row.len(), ix0, dst.len(), stride, shift) };
        return;
    }
    for (t, d) in dst.iter_mut().enumerate() {
        let ix = ix0 + (t * stride) as isize;
        *d = if ix >= 0 && (ix as usize) < row.len() { row[ix as usize] + shift } else { 0.0 };
    }
}

/// One run of im2col columns: output row `oy`, `len` (<= NR) consecutive output columns
/// whose first reads input column `ix_base + kx`, of one image `img` (c, h, w), for kernel
/// rows `k0..k0+kc` (r = (ci, ky, kx)).
pub(crate) struct Im2colSegment {
    pub img: *const f32,
    pub h: usize,
    pub w: usize,
    pub kh: usize,
    pub kw: usize,
    pub sh: usize,
    pub sw: usize,
    pub ph: usize,
    pub oy: usize,
    pub ix_base: isize,
    /// Added to every real pixel (not to the zero padding): the visual encoder's -0.5.
    pub shift: f32,
    pub k0: usize,
    pub kc: usize,
    pub len: usize,
}

/// Writes the segment's kc rows to `dst[kk * NR..kk * NR + len]`; false (nothing written)
/// when the AVX-512 path does not apply (then the caller packs it itself).
///
/// # Safety
/// `img` must hold the whole image (rows `ci < (k0 + kc) / (kh * kw) + 1` of h x w) and
/// `dst` at least `(kc - 1) * NR + len` floats.
pub(crate) unsafe fn im2col_segment(seg: &Im2colSegment, dst: *mut f32) -> bool {
    #[cfg(target_arch = "x86_64")]
    if (seg.sw == 1 || seg.sw == 2) && seg.len <= NR && enabled() {
        avx512::im2col_segment(seg, dst);
        return true;
    }
    let _ = (seg, dst);
    false
}

#[cfg(test)]
mod tests {
    use super::*;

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
        if !enabled() {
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
            let epi = Epilogue { accumulate: true, bias_rows: Some(&br), bias_cols: Some(&bc), activation: Activation::LeakyRelu(0.1) };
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
        if !enabled() {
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
}

#[cfg(test)]
mod timing {
    use super::*;

    /// `cargo test -p dap-runtime --release --lib sgemm_timing -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn sgemm_timing() {
        for &(m, k, n) in &[(2048usize, 2048usize, 2048usize), (128, 1600, 8192), (512, 4608, 512), (1024, 4608, 32)] {
            let a: Vec<f32> = (0..m * k).map(|i| (i % 7) as f32 * 0.1).collect();
            let b: Vec<f32> = (0..k * n).map(|i| (i % 5) as f32 * 0.1).collect();
            let pa = PackedLhs::new(&a, m, k);
            let mut c = vec![0.0f32; m * n];
            let flops = 2.0 * (m * n * k) as f64;
            let mut best = f64::MAX;
            let mut best_g = f64::MAX;
            let bt: Vec<f32> = (0..n * k).map(|i| b[(i % k) * n + i / k]).collect();
            let pb = PackedRhs::from_transposed(&bt, n, k);
            let mut best_p = f64::MAX;
            for _ in 0..5 {
                let t = std::time::Instant::now();
                unsafe { gemm(m, n, k, Lhs::Packed(&pa), Rhs::Packed(&pb), Out::matrix(c.as_mut_ptr(), n), &Epilogue::default(), true) };
                best_p = best_p.min(t.elapsed().as_secs_f64());
                let t = std::time::Instant::now();
                unsafe { gemm(m, n, k, Lhs::Packed(&pa), Rhs::RowMajor { data: &b, ldb: n }, Out::matrix(c.as_mut_ptr(), n), &Epilogue::default(), true) };
                best = best.min(t.elapsed().as_secs_f64());
                let t = std::time::Instant::now();
                crate::ops::matmul::matmul_into(&a, &b, &mut c, m, k, n, crate::ops::RhsLayout::RowMajor, false).unwrap();
                best_g = best_g.min(t.elapsed().as_secs_f64());
            }
            println!("{m}x{k}x{n}: sgemm {:.1} GFLOP/s (both packed {:.1}), gemm crate {:.1} GFLOP/s", flops / best / 1e9, flops / best_p / 1e9, flops / best_g / 1e9);
        }
    }
}

#[cfg(test)]
mod kernel_timing {
    use super::*;

    #[test]
    #[ignore]
    fn kernel_only() {
        let kc = 256;
        let a = AlignedBuf::with_len(kc * MR);
        let mut b = AlignedBuf::with_len(kc * NR);
        b.as_mut_slice().iter_mut().enumerate().for_each(|(i, v)| *v = (i % 3) as f32);
        let mut c = vec![0.0f32; MR * 64];
        let reps = 200_000;
        let t = std::time::Instant::now();
        for _ in 0..reps {
            let args = KernelArgs { kc, a: a.as_slice().as_ptr(), b: b.as_slice().as_ptr(), c: c.as_mut_ptr(), ldc: 64, nr: NR, load_c: true, finish: false, bias_rows: std::ptr::null(), bias_cols: std::ptr::null(), act: Activation::Identity };
            unsafe { kernel(MR, &args) };
        }
        let dt = t.elapsed().as_secs_f64();
        println!("kernel in L1: {:.1} GFLOP/s", 2.0 * (kc * MR * NR * reps) as f64 / dt / 1e9);
        // B streamed through `strips` strips (L2), A in L1, C small / C far apart
        for &(strips, ldc) in &[(4usize, 64usize), (16, 64), (16, 8192), (64, 64)] {
            let mut bb = AlignedBuf::with_len(strips * kc * NR);
            bb.as_mut_slice().iter_mut().enumerate().for_each(|(i, v)| *v = (i % 3) as f32);
            let mut c = vec![0.0f32; MR * ldc * 2 + strips * NR];
            let reps = 200_000 / strips;
            let t = std::time::Instant::now();
            for _ in 0..reps {
                for q in 0..strips {
                    let cq = if ldc == 64 { c.as_mut_ptr() } else { unsafe { c.as_mut_ptr().add(q * NR) } };
                    let args = KernelArgs { kc, a: a.as_slice().as_ptr(), b: unsafe { bb.as_slice().as_ptr().add(q * kc * NR) }, c: cq, ldc, nr: NR, load_c: true, finish: false, bias_rows: std::ptr::null(), bias_cols: std::ptr::null(), act: Activation::Identity };
                    unsafe { kernel(MR, &args) };
                }
            }
            let dt = t.elapsed().as_secs_f64();
            println!("B over {strips} strips ({} KiB), ldc {ldc}: {:.1} GFLOP/s", strips * kc * NR * 4 / 1024, 2.0 * (kc * MR * NR * reps * strips) as f64 / dt / 1e9);
        }
    }
}
