//! fp32 micro-kernels (AVX-512F): the MR x NR tile of the blocked product and the few-row
//! dot-product kernel of `x @ W^T`.

use rayon::prelude::*;

use crate::ops::activation::Activation;

pub(super) struct KernelArgs {
    pub(super) kc: usize,
    pub(super) a: *const f32,
    pub(super) b: *const f32,
    pub(super) c: *mut f32,
    pub(super) ldc: usize,
    pub(super) nr: usize,
    pub(super) load_c: bool,
    pub(super) finish: bool,
    pub(super) bias_rows: *const f32,
    pub(super) bias_cols: *const f32,
    pub(super) act: Activation,
}

#[inline]
pub(super) unsafe fn kernel(mr: usize, a: &KernelArgs) {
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

    use super::KernelArgs;
    use crate::ops::gemm::{lanes, MR, NR};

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


/// Up to this many rows a `x @ W^T` product reads W (n, k) in place with dot products
/// ([`gemm_nt_small`]); more rows amortise packing W once.
pub const SMALL_M: usize = 16;

/// `y (m, n) = x (m, k) @ w^T + bias` with torch's (n, k) weight read in place: 4 x 4
/// blocks of dot products over k (AVX-512), for few rows (the stream's single pair, the
/// window's 10 pairs). Memory-bound on w, which is read once per 4 rows of x. `y` rows are
/// `ldy` apart.
///
/// # Safety
/// Requires [`super::enabled`]; slices hold (m, k), (n, k), (m, ldy >= n) and bias n elements.
#[allow(clippy::too_many_arguments)]
pub unsafe fn gemm_nt_small(m: usize, n: usize, k: usize, x: &[f32], w: &[f32], bias: Option<&[f32]>, act: Activation, y: &mut [f32], ldy: usize) {
    debug_assert!(x.len() >= m * k && w.len() >= n * k && y.len() >= (m.max(1) - 1) * ldy + n);
    let nb = n.div_ceil(4);
    let yp = super::SendMut(y.as_mut_ptr());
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