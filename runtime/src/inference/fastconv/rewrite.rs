//! The model transform: find the convolutions we can take in tract's typed graph (with a reflect
//! Pad before them and a ReLU or ELU after them, where there is one) and replace each by a
//! [`FastConv`], and the max pools between them by a [`FastMaxPool`] on the same team.

use std::sync::Arc;

use super::kernel::{ConvKernel, Precision};
use super::narrow::{self, Narrow};
use super::normalize::{FastNormalize, Normalize};
use super::op::{FastConv, Lowered};
use super::pool::{FastMaxPool, MaxPool2d};
use super::table;
use super::team::Team;
use super::winograd::{self, Winograd};
use super::{Activation, ActivationScales, ConvPath, Geometry};

use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::binary::{BinMiniOp, TypedBinOp};
use tract_onnx::tract_core::ops::cnn::{Conv, KernelFormat, MaxPool, PaddingSpec, PoolSpec};
use tract_onnx::tract_core::ops::math::Max;
use tract_onnx::tract_core::ops::nn::DataFormat;

/// Replace every convolution of `model` we can lower (NCHW, OIHW constant weights, one group, no
/// dilation, square stride and symmetric padding; and the 1x1 ones tract's declutter made matrix
/// products) with [`FastConv`], fusing a following ReLU or ELU (int8: a following residual add
/// too), and then the max pools with [`FastMaxPool`]. Returns how many convolutions were
/// replaced. `Tract`, or a CPU without the kernels, replaces none.
/// `scales` is read by the int8 path only.
pub fn lower_convolutions(
    model: &mut TypedModel,
    path: ConvPath,
    threads: usize,
    scales: &ActivationScales,
) -> TractResult<usize> {
    if path == ConvPath::Tract || !path.available() {
        return Ok(0);
    }
    let convs: Vec<usize> = model.nodes().iter().filter(|n| n.op_is::<Conv>()).map(|n| n.id).collect();
    // One team per network: the policy's and the lane's convolutions never wait for each other.
    let team = if threads > 1 { Some(Arc::new(Team::new(threads)?)) } else { None };
    let mut replaced = 0;
    for id in convs {
        if let Some(found) = conv_at(model, id)? {
            lower(model, found, path, scales, &team)?;
            replaced += 1;
        }
    }
    // The 1x1 convolutions tract's declutter has turned into matrix products.
    let adds: Vec<usize> = model.nodes().iter().filter(|n| n.op_is::<TypedBinOp>()).map(|n| n.id).collect();
    for id in adds {
        if let Some(found) = pointwise_conv_at(model, id)? {
            lower(model, found, path, scales, &team)?;
            replaced += 1;
        }
    }
    if replaced > 0 {
        lower_max_pools(model, team.clone())?;
        lower_normalizations(model, team)?;
        *model = std::mem::take(model).into_compact()?;
    }
    Ok(replaced)
}

/// A convolution found in the graph, ready to lower.
struct Found {
    /// What the lowered convolution reads (past any Pad or Downsample it absorbs).
    input: OutletId,
    /// The node whose output it replaces (a following activation is looked for after it).
    last: usize,
    /// The ONNX convolution's name, which keys its int8 scale.
    name: String,
    /// [cout, cin * kh * kw].
    weights: Arc<Tensor>,
    bias: Vec<f32>,
    cin: usize,
    cout: usize,
    geometry: Geometry,
}

