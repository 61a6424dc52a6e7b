//! Convolutions as im2col + one `gemm` per image, with bias and activation fused into a
//! single pass over the output.
//!
//! The visual encoder is ~all of the runtime's FLOPs, so this is the hot path: the column
//! buffer is reused per thread (no allocation per call after the first), im2col fills it
//! in parallel with slice copies instead of per-element bounds checks, and a 1x1/stride-1
//! conv skips im2col entirely (its input already is the column matrix).

use std::cell::RefCell;

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::ops::activation::Activation;
use crate::ops::matmul::matmul_strided;
use crate::ops::norm::BatchNorm;
use crate::ops::gemm::{self, bf16::PackedLhsBf16, Epilogue, Lhs, Out, PackedLhs, Precision, Rhs, NR};
use crate::ops::winograd::{self, WinogradWeight};
/// The conv's geometry and input live in a leaf that the Winograd conv shares; `ConvGeom`
/// is re-exported here, its old home.
pub use crate::ops::conv_input::ConvGeom;
use crate::ops::conv_input::ConvInput;
use crate::tensor::Tensor;
use crate::weights::Scope;

thread_local! {
    /// Reused im2col buffer; it only grows, to the largest layer seen on this thread.
    static COLS: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Minimum column-matrix size before im2col is split over rayon.
const PAR_MIN_COLS: usize = 1 << 14;

/// Fills `cols` ((C*kh*kw), ((oy1-oy0)*wo)) row-major from one image `x` (C, h, w): the
/// columns of output rows `oy0..oy1`. C is implied by the length of `cols`.
#[allow(clippy::too_many_arguments)]
fn im2col(x: &[f32], h: usize, w: usize, g: &ConvGeom, oy0: usize, oy1: usize, wo: usize, cols: &mut [f32], parallel: bool) {
    let [kh, kw] = g.kernel;
    let [sh, sw] = g.stride;
    let [ph, pw] = g.padding;
    let n = (oy1 - oy0) * wo;
    if n == 0 {
        return;
    }
    let fill_row = |r: usize, dst: &mut [f32]| {
        let ch = r / (kh * kw);
        let ki = (r / kw) % kh;
        let kj = r % kw;
        let src = &x[ch * h * w..(ch + 1) * h * w];
        // Valid output columns: 0 <= ox*sw + kj - pw < w.
        let ox_lo = if kj >= pw { 0 } else { (pw - kj).div_ceil(sw) };
        let ox_hi = if w + pw > kj { ((w + pw - kj - 1) / sw + 1).min(wo) } else { 0 };
        for (idx, drow) in dst.chunks_exact_mut(wo).enumerate() {
            let iy = ((oy0 + idx) * sh + ki) as isize - ph as isize;
            if iy < 0 || iy >= h as isize || ox_lo >= ox_hi {
                drow.fill(0.0);
                continue;
            }
            let srow = &src[iy as usize * w..(iy as usize + 1) * w];
            drow[..ox_lo].fill(0.0);
            drow[ox_hi..].fill(0.0);
            let ix0 = ox_lo * sw + kj - pw;
            let mid = &mut drow[ox_lo..ox_hi];
            if sw == 1 {
                mid.copy_from_slice(&srow[ix0..ix0 + mid.len()]);
            } else {
                mid.iter_mut().zip(srow[ix0..].iter().step_by(sw)).for_each(|(d, s)| *d = *s);
            }
        }
    };
    if parallel && cols.len() >= PAR_MIN_COLS {
        cols.par_chunks_exact_mut(n).enumerate().for_each(|(r, dst)| fill_row(r, dst));
    } else {
        cols.chunks_exact_mut(n).enumerate().for_each(|(r, dst)| fill_row(r, dst));
    }
}

/// A raw output pointer shared by conv tasks that write disjoint column blocks.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: tasks write disjoint elements (see `Conv2d::forward`); the pointee outlives them.
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

impl OutPtr {
    /// Via a method so closures capture the `Send` wrapper, not its raw field.
    fn at(self, offset: usize) -> *mut f32 {
        self.0.wrapping_add(offset)
    }
}

/// Adds the per-channel bias and applies the activation to `n` columns of each of the
/// `cout` rows at `dst + o * plane`.
///
/// # Safety
/// As [`matmul_strided`]'s `dst`: valid, and exclusively this call's, for those elements.
#[allow(clippy::too_many_arguments)]
unsafe fn bias_act(dst: OutPtr, plane: usize, cout: usize, n: usize, bias: Option<&[f32]>, act: Activation, parallel: bool) {
    if bias.is_none() && act == Activation::Identity {
        return;
    }
    let work = |o: usize| {
        // SAFETY: row o's n elements are inside this call's exclusive region.
        let row = unsafe { std::slice::from_raw_parts_mut(dst.at(o * plane), n) };
        if let Some(b) = bias {
            let bo = b[o];
            row.iter_mut().for_each(|v| *v += bo);
        }
        act.apply_slice(row);
    };
    if parallel && cout * n >= PAR_MIN_COLS {
        (0..cout).into_par_iter().for_each(work);
    } else {
        (0..cout).for_each(work);
    }
}

/// Runs `f` on this thread's reused column buffer, at least `len` long.
fn with_cols<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    let mut f = Some(f);
    let mut run = |buf: &mut Vec<f32>| {
        if buf.len() < len {
            buf.resize(len, 0.0);
        }
        (f.take().expect("called once"))(&mut buf[..len])
    };
    COLS.with(|cell| match cell.try_borrow_mut() {
        Ok(mut buf) => run(&mut buf),
        // Re-entered on this thread (a rayon worker that stole another conv while
        // waiting inside ours): use a private buffer instead.
        Err(_) => run(&mut Vec::new()),
    })
}

