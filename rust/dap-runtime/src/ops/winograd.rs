//! Winograd convolution F(m x m, 3 x 3) (Lavin & Gray, "Fast Algorithms for Convolutional
//! Neural Networks", 2016) for the fp32 3x3 stride-1 convs (conv3_1, conv4_1, conv5_1 of
//! FlowNetS: a third of the visual encoder's FLOPs).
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
//! of tiles (one lane per tile), which the compiler vectorises.
//!
//! Accuracy: F(2x2) adds one rounding per transform stage (|error| ~ 1e-7 relative to the
//! sum of |terms|, as the direct sum); F(4x4)'s transforms have entries up to 8 and 1/24,
//! so its error is ~10x larger (measured in the tests below and in docs/BENCHMARKS.md).
//! `DAP_WINOGRAD=off|f2|f4|auto` picks the algorithm at load (default auto, [`tile_for`]).

use std::cell::RefCell;
use std::sync::OnceLock;

use rayon::prelude::*;

use crate::ops::activation::Activation;
use crate::ops::conv::ConvInput;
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

/// The tile a 3x3 stride-1 fp32 conv with output (ho, wo) (None: unknown) is built with,
/// or None for the direct conv. Auto: F(4x4) where one image has at least one full GEMM
/// column strip of 4x4 tiles (NR = 32: 16 x 32 outputs and more, i.e. conv3_1 and conv4_1
/// of the paper model), else F(2x2) (F(4x4) on an 8 x 16 map would compute 8 tiles in a
/// 32-wide strip). Measured in docs/BENCHMARKS.md.
pub fn tile_for(out_hw: Option<(usize, usize)>) -> Option<WinogradTile> {
    match mode() {
        Some(forced) => forced,
        None => match out_hw {
            Some((ho, wo)) if ho.div_ceil(4) * wo.div_ceil(4) >= NR => Some(WinogradTile::F4),
            _ => Some(WinogradTile::F2),
        },
    }
}

/// V and M of one block of tile rows stay within this many bytes (L2/L3-resident).
const BLOCK_BYTES: usize = 6 << 20;

/// A 3x3 stride-1 conv's weight in the Winograd domain: t^2 packed (cout, cin) matrices.
#[derive(Clone, Debug)]
pub struct WinogradWeight {
    tile: WinogradTile,
    /// U_ξ for ξ = ξy * t + ξx.
    u: Vec<PackedLhs>,
    cout: usize,
    cin: usize,
}

