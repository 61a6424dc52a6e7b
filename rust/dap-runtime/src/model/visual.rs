//! `visual`: FlowNetS convolutions over two stacked frames (python/dap/model/visual.py).
//!
//! (B*, 6, H, W) pair in [0, 1] -> subtract 0.5 -> conv1 .. conv6, each
//! Conv2d(bias=False) -> BatchNorm2d -> LeakyReLU(0.1) (BN folded into the conv at load,
//! the activation fused; dropout is off in eval) -> flatten (c, y, x) -> `fc` -> (B*, D_V).
//!
//! Weight names: `visual.conv1.conv.weight`, `visual.conv1.bn.{weight,bias,running_mean,
//! running_var[,num_batches_tracked]}`, ..., `visual.fc.{weight,bias}`.

use std::sync::Mutex;

use crate::error::{Error, Result};
use crate::model::config::ModelConfig;
/// The FlowNetS layer table lives with the config (which checks activation sizes against
/// it); re-exported here, its old home.
pub use crate::model::config::{Layer, VISUAL_LAYOUT};
use crate::ops::{Activation, BatchNorm, Conv2d, ConvInput, Linear, LEAKY_SLOPE, NORM_EPS};
use crate::tensor::Tensor;
use crate::weights::Scope;

/// Spatial size of conv6's output for an (H, W) input (paper 256x512 -> 4x8), with the
/// conv op's own output-size rule.
pub fn visual_feature_map_size(height: usize, width: usize) -> Result<(usize, usize)> {
    VISUAL_LAYOUT.iter().try_fold((height, width), |(h, w), layer| layer.geom().output_hw(h, w))
}

/// The config's visual section against the layer table: one width per layer.
pub fn check_config(cfg: &ModelConfig) -> Result<()> {
    let n = cfg.visual.channels.len();
    if n != VISUAL_LAYOUT.len() {
        let names: Vec<&str> = VISUAL_LAYOUT.iter().map(|l| l.name).collect();
        return Err(Error::Config(format!(
            "visual.channels must be {} positive ints (output widths of {}), got {n}",
            VISUAL_LAYOUT.len(),
            names.join(", ")
        )));
    }
    Ok(())
}

/// Pixels are centred by `x - 0.5` before conv1 (python: `pair - 0.5`).
const PIXEL_SHIFT: f32 = -0.5;

/// Activation buffers kept between calls (two per concurrent forward), so that the steady
/// state neither allocates nor page-faults: a window's conv1 output alone is 84 MB, above
/// malloc's mmap threshold, i.e. fresh zero pages on every call otherwise.
#[derive(Default)]
struct Scratch(Mutex<Vec<(Vec<f32>, Vec<f32>)>>);

impl Clone for Scratch {
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl std::fmt::Debug for Scratch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Scratch")
    }
}

/// torch's `ConvBlock` with its BatchNorm folded in: one conv with a fused LeakyReLU.
/// `out_hw`: the layer's output size at the config's image size (it picks the conv's
/// algorithm).
fn conv_block(scope: &Scope, cin: usize, cout: usize, layer: &Layer, out_hw: (usize, usize)) -> Result<Conv2d> {
    let bn = BatchNorm::load(&scope.pp("bn"), cout, NORM_EPS)?;
    Ok(Conv2d::load_for(&scope.pp("conv"), cin, cout, layer.kernel, layer.stride, layer.padding(), false, Some(out_hw))?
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
    scratch: Scratch,
}

impl VisualEncoder {
    pub fn load(scope: &Scope, cfg: &ModelConfig) -> Result<Self> {
        check_config(cfg)?;
        let mut cin = 6;
        let mut hw = (cfg.image_height, cfg.image_width);
        let mut convs = Vec::with_capacity(VISUAL_LAYOUT.len());
        for (layer, &cout) in VISUAL_LAYOUT.iter().zip(&cfg.visual.channels) {
            hw = layer.geom().output_hw(hw.0, hw.1)?;
            convs.push(conv_block(&scope.pp(layer.name), cin, cout, layer, hw)?);
            cin = cout;
        }
        // conv6's output size (visual_feature_map_size, from the loop above)
        let (fh, fw) = hw;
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
            scratch: Scratch::default(),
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
        self.forward_input(ConvInput { data: pairs.data(), offsets: None, b, c: 6, h, w, shift: PIXEL_SHIFT })
    }

    /// All pairs of frame sequences (B, S, 3, H, W) -> (B * (S-1), D_V), read in place: pair
    /// k of sequence i is the 6 channels starting at frame k (no stacked copy).
    pub fn forward_frames(&self, images: &Tensor) -> Result<Tensor> {
        let (h, w) = (self.image_height, self.image_width);
        let (b, s) = match *images.shape() {
            [b, s, 3, ih, iw] if s >= 2 && ih == h && iw == w => (b, s),
            _ => {
                return Err(Error::shape("visual", format!("images {:?}, expected (B, S >= 2, 3, {h}, {w})", images.shape())));
            }
        };
        let frame = 3 * h * w;
        let offsets: Vec<usize> = (0..b).flat_map(|i| (0..s - 1).map(move |k| (i * s + k) * frame)).collect();
        self.forward_input(ConvInput { data: images.data(), offsets: Some(&offsets), b: b * (s - 1), c: 6, h, w, shift: PIXEL_SHIFT })
    }

    fn forward_input(&self, input: ConvInput) -> Result<Tensor> {
        let b = input.b;
        let (mut x, mut y) = self.scratch.0.lock().map(|mut p| p.pop()).ok().flatten().unwrap_or_default();
        let (mut c, mut h, mut w) = (input.c, input.h, input.w);
        for (i, conv) in self.layers().into_iter().enumerate() {
            let (ho, wo) = if i == 0 {
                conv.forward_into(&input, &mut y)?
            } else {
                conv.forward_into(&ConvInput::dense(&x, b, c, h, w), &mut y)?
            };
            std::mem::swap(&mut x, &mut y);
            (c, h, w) = (conv.out_channels(), ho, wo);
        }
        let flat = c * h * w;
        let out = self.fc.forward(&Tensor::new(x[..b * flat].to_vec(), &[b, flat])?);
        if let Ok(mut pool) = self.scratch.0.lock() {
            pool.push((x, y));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> ModelConfig {
        ModelConfig::from_file(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/tiny.json")).unwrap()
    }

    #[test]
    fn feature_map_sizes() {
        assert_eq!(visual_feature_map_size(256, 512).unwrap(), (4, 8));
        // every layer pads (kernel - 1) / 2, so even a 1x1 input gives a 1x1 map
        assert_eq!(visual_feature_map_size(1, 1).unwrap(), (1, 1));
        assert_eq!(VISUAL_LAYOUT.iter().map(|l| l.padding()).collect::<Vec<_>>(), vec![3, 2, 2, 1, 1, 1, 1, 1, 1]);
    }

    #[test]
    fn channel_count_is_checked_against_the_table() {
        let mut cfg = tiny();
        assert!(check_config(&cfg).is_ok());
        cfg.visual.channels = vec![8, 16];
        let e = check_config(&cfg).unwrap_err().to_string();
        assert!(e.contains("visual.channels must be 9 positive ints (output widths of conv1, conv2"), "{e}");
    }
}