/// A column block holds at most this many floats (4 MiB), so that im2col's output is still
/// in cache when gemm reads it, and the buffer stays small for big images.
const COL_BLOCK_FLOATS: usize = 1 << 20;
/// Blocks narrower than this make gemm repack the weights too often.
const MIN_BLOCK_COLS: usize = 2048;
/// Row blocking (and image-parallel tasks) only pays off for a short reduction: with
/// `k = cin*kh*kw` above this, one rayon-parallel gemm per image is faster. Measured with
/// the former `conv_timing` test (paper sizes, 2 cores; `benches/ops.rs` times these layers now): k = 294 (conv1) 26 ms blocked vs 44 ms whole;
/// k = 1600 (conv2) 79 ms blocked vs 59 ms whole; k >= 2304 equal.
const BLOCK_MAX_K: usize = 1024;

/// Output rows per block for a (k, ho*wo) column matrix and a batch of `b` images.
fn rows_per_block(k: usize, ho: usize, wo: usize, b: usize) -> usize {
    let threads = rayon::current_num_threads().max(1);
    let plane = ho * wo;
    let max_cols = (COL_BLOCK_FLOATS / k.max(1)).max(MIN_BLOCK_COLS);
    // Enough blocks for every thread when the batch alone does not provide them.
    let target = if b >= 2 * threads { max_cols } else { plane.div_ceil(2 * threads / b.max(1)).clamp(MIN_BLOCK_COLS, max_cols) };
    (target / wo.max(1)).clamp(1, ho.max(1))
}

/// How a conv holds its weight: as loaded (portable backend), or only packed for the
/// AVX-512 kernels (the unpacked copy is dropped at load: the packed one is all a forward
/// reads).
#[derive(Clone, Debug)]
enum ConvWeight {
    /// (cout, cin, kh, kw), torch layout; read by gemm as a (cout, cin*kh*kw) matrix.
    Dense(Tensor),
    /// fp32, packed at construction (a BatchNorm folded in place).
    Packed(PackedLhs),
    /// bf16, rounded once at construction; a folded BatchNorm's per-channel scale stays
    /// fp32 and is applied in the epilogue (`row_scale`).
    Bf16 { packed: PackedLhsBf16, row_scale: Option<Vec<f32>> },
    /// fp32 3x3 stride-1 or 5x5 stride-2: transformed for the Winograd conv
    /// (ops/winograd.rs).
    Winograd(WinogradWeight),
}

/// `nn.Conv2d` (groups 1, dilation 1, zero padding), optionally with a folded BatchNorm
/// and a fused activation.
#[derive(Clone, Debug)]
pub struct Conv2d {
    weight: ConvWeight,
    /// (cout, cin, kh, kw)
    shape: [usize; 4],
    bias: Option<Vec<f32>>,
    geom: ConvGeom,
    activation: Activation,
}

/// Below this many input channels a 3x3 stride-1 conv stays direct (the transforms would
/// outweigh the saved multiply-adds).
const WINOGRAD_MIN_CIN: usize = 16;

/// The weight as the backend, the load's precision and the geometry want it (`tile`: the
/// Winograd tile asked for, used where the geometry allows it).
fn store_weight(weight: Tensor, stride: [usize; 2], padding: [usize; 2], tile: Option<winograd::WinogradTile>) -> ConvWeight {
    let s = weight.shape();
    let (m, k) = (s[0], s[1] * s[2] * s[3]);
    match (gemm::load_precision(), gemm::backend()) {
        // load_precision is Bf16 only inside with_precision, which checked the CPU (AVX512-
        // BF16, hence AVX-512F for the driver). bf16 has its own kernels whichever fp32
        // backend is chosen: falling back to fp32 here would be a silent change of precision.
        (Precision::Bf16, _) => ConvWeight::Bf16 { packed: PackedLhsBf16::new(weight.data(), m, k), row_scale: None },
        // The portable backend has no packed or Winograd form: direct im2col + gemm crate.
        (Precision::Fp32, gemm::Backend::Portable) => ConvWeight::Dense(weight),
        (Precision::Fp32, gemm::Backend::Avx512) => match tile {
            Some(tile) if s[1] >= WINOGRAD_MIN_CIN && s[2..] == [3, 3] && stride == [1, 1] => ConvWeight::Winograd(WinogradWeight::new(weight.data(), s[0], s[1], tile)),
            // conv3 of FlowNetS in its polyphase form (ops/winograd.rs)
            Some(tile) if s[1] >= WINOGRAD_MIN_CIN && s[2..] == [5, 5] && stride == [2, 2] && padding == [2, 2] => ConvWeight::Winograd(WinogradWeight::new_k5s2(weight.data(), s[0], s[1], tile)),
            _ => ConvWeight::Packed(PackedLhs::new(weight.data(), m, k)),
        },
    }
}

