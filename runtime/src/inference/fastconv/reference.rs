//! Test support: seeded values, the naive convolution every lowering is checked against, and a
//! one-convolution tract model as the ONNX importer gives it.

use super::{lower_convolutions, Activation, ActivationScales, ConvPath, Geometry};

use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::array::{Pad, PadMode};
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::cnn::{Conv, KernelFormat, PaddingSpec, PoolSpec};
use tract_onnx::tract_core::ops::logic::{comp_lt, Iff};
use tract_onnx::tract_core::ops::math::{exp, max, sub};
use tract_onnx::tract_core::ops::nn::DataFormat;

/// A small seeded input and weights (no rand dependency: a fixed LCG).
pub(super) fn values(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 2.0 * scale
        })
        .collect()
}

/// Input value at padded position (y, x) of channel c, for zero or reflect padding.
pub(super) fn padded(x: &[f32], g: &Geometry, c: usize, y: isize, xx: isize) -> f32 {
    let (h, w, p) = (g.h as isize, g.w as isize, g.pad as isize);
    let (mut y, mut xx) = (y - p, xx - p);
    if g.reflect {
        y = if y < 0 {
            -y
        } else if y >= h {
            2 * h - 2 - y
        } else {
            y
        };
        xx = if xx < 0 {
            -xx
        } else if xx >= w {
            2 * w - 2 - xx
        } else {
            xx
        };
    } else if y < 0 || y >= h || xx < 0 || xx >= w {
        return 0.0;
    }
    x[(c * g.h + y as usize) * g.w + xx as usize]
}

/// The convolution computed directly; `dot(o, [(weight, input)])` sums output channel o's terms.
#[allow(clippy::too_many_arguments)]
pub(super) fn reference(
    x: &[f32],
    w: &[f32],
    b: &[f32],
    cin: usize,
    cout: usize,
    g: &Geometry,
    activation: Activation,
    dot: impl Fn(usize, &[(f32, f32)]) -> f32,
) -> Vec<f32> {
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
                out[(o * ho + oy) * wo + ox] = activate(activation, y);
            }
        }
    }
    out
}

/// The activation of `y`, its exponential in f64.
pub(super) fn activate(activation: Activation, y: f32) -> f32 {
    match activation {
        Activation::Identity => y,
        Activation::Relu => y.max(0.0),
        Activation::Elu if y > 0.0 => y,
        Activation::Elu => (y as f64).exp_m1() as f32,
    }
}

pub(super) fn geometry(reflect: bool) -> Geometry {
    Geometry { h: 9, w: 21, kh: 3, kw: 3, stride: if reflect { 1 } else { 2 }, pad: 1, batched: true, reflect }
}

/// Seeded input, weights and bias for a 3x3 convolution of `cin` -> `cout` channels.
pub(super) fn case(
    cin: usize,
    cout: usize,
    g: &Geometry,
    seed: u64,
    input_scale: f32,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    (values(cin * g.h * g.w, seed, input_scale), values(cout * cin * 9, seed + 1, 0.5), values(cout, seed + 2, 0.1))
}

/// The portable code (None) and each vector width the CPU has within `PPGEO_ISA`, for a test of
/// `what` at every width; the widths it lacks are said to be skipped.
pub(super) fn simd_widths(what: &str) -> Vec<Option<super::table::Simd>> {
    use super::table::Simd;
    let (avx2, avx512) = (crate::inference::isa::avx2(), crate::inference::isa::avx512());
    for (has, name) in [(avx2, "AVX2"), (avx512, "AVX-512")] {
        if !has {
            eprintln!("SKIPPED: the {name} {what} (not on this CPU, or above PPGEO_ISA)");
        }
    }
    [(true, None), (avx2, Some(Simd::Avx2)), (avx512, Some(Simd::Avx512))]
        .into_iter()
        .filter_map(|(has, s)| has.then_some(s))
        .collect()
}

/// `model` optimised by tract and run once on `x`: its first output.
pub(super) fn run_model(model: TypedModel, x: Tensor) -> Vec<f32> {
    let plan = model.into_optimized().unwrap().into_runnable().unwrap();
    let out = plan.run(tvec![x.into_tvalue()]).unwrap();
    out[0].try_as_plain_ram().unwrap().as_slice::<f32>().unwrap().to_vec()
}

pub(super) fn f32s(t: &Tensor) -> &[f32] {
    t.try_as_plain_ram().unwrap().as_slice::<f32>().unwrap()
}

/// Whether this CPU lacks `path`. If so, says so on stderr and checks what absence means: a model
/// asking for the path keeps tract's convolutions. (The test of the path itself then stops.)
pub(super) fn lacks(path: ConvPath) -> bool {
    if path.available() {
        return false;
    }
    eprintln!("SKIPPED: {} path: {}", path.name(), path.unavailable_reason());
    let s = Spec {
        cin: 2,
        cout: 3,
        h: 6,
        w: 7,
        kh: 3,
        kw: 3,
        stride: [1, 1],
        pad_before: [1, 1],
        pad_after: [1, 1],
        group: 1,
        reflect: 0,
        activation: Activation::Identity,
        scalar_bias: false,
    };
    let mut model = conv_model(&s, &values(s.weights_len(), 1, 0.5), &values(s.cout, 2, 0.1)).unwrap();
    let scales = ActivationScales::from([("conv".to_string(), 0.01)]);
    assert_eq!(lower_convolutions(&mut model, path, 2, &scales).unwrap(), 0, "{path:?} lowered on a CPU without it");
    true
}