impl WinogradWeight {
    /// Transforms torch's (cout, cin, 3, 3) weight (`U = G g G^T` in f64, rounded once).
    pub fn new(weight: &[f32], cout: usize, cin: usize, tile: WinogradTile) -> Self {
        assert_eq!(weight.len(), cout * cin * 9, "WinogradWeight: {} values for {cout}x{cin}x3x3", weight.len());
        let t = tile.t();
        let g = tile.g();
        let mut u = vec![vec![0.0f32; cout * cin]; t * t];
        for oc in 0..cout {
            for ic in 0..cin {
                let w = &weight[(oc * cin + ic) * 9..][..9];
                // G g (t x 3), then (G g) G^T (t x t).
                let mut gw = vec![[0.0f64; 3]; t];
                for (i, row) in gw.iter_mut().enumerate() {
                    for (b, v) in row.iter_mut().enumerate() {
                        *v = (0..3).map(|a| g[i][a] * w[a * 3 + b] as f64).sum();
                    }
                }
                for (i, gwi) in gw.iter().enumerate() {
                    for j in 0..t {
                        let v: f64 = (0..3).map(|b| gwi[b] * g[j][b]).sum();
                        u[i * t + j][oc * cin + ic] = v as f32;
                    }
                }
            }
        }
        let u = u.iter().map(|m| PackedLhs::new(m, cout, cin)).collect();
        Self { tile, u, cout, cin }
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

    /// `out` = act(conv(inp) + bias) as (b, cout, ho, wo) for a 3x3 stride-1 conv with
    /// zero padding `pad`; (ho, wo) is the conv's output size.
    ///
    /// Requires the AVX-512 backend ([`gemm::enabled`]): weights are transformed only then.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward(&self, inp: &ConvInput, pad: [usize; 2], ho: usize, wo: usize, bias: Option<&[f32]>, act: Activation, out: &mut Vec<f32>) {
        let (m, t) = (self.tile.m(), self.tile.t());
        let (cin, cout, b) = (self.cin, self.cout, inp.b);
        let (th, tw) = (ho.div_ceil(m), wo.div_ceil(m));
        out.clear();
        out.resize(b * cout * ho * wo, 0.0);
        let rows_total = b * th;
        if rows_total == 0 || tw == 0 {
            return;
        }
        let per_row = t * t * cin.max(cout) * tw * 4;
        let rb = (BLOCK_BYTES / per_row.max(1)).clamp(1, rows_total);
        let geo = Geo { m, t, h: inp.h, w: inp.w, ho, wo, tw, pad };
        let threads = rayon::current_num_threads().max(1);
        let out_ptr = SendMut(out.as_mut_ptr());
        with_bufs(t * t, |v, mbuf| {
            let mut r0 = 0;
            while r0 < rows_total {
                let r1 = (r0 + rb).min(rows_total);
                let n = (r1 - r0) * tw;
                let strips = n.div_ceil(NR);
                // Phase 1: V_ξ (cin, n), written in the packed B layout, channels in parallel.
                let vptr: Vec<SendMut> = v.iter_mut().map(|p| SendMut(p.fill(cin, n).as_mut_ptr())).collect();
                let chunk = cin.div_ceil(4 * threads).max(1);
                (0..cin.div_ceil(chunk)).into_par_iter().with_max_len(1).for_each(|c| {
                    let mut scratch = TransformScratch::new(t, tw);
                    for ci in c * chunk..((c + 1) * chunk).min(cin) {
                        for r in r0..r1 {
                            let (bi, ty) = (r / th, r % th);
                            let x = inp.image(bi);
                            let plane = &x[ci * inp.h * inp.w..(ci + 1) * inp.h * inp.w];
                            input_tiles(self.tile, &geo, plane, inp.shift, ty, &mut scratch);
                            // column of tile tx: (r - r0) * tw + tx
                            for (xi, vp) in vptr.iter().enumerate() {
                                let src = &scratch.v[xi * tw..(xi + 1) * tw];
                                // runs of columns inside one NR strip are contiguous
                                let mut tx = 0;
                                while tx < tw {
                                    let col = (r - r0) * tw + tx;
                                    let len = (NR - col % NR).min(tw - tx);
                                    // SAFETY: (ci, col..col+len) is inside V_ξ's (cin, n)
                                    // packed buffer, written by this task alone.
                                    unsafe { std::ptr::copy_nonoverlapping(src.as_ptr().add(tx), vp.ptr().add((col / NR * cin + ci) * NR + col % NR), len) };
                                    tx += len;
                                }
                            }
                        }
                        // zero the padding columns of the last strip (read by the kernel)
                        for vp in &vptr {
                            for col in n..strips * NR {
                                // SAFETY: as above, inside the last strip of row ci.
                                unsafe { *vp.ptr().add(((strips - 1) * cin + ci) * NR + col % NR) = 0.0 };
                            }
                        }
                    }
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
                    let mut scratch = TransformScratch::new(t, tw);
                    for co in c * chunk..((c + 1) * chunk).min(cout) {
                        let bo = bias.map_or(0.0, |bv| bv[co]);
                        for r in r0..r1 {
                            let (bi, ty) = (r / th, r % th);
                            let first = co * n + (r - r0) * tw;
                            output_tiles(self.tile, &geo, mview, cout * n, first, &mut scratch);
                            // SAFETY: plane (bi, co) of `out`, written by this task alone.
                            let plane = unsafe { std::slice::from_raw_parts_mut(out_ptr.ptr().add((bi * cout + co) * ho * wo), ho * wo) };
                            store_tiles(&geo, ty, &scratch.o, bo, act, plane);
                        }
                    }
                });
                r0 = r1;
            }
        });
    }
}

/// Geometry of one conv call.
struct Geo {
    m: usize,
    t: usize,
    h: usize,
    w: usize,
    ho: usize,
    wo: usize,
    tw: usize,
    pad: [usize; 2],
}

