//! Our lowering of the networks' 2-D convolutions onto tract-linalg's matrix kernels.
//!
//! Why: tract's own lowering leaves its fast kernels idle (single-threaded im2col into a generic
//! packing; its AMX kernels cannot be fed by its im2col). Here, per convolution:
//! - weights [O, I*KH*KW] are packed once at load with the chosen kernel's own A packer;
//! - per run, the input is padded once (zeros, or a mirror of itself where a reflect Pad fed the
//!   convolution: that Pad is absorbed), and im2col is written *directly* into the kernel's
//!   packed-B panel layout, in L2-sized chunks that the kernel consumes at once;
//! - the kernel runs with bias and ReLU fused, storing straight into the output;
//! - work is split by output columns (or rows, when there are few columns) over the network's
//!   worker [`Team`]. Each output element is one kernel dot product over the full K in a fixed
//!   order, whatever the split, so results are bit-identical for any thread count.
//!
//! Precision: `Fp32` uses the AVX-512 f32 kernel (`avx512_mmm_f32_16x12`, the same arithmetic as
//! tract's); `Bf16` rounds weights and im2col values to bf16 (round to nearest even) and
//! accumulates in f32 on AMX (`avx512amx_mmm_f32_16x16`); `Int8` quantises weights per output
//! channel and the input with the export's calibrated per-tensor scale (symmetric, [-127, 127]),
//! accumulates in i32 on AMX (`avx512amx_mmm_i32_16x16`) and turns the i32 block into f32 with
//! scale, bias and ReLU in one pass while it is in cache. tract stays the graph engine and loader:
//! [`lower_convolutions`] is a model transform on its typed graph, and every convolution it cannot
//! take (groups, dilation, asymmetric padding, another CPU) stays tract's.

use std::fmt;
use std::sync::{Arc, Barrier, Mutex};

use crate::team::Team;

use tract_linalg::mmm::{AsInputValue, EagerPackedInput, FusedSpec, MMMInputFormat, MMMInputValue, MatMatMul, MmmDispatch,
                        PackedExoticFact, ScratchSpace};
use tract_linalg::pack::PackedFormat;
use tract_linalg::BinOp;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::cnn::{Conv, KernelFormat, PaddingSpec};
use tract_onnx::tract_core::ops::math::Max;
use tract_onnx::tract_core::ops::nn::DataFormat;

/// Which arithmetic the lowered convolutions use.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ConvPath {
    /// tract's own lowering (the reference).
    #[default]
    Tract,
    /// Ours, f32 AVX-512.
    Fp32,
    /// Ours, bf16 inputs and weights with f32 accumulation on AMX.
    Bf16,
    /// Ours, int8 on AMX: per-output-channel symmetric weights, per-tensor symmetric activations
    /// with the scale calibrated at export (the manifest's int8 table). A convolution without a
    /// calibrated scale runs on bf16 (or fp32 where bf16 is not available).
    Int8,
}

impl ConvPath {
    pub fn from_name(s: &str) -> Option<Self> {
        match s {
            "tract" => Some(ConvPath::Tract),
            "fp32" => Some(ConvPath::Fp32),
            "bf16" => Some(ConvPath::Bf16),
            "int8" => Some(ConvPath::Int8),
            _ => None,
        }
    }

    /// Whether this CPU can run the path (tract's is always available).
    pub fn available(self) -> bool {
        match self {
            ConvPath::Tract => true,
            ConvPath::Fp32 => cpu_has_avx512() && kernel(F32_KERNEL).is_some(),
            ConvPath::Bf16 => cpu_has_avx512() && std::arch::is_x86_feature_detected!("avx512bf16")
                && tract_linalg::x86_64::amx_bf16::has_amx_bf16() && kernel(BF16_KERNEL).is_some(),
            ConvPath::Int8 => cpu_has_avx512() && tract_linalg::x86_64::amx::has_amx_int8() && kernel(INT8_KERNEL).is_some(),
        }
    }

    /// The float path an int8 model uses for its uncalibrated convolutions.
    fn float_fallback() -> Self {
        if ConvPath::Bf16.available() { ConvPath::Bf16 } else { ConvPath::Fp32 }
    }
}

const F32_KERNEL: &str = "avx512_mmm_f32_16x12";
const BF16_KERNEL: &str = "avx512amx_mmm_f32_16x16";
const INT8_KERNEL: &str = "avx512amx_mmm_i32_16x16";
/// Packed B per chunk and thread: stays in L2 (2 MB per core on the target Xeon) with the weights.
const CHUNK_BYTES: usize = 256 * 1024;

fn cpu_has_avx512() -> bool {
    std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512bw")
}

fn kernel(name: &str) -> Option<Box<dyn MatMatMul>> {
    MmmDispatch::native().runnable().iter().find(|k| k.name() == name).cloned()
}

/// Per-tensor activation scales for the int8 path, by ONNX convolution node name: the input of
/// convolution `name` is quantised as round(x / scale), clamped to [-127, 127].
pub type ActivationScales = std::collections::BTreeMap<String, f32>;

