//! What a 2-D convolution reads: its geometry ([`ConvGeom`]) and the batch of images it
//! is applied to (`ConvInput`, crate-internal). A leaf shared by the direct conv (`conv`) and the Winograd
//! conv (`winograd`), which `conv` dispatches to: neither needs the other's file for these.

use crate::error::{Error, Result};
use crate::tensor::Tensor;

/// Geometry of a 2-D convolution (dilation 1, groups 1, zero padding).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvGeom {
    pub kernel: [usize; 2],
    pub stride: [usize; 2],
    pub padding: [usize; 2],
}

impl ConvGeom {
    /// Output (height, width) for an (h, w) input, as torch computes it.
    pub fn output_hw(&self, h: usize, w: usize) -> Result<(usize, usize)> {
        let out = |n: usize, k: usize, s: usize, p: usize| -> Option<usize> {
            let padded = n + 2 * p;
            if padded < k { None } else { Some((padded - k) / s + 1) }
        };
        match (
            out(h, self.kernel[0], self.stride[0], self.padding[0]),
            out(w, self.kernel[1], self.stride[1], self.padding[1]),
        ) {
            (Some(a), Some(b)) => Ok((a, b)),
            _ => Err(Error::shape("conv", format!("input {h}x{w} is smaller than the kernel {:?} with padding {:?}", self.kernel, self.padding))),
        }
    }
}

/// A batch of `b` images (c, h, w) inside `data` for [`Conv2d::forward_into`](crate::ops::Conv2d::forward_into): image i
/// starts at `offsets[i]` (default `i * c * h * w`; the visual encoder reads frame pairs
/// straight out of a (S, 3, H, W) sequence, pair k at `k * 3 * H * W`), and every pixel
/// gets `+ shift` before the zero padding (the encoder's `x - 0.5`, fused into im2col).
#[derive(Clone, Copy, Debug)]
pub(crate) struct ConvInput<'a> {
    pub data: &'a [f32],
    pub offsets: Option<&'a [usize]>,
    pub b: usize,
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub shift: f32,
}

impl<'a> ConvInput<'a> {
    pub fn dense(data: &'a [f32], b: usize, c: usize, h: usize, w: usize) -> Self {
        Self { data, offsets: None, b, c, h, w, shift: 0.0 }
    }

    #[inline]
    pub(crate) fn image(&self, i: usize) -> &'a [f32] {
        let len = self.c * self.h * self.w;
        let off = self.offsets.map_or(i * len, |o| o[i]);
        &self.data[off..off + len]
    }

    pub(crate) fn check(&self) -> Result<()> {
        let len = self.c * self.h * self.w;
        let ok = match self.offsets {
            None => self.data.len() >= self.b * len,
            Some(o) => o.len() == self.b && o.iter().all(|&off| off + len <= self.data.len()),
        };
        if ok {
            Ok(())
        } else {
            Err(Error::shape("Conv2d", format!("{} values do not hold {} images of {}x{}x{}", self.data.len(), self.b, self.c, self.h, self.w)))
        }
    }

    /// The images as a dense (b, c, h, w) tensor with the shift applied (fallback path).
    pub(crate) fn to_tensor(self) -> Result<Tensor> {
        let mut data = Vec::with_capacity(self.b * self.c * self.h * self.w);
        for i in 0..self.b {
            data.extend(self.image(i).iter().map(|&v| v + self.shift));
        }
        Tensor::new(data, &[self.b, self.c, self.h, self.w])
    }
}
