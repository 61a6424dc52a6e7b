//! `nn.MultiheadAttention` (batch_first, eval), weight for weight.
//!
//! torch packs the q, k, v projections into `in_proj_weight` (3E, E) / `in_proj_bias`
//! (3E,), rows [0, E) for q, [E, 2E) for k, [2E, 3E) for v; q is scaled by
//! 1/sqrt(head_dim) before the dot products; heads are contiguous E/H column blocks.
//! Projections are gemms; the per-head score/softmax/weighted-sum runs either as dot
//! loops over contiguous head slices (DAP-Pose's sequences are 10-51 long, where a gemm
//! call costs more than it computes) or, for long sequences, as two gemms per head.

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::ops::activation::softmax_in_place;
use crate::ops::gemm::{self, LazyPacked};
use crate::ops::linear::Linear;
use crate::ops::matmul::{matmul_into, RhsLayout};
use crate::tensor::Tensor;
use crate::weights::Scope;

/// Which keys each query may attend to (besides the key padding mask).
#[derive(Clone, Copy, Debug, Default)]
pub enum AttnMask<'a> {
    #[default]
    None,
    /// Query i sees key j iff j <= i + offset. `Causal(0)` is torch's
    /// `generate_square_subsequent_mask` for equal lengths.
    Causal(isize),
    /// A float (Lq, Lk) mask added to the scores (`-inf` = blocked), torch's float `attn_mask`.
    Additive(&'a Tensor),
}

impl AttnMask<'_> {
    /// The standard square causal mask.
    pub fn causal() -> Self {
        AttnMask::Causal(0)
    }

    fn check(&self, lq: usize, lk: usize) -> Result<()> {
        if let AttnMask::Additive(m) = self {
            if m.shape() != [lq, lk] {
                return Err(Error::shape("MultiheadAttention", format!("attn mask {:?}, expected [{lq}, {lk}]", m.shape())));
            }
        }
        Ok(())
    }
}

/// From this many score entries per head (and at least [`GEMM_MIN_QUERIES`] queries) scores
/// and the weighted sum use gemm. Measured (an A/B of both paths, E 128-512, in the former `attention_path_timing` test; `benches/ops.rs` times the layer at these shapes): the loop
/// wins at 10x10 and for single queries (DTA's 1 x 51), gemm from 16x16 on (2x at 51x51).
const GEMM_MIN_SCORES: usize = 16 * 16;
const GEMM_MIN_QUERIES: usize = 8;

/// Below this many multiply-adds (rows x Lk x E) the loop path runs serially.
const PAR_MIN_WORK: usize = 1 << 17;

/// Dot product with 8 independent accumulators so that it vectorises (a plain
/// `zip().map().sum()` is a serial f32 dependency chain).
#[inline]
pub(crate) fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    acc.iter().sum::<f32>() + tail
}

#[derive(Clone, Debug)]
pub struct MultiheadAttention {
    embed: usize,
    heads: usize,
    /// (3E, E), q/k/v rows packed as in torch.
    in_proj_weight: Tensor,
    in_proj_bias: Option<Vec<f32>>,
    out_proj: Linear,
    /// Row ranges of `in_proj_weight` packed on first large-M use: qkv, q, kv, k, v.
    packed: [LazyPacked; 5],
    /// The fp32 backend of the projections, [`gemm::backend`] when it was built.
    backend: gemm::Backend,
}