/// Per-task work rows, tw lanes each.
struct TransformScratch {
    /// t padded input rows of tw*m + 2 (input transform)
    rows: Vec<f32>,
    /// t x t rows: gathered d[i][j] (input) / M rows after the first pass (output)
    a: Vec<f32>,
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
        Self { rows: vec![0.0; t * (tw * m + 2)], a: vec![0.0; t * t * tw], b: vec![0.0; t * t * tw], v: vec![0.0; t * t * tw], o: vec![0.0; m * m * tw] }
    }
}

/// V[ξy*t + ξx][tx] of tile row `ty` of one channel plane (h x w) into `s.v`.
fn input_tiles(tile: WinogradTile, g: &Geo, plane: &[f32], shift: f32, ty: usize, s: &mut TransformScratch) {
    let (m, t, tw) = (g.m, g.t, g.tw);
    let wp = tw * m + 2;
    // padded input rows iy = ty*m + i - pad_h, columns u = ix + pad_w
    for i in 0..t {
        let row = &mut s.rows[i * wp..(i + 1) * wp];
        let iy = (ty * m + i) as isize - g.pad[0] as isize;
        row.fill(0.0);
        if iy >= 0 && (iy as usize) < g.h {
            let src = &plane[iy as usize * g.w..(iy as usize + 1) * g.w];
            // u in [pad_w, pad_w + w) holds pixel u - pad_w
            let u0 = g.pad[1].min(wp);
            let u1 = (g.pad[1] + g.w).min(wp);
            for (d, &v) in row[u0..u1].iter_mut().zip(src) {
                *d = v + shift;
            }
        }
    }
    // d[i][j][tx] = row_i[tx*m + j]
    for i in 0..t {
        let row = &s.rows[i * wp..(i + 1) * wp];
        for j in 0..t {
            let d = &mut s.a[(i * t + j) * tw..(i * t + j + 1) * tw];
            for (tx, v) in d.iter_mut().enumerate() {
                *v = row[tx * m + j];
            }
        }
    }
    // rows: b[i][ξx] = B^T over j of d[i][j]; columns: v[ξy][ξx] = B^T over i of b[i][ξx]
    for i in 0..t {
        bt(tile, &s.a[i * t * tw..], tw, &mut s.b[i * t * tw..], tw, tw);
    }
    for xx in 0..t {
        bt(tile, &s.b[xx * tw..], t * tw, &mut s.v[xx * tw..], t * tw, tw);
    }
}

/// O[a][b][tx] of one tile row from M: element (ξ, lane tx) at `mb[ξ * xi_stride + first + tx]`.
fn output_tiles(tile: WinogradTile, g: &Geo, mb: &[f32], xi_stride: usize, first: usize, s: &mut TransformScratch) {
    let (m, t, tw) = (g.m, g.t, g.tw);
    // columns: b[a][ξx] = A^T over ξy of M[ξy][ξx]  (rows ξy are t * xi_stride apart)
    for xx in 0..t {
        at(tile, &mb[xx * xi_stride + first..], t * xi_stride, &mut s.b[xx * tw..], t * tw, tw);
    }
    // rows: o[a][b'] = A^T over ξx of b[a][ξx]
    for a in 0..m {
        at(tile, &s.b[a * t * tw..], tw, &mut s.o[a * m * tw..], tw, tw);
    }
}

/// Writes tile row `ty` (o[a][b][tx]: pixel (ty*m + a, tx*m + b)) + bias, activated, into
/// one output plane, clipped at the bottom and right edges.
fn store_tiles(g: &Geo, ty: usize, o: &[f32], bias: f32, act: Activation, plane: &mut [f32]) {
    let (m, tw) = (g.m, g.tw);
    for a in 0..m {
        let oy = ty * m + a;
        if oy >= g.ho {
            break;
        }
        let row = &mut plane[oy * g.wo..(oy + 1) * g.wo];
        for b in 0..m {
            let src = &o[(a * m + b) * tw..(a * m + b + 1) * tw];
            for (tx, &v) in src.iter().enumerate() {
                let ox = tx * m + b;
                if ox < g.wo {
                    row[ox] = act.apply(v + bias);
                }
            }
        }
    }
}