/// Replace every convolution of `model` we can lower (NCHW, OIHW constant weights, one group, no
/// dilation, square stride and symmetric padding) with [`FastConv`], fusing a following ReLU.
/// Returns how many were replaced. `Tract`, or a CPU without the kernels, replaces none.
/// `scales` is read by the int8 path only.
pub fn lower_convolutions(model: &mut TypedModel, path: ConvPath, threads: usize, scales: &ActivationScales)
                          -> TractResult<usize> {
    if path == ConvPath::Tract || !path.available() {
        return Ok(0);
    }
    let convs: Vec<usize> = model.nodes().iter().filter(|n| n.op_is::<Conv>()).map(|n| n.id).collect();
    // One team per network: the policy's and the lane's convolutions never wait for each other.
    let team = if threads > 1 { Some(Arc::new(Team::new(threads)?)) } else { None };
    let mut replaced = 0;
    for id in convs {
        let node = model.node(id);
        let conv = node.op_as::<Conv>().unwrap();
        let Some(mut geometry) = geometry(model, node, conv)? else { continue };
        // DepthNet's decoder reflect-pads before each convolution: that pad is ours to write.
        let mut input = node.inputs[0];
        if let Some((pad, source)) = reflect_pad_before(model, node, &geometry)? {
            geometry = Geometry { h: geometry.h - 2 * pad, w: geometry.w - 2 * pad, pad, reflect: true, ..geometry };
            input = source;
        }
        let (Some(w), Some(b)) = (model.outlet_fact(node.inputs[1])?.konst.clone(), model.outlet_fact(node.inputs[2])?.konst.clone())
        else { continue };
        if w.datum_type() != f32::datum_type() || b.datum_type() != f32::datum_type() {
            continue; // tract's to compute
        }
        let (cout, cin) = (conv.output_channels(), conv.input_channels());
        let b = b.try_as_plain_ram()?.as_slice::<f32>()?.to_vec();
        let bias = match b.len() {
            n if n == cout => b,
            1 => vec![b[0]; cout],
            _ => continue,
        };
        // A following ReLU (tract: max with a constant 0) is fused when nothing else reads the conv.
        let relu = relu_after(model, id)?;
        let precision = match path {
            ConvPath::Int8 => match scales.get(&node.name) {
                Some(&s) if s.is_finite() && s > 0.0 => Precision::Int8 { act_scale: s },
                _ => Precision::Float(ConvPath::float_fallback()),
            },
            p => Precision::Float(p),
        };
        let kernel = ConvKernel::new(w.try_as_plain_ram()?.as_slice::<f32>()?, &bias, cin, cout, geometry, relu.is_some(),
                                     precision, team.clone())?;
        let out_node = relu.unwrap_or(id);
        let mut patch = TypedModelPatch::default();
        let x = patch.tap_model(model, input)?;
        let name = format!("{}.ppgeo_conv", model.node(out_node).name);
        let y = patch.wire_node(name, FastConv { kernel: Arc::new(kernel) }, &[x])?[0];
        patch.shunt_outside(model, OutletId::new(out_node, 0), y)?;
        patch.apply(model)?;
        replaced += 1;
    }
    if replaced > 0 {
        *model = std::mem::take(model).into_compact()?;
    }
    Ok(replaced)
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
struct Geometry {
    h: usize,
    w: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    pad: usize,
    /// NCHW with N = 1 (else CHW).
    batched: bool,
    /// The padding mirrors the input (ONNX Pad mode reflect) instead of zeros.
    reflect: bool,
}

impl Geometry {
    fn out_hw(&self) -> (usize, usize) {
        ((self.h + 2 * self.pad - self.kh) / self.stride + 1, (self.w + 2 * self.pad - self.kw) / self.stride + 1)
    }

    fn out_shape(&self, cout: usize) -> TVec<usize> {
        let (ho, wo) = self.out_hw();
        if self.batched { tvec![1, cout, ho, wo] } else { tvec![cout, ho, wo] }
    }
}

fn geometry(model: &TypedModel, node: &TypedNode, conv: &Conv) -> TractResult<Option<Geometry>> {
    let p = &conv.pool_spec;
    let ok = conv.group == 1 && conv.q_params.is_none() && conv.kernel_fmt == KernelFormat::OIHW
        && matches!(p.data_format, DataFormat::NCHW | DataFormat::CHW) && p.kernel_shape.len() == 2
        && p.dilations.as_ref().is_none_or(|d| d.iter().all(|&x| x == 1));
    let fact = model.outlet_fact(node.inputs[0])?;
    let Some(shape) = fact.shape.as_concrete() else { return Ok(None) };
    // Batch 1 only; tract drops the batch axis (CHW) where it can.
    let batched = p.data_format == DataFormat::NCHW;
    let shape: &[usize] = match shape {
        [1, rest @ ..] if batched => rest,
        _ if batched => return Ok(None),
        s => s,
    };
    if !ok || fact.datum_type != f32::datum_type() || shape.len() != 3 || shape[0] != p.input_channels {
        return Ok(None);
    }
    let strides = p.strides.clone().unwrap_or_else(|| tvec![1, 1]);
    let pad = match &p.padding {
        PaddingSpec::Valid => 0,
        PaddingSpec::Explicit(a, b) | PaddingSpec::ExplicitOnnxPool(a, b, false) if a == b && a.len() == 2 && a[0] == a[1] => a[0],
        _ => return Ok(None),
    };
    if strides[0] != strides[1] {
        return Ok(None);
    }
    let g = Geometry { h: shape[1], w: shape[2], kh: p.kernel_shape[0], kw: p.kernel_shape[1], stride: strides[0], pad, batched, reflect: false };
    Ok((g.h + 2 * pad >= g.kh && g.w + 2 * pad >= g.kw).then_some(g))
}

/// For an unpadded convolution fed only by a reflect Pad of its two spatial axes by the same
/// amount p (< the unpadded sizes): (p, the Pad's input).
fn reflect_pad_before(model: &TypedModel, conv: &TypedNode, g: &Geometry) -> TractResult<Option<(usize, OutletId)>> {
    use tract_onnx::tract_core::ops::array::{Pad, PadMode};
    let prev = model.node(conv.inputs[0].node);
    let Some(pad) = prev.op_as::<Pad>() else { return Ok(None) };
    if g.pad != 0 || !matches!(pad.mode, PadMode::Reflect) || prev.outputs[0].successors.len() != 1
        || model.output_outlets()?.contains(&conv.inputs[0]) {
        return Ok(None);
    }
    let spatial = pad.pads.len() - 2;
    let p = pad.pads[spatial].0;
    let ok = pad.pads[..spatial].iter().all(|&x| x == (0, 0)) && pad.pads[spatial..].iter().all(|&x| x == (p, p))
        && p > 0 && g.h > 3 * p && g.w > 3 * p;
    Ok(ok.then_some((p, prev.inputs[0])))
}

/// The ReLU node right after conv `id`, if it is the conv's only consumer.
fn relu_after(model: &TypedModel, id: usize) -> TractResult<Option<usize>> {
    let succ = &model.node(id).outputs[0].successors;
    if succ.len() != 1 || model.output_outlets()?.contains(&OutletId::new(id, 0)) {
        return Ok(None);
    }
    let next = model.node(succ[0].node);
    let is_max = next.op_as::<TypedBinOp>().is_some_and(|b| b.0.is::<Max>());
    if !is_max || next.inputs.len() != 2 {
        return Ok(None);
    }
    let other = next.inputs[1 - succ[0].slot];
    let zero = model.outlet_fact(other)?.konst.as_ref()
        .is_some_and(|k| k.len() == 1 && k.cast_to_scalar::<f32>().is_ok_and(|v| v == 0.0));
    Ok(zero.then_some(next.id))
}

/// A window over packed panels (pointer + panel stride): lets a thread give the kernel panels
/// i0..i1 of A or B without copying, and lets us write B's panels ourselves.
#[derive(Clone, Debug, Hash, PartialEq, Eq)]
struct PanelView {
    base: usize,
    panel_bytes: usize,
    mn: usize,
    fact: PackedExoticFact,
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
    /// Offset in the padded input of im2col row k's first element.
    k_offsets: Vec<u32>,
}

/// The arithmetic of one lowered convolution.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Precision {
    /// `Fp32` or `Bf16`.
    Float(ConvPath),
    /// Inputs quantised with `act_scale`; weights per output channel.
    Int8 { act_scale: f32 },
}