/// Fills packed B strips (`gemm::RhsPacker` layout) with the im2col columns of a batch:
/// column n = (image n / plane, output pixel n % plane), row r = (ci, ky, kx) of the kernel.
#[allow(clippy::too_many_arguments)]
fn im2col_pack(inp: &ConvInput, g: &ConvGeom, wo: usize, plane: usize, k0: usize, kc: usize, n0: usize, nc: usize, dst: &mut [f32]) {
    let (h, w) = (inp.h, inp.w);
    let [kh, kw] = g.kernel;
    let [sh, sw] = g.stride;
    let [ph, pw] = g.padding;
    for s in 0..nc.div_ceil(NR) {
        let d = &mut dst[s * kc * NR..(s + 1) * kc * NR];
        let ns = n0 + s * NR;
        let cnt = NR.min(n0 + nc - ns);
        if cnt < NR {
            d.chunks_exact_mut(NR).for_each(|r| r[cnt..].fill(0.0));
        }
        let mut j = 0;
        while j < cnt {
            let n = ns + j;
            let (bi, p) = (n / plane, n % plane);
            let (oy, ox0) = (p / wo, p % wo);
            let len = (cnt - j).min(wo - ox0);
            let img = inp.image(bi);
            let ix_base = (ox0 * sw) as isize - pw as isize;
            let shift = inp.shift;
            let seg = gemm::Im2colSegment { img: img.as_ptr(), h, w, kh, kw, sh, sw, ph, oy, ix_base, shift, k0, kc, len };
            // SAFETY: img is the whole image, d holds kc rows of NR.
            if unsafe { gemm::im2col_segment(&seg, d[j..].as_mut_ptr()) } {
                j += len;
                continue;
            }
            let (mut ci, mut ky, mut kx) = (k0 / (kh * kw), (k0 / kw) % kh, k0 % kw);
            for kk in 0..kc {
                let seg = &mut d[kk * NR + j..kk * NR + j + len];
                let iy = (oy * sh + ky) as isize - ph as isize;
                if iy < 0 || iy >= h as isize {
                    seg.fill(0.0);
                } else {
                    // Output column ox0 + t reads ix = (ox0 + t) * sw + kx - pw (zero outside [0, w)).
                    let row = &img[(ci * h + iy as usize) * w..][..w];
                    gemm::pack_run(seg, row, ix_base + kx as isize, sw, shift);
                }
                kx += 1;
                if kx == kw {
                    kx = 0;
                    ky += 1;
                    if ky == kh {
                        ky = 0;
                        ci += 1;
                    }
                }
            }
            j += len;
        }
    }
}

impl Conv2d {
    pub fn new(weight: Tensor, bias: Option<Vec<f32>>, stride: [usize; 2], padding: [usize; 2]) -> Result<Self> {
        Self::new_for(weight, bias, stride, padding, None)
    }

    /// As [`Conv2d::new`] for a conv that will run at output size `out_hw` (it picks the
    /// algorithm: Winograd for the big 3x3 stride-1 and 5x5 stride-2 convs,
    /// [`winograd::tile_for`]; [`Conv2d::new`] and an unknown size give the direct conv);
    /// any input size still works.
    pub fn new_for(weight: Tensor, bias: Option<Vec<f32>>, stride: [usize; 2], padding: [usize; 2], out_hw: Option<(usize, usize)>) -> Result<Self> {
        let s = weight.shape();
        let macs = s.iter().product::<usize>() * out_hw.map_or(0, |(h, w)| h * w);
        let tile = winograd::tile_for(s.get(2).copied().unwrap_or(0), s.first().copied().unwrap_or(0), out_hw, macs);
        Self::new_with_tile(weight, bias, stride, padding, tile)
    }

    /// As [`Conv2d::new`] with the algorithm given: `Some(tile)` runs a 3x3 stride-1 or a
    /// 5x5 stride-2 (padding 2) fp32 conv with at least 16 input channels as a Winograd
    /// conv with that tile, `None` (or any other conv) directly (A/B comparisons, tests).
    pub fn new_with_tile(weight: Tensor, bias: Option<Vec<f32>>, stride: [usize; 2], padding: [usize; 2], tile: Option<winograd::WinogradTile>) -> Result<Self> {
        let s = weight.expect_rank("Conv2d::new", 4)?;
        let (cout, kh, kw) = (s[0], s[2], s[3]);
        if let Some(b) = &bias {
            if b.len() != cout {
                return Err(Error::shape("Conv2d::new", format!("bias {} for {cout} output channels", b.len())));
            }
        }
        if stride.contains(&0) {
            return Err(Error::invalid("Conv2d::new", "stride 0"));
        }
        if kh == 0 || kw == 0 {
            return Err(Error::invalid("Conv2d::new", "empty kernel"));
        }
        let shape = [s[0], s[1], kh, kw];
        Ok(Self { weight: store_weight(weight, stride, padding, tile), shape, bias, geom: ConvGeom { kernel: [kh, kw], stride, padding }, activation: Activation::Identity })
    }

    /// Reads `weight` (cout, cin, k, k) and, when `bias`, `bias` (cout,) from `scope`.
    #[allow(clippy::too_many_arguments)]
    pub fn load(scope: &Scope, cin: usize, cout: usize, k: usize, stride: usize, padding: usize, bias: bool) -> Result<Self> {
        Self::load_for(scope, cin, cout, k, stride, padding, bias, None)
    }

    /// As [`Conv2d::load`], for output size `out_hw` ([`Conv2d::new_for`]).
    #[allow(clippy::too_many_arguments)]
    pub fn load_for(scope: &Scope, cin: usize, cout: usize, k: usize, stride: usize, padding: usize, bias: bool, out_hw: Option<(usize, usize)>) -> Result<Self> {
        let w = scope.get("weight", &[cout, cin, k, k]);
        let b = if bias { Some(scope.get("bias", &[cout]).into_data()) } else { None };
        Self::new_for(w, b, [stride, stride], [padding, padding], out_hw)
    }

    /// The Winograd tile of this conv, None for a direct one.
    pub fn winograd_tile(&self) -> Option<winograd::WinogradTile> {
        match &self.weight {
            ConvWeight::Winograd(wg) => Some(wg.tile()),
            _ => None,
        }
    }