impl MultiheadAttention {
    pub fn new(in_proj_weight: Tensor, in_proj_bias: Option<Vec<f32>>, out_proj: Linear, heads: usize) -> Result<Self> {
        let s = in_proj_weight.expect_rank("MultiheadAttention::new", 2)?;
        let embed = s[1];
        if s[0] != 3 * embed {
            return Err(Error::shape("MultiheadAttention::new", format!("in_proj_weight {s:?}, expected [3E, E]")));
        }
        if heads == 0 || embed % heads != 0 {
            return Err(Error::invalid("MultiheadAttention::new", format!("{heads} heads do not divide embed dim {embed}")));
        }
        if let Some(b) = &in_proj_bias {
            if b.len() != 3 * embed {
                return Err(Error::shape("MultiheadAttention::new", format!("in_proj_bias {}, expected {}", b.len(), 3 * embed)));
            }
        }
        if out_proj.in_features() != embed || out_proj.out_features() != embed {
            return Err(Error::shape("MultiheadAttention::new", format!("out_proj {}x{}, expected [{embed}, {embed}]", out_proj.out_features(), out_proj.in_features())));
        }
        Ok(Self { embed, heads, in_proj_weight, in_proj_bias, out_proj, packed: Default::default(), backend: gemm::backend() })
    }

    /// Reads torch's `in_proj_weight`, `in_proj_bias`, `out_proj.weight`, `out_proj.bias`.
    pub fn load(scope: &Scope, embed: usize, heads: usize) -> Result<Self> {
        let w = scope.get("in_proj_weight", &[3 * embed, embed]);
        let b = scope.get("in_proj_bias", &[3 * embed]).into_data();
        let out = Linear::load(&scope.pp("out_proj"), embed, embed, true)?;
        Self::new(w, Some(b), out, heads)
    }

    pub fn embed_dim(&self) -> usize {
        self.embed
    }
    pub fn num_heads(&self) -> usize {
        self.heads
    }
    /// The backend of the projections (the one it was built with).
    pub fn backend(&self) -> gemm::Backend {
        self.backend
    }

    /// Projects `x` (rows, E) with rows [r0, r1) of the packed weight.
    fn project(&self, x: &Tensor, r0: usize, r1: usize) -> Result<Vec<f32>> {
        let e = self.embed;
        let rows = x.num_rows();
        let w = &self.in_proj_weight.data()[r0 * e..r1 * e];
        let b = self.in_proj_bias.as_ref().map(|b| &b[r0..r1]);
        let mut y = vec![0.0f32; rows * (r1 - r0)];
        let slot = match (r0 / e.max(1), r1 / e.max(1)) {
            (0, 3) => Some(0),
            (0, 1) => Some(1),
            (1, 3) => Some(2),
            (1, 2) => Some(3),
            (2, 3) => Some(4),
            _ => None,
        };
        gemm::linear_into(self.backend, x.data(), w, b, crate::ops::Activation::Identity, rows, e, r1 - r0, &mut y, slot.map(|i| &self.packed[i]))?;
        Ok(y)
    }

    fn check_input(&self, name: &str, x: &Tensor) -> Result<(usize, usize)> {
        match *x.shape() {
            [b, l, e] if e == self.embed => Ok((b, l)),
            _ => Err(Error::shape("MultiheadAttention", format!("{name} {:?}, expected (B, L, {})", x.shape(), self.embed))),
        }
    }

    /// Self-attention `attn(x, x, x)`; `x` is (B, L, E). One gemm projects q, k and v.
    pub fn self_attention(&self, x: &Tensor, mask: AttnMask, key_padding: Option<&[bool]>) -> Result<Tensor> {
        let (b, l) = self.check_input("input", x)?;
        let e = self.embed;
        let qkv = self.project(x, 0, 3 * e)?;
        self.attend(b, l, l, (&qkv, 3 * e, 0), (&qkv, 3 * e, e), (&qkv, 3 * e, 2 * e), mask, key_padding)
    }

