//! `nn.TransformerEncoderLayer` / `nn.TransformerDecoderLayer` (batch_first, ReLU
//! feed-forward, eval so dropout is off) and their stacks `nn.TransformerEncoder` /
//! `nn.TransformerDecoder`, with torch's weight names.
//!
//! Post-LN (torch's default `norm_first=False`):
//!   encoder: x = norm1(x + sa(x)); x = norm2(x + ff(x))
//!   decoder: x = norm1(x + sa(x)); x = norm2(x + mha(x, mem)); x = norm3(x + ff(x))
//! with ff(x) = linear2(relu(linear1(x))). `norm_first=True` (pre-LN) is supported too:
//!   x = x + sa(norm1(x)); ... .

use crate::error::Result;
use crate::ops::activation::Activation;
use crate::ops::attention::{AttnMask, MultiheadAttention};
use crate::ops::linear::Linear;
use crate::ops::norm::LayerNorm;
use crate::tensor::Tensor;
use crate::weights::Scope;

/// Sizes shared by both layer kinds (torch's constructor arguments).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TransformerDims {
    pub d_model: usize,
    pub nhead: usize,
    pub dim_feedforward: usize,
    pub norm_first: bool,
    /// `layer_norm_eps`, 1e-5 in torch.
    pub eps: f32,
}

impl TransformerDims {
    /// torch defaults for everything but the sizes (post-LN, eps 1e-5).
    pub fn new(d_model: usize, nhead: usize, dim_feedforward: usize) -> Self {
        Self { d_model, nhead, dim_feedforward, norm_first: false, eps: crate::ops::norm::NORM_EPS }
    }
}

/// linear2(relu(linear1(x))).
#[derive(Clone, Debug)]
struct FeedForward {
    linear1: Linear,
    linear2: Linear,
}

impl FeedForward {
    fn load(scope: &Scope, d: &TransformerDims) -> Result<Self> {
        Ok(Self {
            linear1: Linear::load(&scope.pp("linear1"), d.d_model, d.dim_feedforward, true)?,
            linear2: Linear::load(&scope.pp("linear2"), d.dim_feedforward, d.d_model, true)?,
        })
    }
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.linear2.forward(&self.linear1.forward_act(x, Activation::Relu)?)
    }
}

/// `x + f(x)` then norm (post-LN), or `x + f(norm(x))` (pre-LN).
fn residual(x: Tensor, norm: &LayerNorm, norm_first: bool, f: impl FnOnce(&Tensor) -> Result<Tensor>) -> Result<Tensor> {
    if norm_first {
        let mut x = x;
        let y = f(&norm.forward(&x)?)?;
        x.add_assign(&y)?;
        Ok(x)
    } else {
        let mut x = x;
        let y = f(&x)?;
        x.add_assign(&y)?;
        norm.forward_in_place(&mut x)?;
        Ok(x)
    }
}

#[derive(Clone, Debug)]
pub struct TransformerEncoderLayer {
    self_attn: MultiheadAttention,
    ff: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
    norm_first: bool,
}

impl TransformerEncoderLayer {
    pub fn load(scope: &Scope, d: &TransformerDims) -> Result<Self> {
        Ok(Self {
            self_attn: MultiheadAttention::load(&scope.pp("self_attn"), d.d_model, d.nhead)?,
            ff: FeedForward::load(scope, d)?,
            norm1: LayerNorm::load(&scope.pp("norm1"), d.d_model, d.eps),
            norm2: LayerNorm::load(&scope.pp("norm2"), d.d_model, d.eps),
            norm_first: d.norm_first,
        })
    }

    /// `x` (B, L, d_model); `mask` is torch's `src_mask`, `key_padding` its
    /// `src_key_padding_mask` ((B*L) flags, true = padding).
    pub fn forward(&self, x: &Tensor, mask: AttnMask, key_padding: Option<&[bool]>) -> Result<Tensor> {
        let x = residual(x.clone(), &self.norm1, self.norm_first, |h| self.self_attn.self_attention(h, mask, key_padding))?;
        residual(x, &self.norm2, self.norm_first, |h| self.ff.forward(h))
    }
}

