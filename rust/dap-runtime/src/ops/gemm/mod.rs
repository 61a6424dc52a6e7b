//! Matrix products of the runtime: one dispatch point, four parts (the layout of tract's
//! `linalg`: kernels, packing and the blocked driver apart). This file is the bottom of the
//! folder: what every part uses, the tile constants ([`MR`], [`NR`], [`KC`] and its tuning),
//! the backend choice, the output and epilogue types ([`Out`], [`Epilogue`]) and the
//! AVX-512 lane masks. It re-exports the parts' public names and uses none of them
//! (docs/ARCHITECTURE.md, "Rust layers": `kernel` and `pack` above it, `bf16` above those,
//! `blocking` on top).
//!
//! - [`kernel`]: the fp32 AVX-512 micro-kernel (MR x NR = 12 x 32 tile of C in 24 zmm
//!   registers, 2 B loads + 12 A broadcasts = 24 FMAs per k) and the few-row `x @ W^T`
//!   dot-product kernel; `std::arch` AVX-512 is stable since Rust 1.89, while the `gemm`
//!   crate only enables its AVX-512 kernels with its `nightly` feature.
//! - [`pack`]: operand layouts (GotoBLAS): A in strips of MR rows `[strip][k][MR]`, B in
//!   strips of NR columns `[strip][k][NR]`; conv weights are packed once at load, a conv's
//!   im2col columns are packed straight into the B layout, `Linear` weights on first use;
//!   the right operand [`Rhs`] and the packing of one B block.
//! - [`bf16`]: the reduced-precision kernels (bf16 operands, fp32 accumulation): AMX tiles
//!   (`tdpbf16ps`, inline asm: the AMX intrinsics are unstable) or AVX512-BF16
//!   (`vdpbf16ps`), chosen at run time from the CPU, and [`Precision`], the fp32 / bf16
//!   choice made when a model is loaded.
//! - [`blocking`]: the driver [`gemm()`] (its left operand [`Lhs`]): tasks of (row block,
//!   column block) on rayon, each packing its B block (KC x NC, in L2) and sweeping its rows
//!   over every NR strip (in L1); the last k-block applies the epilogue (bias per row or
//!   column, activation) before the one store. Also `linear_into` (below).
//!
//! Dispatch: [`process_backend`] is decided once per process: [`Backend::Avx512`] on x86-64
//! with AVX-512F unless `DAP_SGEMM=gemm` (A/B comparisons), else [`Backend::Portable`], the
//! `gemm` crate through `ops::matmul`; [`with_backend`] overrides it for the ops built in
//! its closure (tests run both backends in one process). Every op asks [`backend`] once,
//! when it is built, and keeps the answer: a conv in the form of its weight (packed or
//! Winograd for AVX-512, dense for portable), a Linear / attention layer as a field passed
//! to `linear_into`, the entry of every `x @ W^T`.

use std::cell::Cell;
use std::sync::OnceLock;

use crate::error::{Error, Result};
use crate::ops::activation::Activation;

pub mod bf16;
pub mod blocking;
pub mod kernel;
pub mod pack;
#[cfg(test)]
mod tests;

// The parts' public names, re-exported (a folder's face: this file uses none of them).
pub use bf16::{load_precision, with_precision, Precision, BF16_LINEAR_MIN_WEIGHTS};
pub use blocking::{gemm, Lhs};
pub(crate) use blocking::linear_into;
pub use kernel::{gemm_nt_small, SMALL_M};
pub use pack::{LazyPacked, PackedLhs, PackedRhs, Rhs};
pub(crate) use pack::{im2col_segment, pack_run, Im2colSegment};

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

/// Overrides the blocking (kc, nc) for A/B timing in one process (`benches/ops.rs`);
/// 0 restores the defaults (read again from the environment).
#[doc(hidden)]
pub fn set_blocking(kc: usize, nc: usize) {
    BLOCKING[0].store(kc, std::sync::atomic::Ordering::Relaxed);
    BLOCKING[1].store(nc, std::sync::atomic::Ordering::Relaxed);
}

/// Strip `s` of an m-row operand: (first row, rows). m is split into `ceil(m / MR)` strips
/// of balanced height (64 = 11+11+11+11+10+10, not 5 x 12 + 4: a short strip streams B at
/// the same cost for a fraction of the FMAs).
#[inline]
pub(crate) fn strip_rows(m: usize, s: usize) -> (usize, usize) {
    let q = m.div_ceil(MR);
    let (base, rem) = (m / q, m % q);
    (s * base + s.min(rem), base + usize::from(s < rem))
}

/// Lanes `[a, b)` of a 16-lane mask (clamped to 0..16): the tail masks of the AVX-512
/// kernels and packers.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) fn lanes(a: isize, b: isize) -> std::arch::x86_64::__mmask16 {
    let a = a.clamp(0, 16) as u32;
    let b = b.clamp(0, 16) as u32;
    if b <= a {
        0
    } else {
        (((1u32 << b) - 1) & !((1u32 << a) - 1)) as std::arch::x86_64::__mmask16
    }
}

