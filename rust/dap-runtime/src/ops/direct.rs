//! Direct convolution on a blocked, padded channel layout (AVX-512), for the visual
//! encoder's conv2 .. conv6: no im2col, the input is read in place.
//!
//! Layout "NCHW16c, padded": an image (C, H, W) is stored as (C/16, H + 2p, W + 2p, 16):
//! channel block, row, column, 16 channels, with p rows / columns of zeros around (the
//! padding of the conv that reads it). A pixel's 16 channels are one 64-byte line.
//!
//! Kernel: a tile of R <= 12 output pixels of one row x 32 output channels lives in 24 zmm
//! registers for the whole reduction. Per input channel c (of a 16-block) and kernel tap
//! (ky, kx): two vector loads of the packed weights ([ky][kx][cin/16][16][32 couts], 128 B)
//! and R broadcasts of the input pixels `x[ky + oy*s][kx + (ox0 + t)*s][c]`, whose addresses
//! differ by the constant `t * s * 64` bytes, 2R FMAs. Bias and activation are applied
//! before the one store of each output line; the output is written in the same layout,
//! padded for the next conv. Tasks (32-channel block, rows) run on rayon; a task's weights
//! (32 x K floats, <= 590 KiB for K = 4608) stay in L2 while it sweeps its rows.
//!
//! Summation order differs from the im2col path (per (ky, kx, c) instead of per (c, ky,
//! kx)), well inside the 1e-4 parity bound.

use rayon::prelude::*;

use crate::ops::activation::Activation;
use crate::ops::sgemm;

/// Channels per block of the layout.
pub const CB: usize = 16;
/// Output channels per kernel tile (two blocks).
const CO: usize = 32;
/// Output pixels per kernel tile, at most.
const RT: usize = 12;

/// A conv in direct form: weights packed per 32-output-channel block, bias, activation.
#[derive(Clone)]
pub(crate) struct DirectConv {
    w: Vec<f32>,
    bias: Vec<f32>,
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    pad: usize,
    act: Activation,
}

impl std::fmt::Debug for DirectConv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "DirectConv({}->{}, k{}, s{}, p{})", self.cin, self.cout, self.k, self.stride, self.pad)
    }
}

impl DirectConv {
    /// Whether a (cin -> cout, square kernel k, stride s) conv has a direct form here.
    pub fn supports(cin: usize, cout: usize, kh: usize, kw: usize, stride: [usize; 2], padding: [usize; 2]) -> bool {
        sgemm::enabled()
            && cin % CB == 0
            && cout % CO == 0
            && kh == kw
            && stride[0] == stride[1]
            && (stride[0] == 1 || stride[0] == 2)
            && padding[0] == padding[1]
    }

    /// From torch-layout weights (cout, cin, k, k) (BN already folded), bias (cout).
    pub fn new(weight: &[f32], bias: Option<&[f32]>, cin: usize, cout: usize, k: usize, stride: usize, pad: usize, act: Activation) -> Self {
        let kk = k * k * cin;
        let blocks = cout / CO;
        let mut w = vec![0.0f32; blocks * kk * CO];
        for ob in 0..blocks {
            let dst = &mut w[ob * kk * CO..(ob + 1) * kk * CO];
            for ky in 0..k {
                for kx in 0..k {
                    for ci in 0..cin {
                        let row = ((ky * k + kx) * cin + ci) * CO;
                        for o in 0..CO {
                            let co = ob * CO + o;
                            dst[row + o] = weight[((co * cin + ci) * k + ky) * k + kx];
                        }
                    }
                }
            }
        }
        let bias = bias.map_or_else(|| vec![0.0; cout], |b| b.to_vec());
        Self { w, bias, cin, cout, k, stride, pad, act }
    }

    pub fn out_hw(&self, h: usize, w: usize) -> (usize, usize) {
        let o = |n: usize| (n + 2 * self.pad - self.k) / self.stride + 1;
        (o(h), o(w))
    }

    pub fn padding(&self) -> usize {
        self.pad
    }

    pub fn out_channels(&self) -> usize {
        self.cout
    }