/// Replace `found` (and an activation after it) with a [`FastConv`] on `path`'s kernel.
fn lower(
    model: &mut TypedModel,
    found: Found,
    path: ConvPath,
    scales: &ActivationScales,
    team: &Option<Arc<Team>>,
) -> TractResult<()> {
    let Found { input, mut last, name, weights, bias, cin, cout, geometry } = found;
    let precision = match path {
        ConvPath::Int8 => match scales.get(&name) {
            Some(&s) if s.is_finite() && s > 0.0 => Precision::Int8 { act_scale: s },
            _ => Precision::Float(ConvPath::float_fallback()),
        },
        p => Precision::Float(p),
    };
    // int8: a residual add right after the conv (a ResNet block's skip connection) is fused into
    // the requantisation, which writes the output anyway: one pass over it less.
    // A following ReLU or ELU is fused when nothing else reads the conv (after the residual add,
    // where that is fused).
    let mut inputs = vec![input];
    let mut activation = activation_after(model, last)?;
    if matches!(precision, Precision::Int8 { .. }) && activation.is_none() {
        if let Some((add, skip)) = residual_after(model, last, &geometry.out_shape(cout))? {
            (last, inputs) = (add, vec![input, skip]);
            activation = activation_after(model, last)?;
        }
    }
    let choice = table::choose(precision.path())
        .ok_or_else(|| TractError::msg(format!("no {} kernel on this CPU", precision.path().name())))?;
    let w = weights.try_as_plain_ram()?.as_slice::<f32>()?;
    let (act, team) = (activation.map_or(Activation::Identity, |(a, _)| a), team.clone());
    let fp32 = precision == Precision::Float(ConvPath::Fp32);
    let kernel = if fp32 && choice.narrow && narrow::pays(&geometry, cout) {
        Lowered::Narrow(Box::new(Narrow::new(w, &bias, cin, cout, geometry, act, team)?))
    } else if fp32 && choice.winograd && winograd::pays(&geometry) {
        Lowered::Winograd(Box::new(Winograd::new(choice, w, &bias, cin, cout, geometry, act, team)?))
    } else {
        Lowered::Im2col(Box::new(ConvKernel::new(choice, w, &bias, cin, cout, geometry, act, precision, team)?))
    };
    let out_node = activation.map_or(last, |(_, node)| node);
    let mut patch = TypedModelPatch::default();
    let taps = inputs.iter().map(|&i| patch.tap_model(model, i)).collect::<TractResult<Vec<_>>>()?;
    let name = format!("{}.ppgeo_conv", model.node(out_node).name);
    let op = FastConv { kernel: Arc::new(kernel), residual: taps.len() == 2 };
    let y = patch.wire_node(name, op, &taps)?[0];
    patch.shunt_outside(model, OutletId::new(out_node, 0), y)?;
    patch.apply(model)
}

/// The Add right after node `id` with another f32 tensor of the conv's output `shape`, if the
/// conv's output is read by it alone: (the Add, its other input).
fn residual_after(model: &TypedModel, id: usize, shape: &[usize]) -> TractResult<Option<(usize, OutletId)>> {
    use tract_onnx::tract_core::ops::math::Add;
    let Some((add, other)) = binary_after::<Add>(model, id)? else { return Ok(None) };
    let fact = model.outlet_fact(other)?;
    let same = fact.datum_type == f32::datum_type() && fact.shape.as_concrete() == Some(shape) && fact.konst.is_none();
    Ok(same.then_some((add, other)))
}

/// Convolution node `id`, if we can take it.
fn conv_at(model: &TypedModel, id: usize) -> TractResult<Option<Found>> {
    let node = model.node(id);
    let conv = node.op_as::<Conv>().unwrap();
    let Some(mut geometry) = conv_geometry(model, node, conv)? else { return Ok(None) };
    // DepthNet's decoder reflect-pads before each convolution: that pad is ours to write.
    let mut input = node.inputs[0];
    let reflect = if geometry.pad == 0 { reflect_pad_at(model, input)? } else { None };
    if let Some((pad, source)) = reflect {
        geometry = Geometry { h: geometry.h - 2 * pad, w: geometry.w - 2 * pad, pad, reflect: true, ..geometry };
        input = source;
    }
    let (Some(w), Some(b)) = (f32_const(model, node.inputs[1])?, f32_const(model, node.inputs[2])?) else {
        return Ok(None); // tract's to compute
    };
    let (cout, cin) = (conv.output_channels(), conv.input_channels());
    let Some(bias) = per_channel(&b, cout)? else { return Ok(None) };
    let name = node.name.clone();
    Ok(Some(Found { input, last: id, name, weights: w, bias, cin, cout, geometry }))
}

