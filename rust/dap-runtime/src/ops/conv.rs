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
use crate::ops::sgemm::{self, Epilogue, Lhs, Out, PackedLhs, Rhs, NR};
use crate::tensor::Tensor;
use crate::weights::Scope;

thread_local! {
    /// Reused im2col buffer; it only grows, to the largest layer seen on this thread.
    static COLS: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Minimum column-matrix size before im2col is split over rayon.
const PAR_MIN_COLS: usize = 1 << 14;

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
/// `conv_timing` (paper sizes, 2 cores): k = 294 (conv1) 26 ms blocked vs 44 ms whole;
/// k = 1600 (conv2) 79 ms blocked vs 59 ms whole; k >= 2304 equal.
const BLOCK_MAX_K: usize = 1024;

#[cfg(test)]
static SINGLE_BLOCK: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Output rows per block for a (k, ho*wo) column matrix and a batch of `b` images.
fn rows_per_block(k: usize, ho: usize, wo: usize, b: usize) -> usize {
    #[cfg(test)]
    if SINGLE_BLOCK.load(std::sync::atomic::Ordering::Relaxed) {
        return ho.max(1);
    }
    let threads = rayon::current_num_threads().max(1);
    let plane = ho * wo;
    let max_cols = (COL_BLOCK_FLOATS / k.max(1)).max(MIN_BLOCK_COLS);
    // Enough blocks for every thread when the batch alone does not provide them.
    let target = if b >= 2 * threads { max_cols } else { plane.div_ceil(2 * threads / b.max(1)).clamp(MIN_BLOCK_COLS, max_cols) };
    (target / wo.max(1)).clamp(1, ho.max(1))
}

/// `nn.Conv2d` (groups 1, dilation 1, zero padding), optionally with a folded BatchNorm
/// and a fused activation.
#[derive(Clone, Debug)]
pub struct Conv2d {
    /// (cout, cin, kh, kw), torch layout; read by gemm as a (cout, cin*kh*kw) matrix.
    weight: Tensor,
    bias: Option<Vec<f32>>,
    geom: ConvGeom,
    activation: Activation,
    /// The weight packed for the AVX-512 kernel (`sgemm::enabled()`), at construction.
    packed: Option<PackedLhs>,
}

fn pack_weight(weight: &Tensor) -> Option<PackedLhs> {
    if !sgemm::enabled() {
        return None;
    }
    let s = weight.shape();
    Some(PackedLhs::new(weight.data(), s[0], s[1] * s[2] * s[3]))
}

/// A batch of `b` images (c, h, w) inside `data` for [`Conv2d::forward_into`]: image i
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
    fn image(&self, i: usize) -> &'a [f32] {
        let len = self.c * self.h * self.w;
        let off = self.offsets.map_or(i * len, |o| o[i]);
        &self.data[off..off + len]
    }

    fn check(&self) -> Result<()> {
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
    fn to_tensor(self) -> Result<Tensor> {
        let mut data = Vec::with_capacity(self.b * self.c * self.h * self.w);
        for i in 0..self.b {
            data.extend(self.image(i).iter().map(|&v| v + self.shift));
        }
        Tensor::new(data, &[self.b, self.c, self.h, self.w])
    }
}