/// One lowered convolution: packed weights, kernel, geometry, workspace.
pub struct ConvKernel {
    cin: usize,
    cout: usize,
    g: Geometry,
    relu: bool,
    precision: Precision,
    /// int8: per output channel, act_scale * weight_scale (i32 accumulator -> f32).
    dequant: Vec<f32>,
    team: Option<Arc<Team>>,
    /// The kernel's scratch space, one per part of the team.
    scratch: Vec<Mutex<Box<dyn ScratchSpace>>>,
    k: usize,
    mmm: Box<dyn MatMatMul>,
    packing: usize,
    _a_packed: Box<dyn MMMInputValue>, // owns the packed weights that a_base points into
    a_base: usize,
    a_panel_bytes: usize,
    a_fact: PackedExoticFact,
    b_fact: PackedExoticFact,
    b_panel_bytes: usize,
    bias: Tensor,
    zero: Tensor,
    work: Mutex<Workspace>,
}

// SAFETY: the raw addresses point into `_a_packed`, owned and never mutated after load; the
// mutable workspace is behind a mutex.
unsafe impl Sync for ConvKernel {}
unsafe impl Send for ConvKernel {}

impl ConvKernel {
    #[allow(clippy::too_many_arguments)]
    fn new(w: &[f32], bias: &[f32], cin: usize, cout: usize, g: Geometry, relu: bool, precision: Precision,
           team: Option<Arc<Team>>) -> TractResult<Self> {
        let k = cin * g.kh * g.kw;
        ensure!(w.len() == cout * k, "conv weights: {} values for {cout}x{k}", w.len());
        let (mmm, packing) = match precision {
            Precision::Float(ConvPath::Fp32) => (kernel(F32_KERNEL).context("no f32 kernel")?, 0),
            Precision::Float(ConvPath::Bf16) => (kernel(BF16_KERNEL).context("no AMX bf16 kernel")?, 1),
            Precision::Int8 { .. } => (kernel(INT8_KERNEL).context("no AMX int8 kernel")?, 1),
            Precision::Float(p) => bail!("{p:?} has no ConvKernel"),
        };
        let (a_fmt, b_fmt) = &mmm.packings()[packing];
        let (weights, dequant) = match precision {
            Precision::Int8 { act_scale } => {
                let (q, scales) = quantize_weights(w, cout, k);
                (tensor1(&q).into_shape(&[cout, k])?, scales.iter().map(|s| s * act_scale).collect())
            }
            Precision::Float(_) => (tensor1(w).into_shape(&[cout, k])?, vec![]),
        };
        let a_packed = a_fmt.prepare_one(&weights, 1, 0)?;
        let eager = a_packed.downcast_ref::<EagerPackedInput>().context("packed weights are not eager")?;
        let (a_base, a_panel_bytes, a_fact) = (eager.packed.as_ptr() as usize, eager.panel_bytes, eager.fact.clone());
        let b_panel_bytes = match precision {
            Precision::Float(ConvPath::Fp32) => {
                let pf = b_fmt.downcast_ref::<PackedFormat>().context("f32 B packing")?;
                ensure!(pf.r == mmm.nr(), "B packing width");
                pf.single_panel_len(k) * 4
            }
            // The AMX kernels read whole K tiles of B (32 deep for bf16, 64 for int8) while their
            // packers pad K only to 2 or 4: pad to the tile with zeros so that the last tile never
            // reads the next panel.
            Precision::Float(_) => k.div_ceil(32) * 32 * mmm.nr() * 2,
            Precision::Int8 { .. } => k.div_ceil(64) * 64 * mmm.nr(),
        };
        let b_fact = PackedExoticFact { format: b_fmt.clone(), mn: 0.to_dim(), k };
        let (hp, wp) = (g.h + 2 * g.pad, g.w + 2 * g.pad);
        let k_offsets = (0..k).map(|i| {
            let (c, r) = (i / (g.kh * g.kw), i % (g.kh * g.kw));
            (c * hp * wp + (r / g.kw) * wp + r % g.kw) as u32
        }).collect();
        let parts = team.as_ref().map_or(1, |t| t.size());
        let scratch = (0..parts).map(|_| Mutex::new(unsafe { mmm.allocate_scratch_space() })).collect();
        let padded = if g.pad > 0 { vec![0.0; cin * hp * wp] } else { vec![] };
        Ok(ConvKernel {
            cin, cout, g, relu, precision, dequant, team, scratch, k, mmm, packing, _a_packed: a_packed, a_base, a_panel_bytes, a_fact, b_fact,
            b_panel_bytes, bias: tensor1(bias), zero: tensor0(0f32),
            work: Mutex::new(Workspace { packed_b: unsafe { Blob::new_for_size_and_align(0, 64) }, padded, k_offsets }),
        })
    }

