//! `gnss`: per-pair GNSS displacements -> causal transformer features
//! (python/dap/model/gnss.py).
//!
//! ```text
//! x = input_proj(gnss) + PE[:N]        Linear 4 -> D_G, sin/cos table (not in the weights)
//! x = encoder(x, causal mask)          nn.TransformerEncoder, post-LN, ReLU, no final norm
//! ```
//!
//! The input rows are (dx, dy, dz, norm) of the GNSS steps in ENU metres (gnss.frame "enu"),
//! or (cx, cy, cz, |c|) of the pairs' camera-frame steps, zeros without a fix (gnss.frame
//! "camera"); `DapPose::gnss_encoder_input` builds them. Position n is the pair index inside
//! the window. Weight names: gnss.input_proj.*,
//! gnss.encoder.layers.{l}.{self_attn,linear1,linear2,norm1,norm2}.*.

use crate::error::{Error, Result};
use crate::model::config::ModelConfig;
use crate::ops::{add_position_encoding, sinusoidal_table, AttnMask, Linear, TransformerDims, TransformerEncoder};
use crate::tensor::Tensor;
use crate::weights::Scope;

/// Longest sequence the position table covers, as python's `MAX_POSITIONS`.
pub const MAX_POSITIONS: usize = 512;

/// `GnssEncoder`.
#[derive(Clone, Debug)]
pub struct GnssEncoder {
    pub input_proj: Linear,
    pub encoder: TransformerEncoder,
    /// The non-persistent `pe` buffer, (MAX_POSITIONS, D_G).
    pe: Tensor,
}

impl GnssEncoder {
    pub fn load(scope: &Scope, cfg: &ModelConfig) -> Result<Self> {
        let g = &cfg.gnss;
        let dims = TransformerDims::new(g.feature_dim, g.heads, g.ff_dim);
        Ok(Self {
            input_proj: Linear::load(&scope.pp("input_proj"), 4, g.feature_dim, true)?,
            encoder: TransformerEncoder::load(&scope.pp("encoder"), &dims, g.layers, false)?,
            pe: sinusoidal_table(MAX_POSITIONS, g.feature_dim),
        })
    }

    pub fn feature_dim(&self) -> usize {
        self.input_proj.out_features()
    }

    /// (B, N, 4) -> (B, N, D_G), causal over N.
    pub fn forward(&self, gnss: &Tensor) -> Result<Tensor> {
        let n = match *gnss.shape() {
            [_, n, 4] => n,
            _ => return Err(Error::shape("gnss", format!("gnss {:?}, expected (B, N, 4)", gnss.shape()))),
        };
        if n > MAX_POSITIONS {
            return Err(Error::shape("gnss", format!("{n} pairs, the position encoding covers {MAX_POSITIONS}")));
        }
        let mut x = self.input_proj.forward(gnss)?;
        add_position_encoding(&mut x, &self.pe, 0)?;
        self.encoder.forward(&x, AttnMask::causal(), None)
    }
}