    /// The conv followed by `bn` as one conv (eval mode): what the runtime does at load.
    /// fp32: the same floats as folding the unpacked weight (`w * scale`, then packing).
    pub fn fold_batch_norm(self, bn: &BatchNorm) -> Result<Self> {
        let cout = self.out_channels();
        if bn.channels() != cout {
            return Err(Error::shape("BatchNorm::fold", format!("{} channels for a conv of {cout} outputs", bn.channels())));
        }
        let bias: Vec<f32> = (0..cout).map(|i| self.bias.as_ref().map_or(0.0, |b| b[i]) * bn.scale()[i] + bn.shift()[i]).collect();
        let weight = match self.weight {
            ConvWeight::Dense(w) => ConvWeight::Dense(bn.fold(&w, None)?.0),
            ConvWeight::Packed(mut p) => {
                p.scale_rows(bn.scale());
                ConvWeight::Packed(p)
            }
            ConvWeight::Winograd(mut wg) => {
                wg.scale_rows(bn.scale());
                ConvWeight::Winograd(wg)
            }
            ConvWeight::Bf16 { packed, row_scale } => {
                let s = match row_scale {
                    Some(s) => s.iter().zip(bn.scale()).map(|(a, b)| a * b).collect(),
                    None => bn.scale().to_vec(),
                };
                ConvWeight::Bf16 { packed, row_scale: Some(s) }
            }
        };
        Ok(Self { weight, bias: Some(bias), ..self })
    }

    /// Fuses `act` into the output pass.
    pub fn with_activation(self, activation: Activation) -> Self {
        Self { activation, ..self }
    }

    pub fn in_channels(&self) -> usize {
        self.shape[1]
    }
    pub fn out_channels(&self) -> usize {
        self.shape[0]
    }
    pub fn geom(&self) -> ConvGeom {
        self.geom
    }
    /// The unpacked weight (cout, cin, kh, kw): only on the portable backend (the AVX-512
    /// backends keep the packed copy alone).
    pub fn weight(&self) -> Option<&Tensor> {
        match &self.weight {
            ConvWeight::Dense(w) => Some(w),
            _ => None,
        }
    }
    /// The precision the weight was packed for.
    pub fn precision(&self) -> Precision {
        match self.weight {
            ConvWeight::Bf16 { .. } => Precision::Bf16,
            _ => Precision::Fp32,
        }
    }
    /// Bytes of weight held (memory accounting).
    pub fn weight_bytes(&self) -> usize {
        match &self.weight {
            ConvWeight::Dense(w) => w.numel() * 4,
            ConvWeight::Packed(p) => p.bytes(),
            ConvWeight::Bf16 { packed, .. } => packed.bytes(),
            ConvWeight::Winograd(wg) => wg.bytes(),
        }
    }
    pub fn bias(&self) -> Option<&[f32]> {
        self.bias.as_deref()
    }

