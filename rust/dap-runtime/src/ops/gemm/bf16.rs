//! bf16 products with fp32 accumulation ([`Precision::Bf16`]), and [`Precision`] itself:
//! the fp32 / bf16 choice made when a model is loaded (it asks this file's CPU check).
//!
//! Layouts (shared by both kernels):
//! - A (weights, packed once at load, [`PackedLhsBf16`]): strips of 16 rows (one AMX tile
//!   height), k in chunks of 32 (one tile row of 64 bytes): chunk (strip s, kb) is a
//!   contiguous 16 x 32 bf16 tile, `[s][kb][row][32]`; rows and k zero-padded, strips
//!   padded to an even count (a task row unit is [`ROWS`] = 2 tiles).
//! - B (activations, rounded as they are packed): the fp32 B block of the driver is
//!   converted per NR strip into k-pairs, `[k/2][NR][2]` (128 bytes a pair row): that is
//!   AMX's VNNI B layout (two 16-column tiles at byte offsets 0 and 64, stride 128) and the
//!   operand of `vdpbf16ps` (one zmm = 16 columns x 1 k-pair).
//!
//! Kernels: AMX (`tdpbf16ps`, a 32 x 32 C block in 4 tiles, 2 A + 2 B tiles per 32 k;
//! inline asm, since the AMX intrinsics are unstable on Rust 1.95) where the CPU has
//! AMX-BF16 and Linux grants the tile state (`arch_prctl(ARCH_REQ_XCOMP_PERM,
//! XFEATURE_XTILEDATA)`); otherwise AVX512-BF16 (`_mm512_dpbf16_ps`, stable intrinsics,
//! 8 x 32 C per pass). `DAP_BF16_KERNEL=avx512` forces the latter (A/B comparisons). Both
//! write a 32 x 32 fp32 block to a scratch tile; one AVX-512 epilogue adds it to C (k-blocks
//! after the first), scales rows (a folded BatchNorm), adds biases, applies the activation.
//!
//! Rounding: fp32 -> bf16 round-to-nearest-even (`vcvtneps2bf16` for activations, the same
//! rule in scalar code for weights), NaN stays NaN.

use std::cell::{Cell, RefCell};
use std::sync::OnceLock;

use rayon::prelude::*;

use super::pack::{pack_b_block, with_pack};
use super::{kc_target, Epilogue, Out, Rhs, SendMut, NR};
use crate::error::{Error, Result};
use crate::ops::activation::Activation;

