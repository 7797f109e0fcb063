//! Property test of the lowering: random one-convolution models go through
//! [`lower_convolutions`] on every path and are checked against the naive reference, with an
//! error bound per path:
//! - tract and fp32: f32 arithmetic, any summation order: |err| <= (K + 4) eps * S, where K is
//!   the reduction length, eps = 2^-23 and S = sum |w x| + |b| is the element's output scale.
//! - bf16: inputs and weights rounded to bf16 (8 significant bits: relative 2^-8 each), then f32
//!   arithmetic: |err| <= (2^-7 + 2^-16 + (K + 4) eps) * S.
//! - int8: activations on a per-tensor step s_a, clamped to +-127 steps; weights on a
//!   per-channel step s_w = max |w| / 127; exact i32 sums. An activation is off by
//!   e = max(s_a / 2, |x| - 127 s_a) (half a step, or what the clamp cuts), a weight by s_w / 2,
//!   so a term by at most e (|w| + s_w / 2) + |x| s_w / 2; their sum Q plus (K + 8) eps (S + Q)
//!   for the f32 rescale. An int8 model without a scale for the convolution runs on the float
//!   fallback and is held to its bound.
//! - after an ELU, which is 1-Lipschitz, the same bound plus EXP_ERR for its exponential.
//!
//! Varied: channels, input size, kernel size (1 to 5, each axis), stride, zero padding, a reflect
//! Pad before the convolution (absorbed by the lowering where it can be), a ReLU or an ELU after
//! it (fused by the lowering: none of its nodes may be left), a
//! per-channel or a scalar bias, the input scale and, for int8, the calibrated scale (from a
//! quarter of max |x|, which clamps the largest inputs, to twice it) and whether there is one.
//! Convolutions the lowering must leave to tract (groups, unequal strides, asymmetric padding)
//! must stay exactly tract's; one whose stride the declutter turns into a downsample is lowered
//! with the stride it leaves, and a 1x1 unpadded one, which the declutter turns into a matrix
//! product after a downsample of each strided axis, is lowered with its own stride where both
//! axes share it.
//! Every case runs with 1 and 2 threads, which must agree bitwise. A path this CPU lacks is
//! reported as skipped and checked only for being absent (nothing lowered, tract's output).

use std::sync::OnceLock;

use super::reference::{conv_model, lacks, padded, reference, values, Spec};
use super::{lower_convolutions, Activation, ActivationScales, ConvPath, Geometry};

use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestCaseError, TestRng, TestRunner};
use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::logic::Iff;

const PATHS: [ConvPath; 4] = [ConvPath::Tract, ConvPath::Fp32, ConvPath::Bf16, ConvPath::Int8];
/// Cases per run and the seed, unless `PPGEO_CONV_PROPTEST_CASES` / `PPGEO_CONV_PROPTEST_SEED` say
/// otherwise (a fixed seed: a run is reproducible).
const CASES: u32 = 256;
const SEED: u64 = 0x5eed_c0de;
/// At most this many multiply-adds per case (cout * ho * wo * K), so that a run stays short.
const BUDGET: usize = 1 << 21;
const EPS: f32 = f32::EPSILON;
/// tract-linalg's exp (what the ELU's exp(x) - 1 reads, in (-1, 0]) against f64's: absolute.
const EXP_ERR: f32 = 4.0 * EPS;

#[derive(Clone, Debug)]
struct Case {
    spec: Spec,
    seed: u64,
    /// Inputs are uniform in +-input_scale.
    input_scale: f32,
    /// int8: the activation scale is max |x| * headroom / 127 (below 1: the largest inputs clamp).
    headroom: f32,
    /// int8: whether the convolution has a calibrated scale (else it runs on the float fallback).
    calibrated: bool,
}

impl Case {
    fn k(&self) -> usize {
        self.spec.cin / self.spec.group * self.spec.kh * self.spec.kw
    }

    /// The axes tract's declutter turns into a downsample (every s-th row or column, then
    /// stride 1): a 1-wide kernel with a stride s > 1 and no padding on that axis.
    fn downsampled(&self) -> [bool; 2] {
        let s = &self.spec;
        let k = [s.kh, s.kw];
        [0, 1].map(|a| k[a] == 1 && s.stride[a] > 1 && s.pad_before[a] == 0 && s.pad_after[a] == 0)
    }