    /// (B, cin, h, w) -> (B, cout, ho, wo); a rank-3 (cin, h, w) input gives rank 3.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let unbatched = x.rank() == 3;
        let (b, c, h, w) = match *x.shape() {
            [c, h, w] => (1, c, h, w),
            [b, c, h, w] => (b, c, h, w),
            _ => return Err(Error::shape("Conv2d", format!("input {:?}, expected (B, C, H, W)", x.shape()))),
        };
        if c != self.in_channels() {
            return Err(Error::shape("Conv2d", format!("input {:?} has {c} channels, weight wants {}", x.shape(), self.in_channels())));
        }
        let (ho, wo) = self.geom.output_hw(h, w)?;
        let cout = self.out_channels();
        let k = c * self.geom.kernel[0] * self.geom.kernel[1];
        let plane = ho * wo;
        let shape: Vec<usize> = if unbatched { vec![cout, ho, wo] } else { vec![b, cout, ho, wo] };
        let weight = match &self.weight {
            ConvWeight::Dense(w) => w.data(),
            _ => {
                let mut out = Vec::new();
                self.forward_into(&ConvInput::dense(x.data(), b, c, h, w), &mut out)?;
                return Tensor::new(out, &shape);
            }
        };
        let mut out = vec![0.0f32; b * cout * plane];
        let direct = self.geom.kernel == [1, 1] && self.geom.stride == [1, 1] && self.geom.padding == [0, 0];
        // Work is split into tasks = (image, block of output rows); each task im2cols its
        // block into a thread-local buffer, gemms it straight into the output columns of
        // that block and applies bias + activation there. Small-k convs run the tasks on
        // rayon; large-k convs (and a single task) run images in turn and let im2col and
        // gemm parallelise internally.
        let blocked = direct || k <= BLOCK_MAX_K;
        let rb = if blocked && !direct { rows_per_block(k, ho, wo, b) } else { ho };
        let nblocks = ho.div_ceil(rb).max(1);
        let tasks = b * nblocks;
        let out_ptr = OutPtr(out.as_mut_ptr());
        let (geom, bias, act) = (&self.geom, self.bias.as_deref(), self.activation);
        let run_task = |t: usize, parallel: bool| -> Result<()> {
            let (bi, blk) = (t / nblocks, t % nblocks);
            let (oy0, oy1) = (blk * rb, ((blk + 1) * rb).min(ho));
            let n = (oy1 - oy0) * wo;
            let img = &x.data()[bi * c * h * w..(bi + 1) * c * h * w];
            // SAFETY: task t owns columns [oy0*wo, oy1*wo) of the cout rows of image bi:
            // disjoint from every other task and inside `out`, which outlives the tasks.
            unsafe {
                let dst = OutPtr(out_ptr.at(bi * cout * plane + oy0 * wo));
                if direct {
                    matmul_strided(weight, &img[oy0 * wo..], plane, dst.at(0), plane, cout, k, n)?;
                } else {
                    with_cols(k * n, |cols| {
                        im2col(img, h, w, geom, oy0, oy1, wo, cols, parallel);
                        matmul_strided(weight, cols, n, dst.at(0), plane, cout, k, n)
                    })?;
                }
                bias_act(dst, plane, cout, n, bias, act, parallel);
            }
            Ok(())
        };
        if tasks == 1 || !blocked {
            (0..tasks).try_for_each(|t| run_task(t, true))?;
        } else {
            (0..tasks).into_par_iter().try_for_each(|t| run_task(t, false))?;
        }
        Tensor::new(out, &shape)
    }

    /// As [`Conv2d::forward`] on a [`ConvInput`], into `out` (cleared; its capacity is
    /// reused, so a caller that keeps its buffers allocates nothing in the steady state).
    /// Returns (ho, wo); `out` holds (b, cout, ho, wo).
    pub(crate) fn forward_into(&self, inp: &ConvInput, out: &mut Vec<f32>) -> Result<(usize, usize)> {
        inp.check()?;
        if inp.c != self.in_channels() {
            return Err(Error::shape("Conv2d", format!("input has {} channels, weight wants {}", inp.c, self.in_channels())));
        }
        let (ho, wo) = self.geom.output_hw(inp.h, inp.w)?;
        match &self.weight {
            ConvWeight::Dense(_) => {
                let y = self.forward(&inp.to_tensor()?)?;
                out.clear();
                out.extend_from_slice(y.data());
            }
            _ => {
                let len = inp.b * self.out_channels() * ho * wo;
                out.clear();
                out.reserve(len);
                // SAFETY: out has capacity for the (b, cout, ho, wo) output, every element of
                // which forward_packed writes exactly once; hence set_len.
                unsafe {
                    self.forward_packed(inp, wo, ho * wo, out.as_mut_ptr());
                    out.set_len(len);
                }
            }
        }
        Ok((ho, wo))
    }

    /// The AVX-512 path: one product over the columns of every image, im2col packed
    /// straight into the kernel's B layout, bias + activation in the kernel's epilogue.
    ///
    /// # Safety
    /// `out` is valid for writes of the (b, cout, plane) output, which this call writes
    /// completely (every element exactly once).
    unsafe fn forward_packed(&self, inp: &ConvInput, wo: usize, plane: usize, out: *mut f32) {
        let cout = self.out_channels();
        let k = self.shape[1] * self.shape[2] * self.shape[3];
        let (lhs, row_scale) = match &self.weight {
            ConvWeight::Packed(p) => (Lhs::Packed(p), None),
            ConvWeight::Bf16 { packed, row_scale } => (Lhs::PackedBf16(packed), row_scale.as_deref()),
            ConvWeight::Winograd(wg) => {
                let ho = plane / wo.max(1);
                let pad = if wg.phases() == 4 { [1, 1] } else { self.geom.padding };
                // SAFETY: forwarded (the whole (b, cout, ho, wo) output).
                return unsafe { wg.forward(inp, pad, ho, wo, self.bias.as_deref(), self.activation, out) };
            }
            ConvWeight::Dense(_) => unreachable!("forward_packed runs on packed weights"),
        };
        let b = inp.b;
        let n = b * plane;
        let geom = self.geom;
        let packer = |k0: usize, kc: usize, n0: usize, nc: usize, dst: &mut [f32]| im2col_pack(inp, &geom, wo, plane, k0, kc, n0, nc, dst);
        let epi = Epilogue { bias_rows: self.bias.as_deref(), scale_rows: row_scale, activation: self.activation, ..Default::default() };
        // Columns of all images go into one product when no NR strip crosses an image
        // (plane a multiple of NR, or one image); otherwise through a (cout, B*plane) buffer.
        let merged = b == 1 || plane.is_multiple_of(NR);
        if merged {
            let dst = Out { ptr: out, ldc: plane, plane, batch_stride: cout * plane };
            // SAFETY: the CPU has AVX-512F (packed fp32 weights exist only on the AVX-512
            // backend, bf16 ones only with a bf16 kernel, i.e. AVX512-BF16); the gemm writes
            // every element of the (b, cout, plane) output once.
            unsafe { gemm::gemm(cout, n, k, lhs, Rhs::Packer(&packer), dst, &epi, true) };
        } else {
            let mut tmp: Vec<f32> = Vec::with_capacity(cout * n);
            // SAFETY: as above, for the (cout, n) matrix.
            unsafe {
                gemm::gemm(cout, n, k, lhs, Rhs::Packer(&packer), Out::matrix(tmp.as_mut_ptr(), n), &epi, true);
                tmp.set_len(cout * n);
            }
            for bi in 0..b {
                for o in 0..cout {
                    // SAFETY: image bi, channel o of the caller's (b, cout, plane) output.
                    unsafe { std::ptr::copy_nonoverlapping(tmp.as_ptr().add(o * n + bi * plane), out.add((bi * cout + o) * plane), plane) };
                }
            }
        }
    }
}

/// `nn.Conv1d` (groups 1, dilation 1, zero padding): a Conv2d over a height-1 image, fp32
/// under every load precision.
#[derive(Clone, Debug)]
pub struct Conv1d {
    inner: Conv2d,
}

impl Conv1d {
    /// `weight` is torch's (cout, cin, k).
    pub fn new(weight: Tensor, bias: Option<Vec<f32>>, stride: usize, padding: usize) -> Result<Self> {
        let s = weight.expect_rank("Conv1d::new", 3)?;
        let shape = [s[0], s[1], 1, s[2]];
        let w = weight.reshape(&shape)?;
        // Always fp32: the inertial encoder's convs are ~1 % of the FLOPs but feed the DTA
        // argmax directly; bf16 there doubles the argmax flips for a millisecond.
        Ok(Self { inner: gemm::with_precision(Precision::Fp32, || Conv2d::new(w, bias, [1, stride], [0, padding]))? })
    }