/// Masks of one decoder call (torch's `tgt_mask`, `memory_mask` and key padding masks).
#[derive(Clone, Copy, Debug, Default)]
pub struct DecoderMasks<'a> {
    pub tgt: AttnMask<'a>,
    pub memory: AttnMask<'a>,
    pub tgt_key_padding: Option<&'a [bool]>,
    pub memory_key_padding: Option<&'a [bool]>,
}

#[derive(Clone, Debug)]
pub struct TransformerDecoderLayer {
    self_attn: MultiheadAttention,
    multihead_attn: MultiheadAttention,
    ff: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
    norm3: LayerNorm,
    norm_first: bool,
}

impl TransformerDecoderLayer {
    pub fn load(scope: &Scope, d: &TransformerDims) -> Result<Self> {
        Ok(Self {
            self_attn: MultiheadAttention::load(&scope.pp("self_attn"), d.d_model, d.nhead)?,
            multihead_attn: MultiheadAttention::load(&scope.pp("multihead_attn"), d.d_model, d.nhead)?,
            ff: FeedForward::load(scope, d)?,
            norm1: LayerNorm::load(&scope.pp("norm1"), d.d_model, d.eps),
            norm2: LayerNorm::load(&scope.pp("norm2"), d.d_model, d.eps),
            norm3: LayerNorm::load(&scope.pp("norm3"), d.d_model, d.eps),
            norm_first: d.norm_first,
        })
    }

    /// `tgt` (B, Lt, d), `memory` (B, Lm, d) -> (B, Lt, d).
    pub fn forward(&self, tgt: &Tensor, memory: &Tensor, masks: DecoderMasks) -> Result<Tensor> {
        let nf = self.norm_first;
        let x = residual(tgt.clone(), &self.norm1, nf, |h| self.self_attn.self_attention(h, masks.tgt, masks.tgt_key_padding))?;
        let x = residual(x, &self.norm2, nf, |h| {
            self.multihead_attn.cross_attention(h, memory, masks.memory, masks.memory_key_padding)
        })?;
        residual(x, &self.norm3, nf, |h| self.ff.forward(h))
    }
}

/// `nn.TransformerEncoder`: `layers.{i}.*` and an optional final `norm.*`.
#[derive(Clone, Debug)]
pub struct TransformerEncoder {
    layers: Vec<TransformerEncoderLayer>,
    norm: Option<LayerNorm>,
}

impl TransformerEncoder {
    /// `final_norm`: whether the stack was built with `norm=nn.LayerNorm(d)`.
    pub fn load(scope: &Scope, d: &TransformerDims, num_layers: usize, final_norm: bool) -> Result<Self> {
        let layers = (0..num_layers)
            .map(|i| TransformerEncoderLayer::load(&scope.pp(&format!("layers.{i}")), d))
            .collect::<Result<_>>()?;
        let norm = final_norm.then(|| LayerNorm::load(&scope.pp("norm"), d.d_model, d.eps));
        Ok(Self { layers, norm })
    }

    pub fn forward(&self, x: &Tensor, mask: AttnMask, key_padding: Option<&[bool]>) -> Result<Tensor> {
        let mut x = x.clone();
        for l in &self.layers {
            x = l.forward(&x, mask, key_padding)?;
        }
        if let Some(n) = &self.norm {
            n.forward_in_place(&mut x)?;
        }
        Ok(x)
    }
}

/// `nn.TransformerDecoder`: `layers.{i}.*` and an optional final `norm.*`.
#[derive(Clone, Debug)]
pub struct TransformerDecoder {
    layers: Vec<TransformerDecoderLayer>,
    norm: Option<LayerNorm>,
}

impl TransformerDecoder {
    pub fn load(scope: &Scope, d: &TransformerDims, num_layers: usize, final_norm: bool) -> Result<Self> {
        let layers = (0..num_layers)
            .map(|i| TransformerDecoderLayer::load(&scope.pp(&format!("layers.{i}")), d))
            .collect::<Result<_>>()?;
        let norm = final_norm.then(|| LayerNorm::load(&scope.pp("norm"), d.d_model, d.eps));
        Ok(Self { layers, norm })
    }

    pub fn forward(&self, tgt: &Tensor, memory: &Tensor, masks: DecoderMasks) -> Result<Tensor> {
        let mut x = tgt.clone();
        for l in &self.layers {
            x = l.forward(&x, memory, masks)?;
        }
        if let Some(n) = &self.norm {
            n.forward_in_place(&mut x)?;
        }
        Ok(x)
    }
}