/// One ONNX convolution, as tract-onnx imports it: NCHW input [1, cin, h, w], OIHW weights
/// [cout, cin / group, kh, kw], bias [cout].
#[derive(Clone, Debug)]
pub(super) struct Spec {
    pub cin: usize,
    pub cout: usize,
    /// The input, before any reflect Pad.
    pub h: usize,
    pub w: usize,
    pub kh: usize,
    pub kw: usize,
    /// (y, x)
    pub stride: [usize; 2],
    /// Zero padding of the convolution itself, (top, left) and (bottom, right).
    pub pad_before: [usize; 2],
    pub pad_after: [usize; 2],
    pub group: usize,
    /// A reflect Pad of this many pixels on every spatial side feeding the convolution (0: none).
    pub reflect: usize,
    /// After the convolution: a ReLU (max with 0), or an ELU as tract-onnx expands ONNX's.
    pub activation: Activation,
    /// One bias for every channel, as a scalar (what the importer gives a convolution without one).
    pub scalar_bias: bool,
}

impl Spec {
    /// The convolution's own input size (after the reflect Pad).
    pub fn conv_input_hw(&self) -> (usize, usize) {
        (self.h + 2 * self.reflect, self.w + 2 * self.reflect)
    }

    pub fn out_hw(&self) -> (usize, usize) {
        let (h, w) = self.conv_input_hw();
        (
            (h + self.pad_before[0] + self.pad_after[0] - self.kh) / self.stride[0] + 1,
            (w + self.pad_before[1] + self.pad_after[1] - self.kw) / self.stride[1] + 1,
        )
    }

    pub fn weights_len(&self) -> usize {
        self.cout * self.cin / self.group * self.kh * self.kw
    }
}

/// x -> (reflect Pad) -> Conv "conv" (bias `b`, or `b[0]` for all) -> (ReLU or ELU), decluttered
/// as `Network::load` does before lowering.
pub(super) fn conv_model(s: &Spec, w: &[f32], b: &[f32]) -> TractResult<TypedModel> {
    let mut model = TypedModel::default();
    let mut x = model.add_source("x", f32::fact([1, s.cin, s.h, s.w]))?;
    if s.reflect > 0 {
        let r = s.reflect;
        x = model.wire_node("pad", Pad { pads: vec![(0, 0), (0, 0), (r, r), (r, r)], mode: PadMode::Reflect }, &[x])?
            [0];
    }
    let kernel = tensor1(w).into_shape(&[s.cout, s.cin / s.group, s.kh, s.kw])?;
    let kernel = model.add_const("w", kernel)?;
    let bias = model.add_const("b", if s.scalar_bias { tensor0(b[0]) } else { tensor1(b) })?;
    let pool_spec = PoolSpec {
        data_format: DataFormat::NCHW,
        kernel_shape: tvec![s.kh, s.kw],
        padding: PaddingSpec::Explicit(s.pad_before.as_slice().into(), s.pad_after.as_slice().into()),
        dilations: None,
        strides: Some(s.stride.as_slice().into()),
        input_channels: s.cin,
        output_channels: s.cout,
    };
    let conv = Conv { pool_spec, kernel_fmt: KernelFormat::OIHW, group: s.group, q_params: None };
    let mut y = model.wire_node("conv", conv, &[x, kernel, bias])?[0];
    y = wire_activation(&mut model, s.activation, y)?;
    model.select_output_outlets(&[y])?;
    model.into_decluttered()
}

/// `activation` after `y`, as tract-onnx imports ONNX's Relu and Elu (alpha 1).
pub(super) fn wire_activation(model: &mut TypedModel, activation: Activation, y: OutletId) -> TractResult<OutletId> {
    if activation == Activation::Identity {
        return Ok(y);
    }
    let zero = model.add_const("zero", tensor4(&[[[[0f32]]]]))?;
    Ok(match activation {
        Activation::Identity => y,
        Activation::Relu => model.wire_node("relu", max(), &[y, zero])?[0],
        Activation::Elu => {
            let one = model.add_const("one", tensor4(&[[[[1f32]]]]))?;
            let e = model.wire_node("elu.exp", exp(), &[y])?[0];
            let minus_one = model.wire_node("elu.minus_one", sub(), &[e, one])?[0];
            let test = model.wire_node("elu.test", TypedBinOp(comp_lt(), None), &[zero, y])?[0];
            model.wire_node("elu.iff", Iff, &[test, y, minus_one])?[0]
        }
    })
}