    /// The strides of the convolution the declutter leaves.
    fn strides(&self) -> [usize; 2] {
        let d = self.downsampled();
        [0, 1].map(|a| if d[a] { 1 } else { self.spec.stride[a] })
    }

    /// Whether the naive reference (one group, one stride, one symmetric padding) covers the
    /// convolution the declutter leaves.
    fn has_reference(&self) -> bool {
        let (s, st) = (&self.spec, self.strides());
        s.group == 1 && st[0] == st[1] && s.pad_before == s.pad_after && s.pad_before[0] == s.pad_before[1]
    }

    /// Whether the lowering must take the convolution: all the reference covers. A 1x1
    /// unpadded one, which the declutter turns into a matrix product (after a downsample of each
    /// strided axis), is taken where both axes have one stride, and left to tract where only one
    /// axis is strided or the two strides differ.
    fn lowered(&self) -> bool {
        let s = &self.spec;
        let einsum = s.kh == 1 && s.kw == 1 && self.strides() == [1, 1] && s.pad_before == [0, 0];
        self.has_reference() && (!einsum || s.stride[0] == s.stride[1])
    }
}

/// A plain case: one group, square stride, symmetric padding.
#[allow(clippy::too_many_arguments)]
fn plain(
    cin: usize,
    cout: usize,
    h: usize,
    w: usize,
    k: (usize, usize),
    stride: usize,
    pad: usize,
    reflect: usize,
    activation: Activation,
    seed: u64,
) -> Case {
    Case {
        spec: Spec {
            cin,
            cout,
            h,
            w,
            kh: k.0,
            kw: k.1,
            stride: [stride; 2],
            pad_before: [pad; 2],
            pad_after: [pad; 2],
            group: 1,
            reflect,
            activation,
            scalar_bias: false,
        },
        seed,
        input_scale: 1.0,
        headroom: 1.0,
        calibrated: true,
    }
}

fn cases() -> impl Strategy<Value = Case> {
    let shape = (1usize..=64, 1usize..=72, 1usize..=24, 1usize..=32, 1usize..=5, 1usize..=5);
    let activations = prop_oneof![Just(Activation::Identity), Just(Activation::Relu), Just(Activation::Elu)];
    let conv = (1usize..=3, 0usize..=2, 0u8..8, 0usize..=2, activations);
    let values = (any::<u64>(), -2f32..1.0, 0.25f32..2.0, 0u8..8);
    (shape, conv, values).prop_map(
        |(
            (cin, cout, h, w, kh, kw),
            (stride, pad, variant, reflect, activation),
            (seed, log_scale, headroom, uncalibrated),
        )| {
            let mut s = Spec {
                cin,
                cout,
                h,
                w,
                kh,
                kw,
                stride: [stride; 2],
                pad_before: [pad; 2],
                pad_after: [pad; 2],
                group: 1,
                reflect: 0,
                activation,
                scalar_bias: seed >> 61 == 0,
            };
            // One case in eight each: what the lowering must leave to tract.
            match variant {
                0 if cin % 2 == 0 && cout % 2 == 0 => s.group = 2,
                1 => s.stride[1] = stride % 3 + 1,
                2 => s.pad_after[(seed % 2) as usize] += 1,
                _ => {}
            }
            // A reflect Pad in one case in three (ONNX needs it narrower than the input).
            if seed % 3 == 0 {
                s.reflect = reflect.min(h - 1).min(w - 1);
            }
            let (hi, wi) = s.conv_input_hw();
            s.kh = s.kh.min(hi + s.pad_before[0] + s.pad_after[0]);
            s.kw = s.kw.min(wi + s.pad_before[1] + s.pad_after[1]);
            let (ho, wo) = s.out_hw();
            let k = cin / s.group * s.kh * s.kw;
            let max_cout = (BUDGET / (ho * wo * k)).max(s.group) / s.group * s.group;
            s.cout = s.cout.min(max_cout);
            Case { spec: s, seed, input_scale: 10f32.powf(log_scale), headroom, calibrated: uncalibrated != 0 }
        },
    )
}

fn executor(threads: usize) -> RunOptions {
    static TWO: OnceLock<multithread::Executor> = OnceLock::new();
    let executor = if threads <= 1 {
        multithread::Executor::SingleThread
    } else {
        TWO.get_or_init(|| multithread::Executor::multithread(2)).clone()
    };
    RunOptions { executor: Some(executor), ..Default::default() }
}