    pub fn load(scope: &Scope, cin: usize, cout: usize, k: usize, stride: usize, padding: usize, bias: bool) -> Result<Self> {
        let w = scope.get("weight", &[cout, cin, k]);
        let b = if bias { Some(scope.get("bias", &[cout]).into_data()) } else { None };
        Self::new(w, b, stride, padding)
    }

    pub fn fold_batch_norm(self, bn: &BatchNorm) -> Result<Self> {
        Ok(Self { inner: self.inner.fold_batch_norm(bn)? })
    }

    pub fn with_activation(self, activation: Activation) -> Self {
        Self { inner: self.inner.with_activation(activation) }
    }

    pub fn in_channels(&self) -> usize {
        self.inner.in_channels()
    }
    pub fn out_channels(&self) -> usize {
        self.inner.out_channels()
    }

    /// Output length for input length `l`.
    pub fn output_len(&self, l: usize) -> Result<usize> {
        Ok(self.inner.geom.output_hw(1, l)?.1)
    }

    /// (B, cin, l) -> (B, cout, lo); a rank-2 (cin, l) input gives rank 2.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, l, unbatched) = match *x.shape() {
            [c, l] => (1, c, l, true),
            [b, c, l] => (b, c, l, false),
            _ => return Err(Error::shape("Conv1d", format!("input {:?}, expected (B, C, L)", x.shape()))),
        };
        let y = self.inner.forward(&x.reshaped(&[b, c, 1, l])?)?;
        let (cout, lo) = (y.shape()[1], y.shape()[3]);
        if unbatched { y.reshape(&[cout, lo]) } else { y.reshape(&[b, cout, lo]) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Direct 7-loop convolution as the reference.
    fn naive(x: &Tensor, w: &Tensor, bias: Option<&[f32]>, s: [usize; 2], p: [usize; 2]) -> Tensor {
        let (b, c, h, wd) = (x.shape()[0], x.shape()[1], x.shape()[2], x.shape()[3]);
        let (co, kh, kw) = (w.shape()[0], w.shape()[2], w.shape()[3]);
        let ho = (h + 2 * p[0] - kh) / s[0] + 1;
        let wo = (wd + 2 * p[1] - kw) / s[1] + 1;
        let mut out = Tensor::zeros(&[b, co, ho, wo]);
        for n in 0..b {
            for o in 0..co {
                for y in 0..ho {
                    for xx in 0..wo {
                        let mut acc = bias.map_or(0.0, |b| b[o]);
                        for ci in 0..c {
                            for i in 0..kh {
                                for j in 0..kw {
                                    let iy = (y * s[0] + i) as isize - p[0] as isize;
                                    let ix = (xx * s[1] + j) as isize - p[1] as isize;
                                    if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < wd {
                                        acc += x.data()[((n * c + ci) * h + iy as usize) * wd + ix as usize]
                                            * w.data()[((o * c + ci) * kh + i) * kw + j];
                                    }
                                }
                            }
                        }
                        out.data_mut()[((n * co + o) * ho + y) * wo + xx] = acc;
                    }
                }
            }
        }
        out
    }

    fn pseudo(shape: &[usize], seed: usize) -> Tensor {
        Tensor::from_fn(shape, |i| (((i * 2654435761 + seed * 97) % 1000) as f32 / 500.0) - 1.0)
    }

    /// A conv built on `backend` ([`gemm::with_backend`]), checked to be in that backend's
    /// form: the portable one keeps the dense weight (direct im2col + gemm crate), the
    /// AVX-512 one only its packed (or Winograd) copy.
    fn conv_on(backend: gemm::Backend, build: impl FnOnce() -> Result<Conv2d>) -> Conv2d {
        let conv = gemm::with_backend(backend, build).unwrap();
        assert_eq!(conv.weight().is_some(), backend == gemm::Backend::Portable, "{backend:?}: the conv is not in its backend's form");
        conv
    }

    #[test]
    fn conv2d_matches_naive_over_geometries() {
        for backend in gemm::available_backends() {
            for &(k, s, p, h, w) in &[(3, 1, 1, 7, 9), (3, 2, 1, 8, 8), (5, 2, 2, 9, 11), (7, 2, 3, 10, 13), (1, 1, 0, 4, 5), (3, 3, 0, 10, 7), (5, 1, 4, 3, 3)] {
                let x = pseudo(&[2, 3, h, w], 1);
                let wt = pseudo(&[4, 3, k, k], 2);
                let bias = vec![0.5, -0.25, 0.0, 1.0];
                let conv = conv_on(backend, || Conv2d::new(wt.clone(), Some(bias.clone()), [s, s], [p, p]));
                let got = conv.forward(&x).unwrap();
                let want = naive(&x, &wt, Some(&bias), [s, s], [p, p]);
                let d = got.max_abs_diff(&want).unwrap();
                assert!(d < 1e-4, "{backend:?} k{k} s{s} p{p} {h}x{w}: {d}");
            }
        }
    }

    #[test]
    fn conv2d_blocked_rows_match_naive() {
        // A 4-thread pool makes a single 130x160 image split into row blocks (and the batch
        // of 3 into per-image tasks), whatever the machine's core count.
        let pool = rayon::ThreadPoolBuilder::new().num_threads(4).build().unwrap();
        for backend in gemm::available_backends() {
            for &(b, k, s, p) in &[(1, 3, 1, 1), (1, 7, 2, 3), (3, 5, 2, 2), (1, 1, 1, 0)] {
                let x = pseudo(&[b, 3, 130, 160], 5);
                let wt = pseudo(&[6, 3, k, k], 6);
                let bias = vec![0.1, 0.2, -0.3, 0.0, 0.5, -0.5];
                let conv = conv_on(backend, || Conv2d::new(wt.clone(), Some(bias.clone()), [s, s], [p, p])).with_activation(Activation::LeakyRelu(0.1));
                let (ho, wo) = conv.geom().output_hw(130, 160).unwrap();
                assert!(k == 1 || b > 1 || pool.install(|| rows_per_block(3 * k * k, ho, wo, b)) < ho);
                let got = pool.install(|| conv.forward(&x)).unwrap();
                let want = naive(&x, &wt, Some(&bias), [s, s], [p, p]).map(|v| if v < 0.0 { 0.1 * v } else { v });
                let d = got.max_abs_diff(&want).unwrap();
                assert!(d < 1e-4, "{backend:?} b{b} k{k} s{s}: {d}");
            }
        }
    }

    /// The Winograd forms (F(2x2), F(4x4), the polyphase 5x5 stride-2) through the Conv2d
    /// API, with a folded BatchNorm and the activation, against the direct reference.
    #[test]
    fn winograd_convs_match_naive() {
        use crate::ops::winograd::WinogradTile;
        if gemm::Backend::Avx512.check().is_err() {
            crate::test_support::skip("ops::conv::winograd_convs_match_naive", "no AVX-512F on this CPU (Winograd runs on the AVX-512 backend only)");
            return;
        }
        let col = |n: usize, f: &dyn Fn(f32) -> f32| -> Vec<f32> { (0..n).map(|i| f(i as f32)).collect() };
        for &(k, s, p, cin, cout) in &[(3, 1, 1, 16, 20), (5, 2, 2, 16, 256)] {
            let x = pseudo(&[2, cin, 11, 13], 8);
            let wt = pseudo(&[cout, cin, k, k], 9);
            let bn = BatchNorm::new(&col(cout, &|i| 0.5 + i * 0.01), &col(cout, &|i| i * 0.002 - 0.2), &col(cout, &|i| (i * 0.07).sin()), &col(cout, &|i| 0.3 + i * 0.005), 1e-5).unwrap();
            let want = naive(&x, &wt, None, [s, s], [p, p]);
            let plane = want.numel() / (2 * cout);
            for tile in [Some(WinogradTile::F2), Some(WinogradTile::F4), None] {
                let conv = conv_on(gemm::Backend::Avx512, || Conv2d::new_with_tile(wt.clone(), None, [s, s], [p, p], tile)).fold_batch_norm(&bn).unwrap().with_activation(Activation::LeakyRelu(0.1));
                assert_eq!(conv.winograd_tile(), tile, "k{k} s{s}: the requested algorithm");
                let got = conv.forward(&x).unwrap();
                for (idx, (&g, &v)) in got.data().iter().zip(want.data()).enumerate() {
                    let o = (idx / plane) % cout;
                    let v = v * bn.scale()[o] + bn.shift()[o];
                    let v = if v < 0.0 { 0.1 * v } else { v };
                    assert!((g - v).abs() <= 1e-4 * (1.0 + v.abs()), "k{k} s{s} {tile:?} [{idx}]: {g} vs {v}");
                }
            }
        }
    }

    /// On the portable backend a conv asked for Winograd (explicitly or by its size) runs
    /// direct (the Winograd code is AVX-512 only), with the folded BatchNorm and activation.
    #[test]
    fn portable_backend_runs_winograd_convs_direct() {
        use crate::ops::winograd::WinogradTile;
        let col = |n: usize, f: &dyn Fn(f32) -> f32| -> Vec<f32> { (0..n).map(|i| f(i as f32)).collect() };
        let (cin, cout) = (16, 20);
        let x = pseudo(&[2, cin, 11, 13], 8);
        let wt = pseudo(&[cout, cin, 3, 3], 9);
        let bn = BatchNorm::new(&col(cout, &|i| 0.5 + i * 0.01), &col(cout, &|i| i * 0.002 - 0.2), &col(cout, &|i| (i * 0.07).sin()), &col(cout, &|i| 0.3 + i * 0.005), 1e-5).unwrap();
        let want = naive(&x, &wt, None, [1, 1], [1, 1]);
        let plane = want.numel() / (2 * cout);
        for tile in [Some(WinogradTile::F4), Some(WinogradTile::F2)] {
            let conv = conv_on(gemm::Backend::Portable, || Conv2d::new_with_tile(wt.clone(), None, [1, 1], [1, 1], tile)).fold_batch_norm(&bn).unwrap().with_activation(Activation::LeakyRelu(0.1));
            assert_eq!(conv.winograd_tile(), None);
            let got = conv.forward(&x).unwrap();
            for (idx, (&g, &v)) in got.data().iter().zip(want.data()).enumerate() {
                let o = (idx / plane) % cout;
                let v = v * bn.scale()[o] + bn.shift()[o];
                let v = if v < 0.0 { 0.1 * v } else { v };
                assert!((g - v).abs() <= 1e-4 * (1.0 + v.abs()), "{tile:?} [{idx}]: {g} vs {v}");
            }
        }
        // the size-based choice too (conv4_1 of the paper model is F(4x4) on AVX-512)
        let big = conv_on(gemm::Backend::Portable, || Conv2d::new_for(Tensor::zeros(&[512, 512, 3, 3]), None, [1, 1], [1, 1], Some((16, 32))));
        assert_eq!(big.winograd_tile(), None);
    }

    /// The automatic choice: F(4x4) where a map holds a full 32-column strip of 4x4 tiles,
    /// F(2x2) below; the polyphase form only from 256 outputs; small convs and everything
    /// else direct.
    #[test]
    fn winograd_tile_follows_the_output_size() {
        use crate::ops::winograd::WinogradTile;
        if gemm::Backend::Avx512.check().is_err() {
            crate::test_support::skip("ops::conv::winograd_tile_follows_the_output_size", "no AVX-512F on this CPU (Winograd runs on the AVX-512 backend only)");
            return;
        }
        if std::env::var("DAP_WINOGRAD").is_ok() {
            crate::test_support::skip("ops::conv::winograd_tile_follows_the_output_size", "DAP_WINOGRAD forces a choice");
            return;
        }
        let conv = |cout: usize, cin: usize, k: usize, s: usize, hw: (usize, usize)| {
            conv_on(gemm::Backend::Avx512, || Conv2d::new_for(Tensor::zeros(&[cout, cin, k, k]), None, [s, s], [k / 2, k / 2], Some(hw))).winograd_tile()
        };
        // the paper model's layers
        assert_eq!(conv(256, 256, 3, 1, (32, 64)), Some(WinogradTile::F4), "conv3_1");
        assert_eq!(conv(512, 512, 3, 1, (16, 32)), Some(WinogradTile::F4), "conv4_1");
        assert_eq!(conv(512, 512, 3, 1, (8, 16)), Some(WinogradTile::F2), "conv5_1");
        assert_eq!(conv(256, 128, 5, 2, (32, 64)), Some(WinogradTile::F4), "conv3");
        assert_eq!(conv(128, 64, 5, 2, (64, 128)), None, "conv2: 5x5 stride 2 below 256 outputs stays direct");
        assert_eq!(conv(512, 256, 3, 2, (16, 32)), None, "conv4: 3x3 stride 2 stays direct");
        assert_eq!(conv(64, 6, 7, 2, (128, 256)), None, "conv1");
        // the tiny model's conv3_1 (1.2 M multiply-adds) and too few input channels
        assert_eq!(conv(32, 32, 3, 1, (8, 16)), None, "below winograd::MIN_MACS");
        assert_eq!(conv(512, 8, 3, 1, (64, 64)), None, "too few input channels");
        // an unknown size (Conv2d::new) stays direct
        assert_eq!(conv_on(gemm::Backend::Avx512, || Conv2d::new(Tensor::zeros(&[512, 512, 3, 3]), None, [1, 1], [1, 1])).winograd_tile(), None);
    }

    #[test]
    fn conv_rejects_bad_inputs() {
        let conv = Conv2d::new(Tensor::zeros(&[2, 3, 3, 3]), None, [1, 1], [0, 0]).unwrap();
        assert!(conv.forward(&Tensor::zeros(&[1, 4, 5, 5])).is_err());
        assert!(conv.forward(&Tensor::zeros(&[1, 3, 2, 5])).is_err());
        assert!(conv.forward(&Tensor::zeros(&[3, 5])).is_err());
        assert!(Conv2d::new(Tensor::zeros(&[2, 3, 3, 3]), Some(vec![0.0]), [1, 1], [0, 0]).is_err());
        assert!(Conv2d::new(Tensor::zeros(&[2, 3, 3, 3]), None, [0, 1], [0, 0]).is_err());
    }

    #[test]
    fn conv1d_is_height_one_conv2d() {
        let x = pseudo(&[2, 3, 11], 3);
        let w = pseudo(&[5, 3, 3], 4);
        let c1 = Conv1d::new(w.clone(), None, 1, 1).unwrap();
        let got = c1.forward(&x).unwrap();
        let want = naive(&x.reshaped(&[2, 3, 1, 11]).unwrap(), &w.reshaped(&[5, 3, 1, 3]).unwrap(), None, [1, 1], [0, 1]);
        assert_eq!(got.shape(), &[2, 5, 11]);
        assert!(got.max_abs_diff(&want.reshape(&[2, 5, 11]).unwrap()).unwrap() < 1e-5);
    }

    #[test]
    fn bf16_conv_with_folded_batch_norm_matches_rounded_reference() {
        if gemm::Precision::Bf16.check().is_err() {
            crate::test_support::skip("ops::conv::bf16_conv_with_folded_batch_norm_matches_rounded_reference", "no AVX512-BF16 on this CPU");
            return;
        }
        let r = |v: f32| gemm::bf16::from_bf16(gemm::bf16::to_bf16(v)) as f64;
        let (b, cin, cout, h, w, k, s, p) = (2, 5, 37, 11, 40, 3, 2, 1);
        let x = pseudo(&[b, cin, h, w], 3);
        let wt = pseudo(&[cout, cin, k, k], 4);
        let col = |f: &dyn Fn(f32) -> f32| -> Vec<f32> { (0..cout).map(|i| f(i as f32)).collect() };
        let bn = BatchNorm::new(&col(&|i| 0.5 + i * 0.03), &col(&|i| i * 0.01 - 0.2), &col(&|i| (i * 0.07).sin()), &col(&|i| 0.3 + i * 0.05), 1e-5).unwrap();
        let conv = gemm::with_precision(Precision::Bf16, || Conv2d::new(wt.clone(), None, [s, s], [p, p])).unwrap().fold_batch_norm(&bn).unwrap().with_activation(Activation::LeakyRelu(0.1));
        assert_eq!(conv.precision(), Precision::Bf16);
        assert!(conv.weight().is_none(), "the unpacked weight is dropped");
        let got = conv.forward(&x).unwrap();
        // Reference: bf16-rounded operands, exact sums, then the fp32 BN scale and shift.
        let xr = x.map(|v| r(v) as f32);
        let wr = wt.map(|v| r(v) as f32);
        let raw = naive(&xr, &wr, None, [s, s], [p, p]);
        let plane = raw.numel() / (b * cout);
        for (idx, (&g, &v)) in got.data().iter().zip(raw.data()).enumerate() {
            let o = (idx / plane) % cout;
            let want = v * bn.scale()[o] + bn.shift()[o];
            let want = if want < 0.0 { 0.1 * want } else { want };
            assert!((g - want).abs() <= 1e-4 * (1.0 + want.abs()), "[{idx}] {g} vs {want}");
        }
    }

}
