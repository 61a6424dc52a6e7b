//! LayerNorm and eval-mode BatchNorm (standalone or folded into the preceding conv).

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::tensor::Tensor;
use crate::weights::Scope;

/// torch's default `eps` for both `nn.LayerNorm` and `nn.BatchNorm*`.
pub const NORM_EPS: f32 = 1e-5;

/// Rows above this many elements in total are normalised on rayon.
const PAR_MIN_ELEMS: usize = 1 << 15;

/// `nn.LayerNorm(d)` over the last dimension: biased variance, affine weight and bias.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    weight: Vec<f32>,
    bias: Vec<f32>,
    eps: f32,
}

impl LayerNorm {
    pub fn new(weight: Vec<f32>, bias: Vec<f32>, eps: f32) -> Result<Self> {
        if weight.len() != bias.len() {
            return Err(Error::shape("LayerNorm::new", format!("weight {} vs bias {}", weight.len(), bias.len())));
        }
        Ok(Self { weight, bias, eps })
    }

    /// Reads `weight` and `bias` of shape (d,) from `scope`.
    pub fn load(scope: &Scope, d: usize, eps: f32) -> Self {
        let weight = scope.get("weight", &[d]).into_data();
        let bias = scope.get("bias", &[d]).into_data();
        Self { weight, bias, eps }
    }

    pub fn dim(&self) -> usize {
        self.weight.len()
    }

    fn norm_row(&self, row: &mut [f32]) {
        let n = row.len() as f32;
        // Two passes (mean, then centred squares) as torch's CPU kernel; accumulating in
        // f64 keeps the result within an ulp or two of it for any width.
        let mean = (row.iter().map(|&v| v as f64).sum::<f64>() / n as f64) as f32;
        let var = row.iter().map(|&v| ((v - mean) as f64).powi(2)).sum::<f64>() / n as f64;
        let rstd = (1.0 / (var + self.eps as f64).sqrt()) as f32;
        for ((v, &g), &b) in row.iter_mut().zip(&self.weight).zip(&self.bias) {
            *v = (*v - mean) * rstd * g + b;
        }
    }

    /// Normalises `x` (..., d) in place.
    pub fn forward_in_place(&self, x: &mut Tensor) -> Result<()> {
        let d = self.dim();
        if x.last_dim() != d || x.rank() == 0 {
            return Err(Error::shape("LayerNorm", format!("input {:?}, normalised width {d}", x.shape())));
        }
        if d == 0 {
            return Ok(());
        }
        if x.numel() >= PAR_MIN_ELEMS {
            x.data_mut().par_chunks_exact_mut(d).for_each(|r| self.norm_row(r));
        } else {
            x.data_mut().chunks_exact_mut(d).for_each(|r| self.norm_row(r));
        }
        Ok(())
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut y = x.clone();
        self.forward_in_place(&mut y)?;
        Ok(y)
    }
}

/// Eval-mode BatchNorm as a per-channel affine map `y = x * scale + shift` with
/// `scale = gamma / sqrt(var + eps)`, `shift = beta - mean * scale` (what torch computes).
#[derive(Clone, Debug)]
pub struct BatchNorm {
    scale: Vec<f32>,
    shift: Vec<f32>,
}

impl BatchNorm {
    pub fn new(gamma: &[f32], beta: &[f32], mean: &[f32], var: &[f32], eps: f32) -> Result<Self> {
        let c = gamma.len();
        if beta.len() != c || mean.len() != c || var.len() != c {
            return Err(Error::shape(
                "BatchNorm::new",
                format!("gamma {c}, beta {}, mean {}, var {}", beta.len(), mean.len(), var.len()),
            ));
        }
        let mut scale = Vec::with_capacity(c);
        let mut shift = Vec::with_capacity(c);
        for i in 0..c {
            let s = gamma[i] / (var[i] + eps).sqrt();
            scale.push(s);
            shift.push(beta[i] - mean[i] * s);
        }
        Ok(Self { scale, shift })
    }

