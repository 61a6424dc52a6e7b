//! `inertial`: 1-D CNN over IMU windows of R + 1 samples (python/dap/model/inertial.py).
//!
//! (..., L, 6) -> channels first (M, 6, L) -> block1 .. blockK, each Conv1d(k3, p1, bias)
//! -> BatchNorm1d -> LeakyReLU(0.1) (BN folded at load) -> flatten channel-major
//! (c * L + t) -> `fc` -> (..., D_I). DAP-Pose encodes every candidate window of every
//! pair at once: (B, N, J, L, 6) -> (B, N, J, D_I); a stream encodes one pair's J
//! candidates, (J, L, 6) -> (J, D_I).
//!
//! With `inertial.normalize` the windows are first standardised per channel,
//! (x - imu_mean) / imu_std in f32 as torch computes it (not folded into conv1: its zero
//! padding sits in the normalised space).
//!
//! Weight names: inertial.block{i}.conv.{weight,bias}, inertial.block{i}.bn.*, inertial.fc.*,
//! inertial.imu_mean / inertial.imu_std (normalize only).

use crate::error::{Error, Result};
use crate::model::config::ModelConfig;
use crate::ops::{Activation, BatchNorm, Conv1d, Linear, LEAKY_SLOPE, NORM_EPS};
use crate::tensor::Tensor;
use crate::weights::Scope;

/// `InertialEncoder`; `blocks[i]` is torch's `block{i+1}` with its BatchNorm folded in.
#[derive(Clone, Debug)]
pub struct InertialEncoder {
    pub blocks: Vec<Conv1d>,
    pub fc: Linear,
    window: usize,
    /// (mean, std) per channel when the config normalises the input.
    pub normalization: Option<([f32; 6], [f32; 6])>,
}

impl InertialEncoder {
    pub fn load(scope: &Scope, cfg: &ModelConfig) -> Result<Self> {
        let window = cfg.imu_window();
        let mut cin = 6;
        let mut blocks = Vec::with_capacity(cfg.inertial.channels.len());
        for (i, &cout) in cfg.inertial.channels.iter().enumerate() {
            let s = scope.pp(&format!("block{}", i + 1));
            let bn = BatchNorm::load(&s.pp("bn"), cout, NORM_EPS)?;
            let conv = Conv1d::load(&s.pp("conv"), cin, cout, 3, 1, 1, true)?
                .fold_batch_norm(&bn)?
                .with_activation(Activation::LeakyRelu(LEAKY_SLOPE));
            blocks.push(conv);
            cin = cout;
        }
        // k3 p1 keeps the length; the conv op's own output-size rule says so
        let out_len = blocks.iter().try_fold(window, |l, b| b.output_len(l))?;
        let fc = Linear::load(&scope.pp("fc"), cin * out_len, cfg.inertial.feature_dim, true)?;
        let normalization = if cfg.inertial.normalize {
            let (mean, std) = (scope.get("imu_mean", &[6]), scope.get("imu_std", &[6]));
            let mut m = [0.0f32; 6];
            let mut sd = [1.0f32; 6];
            for (dst, v) in m.iter_mut().zip(mean.data()) {
                *dst = *v;
            }
            for (dst, v) in sd.iter_mut().zip(std.data()) {
                *dst = *v;
            }
            if sd.iter().any(|v| !(v.is_finite() && *v > 0.0)) || m.iter().any(|v| !v.is_finite()) {
                return Err(Error::invalid("inertial", format!("imu_mean {m:?} / imu_std {sd:?}: std must be finite and > 0")));
            }
            Some((m, sd))
        } else {
            None
        };
        Ok(Self { blocks, fc, window, normalization })
    }

    pub fn feature_dim(&self) -> usize {
        self.fc.out_features()
    }

    /// IMU samples per window (R + 1).
    pub fn window(&self) -> usize {
        self.window
    }

    /// (..., L, 6) windows -> (..., D_I), any number of leading dims.
    pub fn forward(&self, imu: &Tensor) -> Result<Tensor> {
        let l = self.window;
        let r = imu.rank();
        if r < 2 || imu.shape()[r - 2..] != [l, 6] {
            return Err(Error::shape("inertial", format!("imu {:?}, expected (..., {l}, 6)", imu.shape())));
        }
        let lead = &imu.shape()[..r - 2];
        let m: usize = lead.iter().product();
        let mut out_shape = lead.to_vec();
        out_shape.push(self.feature_dim());
        if m == 0 {
            return Ok(Tensor::zeros(&out_shape));
        }
        // (M, L, 6) -> (M, 6, L): channels first for Conv1d.
        let mut x = match &self.normalization {
            Some((mean, std)) => {
                let mut data = imu.data().to_vec();
                for row in data.chunks_exact_mut(6) {
                    for c in 0..6 {
                        row[c] = (row[c] - mean[c]) / std[c];
                    }
                }
                Tensor::new(data, &[m, l, 6])?.transpose(1, 2)?
            }
            None => imu.reshaped(&[m, l, 6])?.transpose(1, 2)?,
        };
        for conv in &self.blocks {
            x = conv.forward(&x)?;
        }
        let flat: usize = x.shape()[1..].iter().product();
        let y = self.fc.forward(&x.reshape(&[m, flat])?)?;
        y.reshape(&out_shape)
    }
}