    /// `input`: [1, cin, h, w]. Returns [1, cout, ho, wo].
    fn run(&self, input: &[f32]) -> TractResult<Tensor> {
        let g = self.g;
        ensure!(input.len() == self.cin * g.h * g.w, "conv input has {} values, expected {}", input.len(), self.cin * g.h * g.w);
        let (ho, wo) = g.out_hw();
        let n = ho * wo;
        let mut guard = self.work.lock().unwrap_or_else(|p| p.into_inner());
        let Workspace { packed_b, padded, k_offsets } = &mut *guard;
        let (hp, wp) = (g.h + 2 * g.pad, g.w + 2 * g.pad);
        let src: &[f32] = if g.pad == 0 {
            input
        } else {
            // A zero border stays zero from allocation; only the interior is rewritten. A reflected
            // border is rewritten too: columns from the row's own interior, then rows from rows.
            let p = g.pad;
            for (c, plane) in padded.chunks_exact_mut(hp * wp).enumerate().take(self.cin) {
                for y in 0..g.h {
                    let row = &mut plane[(y + p) * wp..][..wp];
                    row[p..p + g.w].copy_from_slice(&input[(c * g.h + y) * g.w..][..g.w]);
                    if g.reflect {
                        for j in 0..p {
                            row[p - 1 - j] = row[p + 1 + j];
                            row[p + g.w + j] = row[p + g.w - 2 - j];
                        }
                    }
                }
                if g.reflect {
                    for j in 0..p {
                        plane.copy_within((p + 1 + j) * wp..(p + 2 + j) * wp, (p - 1 - j) * wp);
                        plane.copy_within((p + g.h - 2 - j) * wp..(p + g.h - 1 - j) * wp, (p + g.h + j) * wp);
                    }
                }
            }
            padded
        };
        let (mr, nr) = (self.mmm.mr(), self.mmm.nr());
        let n_panels = n.div_ceil(nr);
        let m_panels = self.cout.div_ceil(mr);
        let t = self.scratch.len().min(n_panels.max(m_panels)).max(1);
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
            let a = PanelView { base: self.a_base + (m0 / mr) * self.a_panel_bytes, panel_bytes: self.a_panel_bytes,
                                mn: m1 - m0, fact: self.a_fact.clone() };
            let b = PanelView { base: b_base, panel_bytes: self.b_panel_bytes, mn: n1 - n0, fact: self.b_fact.clone() };
            let int8 = matches!(self.precision, Precision::Int8 { .. });
            // SAFETY: [m0, m1) x [n0, n1) lies inside `out` ([cout, n] row-major), and each thread
            // writes a disjoint block of it.
            unsafe {
                let c = TensorView::offsetting_unchecked(&out, &[m0, n0]);
                let store = self.mmm.c_from_data_and_strides(4, n as isize, 1).wrap(&c);
                let mut ops: TVec<FusedSpec> = tvec![
                    FusedSpec::AddMatMul { a: AsInputValue::Borrowed(&a), b: AsInputValue::Borrowed(&b), packing: self.packing },
                ];
                // Float: bias and ReLU in the kernel. int8: the kernel stores i32 sums straight into
                // the f32 output's memory; scale, bias and ReLU follow below, while the block is hot.
                if !int8 {
                    ops.push(FusedSpec::BinPerRow(TensorView::offsetting_unchecked(&self.bias, &[m0]), BinOp::Add));
                    if self.relu {
                        ops.push(FusedSpec::BinScalar(&self.zero, BinOp::Max));
                    }
                }
                ops.push(FusedSpec::Store(store));
                let mut s = self.scratch[ti].lock().unwrap_or_else(|p| p.into_inner());
                self.mmm.run_with_scratch_space(m1 - m0, n1 - n0, &mut **s, &ops)?;
                if int8 {
                    let base = out.as_ptr_unchecked::<f32>() as *mut f32;
                    let bias = self.bias.as_slice_unchecked::<f32>();
                    for m in m0..m1 {
                        dequantize_row(base.add(m * n + n0), n1 - n0, self.dequant[m], bias[m], self.relu);
                    }
                }
            }
            Ok(())
        };
        let pack = |pa: usize, pb: usize, b_base: usize| {
            for pi in pa..pb {
                let dst = (b_base + (pi - pa) * self.b_panel_bytes) as *mut u8;
                // SAFETY: dst has b_panel_bytes for this panel; src is the padded input whose
                // offsets k_offsets/columns were computed for.
                unsafe {
                    match self.precision {
                        Precision::Float(ConvPath::Bf16) => pack_panel_bf16(src, k_offsets, self.k, dst, pi, n, wo, wp, g.stride, nr),
                        Precision::Int8 { act_scale } => pack_panel_i8(src, k_offsets, self.k, 1.0 / act_scale, dst, pi, n, wo, wp, g.stride, nr),
                        _ => pack_panel_f32(src, k_offsets, dst, pi, n, wo, wp, g.stride, nr),
                    }
                }
            }
        };
        let work = |ti: usize| -> TractResult<()> {
            let (p0, p1) = (n_panels * ti / t, n_panels * (ti + 1) / t);
            if split_m {
                // Every part reaches the barrier, even one whose packing panicked (then reported).
                let packed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| pack(p0, p1, ws_base + p0 * self.b_panel_bytes)));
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
        match &self.team {
            Some(team) if t > 1 => {
                let failure: Mutex<Option<TractError>> = Mutex::new(None);
                let finished = team.run(t, &|ti| {
                    if let Err(e) = work(ti) {
                        failure.lock().unwrap_or_else(|p| p.into_inner()).get_or_insert(e);
                    }
                });
                if let Some(e) = failure.into_inner().unwrap_or_else(|p| p.into_inner()) {
                    return Err(e);
                }
                ensure!(finished, "a convolution worker panicked");
            }
            _ => work(0)?,
        }
        out.into_shape(&g.out_shape(self.cout))
    }
}