/// Rows of a task row unit: two 16-row AMX tiles.
pub const ROWS: usize = 32;
/// Rows of an A strip / AMX tile.
const TILE_M: usize = 16;
/// k per A chunk / AMX tile row (32 bf16 = 64 bytes).
const TILE_K: usize = 32;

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
            Precision::Bf16 => match kernel() {
                Some(_) => Ok(()),
                None => Err(Error::invalid(
                    "precision",
                    format!("bf16 needs a CPU with AVX512-BF16 (Cooper Lake, Sapphire Rapids or later, Zen 4 or later); this one has none ({}): use fp32", cpu_summary()),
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

/// The bf16 kernel this process uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Bf16Kernel {
    /// AMX tiles (`tdpbf16ps`).
    Amx,
    /// AVX512-BF16 (`vdpbf16ps`).
    Avx512Bf16,
}

impl Bf16Kernel {
    pub fn name(self) -> &'static str {
        match self {
            Bf16Kernel::Amx => "amx",
            Bf16Kernel::Avx512Bf16 => "avx512_bf16",
        }
    }
}

/// The bf16 kernel of this CPU, or None without AVX512-BF16 (decided once).
pub fn kernel() -> Option<Bf16Kernel> {
    static K: OnceLock<Option<Bf16Kernel>> = OnceLock::new();
    *K.get_or_init(|| {
        let forced = std::env::var("DAP_BF16_KERNEL").ok();
        detect(forced.as_deref())
    })
}

#[cfg(target_arch = "x86_64")]
fn detect(forced: Option<&str>) -> Option<Bf16Kernel> {
    if !(std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512bf16") && std::arch::is_x86_feature_detected!("avx512bw")) {
        return None;
    }
    if forced.is_some_and(|f| f.eq_ignore_ascii_case("avx512")) || !amx_usable() {
        return Some(Bf16Kernel::Avx512Bf16);
    }
    Some(Bf16Kernel::Amx)
}

#[cfg(not(target_arch = "x86_64"))]
fn detect(_forced: Option<&str>) -> Option<Bf16Kernel> {
    None
}

/// Whether AMX-BF16 runs here: CPUID leaf 7 (AMX-TILE, AMX-BF16), XCR0 tile state
/// enabled by the OS, and the per-process permission Linux requires before first use.
/// (`is_x86_feature_detected!("amx-tile")` is unstable on Rust 1.95, hence CPUID.)
#[cfg(target_arch = "x86_64")]
fn amx_usable() -> bool {
    use std::arch::x86_64::{__cpuid_count, _xgetbv};
    let leaf7 = __cpuid_count(7, 0);
    let (amx_bf16, amx_tile) = ((leaf7.edx >> 22) & 1 == 1, (leaf7.edx >> 24) & 1 == 1);
    if !(amx_bf16 && amx_tile && std::arch::is_x86_feature_detected!("xsave")) {
        return false;
    }
    // SAFETY: XGETBV(0) is available with OSXSAVE (implied by the xsave check above).
    let xcr0 = unsafe { _xgetbv(0) };
    if (xcr0 >> 17) & 3 != 3 {
        return false;
    }
    request_amx_permission()
}

/// `arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`: Linux >= 5.16 hands out the
/// 8 KiB tile state only on request; without it the first tile instruction faults.
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn request_amx_permission() -> bool {
    const SYS_ARCH_PRCTL: i64 = 158;
    const ARCH_REQ_XCOMP_PERM: i64 = 0x1023;
    const XFEATURE_XTILEDATA: i64 = 18;
    let ret: i64;
    // SAFETY: a plain syscall with integer arguments; it changes only this process's
    // permission to use the AMX state.
    unsafe {
        std::arch::asm!("syscall", inlateout("rax") SYS_ARCH_PRCTL => ret, in("rdi") ARCH_REQ_XCOMP_PERM, in("rsi") XFEATURE_XTILEDATA, lateout("rcx") _, lateout("r11") _, options(nostack));
    }
    ret == 0
}

#[cfg(all(target_arch = "x86_64", not(target_os = "linux")))]
fn request_amx_permission() -> bool {
    false
}

/// The CPU's model name and the feature flags that decide the kernels (bench headers,
/// error messages).
pub fn cpu_summary() -> String {
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("model name")).and_then(|l| l.split(':').nth(1)).map(|s| s.trim().to_string()))
        .unwrap_or_else(|| "unknown CPU".into());
    #[cfg(target_arch = "x86_64")]
    let flags = {
        let l7 = std::arch::x86_64::__cpuid_count(7, 0);
        let mut f = Vec::new();
        if std::arch::is_x86_feature_detected!("avx512f") {
            f.push("avx512f");
        }
        if std::arch::is_x86_feature_detected!("avx512bf16") {
            f.push("avx512_bf16");
        }
        if (l7.edx >> 24) & 1 == 1 {
            f.push("amx_tile");
        }
        if (l7.edx >> 22) & 1 == 1 {
            f.push("amx_bf16");
        }
        if f.is_empty() {
            "no avx512f, no avx512_bf16, no amx".to_string()
        } else {
            f.join(" ")
        }
    };
    #[cfg(not(target_arch = "x86_64"))]
    let flags = "not x86-64".to_string();
    format!("{model}; {flags}")
}

/// fp32 -> bf16, round to nearest even (as `vcvtneps2bf16`); NaN stays a quiet NaN.
#[inline]
pub fn to_bf16(x: f32) -> u16 {
    let b = x.to_bits();
    if x.is_nan() {
        return ((b >> 16) as u16) | 0x40;
    }
    let round = 0x7fff + ((b >> 16) & 1);
    (b.wrapping_add(round) >> 16) as u16
}

/// bf16 -> fp32 (exact).
#[inline]
pub fn from_bf16(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// A 64-byte aligned u16 buffer.
#[derive(Clone, Default)]
pub(crate) struct AlignedU16 {
    v: Vec<u16>,
    off: usize,
    len: usize,
}

impl AlignedU16 {
    fn with_len(len: usize) -> Self {
        let mut b = Self::default();
        b.resize(len);
        b
    }

    fn resize(&mut self, len: usize) {
        if self.v.len() < len + 32 {
            self.v = vec![0; len + 32];
            self.off = (64 - (self.v.as_ptr() as usize % 64)) % 64 / 2;
        }
        self.len = len;
    }

    fn as_mut_slice(&mut self) -> &mut [u16] {
        &mut self.v[self.off..self.off + self.len]
    }

    fn as_slice(&self) -> &[u16] {
        &self.v[self.off..self.off + self.len]
    }
}

/// A left operand (m, k) rounded to bf16 and packed in the tile layout (module docs).
#[derive(Clone)]
pub struct PackedLhsBf16 {
    buf: AlignedU16,
    m: usize,
    k: usize,
    /// k chunks of [`TILE_K`].
    kb: usize,
}

impl std::fmt::Debug for PackedLhsBf16 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "PackedLhsBf16({}x{})", self.m, self.k)
    }
}