/// Optimises and runs `model` as `Network::load` does, on `threads` threads.
fn run(model: TypedModel, threads: usize, x: &Tensor) -> TractResult<Vec<f32>> {
    let plan = model.into_optimized()?.into_runnable_with_options(&executor(threads))?;
    let out = plan.run(tvec![x.clone().into_tvalue()])?;
    Ok(out[0].try_as_plain_ram()?.as_slice::<f32>()?.to_vec())
}

/// What a path computes a convolution with (int8 without a scale: the float fallback).
fn effective(path: ConvPath, c: &Case) -> ConvPath {
    match path {
        ConvPath::Int8 if !c.calibrated => ConvPath::float_fallback(),
        p => p,
    }
}

/// The reference output, the output scale S and the per-element bound for each path.
struct Expected {
    want: Vec<f32>,
    bound_fp32: Vec<f32>,
    bound_bf16: Vec<f32>,
    bound_int8: Vec<f32>,
}

fn expected(c: &Case, x: &[f32], w: &[f32], b: &[f32], act_scale: f32) -> Expected {
    let s = &c.spec;
    // The reflect Pad and the downsampled axes written out; the convolution's own padding is zeros.
    let (hi, wi) = s.conv_input_hw();
    let d = c.downsampled().map(|d| d as usize);
    let (sy, sx) = (1 + d[0] * (s.stride[0] - 1), 1 + d[1] * (s.stride[1] - 1));
    let (hd, wd) = (hi.div_ceil(sy), wi.div_ceil(sx));
    let mirror = Geometry { h: s.h, w: s.w, kh: 1, kw: 1, stride: 1, pad: s.reflect, batched: true, reflect: true };
    let xr: Vec<f32> = (0..s.cin)
        .flat_map(|ch| (0..hd).flat_map(move |y| (0..wd).map(move |xx| (ch, y, xx))))
        .map(|(ch, y, xx)| padded(x, &mirror, ch, (y * sy) as isize, (xx * sx) as isize))
        .collect();
    let g = Geometry {
        h: hd,
        w: wd,
        kh: s.kh,
        kw: s.kw,
        stride: c.strides()[0],
        pad: s.pad_before[0],
        batched: true,
        reflect: false,
    };
    let (cin, cout) = (s.cin, s.cout);
    let want = reference(&xr, w, b, cin, cout, &g, s.activation, |_, t| {
        t.iter().map(|&(a, v)| a as f64 * v as f64).sum::<f64>() as f32
    });
    let abs_b: Vec<f32> = b.iter().map(|v| v.abs()).collect();
    let scale = reference(&xr, w, &abs_b, cin, cout, &g, Activation::Identity, |_, t| {
        t.iter().map(|&(a, v)| (a * v).abs()).sum()
    });
    let sw: Vec<f32> = w.chunks_exact(c.k()).map(|r| r.iter().fold(0f32, |m, v| m.max(v.abs())) / 127.0).collect();
    let zeros = vec![0f32; cout];
    let quant = reference(&xr, w, &zeros, cin, cout, &g, Activation::Identity, |o, t| {
        t.iter()
            .map(|&(a, v)| {
                let e = (act_scale / 2.0).max(v.abs() - 127.0 * act_scale);
                e * (a.abs() + sw[o] / 2.0) + v.abs() * sw[o] / 2.0
            })
            .sum()
    });
    let k = c.k() as f32;
    let bound_fp32 = scale.iter().map(|&s| (k + 4.0) * EPS * s).collect();
    let bound_bf16 = scale.iter().map(|&s| (2f32.powi(-7) + 2f32.powi(-16) + (k + 4.0) * EPS) * s).collect();
    let bound_int8 = scale.iter().zip(&quant).map(|(&s, &q)| q + (k + 8.0) * EPS * (s + q)).collect();
    Expected { want, bound_fp32, bound_bf16, bound_int8 }
}

