//! The matrix kernel of each path (tract-linalg's, chosen by name) and one lowered convolution's
//! run: pad, pack B in L2-sized chunks, multiply with bias and activation fused, split over the
//! team.

use std::fmt;
use std::sync::{Arc, Barrier, Mutex};

use super::activation::Elu;
use super::direct::{Direct, Lanes, CHANNEL_LANES};
#[cfg(target_arch = "x86_64")]
use super::maddubs;
use super::packing::{
    b_panel_bytes, k_offsets, pack_panel, pack_panel_i8, pack_weights, pad_input, pad_quantized, padded_k, Im2col,
    QUANTIZED_SLACK,
};
use super::quant::{dequantize_row, quantize_weights};
use super::table::{self, Engine, KernelChoice};
use super::team::{run_parts, Team};
use super::{Activation, ConvPath, Geometry};

use tract_linalg::mmm::{
    AsInputValue, FusedSpec, MMMInputFormat, MMMInputValue, MatMatMul, PackedExoticFact, ScratchSpace,
};
use tract_linalg::BinOp;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;

/// Packed B per chunk and thread: stays in L2 (2 MB per core on the target Xeon) with the weights.
const CHUNK_BYTES: usize = 256 * 1024;

/// A window over packed panels (pointer + panel stride): lets a thread give the kernel panels
/// i0..i1 of A or B without copying, and lets us write B's panels ourselves.
#[derive(Clone, Debug, Hash, PartialEq, Eq)]
pub(super) struct PanelView {
    pub(super) base: usize,
    pub(super) panel_bytes: usize,
    pub(super) mn: usize,
    pub(super) fact: PackedExoticFact,
}

impl fmt::Display for PanelView {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        write!(f, "PanelView({} mn={})", self.fact, self.mn)
    }
}

impl MMMInputValue for PanelView {
    fn format(&self) -> &dyn MMMInputFormat {
        &*self.fact.format
    }
    fn scratch_panel_buffer_layout(&self) -> Option<std::alloc::Layout> {
        None
    }
    fn panel_bytes(&self, i: usize, _: Option<*mut u8>) -> TractResult<*const u8> {
        Ok((self.base + i * self.panel_bytes) as *const u8)
    }
    fn mn(&self) -> usize {
        self.mn
    }
    fn k(&self) -> usize {
        self.fact.k
    }
    fn exotic_fact(&self) -> &dyn ExoticFact {
        &self.fact
    }
    fn extract_at_mn_f16(&self, _: usize, _: &mut [f16]) -> TractResult<()> {
        bail!("PanelView does not unpack")
    }
    fn extract_at_mn_f32(&self, _: usize, _: &mut [f32]) -> TractResult<()> {
        bail!("PanelView does not unpack")
    }
}

/// Per-run buffers, kept between runs (the shapes are fixed at load).
struct Workspace {
    packed_b: Blob,
    padded: Vec<f32>,
    /// int8: the padded input quantised, with the packer's slack.
    quantized: Vec<u8>,
    /// Offset in the padded input of im2col row k's first element.
    k_offsets: Vec<u32>,
}

/// The arithmetic of one lowered convolution.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) enum Precision {
    /// `Fp32` or `Bf16`.
    Float(ConvPath),
    /// Inputs quantised with `act_scale`; weights per output channel.
    Int8 { act_scale: f32 },
}

impl Precision {
    /// The path whose kernel computes it.
    pub(super) fn path(self) -> ConvPath {
        match self {
            Precision::Float(p) => p,
            Precision::Int8 { .. } => ConvPath::Int8,
        }
    }
}

/// The matrix kernel with its packed weights.
enum Matmul {
    /// tract-linalg's, through its fused-op interface.
    Tract {
        mmm: Box<dyn MatMatMul>,
        /// The kernel's scratch space, one per part of the team.
        scratch: Vec<Mutex<Box<dyn ScratchSpace>>>,
        _a_packed: Box<dyn MMMInputValue>, // owns the packed weights that a_base points into
        a_base: usize,
        a_panel_bytes: usize,
        a_fact: PackedExoticFact,
        b_fact: PackedExoticFact,
    },
    /// Ours: i32 sums only (int8).
    #[cfg(target_arch = "x86_64")]
    Maddubs { width: maddubs::Width, a: maddubs::PackedA },
}

