//! `dta_v`, `dta_g`: Deep Temporal Alignment, inference (hard argmax) path
//! (python/dap/model/dta.py).
//!
//! Per pair k, with J candidate inertial features F_I(k, j):
//!
//! ```text
//! q     = target_proj(F_tgt(k))                      (1, D_L) one query token
//! m_j   = ref_proj(F_I(k, j))                        (J, D_L) memory
//! F_out = decoder(q, m, memory_key_padding = !valid) nn.TransformerDecoder, no final norm
//! sim_j = cos(F_out, m_j)                            raw, unmasked
//! logit_j = sim_j / tau, or -1e9 where invalid; i* = argmax (ties: lowest index)
//! F_align = F_I(k, i*)                               un-projected feature
//! ```
//!
//! A row of `valid` with no valid candidate is treated as all valid (as python's
//! `_guard_valid`). Pairs are independent, so a stream can align one pair at a time
//! (N = 1). Weight names: dta_X.target_proj.*, dta_X.ref_proj.*,
//! dta_X.decoder.layers.{l}.{self_attn,multihead_attn,linear1,linear2,norm1,norm2,norm3}.*.

use crate::error::{Error, Result};
use crate::model::config::ModelConfig;
use crate::ops::{argmax, cosine_similarity, DecoderMasks, Linear, TransformerDecoder, TransformerDims, COSINE_EPS};
use crate::tensor::Tensor;
use crate::weights::Scope;

/// Logit of an invalid candidate (python's `MASK_VALUE`).
pub const MASK_VALUE: f32 = -1e9;

/// What one DTA produced for a (B, N) batch of pairs: python's `Alignment` (dta.py), the
/// same fields, plus the decoder output the goldens check step by step.
#[derive(Clone, Debug)]
pub struct Alignment {
    /// (B, N, D_I) the selected inertial features (golden `align_v` / `align_g`).
    pub aligned: Tensor,
    /// (B, N, J) raw cosine similarities (unmasked), golden `dta_X.sim`.
    pub sim: Tensor,
    /// (B * N) selected candidate indices (argmax of the masked logits), golden
    /// `dta_X.argmax` (python's forward: `shift_v` / `shift_g`).
    pub shift: Vec<usize>,
    /// (B, N, D_L) decoder output F_out, golden `step.dta_X.decoder`.
    pub decoder: Tensor,
}

/// `DeepTemporalAlignment`.
#[derive(Clone, Debug)]
pub struct DeepTemporalAlignment {
    pub target_proj: Linear,
    pub ref_proj: Linear,
    pub decoder: TransformerDecoder,
    tau: f32,
    /// dta.context "window": pairs are scored by the causal running mean of the pair
    /// similarities over the window (python `window_context`).
    pub window_context: bool,
}

/// Causal running mean over the pair axis of (B, N, J) similarities, as torch computes
/// `cumsum(sim, 1) / count`: the sum accumulates in f64 (torch's CPU accumulation type for
/// f32), is rounded to f32, then divided by the f32 count.
pub fn window_context(sim: &Tensor) -> Result<Tensor> {
    let (b, n, j) = match *sim.shape() {
        [b, n, j] => (b, n, j),
        _ => return Err(Error::shape("dta", format!("similarities {:?}, expected (B, N, J)", sim.shape()))),
    };
    let mut out = vec![0.0f32; b * n * j];
    for bi in 0..b {
        for c in 0..j {
            let mut acc = 0.0f64;
            for k in 0..n {
                let i = (bi * n + k) * j + c;
                acc += sim.data()[i] as f64;
                out[i] = (acc as f32) / ((k + 1) as f32);
            }
        }
    }
    Tensor::new(out, &[b, n, j])
}

/// `valid | !valid.any(-1)`: rows of J flags without any true become all true.
pub fn guard_valid(valid: &[bool], j: usize) -> Vec<bool> {
    let mut out = valid.to_vec();
    if j > 0 {
        for row in out.chunks_exact_mut(j) {
            if !row.iter().any(|&v| v) {
                row.iter_mut().for_each(|v| *v = true);
            }
        }
    }
    out
}