    /// Cross-attention `attn(q, kv, kv)`: `query` (B, Lq, E), `memory` (B, Lk, E).
    pub fn cross_attention(&self, query: &Tensor, memory: &Tensor, mask: AttnMask, key_padding: Option<&[bool]>) -> Result<Tensor> {
        let (b, lq) = self.check_input("query", query)?;
        let (bk, lk) = self.check_input("memory", memory)?;
        if b != bk {
            return Err(Error::shape("MultiheadAttention", format!("query batch {b} vs memory batch {bk}")));
        }
        let e = self.embed;
        let q = self.project(query, 0, e)?;
        let kv = self.project(memory, e, 3 * e)?;
        self.attend(b, lq, lk, (&q, e, 0), (&kv, 2 * e, 0), (&kv, 2 * e, e), mask, key_padding)
    }

    /// General `attn(query, key, value)`; key and value (B, Lk, E) may differ.
    pub fn forward(&self, query: &Tensor, key: &Tensor, value: &Tensor, mask: AttnMask, key_padding: Option<&[bool]>) -> Result<Tensor> {
        let (b, lq) = self.check_input("query", query)?;
        let (bk, lk) = self.check_input("key", key)?;
        if value.shape() != key.shape() || b != bk {
            return Err(Error::shape("MultiheadAttention", format!("query {:?}, key {:?}, value {:?}", query.shape(), key.shape(), value.shape())));
        }
        let e = self.embed;
        let q = self.project(query, 0, e)?;
        let k = self.project(key, e, 2 * e)?;
        let v = self.project(value, 2 * e, 3 * e)?;
        self.attend(b, lq, lk, (&q, e, 0), (&k, e, 0), (&v, e, 0), mask, key_padding)
    }

    /// Core: each of q/k/v is (buffer, row stride, column offset) over (B*L) rows.
    #[allow(clippy::too_many_arguments)]
    fn attend(
        &self,
        b: usize,
        lq: usize,
        lk: usize,
        q: (&[f32], usize, usize),
        k: (&[f32], usize, usize),
        v: (&[f32], usize, usize),
        mask: AttnMask,
        key_padding: Option<&[bool]>,
    ) -> Result<Tensor> {
        mask.check(lq, lk)?;
        if let Some(kp) = key_padding {
            if kp.len() != b * lk {
                return Err(Error::shape("MultiheadAttention", format!("key padding mask {} entries, expected B*Lk = {}", kp.len(), b * lk)));
            }
        }
        let (e, h) = (self.embed, self.heads);
        let hd = e / h;
        let scale = 1.0 / (hd as f32).sqrt();
        let mut ctx = vec![0.0f32; b * lq * e];
        if lq >= GEMM_MIN_QUERIES && lq * lk >= GEMM_MIN_SCORES {
            self.attend_gemm(b, lq, lk, q, k, v, mask, key_padding, scale, &mut ctx)?;
        } else {
            self.attend_loop(lq, lk, q, k, v, mask, key_padding, scale, &mut ctx);
        }
        let mut y = vec![0.0f32; b * lq * e];
        self.out_proj.forward_rows(&ctx, b * lq, crate::ops::Activation::Identity, &mut y)?;
        Tensor::new(y, &[b, lq, e])
    }