/// A 1x1 convolution as tract's declutter leaves it: a matrix product over the channels
/// (EinSum `NIHW,OI->NOHW`, or without the batch axis; with one input or output channel the
/// weights lose that axis: `NIHW,I->NOHW`) with constant weights, then the bias
/// Add (node `id`, which keeps the ONNX convolution's name); at stride s, after a Downsample of
/// each spatial axis by s, which the lowered convolution absorbs (it reads the strided columns
/// itself, where tract's Downsample copies them element by element).
fn pointwise_conv_at(model: &TypedModel, id: usize) -> TractResult<Option<Found>> {
    use tract_onnx::tract_core::ops::downsample::Downsample;
    use tract_onnx::tract_core::ops::einsum::EinSum;
    use tract_onnx::tract_core::ops::math::Add;
    let add = model.node(id);
    if !add.op_as::<TypedBinOp>().is_some_and(|b| b.0.is::<Add>()) || add.inputs.len() != 2 {
        return Ok(None);
    }
    for (slot, other) in [(0, 1), (1, 0)] {
        let prod = model.node(add.inputs[slot].node);
        let Some(einsum) = prod.op_as::<EinSum>() else { continue };
        let axes = einsum.axes.to_string();
        let Some((x_axes, w_axes, batched_out)) = pointwise_axes(&axes) else { continue };
        let batched = x_axes == "NIHW";
        let single = sole_reader(model, add.inputs[slot])?.is_some();
        let (Some(w), Some(b)) = (f32_const(model, prod.inputs[1])?, f32_const(model, add.inputs[other])?) else {
            continue;
        };
        if einsum.q_params.is_some() || prod.inputs.len() != 2 || !single || w.rank() != w_axes.len() {
            continue;
        }
        let dim = |axis| w_axes.find(axis).map_or(1, |i| w.shape()[i]);
        let (cout, cin) = (dim('O'), dim('I'));
        let w = Arc::new(w.as_ref().clone().into_shape(&[cout, cin])?);
        // The bias broadcasts along the output's channel axis only (third from the end).
        let out_rank = if batched_out { 4 } else { 3 };
        let Some(bias) = along_channels(&b, out_rank, out_rank - 3, cout)? else { continue };
        // Downsamples of both spatial axes by one stride, each read only by the next.
        let spatial = if batched { [2, 3] } else { [1, 2] };
        let (mut input, mut stride, mut axes) = (prod.inputs[0], 1, vec![]);
        while let Some(d) = model.node(input.node).op_as::<Downsample>() {
            let node = model.node(input.node);
            let alone = sole_reader(model, input)?.is_some();
            let same = axes.is_empty() || d.stride as usize == stride;
            if !alone || !same || d.modulo != 0 || d.stride < 2 || !spatial.contains(&d.axis) || axes.contains(&d.axis)
            {
                break;
            }
            (input, stride) = (node.inputs[0], d.stride as usize);
            axes.push(d.axis);
        }
        if axes.len() == 1 {
            continue; // one axis strided: tract's to compute
        }
        // A reflect Pad before a unit-stride one is ours to write, as before any convolution.
        let reflect = if stride == 1 { reflect_pad_at(model, input)? } else { None };
        let pad = reflect.map_or(0, |(p, _)| p);
        if let Some((_, source)) = reflect {
            input = source;
        }
        let fact = model.outlet_fact(input)?;
        let Some(shape) = fact.shape.as_concrete() else { continue };
        let ok = fact.datum_type == f32::datum_type()
            && shape.len() == spatial[1] + 1
            && shape[spatial[0] - 1] == cin
            && (!batched || shape[0] == 1);
        if !ok {
            continue;
        }
        let (h, w_) = (shape[spatial[0]], shape[spatial[1]]);
        // The output keeps or drops the batch axis as tract's product did (the data are the same).
        let geometry = Geometry { h, w: w_, kh: 1, kw: 1, stride, pad, batched: batched_out, reflect: pad > 0 };
        let name = add.name.clone();
        return Ok(Some(Found { input, last: id, name, weights: w, bias, cin, cout, geometry }));
    }
    Ok(None)
}