fn check(c: &Case) -> Result<(), TestCaseError> {
    let s = &c.spec;
    let k = c.k();
    let x = values(s.cin * s.h * s.w, c.seed, c.input_scale);
    let w = values(s.weights_len(), c.seed ^ 0x9e37_79b9, 1.0 / (k as f32).sqrt());
    let mut b = values(s.cout, c.seed ^ 0x7f4a_7c15, 0.1 * c.input_scale);
    if s.scalar_bias {
        b = vec![b[0]; s.cout];
    }
    let max_x = x.iter().fold(0f32, |m, v| m.max(v.abs()));
    let act_scale = max_x * c.headroom / 127.0;
    let mut scales = ActivationScales::new();
    if c.calibrated {
        scales.insert("conv".into(), act_scale);
    }
    let fail = |e: TractError| TestCaseError::fail(format!("{e:?}"));
    let base = conv_model(s, &w, &b).map_err(fail)?;
    let input = tensor1(&x).into_shape(&[1, s.cin, s.h, s.w]).map_err(fail)?;
    let tract = run(base.clone(), 1, &input).map_err(fail)?;
    let (ho, wo) = s.out_hw();
    prop_assert_eq!(tract.len(), s.cout * ho * wo, "output size");
    let expected = c.has_reference().then(|| expected(c, &x, &w, &b, act_scale));
    for path in PATHS {
        let mut outs = vec![];
        for threads in [1, 2] {
            let mut model = base.clone();
            let lowered = lower_convolutions(&mut model, path, threads, &scales).map_err(fail)?;
            let want = usize::from(path != ConvPath::Tract && path.available() && c.lowered());
            prop_assert_eq!(lowered, want, "{:?}: convolutions lowered", path);
            if lowered == 1 {
                // The reflect Pad is absorbed into an unpadded convolution it feeds directly (ONNX
                // keeps it narrower than the input, which is all the lowering needs).
                let pad_left = model.nodes().iter().any(|n| n.name == "pad");
                let absorbable = s.reflect > 0
                    && s.pad_before[0] == 0
                    && c.downsampled() == [false, false]
                    && s.h > s.reflect
                    && s.w > s.reflect;
                prop_assert_eq!(pad_left, s.reflect > 0 && !absorbable, "{:?}: reflect Pad left in the model", path);
                let elu_left = model.nodes().iter().any(|n| n.op_is::<Iff>());
                prop_assert!(!elu_left, "{:?}: ELU left in the model", path);
            }
            outs.push(run(model, threads, &input).map_err(fail)?);
        }
        prop_assert!(
            outs[0].iter().zip(&outs[1]).all(|(a, b)| a.to_bits() == b.to_bits()),
            "{:?}: 1 and 2 threads differ",
            path
        );
        let got = &outs[0];
        if !path.available() || !c.lowered() {
            // Tract's convolution, or the lowering left it to tract: exactly tract's.
            prop_assert!(
                got.iter().zip(&tract).all(|(a, b)| a.to_bits() == b.to_bits()),
                "{:?}: not tract's output",
                path
            );
        }
        let Some(e) = &expected else { continue };
        if !path.available() {
            continue;
        }
        let bound = match effective(path, c) {
            ConvPath::Bf16 => &e.bound_bf16,
            ConvPath::Int8 => &e.bound_int8,
            _ => &e.bound_fp32,
        };
        let exp_err = if s.activation == Activation::Elu { EXP_ERR } else { 0.0 };
        for (i, ((&g, &r), &tol)) in got.iter().zip(&e.want).zip(bound).enumerate() {
            let tol = tol + exp_err;
            prop_assert!(
                (g - r).abs() <= tol,
                "{:?} (computed as {:?}) at {}: {} vs reference {} (|err| {:e} > bound {:e})",
                path,
                effective(path, c),
                i,
                g,
                r,
                (g - r).abs(),
                tol
            );
        }
    }
    Ok(())
}

fn check_named(c: Case) {
    for path in PATHS {
        lacks(path);
    }
    if let Err(e) = check(&c) {
        panic!("{c:?}: {e}");
    }
}

#[test]
fn lowering_matches_the_reference_on_random_convolutions() {
    for path in PATHS {
        lacks(path);
    }
    let env = |name: &str| std::env::var(name).ok().and_then(|s| s.parse::<u64>().ok());
    let seed = env("PPGEO_CONV_PROPTEST_SEED").unwrap_or(SEED);
    let n = env("PPGEO_CONV_PROPTEST_CASES").map_or(CASES, |n| n as u32);
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    let config = Config { cases: n, failure_persistence: None, max_shrink_iters: 512, ..Config::default() };
    let mut runner = TestRunner::new_with_rng(config, TestRng::from_seed(RngAlgorithm::ChaCha, &key));
    if let Err(e) = runner.run(&cases(), |c| check(&c)) {
        panic!("seed {seed}: {e}");
    }
}