    /// Short-sequence path: dot loops over contiguous head slices, one rayon task per
    /// (batch, query) row of the context.
    #[allow(clippy::too_many_arguments)]
    fn attend_loop(
        &self,
        lq: usize,
        lk: usize,
        q: (&[f32], usize, usize),
        k: (&[f32], usize, usize),
        v: (&[f32], usize, usize),
        mask: AttnMask,
        key_padding: Option<&[bool]>,
        scale: f32,
        ctx: &mut [f32],
    ) {
        let (e, h) = (self.embed, self.heads);
        let hd = e / h;
        // A task is one (batch, query) row of the context, all heads of that row.
        let row_task = |scores: &mut Vec<f32>, (row, out): (usize, &mut [f32])| {
            let (bi, i) = (row / lq, row % lq);
            for hi in 0..h {
                let c0 = hi * hd;
                let qr = &q.0[row * q.1 + q.2 + c0..][..hd];
                for (j, s) in scores.iter_mut().enumerate() {
                    *s = if blocked(&mask, key_padding, bi, i, j, lk) {
                        f32::NEG_INFINITY
                    } else {
                        let kr = &k.0[(bi * lk + j) * k.1 + k.2 + c0..][..hd];
                        dot(qr, kr) * scale + additive(&mask, i, j)
                    };
                }
                softmax_in_place(scores);
                let o = &mut out[c0..c0 + hd];
                for (j, &p) in scores.iter().enumerate() {
                    if p != 0.0 {
                        let vr = &v.0[(bi * lk + j) * v.1 + v.2 + c0..][..hd];
                        o.iter_mut().zip(vr).for_each(|(a, &x)| *a += p * x);
                    }
                }
            }
        };
        // Rayon's per-task cost (microseconds) exceeds a small row's work: stay serial then.
        if ctx.len() * lk >= PAR_MIN_WORK {
            ctx.par_chunks_exact_mut(e).enumerate().for_each_init(|| vec![0.0f32; lk], row_task);
        } else {
            let mut scores = vec![0.0f32; lk];
            ctx.chunks_exact_mut(e).enumerate().for_each(|t| row_task(&mut scores, t));
        }
    }

    /// Long-sequence path: per (batch, head) copy q/k/v heads contiguous, S = q k^T by
    /// gemm, mask + softmax rows, O = S v by gemm, scatter into the context.
    #[allow(clippy::too_many_arguments)]
    fn attend_gemm(
        &self,
        b: usize,
        lq: usize,
        lk: usize,
        q: (&[f32], usize, usize),
        k: (&[f32], usize, usize),
        v: (&[f32], usize, usize),
        mask: AttnMask,
        key_padding: Option<&[bool]>,
        scale: f32,
        ctx: &mut [f32],
    ) -> Result<()> {
        let (e, h) = (self.embed, self.heads);
        let hd = e / h;
        let gather = |src: (&[f32], usize, usize), bi: usize, l: usize, c0: usize, mul: f32| -> Vec<f32> {
            let mut out = Vec::with_capacity(l * hd);
            for r in 0..l {
                out.extend(src.0[(bi * l + r) * src.1 + src.2 + c0..][..hd].iter().map(|&x| x * mul));
            }
            out
        };
        let heads: Vec<Result<(usize, usize, Vec<f32>)>> = (0..b * h)
            .into_par_iter()
            .map(|t| {
                let (bi, hi) = (t / h, t % h);
                let c0 = hi * hd;
                let qh = gather(q, bi, lq, c0, scale);
                let kh = gather(k, bi, lk, c0, 1.0);
                let vh = gather(v, bi, lk, c0, 1.0);
                let mut s = vec![0.0f32; lq * lk];
                matmul_into(&qh, &kh, &mut s, lq, hd, lk, RhsLayout::Transposed, false)?;
                for (i, row) in s.chunks_exact_mut(lk).enumerate() {
                    for (j, x) in row.iter_mut().enumerate() {
                        *x = if blocked(&mask, key_padding, bi, i, j, lk) { f32::NEG_INFINITY } else { *x + additive(&mask, i, j) };
                    }
                    softmax_in_place(row);
                }
                let mut o = vec![0.0f32; lq * hd];
                matmul_into(&s, &vh, &mut o, lq, lk, hd, RhsLayout::RowMajor, false)?;
                Ok((bi, c0, o))
            })
            .collect();
        for r in heads {
            let (bi, c0, o) = r?;
            for (i, orow) in o.chunks_exact(hd).enumerate() {
                ctx[(bi * lq + i) * e + c0..][..hd].copy_from_slice(orow);
            }
        }
        Ok(())
    }
}

#[inline]
fn blocked(mask: &AttnMask, key_padding: Option<&[bool]>, bi: usize, i: usize, j: usize, lk: usize) -> bool {
    if let Some(kp) = key_padding {
        if kp[bi * lk + j] {
            return true;
        }
    }
    matches!(mask, AttnMask::Causal(off) if j as isize > i as isize + off)
}