/// A pointwise convolution's EinSum axes, `x,w->y`: (x's, w's, whether y has the batch axis)
/// where x is `NIHW` or `IHW`, y `NOHW` or `OHW` (tract's declutter moves the batch axis of a
/// batch of one in or out of the product), and w `OI`, or `I` or `O` where the other has one
/// channel, or neither.
fn pointwise_axes(axes: &str) -> Option<(&str, &str, bool)> {
    let (inputs, y) = axes.split_once("->")?;
    let (x, w) = inputs.split_once(',')?;
    let ok = matches!(x, "NIHW" | "IHW") && matches!(y, "NOHW" | "OHW") && matches!(w, "OI" | "I" | "O" | "");
    ok.then_some((x, w, y == "NOHW"))
}

/// The constant f32 tensor at `outlet`, if it is one.
fn f32_const(model: &TypedModel, outlet: OutletId) -> TractResult<Option<Arc<Tensor>>> {
    let k = model.outlet_fact(outlet)?.konst.clone();
    Ok(k.filter(|k| k.datum_type() == f32::datum_type()))
}

/// A bias as one value per output channel (from cout values, or one for all), if it is one.
fn per_channel(b: &Tensor, cout: usize) -> TractResult<Option<Vec<f32>>> {
    let b = b.try_as_plain_ram()?.as_slice::<f32>()?;
    Ok(match b.len() {
        n if n == cout => Some(b.to_vec()),
        1 => Some(vec![b[0]; cout]),
        _ => None,
    })
}

/// Replace each per-channel normalisation (a Sub, then a Mul, by constants that broadcast along
/// the channel axis only, over an f32 [1, C, H, W] or [C, H, W]: the networks' input
/// normalisation) with [`FastNormalize`] on `team`. Returns how many were replaced.
pub(super) fn lower_normalizations(model: &mut TypedModel, team: Option<Arc<Team>>) -> TractResult<usize> {
    use tract_onnx::tract_core::ops::math::{Mul, Sub};
    let muls: Vec<usize> = model
        .nodes()
        .iter()
        .filter(|n| n.op_as::<TypedBinOp>().is_some_and(|b| b.0.is::<Mul>()) && n.inputs.len() == 2)
        .map(|n| n.id)
        .collect();
    let mut replaced = 0;
    for id in muls {
        let mul = model.node(id);
        let Some(sub) = binary_at::<Sub>(model, mul.inputs[0])? else { continue };
        let x = sub.inputs[0];
        let (Some(mean), Some(recip)) = (f32_const(model, sub.inputs[1])?, f32_const(model, mul.inputs[1])?) else {
            continue;
        };
        let fact = model.outlet_fact(x)?;
        let Some(shape) = fact.shape.as_concrete().map(TVec::from) else { continue };
        let axis = match shape.len() {
            4 if shape[0] == 1 => 1,
            3 => 0,
            _ => continue,
        };
        let same_out = model.outlet_fact(OutletId::new(id, 0))?.shape.as_concrete() == Some(&shape[..]);
        if fact.datum_type != f32::datum_type() || fact.konst.is_some() || !same_out {
            continue;
        }
        let c = shape[axis];
        let (Some(mean), Some(recip)) =
            (along_channels(&mean, shape.len(), axis, c)?, along_channels(&recip, shape.len(), axis, c)?)
        else {
            continue;
        };
        let op = FastNormalize { norm: Arc::new(Normalize::new(shape, mean, recip, team.clone())) };
        let mut patch = TypedModelPatch::default();
        let tap = patch.tap_model(model, x)?;
        let y = patch.wire_node(format!("{}.ppgeo_normalize", mul.name), op, &[tap])?[0];
        patch.shunt_outside(model, OutletId::new(id, 0), y)?;
        patch.apply(model)?;
        replaced += 1;
    }
    Ok(replaced)
}

/// A constant that broadcasts along `axis` (of `c`) of a rank-`rank` tensor and no other axis,
/// as one value per channel.
fn along_channels(k: &Tensor, rank: usize, axis: usize, c: usize) -> TractResult<Option<Vec<f32>>> {
    let Some(offset) = rank.checked_sub(k.rank()) else { return Ok(None) };
    let ok = k.shape().iter().enumerate().all(|(i, &d)| d == 1 || (i + offset == axis && d == c));
    if !ok {
        return Ok(None);
    }
    per_channel(k, c)
}

