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
//!
//! `dta.score = "rotation"` (python `rotation_scores`): `v = rotation_head(F_V(k)) / 100`
//! (Linear, ReLU, Linear; weights dta_v.rotation_head.{0,2}.*), and candidate j scores
//! `-|100 (g_kj - v)|^2` (f64 inside), g_kj its integrated gyro (motion_prior.rs).
//! `dta.context`: "window" = causal running mean over the window, "stream" = decayed
//! running mean over the stream ([`StreamContext`]; a window forward starts a fresh one).

use crate::error::{Error, Result};
use crate::model::config::{DtaContext, DtaScore, ModelConfig};
use crate::ops::{argmax, cosine_similarity, DecoderMasks, Linear, TransformerDecoder, TransformerDims, COSINE_EPS};
use crate::tensor::Tensor;
use crate::weights::Scope;

/// Logit of an invalid candidate (python's `MASK_VALUE`).
pub const MASK_VALUE: f32 = -1e9;
/// The rotation head predicts centiradians (python `ROTATION_HEAD_SCALE`).
pub const ROTATION_HEAD_SCALE: f32 = 100.0;

/// What one DTA produced for a (B, N) batch of pairs: python's `Alignment` (dta.py), the
/// same fields, plus the decoder output the goldens check step by step.
#[derive(Clone, Debug)]
pub struct Alignment {
    /// (B, N, D_I) the selected inertial features (golden `align_v` / `align_g`).
    pub aligned: Tensor,
    /// (B, N, J) the pair scores, unmasked: cosine similarities (dta.score "cosine") or
    /// -|100 (g - v)|^2 ("rotation"), golden `dta_X.sim`.
    pub sim: Tensor,
    /// (B * N) selected candidate indices (argmax of the masked logits), golden
    /// `dta_X.argmax` (python's forward: `shift_v` / `shift_g`).
    pub shift: Vec<usize>,
    /// (B, N, D_L) decoder output F_out, golden `step.dta_X.decoder` (cosine score), or
    /// (B, N, 3) the rotation head's rotation vectors, golden `dta_v.visual_rotation`.
    pub decoder: Tensor,
}

/// How the candidates are scored (`dta.score`).
#[derive(Clone, Debug)]
pub enum Scorer {
    /// The paper's learned target and cosine similarity.
    Cosine { target_proj: Linear, ref_proj: Linear, decoder: TransformerDecoder },
    /// The visual rotation head (Linear, ReLU, Linear) against the candidates' gyro.
    Rotation { hidden: Linear, out: Linear },
}

/// `DeepTemporalAlignment`.
#[derive(Clone, Debug)]
pub struct DeepTemporalAlignment {
    pub scorer: Scorer,
    tau: f32,
    /// `dta.context`: which pairs' scores a selection sees.
    pub context: DtaContext,
}

/// The decayed running sums of a stream's candidate scores (python `stream_context`, one
/// batch row): S = g S + ok s, C = g C + ok, score = S / C (0 while C = 0), in f64 and
/// rounded to f32, g = 1 - 1/memory_pairs.
#[derive(Clone, Debug)]
pub struct StreamContext {
    gamma: f64,
    total: Vec<f64>,
    count: Vec<f64>,
}

impl StreamContext {
    pub fn new(memory_pairs: usize, num_candidates: usize) -> Self {
        Self { gamma: 1.0 - 1.0 / memory_pairs.max(1) as f64, total: vec![0.0; num_candidates], count: vec![0.0; num_candidates] }
    }

    /// One pair's J raw scores and (guarded) validity flags -> its J context scores.
    pub fn push(&mut self, sim: &[f32], valid: &[bool]) -> Result<Vec<f32>> {
        let j = self.total.len();
        if sim.len() != j || valid.len() != j {
            return Err(Error::shape("dta", format!("{} scores and {} flags for {j} candidates", sim.len(), valid.len())));
        }
        let mut out = Vec::with_capacity(j);
        for c in 0..j {
            let ok = if valid[c] { 1.0 } else { 0.0 };
            // python: sim.to(float64) * ok, then total = gamma * total + that
            self.total[c] = self.gamma * self.total[c] + sim[c] as f64 * ok;
            self.count[c] = self.gamma * self.count[c] + ok;
            out.push(if self.count[c] > 0.0 { (self.total[c] / self.count[c]) as f32 } else { 0.0 });
        }
        Ok(out)
    }
}

