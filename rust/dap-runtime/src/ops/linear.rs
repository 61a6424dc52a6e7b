//! `nn.Linear`: `y = x @ W^T + b` with torch's (out, in) weight. fp32: the weight is kept
//! as loaded and read in place for few rows; the AVX-512 path packs a copy on the first
//! product with more than `gemm::SMALL_M` rows. bf16 ([`gemm::Precision::Bf16`] at load,
//! layers from `gemm::BF16_LINEAR_MIN_WEIGHTS` weights): only the rounded bf16 copy is
//! kept. Every product goes through one dispatch, [`Linear::forward_rows`].

use crate::error::{Error, Result};
use crate::ops::activation::Activation;
use crate::ops::gemm::{self, bf16::Bf16Rows, LazyPacked, Precision};
use crate::tensor::Tensor;
use crate::weights::Scope;

#[derive(Clone, Debug)]
enum Weight {
    /// (out, in) fp32, and its packed copy (built on first large-M use).
    Fp32 { weight: Tensor, packed: LazyPacked },
    /// (out, in) rounded to bf16.
    Bf16(Bf16Rows),
}

#[derive(Clone, Debug)]
pub struct Linear {
    weight: Weight,
    bias: Option<Vec<f32>>,
    inp: usize,
    out: usize,
    /// The fp32 backend of its products, [`gemm::backend`] when it was built.
    backend: gemm::Backend,
}

impl Linear {
    /// A layer of `weight` (out, in); the precision and the backend are the ones of the
    /// load in progress ([`gemm::with_precision`], [`gemm::with_backend`]).
    pub fn new(weight: Tensor, bias: Option<Vec<f32>>) -> Result<Self> {
        let s = weight.expect_rank("Linear::new", 2)?;
        let (out, inp) = (s[0], s[1]);
        if let Some(b) = &bias {
            if b.len() != out {
                return Err(Error::shape("Linear::new", format!("bias {} for {out} outputs", b.len())));
            }
        }
        let weight = if gemm::load_precision() == Precision::Bf16 && out * inp >= gemm::BF16_LINEAR_MIN_WEIGHTS {
            Weight::Bf16(Bf16Rows::new(weight.data(), out, inp))
        } else {
            Weight::Fp32 { weight, packed: LazyPacked::default() }
        };
        Ok(Self { weight, bias, inp, out, backend: gemm::backend() })
    }

    /// Reads `weight` (out, in) and, when `bias`, `bias` (out,) from `scope`.
    pub fn load(scope: &Scope, inp: usize, out: usize, bias: bool) -> Result<Self> {
        let w = scope.get("weight", &[out, inp]);
        let b = if bias { Some(scope.get("bias", &[out]).into_data()) } else { None };
        Self::new(w, b)
    }

    pub fn in_features(&self) -> usize {
        self.inp
    }
    pub fn out_features(&self) -> usize {
        self.out
    }
    /// The fp32 weight (out, in); None when the layer holds only its bf16 copy.
    pub fn weight(&self) -> Option<&Tensor> {
        match &self.weight {
            Weight::Fp32 { weight, .. } => Some(weight),
            Weight::Bf16(_) => None,
        }
    }
    pub fn bias(&self) -> Option<&[f32]> {
        self.bias.as_deref()
    }
    pub fn precision(&self) -> Precision {
        match self.weight {
            Weight::Fp32 { .. } => Precision::Fp32,
            Weight::Bf16(_) => Precision::Bf16,
        }
    }
    /// The backend of its fp32 products.
    pub fn backend(&self) -> gemm::Backend {
        self.backend
    }

    /// (..., in) -> (..., out).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_act(x, Activation::Identity)
    }

    /// (..., in) -> act((..., out)), the activation fused into the bias pass.
    pub fn forward_act(&self, x: &Tensor, act: Activation) -> Result<Tensor> {
        let (inp, out) = (self.inp, self.out);
        if x.rank() == 0 || x.last_dim() != inp {
            return Err(Error::shape("Linear", format!("input {:?}, in_features {inp}", x.shape())));
        }
        let rows = x.num_rows();
        let mut y = vec![0.0f32; rows * out];
        self.forward_rows(x.data(), rows, act, &mut y)?;
        let mut shape = x.shape().to_vec();
        if let Some(last) = shape.last_mut() {
            *last = out;
        }
        Tensor::new(y, &shape)
    }

    /// `y (rows, out) = act(x (rows, in) @ W^T + b)` on slices.
    pub(crate) fn forward_rows(&self, x: &[f32], rows: usize, act: Activation, y: &mut [f32]) -> Result<()> {
        let (inp, out) = (self.inp, self.out);
        if x.len() != rows * inp || y.len() != rows * out {
            return Err(Error::shape("Linear", format!("{} inputs / {} outputs for {rows} rows of {inp} -> {out}", x.len(), y.len())));
        }
        match &self.weight {
            Weight::Fp32 { weight, packed } => gemm::linear_into(self.backend, x, weight.data(), self.bias.as_deref(), act, rows, inp, out, y, Some(packed)),
            Weight::Bf16(w) => {
                gemm::bf16::gemm_nt_bf16(x, rows, w, self.bias.as_deref(), act, y);
                Ok(())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Built inside `with_backend`, a layer keeps that backend outside it, on any thread.
    #[test]
    fn keeps_the_backend_it_was_built_with() {
        let (rows, inp, out) = (40, 33, 19);
        let w = Tensor::from_fn(&[out, inp], |i| ((i * 37 % 101) as f32 / 50.0) - 1.0);
        let b: Vec<f32> = (0..out).map(|i| i as f32 * 0.1 - 0.5).collect();
        let x = Tensor::from_fn(&[rows, inp], |i| ((i * 53 % 97) as f32 / 48.0) - 1.0);
        for backend in gemm::available_backends() {
            let l = gemm::with_backend(backend, || Linear::new(w.clone(), Some(b.clone()))).unwrap();
            assert_eq!(l.backend(), backend);
            let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap();
            let y = pool.install(|| l.forward(&x)).unwrap();
            for r in 0..rows {
                for o in 0..out {
                    let want: f64 = b[o] as f64 + (0..inp).map(|k| x.data()[r * inp + k] as f64 * w.data()[o * inp + k] as f64).sum::<f64>();
                    let got = y.data()[r * out + o] as f64;
                    assert!((got - want).abs() < 1e-4, "{backend:?} ({r}, {o}): {got} vs {want}");
                }
            }
        }
    }

    #[test]
    fn linear_uses_torch_layout() {
        // W = [[1, 2, 3], [4, 5, 6]], b = [0.5, -1]
        let l = Linear::new(Tensor::new(vec![1., 2., 3., 4., 5., 6.], &[2, 3]).unwrap(), Some(vec![0.5, -1.0])).unwrap();
        let y = l.forward(&Tensor::new(vec![1., 0., -1., 2., 1., 0.], &[2, 3]).unwrap()).unwrap();
        assert_eq!(y.shape(), &[2, 2]);
        assert_eq!(y.data(), &[-1.5, -3.0, 4.5, 12.0]);
        assert!(l.forward(&Tensor::zeros(&[2, 4])).is_err());
        assert_eq!(l.precision(), Precision::Fp32);
        let r = l.forward_act(&Tensor::new(vec![1., 0., -1.], &[3]).unwrap(), Activation::Relu).unwrap();
        assert_eq!(r.data(), &[0.0, 0.0]);
    }
}
