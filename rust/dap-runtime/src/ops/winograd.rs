//! Winograd convolution F(m x m, 3 x 3) (Lavin & Gray, "Fast Algorithms for Convolutional
//! Neural Networks", 2016) for the big fp32 3x3 stride-1 convs (conv3_1, conv4_1, conv5_1 of
//! FlowNetS: a third of the visual encoder's FLOPs) and, over the four polyphase components
//! of its input, the 5x5 stride-2 conv3 ([`WinogradWeight::new_k5s2`]; another 22 %).
//!
//! `Y = A^T [ (G g G^T) ⊙ (B^T d B) ] A` per output tile of m x m pixels, from an input tile
//! d of t x t = (m + 2) x (m + 2) pixels. Over all channels the elementwise product is t^2
//! independent products `M_ξ (cout, tiles) = U_ξ (cout, cin) @ V_ξ (cin, tiles)`, which run
//! on the runtime's fp32 GEMM kernel: F(2x2) does 16 multiply-adds per 4 outputs and input
//! channel where the direct conv does 36 (2.25x fewer), F(4x4) 36 per 16 (4x fewer).
//!
//! - U_ξ (the weight transform, in f64, rounded once) is packed at load like any conv
//!   weight; a BatchNorm folded later scales its rows.
//! - V_ξ is written by the input transform straight into the GEMM's packed B layout (no
//!   packing copy); tiles are the columns, so a batch of images and a single pair give the
//!   same floats per tile (the stream and the window forward agree exactly).
//! - The output transform adds the bias, applies the activation and writes (b, cout, ho, wo).
//!
//! Work runs over blocks of tile rows (V and M of a block stay within [`BLOCK_BYTES`]); in
//! each block three parallel phases: input transform over channels, the t^2 products (one
//! rayon task each), output transform over output channels. The 1-D transforms run on rows
//! of tiles (one lane per tile) inside AVX-512 functions, which the compiler vectorises;
//! the strided fill of the padded input rows uses gathers.
//!
//! Accuracy: F(2x2) adds one rounding per transform stage (|error| ~ 1e-7 relative to the
//! sum of |terms|, as the direct sum); F(4x4)'s transforms have entries up to 8 and 1/24,
//! so its error is ~10x larger (bounded in the tests below; parity in docs/RUNTIME.md).
//! `DAP_WINOGRAD=off|f2|f4|auto` picks the algorithm at load (default auto, [`tile_for`]).

use std::cell::RefCell;
use std::sync::OnceLock;

use rayon::prelude::*;

use crate::ops::activation::Activation;
use crate::ops::conv_input::ConvInput;
use crate::ops::gemm::{self, Epilogue, Lhs, Out, PackedLhs, PackedRhs, Rhs, SendMut, NR};

/// The output tile of a Winograd conv.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WinogradTile {
    /// F(2x2, 3x3): 4 x 4 input tiles.
    F2,
    /// F(4x4, 3x3): 6 x 6 input tiles.
    F4,
}

impl WinogradTile {
    /// Output tile edge m.
    pub fn m(self) -> usize {
        match self {
            WinogradTile::F2 => 2,
            WinogradTile::F4 => 4,
        }
    }

    /// Input tile edge t = m + 2.
    pub fn t(self) -> usize {
        self.m() + 2
    }