/// Per-column source offsets of panel `pi` (columns past `n` repeat the last one: never stored).
#[inline(always)]
fn column_offsets(pi: usize, n: usize, wo: usize, wp: usize, stride: usize, nr: usize) -> ([i32; 16], bool, u16) {
    let n0 = pi * nr;
    let width = nr.min(n - n0);
    let mut col = [0i32; 16];
    for (j, c) in col.iter_mut().enumerate() {
        let nn = n0 + j.min(width - 1);
        *c = ((nn / wo) * stride * wp + (nn % wo) * stride) as i32;
    }
    let contiguous = width == nr && stride == 1 && n0 / wo == (n0 + nr - 1) / wo;
    (col, contiguous, if nr >= 16 { 0xFFFF } else { ((1u32 << nr) - 1) as u16 })
}

/// f32 panel (PackedFormat f32, nr wide): for each k, nr consecutive columns.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f")]
unsafe fn pack_panel_f32(src: &[f32], k_offsets: &[u32], dst: *mut u8, pi: usize, n: usize, wo: usize, wp: usize,
                         stride: usize, nr: usize) {
    use std::arch::x86_64::*;
    let (col, contiguous, mask) = column_offsets(pi, n, wo, wp, stride, nr);
    let vcol = _mm512_loadu_si512(col.as_ptr() as *const _);
    let dst = dst as *mut f32;
    for (kk, &off) in k_offsets.iter().enumerate() {
        let base = src.as_ptr().add(off as usize);
        let v = if contiguous {
            _mm512_maskz_loadu_ps(mask, base.add(col[0] as usize))
        } else {
            _mm512_mask_i32gather_ps::<4>(_mm512_setzero_ps(), mask, vcol, base)
        };
        _mm512_mask_storeu_ps(dst.add(kk * nr), mask, v);
    }
}