/// Few output columns and many channels: the rows are split over the threads, one shared B.
#[test]
fn many_channels_few_columns() {
    check_named(plain(24, 72, 5, 6, (3, 3), 1, 1, 0, Activation::Relu, 1));
}

/// Many columns and a long K: B is packed in several chunks per thread.
#[test]
fn long_reduction_many_columns() {
    check_named(plain(40, 3, 20, 24, (5, 5), 1, 2, 0, Activation::Identity, 2));
}

/// DepthNet's decoder: a reflect Pad of 1 and an unpadded 3x3, absorbed, then an ELU, fused.
#[test]
fn reflect_pad_absorbed() {
    check_named(plain(16, 20, 9, 13, (3, 3), 1, 0, 1, Activation::Elu, 3));
}

/// A 1x1 output from a kernel as large as the padded input.
#[test]
fn one_output_pixel() {
    check_named(plain(7, 9, 3, 3, (5, 5), 2, 1, 0, Activation::Identity, 4));
}

/// Found by the property test (its first bf16 bound allowed half a bf16 step per operand, 2^-9,
/// where rounding to 8 significant bits costs up to 2^-8): the path matches bf16 arithmetic
/// exactly, and its error reaches past the old bound.
#[test]
fn bf16_rounds_both_operands_by_up_to_2_pow_minus_8() {
    let mut c = plain(1, 2, 2, 22, (5, 3), 1, 2, 0, Activation::Identity, 7426851885645065305);
    c.input_scale = 3.0748181;
    c.calibrated = false;
    check_named(c);
}

/// Found by the property test: tract's declutter turns an unpadded 1-wide axis with stride 3 into
/// a downsample, leaving a unit-stride convolution that the lowering then takes.
#[test]
fn strided_1_wide_axis_is_lowered_after_the_downsample() {
    let mut c = plain(1, 1, 1, 2, (1, 2), 1, 0, 0, Activation::Identity, 0);
    c.spec.stride = [3, 1];
    c.calibrated = false;
    check_named(c);
}

/// ResNet's downsample: a 1x1 stride-2 convolution, which the declutter leaves as a Downsample of
/// each axis and a matrix product, is lowered as one strided convolution (odd sizes: the last
/// row and column are kept); and a 1x1 unit-stride one, the matrix product alone.
#[test]
fn pointwise_convolutions_are_lowered_through_the_matrix_product() {
    check_named(plain(24, 40, 9, 13, (1, 1), 2, 0, 0, Activation::Identity, 5));
    check_named(plain(16, 8, 6, 20, (1, 1), 1, 0, 0, Activation::Relu, 6));
}

/// Found by the property test: with one input or output channel the declutter leaves the weights
/// a vector (EinSum `NIHW,I->NOHW` or `NIHW,O->NOHW`), or a scalar with both; that matrix product
/// is lowered too.
#[test]
fn pointwise_convolution_with_one_channel_is_lowered() {
    for (cin, cout) in [(2, 1), (1, 2), (1, 1)] {
        let mut c = plain(cin, cout, 1, 1, (1, 1), 1, 0, 0, Activation::Identity, 0);
        c.spec.scalar_bias = true;
        c.headroom = 0.25;
        c.calibrated = false;
        check_named(c);
    }
    check_named(plain(8, 1, 5, 7, (1, 1), 2, 0, 0, Activation::Elu, 1));
    check_named(plain(1, 6, 5, 7, (1, 1), 2, 0, 0, Activation::Relu, 2));
}

/// Found by the property test: a reflect Pad before a 1x1 unit-stride convolution (a matrix
/// product after the declutter) is absorbed as before any other.
#[test]
fn reflect_pad_before_a_pointwise_convolution_is_absorbed() {
    let mut c = plain(1, 1, 2, 2, (1, 1), 1, 0, 1, Activation::Identity, 5121085409443736535);
    c.headroom = 0.25;
    c.calibrated = false;
    check_named(c);
    check_named(plain(6, 4, 5, 7, (1, 1), 1, 0, 2, Activation::Elu, 3));
}
