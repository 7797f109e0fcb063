//! The model transform: find the convolutions we can take in tract's typed graph (with a reflect
//! Pad before them and a ReLU after them, where there is one) and replace each by a [`FastConv`],
//! and the max pools between them by a [`FastMaxPool`] on the same team.

use std::sync::Arc;

use super::kernel::{ConvKernel, Precision};
use super::op::{FastConv, Lowered};
use super::pool::{FastMaxPool, MaxPool2d};
use super::table;
use super::team::Team;
use super::winograd::{self, Winograd};
use super::{ActivationScales, ConvPath, Geometry};

use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::cnn::{Conv, KernelFormat, MaxPool, PaddingSpec, PoolSpec};
use tract_onnx::tract_core::ops::math::Max;
use tract_onnx::tract_core::ops::nn::DataFormat;

/// Replace every convolution of `model` we can lower (NCHW, OIHW constant weights, one group, no
/// dilation, square stride and symmetric padding) with [`FastConv`], fusing a following ReLU.
/// Returns how many were replaced. `Tract`, or a CPU without the kernels, replaces none.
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
        let node = model.node(id);
        let conv = node.op_as::<Conv>().unwrap();
        let Some(mut geometry) = conv_geometry(model, node, conv)? else { continue };
        // DepthNet's decoder reflect-pads before each convolution: that pad is ours to write.
        let mut input = node.inputs[0];
        if let Some((pad, source)) = reflect_pad_before(model, node, &geometry)? {
            geometry = Geometry { h: geometry.h - 2 * pad, w: geometry.w - 2 * pad, pad, reflect: true, ..geometry };
            input = source;
        }
        let (Some(w), Some(b)) =
            (model.outlet_fact(node.inputs[1])?.konst.clone(), model.outlet_fact(node.inputs[2])?.konst.clone())
        else {
            continue;
        };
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
        let choice = table::choose(precision.path())
            .ok_or_else(|| TractError::msg(format!("no {} kernel on this CPU", precision.path().name())))?;
        let w = w.try_as_plain_ram()?.as_slice::<f32>()?;
        let kernel = if precision == Precision::Float(ConvPath::Fp32) && choice.winograd && winograd::pays(&geometry) {
            Lowered::Winograd(Box::new(Winograd::new(
                choice,
                w,
                &bias,
                cin,
                cout,
                geometry,
                relu.is_some(),
                team.clone(),
            )?))
        } else {
            Lowered::Im2col(Box::new(ConvKernel::new(
                choice,
                w,
                &bias,
                cin,
                cout,
                geometry,
                relu.is_some(),
                precision,
                team.clone(),
            )?))
        };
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
        lower_max_pools(model, team)?;
        *model = std::mem::take(model).into_compact()?;
    }
    Ok(replaced)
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

/// For an unpadded convolution fed only by a reflect Pad of its two spatial axes by the same
/// amount p (< the unpadded sizes): (p, the Pad's input).
fn reflect_pad_before(model: &TypedModel, conv: &TypedNode, g: &Geometry) -> TractResult<Option<(usize, OutletId)>> {
    use tract_onnx::tract_core::ops::array::{Pad, PadMode};
    let prev = model.node(conv.inputs[0].node);
    let Some(pad) = prev.op_as::<Pad>() else { return Ok(None) };
    if g.pad != 0
        || !matches!(pad.mode, PadMode::Reflect)
        || prev.outputs[0].successors.len() != 1
        || model.output_outlets()?.contains(&conv.inputs[0])
    {
        return Ok(None);
    }
    let spatial = pad.pads.len() - 2;
    let p = pad.pads[spatial].0;
    let ok = pad.pads[..spatial].iter().all(|&x| x == (0, 0))
        && pad.pads[spatial..].iter().all(|&x| x == (p, p))
        && p > 0
        && g.h > 3 * p
        && g.w > 3 * p;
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
    let zero = model
        .outlet_fact(other)?
        .konst
        .as_ref()
        .is_some_and(|k| k.len() == 1 && k.cast_to_scalar::<f32>().is_ok_and(|v| v == 0.0));
    Ok(zero.then_some(next.id))
}