/// Replace every f32 max pool (NCHW, no index output, no dilation, square stride, symmetric
/// padding) with [`FastMaxPool`] on `team`.
fn lower_max_pools(model: &mut TypedModel, team: Option<Arc<Team>>) -> TractResult<()> {
    let pools: Vec<usize> = model.nodes().iter().filter(|n| n.op_is::<MaxPool>()).map(|n| n.id).collect();
    for id in pools {
        let node = model.node(id);
        let pool = node.op_as::<MaxPool>().unwrap();
        if pool.with_index_outputs.is_some() {
            continue;
        }
        let Some(g) = geometry(model, node, &pool.pool_spec)? else { continue };
        let op = FastMaxPool { pool: Arc::new(MaxPool2d::new(pool.pool_spec.input_channels, g, team.clone())) };
        let mut patch = TypedModelPatch::default();
        let x = patch.tap_model(model, node.inputs[0])?;
        let y = patch.wire_node(format!("{}.ppgeo_pool", node.name), op, &[x])?[0];
        patch.shunt_outside(model, OutletId::new(id, 0), y)?;
        patch.apply(model)?;
    }
    Ok(())
}

fn conv_geometry(model: &TypedModel, node: &TypedNode, conv: &Conv) -> TractResult<Option<Geometry>> {
    let ok = conv.group == 1 && conv.q_params.is_none() && conv.kernel_fmt == KernelFormat::OIHW;
    Ok(if ok { geometry(model, node, &conv.pool_spec)? } else { None })
}

/// The window of a convolution or pool fed by `node.inputs[0]`, where we can take it.
fn geometry(model: &TypedModel, node: &TypedNode, p: &PoolSpec) -> TractResult<Option<Geometry>> {
    let ok = matches!(p.data_format, DataFormat::NCHW | DataFormat::CHW)
        && p.kernel_shape.len() == 2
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
        PaddingSpec::Explicit(a, b) | PaddingSpec::ExplicitOnnxPool(a, b, false)
            if a == b && a.len() == 2 && a[0] == a[1] =>
        {
            a[0]
        }
        _ => return Ok(None),
    };
    if strides[0] != strides[1] {
        return Ok(None);
    }
    let g = Geometry {
        h: shape[1],
        w: shape[2],
        kh: p.kernel_shape[0],
        kw: p.kernel_shape[1],
        stride: strides[0],
        pad,
        batched,
        reflect: false,
    };
    Ok((g.h + 2 * pad >= g.kh && g.w + 2 * pad >= g.kw).then_some(g))
}

/// For a convolution input `outlet` that is a reflect Pad of the two spatial axes by the same
/// amount p (< the unpadded sizes), read by the convolution alone: (p, the Pad's input).
fn reflect_pad_at(model: &TypedModel, outlet: OutletId) -> TractResult<Option<(usize, OutletId)>> {
    use tract_onnx::tract_core::ops::array::{Pad, PadMode};
    let prev = model.node(outlet.node);
    let Some(pad) = prev.op_as::<Pad>() else { return Ok(None) };
    if !matches!(pad.mode, PadMode::Reflect) || sole_reader(model, outlet)?.is_none() || pad.pads.len() < 2 {
        return Ok(None);
    }
    let Some(shape) = model.outlet_fact(prev.inputs[0])?.shape.as_concrete().map(|s| s.to_vec()) else {
        return Ok(None);
    };
    let spatial = pad.pads.len() - 2;
    let p = pad.pads[spatial].0;
    let ok = pad.pads[..spatial].iter().all(|&x| x == (0, 0))
        && pad.pads[spatial..].iter().all(|&x| x == (p, p))
        && p > 0
        && shape[spatial..].iter().all(|&d| d > p);
    Ok(ok.then_some((p, prev.inputs[0])))
}

/// The ReLU or ELU right after conv `id`, if nothing else reads the conv: (which, the node
/// whose output is the activation's).
fn activation_after(model: &TypedModel, id: usize) -> TractResult<Option<(Activation, usize)>> {
    if let Some(relu) = relu_after(model, id)? {
        return Ok(Some((Activation::Relu, relu)));
    }
    Ok(elu_after(model, id)?.map(|iff| (Activation::Elu, iff)))
}

