//! Winograd F(2x2, 3x3) for the fp32 path's 3x3 stride-1 convolutions (Lavin & Gray, 2016).
//!
//! Why: on a CPU without an 8-bit dot product, fp32 im2col already runs tract-linalg's FMA kernel
//! near the core's sgemm rate, so only fewer multiplies can make fp32 faster. Each 2x2 output tile
//! comes from a 4x4 input patch: the patch transformed (V = Bt d B), 16 matrix products of the
//! transformed weights (U = G g Gt, per output channel and input channel) with V over the input
//! channels, then the inverse transform (Y = At M A). That is 16 multiplies per input channel for
//! 4 outputs instead of 36: 2.25x fewer, at the cost of the transforms and of rounding in a
//! different order (on the untrained networks, control 1.2e-7 and waypoints 9e-8 m from tract's
//! own convolutions; parity.rs holds it to onnxruntime).
//!
//! The 16 products run on the fp32 path's tract-linalg kernel, the transformed weights packed
//! once at load with its A packer, the transformed input written straight into its B panels, in
//! chunks of tiles that stay in cache. Every output is one dot product per transformed position
//! over the input channels in a fixed order, then a fixed inverse transform: results are
//! bit-identical for any thread count and chunking.

use std::sync::{Arc, Mutex};

use super::activation::Elu;
use super::kernel::PanelView;
use super::packing::{b_panel_bytes, pack_weights, pad_input};
use super::table::{self, KernelChoice};
use super::team::{run_parts, Team};
use super::{Activation, Geometry};

use tract_linalg::mmm::{AsInputValue, FusedSpec, MMMInputValue, MatMatMul, PackedExoticFact, ScratchSpace};
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;

/// Transformed input and products per chunk and thread: about half of a Zen 3 core's L2.
const CHUNK_BYTES: usize = 256 * 1024;

/// Transformed weights up to this size are taken to stay in L2 from one chunk to the next.
const L2_WEIGHT_BYTES: usize = 1024 * 1024;

/// Fewest output tiles for which the lowering pays: its weights are 16/9 of the direct ones and
/// each is used once per tile, so on a small output (ResNet's last stage: 15 tiles of 512x512
/// channels, 17 MB of transformed weights) the run streams weights from memory instead of
/// multiplying.
const MIN_TILES: usize = 40;

/// Whether a convolution of this shape can be lowered so.
fn fits(g: &Geometry) -> bool {
    g.kh == 3 && g.kw == 3 && g.stride == 1
}

/// Whether the lowering pays for a convolution of this shape.
pub(super) fn pays(g: &Geometry) -> bool {
    let (ho, wo) = g.out_hw();
    fits(g) && ho.div_ceil(2) * wo.div_ceil(2) >= MIN_TILES
}

/// The padded input's plane for `tiles` (rows, columns): (rows, columns), every tile's 4x4 patch
/// inside it. Rows and columns past the input's own padding stay zero; they feed only outputs
/// past the edge, which are dropped.
fn padded_dims(tiles: (usize, usize)) -> (usize, usize) {
    (2 * tiles.0 + 2, 2 * tiles.1 + 2)
}

/// G g Gt for one 3x3 kernel, in f64 then rounded once: the 16 transformed weights.
fn transform_weights(g: &[f32]) -> [f32; 16] {
    let g = |i: usize, j: usize| g[i * 3 + j] as f64;
    // G = [1 0 0; .5 .5 .5; .5 -.5 .5; 0 0 1]: rows of G g first, then (G g) Gt.
    let mut gg = [[0f64; 3]; 4];
    for j in 0..3 {
        gg[0][j] = g(0, j);
        gg[1][j] = 0.5 * (g(0, j) + g(1, j) + g(2, j));
        gg[2][j] = 0.5 * (g(0, j) - g(1, j) + g(2, j));
        gg[3][j] = g(2, j);
    }
    let mut u = [0f32; 16];
    for (i, r) in gg.iter().enumerate() {
        u[i * 4] = r[0] as f32;
        u[i * 4 + 1] = (0.5 * (r[0] + r[1] + r[2])) as f32;
        u[i * 4 + 2] = (0.5 * (r[0] - r[1] + r[2])) as f32;
        u[i * 4 + 3] = r[2] as f32;
    }
    u
}