impl PackedLhsBf16 {
    /// Rounds and packs row-major `a` (m, k).
    pub fn new(a: &[f32], m: usize, k: usize) -> Self {
        assert_eq!(a.len(), m * k, "PackedLhsBf16: {} elements for {m}x{k}", a.len());
        let strips = m.div_ceil(ROWS) * (ROWS / TILE_M);
        let kb = k.div_ceil(TILE_K);
        let mut buf = AlignedU16::with_len(strips * kb * TILE_M * TILE_K);
        let d = buf.as_mut_slice();
        for i in 0..m {
            let (s, r) = (i / TILE_M, i % TILE_M);
            for (p, &v) in a[i * k..(i + 1) * k].iter().enumerate() {
                d[((s * kb + p / TILE_K) * TILE_M + r) * TILE_K + p % TILE_K] = to_bf16(v);
            }
        }
        Self { buf, m, k, kb }
    }

    pub fn rows(&self) -> usize {
        self.m
    }
    pub fn depth(&self) -> usize {
        self.k
    }

    /// The bf16 value of (i, p), as fp32 (tests, accuracy reports).
    pub fn get(&self, i: usize, p: usize) -> f32 {
        let (s, r) = (i / TILE_M, i % TILE_M);
        from_bf16(self.buf.as_slice()[((s * self.kb + p / TILE_K) * TILE_M + r) * TILE_K + p % TILE_K])
    }

    /// Bytes held (memory accounting).
    pub fn bytes(&self) -> usize {
        self.buf.as_slice().len() * 2
    }

    /// Tile (strip s, chunk kb).
    #[inline]
    fn tile(&self, s: usize, kb: usize) -> *const u16 {
        self.buf.as_slice().as_ptr().wrapping_add((s * self.kb + kb) * TILE_M * TILE_K)
    }
}

thread_local! {
    /// Per-thread bf16 B block (it only grows).
    static PACK16: RefCell<AlignedU16> = RefCell::new(Default::default());
}

fn with_pack16<R>(len: usize, f: impl FnOnce(&mut [u16]) -> R) -> R {
    let mut f = Some(f);
    let mut run = |b: &mut AlignedU16| {
        b.resize(len);
        (f.take().expect("called once"))(b.as_mut_slice())
    };
    PACK16.with(|cell| match cell.try_borrow_mut() {
        Ok(mut b) => run(&mut b),
        Err(_) => run(&mut Default::default()),
    })
}