/// Fills packed B strips (`sgemm::RhsPacker` layout) with the im2col columns of a batch:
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
            let seg = sgemm::Im2colSegment { img: img.as_ptr(), h, w, kh, kw, sh, sw, ph, oy, ix_base, shift, k0, kc, len };
            // SAFETY: img is the whole image, d holds kc rows of NR.
            if unsafe { sgemm::im2col_segment(&seg, d[j..].as_mut_ptr()) } {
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
                    sgemm::pack_run(seg, row, ix_base + kx as isize, sw, shift);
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
        let packed = pack_weight(&weight);
        Ok(Self { weight, bias, geom: ConvGeom { kernel: [kh, kw], stride, padding }, activation: Activation::Identity, packed })
    }

    /// Reads `weight` (cout, cin, k, k) and, when `bias`, `bias` (cout,) from `scope`.
    #[allow(clippy::too_many_arguments)]
    pub fn load(scope: &Scope, cin: usize, cout: usize, k: usize, stride: usize, padding: usize, bias: bool) -> Result<Self> {
        let w = scope.get("weight", &[cout, cin, k, k]);
        let b = if bias { Some(scope.get("bias", &[cout]).into_data()) } else { None };
        Self::new(w, b, [stride, stride], [padding, padding])
    }

    /// The conv followed by `bn` as one conv (eval mode): what the runtime does at load.
    pub fn fold_batch_norm(self, bn: &BatchNorm) -> Result<Self> {
        let (weight, bias) = bn.fold(&self.weight, self.bias.as_deref())?;
        let packed = pack_weight(&weight);
        Ok(Self { weight, bias: Some(bias), packed, ..self })
    }

    /// Fuses `act` into the output pass.
    pub fn with_activation(self, activation: Activation) -> Self {
        Self { activation, ..self }
    }

    pub fn in_channels(&self) -> usize {
        self.weight.shape()[1]
    }
    pub fn out_channels(&self) -> usize {
        self.weight.shape()[0]
    }
    pub fn geom(&self) -> ConvGeom {
        self.geom
    }
    pub fn weight(&self) -> &Tensor {
        &self.weight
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
        if let Some(packed) = &self.packed {
            let mut out = Vec::new();
            self.forward_packed(packed, &ConvInput::dense(x.data(), b, c, h, w), wo, plane, &mut out);
            return Tensor::new(out, &shape);
        }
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
        let (weight, geom, bias, act) = (self.weight.data(), &self.geom, self.bias.as_deref(), self.activation);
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
        match &self.packed {
            Some(packed) => self.forward_packed(packed, inp, wo, ho * wo, out),
            None => {
                let y = self.forward(&inp.to_tensor()?)?;
                out.clear();
                out.extend_from_slice(y.data());
            }
        }
        Ok((ho, wo))
    }

    /// The AVX-512 path: one product over the columns of every image, im2col packed
    /// straight into the kernel's B layout, bias + activation in the kernel's epilogue.
    fn forward_packed(&self, packed: &PackedLhs, inp: &ConvInput, wo: usize, plane: usize, out: &mut Vec<f32>) {
        let cout = self.out_channels();
        let k = packed.depth();
        let b = inp.b;
        let n = b * plane;
        let geom = self.geom;
        let packer = |k0: usize, kc: usize, n0: usize, nc: usize, dst: &mut [f32]| im2col_pack(inp, &geom, wo, plane, k0, kc, n0, nc, dst);
        let epi = Epilogue { bias_rows: self.bias.as_deref(), activation: self.activation, ..Default::default() };
        // Columns of all images go into one product when no NR strip crosses an image
        // (plane a multiple of NR, or one image); otherwise through a (cout, B*plane) buffer.
        let merged = b == 1 || plane.is_multiple_of(NR);
        out.clear();
        out.reserve(b * cout * plane);
        if merged {
            let dst = Out { ptr: out.as_mut_ptr(), ldc: plane, plane, batch_stride: cout * plane };
            // SAFETY: enabled() (packed exists only then); the gemm writes every element of
            // the (b, cout, plane) output exactly once (no accumulate), so set_len follows.
            unsafe {
                sgemm::gemm(cout, n, k, Lhs::Packed(packed), Rhs::Packer(&packer), dst, &epi, true);
                out.set_len(b * cout * plane);
            }
        } else {
            let mut tmp: Vec<f32> = Vec::with_capacity(cout * n);
            // SAFETY: as above, for the (cout, n) matrix.
            unsafe {
                sgemm::gemm(cout, n, k, Lhs::Packed(packed), Rhs::Packer(&packer), Out::matrix(tmp.as_mut_ptr(), n), &epi, true);
                tmp.set_len(cout * n);
            }
            for bi in 0..b {
                for o in 0..cout {
                    out.extend_from_slice(&tmp[o * n + bi * plane..][..plane]);
                }
            }
        }
    }
}

