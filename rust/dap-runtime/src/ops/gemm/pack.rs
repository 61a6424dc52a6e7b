//! Operand packing: aligned buffers, the packed A / B layouts of the fp32 kernel, the right
//! operand [`Rhs`] and the packing of one B block, the per-thread packing buffers, and the
//! AVX-512 im2col runs a conv packs B with.

use std::cell::RefCell;
use std::sync::OnceLock;

use rayon::prelude::*;

use super::{cpu_avx512, strip_rows, RhsPacker, SendMut, KC, MR, NR};

/// The right operand of [`gemm`](super::gemm).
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

/// A 64-byte aligned f32 buffer (vector loads never split cache lines).
#[derive(Clone, Default)]
pub(crate) struct AlignedBuf {
    v: Vec<f32>,
    off: usize,
    len: usize,
}

impl AlignedBuf {
    pub(crate) fn with_len(len: usize) -> Self {
        let mut b = Self::default();
        b.resize(len);
        b
    }

    /// At least `len` floats (contents unspecified after growth).
    pub(crate) fn resize(&mut self, len: usize) {
        if self.v.len() < len + 16 {
            self.v = vec![0.0; len + 16];
            self.off = (64 - (self.v.as_ptr() as usize % 64)) % 64 / 4;
        }
        self.len = len;
    }

    pub(crate) fn as_mut_slice(&mut self) -> &mut [f32] {
        &mut self.v[self.off..self.off + self.len]
    }

    pub(crate) fn as_slice(&self) -> &[f32] {
        &self.v[self.off..self.off + self.len]
    }
}


/// A left operand (m, k) packed in strips (see `strip_rows`) of at most [`MR`] rows: row
/// i of strip s, depth kk at `(s*k + kk)*MR + i`, zero-padded to MR rows. Conv weights
/// (cout, cin*kh*kw) are packed once at load.
#[derive(Clone)]
pub struct PackedLhs {
    pub(super) buf: AlignedBuf,
    pub(super) m: usize,
    pub(super) k: usize,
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

    /// Multiplies row i by `s[i]` in place: a BatchNorm folded after packing gives the
    /// same floats as folding the unpacked weight (`w * s`, one rounding either way).
    pub fn scale_rows(&mut self, s: &[f32]) {
        assert_eq!(s.len(), self.m, "PackedLhs::scale_rows: {} scales for {} rows", s.len(), self.m);
        let (m, k) = (self.m, self.k);
        let buf = self.buf.as_mut_slice();
        for st in 0..m.div_ceil(MR) {
            let (r0, rows) = strip_rows(m, st);
            for kk in 0..k {
                for i in 0..rows {
                    buf[(st * k + kk) * MR + i] *= s[r0 + i];
                }
            }
        }
    }

    /// Bytes held (memory accounting).
    pub fn bytes(&self) -> usize {
        self.buf.as_slice().len() * 4
    }
}

/// A right operand (k, n) packed in strips of [`NR`] columns: element (kk, s*NR + j) at
/// `(s*k + kk)*NR + j`, zero columns past `n`. `Linear` packs its (out, in) weight as
/// (k = in, n = out).
#[derive(Clone)]
pub struct PackedRhs {
    pub(super) buf: AlignedBuf,
    pub(super) k: usize,
    pub(super) n: usize,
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

    /// An empty operand to be filled in the packed layout by its producer (a Winograd
    /// transform writes its tiles straight into it): no packing copy.
    pub(crate) fn empty() -> Self {
        Self { buf: AlignedBuf::default(), k: 0, n: 0 }
    }

    /// Reshapes to (k, n) (the buffer only grows) and returns the packed floats to fill:
    /// element (kk, j) at `(j / NR * k + kk) * NR + j % NR`, columns past n included
    /// (the kernel reads them; their results are never stored).
    pub(crate) fn fill(&mut self, k: usize, n: usize) -> &mut [f32] {
        self.buf.resize(n.div_ceil(NR) * k * NR);
        self.k = k;
        self.n = n;
        self.buf.as_mut_slice()
    }
}

/// Fills packed A strips `s0..s1` of an m-row operand, depth `k0..k0+kc`, from row-major
/// `a` with row stride `lda`: row i of strip s at `dst[((s - s0)*kc + kk)*MR + i]`.
#[allow(clippy::too_many_arguments)]
pub(super) fn pack_lhs_rows(a: &[f32], lda: usize, m: usize, s0: usize, s1: usize, k0: usize, kc: usize, dst: &mut [f32]) {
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
pub(super) fn pack_rhs_transposed(w: &[f32], ldw: usize, _n: usize, k0: usize, kc: usize, n0: usize, cnt: usize, dst: &mut [f32]) {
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
pub(super) fn pack_rhs_rowmajor(b: &[f32], ldb: usize, k0: usize, kc: usize, n0: usize, cnt: usize, dst: &mut [f32]) {
    for kk in 0..kc {
        let d = &mut dst[kk * NR..(kk + 1) * NR];
        d[..cnt].copy_from_slice(&b[(k0 + kk) * ldb + n0..][..cnt]);
        d[cnt..].fill(0.0);
    }
}

thread_local! {
    /// Per-thread packing buffers (A block, B block); they only grow.
    static PACK: RefCell<(AlignedBuf, AlignedBuf)> = RefCell::new(Default::default());
}

pub(super) fn with_pack<R>(a_len: usize, b_len: usize, f: impl FnOnce(&mut [f32], &mut [f32]) -> R) -> R {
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

/// All of B (k, n) in the [`PackedRhs`] layout, packed in parallel (strip x k-block jobs).
pub(super) fn pack_rhs_shared(k: usize, n: usize, rhs: Rhs) -> PackedRhs {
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


/// Packs the B block of column strips q0..q1 at depth k0..k0+kc (fp32, [`NR`]-strips)
/// unless `rhs` is already packed: (pointer to strip q0, strip stride).
///
/// # Safety
/// As [`gemm`](super::gemm); `bbuf` holds `(q1 - q0) * kc * NR` floats unless `rhs` is packed.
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


/// `dst[t] = row[ix0 + t * stride]` for t < dst.len() (<= 32), zero where `ix0 + t * stride`
/// is outside the row (a conv's zero padding).
#[inline]
pub(crate) fn pack_run(dst: &mut [f32], row: &[f32], ix0: isize, stride: usize, shift: f32) {
    #[cfg(target_arch = "x86_64")]
    // The CPU, not the backend: a packed conv (built for AVX-512) packs its columns here
    // on rayon's threads, where a with_backend override of the loading thread is not seen.
    if (stride == 1 || stride == 2) && dst.len() <= 32 && cpu_avx512() {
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
    if (seg.sw == 1 || seg.sw == 2) && seg.len <= NR && cpu_avx512() {
        avx512::im2col_segment(seg, dst);
        return true;
    }
    let _ = (seg, dst);
    false
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx512 {
    use std::arch::x86_64::*;

    use super::NR;
    use crate::ops::gemm::lanes;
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

}