//! `bcf`: Bi-level Cross-modal Fusion (python/dap/model/bcf.py). All attention is causal
//! over the pair axis.
//!
//! ```text
//! X'    = self_x(proj_x(F_X))                 X in {v, i_v, i_g, g}; Linear -> d, one
//!                                             post-LN TransformerEncoderLayer
//! level 1 (block: h = Q + cross(Q, KV); out = norm(h + mlp(h))):
//! F_VI  = block_vi(Q = V', KV = Iv')
//! F_GI  = block_gi(Q = G', KV = Ig')
//! level 2:
//! F_GIV = F_GI + cross_giv(Q = F_GI, KV = F_VI)
//! F_VIG = F_VI + cross_vig(Q = F_VI, KV = F_GI)
//! F_fuse = norm_fuse(mlp_fuse([F_GIV, F_VIG]))  (no residual: the width changes)
//! ```
//!
//! In the VI variant the "G" branch is a second visual branch (proj_g reads F_V and
//! F_Ig is the dta_v-aligned sequence); the caller passes those, module names are equal.

use crate::error::{Error, Result};
use crate::model::config::ModelConfig;
use crate::ops::{Activation, AttnMask, LayerNorm, Linear, MultiheadAttention, TransformerDims, TransformerEncoderLayer, NORM_EPS};
use crate::tensor::Tensor;
use crate::weights::Scope;

/// `MLP`: fc1 -> ReLU -> fc2.
#[derive(Clone, Debug)]
pub struct Mlp {
    pub fc1: Linear,
    pub fc2: Linear,
}

impl Mlp {
    pub fn load(scope: &Scope, d_in: usize, d_hidden: usize, d_out: usize) -> Result<Self> {
        Ok(Self {
            fc1: Linear::load(&scope.pp("fc1"), d_in, d_hidden, true)?,
            fc2: Linear::load(&scope.pp("fc2"), d_hidden, d_out, true)?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.fc1.forward_act(x, Activation::Relu)?)
    }
}

/// BCF's output and the step tensors of the golden file (`step.bcf.*`).
#[derive(Clone, Debug)]
pub struct BcfOutput {
    /// (B, N, fused_dim), golden `bcf.fused`.
    pub fused: Tensor,
    /// (B, N, d) each: V', Iv', Ig', G', F_VI, F_GI.
    pub self_v: Tensor,
    pub self_i_v: Tensor,
    pub self_i_g: Tensor,
    pub self_g: Tensor,
    pub norm_vi: Tensor,
    pub norm_gi: Tensor,
}

/// `BiLevelCrossModalFusion`.
#[derive(Clone, Debug)]
pub struct BiLevelCrossModalFusion {
    pub proj_v: Linear,
    pub proj_i_v: Linear,
    pub proj_i_g: Linear,
    pub proj_g: Linear,
    pub self_v: TransformerEncoderLayer,
    pub self_i_v: TransformerEncoderLayer,
    pub self_i_g: TransformerEncoderLayer,
    pub self_g: TransformerEncoderLayer,
    pub cross_vi: MultiheadAttention,
    pub mlp_vi: Mlp,
    pub norm_vi: LayerNorm,
    pub cross_gi: MultiheadAttention,
    pub mlp_gi: Mlp,
    pub norm_gi: LayerNorm,
    pub cross_giv: MultiheadAttention,
    pub cross_vig: MultiheadAttention,
    pub mlp_fuse: Mlp,
    pub norm_fuse: LayerNorm,
}

/// `q + attn(q, kv, kv, causal)`.
fn cross(attn: &MultiheadAttention, q: &Tensor, kv: &Tensor) -> Result<Tensor> {
    let mut out = attn.cross_attention(q, kv, AttnMask::causal(), None)?;
    out.add_assign(q)?;
    Ok(out)
}

/// Level-1 fusion block: `h = q + cross(q, kv)`, `norm(h + mlp(h))`.
fn block(attn: &MultiheadAttention, mlp: &Mlp, norm: &LayerNorm, q: &Tensor, kv: &Tensor) -> Result<Tensor> {
    let mut h = cross(attn, q, kv)?;
    let m = mlp.forward(&h)?;
    h.add_assign(&m)?;
    norm.forward_in_place(&mut h)?;
    Ok(h)
}

impl BiLevelCrossModalFusion {
    /// `visual_dim`, `inertial_dim`, `gnss_dim` as python's constructor (the G branch
    /// reads `visual_dim` features in the VI variant).
    pub fn load(scope: &Scope, visual_dim: usize, inertial_dim: usize, gnss_dim: usize, cfg: &ModelConfig) -> Result<Self> {
        let c = &cfg.bcf;
        let (d, heads, ff) = (c.d_model, c.heads, c.ff_dim);
        let g_dim = if cfg.has_gnss() { gnss_dim } else { visual_dim };
        let dims = TransformerDims::new(d, heads, ff);
        let enc = |name: &str| TransformerEncoderLayer::load(&scope.pp(name), &dims);
        let mha = |name: &str| MultiheadAttention::load(&scope.pp(name), d, heads);
        let ln = |name: &str, w: usize| LayerNorm::load(&scope.pp(name), w, NORM_EPS);
        Ok(Self {
            proj_v: Linear::load(&scope.pp("proj_v"), visual_dim, d, true)?,
            proj_i_v: Linear::load(&scope.pp("proj_i_v"), inertial_dim, d, true)?,
            proj_i_g: Linear::load(&scope.pp("proj_i_g"), inertial_dim, d, true)?,
            proj_g: Linear::load(&scope.pp("proj_g"), g_dim, d, true)?,
            self_v: enc("self_v")?,
            self_i_v: enc("self_i_v")?,
            self_i_g: enc("self_i_g")?,
            self_g: enc("self_g")?,
            cross_vi: mha("cross_vi")?,
            mlp_vi: Mlp::load(&scope.pp("mlp_vi"), d, ff, d)?,
            norm_vi: ln("norm_vi", d),
            cross_gi: mha("cross_gi")?,
            mlp_gi: Mlp::load(&scope.pp("mlp_gi"), d, ff, d)?,
            norm_gi: ln("norm_gi", d),
            cross_giv: mha("cross_giv")?,
            cross_vig: mha("cross_vig")?,
            mlp_fuse: Mlp::load(&scope.pp("mlp_fuse"), 2 * d, ff, c.fused_dim)?,
            norm_fuse: ln("norm_fuse", c.fused_dim),
        })
    }