    /// G (t x 3), the weight transform.
    fn g(self) -> &'static [[f64; 3]] {
        const G2: [[f64; 3]; 4] = [[1.0, 0.0, 0.0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0.0, 0.0, 1.0]];
        const G4: [[f64; 3]; 6] = [
            [0.25, 0.0, 0.0],
            [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
            [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
            [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
            [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
            [0.0, 0.0, 1.0],
        ];
        match self {
            WinogradTile::F2 => &G2,
            WinogradTile::F4 => &G4,
        }
    }
}

/// `DAP_WINOGRAD`, read once: `off` (direct convs), `f2` or `f4` (that tile for every
/// eligible conv), unset or `auto` ([`tile_for`]'s choice).
fn mode() -> Option<Option<WinogradTile>> {
    static M: OnceLock<Option<Option<WinogradTile>>> = OnceLock::new();
    *M.get_or_init(|| match std::env::var("DAP_WINOGRAD").map(|v| v.to_ascii_lowercase()).as_deref() {
        Ok("off") | Ok("0") | Ok("direct") => Some(None),
        Ok("f2") => Some(Some(WinogradTile::F2)),
        Ok("f4") => Some(Some(WinogradTile::F4)),
        _ => None,
    })
}

/// Below this many multiply-adds per image (direct conv) a conv stays direct: the three
/// fork-joins and t^2 small products of a Winograd conv cost more than they save. The
/// tiny model's 3x3 convs (~1.2 M) ran 1.3x slower as Winograd (tiny window 17.1 vs
/// 12.9 ms, interleaved); the paper model's smallest (conv5_1, 302 M) 1.2x faster.
pub const MIN_MACS: usize = 1 << 24;

/// A 5x5 stride-2 conv goes polyphase Winograd (auto) from this many output channels:
/// below, the transforms of its 4x input channels outweigh the saved products.
/// Interleaved A/B (`cargo bench --bench ops -- winograd`, Sapphire Rapids class, 2
/// threads, one pair): conv3 (128 -> 256) 13.2 ms vs 14.6 direct; conv2 (64 -> 128) 13.2 vs
/// 13.5, and 202 vs 187 ms at batch 10.
pub const K5_MIN_COUT: usize = 256;

/// The tile a 3x3 stride-1 (or polyphase 5x5 stride-2) fp32 conv with a k x k kernel and
/// `cout` outputs, running at output size (ho, wo) with `macs` direct multiply-adds per
/// image, is built with, or None for the direct conv. Auto: direct below [`MIN_MACS`], for
/// a 5x5 kernel below [`K5_MIN_COUT`] outputs, or when the size is unknown; F(4x4) where
/// one image has at least one full GEMM column strip of 4x4 tiles (NR = 32: 16 x 32
/// outputs and more, i.e. conv3, conv3_1 and conv4_1 of the paper model), else F(2x2)
/// (F(4x4) on an 8 x 16 map would compute 8 tiles in a 32-wide strip). `DAP_WINOGRAD`
/// forces a choice for every eligible conv. Measured in docs/BENCHMARKS.md.
pub fn tile_for(kernel: usize, cout: usize, out_hw: Option<(usize, usize)>, macs: usize) -> Option<WinogradTile> {
    match mode() {
        Some(forced) => forced,
        None => match out_hw {
            Some(_) if macs < MIN_MACS || (kernel == 5 && cout < K5_MIN_COUT) => None,
            Some((ho, wo)) if ho.div_ceil(4) * wo.div_ceil(4) >= NR => Some(WinogradTile::F4),
            Some(_) => Some(WinogradTile::F2),
            None => None,
        },
    }
}

/// V and M of one block of tile rows stay within this many bytes. Larger blocks mean
/// fewer fork-joins and U_ξ read fewer times; `cargo bench --bench ops -- winograd`
/// (interleaved, Sapphire Rapids class, 2 threads) measured F(4x4) on conv4_1, batch 10,
/// at 208 / 90 / 65 / 56 / 54 ms for 1 / 2 / 6 / 16 / 64 MiB.
pub const BLOCK_BYTES: usize = 16 << 20;

static BLOCK_OVERRIDE: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

fn block_bytes() -> usize {
    match BLOCK_OVERRIDE.load(std::sync::atomic::Ordering::Relaxed) {
        0 => BLOCK_BYTES,
        v => v,
    }
}

/// Overrides [`BLOCK_BYTES`] for A/B timing in one process (`benches/ops.rs`); 0 restores it.
#[doc(hidden)]
pub fn set_block_bytes(bytes: usize) {
    BLOCK_OVERRIDE.store(bytes, std::sync::atomic::Ordering::Relaxed);
}

/// A conv's weight in the Winograd domain: t^2 packed (cout, phases * cin) matrices.
#[derive(Clone, Debug)]
pub struct WinogradWeight {
    tile: WinogradTile,
    /// U_ξ for ξ = ξy * t + ξx.
    u: Vec<PackedLhs>,
    cout: usize,
    cin: usize,
    /// 1: a 3x3 stride-1 conv; 4: a 5x5 stride-2 conv as one 3x3 stride-1 conv over the
    /// four polyphase components of its input ([`WinogradWeight::new_k5s2`]).
    phases: usize,
}

impl WinogradWeight {
    /// Transforms torch's (cout, cin, 3, 3) weight of a stride-1 conv (`U = G g G^T` in
    /// f64, rounded once).
    pub fn new(weight: &[f32], cout: usize, cin: usize, tile: WinogradTile) -> Self {
        assert_eq!(weight.len(), cout * cin * 9, "WinogradWeight: {} values for {cout}x{cin}x3x3", weight.len());
        Self::transform(weight, cout, cin, tile)
    }

    /// A 5x5 stride-2 conv (padding 2) as a 3x3 stride-1 conv (padding 1) over the input's
    /// four polyphase components x[2i + py][2j + px]: output (o, p) reads input rows
    /// 2o - 2 .. 2o + 2, i.e. rows o - 1 .. o + 1 of the even-row phase (taps 0, 2, 4) and
    /// of the odd-row phase (taps 1, 3, and a zero), and the same for columns. The 3x3
    /// sub-kernels hold 25 of their 36 taps; with F(4x4) that is 4 x 36 / 16 = 9 products
    /// per output and input channel against the direct conv's 25.
    pub fn new_k5s2(weight: &[f32], cout: usize, cin: usize, tile: WinogradTile) -> Self {
        assert_eq!(weight.len(), cout * cin * 25, "WinogradWeight: {} values for {cout}x{cin}x5x5", weight.len());
        // (cout, 4 * cin, 3, 3): channel phase * cin + ci, phase = py * 2 + px
        let mut w3 = vec![0.0f32; cout * 4 * cin * 9];
        for oc in 0..cout {
            for phase in 0..4 {
                let (py, px) = (phase / 2, phase % 2);
                for ic in 0..cin {
                    for a in 0..3 {
                        for b in 0..3 {
                            let (ky, kx) = (2 * a + py, 2 * b + px);
                            if ky < 5 && kx < 5 {
                                w3[((oc * 4 + phase) * cin + ic) * 9 + a * 3 + b] = weight[((oc * cin + ic) * 5 + ky) * 5 + kx];
                            }
                        }
                    }
                }
            }
        }
        Self { cin, phases: 4, ..Self::transform(&w3, cout, 4 * cin, tile) }
    }

    /// U_ξ of a (cout, cin, 3, 3) weight (output channels in parallel: the paper model's
    /// transforms were a third of its load time on one thread).
    fn transform(weight: &[f32], cout: usize, cin: usize, tile: WinogradTile) -> Self {
        let t = tile.t();
        let g = tile.g();
        // [oc][ξ][ic], then one (cout, cin) matrix per ξ
        let mut per_oc = vec![0.0f32; cout * t * t * cin];
        per_oc.par_chunks_mut((t * t * cin).max(1)).enumerate().for_each(|(oc, dst)| {
            for ic in 0..cin {
                let w = &weight[(oc * cin + ic) * 9..][..9];
                // G g (t x 3), then (G g) G^T (t x t).
                let mut gw = [[0.0f64; 3]; 6];
                for (i, row) in gw.iter_mut().enumerate().take(t) {
                    for (b, v) in row.iter_mut().enumerate() {
                        *v = (0..3).map(|a| g[i][a] * w[a * 3 + b] as f64).sum();
                    }
                }
                for (i, gwi) in gw.iter().enumerate().take(t) {
                    for j in 0..t {
                        let v: f64 = (0..3).map(|b| gwi[b] * g[j][b]).sum();
                        dst[(i * t + j) * cin + ic] = v as f32;
                    }
                }
            }
        });
        let u = (0..t * t)
            .into_par_iter()
            .map(|xi| {
                let m: Vec<f32> = (0..cout).flat_map(|oc| per_oc[(oc * t * t + xi) * cin..][..cin].iter().copied()).collect();
                PackedLhs::new(&m, cout, cin)
            })
            .collect();
        Self { tile, u, cout, cin, phases: 1 }
    }

    /// 4 for a 5x5 stride-2 conv in its polyphase form, else 1.
    pub fn phases(&self) -> usize {
        self.phases
    }

    pub fn tile(&self) -> WinogradTile {
        self.tile
    }

    /// Multiplies output channel i by `s[i]` (a BatchNorm folded after the transform).
    pub fn scale_rows(&mut self, s: &[f32]) {
        self.u.iter_mut().for_each(|u| u.scale_rows(s));
    }

    /// Bytes held (memory accounting).
    pub fn bytes(&self) -> usize {
        self.u.iter().map(|u| u.bytes()).sum()
    }

    /// `out` = act(conv(inp) + bias) as (b, cout, ho, wo); (ho, wo) is the conv's output
    /// size, `pad` the zero padding of the 3x3 stride-1 conv (of the polyphase components
    /// for a 5x5 stride-2 one: 1).
    ///
    /// # Safety
    /// The AVX-512 backend runs ([`gemm::enabled`]: weights are transformed only then);
    /// `out` is valid for writes of the (b, cout, ho, wo) output, all of which this call
    /// writes.
    #[allow(clippy::too_many_arguments)]
    pub(crate) unsafe fn forward(&self, inp: &ConvInput, pad: [usize; 2], ho: usize, wo: usize, bias: Option<&[f32]>, act: Activation, out: *mut f32) {
        let (m, t) = (self.tile.m(), self.tile.t());
        let (cout, b) = (self.cout, inp.b);
        // channels of V: phase * inp.c + ci
        let cin = self.phases * self.cin;
        let (th, tw) = (ho.div_ceil(m), wo.div_ceil(m));
        let rows_total = b * th;
        if rows_total == 0 || tw == 0 {
            return;
        }
        let per_row = t * t * cin.max(cout) * tw * 4;
        let rb = (block_bytes() / per_row.max(1)).clamp(1, rows_total);
        let step = if self.phases == 4 { 2 } else { 1 };
        let geo = Geo { m, t, h: inp.h, w: inp.w, step, ho, wo, tw, pad };
        let threads = rayon::current_num_threads().max(1);
        let out_ptr = SendMut(out);
        with_bufs(t * t, |v, mbuf| {
            let mut r0 = 0;
            while r0 < rows_total {
                let r1 = (r0 + rb).min(rows_total);
                let n = (r1 - r0) * tw;
                // Phase 1: V_ξ (cin, n), written in the packed B layout, channels in parallel.
                let vptr: Vec<SendMut> = v.iter_mut().map(|p| SendMut(p.fill(cin, n).as_mut_ptr())).collect();
                let chunk = cin.div_ceil(4 * threads).max(1);
                (0..cin.div_ceil(chunk)).into_par_iter().with_max_len(1).for_each(|c| {
                    let cis = c * chunk..((c + 1) * chunk).min(cin);
                    // SAFETY: the AVX-512 backend runs (weights are transformed only then);
                    // tasks write disjoint rows (channels) of the V_ξ buffers behind vptr.
                    unsafe { self.input_chunk(&geo, inp, cis, r0..r1, th, &vptr, n) };
                });
                // Phase 2: M_ξ (cout, n) = U_ξ @ V_ξ, one task per ξ.
                if mbuf.len() < t * t * cout * n {
                    mbuf.resize(t * t * cout * n, 0.0);
                }
                let mptr = SendMut(mbuf.as_mut_ptr());
                let vref: &[PackedRhs] = v;
                (0..t * t).into_par_iter().with_max_len(1).for_each(|xi| {
                    let dst = Out::matrix(mptr.ptr().wrapping_add(xi * cout * n), n);
                    // SAFETY: the AVX-512 backend runs (weights are transformed only then);
                    // U_ξ (cout, cin), V_ξ (cin, n) and the ξ-th (cout, n) block of mbuf,
                    // which only this task writes.
                    unsafe { gemm::gemm(cout, n, cin, Lhs::Packed(&self.u[xi]), Rhs::Packed(&vref[xi]), dst, &Epilogue::default(), false) };
                });
                // Phase 3: output transform, bias, activation, output channels in parallel.
                let mview: &[f32] = mbuf;
                let chunk = cout.div_ceil(4 * threads).max(1);
                (0..cout.div_ceil(chunk)).into_par_iter().with_max_len(1).for_each(|c| {
                    let cos = c * chunk..((c + 1) * chunk).min(cout);
                    // SAFETY: as above; tasks write disjoint output planes (channels).
                    unsafe { self.output_chunk(&geo, mview, cos, r0..r1, th, n, bias, act, out_ptr) };
                });
                r0 = r1;
            }
        });
    }

    /// Phase 1 for input channels `cis` (of phases * cin) and tile rows `rows`: V_ξ rows
    /// in the packed B layout, the last strip's padding columns zeroed.
    ///
    /// # Safety
    /// AVX-512F is present; `vptr[ξ]` points at V_ξ's packed (phases * cin, n) buffer whose
    /// rows `cis` no other thread touches.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn input_chunk(&self, geo: &Geo, inp: &ConvInput, cis: std::ops::Range<usize>, rows: std::ops::Range<usize>, th: usize, vptr: &[SendMut], n: usize) {
        let (t, tw) = (geo.t, geo.tw);
        let cin = self.phases * self.cin;
        let strips = n.div_ceil(NR);
        let mut scratch = TransformScratch::new(t, tw);
        for ci in cis {
            let (phase, ic) = (ci / self.cin, ci % self.cin);
            for r in rows.clone() {
                let (bi, ty) = (r / th, r % th);
                let x = inp.image(bi);
                let plane = &x[ic * inp.h * inp.w..(ic + 1) * inp.h * inp.w];
                input_tiles(self.tile, geo, plane, inp.shift, ty, [phase / 2, phase % 2], &mut scratch);
                // column of tile tx: (r - rows.start) * tw + tx
                for (xi, vp) in vptr.iter().enumerate() {
                    let src = &scratch.v[xi * tw..(xi + 1) * tw];
                    // runs of columns inside one NR strip are contiguous
                    let mut tx = 0;
                    while tx < tw {
                        let col = (r - rows.start) * tw + tx;
                        let len = (NR - col % NR).min(tw - tx);
                        // SAFETY: (ci, col..col+len) is inside V_ξ's packed buffer, row ci
                        // is this call's alone.
                        unsafe { copy_run(src.as_ptr().add(tx), vp.ptr().add((col / NR * cin + ci) * NR + col % NR), len) };
                        tx += len;
                    }
                }
            }
            // zero the padding columns of the last strip (read by the kernel)
            for vp in vptr {
                for col in n..strips * NR {
                    // SAFETY: as above, inside the last strip of row ci.
                    unsafe { *vp.ptr().add(((strips - 1) * cin + ci) * NR + col % NR) = 0.0 };
                }
            }
        }
    }

    /// Phase 3 for output channels `cos` and tile rows `rows`: output transform, bias,
    /// activation, into the (b, cout, ho, wo) output at `out`.
    ///
    /// # Safety
    /// AVX-512F is present; the output planes of channels `cos` are this call's alone.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn output_chunk(&self, geo: &Geo, mview: &[f32], cos: std::ops::Range<usize>, rows: std::ops::Range<usize>, th: usize, n: usize, bias: Option<&[f32]>, act: Activation, out: SendMut) {
        let (cout, tw, plane_len) = (self.cout, geo.tw, geo.ho * geo.wo);
        let mut scratch = TransformScratch::new(geo.t, tw);
        for co in cos {
            let bo = bias.map_or(0.0, |bv| bv[co]);
            for r in rows.clone() {
                let (bi, ty) = (r / th, r % th);
                let first = co * n + (r - rows.start) * tw;
                output_tiles(self.tile, geo, mview, cout * n, first, &mut scratch);
                // SAFETY: plane (bi, co) of the output, this call's alone.
                let plane = unsafe { std::slice::from_raw_parts_mut(out.ptr().add((bi * cout + co) * plane_len), plane_len) };
                store_tiles(geo, ty, &scratch.o, bo, act, plane);
            }
        }
    }
}

/// `len` (<= NR) floats from `src` to `dst` with masked AVX-512 moves (a memcpy call per
/// 8-32 floats cost more than the copy).
///
/// # Safety
/// AVX-512F; both ranges valid and disjoint.
#[inline(always)]
unsafe fn copy_run(src: *const f32, dst: *mut f32, len: usize) {
    use std::arch::x86_64::*;
    let mut k = 0;
    while k < len {
        let n = (len - k).min(16);
        let mask: __mmask16 = if n == 16 { 0xffff } else { (1u16 << n) - 1 };
        // SAFETY: lanes < n are inside both ranges (caller).
        unsafe { _mm512_mask_storeu_ps(dst.add(k), mask, _mm512_maskz_loadu_ps(mask, src.add(k))) };
        k += 16;
    }
}

/// `dst[k] = src[k * stride] + shift` for k < cnt, 16 at a time with AVX-512 gathers
/// (the strided fill of the padded rows was the input transform's hot loop as scalar code).
///
/// # Safety
/// AVX-512F; `src[k * stride]` for k < cnt readable, `dst[..cnt]` writable.
#[target_feature(enable = "avx512f")]
unsafe fn gather_run(src: *const f32, stride: usize, cnt: usize, shift: f32, dst: *mut f32) {
    use std::arch::x86_64::*;
    let lanes = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    let idx = _mm512_mullo_epi32(lanes, _mm512_set1_epi32(stride as i32));
    let sv = _mm512_set1_ps(shift);
    let mut k = 0;
    while k < cnt {
        let n = (cnt - k).min(16);
        let mask: __mmask16 = if n == 16 { 0xffff } else { (1u16 << n) - 1 };
        // SAFETY: lanes < n read src[(k + lane) * stride], inside the caller's range.
        let v = unsafe { _mm512_mask_i32gather_ps::<4>(_mm512_setzero_ps(), mask, idx, src.add(k * stride)) };
        unsafe { _mm512_mask_storeu_ps(dst.add(k), mask, _mm512_add_ps(v, sv)) };
        k += 16;
    }
}

/// Geometry of one conv call.
struct Geo {
    m: usize,
    t: usize,
    /// the input image
    h: usize,
    w: usize,
    /// 1, or 2 for the polyphase components of a stride-2 conv
    step: usize,
    ho: usize,
    wo: usize,
    tw: usize,
    pad: [usize; 2],
}

/// Per-task work rows, tw lanes each.
struct TransformScratch {
    /// t padded input rows, each as m phases of tw + 1 (input transform)
    rows: Vec<f32>,
    /// t x t rows after the first 1-D pass
    b: Vec<f32>,
    /// V[ξ] rows (t x t)
    v: Vec<f32>,
    /// output rows O[a][b] (m x m)
    o: Vec<f32>,
}

impl TransformScratch {
    fn new(t: usize, tw: usize) -> Self {
        let m = t - 2;
        Self { rows: vec![0.0; t * m * (tw + 1)], b: vec![0.0; t * t * tw], v: vec![0.0; t * t * tw], o: vec![0.0; m * m * tw] }
    }
}

/// V[ξy*t + ξx][tx] of tile row `ty` of one channel plane (h x w) into `s.v`; with
/// step 2 of its polyphase component `phase` = [py, px] (pixels (step*i + py, step*j + px)).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn input_tiles(tile: WinogradTile, g: &Geo, plane: &[f32], shift: f32, ty: usize, phase: [usize; 2], s: &mut TransformScratch) {
    let (m, t, tw) = (g.m, g.t, g.tw);
    let st = g.step;
    // the component's size
    let (hp, wq) = (g.h.saturating_sub(phase[0]).div_ceil(st), g.w.saturating_sub(phase[1]).div_ceil(st));
    // Padded input rows iy = ty*m + i - pad_h, columns u = ix + pad_w, stored split by
    // u % m: phase q holds u = q, q + m, ... (tw + 1 values), so that tap j of tile tx,
    // u = tx*m + j, is element tx + j / m of phase j % m: every tap row is a slice.
    let pl = tw + 1;
    for i in 0..t {
        let row = &mut s.rows[i * m * pl..(i + 1) * m * pl];
        let iy = (ty * m + i) as isize - g.pad[0] as isize;
        row.fill(0.0);
        if iy >= 0 && (iy as usize) < hp {
            let sy = st * iy as usize + phase[0];
            let src = &plane[sy * g.w..(sy + 1) * g.w];
            // u in [pad_w, pad_w + wq) holds pixel u - pad_w of the component; phase q
            // holds u = q + k*m, i.e. every (m * step)-th source pixel
            let u1 = (g.pad[1] + wq).min(m * pl);
            for q in 0..m {
                let k0 = g.pad[1].saturating_sub(q).div_ceil(m);
                let u0 = q + k0 * m;
                if u0 >= u1 {
                    continue;
                }
                let first = phase[1] + st * (u0 - g.pad[1]);
                // pixels first, first + st*m, ... (all inside the row: u1 <= pad_w + wq)
                let cnt = (u1 - u0).div_ceil(m).min(src.len().saturating_sub(first).div_ceil(st * m));
                let dst = &mut row[q * pl + k0..q * pl + k0 + cnt];
                // SAFETY: cnt values at stride st*m from src[first] lie inside src, dst holds cnt.
                unsafe { gather_run(src.as_ptr().add(first), st * m, cnt, shift, dst.as_mut_ptr()) };
            }
        }
    }
    // rows: b[i][ξx] = B^T over j of d[i][j]; columns: v[ξy][ξx] = B^T over i of b[i][ξx]
    for i in 0..t {
        let row = &s.rows[i * m * pl..(i + 1) * m * pl];
        let taps: [&[f32]; 6] = std::array::from_fn(|j| if j < t { &row[(j % m) * pl + j / m..][..tw] } else { &row[..0] });
        bt(tile, &taps, &mut s.b[i * t * tw..], tw, tw);
    }
    for xx in 0..t {
        let taps: [&[f32]; 6] = std::array::from_fn(|i| if i < t { &s.b[(i * t + xx) * tw..][..tw] } else { &s.b[..0] });
        bt(tile, &taps, &mut s.v[xx * tw..], t * tw, tw);
    }
}