/// bf16 panel (PackedBf16K2(16)): per pair of k, 16 columns x (bf16 B[2kb, j], bf16 B[2kb+1, j]),
/// K padded with zeros to a multiple of 32.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn pack_panel_bf16(src: &[f32], k_offsets: &[u32], k: usize, dst: *mut u8, pi: usize, n: usize, wo: usize,
                          wp: usize, stride: usize, nr: usize) {
    use std::arch::x86_64::*;
    let (col, contiguous, mask) = column_offsets(pi, n, wo, wp, stride, nr);
    let vcol = _mm512_loadu_si512(col.as_ptr() as *const _);
    let row = |kk: usize| -> __m512 {
        if kk >= k {
            return _mm512_setzero_ps();
        }
        let base = src.as_ptr().add(*k_offsets.get_unchecked(kk) as usize);
        if contiguous {
            _mm512_maskz_loadu_ps(mask, base.add(col[0] as usize))
        } else {
            _mm512_mask_i32gather_ps::<4>(_mm512_setzero_ps(), mask, vcol, base)
        }
    };
    let mut idx = [0i16; 32];
    for j in 0..16 {
        idx[2 * j] = j as i16;
        idx[2 * j + 1] = 16 + j as i16;
    }
    let vidx = _mm512_loadu_si512(idx.as_ptr() as *const _);
    let dst = dst as *mut __m512i;
    for kb in 0..k.div_ceil(32) * 16 {
        // Low 16 bf16 = row 2kb, high 16 = row 2kb+1 (round to nearest even), then interleave.
        let cv: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(row(2 * kb + 1), row(2 * kb)));
        _mm512_storeu_si512(dst.add(kb) as *mut _, _mm512_permutexvar_epi16(vidx, cv));
    }
}

/// int8 panel (PackedI8K4(16)): per block of 4 k, 16 columns x (q[4kb..4kb+4, j]) as 4 bytes,
/// K padded with zeros to a multiple of 64. q = round_half_even(x * inv_scale) clamped to +-127.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn pack_panel_i8(src: &[f32], k_offsets: &[u32], k: usize, inv_scale: f32, dst: *mut u8, pi: usize, n: usize,
                        wo: usize, wp: usize, stride: usize, nr: usize) {
    use std::arch::x86_64::*;
    let (col, contiguous, mask) = column_offsets(pi, n, wo, wp, stride, nr);
    let vcol = _mm512_loadu_si512(col.as_ptr() as *const _);
    let (vinv, lo, hi, byte) = (_mm512_set1_ps(inv_scale), _mm512_set1_ps(-127.0), _mm512_set1_ps(127.0),
                                _mm512_set1_epi32(0xFF));
    let row = |kk: usize| -> __m512i {
        if kk >= k {
            return _mm512_setzero_si512();
        }
        let base = src.as_ptr().add(*k_offsets.get_unchecked(kk) as usize);
        let v = if contiguous {
            _mm512_maskz_loadu_ps(mask, base.add(col[0] as usize))
        } else {
            _mm512_mask_i32gather_ps::<4>(_mm512_setzero_ps(), mask, vcol, base)
        };
        // Clamp in float first: the conversion turns anything past i32 (and +inf) into i32::MIN.
        // (NaN is not expected here: the network's own outputs are checked for it.)
        let x = _mm512_min_ps(_mm512_max_ps(_mm512_mul_ps(v, vinv), lo), hi);
        let q = _mm512_cvt_roundps_epi32::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(x);
        _mm512_and_si512(q, byte)
    };
    let dst = dst as *mut __m512i;
    for kb in 0..k.div_ceil(64) * 16 {
        // Column j's dword holds rows 4kb..4kb+4 as bytes 0..4 (little-endian).
        let d = _mm512_or_si512(
            _mm512_or_si512(row(4 * kb), _mm512_slli_epi32::<8>(row(4 * kb + 1))),
            _mm512_or_si512(_mm512_slli_epi32::<16>(row(4 * kb + 2)), _mm512_slli_epi32::<24>(row(4 * kb + 3))),
        );
        _mm512_storeu_si512(dst.add(kb) as *mut _, d);
    }
}