/// The t rows of `s` (`ss` apart, `l` lanes each) through B^T into t rows of `d` (`ds` apart).
#[inline]
fn bt(tile: WinogradTile, s: &[f32], ss: usize, d: &mut [f32], ds: usize, l: usize) {
    let r = |i: usize| &s[i * ss..i * ss + l];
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

/// The t rows of `s` (`ss` apart) through A^T into m rows of `d` (`ds` apart).
#[inline]
fn at(tile: WinogradTile, s: &[f32], ss: usize, d: &mut [f32], ds: usize, l: usize) {
    let r = |i: usize| &s[i * ss..i * ss + l];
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

    /// f64 direct 3x3 stride-1 conv (cross-correlation, as torch) with zero padding.
    #[allow(clippy::too_many_arguments)]
    fn naive(x: &[f32], wt: &[f32], bias: &[f32], b: usize, cin: usize, cout: usize, h: usize, w: usize, p: usize, shift: f32) -> (Vec<f64>, Vec<f64>, usize, usize) {
        let (ho, wo) = (h + 2 * p - 2, w + 2 * p - 2);
        let mut y = vec![0.0f64; b * cout * ho * wo];
        let mut mag = vec![0.0f64; b * cout * ho * wo];
        for n in 0..b {
            for o in 0..cout {
                for oy in 0..ho {
                    for ox in 0..wo {
                        let (mut acc, mut am) = (bias[o] as f64, (bias[o] as f64).abs());
                        for c in 0..cin {
                            for i in 0..3 {
                                for j in 0..3 {
                                    let (iy, ix) = ((oy + i) as isize - p as isize, (ox + j) as isize - p as isize);
                                    if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w {
                                        let xv = (x[((n * cin + c) * h + iy as usize) * w + ix as usize] + shift) as f64;
                                        let t = xv * wt[((o * cin + c) * 3 + i) * 3 + j] as f64;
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
        if !gemm::enabled() {
            eprintln!("SKIP winograd matches_direct_conv: no AVX-512 (the Winograd path needs the AVX-512 backend)");
            return;
        }
        let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap();
        for tile in [WinogradTile::F2, WinogradTile::F4] {
            for &(b, cin, cout, h, w, p) in &[(1, 3, 5, 5, 7, 1), (2, 17, 33, 9, 13, 1), (1, 8, 4, 3, 3, 1), (3, 5, 6, 11, 10, 0), (1, 4, 3, 6, 40, 2), (2, 40, 70, 16, 32, 1)] {
                let x = pseudo(b * cin * h * w, 1);
                let wt = pseudo(cout * cin * 9, 2);
                let bias = pseudo(cout, 3);
                let shift = if cin == 3 { -0.5 } else { 0.0 };
                let (want, mag, ho, wo) = naive(&x, &wt, &bias, b, cin, cout, h, w, p, shift);
                let ww = WinogradWeight::new(&wt, cout, cin, tile);
                let inp = ConvInput { data: &x, offsets: None, b, c: cin, h, w, shift };
                let mut out = Vec::new();
                pool.install(|| ww.forward(&inp, [p, p], ho, wo, Some(&bias), Activation::Identity, &mut out));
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

    /// A tile's result does not depend on the batch or the block it is computed in.
    #[test]
    fn single_image_equals_its_batch() {
        if !gemm::enabled() {
            eprintln!("SKIP winograd single_image_equals_its_batch: no AVX-512");
            return;
        }
        let (b, cin, cout, h, w) = (3, 24, 40, 18, 36);
        let x = pseudo(b * cin * h * w, 4);
        let wt = pseudo(cout * cin * 9, 5);
        let ww = WinogradWeight::new(&wt, cout, cin, WinogradTile::F2);
        let mut all = Vec::new();
        ww.forward(&ConvInput { data: &x, offsets: None, b, c: cin, h, w, shift: 0.0 }, [1, 1], h, w, None, Activation::LeakyRelu(0.1), &mut all);
        for i in 0..b {
            let mut one = Vec::new();
            let off = [i * cin * h * w];
            ww.forward(&ConvInput { data: &x, offsets: Some(&off), b: 1, c: cin, h, w, shift: 0.0 }, [1, 1], h, w, None, Activation::LeakyRelu(0.1), &mut one);
            assert_eq!(one[..], all[i * cout * h * w..(i + 1) * cout * h * w], "image {i}");
        }
    }
}