impl Matmul {
    fn mr_nr(&self) -> (usize, usize) {
        match self {
            Matmul::Tract { mmm, .. } => (mmm.mr(), mmm.nr()),
            #[cfg(target_arch = "x86_64")]
            Matmul::Maddubs { width, .. } => (maddubs::MR, width.nr()),
        }
    }
}

/// One lowered convolution: packed weights, kernel, geometry, workspace.
pub struct ConvKernel {
    pub(super) cin: usize,
    pub(super) cout: usize,
    pub(super) g: Geometry,
    pub(super) activation: Activation,
    /// The ELU pass, where `activation` is ELU.
    elu: Option<Elu>,
    pub(super) precision: Precision,
    /// int8: per output channel, act_scale * weight_scale (i32 accumulator -> f32).
    dequant: Vec<f32>,
    team: Option<Arc<Team>>,
    pub(super) choice: KernelChoice,
    matmul: Matmul,
    /// int8 on a kernel that reads the quantised input itself (where it pays): its layout.
    pub(super) direct: Option<Direct>,
    b_panel_bytes: usize,
    bias: Tensor,
    zero: Tensor,
    work: Mutex<Workspace>,
}

// SAFETY: the raw addresses point into the packed weights, owned and never mutated after load;
// the mutable workspace is behind a mutex.
unsafe impl Sync for ConvKernel {}
unsafe impl Send for ConvKernel {}