/// One transformed position's weights, packed for the kernel.
struct PackedU {
    _owner: Box<dyn MMMInputValue>, // owns the panels `base` points into
    base: usize,
    panel_bytes: usize,
    fact: PackedExoticFact,
}

/// Per-thread buffers of a chunk: the transformed input as B panels, 16 positions, the
/// products [16 * cout, chunk tiles], and one tile row's work rows.
struct ChunkBuffers {
    v: Blob,
    m: Tensor,
    /// 4 rows of 2 tw + 2 (Bt d over a tile row's patch rows), then 16 of tw (one value per tile
    /// and transformed position), then 2 tw (an output row).
    rows: Vec<f32>,
}

/// One 3x3 stride-1 convolution lowered to Winograd F(2x2, 3x3) on an fp32 kernel.
pub struct Winograd {
    pub(super) cin: usize,
    pub(super) cout: usize,
    pub(super) g: Geometry,
    pub(super) activation: Activation,
    /// The ELU pass, where `activation` is ELU.
    elu: Option<Elu>,
    pub(super) choice: KernelChoice,
    mmm: Box<dyn MatMatMul>,
    u: Vec<PackedU>,
    b_fact: PackedExoticFact,
    b_panel_bytes: usize,
    bias: Vec<f32>,
    team: Option<Arc<Team>>,
    scratch: Vec<Mutex<Box<dyn ScratchSpace>>>,
    /// Tiles over the output: (rows, columns).
    tiles: (usize, usize),
    /// Tile rows per chunk.
    chunk_rows: usize,
    /// The input padded to the tiles' 4x4 patches: [cin, 2 * rows + 2, 2 * columns + 2].
    padded: Mutex<Vec<f32>>,
    buffers: Vec<Mutex<ChunkBuffers>>,
}

// SAFETY: the raw addresses point into the packed weights, owned and never mutated after load;
// the mutable buffers are behind mutexes.
unsafe impl Sync for Winograd {}
unsafe impl Send for Winograd {}

