//! `visual`: FlowNetS convolutions over two stacked frames (python/dap/model/visual.py).
//!
//! (B*, 6, H, W) pair in [0, 1] -> subtract 0.5 -> conv1 .. conv6, each
//! Conv2d(bias=False) -> BatchNorm2d -> LeakyReLU(0.1) (BN folded into the conv at load,
//! the activation fused; dropout is off in eval) -> flatten (c, y, x) -> `fc` -> (B*, D_V).
//!
//! Weight names: visual.conv1.conv.weight, visual.conv1.bn.{weight,bias,running_mean,
//! running_var[,num_batches_tracked]}, ..., visual.fc.{weight,bias}.

use crate::error::{Error, Result};
use crate::model::config::{visual_feature_map_size, ModelConfig, VISUAL_KERNELS};
use crate::ops::{Activation, BatchNorm, Conv2d, Linear, LEAKY_SLOPE, NORM_EPS};
use crate::tensor::Tensor;
use crate::weights::Scope;

/// torch's `ConvBlock` with its BatchNorm folded in: one conv with a fused LeakyReLU.
fn conv_block(scope: &Scope, cin: usize, cout: usize, kernel: usize, stride: usize) -> Result<Conv2d> {
    let bn = BatchNorm::load(&scope.pp("bn"), cout, NORM_EPS)?;
    Ok(Conv2d::load(&scope.pp("conv"), cin, cout, kernel, stride, (kernel - 1) / 2, false)?
        .fold_batch_norm(&bn)?
        .with_activation(Activation::LeakyRelu(LEAKY_SLOPE)))
}

/// `VisualEncoder`.
#[derive(Clone, Debug)]
pub struct VisualEncoder {
    pub conv1: Conv2d,
    pub conv2: Conv2d,
    pub conv3: Conv2d,
    pub conv3_1: Conv2d,
    pub conv4: Conv2d,
    pub conv4_1: Conv2d,
    pub conv5: Conv2d,
    pub conv5_1: Conv2d,
    pub conv6: Conv2d,
    pub fc: Linear,
    image_height: usize,
    image_width: usize,
}

impl VisualEncoder {
    pub fn load(scope: &Scope, cfg: &ModelConfig) -> Result<Self> {
        let ch = &cfg.visual.channels;
        let mut cin = 6;
        let mut convs = Vec::with_capacity(9);
        for (i, (&(k, s), &cout)) in VISUAL_KERNELS.iter().zip(ch).enumerate() {
            convs.push(conv_block(&scope.pp(crate::model::config::VISUAL_LAYERS[i]), cin, cout, k, s)?);
            cin = cout;
        }
        let (fh, fw) = visual_feature_map_size(cfg.image_height, cfg.image_width);
        let fc = Linear::load(&scope.pp("fc"), cin * fh * fw, cfg.visual.feature_dim, true)?;
        let mut it = convs.into_iter();
        let mut next = || it.next().ok_or_else(|| Error::invalid("VisualEncoder", "visual.channels needs 9 entries"));
        Ok(Self {
            conv1: next()?,
            conv2: next()?,
            conv3: next()?,
            conv3_1: next()?,
            conv4: next()?,
            conv4_1: next()?,
            conv5: next()?,
            conv5_1: next()?,
            conv6: next()?,
            fc,
            image_height: cfg.image_height,
            image_width: cfg.image_width,
        })
    }

    pub fn feature_dim(&self) -> usize {
        self.fc.out_features()
    }

    fn layers(&self) -> [&Conv2d; 9] {
        [&self.conv1, &self.conv2, &self.conv3, &self.conv3_1, &self.conv4, &self.conv4_1, &self.conv5, &self.conv5_1, &self.conv6]
    }

    /// (B*, 6, H, W) stacked pairs with pixels in [0, 1] -> (B*, D_V). The whole batch
    /// goes through each conv at once (the conv op splits it over rayon).
    pub fn forward(&self, pairs: &Tensor) -> Result<Tensor> {
        let (h, w) = (self.image_height, self.image_width);
        let b = match *pairs.shape() {
            [b, 6, ph, pw] if ph == h && pw == w => b,
            _ => {
                return Err(Error::shape("visual", format!("pairs {:?}, expected (B, 6, {h}, {w})", pairs.shape())));
            }
        };
        let mut x = pairs.map(|v| v - 0.5);
        for conv in self.layers() {
            x = conv.forward(&x)?;
        }
        let flat: usize = x.shape()[1..].iter().product();
        let x = x.reshape(&[b, flat])?;
        self.fc.forward(&x)
    }
}