/// O[a][b][tx] of one tile row from M: element (ξ, lane tx) at `mb[ξ * xi_stride + first + tx]`.
#[inline(always)]
fn output_tiles(tile: WinogradTile, g: &Geo, mb: &[f32], xi_stride: usize, first: usize, s: &mut TransformScratch) {
    let (m, t, tw) = (g.m, g.t, g.tw);
    // columns: b[a][ξx] = A^T over ξy of M[ξy][ξx]  (rows ξy are t * xi_stride apart)
    for xx in 0..t {
        let rows: [&[f32]; 6] = std::array::from_fn(|i| if i < t { &mb[(i * t + xx) * xi_stride + first..][..tw] } else { &mb[..0] });
        at(tile, &rows, &mut s.b[xx * tw..], t * tw, tw);
    }
    // rows: o[a][b'] = A^T over ξx of b[a][ξx]
    for a in 0..m {
        let rows: [&[f32]; 6] = std::array::from_fn(|j| if j < t { &s.b[(a * t + j) * tw..][..tw] } else { &s.b[..0] });
        at(tile, &rows, &mut s.o[a * m * tw..], tw, tw);
    }
}

/// Writes tile row `ty` (o[a][b][tx]: pixel (ty*m + a, tx*m + b)) + bias, activated, into
/// one output plane, clipped at the bottom and right edges.
#[inline(always)]
fn store_tiles(g: &Geo, ty: usize, o: &[f32], bias: f32, act: Activation, plane: &mut [f32]) {
    let (m, tw) = (g.m, g.tw);
    for a in 0..m {
        let oy = ty * m + a;
        if oy >= g.ho {
            break;
        }
        let row = &mut plane[oy * g.wo..(oy + 1) * g.wo];
        for b in 0..m.min(g.wo) {
            let src = &o[(a * m + b) * tw..(a * m + b + 1) * tw];
            // pixels b, b + m, ... of the row (the iterator stops at the right edge)
            for (d, &v) in row[b..].iter_mut().step_by(m).zip(src) {
                *d = v + bias;
            }
        }
        act.apply_slice(row);
    }
}