    /// `x`: b images in the padded layout with this conv's padding, (h, w) unpadded.
    /// Writes `out` (cleared, capacity reused) in the padded layout with `pad_out`.
    /// Returns (ho, wo).
    pub fn forward(&self, x: &[f32], b: usize, h: usize, w: usize, out: &mut Vec<f32>, pad_out: usize) -> (usize, usize) {
        let (hp, wp) = (h + 2 * self.pad, w + 2 * self.pad);
        assert_eq!(x.len(), b * self.cin * hp * wp, "DirectConv input size");
        let (ho, wo) = self.out_hw(h, w);
        let (hpo, wpo) = (ho + 2 * pad_out, wo + 2 * pad_out);
        let ob_out = self.cout / CB;
        let len = b * ob_out * hpo * wpo * CB;
        out.clear();
        out.resize(len, 0.0);
        // (A resize after clear zero-fills; the interior is overwritten, the border stays 0.)
        let kk = self.k * self.k * self.cin;
        let blocks = self.cout / CO;
        let rows = b * ho;
        let threads = rayon::current_num_threads().max(1);
        let chunks = (4 * threads).div_ceil(blocks).max(1).min(rows);
        let rows_per = rows.div_ceil(chunks);
        let tasks = blocks * rows.div_ceil(rows_per);
        let dst = SendPtr(out.as_mut_ptr());
        let tiles = wo.div_ceil(RT);
        let run = |t: usize| {
            let (ob, rc) = (t % blocks, t / blocks);
            let wblk = &self.w[ob * kk * CO..(ob + 1) * kk * CO];
            let bias = &self.bias[ob * CO..(ob + 1) * CO];
            for r in rc * rows_per..((rc + 1) * rows_per).min(rows) {
                let (bi, oy) = (r / ho, r % ho);
                let img = &x[bi * self.cin * hp * wp..(bi + 1) * self.cin * hp * wp];
                for tile in 0..tiles {
                    // balanced tiles of the row: wo = 16 -> 8 + 8, not 12 + 4
                    let (base, rem) = (wo / tiles, wo % tiles);
                    let ox0 = tile * base + tile.min(rem);
                    let n = base + usize::from(tile < rem);
                    let xin = img.as_ptr().wrapping_add((oy * self.stride * wp + ox0 * self.stride) * CB);
                    let o0 = ((bi * ob_out + 2 * ob) * hpo + oy + pad_out) * wpo * CB + (ox0 + pad_out) * CB;
                    let o1 = o0 + hpo * wpo * CB;
                    let args = TileArgs {
                        x: xin,
                        plane: hp * wp * CB,
                        row: wp * CB,
                        cblocks: self.cin / CB,
                        k: self.k,
                        w: wblk.as_ptr(),
                        bias: bias.as_ptr(),
                        act: self.act,
                        out0: dst.at(o0),
                        out1: dst.at(o1),
                    };
                    // SAFETY: AVX-512F (supports() checked enabled()); the tile reads inside
                    // the padded image and writes its own output lines (disjoint per task).
                    unsafe { tile_dispatch(n, self.stride, &args) };
                }
            }
        };
        if tasks > 1 && threads > 1 {
            (0..tasks).into_par_iter().with_max_len(1).for_each(run);
        } else {
            (0..tasks).for_each(run);
        }
        (ho, wo)
    }
}

#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
// SAFETY: tasks write disjoint output lines.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}
impl SendPtr {
    fn at(self, off: usize) -> *mut f32 {
        self.0.wrapping_add(off)
    }
}

struct TileArgs {
    x: *const f32,
    plane: usize,
    row: usize,
    cblocks: usize,
    k: usize,
    w: *const f32,
    bias: *const f32,
    act: Activation,
    out0: *mut f32,
    out1: *mut f32,
}

