//! `nn.Linear`: `y = x @ W^T + b` with torch's (out, in) weight used in place (gemm reads
//! it transposed through strides, so loading never copies or transposes weights).

use crate::error::{Error, Result};
use crate::ops::activation::Activation;
use crate::ops::matmul::{matmul_into, RhsLayout};
use crate::ops::sgemm::{self, Epilogue, LazyPacked, Lhs, Out, Rhs};
use crate::tensor::Tensor;
use crate::weights::Scope;

#[derive(Clone, Debug)]
pub struct Linear {
    /// (out, in)
    weight: Tensor,
    bias: Option<Vec<f32>>,
    /// The weight packed for the AVX-512 kernel, built on the first product with more
    /// than `sgemm::SMALL_M` rows.
    pub(crate) packed: LazyPacked,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Vec<f32>>) -> Result<Self> {
        let s = weight.expect_rank("Linear::new", 2)?;
        if let Some(b) = &bias {
            if b.len() != s[0] {
                return Err(Error::shape("Linear::new", format!("bias {} for {} outputs", b.len(), s[0])));
            }
        }
        Ok(Self { weight, bias, packed: LazyPacked::default() })
    }

    /// Reads `weight` (out, in) and, when `bias`, `bias` (out,) from `scope`.
    pub fn load(scope: &Scope, inp: usize, out: usize, bias: bool) -> Result<Self> {
        let w = scope.get("weight", &[out, inp]);
        let b = if bias { Some(scope.get("bias", &[out]).into_data()) } else { None };
        Self::new(w, b)
    }

    pub fn in_features(&self) -> usize {
        self.weight.shape()[1]
    }
    pub fn out_features(&self) -> usize {
        self.weight.shape()[0]
    }
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }
    pub fn bias(&self) -> Option<&[f32]> {
        self.bias.as_deref()
    }

    /// (..., in) -> (..., out).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_act(x, Activation::Identity)
    }

    /// (..., in) -> act((..., out)), the activation fused into the bias pass.
    pub fn forward_act(&self, x: &Tensor, act: Activation) -> Result<Tensor> {
        let (inp, out) = (self.in_features(), self.out_features());
        if x.rank() == 0 || x.last_dim() != inp {
            return Err(Error::shape("Linear", format!("input {:?}, in_features {inp}", x.shape())));
        }
        let rows = x.num_rows();
        let mut y = vec![0.0f32; rows * out];
        if sgemm::enabled() {
            linear_fast(x.data(), self.weight.data(), self.bias.as_deref(), act, rows, inp, out, &mut y, Some(&self.packed));
        } else {
            linear_rows(x.data(), self.weight.data(), self.bias.as_deref(), rows, inp, out, &mut y)?;
            if act != Activation::Identity {
                act.apply_slice(&mut y);
            }
        }
        let mut shape = x.shape().to_vec();
        if let Some(last) = shape.last_mut() {
            *last = out;
        }
        Tensor::new(y, &shape)
    }
}

/// The AVX-512 form of [`linear_rows`] (requires `sgemm::enabled()`, lengths checked by
/// the caller): few rows read `w` in place, more rows use `w` packed (once, in `packed`,
/// or per call without it) with bias and activation in the kernel's epilogue.
#[allow(clippy::too_many_arguments)]
pub(crate) fn linear_fast(x: &[f32], w: &[f32], bias: Option<&[f32]>, act: Activation, rows: usize, inp: usize, out: usize, y: &mut [f32], packed: Option<&LazyPacked>) {
    debug_assert!(sgemm::enabled() && x.len() == rows * inp && w.len() == out * inp && y.len() == rows * out);
    let epi = Epilogue { bias_cols: bias, activation: act, ..Default::default() };
    // SAFETY: enabled() holds; the slices have the extents stated above.
    unsafe {
        if rows <= sgemm::SMALL_M {
            sgemm::gemm_nt_small(rows, out, inp, x, w, bias, act, y, out);
        } else {
            let rhs = match packed {
                Some(p) => Rhs::Packed(p.get(w, out, inp)),
                None => Rhs::Transposed { data: w, ldb: inp },
            };
            sgemm::gemm(rows, out, inp, Lhs::RowMajor { data: x, lda: inp }, rhs, Out::matrix(y.as_mut_ptr(), out), &epi, true);
        }
    }
}

/// `y (rows, out) = x (rows, inp) @ w^T + b` for a (out, inp) weight slice. Shared by
/// [`Linear`] and attention's packed projections, which use row ranges of one weight.
pub(crate) fn linear_rows(
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    rows: usize,
    inp: usize,
    out: usize,
    y: &mut [f32],
) -> Result<()> {
    // Seeding the output with the bias and accumulating saves a separate pass.
    let accumulate = match bias {
        Some(b) if b.len() == out => {
            y.chunks_exact_mut(out.max(1)).for_each(|r| r.copy_from_slice(b));
            true
        }
        Some(b) => return Err(Error::shape("linear", format!("bias {} for {out} outputs", b.len()))),
        None => false,
    };
    matmul_into(x, w, y, rows, inp, out, RhsLayout::Transposed, accumulate)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_uses_torch_layout() {
        // W = [[1, 2, 3], [4, 5, 6]], b = [0.5, -1]
        let l = Linear::new(Tensor::new(vec![1., 2., 3., 4., 5., 6.], &[2, 3]).unwrap(), Some(vec![0.5, -1.0])).unwrap();
        let y = l.forward(&Tensor::new(vec![1., 0., -1., 2., 1., 0.], &[2, 3]).unwrap()).unwrap();
        assert_eq!(y.shape(), &[2, 2]);
        assert_eq!(y.data(), &[-1.5, -3.0, 4.5, 12.0]);
        assert!(l.forward(&Tensor::zeros(&[2, 4])).is_err());
        let r = l.forward_act(&Tensor::new(vec![1., 0., -1.], &[3]).unwrap(), Activation::Relu).unwrap();
        assert_eq!(r.data(), &[0.0, 0.0]);
    }
}