/// The t rows `s[..t]` (`l` lanes each) through B^T into t rows of `d` (`ds` apart).
#[inline(always)]
fn bt(tile: WinogradTile, s: &[&[f32]; 6], d: &mut [f32], ds: usize, l: usize) {
    let r = |i: usize| &s[i][..l];
    match tile {
        WinogradTile::F2 => {
            let (s0, s1, s2, s3) = (r(0), r(1), r(2), r(3));
            for x in 0..l {
                let (a0, a1, a2, a3) = (s0[x], s1[x], s2[x], s3[x]);
                d[x] = a0 - a2;
                d[ds + x] = a1 + a2;
                d[2 * ds + x] = a2 - a1;
                d[3 * ds + x] = a1 - a3;
            }
        }
        WinogradTile::F4 => {
            let (s0, s1, s2, s3, s4, s5) = (r(0), r(1), r(2), r(3), r(4), r(5));
            for x in 0..l {
                let (a0, a1, a2, a3, a4, a5) = (s0[x], s1[x], s2[x], s3[x], s4[x], s5[x]);
                d[x] = 4.0 * a0 - 5.0 * a2 + a4;
                d[ds + x] = -4.0 * a1 - 4.0 * a2 + a3 + a4;
                d[2 * ds + x] = 4.0 * a1 - 4.0 * a2 - a3 + a4;
                d[3 * ds + x] = -2.0 * a1 - a2 + 2.0 * a3 + a4;
                d[4 * ds + x] = 2.0 * a1 - a2 - 2.0 * a3 + a4;
                d[5 * ds + x] = 4.0 * a1 - 5.0 * a3 + a5;
            }
        }
    }
}