/// The ReLU node right after conv `id` (tract: max with a constant 0), if it is the conv's only
/// consumer.
fn relu_after(model: &TypedModel, id: usize) -> TractResult<Option<usize>> {
    let Some((max, other)) = binary_after::<Max>(model, id)? else { return Ok(None) };
    Ok(is_scalar(model, other, 0.0)?.then_some(max))
}

/// ONNX's Elu (alpha 1) after conv `id`, as tract-onnx expands it: `Iff(0 < x, x, Exp(x) - 1)`,
/// the conv's output x read by those three nodes only and each intermediate by the next alone:
/// the Iff node.
fn elu_after(model: &TypedModel, id: usize) -> TractResult<Option<usize>> {
    use tract_onnx::tract_core::ops::element_wise::ElementWiseOp;
    use tract_onnx::tract_core::ops::logic::{CompLT, Iff};
    use tract_onnx::tract_core::ops::math::{Exp, Sub};
    let x = OutletId::new(id, 0);
    let readers = &model.node(id).outputs[0].successors;
    let Some(iff) = readers.iter().map(|r| model.node(r.node)).find(|n| n.op_is::<Iff>()) else { return Ok(None) };
    if readers.len() != 3 || model.output_outlets()?.contains(&x) || iff.inputs.len() != 3 || iff.inputs[1] != x {
        return Ok(None);
    }
    // The condition: 0 < x.
    let Some(test) = binary_at::<CompLT>(model, iff.inputs[0])? else { return Ok(None) };
    if test.inputs[1] != x || !is_scalar(model, test.inputs[0], 0.0)? {
        return Ok(None);
    }
    // The other branch: Exp(x) - 1.
    let Some(minus_one) = binary_at::<Sub>(model, iff.inputs[2])? else { return Ok(None) };
    if !is_scalar(model, minus_one.inputs[1], 1.0)? {
        return Ok(None);
    }
    let exp = model.node(minus_one.inputs[0].node);
    let exp_alone = sole_reader(model, minus_one.inputs[0])?.is_some();
    let is_exp = exp.op_as::<ElementWiseOp>().is_some_and(|e| e.0.is::<Exp>());
    Ok((is_exp && exp_alone && exp.inputs == [x]).then_some(iff.id))
}

/// Whether `outlet` is a constant holding the one f32 value `v`.
fn is_scalar(model: &TypedModel, outlet: OutletId, v: f32) -> TractResult<bool> {
    let k = &model.outlet_fact(outlet)?.konst;
    Ok(k.as_ref().is_some_and(|k| k.len() == 1 && k.cast_to_scalar::<f32>().is_ok_and(|x| x == v)))
}

/// The two-input binary op `B` right after node `id`, if it alone reads `id`'s output: (its
/// node, its other input).
fn binary_after<B: BinMiniOp>(model: &TypedModel, id: usize) -> TractResult<Option<(usize, OutletId)>> {
    let Some(reader) = sole_reader(model, OutletId::new(id, 0))? else { return Ok(None) };
    let next = model.node(reader.node);
    let ok = next.op_as::<TypedBinOp>().is_some_and(|b| b.0.is::<B>()) && next.inputs.len() == 2;
    Ok(ok.then(|| (next.id, next.inputs[1 - reader.slot])))
}

/// The two-input binary op `B` whose output is `outlet`, if nothing but its one reader reads it.
fn binary_at<B: BinMiniOp>(model: &TypedModel, outlet: OutletId) -> TractResult<Option<&TypedNode>> {
    let node = model.node(outlet.node);
    let ok = node.op_as::<TypedBinOp>().is_some_and(|b| b.0.is::<B>()) && node.inputs.len() == 2;
    Ok((ok && sole_reader(model, outlet)?.is_some()).then_some(node))
}

/// The one input that reads `outlet`, if nothing else does (no other node, nor the model's
/// outputs): then fusing the node into that reader leaves no other reader without its value.
fn sole_reader(model: &TypedModel, outlet: OutletId) -> TractResult<Option<InletId>> {
    let readers = &model.node(outlet.node).outputs[outlet.slot].successors;
    Ok((readers.len() == 1 && !model.output_outlets()?.contains(&outlet)).then(|| readers[0]))
}