/// `nn.Conv1d` (groups 1, dilation 1, zero padding): a Conv2d over a height-1 image.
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
        Ok(Self { inner: Conv2d::new(w, bias, [1, stride], [0, padding])? })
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

    #[test]
    fn conv2d_matches_naive_over_geometries() {
        for &(k, s, p, h, w) in &[(3, 1, 1, 7, 9), (3, 2, 1, 8, 8), (5, 2, 2, 9, 11), (7, 2, 3, 10, 13), (1, 1, 0, 4, 5), (3, 3, 0, 10, 7), (5, 1, 4, 3, 3)] {
            let x = pseudo(&[2, 3, h, w], 1);
            let wt = pseudo(&[4, 3, k, k], 2);
            let bias = vec![0.5, -0.25, 0.0, 1.0];
            let conv = Conv2d::new(wt.clone(), Some(bias.clone()), [s, s], [p, p]).unwrap();
            let got = conv.forward(&x).unwrap();
            let want = naive(&x, &wt, Some(&bias), [s, s], [p, p]);
            let d = got.max_abs_diff(&want).unwrap();
            assert!(d < 1e-4, "k{k} s{s} p{p} {h}x{w}: {d}");
        }
    }

    #[test]
    fn conv2d_blocked_rows_match_naive() {
        // A 4-thread pool makes a single 130x160 image split into row blocks (and the batch
        // of 3 into per-image tasks), whatever the machine's core count.
        let pool = rayon::ThreadPoolBuilder::new().num_threads(4).build().unwrap();
        for &(b, k, s, p) in &[(1, 3, 1, 1), (1, 7, 2, 3), (3, 5, 2, 2), (1, 1, 1, 0)] {
            let x = pseudo(&[b, 3, 130, 160], 5);
            let wt = pseudo(&[6, 3, k, k], 6);
            let bias = vec![0.1, 0.2, -0.3, 0.0, 0.5, -0.5];
            let conv = Conv2d::new(wt.clone(), Some(bias.clone()), [s, s], [p, p]).unwrap().with_activation(Activation::LeakyRelu(0.1));
            let (ho, wo) = conv.geom().output_hw(130, 160).unwrap();
            assert!(k == 1 || b > 1 || pool.install(|| rows_per_block(3 * k * k, ho, wo, b)) < ho);
            let got = pool.install(|| conv.forward(&x)).unwrap();
            let want = naive(&x, &wt, Some(&bias), [s, s], [p, p]).map(|v| if v < 0.0 { 0.1 * v } else { v });
            let d = got.max_abs_diff(&want).unwrap();
            assert!(d < 1e-4, "b{b} k{k} s{s}: {d}");
        }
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

    /// `cargo test -p dap-runtime --release conv_timing -- --ignored --nocapture`: paper-size
    /// FlowNetS layers, GFLOP/s of the whole forward (im2col + gemm + bias/activation).
    #[test]
    #[ignore]
    fn conv_timing() {
        // The inertial encoder's batch: N*J = 10*51 windows of 11 samples.
        for &(cin, cout) in &[(6, 64), (64, 128), (128, 256)] {
            let x = pseudo(&[510, cin, 11], 1);
            let conv = Conv1d::new(pseudo(&[cout, cin, 3], 2), Some(vec![0.1; cout]), 1, 1).unwrap();
            conv.forward(&x).unwrap();
            let t = std::time::Instant::now();
            conv.forward(&x).unwrap();
            let dt = t.elapsed().as_secs_f64();
            let flops = 2.0 * (510 * cout * cin * 3 * 11) as f64;
            println!("conv1d 510x{cin}x11 -> {cout}: {:.2} ms ({:.1} GFLOP/s)", dt * 1e3, flops / dt / 1e9);
        }
        for &(cin, cout, k, s, h, w) in &[(6, 64, 7, 2, 256, 512), (64, 128, 5, 2, 128, 256), (128, 256, 5, 2, 64, 128), (256, 512, 3, 2, 32, 64), (512, 512, 3, 1, 16, 32)] {
            let x = pseudo(&[1, cin, h, w], 1);
            let conv = Conv2d::new(pseudo(&[cout, cin, k, k], 2), Some(vec![0.1; cout]), [s, s], [k / 2, k / 2])
                .unwrap()
                .with_activation(Activation::LeakyRelu(0.1));
            conv.forward(&x).unwrap();
            // Best of 5 for blocked and single-block (A/B in one process: the machine is shared).
            let mut best = [f64::MAX; 2];
            for rep in 0..10 {
                SINGLE_BLOCK.store(rep % 2 == 1, std::sync::atomic::Ordering::Relaxed);
                let t = std::time::Instant::now();
                conv.forward(&x).unwrap();
                best[rep % 2] = best[rep % 2].min(t.elapsed().as_secs_f64());
            }
            SINGLE_BLOCK.store(false, std::sync::atomic::Ordering::Relaxed);
            let dt = best[0];
            let (ho, wo) = conv.geom().output_hw(h, w).unwrap();
            let flops = 2.0 * (cout * cin * k * k * ho * wo) as f64;
            println!(
                "{cin}->{cout} k{k} s{s} {h}x{w}: blocked {:.2} ms ({:.1} GFLOP/s), single block {:.2} ms",
                dt * 1e3,
                flops / dt / 1e9,
                best[1] * 1e3
            );
        }
    }
}