/// (B, N, J) per-pair scores -> the stream context of each batch row, each row a fresh
/// stream (python `stream_context` without a state).
pub fn stream_context(sim: &Tensor, valid: Option<&[bool]>, memory_pairs: usize) -> Result<Tensor> {
    let (b, n, j) = match *sim.shape() {
        [b, n, j] => (b, n, j),
        _ => return Err(Error::shape("dta", format!("similarities {:?}, expected (B, N, J)", sim.shape()))),
    };
    let guarded = match valid {
        Some(v) if v.len() == b * n * j => guard_valid(v, j),
        Some(v) => return Err(Error::shape("dta", format!("{} validity flags for similarities {:?}", v.len(), sim.shape()))),
        None => vec![true; b * n * j],
    };
    let mut out = Vec::with_capacity(b * n * j);
    for bi in 0..b {
        let mut ctx = StreamContext::new(memory_pairs, j);
        for k in 0..n {
            let p = (bi * n + k) * j;
            out.extend(ctx.push(&sim.data()[p..p + j], &guarded[p..p + j])?);
        }
    }
    Tensor::new(out, &[b, n, j])
}

/// python `rotation_scores` for one pair: the visual rotation vector (3,) and the J
/// candidates' gyro rotation vectors -> J scores -|100 (g - v)|^2.
pub fn rotation_scores(visual_rotation: &[f32], rotvecs: &[nalgebra::Vector3<f64>]) -> Vec<f32> {
    let scale = ROTATION_HEAD_SCALE as f64;
    rotvecs
        .iter()
        .map(|g| {
            let d: Vec<f64> = (0..3).map(|i| scale * (g[i] - visual_rotation[i] as f64)).collect();
            -(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) as f32
        })
        .collect()
}

