//! Matrix products of the runtime: one dispatch point, three parts (the layout of tract's
//! `linalg`: kernels, packing and the blocked driver apart).
//!
//! - [`kernel`]: the fp32 AVX-512 micro-kernel (MR x NR = 12 x 32 tile of C in 24 zmm
//!   registers, 2 B loads + 12 A broadcasts = 24 FMAs per k) and the few-row `x @ W^T`
//!   dot-product kernel; `std::arch` AVX-512 is stable since Rust 1.89, while the `gemm`
//!   crate only enables its AVX-512 kernels with its `nightly` feature.
//! - [`bf16`]: the reduced-precision kernels (bf16 operands, fp32 accumulation): AMX tiles
//!   (`tdpbf16ps`, inline asm: the AMX intrinsics are unstable) or AVX512-BF16
//!   (`vdpbf16ps`), chosen at run time from the CPU (see [`Precision`]).
//! - [`pack`]: operand layouts (GotoBLAS): A in strips of MR rows `[strip][k][MR]`, B in
//!   strips of NR columns `[strip][k][NR]`; conv weights are packed once at load, a conv's
//!   im2col columns are packed straight into the B layout, `Linear` weights on first use.
//! - [`blocking`]: the driver: tasks of (row block, column block) on rayon, each packing its
//!   B block (KC x NC, in L2) and sweeping its rows over every NR strip (in L1); the last
//!   k-block applies the epilogue (bias per row or column, activation) before the one store.
//!
//! Dispatch: [`process_backend`] is decided once per process: [`Backend::Avx512`] on x86-64
//! with AVX-512F unless `DAP_SGEMM=gemm` (A/B comparisons), else [`Backend::Portable`], the
//! `gemm` crate through `ops::matmul`; [`with_backend`] overrides it for the ops built in
//! its closure (tests run both backends in one process). Every op asks [`backend`] once,
//! when it is built, and keeps the answer: a conv in the form of its weight (packed or
//! Winograd for AVX-512, dense for portable), a Linear / attention layer as a field passed
//! to [`linear_into`], the entry of every `x @ W^T`.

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

pub use blocking::{gemm, set_blocking, KC};
pub use kernel::{gemm_nt_small, MR, NR, SMALL_M};
pub use pack::{LazyPacked, PackedLhs, PackedRhs};
pub(crate) use pack::{im2col_segment, pack_run, Im2colSegment};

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

/// Numeric precision of the heavy products (convolutions and Linear layers with at least
/// [`BF16_LINEAR_MIN_WEIGHTS`] weights), chosen when a model is loaded.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Precision {
    /// fp32 everywhere (the default; bit-for-bit the parity-tested path).
    #[default]
    Fp32,
    /// bf16 weights (rounded once, at load) and bf16 activations (rounded when packed)
    /// with fp32 accumulation; everything else (norms, attention scores, softmax, biases,
    /// activations functions, the pose maths) stays fp32. Needs AVX512-BF16; uses AMX
    /// tiles where the CPU and the OS allow them.
    Bf16,
}

/// Linear layers from this many weights go bf16 under [`Precision::Bf16`] (visual.fc:
/// memory-bound, the bf16 copy halves its traffic); smaller ones stay fp32.
pub const BF16_LINEAR_MIN_WEIGHTS: usize = 1 << 20;

impl Precision {
    /// Parses `fp32` / `bf16` and checks that this CPU can run it: bf16 without
    /// AVX512-BF16 is refused with an error that says so (no silent fallback).
    pub fn parse(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "fp32" | "f32" => Ok(Precision::Fp32),
            "bf16" => {
                let p = Precision::Bf16;
                p.check()?;
                Ok(p)
            }
            other => Err(Error::invalid("precision", format!("{other:?}: expected fp32 or bf16"))),
        }
    }

    /// Ok when this CPU runs this precision.
    pub fn check(self) -> Result<()> {
        match self {
            Precision::Fp32 => Ok(()),
            Precision::Bf16 => match bf16::kernel() {
                Some(_) => Ok(()),
                None => Err(Error::invalid(
                    "precision",
                    format!("bf16 needs a CPU with AVX512-BF16 (Cooper Lake, Sapphire Rapids or later, Zen 4 or later); this one has none ({}): use fp32", bf16::cpu_summary()),
                )),
            },
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Precision::Fp32 => "fp32",
            Precision::Bf16 => "bf16",
        }
    }
}

thread_local! {
    static LOAD_PRECISION: Cell<Precision> = const { Cell::new(Precision::Fp32) };
}

/// Runs `f` (a model load) with `precision` for every conv / Linear it builds: weights are
/// packed for that precision once, at construction. Errors when the CPU cannot run it
/// ([`Precision::check`]). The setting is this thread's and ends with `f`.
pub fn with_precision<R>(precision: Precision, f: impl FnOnce() -> Result<R>) -> Result<R> {
    precision.check()?;
    let prev = LOAD_PRECISION.with(|c| c.replace(precision));
    struct Restore(Precision);
    impl Drop for Restore {
        fn drop(&mut self) {
            LOAD_PRECISION.with(|c| c.set(self.0));
        }
    }
    let _restore = Restore(prev);
    f()
}

/// The precision ops built now should use (see [`with_precision`]).
pub fn load_precision() -> Precision {
    LOAD_PRECISION.with(|c| c.get())
}

/// A B packer: `(k0, kc, n0, nc, dst)` fills `ceil(nc / NR)` strips `dst[(s*kc + kk)*NR + j]`
/// = B(k0 + kk, n0 + s*NR + j), zero for columns >= n0 + nc.
pub type RhsPacker<'a> = dyn Fn(usize, usize, usize, usize, &mut [f32]) + Sync + 'a;

/// The left operand of [`gemm`].
#[derive(Clone, Copy)]
pub enum Lhs<'a> {
    Packed(&'a PackedLhs),
    /// bf16 weights ([`bf16::PackedLhsBf16`]): the product runs on the bf16 kernels, B is
    /// rounded to bf16 as it is packed.
    PackedBf16(&'a bf16::PackedLhsBf16),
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