/// The driver's task for bf16 weights: row units s0..s1 ([`ROWS`] rows each), column
/// strips q0..q1, all of k.
///
/// # Safety
/// As [`super::gemm`], and [`kernel`] is Some.
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn run_block(m: usize, n: usize, k: usize, a: &PackedLhsBf16, rhs: Rhs, out: Out, epi: &Epilogue, s0: usize, s1: usize, q0: usize, q1: usize) {
    let Some(kern) = kernel() else {
        unreachable!("bf16 weights are packed only when a bf16 kernel exists");
    };
    // k-blocks in whole tile rows (32), balanced; `DAP_BF16_KC` overrides the depth.
    let target = bf16_kc_target();
    let kc_max = k.div_ceil(k.div_ceil(target)).next_multiple_of(TILE_K);
    let b_len = if matches!(rhs, Rhs::Packed(_)) { 0 } else { (q1 - q0) * NR * kc_max };
    let strips = q1 - q0;
    with_pack(0, b_len, |_, bbuf| {
        with_pack16(strips * kc_max * NR, |b16| {
            #[cfg(target_arch = "x86_64")]
            if kern == Bf16Kernel::Amx {
                amx::configure();
            }
            let mut scratch = Scratch([0.0; ROWS * NR]);
            let mut k0 = 0;
            while k0 < k {
                let kc = kc_max.min(k - k0);
                let kcp = kc.next_multiple_of(TILE_K);
                let (b_base, b_stride) = pack_b_block(rhs, n, k, k0, kc, q0, q1, bbuf);
                for q in 0..strips {
                    convert_b(b_base.add(q * b_stride), kc, kcp, b16.as_mut_ptr().add(q * kcp * NR));
                }
                let first = k0 == 0;
                let last = k0 + kc == k;
                for u in s0..s1 {
                    let i0 = u * ROWS;
                    let rows = ROWS.min(m - i0);
                    for q in q0..q1 {
                        let j0 = q * NR;
                        let nr = NR.min(n - j0);
                        let b = b16.as_ptr().add((q - q0) * kcp * NR);
                        let (t0, t1) = (a.tile(2 * u, k0 / TILE_K), a.tile(2 * u + 1, k0 / TILE_K));
                        let chunks = kcp / TILE_K;
                        match kern {
                            #[cfg(target_arch = "x86_64")]
                            Bf16Kernel::Amx => amx::block(t0, t1, b, chunks, &mut scratch.0),
                            #[cfg(target_arch = "x86_64")]
                            Bf16Kernel::Avx512Bf16 => avx512::block(t0, t1, b, chunks, rows, &mut scratch.0),
                            #[cfg(not(target_arch = "x86_64"))]
                            _ => unreachable!(),
                        }
                        let args = EpiArgs {
                            c: out.at(i0, j0),
                            ldc: out.ldc,
                            rows,
                            nr,
                            load_c: !first || epi.accumulate,
                            finish: last,
                            scale_rows: epi.scale_rows.map_or(std::ptr::null(), |s| s.as_ptr().add(i0)),
                            bias_rows: epi.bias_rows.map_or(std::ptr::null(), |b| b.as_ptr().add(i0)),
                            bias_cols: epi.bias_cols.map_or(std::ptr::null(), |b| b.as_ptr().add(j0)),
                            act: epi.activation,
                        };
                        #[cfg(target_arch = "x86_64")]
                        avx512::epilogue(&scratch.0, &args);
                        #[cfg(not(target_arch = "x86_64"))]
                        let _ = args;
                    }
                }
                k0 += kc;
            }
            #[cfg(target_arch = "x86_64")]
            if kern == Bf16Kernel::Amx {
                amx::release();
            }
        })
    });
}

/// Depth of a bf16 k-block: twice the fp32 one (the same bytes of B) unless `DAP_BF16_KC`
/// says otherwise (read once).
fn bf16_kc_target() -> usize {
    static KC16: OnceLock<usize> = OnceLock::new();
    *KC16.get_or_init(|| std::env::var("DAP_BF16_KC").ok().and_then(|v| v.parse().ok()).filter(|&v: &usize| v > 0).unwrap_or_else(|| 2 * kc_target()))
}

/// The 32 x 32 fp32 result of one kernel call, rows NR floats apart.
#[repr(C, align(64))]
struct Scratch([f32; ROWS * NR]);

struct EpiArgs {
    c: *mut f32,
    ldc: usize,
    rows: usize,
    nr: usize,
    load_c: bool,
    finish: bool,
    scale_rows: *const f32,
    bias_rows: *const f32,
    bias_cols: *const f32,
    act: Activation,
}

/// One fp32 B strip (kc rows of NR, as the fp32 packers write it) to bf16 k-pairs
/// `[kcp/2][NR][2]`, zero past kc.
///
/// # Safety
/// `src` holds kc * NR floats, `dst` kcp * NR u16; a bf16 kernel exists.
unsafe fn convert_b(src: *const f32, kc: usize, kcp: usize, dst: *mut u16) {
    #[cfg(target_arch = "x86_64")]
    avx512::convert_b(src, kc, kcp, dst);
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (src, kc, kcp, dst);
}