/// Causal running mean over the pair axis of (B, N, J) similarities, python's
/// `window_context`: with `valid` (B*N*J flags, guarded like the logits) a candidate's mean
/// runs over the pairs where it is valid only (0 before its first valid pair). As torch
/// computes `cumsum(sim * ok, 1) / cumsum(ok, 1).clamp(min=1)`: the sums accumulate in f64
/// (torch's CPU accumulation type for f32) and are rounded to f32 before the division.
pub fn window_context(sim: &Tensor, valid: Option<&[bool]>) -> Result<Tensor> {
    let (b, n, j) = match *sim.shape() {
        [b, n, j] => (b, n, j),
        _ => return Err(Error::shape("dta", format!("similarities {:?}, expected (B, N, J)", sim.shape()))),
    };
    let guarded = match valid {
        Some(v) if v.len() == b * n * j => Some(guard_valid(v, j)),
        Some(v) => return Err(Error::shape("dta", format!("{} validity flags for similarities {:?}", v.len(), sim.shape()))),
        None => None,
    };
    let mut out = vec![0.0f32; b * n * j];
    for bi in 0..b {
        for c in 0..j {
            let (mut acc, mut count) = (0.0f64, 0.0f64);
            for k in 0..n {
                let i = (bi * n + k) * j + c;
                let ok = guarded.as_ref().is_none_or(|g| g[i]);
                // torch: sim * ok (f32) then the f64 cumsum; ok = 0 adds exactly 0
                acc += if ok { sim.data()[i] as f64 } else { 0.0 };
                count += if ok { 1.0 } else { 0.0 };
                out[i] = (acc as f32) / ((count as f32).max(1.0));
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
        let scorer = match d.score {
            DtaScore::Cosine => {
                let dims = TransformerDims::new(d.latent_dim, d.heads, d.ff_dim);
                Scorer::Cosine {
                    target_proj: Linear::load(&scope.pp("target_proj"), target_dim, d.latent_dim, true)?,
                    ref_proj: Linear::load(&scope.pp("ref_proj"), ref_dim, d.latent_dim, true)?,
                    decoder: TransformerDecoder::load(&scope.pp("decoder"), &dims, d.layers, false)?,
                }
            }
            DtaScore::Rotation => {
                let head = scope.pp("rotation_head");
                Scorer::Rotation {
                    hidden: Linear::load(&head.pp("0"), target_dim, d.latent_dim, true)?,
                    out: Linear::load(&head.pp("2"), d.latent_dim, 3, true)?,
                }
            }
        };
        // torch divides the f32 similarities by the python float tau in f32.
        Ok(Self { scorer, tau: d.tau as f32, context: d.context })
    }

    /// The target feature width (D_V or D_G).
    pub fn target_dim(&self) -> usize {
        match &self.scorer {
            Scorer::Cosine { target_proj, .. } => target_proj.in_features(),
            Scorer::Rotation { hidden, .. } => hidden.in_features(),
        }
    }

    /// Scored by the visual rotation against the candidates' gyro (`dta.score` "rotation").
    pub fn scores_rotation(&self) -> bool {
        matches!(self.scorer, Scorer::Rotation { .. })
    }

    fn check(&self, target: &Tensor, refs: &Tensor, valid: Option<&[bool]>) -> Result<(usize, usize, usize)> {
        let (b, n, j) = match (target.shape(), refs.shape()) {
            ([b, n, dt], [rb, rn, j, _]) if b == rb && n == rn && *dt == self.target_dim() => (*b, *n, *j),
            _ => {
                return Err(Error::shape(
                    "dta",
                    format!(
                        "target {:?} and refs {:?}, expected (B, N, {}) and (B, N, J, D_I)",
                        target.shape(),
                        refs.shape(),
                        self.target_dim()
                    ),
                ))
            }
        };
        if let Scorer::Cosine { ref_proj, .. } = &self.scorer {
            if refs.shape()[3] != ref_proj.in_features() {
                return Err(Error::shape("dta", format!("refs {:?}, expected (B, N, J, {})", refs.shape(), ref_proj.in_features())));
            }
        }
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

    /// The rotation head: (B, N, D_V) -> (B, N, 3) rotation vectors (rad), pair by pair
    /// (as a stream computes them).
    pub fn visual_rotation(&self, target: &Tensor) -> Result<Tensor> {
        let Scorer::Rotation { hidden, out } = &self.scorer else {
            return Err(Error::invalid("dta", "the visual rotation needs dta.score 'rotation'"));
        };
        let (b, n, dt) = match *target.shape() {
            [b, n, dt] if dt == hidden.in_features() => (b, n, dt),
            _ => return Err(Error::shape("dta", format!("target {:?}, expected (B, N, {})", target.shape(), hidden.in_features()))),
        };
        let mut rot = Vec::with_capacity(b * n * 3);
        for p in 0..b * n {
            let t = Tensor::new(target.data()[p * dt..(p + 1) * dt].to_vec(), &[1, dt])?;
            let h = crate::ops::relu(&hidden.forward(&t)?);
            // python: rotation_head(target) / ROTATION_HEAD_SCALE, in f32
            rot.extend(out.forward(&h)?.data().iter().map(|v| v / ROTATION_HEAD_SCALE));
        }
        Tensor::new(rot, &[b, n, 3])
    }

    /// Raw per-pair scores (B, N, J) (no context) and the decoder output (B, N, D_L) or,
    /// scored by rotation, the visual rotation (B, N, 3); `rotvecs` (B*N*J, rotation score
    /// only) are the candidates' integrated gyro.
    ///
    /// Pair by pair: the projections' GEMM picks its kernel by row count, so scoring all
    /// pairs in one batch would round differently from a stream, which scores each pair
    /// once on arrival; one pair at a time makes the two bit-identical (with a context, a
    /// last-bit difference could otherwise flip a near-tied argmax).
    pub fn similarity(
        &self,
        target: &Tensor,
        refs: &Tensor,
        valid: Option<&[bool]>,
        rotvecs: Option<&[nalgebra::Vector3<f64>]>,
    ) -> Result<(Tensor, Tensor)> {
        let (b, n, j) = self.check(target, refs, valid)?;
        if self.scores_rotation() {
            let rotvecs = rotvecs
                .filter(|r| r.len() == b * n * j)
                .ok_or_else(|| Error::invalid("dta", format!("dta.score 'rotation' needs the B*N*J = {} candidates' gyro rotation vectors", b * n * j)))?;
            let rot = self.visual_rotation(target)?;
            let mut sim = Vec::with_capacity(b * n * j);
            for p in 0..b * n {
                sim.extend(rotation_scores(&rot.data()[p * 3..p * 3 + 3], &rotvecs[p * j..(p + 1) * j]));
            }
            return Ok((Tensor::new(sim, &[b, n, j])?, rot));
        }
        if b * n == 1 {
            return self.similarity_batched(target, refs, valid);
        }
        let di = refs.shape()[3];
        let dt = self.target_dim();
        let mut dl = 0;
        let (mut sim, mut dec) = (Vec::with_capacity(b * n * j), Vec::new());
        for p in 0..b * n {
            let t = Tensor::new(target.data()[p * dt..(p + 1) * dt].to_vec(), &[1, 1, dt])?;
            let r = Tensor::new(refs.data()[p * j * di..(p + 1) * j * di].to_vec(), &[1, 1, j, di])?;
            let v = valid.map(|v| &v[p * j..(p + 1) * j]);
            let (s1, d1) = self.similarity_batched(&t, &r, v)?;
            dl = d1.last_dim();
            sim.extend_from_slice(s1.data());
            dec.extend_from_slice(d1.data());
        }
        Ok((Tensor::new(sim, &[b, n, j])?, Tensor::new(dec, &[b, n, dl])?))
    }

    fn similarity_batched(&self, target: &Tensor, refs: &Tensor, valid: Option<&[bool]>) -> Result<(Tensor, Tensor)> {
        let (b, n, j) = self.check(target, refs, valid)?;
        let Scorer::Cosine { target_proj, ref_proj, decoder } = &self.scorer else {
            return Err(Error::invalid("dta", "cosine scoring on a rotation-scored DTA"));
        };
        let dl = ref_proj.out_features();
        let q = target_proj.forward(target)?.reshape(&[b * n, 1, dl])?;
        let mem = ref_proj.forward(refs)?.reshape(&[b * n, j, dl])?;
        let pad: Option<Vec<bool>> = valid.map(|v| guard_valid(v, j).into_iter().map(|ok| !ok).collect());
        let masks = DecoderMasks { memory_key_padding: pad.as_deref(), ..Default::default() };
        let out = decoder.forward(&q, &mem, masks)?;
        let mut sim = Vec::with_capacity(b * n * j);
        for (o, m) in out.data().chunks_exact(dl).zip(mem.data().chunks_exact(j * dl)) {
            for r in m.chunks_exact(dl) {
                sim.push(cosine_similarity(o, r, COSINE_EPS)?);
            }
        }
        Ok((Tensor::new(sim, &[b, n, j])?, out.reshape(&[b, n, dl])?))
    }

    /// The scores a selection sees: `sim` (B, N, J) with `dta.context` applied (a window is
    /// a stream of its own).
    pub fn apply_context(&self, sim: Tensor, valid: Option<&[bool]>) -> Result<Tensor> {
        match self.context {
            DtaContext::Pair => Ok(sim),
            DtaContext::Window => window_context(&sim, valid),
            DtaContext::Stream { memory_pairs } => stream_context(&sim, valid, memory_pairs),
        }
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

    /// Similarity, context, selection and the selected features `refs[b, n, argmax]`.
    pub fn forward(
        &self,
        target: &Tensor,
        refs: &Tensor,
        valid: Option<&[bool]>,
        rotvecs: Option<&[nalgebra::Vector3<f64>]>,
    ) -> Result<Alignment> {
        let (sim, decoder) = self.similarity(target, refs, valid, rotvecs)?;
        let sim = self.apply_context(sim, valid)?;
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