/// `len` i32 accumulators at `p`, in place: f32 = acc * scale + bias, then ReLU if asked.
#[target_feature(enable = "avx512f")]
unsafe fn dequantize_row(p: *mut f32, len: usize, scale: f32, bias: f32, relu: bool) {
    use std::arch::x86_64::*;
    let (vs, vb, zero) = (_mm512_set1_ps(scale), _mm512_set1_ps(bias), _mm512_setzero_ps());
    let mut i = 0;
    while i < len {
        let m: u16 = if len - i >= 16 { 0xFFFF } else { ((1u32 << (len - i)) - 1) as u16 };
        let acc = _mm512_maskz_loadu_epi32(m, p.add(i) as *const i32);
        let mut y = _mm512_fmadd_ps(_mm512_cvtepi32_ps(acc), vs, vb);
        if relu {
            y = _mm512_max_ps(y, zero);
        }
        _mm512_mask_storeu_ps(p.add(i), m, y);
        i += 16;
    }
}

/// Symmetric per-output-channel int8 weights: scale = max|w| / 127 (1 for an all-zero channel).
fn quantize_weights(w: &[f32], cout: usize, k: usize) -> (Vec<i8>, Vec<f32>) {
    let mut q = Vec::with_capacity(w.len());
    let mut scales = Vec::with_capacity(cout);
    for row in w.chunks_exact(k).take(cout) {
        let max = row.iter().fold(0f32, |m, v| m.max(v.abs()));
        let s = if max > 0.0 { max / 127.0 } else { 1.0 };
        q.extend(row.iter().map(|v| (v / s).round_ties_even().clamp(-127.0, 127.0) as i8));
        scales.push(s);
    }
    (q, scales)
}

/// The tract op standing in for a lowered convolution (+ ReLU).
#[derive(Clone)]
pub struct FastConv {
    kernel: Arc<ConvKernel>,
}

impl fmt::Debug for FastConv {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        let k = &self.kernel;
        write!(f, "FastConv({:?}, {}->{} {}x{}/{} pad {}{}{})", k.precision, k.cin, k.cout, k.g.kh, k.g.kw, k.g.stride, k.g.pad,
               if k.g.reflect { " reflect" } else { "" },
               if k.relu { " +relu" } else { "" })
    }
}

impl PartialEq for FastConv {
    fn eq(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.kernel, &other.kernel)
    }
}

impl Eq for FastConv {}

impl Op for FastConv {
    fn name(&self) -> StaticName {
        "PpgeoConv".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!("{self:?}")])
    }

    op_as_typed_op!();
}

impl EvalOp for FastConv {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let out = self.kernel.run(inputs[0].try_as_plain_ram()?.as_slice::<f32>()?)?;
        Ok(tvec!(out.into_tvalue()))
    }
}

impl TypedOp for FastConv {
    fn output_facts(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        Ok(tvec!(f32::fact(self.kernel.g.out_shape(self.kernel.cout))))
    }