impl ConvKernel {
    /// One convolution on `choice`'s kernel (the table's, for `precision.path()`).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn new(
        choice: KernelChoice,
        w: &[f32],
        bias: &[f32],
        cin: usize,
        cout: usize,
        g: Geometry,
        activation: Activation,
        precision: Precision,
        team: Option<Arc<Team>>,
    ) -> TractResult<Self> {
        let k = cin * g.kh * g.kw;
        ensure!(w.len() == cout * k, "conv weights: {} values for {cout}x{k}", w.len());
        let (weights, dequant) = match precision {
            Precision::Int8 { act_scale } => {
                let (q, scales) = quantize_weights(w, cout, k);
                (tensor1(&q).into_shape(&[cout, k])?, scales.iter().map(|s| s * act_scale).collect())
            }
            Precision::Float(_) => (tensor1(w).into_shape(&[cout, k])?, vec![]),
        };
        let direct = match choice.engine {
            #[cfg(target_arch = "x86_64")]
            Engine::Maddubs(width) if choice.direct && matches!(precision, Precision::Int8 { .. }) => {
                let vnni = width == maddubs::Width::Vnni512;
                Direct::lanes(&g, cin, cout, width.nr(), width.channel_tile())
                    .map(|lanes| Direct::new(cin, &g, vnni, lanes))
            }
            _ => None,
        };
        let (matmul, b_panel_bytes) = match choice.engine {
            Engine::Tract => {
                let mmm = table::kernel(choice.name).context("kernel table names a kernel tract-linalg lacks")?;
                let (a_fmt, b_fmt) = &mmm.packings()[choice.packing];
                let (a_packed, a_base, a_panel_bytes, a_fact) = pack_weights(&**a_fmt, &weights)?;
                let b_panel_bytes = b_panel_bytes(&choice, mmm.nr(), Some(&**b_fmt), k)?;
                let b_fact = PackedExoticFact { format: b_fmt.clone(), mn: 0.to_dim(), k };
                let parts = team.as_ref().map_or(1, |t| t.size());
                let scratch = (0..parts).map(|_| Mutex::new(unsafe { mmm.allocate_scratch_space() })).collect();
                let matmul = Matmul::Tract { mmm, scratch, _a_packed: a_packed, a_base, a_panel_bytes, a_fact, b_fact };
                (matmul, b_panel_bytes)
            }
            #[cfg(target_arch = "x86_64")]
            Engine::Maddubs(width) => {
                ensure!(matches!(precision, Precision::Int8 { .. }), "the maddubs kernel is int8 only");
                let q = weights.try_as_plain_ram()?.as_slice::<i8>()?;
                // The direct path's K: every channel group's 4 channels at each kernel position.
                let reordered;
                let (q, k) = match &direct {
                    Some(d) => {
                        reordered = d.weights(q, cout, &g);
                        (&reordered[..], d.k())
                    }
                    None => (q, k),
                };
                ensure!(
                    width != maddubs::Width::Vnni512 || k <= maddubs::VNNI_MAX_K,
                    "a convolution with K = {k} (over {}) overflows the int8 VNNI kernel's sums",
                    maddubs::VNNI_MAX_K
                );
                let kp = if direct.is_some() { k } else { padded_k(&choice, k) };
                let height = match &direct {
                    Some(d) if d.lanes == Lanes::Channels => CHANNEL_LANES,
                    _ => maddubs::MR,
                };
                let a = maddubs::PackedA::new(q, cout, k, kp, height);
                (Matmul::Maddubs { width, a }, b_panel_bytes(&choice, width.nr(), None, k)?)
            }
        };
        let (hp, wp) = (g.h + 2 * g.pad, g.w + 2 * g.pad);
        // The im2col rows' offsets (the direct path reads the input at its own).
        let k_offsets = if direct.is_some() { vec![] } else { k_offsets(cin, &g) };
        // The padded input of the float paths, or the padded and quantised one of int8.
        let (padded, quantized) = match (precision, &direct) {
            (Precision::Int8 { .. }, Some(d)) => (vec![], d.buffer()),
            (Precision::Int8 { .. }, None) => (vec![], vec![0; cin * hp * wp + QUANTIZED_SLACK]),
            (Precision::Float(_), _) if g.pad > 0 => (vec![0.0; cin * hp * wp], vec![]),
            (Precision::Float(_), _) => (vec![], vec![]),
        };
        let elu = Elu::for_activation(activation)?;
        Ok(ConvKernel {
            cin,
            cout,
            g,
            activation,
            elu,
            precision,
            dequant,
            team,
            choice,
            matmul,
            direct,
            b_panel_bytes,
            bias: tensor1(bias),
            zero: tensor0(0f32),
            work: Mutex::new(Workspace {
                packed_b: unsafe { Blob::new_for_size_and_align(0, 64) },
                padded,
                quantized,
                k_offsets,
            }),
        })
    }

    /// `input`: [1, cin, h, w]. Returns [1, cout, ho, wo]. `residual` ([1, cout, ho, wo], int8
    /// only): added to the output before the activation (a ResNet block's skip connection).
    pub(super) fn run(&self, input: &[f32], residual: Option<&[f32]>) -> TractResult<Tensor> {
        let g = self.g;
        g.check_input(input, self.cin)?;
        let (ho, wo) = g.out_hw();
        let n = ho * wo;
        if let Some(r) = residual {
            ensure!(matches!(self.precision, Precision::Int8 { .. }), "a residual is fused on the int8 path only");
            ensure!(r.len() == self.cout * n, "residual has {} values, expected {}", r.len(), self.cout * n);
        }
        let mut guard = self.work.lock().unwrap_or_else(|p| p.into_inner());
        let Workspace { packed_b, padded, quantized, k_offsets } = &mut *guard;
        if let Some(direct) = &self.direct {
            return self.run_direct(direct, input, residual, quantized);
        }
        let wp = g.w + 2 * g.pad;
        let int8 = matches!(self.precision, Precision::Int8 { .. });
        let src: &[f32] = match self.precision {
            Precision::Int8 { act_scale } => {
                pad_quantized(input, quantized, self.cin, &g, 1.0 / act_scale);
                &[]
            }
            Precision::Float(_) if g.pad == 0 => input,
            Precision::Float(_) => {
                pad_input(input, padded, self.cin, &g, (g.h + 2 * g.pad, wp));
                padded
            }
        };
        let (mr, nr) = self.matmul.mr_nr();
        let parts = self.team.as_ref().map_or(1, |t| t.size());
        let n_panels = n.div_ceil(nr);
        let m_panels = self.cout.div_ceil(mr);
        let t = parts.min(n_panels.max(m_panels)).max(1);
        // Few column panels (the last ResNet stage): split the rows instead, over one shared B.
        let split_m = t > 1 && n_panels < 4 * t && m_panels >= 2 * t;
        let chunk = if split_m { n_panels } else { (CHUNK_BYTES / self.b_panel_bytes).max(1) };
        let per_thread = chunk.min(n_panels) * self.b_panel_bytes;
        let need = if split_m { per_thread } else { per_thread * t };
        if packed_b.len() < need {
            *packed_b = unsafe { Blob::new_for_size_and_align(need, 64) };
        }
        let ws_base = packed_b.as_mut_ptr() as usize;
        let out = unsafe { Tensor::uninitialized::<f32>(&[self.cout, n])? };
        let barrier = Barrier::new(t);
        let k_offsets: &[u32] = k_offsets;
        let matmul = |ti: usize, m0: usize, m1: usize, n0: usize, n1: usize, b_base: usize| -> TractResult<()> {
            // SAFETY: [m0, m1) x [n0, n1) lies inside `out` ([cout, n] row-major), and each thread
            // writes a disjoint block of it.
            unsafe {
                match &self.matmul {
                    Matmul::Tract { mmm, scratch, a_base, a_panel_bytes, a_fact, b_fact, .. } => {
                        let a = PanelView {
                            base: a_base + (m0 / mr) * a_panel_bytes,
                            panel_bytes: *a_panel_bytes,
                            mn: m1 - m0,
                            fact: a_fact.clone(),
                        };
                        let b = PanelView {
                            base: b_base,
                            panel_bytes: self.b_panel_bytes,
                            mn: n1 - n0,
                            fact: b_fact.clone(),
                        };
                        let c = TensorView::offsetting_unchecked(&out, &[m0, n0]);
                        let store = mmm.c_from_data_and_strides(4, n as isize, 1).wrap(&c);
                        let mut ops: TVec<FusedSpec> = tvec![FusedSpec::AddMatMul {
                            a: AsInputValue::Borrowed(&a),
                            b: AsInputValue::Borrowed(&b),
                            packing: self.choice.packing
                        },];
                        // Float: bias and ReLU in the kernel. int8: the kernel stores i32 sums
                        // straight into the f32 output's memory; scale, bias and ReLU follow below,
                        // while the block is hot. ELU follows either, below.
                        if !int8 {
                            ops.push(FusedSpec::BinPerRow(
                                TensorView::offsetting_unchecked(&self.bias, &[m0]),
                                BinOp::Add,
                            ));
                            if self.activation == Activation::Relu {
                                ops.push(FusedSpec::BinScalar(&self.zero, BinOp::Max));
                            }
                        }
                        ops.push(FusedSpec::Store(store));
                        let mut s = scratch[ti].lock().unwrap_or_else(|p| p.into_inner());
                        mmm.run_with_scratch_space(m1 - m0, n1 - n0, &mut **s, &ops)?;
                    }
                    #[cfg(target_arch = "x86_64")]
                    Matmul::Maddubs { width, a } => {
                        let c = (out.as_ptr_unchecked::<f32>() as *mut i32).add(m0 * n + n0);
                        maddubs::matmul(*width, a, m0, m1, b_base as *const u8, self.b_panel_bytes, n1 - n0, c, n);
                    }
                }
                // One pass per row of the block: int8's requantisation, then ELU, each row in cache.
                self.finish_rows(out.as_ptr_unchecked::<f32>() as *mut f32, n, (m0, m1), (n0, n1), residual)?;
            }
            Ok(())
        };
        let floats = Im2col { src, k_offsets, n, wo, wp, stride: g.stride };
        let bytes = Im2col { src: &quantized[..], k_offsets, n, wo, wp, stride: g.stride };
        let pack = |pa: usize, pb: usize, b_base: usize| {
            for pi in pa..pb {
                let dst = (b_base + (pi - pa) * self.b_panel_bytes) as *mut u8;
                // SAFETY: dst has b_panel_bytes for this panel; the offsets were computed for the
                // padded input, which the quantised one mirrors byte for value (plus its slack).
                unsafe {
                    if int8 {
                        pack_panel_i8(&self.choice, nr, &bytes, pi, dst)
                    } else {
                        pack_panel(&self.choice, nr, &floats, pi, dst)
                    }
                }
            }
        };
        let work = |ti: usize| -> TractResult<()> {
            let (p0, p1) = (n_panels * ti / t, n_panels * (ti + 1) / t);
            if split_m {
                // Every part reaches the barrier, even one whose packing panicked (then reported).
                let packed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    pack(p0, p1, ws_base + p0 * self.b_panel_bytes)
                }));
                barrier.wait();
                ensure!(packed.is_ok(), "packing a convolution's input panicked");
                let (q0, q1) = (m_panels * ti / t, m_panels * (ti + 1) / t);
                matmul(ti, q0 * mr, (q1 * mr).min(self.cout), 0, n, ws_base)
            } else {
                let buf = ws_base + ti * per_thread;
                let mut pa = p0;
                while pa < p1 {
                    let pb = (pa + chunk).min(p1);
                    pack(pa, pb, buf);
                    matmul(ti, 0, self.cout, pa * nr, (pb * nr).min(n), buf)?;
                    pa = pb;
                }
                Ok(())
            }
        };
        run_parts(self.team.as_deref(), t, &work)?;
        out.into_shape(&g.out_shape(self.cout))
    }

    /// [`run`](Self::run) on the direct path: the input quantised into its interleaved layout,
    /// then each part's output rows (or, with few rows, its output channels) multiplied from it
    /// in chunks whose i32 block stays in cache for the requantisation.
    fn run_direct(
        &self,
        direct: &Direct,
        input: &[f32],
        residual: Option<&[f32]>,
        quantized: &mut [u8],
    ) -> TractResult<Tensor> {
        let g = self.g;
        let Precision::Int8 { act_scale } = self.precision else { bail!("the direct path is int8 only") };
        let parts = self.team.as_ref().map_or(1, |t| t.size());
        // The quantisation, by channel groups over the team (each part its own planes).
        let (plane, groups) = (direct.plane_bytes(), direct.groups());
        let tq = parts.min(groups).max(1);
        let planes = quantized.as_mut_ptr() as usize;
        run_parts(self.team.as_deref(), tq, &|ti: usize| -> TractResult<()> {
            let (g0, g1) = (groups * ti / tq, groups * (ti + 1) / tq);
            let (scratch, group_bytes) = (planes + direct.scratch_offset(), direct.scratch_group_bytes());
            // SAFETY: the parts' group ranges are disjoint, inside the buffer's `groups` planes
            // and its int8 channel planes.
            let (mine, my_scratch) = unsafe {
                (
                    std::slice::from_raw_parts_mut((planes + g0 * plane) as *mut u8, (g1 - g0) * plane),
                    std::slice::from_raw_parts_mut((scratch + g0 * group_bytes) as *mut u8, (g1 - g0) * group_bytes),
                )
            };
            direct.quantize(input, mine, my_scratch, g0, &g, 1.0 / act_scale);
            Ok(())
        })?;
        // VPMADDUBSW's operands need the activations' sign (VNNI's offset bytes do not).
        #[cfg(target_arch = "x86_64")]
        let signed = matches!(self.matmul, Matmul::Maddubs { width: maddubs::Width::Avx2, .. })
            && unsafe { maddubs::any_negative(quantized.as_ptr(), groups * plane) };
        let (ho, wo) = g.out_hw();
        let (n, pitch) = (ho * wo, direct.pitch);
        let out = unsafe { Tensor::uninitialized::<f32>(&[self.cout, n])? };
        let out_base = unsafe { out.as_ptr_unchecked::<f32>() as usize };
        let x = quantized.as_ptr() as usize;
        // Work is split by output rows; with fewer than 4 a part (ResNet's last stage), by
        // blocks of 16 output channels (32 on channel lanes) instead.
        let block = if direct.lanes == Lanes::Channels { CHANNEL_LANES } else { 16 };
        let blocks = self.cout.div_ceil(block);
        let t = parts.min(ho.max(blocks)).max(1);
        let split_m = t > 1 && ho < 4 * t && blocks >= 2 * t;
        let chunk_rows = (CHUNK_BYTES / (4 * self.cout * wo)).max(1);
        let work = |ti: usize| -> TractResult<()> {
            let (m0, m1, y0, y1) = if split_m {
                (block * (blocks * ti / t), (block * (blocks * (ti + 1) / t)).min(self.cout), 0, ho)
            } else {
                (0, self.cout, ho * ti / t, ho * (ti + 1) / t)
            };
            let mut ya = y0;
            while ya < y1 {
                let yb = (ya + chunk_rows).min(y1);
                // SAFETY: the quantised input holds the slack the tiles read past its end, and
                // each part writes its own rows or channels of `out` only.
                unsafe {
                    #[cfg(target_arch = "x86_64")]
                    match &self.matmul {
                        Matmul::Maddubs { width, a } if direct.lanes == Lanes::Channels => {
                            maddubs::matmul_direct_channels(
                                *width,
                                a,
                                m0,
                                m1,
                                x as *const u8,
                                &direct.k_offsets,
                                signed,
                                (ya * wo, yb * wo),
                                (pitch, wo, g.stride),
                                (out_base as *mut i32).add(m0 * n),
                                n,
                            )
                        }
                        Matmul::Maddubs { width, a } => maddubs::matmul_direct(
                            *width,
                            a,
                            m0,
                            m1,
                            x as *const u8,
                            &direct.k_offsets,
                            signed,
                            (ya * pitch, (yb - 1) * pitch + wo),
                            (pitch, wo),
                            (out_base as *mut i32).add(m0 * n),
                            n,
                        ),
                        Matmul::Tract { .. } => bail!("the direct path runs on our kernels only"),
                    }
                    #[cfg(not(target_arch = "x86_64"))]
                    bail!("no direct kernel on this architecture ({x:x})");
                    self.finish_rows(out_base as *mut f32, n, (m0, m1), (ya * wo, yb * wo), residual)?;
                }
                ya = yb;
            }
            Ok(())
        };
        run_parts(self.team.as_deref(), t, &work)?;
        out.into_shape(&g.out_shape(self.cout))
    }

    /// Rows [m0, m1), columns [n0, n1) of the output at `out` (row stride `n`), just written by
    /// the kernel: int8's requantisation (with the residual, if fused), then ELU, a row at a time.
    ///
    /// # Safety
    /// `out` has those rows and columns, written by this thread, and `residual` the same shape.
    unsafe fn finish_rows(
        &self,
        out: *mut f32,
        n: usize,
        (m0, m1): (usize, usize),
        (n0, n1): (usize, usize),
        residual: Option<&[f32]>,
    ) -> TractResult<()> {
        let int8 = matches!(self.precision, Precision::Int8 { .. });
        if !int8 && self.elu.is_none() {
            return Ok(());
        }
        let bias = self.bias.as_slice_unchecked::<f32>();
        for m in m0..m1 {
            let row = out.add(m * n + n0);
            if int8 {
                dequantize_row(
                    self.choice.simd,
                    row,
                    n1 - n0,
                    self.dequant[m],
                    bias[m],
                    residual.map(|r| r.as_ptr().add(m * n + n0)),
                    self.activation == Activation::Relu,
                );
            }
            if let Some(elu) = &self.elu {
                elu.run(row, n1 - n0)?;
            }
        }
        Ok(())
    }
}