    pub fn fused_dim(&self) -> usize {
        self.norm_fuse.dim()
    }

    /// (F_V, F_Iv, F_Ig, F_G), each (B, N, *) with equal (B, N) -> [`BcfOutput`].
    pub fn forward(&self, f_v: &Tensor, f_i_v: &Tensor, f_i_g: &Tensor, f_g: &Tensor) -> Result<BcfOutput> {
        let lead = |t: &Tensor| if t.rank() == 3 { Some((t.shape()[0], t.shape()[1])) } else { None };
        let bn = lead(f_v);
        if bn.is_none() || [f_i_v, f_i_g, f_g].iter().any(|t| lead(t) != bn) {
            return Err(Error::shape(
                "bcf",
                format!(
                    "inputs {:?}, {:?}, {:?}, {:?} must all be (B, N, *) with the same B, N",
                    f_v.shape(),
                    f_i_v.shape(),
                    f_i_g.shape(),
                    f_g.shape()
                ),
            ));
        }
        let mask = AttnMask::causal();
        let v = self.self_v.forward(&self.proj_v.forward(f_v)?, mask, None)?;
        let i_v = self.self_i_v.forward(&self.proj_i_v.forward(f_i_v)?, mask, None)?;
        let i_g = self.self_i_g.forward(&self.proj_i_g.forward(f_i_g)?, mask, None)?;
        let g = self.self_g.forward(&self.proj_g.forward(f_g)?, mask, None)?;
        let f_vi = block(&self.cross_vi, &self.mlp_vi, &self.norm_vi, &v, &i_v)?;
        let f_gi = block(&self.cross_gi, &self.mlp_gi, &self.norm_gi, &g, &i_g)?;
        let f_giv = cross(&self.cross_giv, &f_gi, &f_vi)?;
        let f_vig = cross(&self.cross_vig, &f_vi, &f_gi)?;
        let cat = Tensor::cat(&[&f_giv, &f_vig], 2)?;
        let mut fused = self.mlp_fuse.forward(&cat)?;
        self.norm_fuse.forward_in_place(&mut fused)?;
        Ok(BcfOutput { fused, self_v: v, self_i_v: i_v, self_i_g: i_g, self_g: g, norm_vi: f_vi, norm_gi: f_gi })
    }
}