/// `y (m, n) = act(x (m, k) @ w^T + bias)` for a bf16 weight (n, kp) row-major with k
/// zero-padded to `kp` (a multiple of 32) ([`Bf16Rows`]): 4 x 4 blocks of `vdpbf16ps`
/// dot products, x rounded to bf16 first. Memory-bound on w (half the bytes of fp32).
pub(crate) fn gemm_nt_bf16(x: &[f32], m: usize, w: &Bf16Rows, bias: Option<&[f32]>, act: Activation, y: &mut [f32]) {
    let (n, k, kp) = (w.n, w.k, w.kp);
    assert!(x.len() == m * k && y.len() == m * n && bias.is_none_or(|b| b.len() == n), "gemm_nt_bf16: lengths");
    let mut xb = vec![0u16; m * kp];
    for i in 0..m {
        for p in 0..k {
            xb[i * kp + p] = to_bf16(x[i * k + p]);
        }
    }
    let nb = n.div_ceil(4);
    let yp = SendMut(y.as_mut_ptr());
    let wd = w.data.as_slice();
    let block = |j: usize| {
        let n0 = j * 4;
        let nn = 4.min(n - n0);
        let mut i0 = 0;
        while i0 < m {
            let mm = 4.min(m - i0);
            let mut acc = [[0.0f32; 4]; 4];
            #[cfg(target_arch = "x86_64")]
            // SAFETY: a bf16 kernel exists (the weight was converted only then); rows in bounds.
            unsafe {
                avx512::dot_block(xb.as_ptr().add(i0 * kp), wd.as_ptr().add(n0 * kp), kp, mm, nn, &mut acc)
            };
            for (i, row) in acc.iter().enumerate().take(mm) {
                for (jj, &v) in row.iter().enumerate().take(nn) {
                    let v = v + bias.map_or(0.0, |b| b[n0 + jj]);
                    // SAFETY: (i0 + i, n0 + jj) is inside y; blocks write disjoint columns.
                    unsafe { *yp.ptr().add((i0 + i) * n + n0 + jj) = act.apply(v) };
                }
            }
            i0 += 4;
        }
    };
    if n * kp >= 1 << 20 && rayon::current_num_threads() > 1 && rayon::current_thread_index().is_none() {
        let chunk = nb.div_ceil(8 * rayon::current_num_threads()).max(1);
        (0..nb.div_ceil(chunk)).into_par_iter().with_max_len(1).for_each(|c| (c * chunk..((c + 1) * chunk).min(nb)).for_each(block));
    } else {
        (0..nb).for_each(block);
    }
}

/// A (n, k) weight rounded to bf16, rows padded to `kp` = k rounded up to 32.
#[derive(Clone)]
pub struct Bf16Rows {
    data: AlignedU16,
    n: usize,
    k: usize,
    kp: usize,
}

impl std::fmt::Debug for Bf16Rows {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Bf16Rows({}x{})", self.n, self.k)
    }
}

impl Bf16Rows {
    pub fn new(w: &[f32], n: usize, k: usize) -> Self {
        assert_eq!(w.len(), n * k, "Bf16Rows: {} elements for {n}x{k}", w.len());
        let kp = k.next_multiple_of(TILE_K);
        let mut data = AlignedU16::with_len(n * kp);
        let d = data.as_mut_slice();
        for j in 0..n {
            for p in 0..k {
                d[j * kp + p] = to_bf16(w[j * k + p]);
            }
        }
        Self { data, n, k, kp }
    }
    pub fn rows(&self) -> usize {
        self.n
    }
    pub fn depth(&self) -> usize {
        self.k
    }
    pub fn bytes(&self) -> usize {
        self.data.as_slice().len() * 2
    }
}

#[cfg(target_arch = "x86_64")]
mod amx {
    use std::arch::asm;

    use super::{ROWS, TILE_K, TILE_M};
    use crate::ops::gemm::NR;

    /// Palette 1; tmm0-3 C (16 rows x 16 fp32), tmm4-5 A (16 x 32 bf16), tmm6-7 B (16
    /// k-pairs x 16 columns): all 16 rows of 64 bytes.
    #[repr(C, align(64))]
    struct TileConfig([u8; 64]);

    /// Loads the tile configuration on this thread (per task: rayon may move work).
    pub(super) fn configure() {
        let mut cfg = TileConfig([0; 64]);
        cfg.0[0] = 1;
        for t in 0..8 {
            cfg.0[16 + 2 * t] = 64;
            cfg.0[48 + t] = 16;
        }
        // SAFETY: AMX was detected and permitted (`kernel()`); the config is 64 valid bytes.
        unsafe { asm!("ldtilecfg [{0}]", in(reg) cfg.0.as_ptr(), options(nostack, readonly)) };
    }

    /// Frees the tile state (a context switch then saves 8 KiB less).
    pub(super) fn release() {
        // SAFETY: AMX is in use on this thread (configure ran).
        unsafe { asm!("tilerelease", options(nostack, nomem)) };
    }