impl DeepTemporalAlignment {
    pub fn load(scope: &Scope, target_dim: usize, ref_dim: usize, cfg: &ModelConfig) -> Result<Self> {
        let d = &cfg.dta;
        let dims = TransformerDims::new(d.latent_dim, d.heads, d.ff_dim);
        Ok(Self {
            target_proj: Linear::load(&scope.pp("target_proj"), target_dim, d.latent_dim, true)?,
            ref_proj: Linear::load(&scope.pp("ref_proj"), ref_dim, d.latent_dim, true)?,
            decoder: TransformerDecoder::load(&scope.pp("decoder"), &dims, d.layers, false)?,
            // torch divides the f32 similarities by the python float tau in f32.
            tau: d.tau as f32,
            window_context: d.window_context,
        })
    }

    pub fn latent_dim(&self) -> usize {
        self.ref_proj.out_features()
    }

    fn check(&self, target: &Tensor, refs: &Tensor, valid: Option<&[bool]>) -> Result<(usize, usize, usize)> {
        let (b, n, j) = match (target.shape(), refs.shape()) {
            ([b, n, dt], [rb, rn, j, di])
                if b == rb && n == rn && *dt == self.target_proj.in_features() && *di == self.ref_proj.in_features() =>
            {
                (*b, *n, *j)
            }
            _ => {
                return Err(Error::shape(
                    "dta",
                    format!(
                        "target {:?} and refs {:?}, expected (B, N, {}) and (B, N, J, {})",
                        target.shape(),
                        refs.shape(),
                        self.target_proj.in_features(),
                        self.ref_proj.in_features()
                    ),
                ))
            }
        };
        if j == 0 {
            return Err(Error::shape("dta", "no candidate windows (J = 0)"));
        }
        if let Some(v) = valid {
            if v.len() != b * n * j {
                return Err(Error::shape("dta", format!("imu_valid has {} flags, expected B*N*J = {}", v.len(), b * n * j)));
            }
        }
        Ok((b, n, j))
    }

    /// Raw per-pair similarities (B, N, J) (no window context) and the decoder output (B, N, D_L).
    ///
    /// Pair by pair: the projections' GEMM picks its kernel by row count, so scoring all
    /// pairs in one batch would round differently from a stream, which scores each pair
    /// once on arrival; one pair at a time makes the two bit-identical (with the window
    /// context, a last-bit difference could otherwise flip a near-tied argmax).
    pub fn similarity(&self, target: &Tensor, refs: &Tensor, valid: Option<&[bool]>) -> Result<(Tensor, Tensor)> {
        let (b, n, j) = self.check(target, refs, valid)?;
        if b * n == 1 {
            return self.similarity_batched(target, refs, valid);
        }
        let (dt, di) = (self.target_proj.in_features(), self.ref_proj.in_features());
        let dl = self.latent_dim();
        let (mut sim, mut dec) = (Vec::with_capacity(b * n * j), Vec::with_capacity(b * n * dl));
        for p in 0..b * n {
            let t = Tensor::new(target.data()[p * dt..(p + 1) * dt].to_vec(), &[1, 1, dt])?;
            let r = Tensor::new(refs.data()[p * j * di..(p + 1) * j * di].to_vec(), &[1, 1, j, di])?;
            let v = valid.map(|v| &v[p * j..(p + 1) * j]);
            let (s1, d1) = self.similarity_batched(&t, &r, v)?;
            sim.extend_from_slice(s1.data());
            dec.extend_from_slice(d1.data());
        }
        Ok((Tensor::new(sim, &[b, n, j])?, Tensor::new(dec, &[b, n, dl])?))
    }

    fn similarity_batched(&self, target: &Tensor, refs: &Tensor, valid: Option<&[bool]>) -> Result<(Tensor, Tensor)> {
        let (b, n, j) = self.check(target, refs, valid)?;
        let dl = self.latent_dim();
        let q = self.target_proj.forward(target)?.reshape(&[b * n, 1, dl])?;
        let mem = self.ref_proj.forward(refs)?.reshape(&[b * n, j, dl])?;
        let pad: Option<Vec<bool>> = valid.map(|v| guard_valid(v, j).into_iter().map(|ok| !ok).collect());
        let masks = DecoderMasks { memory_key_padding: pad.as_deref(), ..Default::default() };
        let out = self.decoder.forward(&q, &mem, masks)?;
        let mut sim = Vec::with_capacity(b * n * j);
        for (o, m) in out.data().chunks_exact(dl).zip(mem.data().chunks_exact(j * dl)) {
            for r in m.chunks_exact(dl) {
                sim.push(cosine_similarity(o, r, COSINE_EPS)?);
            }
        }
        Ok((Tensor::new(sim, &[b, n, j])?, out.reshape(&[b, n, dl])?))
    }