unsafe fn tile_dispatch(n: usize, stride: usize, a: &TileArgs) {
    #[cfg(target_arch = "x86_64")]
    {
        macro_rules! go {
            ($s:literal) => {
                match n {
                    12 => kernel::tile::<12, $s>(a),
                    11 => kernel::tile::<11, $s>(a),
                    10 => kernel::tile::<10, $s>(a),
                    9 => kernel::tile::<9, $s>(a),
                    8 => kernel::tile::<8, $s>(a),
                    7 => kernel::tile::<7, $s>(a),
                    6 => kernel::tile::<6, $s>(a),
                    5 => kernel::tile::<5, $s>(a),
                    4 => kernel::tile::<4, $s>(a),
                    3 => kernel::tile::<3, $s>(a),
                    2 => kernel::tile::<2, $s>(a),
                    1 => kernel::tile::<1, $s>(a),
                    _ => unreachable!("tile of {n} pixels"),
                }
            };
        }
        if stride == 1 {
            go!(1)
        } else {
            go!(2)
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (n, stride, a);
        unreachable!("direct conv without AVX-512");
    }
}

#[cfg(target_arch = "x86_64")]
mod kernel {
    use std::arch::x86_64::*;

    use super::{TileArgs, CB, CO};
    use crate::ops::activation::Activation;

    const PF: usize = 8 * CO;

    /// R output pixels (stride S) x 32 output channels, the whole reduction in registers.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn tile<const R: usize, const S: usize>(p: &TileArgs) {
        let mut acc0 = [_mm512_setzero_ps(); R];
        let mut acc1 = [_mm512_setzero_ps(); R];
        let mut w = p.w;
        for ky in 0..p.k {
            for kx in 0..p.k {
                let mut xb = p.x.add(ky * p.row + kx * CB);
                for _ in 0..p.cblocks {
                    for c in 0..CB {
                        // weights stream from L2: fetch the lines 8 channels ahead
                        _mm_prefetch::<_MM_HINT_T0>(w.add(PF) as *const i8);
                        _mm_prefetch::<_MM_HINT_T0>(w.add(PF + 16) as *const i8);
                        let w0 = _mm512_loadu_ps(w);
                        let w1 = _mm512_loadu_ps(w.add(16));
                        for t in 0..R {
                            let a = _mm512_set1_ps(*xb.add(t * S * CB + c));
                            acc0[t] = _mm512_fmadd_ps(a, w0, acc0[t]);
                            acc1[t] = _mm512_fmadd_ps(a, w1, acc1[t]);
                        }
                        w = w.add(CO);
                    }
                    xb = xb.add(p.plane);
                }
            }
        }
        let b0 = _mm512_loadu_ps(p.bias);
        let b1 = _mm512_loadu_ps(p.bias.add(16));
        let zero = _mm512_setzero_ps();
        for t in 0..R {
            let mut v0 = _mm512_add_ps(acc0[t], b0);
            let mut v1 = _mm512_add_ps(acc1[t], b1);
            match p.act {
                Activation::Identity => {}
                Activation::Relu => {
                    v0 = _mm512_max_ps(v0, zero);
                    v1 = _mm512_max_ps(v1, zero);
                }
                Activation::LeakyRelu(s) => {
                    let sv = _mm512_set1_ps(s);
                    let k0 = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(v0, zero);
                    let k1 = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(v1, zero);
                    v0 = _mm512_mask_mul_ps(v0, k0, v0, sv);
                    v1 = _mm512_mask_mul_ps(v1, k1, v1, sv);
                }
            }
            _mm512_storeu_ps(p.out0.add(t * CB), v0);
            _mm512_storeu_ps(p.out1.add(t * CB), v1);
        }
    }
}

/// NCHW images (b, c, h, w) -> the padded blocked layout (b, c/16, h+2p, w+2p, 16) in `out`.
pub(crate) fn to_blocked(x: &[f32], b: usize, c: usize, h: usize, w: usize, pad: usize, out: &mut Vec<f32>) {
    let (hp, wp) = (h + 2 * pad, w + 2 * pad);
    out.clear();
    out.resize(b * c * hp * wp, 0.0);
    let cbn = c / CB;
    let dst = SendPtr(out.as_mut_ptr());
    (0..b * cbn).into_par_iter().for_each(|t| {
        let (bi, cb) = (t / cbn, t % cbn);
        for y in 0..h {
            for cc in 0..CB {
                let src = &x[((bi * c + cb * CB + cc) * h + y) * w..][..w];
                let base = ((t * hp + y + pad) * wp + pad) * CB + cc;
                for (xx, &v) in src.iter().enumerate() {
                    // SAFETY: inside (b, c/16, hp, wp, 16); task t owns block t.
                    unsafe { *dst.at(base + xx * CB) = v };
                }
            }
        }
        let _ = bi;
    });
}