#[cfg(test)]
mod pack_timing {
    use super::*;

    /// Time of im2col packing alone vs the whole packed forward, paper layers, 1 image.
    #[test]
    #[ignore]
    fn im2col_pack_timing() {
        for &(cin, cout, k, s, h, w) in &[(6, 64, 7, 2, 256, 512), (64, 128, 5, 2, 128, 256), (128, 256, 5, 2, 64, 128), (256, 256, 3, 1, 32, 64), (256, 512, 3, 2, 32, 64), (512, 512, 3, 1, 16, 32), (512, 512, 3, 2, 16, 32), (512, 512, 3, 1, 8, 16), (512, 1024, 3, 2, 8, 16)] {
            let x = Tensor::from_fn(&[1, cin, h, w], |i| (i % 17) as f32 * 0.1);
            let conv = Conv2d::new(Tensor::from_fn(&[cout, cin, k, k], |i| (i % 13) as f32 * 0.01), Some(vec![0.1; cout]), [s, s], [k / 2, k / 2]).unwrap().with_activation(Activation::LeakyRelu(0.1));
            let (ho, wo) = conv.geom().output_hw(h, w).unwrap();
            let kk = cin * k * k;
            let n = ho * wo;
            let nb = 512.min(n);
            let mut raw = vec![0.0f32; nb.div_ceil(NR) * NR * KC_T + 16];
            let off = (64 - (raw.as_ptr() as usize % 64)) % 64 / 4;
            let buf = &mut raw[off..];
            let mut best_p = f64::MAX;
            let mut best_f = f64::MAX;
            conv.forward(&x).unwrap();
            for _ in 0..5 {
                let t = std::time::Instant::now();
                for n0 in (0..n).step_by(nb) {
                    let nc = nb.min(n - n0);
                    let mut k0 = 0;
                    while k0 < kk {
                        let kc = KC_T.min(kk - k0);
                        im2col_pack(&ConvInput::dense(x.data(), 1, cin, h, w), &conv.geom(), wo, n, k0, kc, n0, nc, &mut buf[..nc.div_ceil(NR) * NR * kc]);
                        k0 += kc;
                    }
                }
                best_p = best_p.min(t.elapsed().as_secs_f64());
                let t = std::time::Instant::now();
                conv.forward(&x).unwrap();
                best_f = best_f.min(t.elapsed().as_secs_f64());
            }
            let flops = 2.0 * (cout * kk * n) as f64;
            println!("{cin}->{cout} k{k} s{s} {h}x{w}: forward {:.2} ms ({:.0} GFLOP/s), packing alone {:.2} ms ({:.0}%)", best_f * 1e3, flops / best_f / 1e9, best_p * 1e3, 100.0 * best_p / best_f);
        }
    }
    const KC_T: usize = crate::ops::sgemm::KC;