/// The t rows `s[..t]` through A^T into m rows of `d` (`ds` apart).
#[inline(always)]
fn at(tile: WinogradTile, s: &[&[f32]; 6], d: &mut [f32], ds: usize, l: usize) {
    let r = |i: usize| &s[i][..l];
    match tile {
        WinogradTile::F2 => {
            let (s0, s1, s2, s3) = (r(0), r(1), r(2), r(3));
            for x in 0..l {
                let (a0, a1, a2, a3) = (s0[x], s1[x], s2[x], s3[x]);
                d[x] = a0 + a1 + a2;
                d[ds + x] = a1 - a2 - a3;
            }
        }
        WinogradTile::F4 => {
            let (s0, s1, s2, s3, s4, s5) = (r(0), r(1), r(2), r(3), r(4), r(5));
            for x in 0..l {
                let (a0, a1, a2, a3, a4, a5) = (s0[x], s1[x], s2[x], s3[x], s4[x], s5[x]);
                let (p12, m12, p34, m34) = (a1 + a2, a1 - a2, a3 + a4, a3 - a4);
                d[x] = a0 + p12 + p34;
                d[ds + x] = m12 + 2.0 * m34;
                d[2 * ds + x] = p12 + 4.0 * p34;
                d[3 * ds + x] = m12 + 8.0 * m34 + a5;
            }
        }
    }
}