/// Which implementation runs the fp32 products.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    /// The runtime's own kernels (x86-64 with AVX-512F).
    Avx512,
    /// The `gemm` crate (any CPU; AVX2/FMA kernels on stable Rust).
    Portable,
}

impl Backend {
    /// Ok when this CPU can run it (the portable one runs everywhere).
    pub fn check(self) -> Result<()> {
        match self {
            Backend::Portable => Ok(()),
            Backend::Avx512 if cpu_avx512() => Ok(()),
            Backend::Avx512 => Err(Error::invalid("backend", "the AVX-512 kernels need a CPU with AVX-512F; this one has none")),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Backend::Avx512 => "avx512",
            Backend::Portable => "portable",
        }
    }
}

/// The fp32 backend ops built now use: the one of a [`with_backend`] in progress on this
/// thread, else the process's ([`process_backend`]).
pub fn backend() -> Backend {
    LOAD_BACKEND.with(|c| c.get()).unwrap_or_else(process_backend)
}

/// The fp32 backend of this process (decided once): AVX-512 when the CPU has AVX-512F and
/// `DAP_SGEMM=gemm` does not force the portable one.
pub fn process_backend() -> Backend {
    static ON: OnceLock<Backend> = OnceLock::new();
    *ON.get_or_init(|| {
        let forced_off = std::env::var("DAP_SGEMM").map(|v| v.eq_ignore_ascii_case("gemm")).unwrap_or(false);
        if !forced_off && cpu_avx512() { Backend::Avx512 } else { Backend::Portable }
    })
}

/// Every backend this CPU runs, the portable one first (tests run each of them).
pub fn available_backends() -> Vec<Backend> {
    [Backend::Portable, Backend::Avx512].into_iter().filter(|b| b.check().is_ok()).collect()
}

/// Whether the AVX-512 kernels are used (`backend() == Backend::Avx512`).
pub fn enabled() -> bool {
    backend() == Backend::Avx512
}

/// Whether this CPU has AVX-512F (what the AVX-512 code needs to be sound), whichever
/// backend is chosen.
pub(crate) fn cpu_avx512() -> bool {
    static ON: OnceLock<bool> = OnceLock::new();
    *ON.get_or_init(detect)
}

thread_local! {
    static LOAD_BACKEND: Cell<Option<Backend>> = const { Cell::new(None) };
}

/// Runs `f` (a model or op construction) with `backend` for every conv / Linear /
/// attention it builds, whatever the process's backend: each op keeps the backend it was
/// built with and runs on it (on whichever thread), so a model loaded here runs on it
/// afterwards too. The portable backend builds direct convs (no packed weights, no
/// Winograd: both need AVX-512). Errors when the CPU cannot run `backend`
/// ([`Backend::check`]). The setting is this thread's and ends with `f`; it lets tests run
/// every kernel path on a machine whose process default is another.
pub fn with_backend<R>(backend: Backend, f: impl FnOnce() -> Result<R>) -> Result<R> {
    backend.check()?;
    let prev = LOAD_BACKEND.with(|c| c.replace(Some(backend)));
    struct Restore(Option<Backend>);
    impl Drop for Restore {
        fn drop(&mut self) {
            LOAD_BACKEND.with(|c| c.set(self.0));
        }
    }
    let _restore = Restore(prev);
    f()
}

#[cfg(target_arch = "x86_64")]
fn detect() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
}

#[cfg(not(target_arch = "x86_64"))]
fn detect() -> bool {
    false
}

/// A B packer: `(k0, kc, n0, nc, dst)` fills `ceil(nc / NR)` strips `dst[(s*kc + kk)*NR + j]`
/// = B(k0 + kk, n0 + s*NR + j), zero for columns >= n0 + nc.
pub type RhsPacker<'a> = dyn Fn(usize, usize, usize, usize, &mut [f32]) + Sync + 'a;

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
    pub(crate) fn at(&self, i: usize, j: usize) -> *mut f32 {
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
    /// Multiplies row i of the product before the biases (a BatchNorm folded into bf16
    /// weights: the weights stay as loaded, the per-channel scale stays fp32). Not with
    /// `accumulate`.
    pub scale_rows: Option<&'a [f32]>,
    pub activation: Activation,
}

impl Default for Epilogue<'_> {
    fn default() -> Self {
        Self { accumulate: false, bias_rows: None, bias_cols: None, scale_rows: None, activation: Activation::Identity }
    }
}

#[derive(Clone, Copy)]
pub(crate) struct SendMut(pub(crate) *mut f32);
// SAFETY: used for disjoint writes only.
unsafe impl Send for SendMut {}
unsafe impl Sync for SendMut {}

impl SendMut {
    /// Via a method so closures capture the `Send` wrapper, not its raw field.
    pub(crate) fn ptr(self) -> *mut f32 {
        self.0
    }
}