    /// scratch (32 x 32 fp32, rows NR apart) = [A tile strip t0; t1] (chunks x 32 k) @ B.
    ///
    /// # Safety
    /// `configure` ran on this thread; t0/t1 point at `chunks` consecutive A tiles (1 KiB
    /// each), b at `chunks * 16` k-pair rows of 128 bytes.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn block(t0: *const u16, t1: *const u16, b: *const u16, chunks: usize, scratch: &mut [f32; ROWS * NR]) {
        let (sa, sb) = (TILE_K * 2, NR * 4);
        asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3", options(nostack, nomem));
        for c in 0..chunks {
            let a0 = t0.add(c * TILE_M * TILE_K);
            let a1 = t1.add(c * TILE_M * TILE_K);
            let bb = b.add(c * (TILE_K / 2) * NR * 2);
            asm!(
                "tileloadd tmm4, [{a0} + {sa}*1]",
                "tileloadd tmm5, [{a1} + {sa}*1]",
                "tileloadd tmm6, [{b} + {sb}*1]",
                "tileloadd tmm7, [{b} + {sb}*1 + 64]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                a0 = in(reg) a0,
                a1 = in(reg) a1,
                b = in(reg) bb,
                sa = in(reg) sa,
                sb = in(reg) sb,
                options(nostack, readonly),
            );
        }
        let s = scratch.as_mut_ptr();
        asm!(
            "tilestored [{s} + {st}*1], tmm0",
            "tilestored [{s} + {st}*1 + 64], tmm1",
            "tilestored [{s2} + {st}*1], tmm2",
            "tilestored [{s2} + {st}*1 + 64], tmm3",
            s = in(reg) s,
            s2 = in(reg) s.add(TILE_M * NR),
            st = in(reg) NR * 4,
            options(nostack),
        );
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::{EpiArgs, ROWS, TILE_K, TILE_M};
    use crate::ops::activation::Activation;
    use crate::ops::gemm::NR;

    #[inline(always)]
    unsafe fn bh(v: __m512i) -> __m512bh {
        std::mem::transmute::<__m512i, __m512bh>(v)
    }

    /// Two fp32 rows (16 columns each) to one zmm of 16 (row0, row1) bf16 pairs.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bf16,avx512bw")]
    unsafe fn pair(r0: __m512, r1: __m512) -> __m512i {
        let lo = _mm512_cvtepu16_epi32(std::mem::transmute::<__m256bh, __m256i>(_mm512_cvtneps_pbh(r0)));
        let hi = _mm512_cvtepu16_epi32(std::mem::transmute::<__m256bh, __m256i>(_mm512_cvtneps_pbh(r1)));
        _mm512_or_si512(lo, _mm512_slli_epi32::<16>(hi))
    }

    #[target_feature(enable = "avx512f,avx512bf16,avx512bw")]
    pub(super) unsafe fn convert_b(src: *const f32, kc: usize, kcp: usize, dst: *mut u16) {
        let zero = _mm512_setzero_ps();
        let row = |r: usize, h: usize| if r < kc { _mm512_loadu_ps(src.add(r * NR + 16 * h)) } else { zero };
        for p in 0..kcp / 2 {
            for h in 0..2 {
                let v = pair(row(2 * p, h), row(2 * p + 1, h));
                _mm512_storeu_si512(dst.add(p * 2 * NR + 32 * h) as *mut _, v);
            }
        }
    }

    /// scratch rows 0..rows (<= 32) = A rows @ B over `chunks` x 32 k: 8 rows x 32 columns
    /// per pass (16 accumulators), A pairs broadcast from the tile layout.
    #[target_feature(enable = "avx512f,avx512bf16,avx512bw")]
    pub(super) unsafe fn block(t0: *const u16, t1: *const u16, b: *const u16, chunks: usize, rows: usize, scratch: &mut [f32; ROWS * NR]) {
        for pass in 0..rows.div_ceil(8) {
            let r0 = pass * 8;
            let (t, tr) = if r0 < TILE_M { (t0, r0) } else { (t1, r0 - TILE_M) };
            let mut c0 = [_mm512_setzero_ps(); 8];
            let mut c1 = [_mm512_setzero_ps(); 8];
            for c in 0..chunks {
                let a = t.add(c * TILE_M * TILE_K + tr * TILE_K) as *const i32;
                let bc = b.add(c * (TILE_K / 2) * NR * 2);
                for p in 0..TILE_K / 2 {
                    let b0 = bh(_mm512_loadu_si512(bc.add(p * 2 * NR) as *const _));
                    let b1 = bh(_mm512_loadu_si512(bc.add(p * 2 * NR + 32) as *const _));
                    for i in 0..8 {
                        let ai = bh(_mm512_set1_epi32(*a.add(i * TILE_K / 2 + p)));
                        c0[i] = _mm512_dpbf16_ps(c0[i], ai, b0);
                        c1[i] = _mm512_dpbf16_ps(c1[i], ai, b1);
                    }
                }
            }
            for i in 0..8 {
                _mm512_storeu_ps(scratch.as_mut_ptr().add((r0 + i) * NR), c0[i]);
                _mm512_storeu_ps(scratch.as_mut_ptr().add((r0 + i) * NR + 16), c1[i]);
            }
        }
    }