    /// Interleaved A/B of gemm blocking settings on the paper layers (one pair), best of 6:
    /// `cargo test -p dap-runtime --release --lib blocking_ab -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn blocking_ab() {
        let settings = [(256usize, 16usize), (512, 8), (384, 8), (192, 16)];
        let mut tot = vec![0.0f64; settings.len()];
        for &(cin, cout, k, s, h, w) in &[(6, 64, 7, 2, 256, 512), (64, 128, 5, 2, 128, 256), (128, 256, 5, 2, 64, 128), (256, 256, 3, 1, 32, 64), (256, 512, 3, 2, 32, 64), (512, 512, 3, 1, 16, 32), (512, 512, 3, 2, 16, 32), (512, 512, 3, 1, 8, 16), (512, 1024, 3, 2, 8, 16)] {
            let x = Tensor::from_fn(&[1, cin, h, w], |i| (i % 17) as f32 * 0.1 - 0.5);
            let conv = Conv2d::new(Tensor::from_fn(&[cout, cin, k, k], |i| (i % 13) as f32 * 0.01 - 0.06), Some(vec![0.1; cout]), [s, s], [k / 2, k / 2]).unwrap().with_activation(Activation::LeakyRelu(0.1));
            let inp = ConvInput::dense(x.data(), 1, cin, h, w);
            let mut out = Vec::new();
            conv.forward_into(&inp, &mut out).unwrap();
            let mut best = vec![f64::MAX; settings.len()];
            for _ in 0..6 {
                for (i, &(kc, nc)) in settings.iter().enumerate() {
                    crate::ops::sgemm::set_blocking(kc, nc);
                    let t = std::time::Instant::now();
                    conv.forward_into(&inp, &mut out).unwrap();
                    best[i] = best[i].min(t.elapsed().as_secs_f64());
                }
            }
            let line: Vec<String> = best.iter().map(|b| format!("{:.2}", b * 1e3)).collect();
            println!("{cin}->{cout} k{k} s{s}: {}", line.join("  "));
            best.iter().enumerate().for_each(|(i, b)| tot[i] += b);
        }
        crate::ops::sgemm::set_blocking(0, 0);
        println!("settings {settings:?}: totals {:?} ms", tot.iter().map(|t| (t * 1e4).round() / 10.0).collect::<Vec<_>>());
    }

    /// Paper layers at batch DAP_B (default 10), best of 5, printed on one line.
    #[test]
    #[ignore]
    fn paper_layers_batch() {
        let b: usize = std::env::var("DAP_B").ok().and_then(|v| v.parse().ok()).unwrap_or(10);
        let mut line = String::new();
        let mut tot = 0.0;
        for &(cin, cout, k, s, h, w) in &[(6, 64, 7, 2, 256, 512), (64, 128, 5, 2, 128, 256), (128, 256, 5, 2, 64, 128), (256, 256, 3, 1, 32, 64), (256, 512, 3, 2, 32, 64), (512, 512, 3, 1, 16, 32), (512, 512, 3, 2, 16, 32), (512, 512, 3, 1, 8, 16), (512, 1024, 3, 2, 8, 16)] {
            let x = Tensor::from_fn(&[b, cin, h, w], |i| (i % 17) as f32 * 0.1);
            let conv = Conv2d::new(Tensor::from_fn(&[cout, cin, k, k], |i| (i % 13) as f32 * 0.01), Some(vec![0.1; cout]), [s, s], [k / 2, k / 2]).unwrap().with_activation(Activation::LeakyRelu(0.1));
            let mut out = Vec::new();
            let inp = ConvInput::dense(x.data(), b, cin, h, w);
            conv.forward_into(&inp, &mut out).unwrap();
            let mut best = f64::MAX;
            for _ in 0..5 {
                let t = std::time::Instant::now();
                conv.forward_into(&inp, &mut out).unwrap();
                best = best.min(t.elapsed().as_secs_f64());
            }
            tot += best;
            line += &format!(" {:7.1}", best * 1e3);
        }
        println!("rust   {line} total {:.0} ms", tot * 1e3);
    }
}