    as_op!();
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small seeded input and weights (no rand dependency: a fixed LCG).
    fn values(n: usize, seed: u64, scale: f32) -> Vec<f32> {
        let mut s = seed;
        (0..n).map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 2.0 * scale
        }).collect()
    }

    /// Input value at padded position (y, x) of channel c, for zero or reflect padding.
    fn padded(x: &[f32], g: &Geometry, c: usize, y: isize, xx: isize) -> f32 {
        let (h, w, p) = (g.h as isize, g.w as isize, g.pad as isize);
        let (mut y, mut xx) = (y - p, xx - p);
        if g.reflect {
            y = if y < 0 { -y } else if y >= h { 2 * h - 2 - y } else { y };
            xx = if xx < 0 { -xx } else if xx >= w { 2 * w - 2 - xx } else { xx };
        } else if y < 0 || y >= h || xx < 0 || xx >= w {
            return 0.0;
        }
        x[(c * g.h + y as usize) * g.w + xx as usize]
    }

    /// The convolution computed directly; `dot(o, [(weight, input)])` sums output channel o's terms.
    fn reference(x: &[f32], w: &[f32], b: &[f32], cin: usize, cout: usize, g: &Geometry, relu: bool,
                 dot: impl Fn(usize, &[(f32, f32)]) -> f32) -> Vec<f32> {
        let (ho, wo) = g.out_hw();
        let mut out = vec![0f32; cout * ho * wo];
        for o in 0..cout {
            for oy in 0..ho {
                for ox in 0..wo {
                    let mut terms = vec![];
                    for c in 0..cin {
                        for ky in 0..g.kh {
                            for kx in 0..g.kw {
                                let v = padded(x, g, c, (oy * g.stride + ky) as isize, (ox * g.stride + kx) as isize);
                                terms.push((w[((o * cin + c) * g.kh + ky) * g.kw + kx], v));
                            }
                        }
                    }
                    let y = dot(o, &terms) + b[o];
                    out[(o * ho + oy) * wo + ox] = if relu { y.max(0.0) } else { y };
                }
            }
        }
        out
    }

    fn geometry(reflect: bool) -> Geometry {
        Geometry { h: 9, w: 21, kh: 3, kw: 3, stride: if reflect { 1 } else { 2 }, pad: 1, batched: true, reflect }
    }

    /// Seeded input, weights and bias for a 3x3 convolution of `cin` -> `cout` channels.
    fn case(cin: usize, cout: usize, g: &Geometry, seed: u64, input_scale: f32) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        (values(cin * g.h * g.w, seed, input_scale), values(cout * cin * 9, seed + 1, 0.5), values(cout, seed + 2, 0.1))
    }

    fn f32s(t: &Tensor) -> &[f32] {
        t.try_as_plain_ram().unwrap().as_slice::<f32>().unwrap()
    }

    #[test]
    fn int8_matches_integer_arithmetic_exactly() {
        if !ConvPath::Int8.available() {
            eprintln!("no AMX int8 on this CPU: not tested here");
            return;
        }
        let (cin, cout, g) = (5, 19, geometry(false));
        let (x, w, b) = case(cin, cout, &g, 1, 3.0);
        let act_scale = 3.0 / 127.0;
        let k = ConvKernel::new(&w, &b, cin, cout, g, true, Precision::Int8 { act_scale }, None).unwrap();
        let got = k.run(&x).unwrap();
        let (qw, sw) = quantize_weights(&w, cout, cin * 9);
        let inv = 1.0 / act_scale;
        let want = reference(&x, &w, &b, cin, cout, &g, true, |o, terms| {
            // The kernel's arithmetic: exact i32 sums of int8 products, then one f32 fma.
            let acc: i32 = terms.iter().enumerate().map(|(i, &(_, v))| {
                let qx = (v * inv).round_ties_even().clamp(-127.0, 127.0) as i32;
                qx * qw[o * cin * 9 + i] as i32
            }).sum();
            (acc as f32).mul_add(sw[o] * act_scale, 0.0)
        });
        // The reference adds the bias after its own fma(acc, scale, 0); the kernel fuses it into
        // one fma: equal to within one rounding of the output.
        for (a, e) in f32s(&got).iter().zip(&want) {
            assert!((a - e).abs() <= 1e-6 * e.abs().max(1.0), "{a} vs {e}");
        }
        // And it is a real int8 approximation of the f32 convolution.
        let f32_ref = reference(&x, &w, &b, cin, cout, &g, true, |_, t| t.iter().map(|(a, b)| a * b).sum());
        let worst = f32s(&got).iter().zip(&f32_ref).map(|(a, e)| (a - e).abs()).fold(0f32, f32::max);
        assert!(worst > 0.0 && worst < 0.25, "int8 vs f32: {worst}");
    }

    #[test]
    fn reflect_padding_matches_a_mirrored_input() {
        if !ConvPath::Fp32.available() {
            eprintln!("no AVX-512 on this CPU: not tested here");
            return;
        }
        let (cin, cout, g) = (4, 17, geometry(true));
        let (x, w, b) = case(cin, cout, &g, 4, 1.0);
        let k = ConvKernel::new(&w, &b, cin, cout, g, false, Precision::Float(ConvPath::Fp32), None).unwrap();
        let want = reference(&x, &w, &b, cin, cout, &g, false, |_, t| t.iter().map(|(a, b)| a * b).sum());
        // Twice: the border is rewritten on every run, not only at the first.
        for _ in 0..2 {
            let got = k.run(&x).unwrap();
            for (a, e) in f32s(&got).iter().zip(&want) {
                assert!((a - e).abs() <= 1e-5, "{a} vs {e}");
            }
        }
    }

    #[test]
    fn weights_quantise_per_channel_within_half_a_step() {
        let w = [0.5f32, -1.0, 0.25, 0.0, 0.0, 0.0, 3.0, 1.5, -3.0];
        let (q, s) = quantize_weights(&w, 3, 3);
        assert_eq!(s, vec![1.0 / 127.0, 1.0, 3.0 / 127.0]);
        assert_eq!(&q[..3], &[64, -127, 32]);
        assert_eq!(&q[3..6], &[0, 0, 0]);
        assert_eq!(&q[6..], &[127, 64, -127]);
        for (i, (&v, &qi)) in w.iter().zip(&q).enumerate() {
            assert!((qi as f32 * s[i / 3] - v).abs() <= s[i / 3] / 2.0);
        }
    }
}