impl Winograd {
    /// `w`: [cout, cin, 3, 3]; `choice`: an fp32 kernel of tract-linalg with f32 B panels.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn new(
        choice: KernelChoice,
        w: &[f32],
        bias: &[f32],
        cin: usize,
        cout: usize,
        g: Geometry,
        activation: Activation,
        team: Option<Arc<Team>>,
    ) -> TractResult<Self> {
        ensure!(fits(&g), "Winograd F(2x2, 3x3) takes 3x3 stride-1 convolutions");
        ensure!(w.len() == cout * cin * 9, "conv weights: {} values for {cout}x{cin}x3x3", w.len());
        let mmm = table::kernel(choice.name).context("kernel table names a kernel tract-linalg lacks")?;
        let (a_fmt, b_fmt) = &mmm.packings()[choice.packing];
        // U[xi] as [cout, cin] matrices, xi = 4 i + j of the 4x4 transformed kernel.
        let mut us = vec![0f32; 16 * cout * cin];
        for (oc, kernel) in w.chunks_exact(9).enumerate() {
            for (xi, u) in transform_weights(kernel).into_iter().enumerate() {
                us[xi * cout * cin + oc] = u;
            }
        }
        let u = us
            .chunks_exact(cout * cin)
            .map(|m| {
                let t = tensor1(m).into_shape(&[cout, cin])?;
                let (owner, base, panel_bytes, fact) = pack_weights(&**a_fmt, &t)?;
                Ok(PackedU { _owner: owner, base, panel_bytes, fact })
            })
            .collect::<TractResult<Vec<_>>>()?;
        let nr = mmm.nr();
        let b_panel_bytes = b_panel_bytes(&choice, nr, Some(&**b_fmt), cin)?;
        let b_fact = PackedExoticFact { format: b_fmt.clone(), mn: 0.to_dim(), k: cin };
        let (ho, wo) = g.out_hw();
        let tiles = (ho.div_ceil(2), wo.div_ceil(2));
        let parts = team.as_ref().map_or(1, |t| t.size());
        let row_bytes = 16 * tiles.1 * (cin + cout) * 4;
        // Chunks of about CHUNK_BYTES while the transformed weights stay in L2 across chunks;
        // where they do not (from 1 MB: ResNet's third stage and beyond), every chunk would read
        // them again from L3, and each part takes its tiles in one chunk.
        let rows_per_part = tiles.0.div_ceil(parts);
        let weight_bytes = 16 * cin * cout * 4;
        let chunk_rows = if weight_bytes > L2_WEIGHT_BYTES {
            rows_per_part
        } else {
            (CHUNK_BYTES / row_bytes).clamp(1, rows_per_part)
        };
        let chunk_tiles = chunk_rows * tiles.1;
        let scratch = (0..parts).map(|_| Mutex::new(unsafe { mmm.allocate_scratch_space() })).collect();
        let buffers = (0..parts)
            .map(|_| {
                // Zeros: the columns of a last panel past the tiles are multiplied too.
                let mut v = unsafe { Blob::new_for_size_and_align(16 * chunk_tiles.div_ceil(nr) * b_panel_bytes, 64) };
                v.fill(0);
                Ok(Mutex::new(ChunkBuffers {
                    v,
                    m: Tensor::zero::<f32>(&[16 * cout, chunk_tiles])?,
                    rows: vec![0.0; 4 * (2 * tiles.1 + 2) + 18 * tiles.1],
                }))
            })
            .collect::<TractResult<Vec<_>>>()?;
        let elu = Elu::for_activation(activation)?;
        Ok(Winograd {
            cin,
            cout,
            g,
            activation,
            elu,
            choice,
            mmm,
            u,
            b_fact,
            b_panel_bytes,
            bias: bias.to_vec(),
            team,
            scratch,
            tiles,
            chunk_rows,
            padded: Mutex::new(vec![0.0; cin * padded_dims(tiles).0 * padded_dims(tiles).1]),
            buffers,
        })
    }

    /// `input`: [1, cin, h, w]. Returns [1, cout, ho, wo].
    pub(super) fn run(&self, input: &[f32]) -> TractResult<Tensor> {
        let g = self.g;
        g.check_input(input, self.cin)?;
        let (ho, wo) = g.out_hw();
        let mut padded = self.padded.lock().unwrap_or_else(|p| p.into_inner());
        let (_, wq) = padded_dims(self.tiles);
        pad_input(input, &mut padded, self.cin, &g, padded_dims(self.tiles));
        let padded: &[f32] = &padded;
        let th = self.tiles.0;
        let parts = self.team.as_ref().map_or(1, |t| t.size()).min(th).max(1);
        let out = unsafe { Tensor::uninitialized::<f32>(&[self.cout, ho * wo])? };
        let out_base = unsafe { out.as_ptr_unchecked::<f32>() as usize };
        let work = |ti: usize| -> TractResult<()> {
            let (r0, r1) = (th * ti / parts, th * (ti + 1) / parts);
            let mut buffers = self.buffers[ti].lock().unwrap_or_else(|p| p.into_inner());
            let mut scratch = self.scratch[ti].lock().unwrap_or_else(|p| p.into_inner());
            let mut ty0 = r0;
            while ty0 < r1 {
                let ty1 = (ty0 + self.chunk_rows).min(r1);
                // SAFETY: each part writes the output rows of its own tiles only.
                unsafe { self.chunk(padded, wq, ty0, ty1, &mut buffers, &mut **scratch, out_base as *mut f32)? };
                ty0 = ty1;
            }
            Ok(())
        };
        run_parts(self.team.as_deref(), parts, &work)?;
        out.into_shape(&g.out_shape(self.cout))
    }

    /// Tile rows [ty0, ty1): transform, 16 products, inverse transform into `out` ([cout, ho * wo]).
    ///
    /// # Safety
    /// `out` has cout * ho * wo values; no other thread writes these tiles' outputs.
    #[allow(clippy::too_many_arguments)]
    unsafe fn chunk(
        &self,
        padded: &[f32],
        wq: usize,
        ty0: usize,
        ty1: usize,
        buffers: &mut ChunkBuffers,
        scratch: &mut dyn ScratchSpace,
        out: *mut f32,
    ) -> TractResult<()> {
        let (nr, cin, cout) = (self.mmm.nr(), self.cin, self.cout);
        let (ho, wo) = self.g.out_hw();
        let tw = self.tiles.1;
        let nt = (ty1 - ty0) * tw;
        let panels = nt.div_ceil(nr);
        let (hq, _) = padded_dims(self.tiles);
        let ChunkBuffers { v, m, rows } = buffers;
        let (patch, rest) = rows.split_at_mut(4 * (2 * tw + 2));
        let (vals, line) = rest.split_at_mut(16 * tw);
        // The transformed input: position xi's panel p at v + (xi * panels + p) * b_panel_bytes,
        // each [cin][nr] f32.
        let v = v.as_mut_ptr() as *mut f32;
        let panel_floats = self.b_panel_bytes / 4;
        for c in 0..cin {
            let plane = &padded[c * hq * wq..][..hq * wq];
            for ty in ty0..ty1 {
                // Bt d B for every patch of the tile row at once: t = Bt d over the patch rows,
                // then the columns' part of each row of t.
                let d = |r: usize| &plane[(2 * ty + r) * wq..][..2 * tw + 2];
                input_rows(d(0), d(1), d(2), d(3), patch, vals, tw);
                // Into the B panels: tile i of the chunk is column i % nr of panel i / nr, so the
                // tile row goes in runs of up to nr consecutive columns.
                let (mut i, mut k) = ((ty - ty0) * tw, 0);
                while k < tw {
                    let (p, lane) = (i / nr, i % nr);
                    let run = (nr - lane).min(tw - k);
                    for xi in 0..16 {
                        let src = vals.as_ptr().add(xi * tw + k);
                        let dst = v.add((xi * panels + p) * panel_floats + c * nr + lane);
                        copy_run(src, dst, run, nr);
                    }
                    (i, k) = (i + run, k + run);
                }
            }
        }
        // The 16 products M[xi] = U[xi] V[xi], [cout, nt] each, in rows xi * cout.. of `m`.
        let ldm = m.shape()[1];
        for (xi, u) in self.u.iter().enumerate() {
            let a = PanelView { base: u.base, panel_bytes: u.panel_bytes, mn: cout, fact: u.fact.clone() };
            let b = PanelView {
                base: v as usize + xi * panels * self.b_panel_bytes,
                panel_bytes: self.b_panel_bytes,
                mn: nt,
                fact: self.b_fact.clone(),
            };
            let c = TensorView::offsetting_unchecked(m, &[xi * cout, 0]);
            let store = self.mmm.c_from_data_and_strides(4, ldm as isize, 1).wrap(&c);
            let ops = [
                FusedSpec::AddMatMul {
                    a: AsInputValue::Borrowed(&a),
                    b: AsInputValue::Borrowed(&b),
                    packing: self.choice.packing,
                },
                FusedSpec::Store(store),
            ];
            self.mmm.run_with_scratch_space(cout, nt, scratch, &ops)?;
        }
        // At M A (At = [1 1 1 0; 0 1 -1 -1]) per tile row, with bias and activation, into the output.
        let relu = self.activation == Activation::Relu;
        let m = m.as_slice_unchecked::<f32>();
        for (o, &bias) in self.bias.iter().enumerate() {
            let plane = out.add(o * ho * wo);
            for ty in ty0..ty1 {
                let i0 = (ty - ty0) * tw;
                let mr: [&[f32]; 16] = std::array::from_fn(|xi| &m[(xi * cout + o) * ldm + i0..][..tw]);
                for dy in 0..2 {
                    let y = 2 * ty + dy;
                    if y >= ho {
                        break;
                    }
                    let line = &mut line[..2 * tw];
                    match (dy, relu) {
                        (0, false) => output_row::<false, false>(&mr, bias, line),
                        (0, true) => output_row::<false, true>(&mr, bias, line),
                        (_, false) => output_row::<true, false>(&mr, bias, line),
                        (_, true) => output_row::<true, true>(&mr, bias, line),
                    }
                    if let Some(elu) = &self.elu {
                        elu.run(line.as_mut_ptr(), wo)?;
                    }
                    std::ptr::copy_nonoverlapping(line.as_ptr(), plane.add(y * wo), wo);
                }
            }
        }
        Ok(())
    }
}

