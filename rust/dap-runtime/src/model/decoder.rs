//! `decoder`: causal 1-D CNN over the pair sequence (python/dap/model/decoder.py).
//!
//! ```text
//! conv{i}: left-pad by kernel_size - 1 zeros, Conv1d(kernel_size, no padding), LeakyReLU(0.1)
//! head:    Conv1d(kernel 1) -> 6 = (rx, ry, rz, tx, ty, tz)
//! uncertainty (decoder.covariance "diagonal"): Conv1d(kernel 1) on the same features
//!          -> 6 log-variances of the pose's error, clamped to [LOG_VAR_MIN, LOG_VAR_MAX]
//! uncertainty_step (decoder.covariance_input "features+step_log_var"): Conv1d(1 -> 6,
//!          kernel 1) on each pair's stated step log-variance, added before the clamp
//! ```
//!
//! Left padding only, so pair k's pose depends on pairs <= k. Weight names:
//! decoder.conv{i}.{weight,bias}, decoder.head.{weight,bias}, decoder.uncertainty.{weight,bias},
//! decoder.uncertainty_step.{weight,bias}.

use crate::error::{Error, Result};
use crate::model::config::ModelConfig;
use crate::ops::{Activation, Conv1d, LEAKY_SLOPE};
use crate::tensor::Tensor;
use crate::weights::Scope;

/// Output width: (rx, ry, rz, tx, ty, tz).
pub const POSE_DIM: usize = 6;
/// The log-variance range both runtimes clamp to (python decoder.LOG_VAR_MIN / MAX).
pub const LOG_VAR_MIN: f32 = -18.0;
pub const LOG_VAR_MAX: f32 = 8.0;

/// `PoseDecoder`; `convs[i]` is torch's `conv{i+1}` (LeakyReLU fused).
#[derive(Clone, Debug)]
pub struct PoseDecoder {
    pub convs: Vec<Conv1d>,
    pub head: Conv1d,
    /// decoder.covariance "diagonal" only.
    pub uncertainty: Option<Conv1d>,
    /// decoder.covariance_input "features+step_log_var" only.
    pub uncertainty_step: Option<Conv1d>,
    kernel_size: usize,
    in_dim: usize,
}

/// (B, C, L) -> (B, C, pad + L) with `pad` zeros on the left of every row.
pub fn pad_left(x: &Tensor, pad: usize) -> Result<Tensor> {
    let (b, c, l) = match *x.shape() {
        [b, c, l] => (b, c, l),
        _ => return Err(Error::shape("pad_left", format!("input {:?}, expected (B, C, L)", x.shape()))),
    };
    if pad == 0 {
        return Ok(x.clone());
    }
    let lo = l + pad;
    let mut data = vec![0.0f32; b * c * lo];
    if l > 0 {
        for (dst, src) in data.chunks_exact_mut(lo).zip(x.data().chunks_exact(l)) {
            dst[pad..].copy_from_slice(src);
        }
    }
    Tensor::new(data, &[b, c, lo])
}

impl PoseDecoder {
    pub fn load(scope: &Scope, in_dim: usize, cfg: &ModelConfig) -> Result<Self> {
        let k = cfg.decoder.kernel_size;
        let mut cin = in_dim;
        let mut convs = Vec::with_capacity(cfg.decoder.channels.len());
        for (i, &cout) in cfg.decoder.channels.iter().enumerate() {
            let conv = Conv1d::load(&scope.pp(&format!("conv{}", i + 1)), cin, cout, k, 1, 0, true)?;
            convs.push(conv.with_activation(Activation::LeakyRelu(LEAKY_SLOPE)));
            cin = cout;
        }
        let head = Conv1d::load(&scope.pp("head"), cin, POSE_DIM, 1, 1, 0, true)?;
        let uncertainty =
            if cfg.decoder.covariance { Some(Conv1d::load(&scope.pp("uncertainty"), cin, POSE_DIM, 1, 1, 0, true)?) } else { None };
        let uncertainty_step = if cfg.needs_gnss_cam_log_var() {
            Some(Conv1d::load(&scope.pp("uncertainty_step"), 1, POSE_DIM, 1, 1, 0, true)?)
        } else {
            None
        };
        Ok(Self { convs, head, uncertainty, uncertainty_step, kernel_size: k, in_dim })
    }

    /// (B, N, C) fused features -> (B, N, 6).
    pub fn forward(&self, fused: &Tensor) -> Result<Tensor> {
        let x = self.features(fused)?;
        self.head.forward(&x)?.transpose(1, 2)
    }

    /// The pose (B, N, 6) and, with the uncertainty head, its log-variances (B, N, 6);
    /// `step_log_var` (B*N, the camera steps' stated log-variances) is required by the
    /// "features+step_log_var" head and ignored otherwise.
    pub fn forward_parts(&self, fused: &Tensor, step_log_var: Option<&[f32]>) -> Result<(Tensor, Option<Tensor>)> {
        let x = self.features(fused)?;
        let pose = self.head.forward(&x)?.transpose(1, 2)?;
        let log_var = match &self.uncertainty {
            Some(head) => {
                let mut t = head.forward(&x)?;
                if let Some(step_head) = &self.uncertainty_step {
                    let (b, n) = (x.shape()[0], x.shape()[2]);
                    let steps = match step_log_var {
                        Some(s) if s.len() == b * n => s,
                        got => {
                            return Err(Error::shape(
                                "decoder",
                                format!(
                                    "decoder.covariance_input 'features+step_log_var' needs gnss_cam_log_var ({b}, {n}), got {:?} values",
                                    got.map(|s| s.len())
                                ),
                            ))
                        }
                    };
                    let added = step_head.forward(&Tensor::new(steps.to_vec(), &[b, 1, n])?)?;
                    let sum: Vec<f32> = t.data().iter().zip(added.data()).map(|(a, c)| a + c).collect();
                    t = Tensor::new(sum, t.shape())?;
                }
                let t = t.transpose(1, 2)?;
                let shape = t.shape().to_vec();
                // clamp as python's Tensor.clamp (a NaN stays NaN)
                let data = t.into_data().into_iter().map(|v| if v.is_nan() { v } else { v.clamp(LOG_VAR_MIN, LOG_VAR_MAX) }).collect();
                Some(Tensor::new(data, &shape)?)
            }
            None => None,
        };
        Ok((pose, log_var))
    }

    /// The last conv's output (B, C, N), which both heads read.
    fn features(&self, fused: &Tensor) -> Result<Tensor> {
        match *fused.shape() {
            [_, _, c] if c == self.in_dim => {}
            _ => return Err(Error::shape("decoder", format!("fused {:?}, expected (B, N, {})", fused.shape(), self.in_dim))),
        }
        let mut x = fused.transpose(1, 2)?;
        for conv in &self.convs {
            x = conv.forward(&pad_left(&x, self.kernel_size - 1)?)?;
        }
        Ok(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pad_left_shifts_rows() {
        let x = Tensor::from_fn(&[1, 2, 2], |i| i as f32 + 1.0);
        assert_eq!(pad_left(&x, 2).unwrap().data(), &[0., 0., 1., 2., 0., 0., 3., 4.]);
    }
}
