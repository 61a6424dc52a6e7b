//! The one place that calls the `gemm` crate: the portable backend (`ops::gemm::Backend::
//! Portable`: conv via im2col, `x @ W^T` through `gemm::linear_into`) and attention's
//! per-head products on every backend. The AVX-512 products do not come here (see
//! `ops::gemm`). [`matmul_into`] checks slice lengths so that the unsafe call below is
//! always in bounds.

use gemm::Parallelism;

use crate::error::{Error, Result};

/// Layout of the right operand of `lhs (m, k) @ rhs (k, n)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RhsLayout {
    /// Stored row-major as (k, n).
    RowMajor,
    /// Stored row-major as (n, k) and used transposed: PyTorch's `Linear.weight` (out, in)
    /// and the keys of attention, with no copy.
    Transposed,
}

/// Below this many multiply-adds a product runs on the calling thread: splitting a tiny
/// product over rayon costs more than it saves (and callers often already run in parallel).
const PARALLEL_MIN_FLOPS: usize = 1 << 18;

fn parallelism(m: usize, n: usize, k: usize) -> Parallelism {
    let threads = rayon::current_num_threads();
    if threads > 1 && m.saturating_mul(n).saturating_mul(k) >= PARALLEL_MIN_FLOPS && rayon::current_thread_index().is_none() {
        Parallelism::Rayon(threads)
    } else {
        Parallelism::None
    }
}

/// `out (m, n) = lhs (m, k) @ rhs` (or `out += ...` when `accumulate`), all row-major.
///
/// Runs multithreaded for large products when called from outside a rayon worker; inside a
/// worker (e.g. per-head attention already split over rayon) it stays single-threaded.
#[allow(clippy::too_many_arguments)]
pub fn matmul_into(
    lhs: &[f32],
    rhs: &[f32],
    out: &mut [f32],
    m: usize,
    k: usize,
    n: usize,
    rhs_layout: RhsLayout,
    accumulate: bool,
) -> Result<()> {
    if lhs.len() != m * k || rhs.len() != k * n || out.len() != m * n {
        return Err(Error::shape(
            "matmul",
            format!(
                "lhs {} (want {m}x{k}), rhs {} (want {k}x{n}), out {} (want {m}x{n})",
                lhs.len(),
                rhs.len(),
                out.len()
            ),
        ));
    }
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        if !accumulate {
            out.fill(0.0);
        }
        return Ok(());
    }
    let (rhs_cs, rhs_rs) = match rhs_layout {
        RhsLayout::RowMajor => (1isize, n as isize),
        RhsLayout::Transposed => (k as isize, 1isize),
    };
    // SAFETY: the slice lengths were checked above against (m, k, n) and the strides
    // describe row-major (m, k), (k, n) / (n, k) and (m, n) matrices inside those slices.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            out.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.as_ptr(),
            1,
            k as isize,
            rhs.as_ptr(),
            rhs_cs,
            rhs_rs,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            parallelism(m, n, k),
        );
    }
    Ok(())
}

/// `dst = lhs (m, k) @ rhs (k, n)` where rhs rows are `rhs_rs` apart and dst rows
/// `dst_rs` apart: lets a conv write one block of output columns in place.
///
/// # Safety
/// `dst` must be valid for writes of `n` elements at `dst + i * dst_rs` for every row
/// `i < m`, and nothing else may access those elements during the call.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn matmul_strided(
    lhs: &[f32],
    rhs: &[f32],
    rhs_rs: usize,
    dst: *mut f32,
    dst_rs: usize,
    m: usize,
    k: usize,
    n: usize,
) -> Result<()> {
    let rhs_needed = if k == 0 || n == 0 { 0 } else { (k - 1) * rhs_rs + n };
    if lhs.len() != m * k || rhs.len() < rhs_needed || rhs_rs < n {
        return Err(Error::shape(
            "matmul",
            format!("lhs {} (want {m}x{k}), rhs {} (want {k}x{n} with row stride {rhs_rs})", lhs.len(), rhs.len()),
        ));
    }
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        for i in 0..m {
            std::slice::from_raw_parts_mut(dst.add(i * dst_rs), n).fill(0.0);
        }
        return Ok(());
    }
    // SAFETY: lhs/rhs bounds checked above; dst validity is the caller's contract.
    gemm::gemm(
        m,
        n,
        k,
        dst,
        1,
        dst_rs as isize,
        false,
        lhs.as_ptr(),
        1,
        k as isize,
        rhs.as_ptr(),
        1,
        rhs_rs as isize,
        1.0f32,
        1.0f32,
        false,
        false,
        false,
        parallelism(m, n, k),
    );
    Ok(())
}

/// Allocating form of [`matmul_into`].
pub fn matmul(lhs: &[f32], rhs: &[f32], m: usize, k: usize, n: usize, rhs_layout: RhsLayout) -> Result<Vec<f32>> {
    let mut out = vec![0.0f32; m * n];
    matmul_into(lhs, rhs, &mut out, m, k, n, rhs_layout, false)?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(a: &[f32], b: &[f32], m: usize, k: usize, n: usize, layout: RhsLayout) -> Vec<f32> {
        let mut out = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                out[i * n + j] = (0..k)
                    .map(|p| {
                        let bv = match layout {
                            RhsLayout::RowMajor => b[p * n + j],
                            RhsLayout::Transposed => b[j * k + p],
                        };
                        a[i * k + p] * bv
                    })
                    .sum();
            }
        }
        out
    }

    #[test]
    fn matches_naive_both_layouts_and_sizes() {
        for &(m, k, n) in &[(1, 1, 1), (3, 5, 7), (17, 33, 9), (70, 80, 90)] {
            let a: Vec<f32> = (0..m * k).map(|i| ((i * 7) % 13) as f32 - 6.0).collect();
            let b: Vec<f32> = (0..k * n).map(|i| ((i * 5) % 11) as f32 - 5.0).collect();
            for layout in [RhsLayout::RowMajor, RhsLayout::Transposed] {
                let got = matmul(&a, &b, m, k, n, layout).unwrap();
                let want = naive(&a, &b, m, k, n, layout);
                let d = got.iter().zip(&want).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
                assert!(d < 1e-3, "{m}x{k}x{n} {layout:?}: {d}");
            }
        }
    }

    #[test]
    fn accumulate_adds_and_lengths_are_checked() {
        let mut out = vec![1.0; 4];
        matmul_into(&[1.0, 2.0], &[3.0, 4.0], &mut out, 2, 1, 2, RhsLayout::RowMajor, true).unwrap();
        assert_eq!(out, vec![4.0, 5.0, 7.0, 9.0]);
        assert!(matmul(&[1.0; 5], &[1.0; 6], 2, 3, 2, RhsLayout::RowMajor).is_err());
    }
}