    /// Masked-logit argmax per pair: (B * N) candidate indices.
    pub fn select(&self, sim: &Tensor, valid: Option<&[bool]>) -> Result<Vec<usize>> {
        if sim.rank() == 0 || sim.last_dim() == 0 {
            return Err(Error::shape("dta", format!("similarities {:?}", sim.shape())));
        }
        let j = sim.last_dim();
        let guarded = match valid {
            Some(v) if v.len() == sim.numel() => Some(guard_valid(v, j)),
            Some(v) => return Err(Error::shape("dta", format!("imu_valid has {} flags for similarities {:?}", v.len(), sim.shape()))),
            None => None,
        };
        let mut logits = vec![0.0f32; j];
        let mut out = Vec::with_capacity(sim.num_rows());
        for (row, s) in sim.rows().enumerate() {
            for (i, (l, &v)) in logits.iter_mut().zip(s).enumerate() {
                let ok = guarded.as_ref().is_none_or(|g| g[row * j + i]);
                *l = if ok { v / self.tau } else { MASK_VALUE };
            }
            out.push(argmax(&logits).unwrap_or(0));
        }
        Ok(out)
    }

    /// Similarity, selection and the selected features `refs[b, n, argmax]`.
    pub fn forward(&self, target: &Tensor, refs: &Tensor, valid: Option<&[bool]>) -> Result<Alignment> {
        let (sim, decoder) = self.similarity(target, refs, valid)?;
        let sim = if self.window_context { window_context(&sim)? } else { sim };
        let shift = self.select(&sim, valid)?;
        let aligned = gather_candidates(refs, &shift)?;
        Ok(Alignment { aligned, sim, shift, decoder })
    }
}

/// `refs` (B, N, J, ...) and one index per (b, n) -> (B, N, ...): the chosen candidate of
/// every pair (inertial features (B, N, J, D), or raw IMU windows (B, N, J, L, 6)).
pub fn gather_candidates(refs: &Tensor, index: &[usize]) -> Result<Tensor> {
    let (b, n, j, rest) = match refs.shape() {
        [b, n, j, rest @ ..] if !rest.is_empty() => (*b, *n, *j, rest),
        _ => return Err(Error::shape("gather", format!("refs {:?}, expected (B, N, J, D, ...)", refs.shape()))),
    };
    if index.len() != b * n || index.iter().any(|&i| i >= j) {
        return Err(Error::shape("gather", format!("{} indices (max {:?}) for refs {:?}", index.len(), index.iter().max(), refs.shape())));
    }
    let d: usize = rest.iter().product();
    let mut data = Vec::with_capacity(b * n * d);
    for (p, &i) in index.iter().enumerate() {
        let start = (p * j + i) * d;
        data.extend_from_slice(&refs.data()[start..start + d]);
    }
    let mut shape = vec![b, n];
    shape.extend_from_slice(rest);
    Tensor::new(data, &shape)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn guard_makes_empty_rows_all_valid() {
        assert_eq!(guard_valid(&[false, false, true, false], 2), vec![true, true, true, false]);
    }

    #[test]
    fn gather_picks_rows() {
        let refs = Tensor::from_fn(&[1, 2, 3, 2], |i| i as f32);
        let g = gather_candidates(&refs, &[2, 0]).unwrap();
        assert_eq!(g.data(), &[4.0, 5.0, 6.0, 7.0]);
        assert!(gather_candidates(&refs, &[3, 0]).is_err());
        // trailing dims are carried: (1, 2, 3, 2, 1) windows
        let w = gather_candidates(&refs.reshaped(&[1, 2, 3, 2, 1]).unwrap(), &[1, 2]).unwrap();
        assert_eq!(w.shape(), &[1, 2, 2, 1]);
        assert_eq!(w.data(), &[2.0, 3.0, 10.0, 11.0]);
        assert!(gather_candidates(&Tensor::zeros(&[1, 2, 3]), &[0, 0]).is_err());
    }
}