#[inline]
fn additive(mask: &AttnMask, i: usize, j: usize) -> f32 {
    match mask {
        AttnMask::Additive(m) => m.data()[i * m.shape()[1] + j],
        _ => 0.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pseudo(shape: &[usize], seed: usize) -> Tensor {
        Tensor::from_fn(shape, |i| (((i * 2654435761 + seed * 7919) % 1000) as f32 / 1000.0) - 0.5)
    }

    fn mha(e: usize, h: usize) -> MultiheadAttention {
        let out = Linear::new(pseudo(&[e, e], 3), Some(pseudo(&[e], 4).into_data())).unwrap();
        MultiheadAttention::new(pseudo(&[3 * e, e], 1), Some(pseudo(&[3 * e], 2).into_data()), out, h).unwrap()
    }

    #[test]
    fn gemm_path_matches_loop_path() {
        let m = mha(16, 4);
        let x = pseudo(&[2, 70, 16], 5);
        // 70*70 >= GEMM_MIN_SCORES takes the gemm path; compare with per-row calls (loop path).
        let full = m.self_attention(&x, AttnMask::causal(), None).unwrap();
        for i in [0usize, 33, 69] {
            // Query i alone against all keys with the causal offset i reproduces row i.
            let qi = Tensor::cat(&[&x.narrow(1, i, 1).unwrap()], 1).unwrap();
            let got = m.forward(&qi, &x, &x, AttnMask::Causal(i as isize), None).unwrap();
            for bi in 0..2 {
                let want = &full.data()[(bi * 70 + i) * 16..][..16];
                let have = &got.data()[bi * 16..][..16];
                let d = want.iter().zip(have).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
                assert!(d < 1e-5, "row {i}: {d}");
            }
        }
    }

    /// Built inside `with_backend`, the projections stay on that backend when run outside it
    /// (on rayon's threads too) and agree across backends.
    #[test]
    fn keeps_the_backend_it_was_built_with() {
        let x = pseudo(&[2, 70, 16], 5);
        let reference = mha(16, 4).self_attention(&x, AttnMask::causal(), None).unwrap();
        for backend in gemm::available_backends() {
            let m = gemm::with_backend(backend, || Ok(mha(16, 4))).unwrap();
            assert_eq!((m.backend(), m.out_proj.backend()), (backend, backend));
            let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap();
            let y = pool.install(|| m.self_attention(&x, AttnMask::causal(), None)).unwrap();
            let d = y.max_abs_diff(&reference).unwrap();
            assert!(d < 1e-5, "{backend:?}: {d}");
        }
    }

    #[test]
    fn fully_masked_query_gives_out_proj_bias() {
        let m = mha(8, 2);
        let x = pseudo(&[1, 3, 8], 6);
        let kp = [true, true, true];
        let y = m.self_attention(&x, AttnMask::None, Some(&kp)).unwrap();
        let bias = m.out_proj.bias().unwrap();
        assert!(y.data()[..8].iter().zip(bias).all(|(a, b)| (a - b).abs() < 1e-6));
    }

    #[test]
    fn rejects_bad_shapes() {
        let m = mha(8, 2);
        assert!(m.self_attention(&Tensor::zeros(&[1, 3, 6]), AttnMask::None, None).is_err());
        assert!(m.self_attention(&Tensor::zeros(&[1, 3, 8]), AttnMask::None, Some(&[false; 2])).is_err());
        let bad = Tensor::zeros(&[2, 2]);
        assert!(m.self_attention(&Tensor::zeros(&[1, 3, 8]), AttnMask::Additive(&bad), None).is_err());
        assert!(MultiheadAttention::new(pseudo(&[24, 8], 1), None, Linear::new(pseudo(&[8, 8], 1), None).unwrap(), 3).is_err());
    }
}