/// The t^2 V operands and the M buffer, kept on the calling thread between calls.
struct Bufs {
    v: Vec<PackedRhs>,
    m: Vec<f32>,
}

thread_local! {
    static BUFS: RefCell<Bufs> = const { RefCell::new(Bufs { v: Vec::new(), m: Vec::new() }) };
}

fn with_bufs<R>(count: usize, f: impl FnOnce(&mut [PackedRhs], &mut Vec<f32>) -> R) -> R {
    let mut f = Some(f);
    let mut run = |b: &mut Bufs| {
        while b.v.len() < count {
            b.v.push(PackedRhs::empty());
        }
        (f.take().expect("called once"))(&mut b.v[..count], &mut b.m)
    };
    BUFS.with(|cell| match cell.try_borrow_mut() {
        Ok(mut b) => run(&mut b),
        // re-entered on this thread (a rayon worker running another conv): private buffers
        Err(_) => run(&mut Bufs { v: Vec::new(), m: Vec::new() }),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pseudo(len: usize, seed: usize) -> Vec<f32> {
        (0..len).map(|i| (((i * 2654435761 + seed * 97) % 1000) as f32 / 500.0) - 1.0).collect()
    }

    /// The forward into a NaN-filled buffer (so an element left unwritten shows).
    #[allow(clippy::too_many_arguments)]
    fn run(ww: &WinogradWeight, inp: &ConvInput, pad: [usize; 2], ho: usize, wo: usize, bias: Option<&[f32]>, act: Activation) -> Vec<f32> {
        let mut out = vec![f32::NAN; inp.b * ww.cout * ho * wo];
        // SAFETY: AVX-512F (checked by every test), out holds the whole output.
        unsafe { ww.forward(inp, pad, ho, wo, bias, act, out.as_mut_ptr()) };
        assert!(out.iter().all(|v| !v.is_nan()), "every output element is written");
        out
    }

    /// The reference conv's geometry: kernel k x k, stride, zero padding, and a shift added
    /// to every real input pixel (before the padding, as the visual encoder's `x - 0.5`).
    struct RefConv {
        k: usize,
        stride: usize,
        pad: usize,
        shift: f32,
    }

    /// f64 direct conv (cross-correlation, as torch) of x (b, cin, h, w) with wt (cout, cin,
    /// k, k) + bias: (output, sum of |terms| per output, ho, wo).
    #[allow(clippy::too_many_arguments)]
    fn naive(x: &[f32], wt: &[f32], bias: &[f32], b: usize, cin: usize, cout: usize, h: usize, w: usize, g: RefConv) -> (Vec<f64>, Vec<f64>, usize, usize) {
        let RefConv { k, stride, pad: p, shift } = g;
        let (ho, wo) = ((h + 2 * p - k) / stride + 1, (w + 2 * p - k) / stride + 1);
        let mut y = vec![0.0f64; b * cout * ho * wo];
        let mut mag = vec![0.0f64; b * cout * ho * wo];
        for n in 0..b {
            for o in 0..cout {
                for oy in 0..ho {
                    for ox in 0..wo {
                        let (mut acc, mut am) = (bias[o] as f64, (bias[o] as f64).abs());
                        for c in 0..cin {
                            for i in 0..k {
                                for j in 0..k {
                                    let (iy, ix) = ((stride * oy + i) as isize - p as isize, (stride * ox + j) as isize - p as isize);
                                    if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w {
                                        let xv = (x[((n * cin + c) * h + iy as usize) * w + ix as usize] + shift) as f64;
                                        let t = xv * wt[((o * cin + c) * k + i) * k + j] as f64;
                                        acc += t;
                                        am += t.abs();
                                    }
                                }
                            }
                        }
                        y[((n * cout + o) * ho + oy) * wo + ox] = acc;
                        mag[((n * cout + o) * ho + oy) * wo + ox] = am;
                    }
                }
            }
        }
        (y, mag, ho, wo)
    }

    /// Both tiles against the f64 direct conv over shapes with partial tiles, padding 0-2,
    /// a batch and several blocks of tile rows; error relative to the sum of |terms|.
    #[test]
    fn matches_direct_conv() {
        // The CPU, not the process's backend: these run the AVX-512 code directly, also
        // under DAP_SGEMM=gemm.
        if gemm::Backend::Avx512.check().is_err() {
            crate::test_support::skip("ops::winograd::matches_direct_conv", "no AVX-512F on this CPU (the Winograd code needs it)");
            return;
        }
        let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap();
        for tile in [WinogradTile::F2, WinogradTile::F4] {
            for &(b, cin, cout, h, w, p) in &[(1, 3, 5, 5, 7, 1), (2, 17, 33, 9, 13, 1), (1, 8, 4, 3, 3, 1), (3, 5, 6, 11, 10, 0), (1, 4, 3, 6, 40, 2), (2, 40, 70, 16, 32, 1)] {
                let x = pseudo(b * cin * h * w, 1);
                let wt = pseudo(cout * cin * 9, 2);
                let bias = pseudo(cout, 3);
                let shift = if cin == 3 { -0.5 } else { 0.0 };
                let (want, mag, ho, wo) = naive(&x, &wt, &bias, b, cin, cout, h, w, RefConv { k: 3, stride: 1, pad: p, shift });
                let ww = WinogradWeight::new(&wt, cout, cin, tile);
                let inp = ConvInput { data: &x, offsets: None, b, c: cin, h, w, shift };
                let out = pool.install(|| run(&ww, &inp, [p, p], ho, wo, Some(&bias), Activation::Identity));
                assert_eq!(out.len(), want.len());
                let bound = match tile {
                    WinogradTile::F2 => 2e-6,
                    WinogradTile::F4 => 2e-5,
                };
                for (i, ((&g, &v), &mg)) in out.iter().zip(&want).zip(&mag).enumerate() {
                    assert!((g as f64 - v).abs() <= bound * (1.0 + mg), "{tile:?} b{b} {cin}->{cout} {h}x{w} p{p} [{i}]: {g} vs {v} (|terms| {mg})");
                }
            }
        }
    }

    /// The polyphase form of a 5x5 stride-2 conv against the direct one: odd and even
    /// sizes (the odd-phase components are one shorter), both tiles.
    #[test]
    fn stride2_k5_matches_direct_conv() {
        // The CPU, not the process's backend: these run the AVX-512 code directly, also
        // under DAP_SGEMM=gemm.
        if gemm::Backend::Avx512.check().is_err() {
            crate::test_support::skip("ops::winograd::stride2_k5_matches_direct_conv", "no AVX-512F on this CPU (the Winograd code needs it)");
            return;
        }
        for tile in [WinogradTile::F2, WinogradTile::F4] {
            for &(b, cin, cout, h, w) in &[(1, 3, 5, 9, 11), (2, 16, 20, 16, 32), (1, 7, 33, 5, 4), (1, 4, 4, 1, 3)] {
                let x = pseudo(b * cin * h * w, 6);
                let wt = pseudo(cout * cin * 25, 7);
                let (want, mag, ho, wo) = naive(&x, &wt, &vec![0.0; cout], b, cin, cout, h, w, RefConv { k: 5, stride: 2, pad: 2, shift: 0.0 });
                let ww = WinogradWeight::new_k5s2(&wt, cout, cin, tile);
                let out = run(&ww, &ConvInput { data: &x, offsets: None, b, c: cin, h, w, shift: 0.0 }, [1, 1], ho, wo, None, Activation::Identity);
                let bound = if tile == WinogradTile::F2 { 2e-6 } else { 2e-5 };
                for (i, ((&g, &v), &mg)) in out.iter().zip(&want).zip(&mag).enumerate() {
                    assert!((g as f64 - v).abs() <= bound * (1.0 + mg), "{tile:?} b{b} {cin}->{cout} {h}x{w} [{i}]: {g} vs {v}");
                }
            }
        }
    }

    /// A tile's result does not depend on the batch or the block it is computed in.
    #[test]
    fn single_image_equals_its_batch() {
        // The CPU, not the process's backend: these run the AVX-512 code directly, also
        // under DAP_SGEMM=gemm.
        if gemm::Backend::Avx512.check().is_err() {
            crate::test_support::skip("ops::winograd::single_image_equals_its_batch", "no AVX-512F on this CPU (the Winograd code needs it)");
            return;
        }
        let (b, cin, cout, h, w) = (3, 24, 40, 18, 36);
        let x = pseudo(b * cin * h * w, 4);
        let wt = pseudo(cout * cin * 9, 5);
        let ww = WinogradWeight::new(&wt, cout, cin, WinogradTile::F2);
        let all = run(&ww, &ConvInput { data: &x, offsets: None, b, c: cin, h, w, shift: 0.0 }, [1, 1], h, w, None, Activation::LeakyRelu(0.1));
        for i in 0..b {
            let off = [i * cin * h * w];
            let one = run(&ww, &ConvInput { data: &x, offsets: Some(&off), b: 1, c: cin, h, w, shift: 0.0 }, [1, 1], h, w, None, Activation::LeakyRelu(0.1));
            assert_eq!(one[..], all[i * cout * h * w..(i + 1) * cout * h * w], "image {i}");
        }
    }
}