/// Copies `run` (<= nr) floats: a whole panel row of the FMA kernel (6 columns) as one
/// fixed-size move (a variable-length copy is a call to memmove, a tenth of the encoder's time).
#[inline(always)]
unsafe fn copy_run(src: *const f32, dst: *mut f32, run: usize, nr: usize) {
    if run == 6 && nr == 6 {
        *(dst as *mut [f32; 6]) = *(src as *const [f32; 6]);
    } else {
        for q in 0..run {
            *dst.add(q) = *src.add(q);
        }
    }
}

/// Bt d B of the tile row's patches (rows `d0..d3` of the padded input, 2 tw + 2 wide): into
/// `vals`, 16 rows of tw, row xi = 4 i + j holding position (i, j) of every tile. `t`: 4 rows of
/// 2 tw + 2, work space. (Bt = [1 0 -1 0; 0 1 1 0; 0 -1 1 0; 0 1 0 -1].) Plain loops over
/// equal slices, which the compiler vectorises.
fn input_rows(d0: &[f32], d1: &[f32], d2: &[f32], d3: &[f32], t: &mut [f32], vals: &mut [f32], tw: usize) {
    let w = 2 * tw + 2;
    let (t0, rest) = t.split_at_mut(w);
    let (t1, rest) = rest.split_at_mut(w);
    let (t2, t3) = rest.split_at_mut(w);
    let (d0, d1, d2, d3, t3) = (&d0[..w], &d1[..w], &d2[..w], &d3[..w], &mut t3[..w]);
    for x in 0..w {
        t0[x] = d0[x] - d2[x];
        t1[x] = d1[x] + d2[x];
        t2[x] = d2[x] - d1[x];
        t3[x] = d1[x] - d3[x];
    }
    for (r, t) in [&*t0, &*t1, &*t2, &*t3].into_iter().enumerate() {
        let (v0, rest) = vals[4 * r * tw..].split_at_mut(tw);
        let (v1, rest) = rest.split_at_mut(tw);
        let (v2, rest) = rest.split_at_mut(tw);
        let v3 = &mut rest[..tw];
        #[cfg(target_arch = "x86_64")]
        let done = if crate::inference::isa::avx2() {
            // SAFETY: the CPU has AVX2; t holds 2 tw + 2 values, each v tw.
            unsafe { super::avx2::winograd_columns(t, [&mut *v0, &mut *v1, &mut *v2, &mut *v3]) }
        } else {
            0
        };
        #[cfg(not(target_arch = "x86_64"))]
        let done = 0;
        for tx in done..tw {
            let (a, b, c, d) = (t[2 * tx], t[2 * tx + 1], t[2 * tx + 2], t[2 * tx + 3]);
            v0[tx] = a - c;
            v1[tx] = b + c;
            v2[tx] = c - b;
            v3[tx] = b - d;
        }
    }
}