    /// Reads torch's `weight`, `bias`, `running_mean`, `running_var` (all (c,)) and marks
    /// `num_batches_tracked` used if the export kept it (it is training state only).
    pub fn load(scope: &Scope, c: usize, eps: f32) -> Result<Self> {
        let g = scope.get("weight", &[c]);
        let b = scope.get("bias", &[c]);
        let m = scope.get("running_mean", &[c]);
        let v = scope.get("running_var", &[c]);
        scope.skip("num_batches_tracked");
        Self::new(g.data(), b.data(), m.data(), v.data(), eps)
    }

    pub fn channels(&self) -> usize {
        self.scale.len()
    }
    pub fn scale(&self) -> &[f32] {
        &self.scale
    }
    pub fn shift(&self) -> &[f32] {
        &self.shift
    }

    /// Folds into conv weights (cout, ...) and optional bias: `w' = w * scale`,
    /// `b' = b * scale + shift`. Returns the new weight and bias.
    pub fn fold(&self, weight: &Tensor, bias: Option<&[f32]>) -> Result<(Tensor, Vec<f32>)> {
        let c = self.channels();
        if weight.rank() < 1 || weight.shape()[0] != c {
            return Err(Error::shape("BatchNorm::fold", format!("weight {:?} for {c} channels", weight.shape())));
        }
        if let Some(b) = bias {
            if b.len() != c {
                return Err(Error::shape("BatchNorm::fold", format!("bias {} for {c} channels", b.len())));
            }
        }
        let mut w = weight.clone();
        let per = weight.numel() / c.max(1);
        if per > 0 {
            for (chunk, &s) in w.data_mut().chunks_exact_mut(per).zip(&self.scale) {
                chunk.iter_mut().for_each(|v| *v *= s);
            }
        }
        let b = (0..c).map(|i| bias.map_or(0.0, |b| b[i]) * self.scale[i] + self.shift[i]).collect();
        Ok((w, b))
    }

    /// Standalone eval op on (B, C, ...) (channels on dim 1, like torch) in place.
    pub fn forward_in_place(&self, x: &mut Tensor) -> Result<()> {
        let c = self.channels();
        if x.rank() < 2 || x.shape()[1] != c {
            return Err(Error::shape("BatchNorm", format!("input {:?}, {c} channels on dim 1", x.shape())));
        }
        let inner: usize = x.shape()[2..].iter().product();
        if inner == 0 {
            return Ok(());
        }
        for (i, chunk) in x.data_mut().chunks_exact_mut(inner).enumerate() {
            let (s, t) = (self.scale[i % c], self.shift[i % c]);
            chunk.iter_mut().for_each(|v| *v = *v * s + t);
        }
        Ok(())
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut y = x.clone();
        self.forward_in_place(&mut y)?;
        Ok(y)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layer_norm_biased_variance() {
        let ln = LayerNorm::new(vec![1.0; 4], vec![0.0; 4], 0.0).unwrap();
        let y = ln.forward(&Tensor::from_slice(&[1.0, 2.0, 3.0, 4.0])).unwrap();
        // mean 2.5, biased var 1.25
        let want = [-1.5, -0.5, 0.5, 1.5].map(|v: f32| v / 1.25f32.sqrt());
        for (a, b) in y.data().iter().zip(want) {
            assert!((a - b).abs() < 1e-6);
        }
        assert!(ln.forward(&Tensor::zeros(&[2, 3])).is_err());
    }

    #[test]
    fn batch_norm_fold_equals_standalone() {
        let bn = BatchNorm::new(&[2.0, 0.5], &[0.1, -0.2], &[0.3, 1.0], &[4.0, 0.25], 0.0).unwrap();
        let x = Tensor::from_fn(&[1, 2, 3], |i| i as f32);
        let y = bn.forward(&x).unwrap();
        assert!((y.data()[0] - (0.0 - 0.3) * 1.0 - 0.1).abs() < 1e-6);
        assert!((y.data()[3] - ((3.0 - 1.0) * 1.0 - 0.2)).abs() < 1e-6);
        let (w, b) = bn.fold(&Tensor::full(&[2, 1], 1.0), Some(&[1.0, 0.0])).unwrap();
        assert_eq!(w.data(), &[1.0, 1.0]);
        assert!((b[0] - (1.0 - 0.3 + 0.1)).abs() < 1e-6);
        assert!(bn.forward(&Tensor::zeros(&[1, 3, 2])).is_err());
    }
}