/// The unpadded blocked layout (b, c/16, h, w, 16) -> NCHW (b, c, h, w) (torch's flatten order).
pub(crate) fn from_blocked(x: &[f32], b: usize, c: usize, h: usize, w: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; b * c * h * w];
    let plane = h * w;
    for bi in 0..b {
        for cb in 0..c / CB {
            let blk = &x[(bi * c + cb * CB) * plane..][..plane * CB];
            for p in 0..plane {
                for cc in 0..CB {
                    out[(bi * c + cb * CB + cc) * plane + p] = blk[p * CB + cc];
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::Conv2d;
    use crate::tensor::Tensor;

    #[test]
    fn matches_conv2d() {
        if !sgemm::enabled() {
            return;
        }
        let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap();
        for &(cin, cout, k, s, h, w, pad_out) in &[(16, 32, 3, 1, 7, 9, 1), (32, 64, 3, 2, 8, 13, 0), (16, 32, 5, 2, 11, 30, 2), (32, 32, 3, 1, 4, 26, 0), (16, 96, 3, 2, 3, 3, 1)] {
            let x = Tensor::from_fn(&[2, cin, h, w], |i| (((i * 2654435761) % 1000) as f32 / 500.0) - 1.0);
            let wt = Tensor::from_fn(&[cout, cin, k, k], |i| (((i * 40503 + 7) % 1000) as f32 / 5000.0) - 0.1);
            let bias: Vec<f32> = (0..cout).map(|i| i as f32 * 0.01 - 0.1).collect();
            let conv = Conv2d::new(wt.clone(), Some(bias.clone()), [s, s], [k / 2, k / 2]).unwrap().with_activation(Activation::LeakyRelu(0.1));
            let want = conv.forward(&x).unwrap();
            let d = DirectConv::new(wt.data(), Some(&bias), cin, cout, k, s, k / 2, Activation::LeakyRelu(0.1));
            let mut xb = Vec::new();
            to_blocked(x.data(), 2, cin, h, w, k / 2, &mut xb);
            let mut yb = Vec::new();
            let (ho, wo) = pool.install(|| d.forward(&xb, 2, h, w, &mut yb, pad_out));
            assert_eq!([ho, wo], [want.shape()[2], want.shape()[3]]);
            // strip the output padding, then back to NCHW
            let (hpo, wpo) = (ho + 2 * pad_out, wo + 2 * pad_out);
            let mut inner = Vec::new();
            for blk in 0..2 * cout / CB {
                for y in 0..hpo {
                    for xx in 0..wpo {
                        let v = &yb[((blk * hpo + y) * wpo + xx) * CB..][..CB];
                        let border = y < pad_out || y >= ho + pad_out || xx < pad_out || xx >= wo + pad_out;
                        if border {
                            assert!(v.iter().all(|&z| z == 0.0), "border not zero");
                        } else {
                            inner.extend_from_slice(v);
                        }
                    }
                }
            }
            let got = from_blocked(&inner, 2, cout, ho, wo);
            let diff = got.iter().zip(want.data()).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
            assert!(diff < 1e-4, "{cin}->{cout} k{k} s{s} {h}x{w}: {diff}");
        }
    }
}

#[cfg(test)]
mod timing {
    use super::*;
    use crate::ops::conv::ConvInput;
    use crate::ops::Conv2d;
    use crate::tensor::Tensor;

    /// `DAP_B=1 cargo test -p dap-runtime --release --lib direct_timing -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn direct_timing() {
        let b: usize = std::env::var("DAP_B").ok().and_then(|v| v.parse().ok()).unwrap_or(1);
        let (mut tg, mut td) = (0.0, 0.0);
        for &(cin, cout, k, s, h, w) in &[(64, 128, 5, 2, 128, 256), (128, 256, 5, 2, 64, 128), (256, 256, 3, 1, 32, 64), (256, 512, 3, 2, 32, 64), (512, 512, 3, 1, 16, 32), (512, 512, 3, 2, 16, 32), (512, 512, 3, 1, 8, 16), (512, 1024, 3, 2, 8, 16)] {
            let x = Tensor::from_fn(&[b, cin, h, w], |i| (i % 17) as f32 * 0.1 - 0.5);
            let wt = Tensor::from_fn(&[cout, cin, k, k], |i| (i % 13) as f32 * 0.01 - 0.06);
            let bias = vec![0.1; cout];
            let conv = Conv2d::new(wt.clone(), Some(bias.clone()), [s, s], [k / 2, k / 2]).unwrap().with_activation(Activation::LeakyRelu(0.1));
            let d = DirectConv::new(wt.data(), Some(&bias), cin, cout, k, s, k / 2, Activation::LeakyRelu(0.1));
            let mut xb = Vec::new();
            to_blocked(x.data(), b, cin, h, w, k / 2, &mut xb);
            let (mut yg, mut yd) = (Vec::new(), Vec::new());
            let inp = ConvInput::dense(x.data(), b, cin, h, w);
            conv.forward_into(&inp, &mut yg).unwrap();
            d.forward(&xb, b, h, w, &mut yd, 1);
            let (mut bg, mut bd) = (f64::MAX, f64::MAX);
            for _ in 0..6 {
                let t = std::time::Instant::now();
                conv.forward_into(&inp, &mut yg).unwrap();
                bg = bg.min(t.elapsed().as_secs_f64());
                let t = std::time::Instant::now();
                d.forward(&xb, b, h, w, &mut yd, 1);
                bd = bd.min(t.elapsed().as_secs_f64());
            }
            let (ho, wo) = d.out_hw(h, w);
            let fl = 2.0 * (b * cout * cin * k * k * ho * wo) as f64;
            tg += bg;
            td += bd;
            println!("{cin}->{cout} k{k} s{s} {h}x{w} b{b}: im2col+gemm {:.2} ms ({:.0} GFLOP/s), direct {:.2} ms ({:.0} GFLOP/s)", bg * 1e3, fl / bg / 1e9, bd * 1e3, fl / bd / 1e9);
        }
        println!("total: im2col+gemm {:.1} ms, direct {:.1} ms", tg * 1e3, td * 1e3);
    }
}