    /// `out[i][j] = dot(x[i], w[j])` over kp (a multiple of 32) bf16 values.
    #[target_feature(enable = "avx512f,avx512bf16,avx512bw")]
    pub(super) unsafe fn dot_block(x: *const u16, w: *const u16, kp: usize, mm: usize, nn: usize, out: &mut [[f32; 4]; 4]) {
        let mut acc = [[_mm512_setzero_ps(); 4]; 4];
        let xr: [*const u16; 4] = std::array::from_fn(|i| x.add(if i < mm { i * kp } else { 0 }));
        let wr: [*const u16; 4] = std::array::from_fn(|j| w.add(if j < nn { j * kp } else { 0 }));
        let mut p = 0;
        while p < kp {
            let wv: [__m512bh; 4] = std::array::from_fn(|j| bh(_mm512_loadu_si512(wr[j].add(p) as *const _)));
            for i in 0..4 {
                let xv = bh(_mm512_loadu_si512(xr[i].add(p) as *const _));
                for j in 0..4 {
                    acc[i][j] = _mm512_dpbf16_ps(acc[i][j], xv, wv[j]);
                }
            }
            p += 32;
        }
        for i in 0..4 {
            for j in 0..4 {
                out[i][j] = _mm512_reduce_add_ps(acc[i][j]);
            }
        }
    }