/// One output row of the tile row: At M A plus bias (At = [1 1 1 0; 0 1 -1 -1]), the first or
/// (`SECOND`) the second row of each tile, into `line` (2 tw: the tiles' two columns each).
/// `m[xi]`: position xi's products, tw tiles.
#[inline(always)]
fn output_row<const SECOND: bool, const RELU: bool>(m: &[&[f32]; 16], bias: f32, line: &mut [f32]) {
    let tw = line.len() / 2;
    let (a, b, c) = if SECOND { (4, 8, 12) } else { (0, 4, 8) };
    let r = |i: usize| &m[i][..tw];
    let (a0, a1, a2, a3) = (r(a), r(a + 1), r(a + 2), r(a + 3));
    let (b0, b1, b2, b3) = (r(b), r(b + 1), r(b + 2), r(b + 3));
    let (c0, c1, c2, c3) = (r(c), r(c + 1), r(c + 2), r(c + 3));
    #[cfg(target_arch = "x86_64")]
    let done = if crate::inference::isa::avx2() {
        // SAFETY: the CPU has AVX2; every row holds tw values, line 2 tw.
        unsafe {
            super::avx2::winograd_output::<SECOND, RELU>([a0, a1, a2, a3, b0, b1, b2, b3, c0, c1, c2, c3], bias, line)
        }
    } else {
        0
    };
    #[cfg(not(target_arch = "x86_64"))]
    let done = 0;
    for (tx, out) in line.chunks_exact_mut(2).enumerate().skip(done) {
        let s = |a: &[f32], b: &[f32], c: &[f32]| if SECOND { a[tx] - b[tx] - c[tx] } else { a[tx] + b[tx] + c[tx] };
        let (s0, s1, s2, s3) = (s(a0, b0, c0), s(a1, b1, c1), s(a2, b2, c2), s(a3, b3, c3));
        let (y0, y1) = (s0 + s1 + s2 + bias, s1 - s2 - s3 + bias);
        out[0] = if RELU { y0.max(0.0) } else { y0 };
        out[1] = if RELU { y1.max(0.0) } else { y1 };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fastconv::reference::{f32s, reference, values};
    use crate::fastconv::{Activation, ConvPath};

    /// Against the naive convolution: odd and even sizes (partial edge tiles), zero and reflect
    /// padding, no padding, ReLU and ELU, input channels off the kernel's panel width; and
    /// bit-identical results over one and two threads (other chunkings).
    #[test]
    fn matches_the_direct_convolution_and_any_split() {
        let Some(choice) = table::choose(ConvPath::Fp32).filter(|c| c.winograd) else {
            eprintln!(
                "SKIPPED: Winograd: the fp32 kernel here ({:?}) does not take it",
                table::choose(ConvPath::Fp32).map(|c| c.name)
            );
            return;
        };
        let team = Some(Arc::new(Team::new(2).unwrap()));
        use Activation::*;
        for (cin, cout, h, w, pad, reflect, act) in [
            (3, 5, 7, 9, 1, false, Identity),
            (8, 16, 10, 20, 1, false, Relu),
            (5, 7, 6, 6, 1, true, Elu),
            (4, 3, 5, 11, 0, false, Identity),
            (17, 33, 9, 4, 1, false, Relu),
        ] {
            let g = Geometry { h, w, kh: 3, kw: 3, stride: 1, pad, batched: true, reflect };
            let x = values(cin * h * w, 1, 1.0);
            let wt = values(cout * cin * 9, 2, 0.5);
            let b = values(cout, 3, 0.1);
            let want = reference(&x, &wt, &b, cin, cout, &g, act, |_, t| t.iter().map(|(a, b)| a * b).sum());
            let one = Winograd::new(choice, &wt, &b, cin, cout, g, act, None).unwrap();
            let got = one.run(&x).unwrap();
            let got = f32s(&got);
            for (i, (a, e)) in got.iter().zip(&want).enumerate() {
                assert!(
                    (a - e).abs() <= 1e-5 * (cin as f32 * 9.0).sqrt() * e.abs().max(1.0),
                    "{cin}->{cout} {h}x{w} at {i}: {a} vs {e}"
                );
            }
            let two = Winograd::new(choice, &wt, &b, cin, cout, g, act, team.clone()).unwrap();
            for _ in 0..2 {
                let again = two.run(&x).unwrap();
                assert!(
                    f32s(&again).iter().zip(got).all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{cin}->{cout} {h}x{w}: threads"
                );
            }
        }
    }
}