    /// C rows of the block from the scratch tile: (+ C), and on the last k-block row scale,
    /// biases, activation.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn epilogue(scratch: &[f32; ROWS * NR], p: &EpiArgs) {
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
        for i in 0..p.rows {
            let row = p.c.add(i * p.ldc);
            let mut v0 = _mm512_loadu_ps(scratch.as_ptr().add(i * NR));
            let mut v1 = _mm512_loadu_ps(scratch.as_ptr().add(i * NR + 16));
            if p.load_c {
                v0 = _mm512_add_ps(v0, _mm512_maskz_loadu_ps(m0, row));
                v1 = _mm512_add_ps(v1, _mm512_maskz_loadu_ps(m1, row.add(16)));
            }
            if p.finish {
                if !p.scale_rows.is_null() {
                    let s = _mm512_set1_ps(*p.scale_rows.add(i));
                    v0 = _mm512_mul_ps(v0, s);
                    v1 = _mm512_mul_ps(v1, s);
                }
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
                    Activation::Relu => {
                        v0 = _mm512_max_ps(v0, zero);
                        v1 = _mm512_max_ps(v1, zero);
                    }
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::gemm::{gemm, Lhs};

    fn pseudo(len: usize, seed: usize) -> Vec<f32> {
        (0..len).map(|i| (((i * 2654435761 + seed * 97) % 1000) as f32 / 500.0) - 1.0).collect()
    }

    /// fp64 product of the bf16-rounded operands: what the kernels must reproduce up to
    /// fp32 accumulation order.
    fn rounded_naive(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> Vec<f32> {
        let r = |v: f32| from_bf16(to_bf16(v)) as f64;
        let mut c = vec![0.0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                c[i * n + j] = (0..k).map(|p| r(a[i * k + p]) * r(b[p * n + j])).sum::<f64>() as f32;
            }
        }
        c
    }

    #[test]
    fn rounding_is_nearest_even() {
        assert_eq!(to_bf16(1.0), 0x3f80);
        // 1 + 2^-8 is halfway between bf16 1.0 and 1.0078125: ties to even (1.0).
        assert_eq!(to_bf16(1.0 + 1.0 / 256.0), 0x3f80);
        assert_eq!(to_bf16(1.0 + 3.0 / 256.0), 0x3f82);
        assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
        assert_eq!(from_bf16(to_bf16(f32::INFINITY)), f32::INFINITY);
        assert_eq!(from_bf16(to_bf16(-2.5)), -2.5);
    }

    /// Both kernels (AMX where present, AVX512-BF16 always with the feature) against the
    /// rounded reference, over shapes with row / column / depth tails and k-blocks.
    #[test]
    fn kernels_match_rounded_reference() {
        let Some(native) = kernel() else {
            crate::test_support::skip("ops::gemm::bf16::kernels_match_rounded_reference", &format!("no AVX512-BF16 on this CPU ({})", cpu_summary()));
            return;
        };
        let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap();
        for &(m, k, n) in &[(1, 1, 1), (5, 7, 3), (16, 32, 32), (33, 100, 70), (64, 600, 96), (70, 1100, 45)] {
            let a = pseudo(m * k, 1);
            let b = pseudo(k * n, 2);
            let want = rounded_naive(&a, &b, m, k, n);
            let pa = PackedLhsBf16::new(&a, m, k);
            let bias = pseudo(m, 3);
            let scale = pseudo(m, 4);
            for par in [false, true] {
                let mut c = vec![f32::NAN; m * n];
                let epi = Epilogue { bias_rows: Some(&bias), scale_rows: Some(&scale), activation: Activation::LeakyRelu(0.1), ..Default::default() };
                pool.install(|| unsafe { gemm(m, n, k, Lhs::PackedBf16(&pa), Rhs::RowMajor { data: &b, ldb: n }, Out::matrix(c.as_mut_ptr(), n), &epi, par) });
                for i in 0..m {
                    for j in 0..n {
                        let v = want[i * n + j] * scale[i] + bias[i];
                        let v = if v < 0.0 { 0.1 * v } else { v };
                        let got = c[i * n + j];
                        assert!((got - v).abs() <= 1e-4 * (1.0 + k as f32).sqrt() * (1.0 + v.abs()), "{native:?} {m}x{k}x{n} ({i},{j}): {got} vs {v}");
                    }
                }
            }
        }
        // The AVX512-BF16 kernel against the AMX one, on the same tiles (only AMX CPUs have both).
        if native != Bf16Kernel::Amx {
            crate::test_support::skip("ops::gemm::bf16::kernels_match_rounded_reference (AVX512-BF16 vs AMX part)", &format!("no AMX on this CPU ({})", cpu_summary()));
        } else {
            let (m, k, n) = (32, 96, 32);
            let a = pseudo(m * k, 5);
            let b = pseudo(k * n, 6);
            let pa = PackedLhsBf16::new(&a, m, k);
            let mut bp = vec![0.0f32; k * NR];
            for p in 0..k {
                bp[p * NR..p * NR + n].copy_from_slice(&b[p * n..(p + 1) * n]);
            }
            let mut b16 = vec![0u16; k * NR];
            let mut s1 = Scratch([0.0; ROWS * NR]);
            let mut s2 = Scratch([0.0; ROWS * NR]);
            unsafe {
                convert_b(bp.as_ptr(), k, k, b16.as_mut_ptr());
                avx512::block(pa.tile(0, 0), pa.tile(1, 0), b16.as_ptr(), k / TILE_K, m, &mut s1.0);
                amx::configure();
                amx::block(pa.tile(0, 0), pa.tile(1, 0), b16.as_ptr(), k / TILE_K, &mut s2.0);
                amx::release();
            }
            let d = s1.0.iter().zip(&s2.0).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
            assert!(d < 1e-3, "avx512_bf16 vs amx: {d}");
        }
    }

    #[test]
    fn small_rows_dot_matches_rounded_reference() {
        if kernel().is_none() {
            crate::test_support::skip("ops::gemm::bf16::small_rows_dot_matches_rounded_reference", &format!("no AVX512-BF16 on this CPU ({})", cpu_summary()));
            return;
        }
        for &(m, k, n) in &[(1, 5, 3), (3, 64, 9), (10, 300, 17)] {
            let x = pseudo(m * k, 7);
            let w = pseudo(n * k, 8);
            let wt: Vec<f32> = (0..k * n).map(|i| w[(i % n) * k + i / n]).collect();
            let want = rounded_naive(&x, &wt, m, k, n);
            let bias = pseudo(n, 9);
            let mut y = vec![f32::NAN; m * n];
            gemm_nt_bf16(&x, m, &Bf16Rows::new(&w, n, k), Some(&bias), Activation::Identity, &mut y);
            for i in 0..m * n {
                let v = want[i] + bias[i % n];
                assert!((y[i] - v).abs() < 1e-3 * (1.0 + v.abs()), "{m}x{k}x{n} [{i}]: {} vs {v}", y[i]);
            }
        }
    }
}
