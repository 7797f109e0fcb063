//! [`FastNormalize`]: a network's input normalisation, (x - mean[c]) * (1 / std[c]) over each
//! channel plane, on the convolutions' team and at the CPU's vector width, in place of tract's
//! Sub and Mul.
//!
//! Why: tract runs the two as one broadcasting chain on one thread. For PoseNet's 6 x 160 x 320
//! input that took 0.16 ms at 1 thread on a Zen 5 core, 2.5 % of the int8 network, and it did
//! not shrink at 2 threads.
//!
//! The result is tract's bit for bit: the same two f32 operations per element, a subtraction
//! and then a product (never one fused multiply-add).

use std::fmt;
use std::sync::Arc;

use super::table::{self, Simd};
use super::team::{run_parts, Team};

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;

/// One normalisation: `shape` [1, C, H, W] or [C, H, W], each channel's mean and reciprocal.
pub struct Normalize {
    shape: TVec<usize>,
    mean: Vec<f32>,
    recip: Vec<f32>,
    team: Option<Arc<Team>>,
    simd: Option<Simd>,
}

impl Normalize {
    pub(super) fn new(shape: TVec<usize>, mean: Vec<f32>, recip: Vec<f32>, team: Option<Arc<Team>>) -> Self {
        Normalize { shape, mean, recip, team, simd: table::widest_simd() }
    }

    pub(super) fn run(&self, input: &[f32]) -> TractResult<Tensor> {
        let channels = self.mean.len();
        let plane = self.shape.iter().product::<usize>() / channels;
        ensure!(
            input.len() == channels * plane,
            "normalisation input has {} values, expected {}",
            input.len(),
            channels * plane
        );
        let out = unsafe { Tensor::uninitialized::<f32>(&self.shape)? };
        let out_base = unsafe { out.as_ptr_unchecked::<f32>() as usize };
        let parts = self.team.as_ref().map_or(1, |t| t.size()).min(channels);
        let work = |part: usize| -> TractResult<()> {
            for c in channels * part / parts..channels * (part + 1) / parts {
                // SAFETY: each part writes the planes of its own channels only.
                let o = unsafe { std::slice::from_raw_parts_mut((out_base as *mut f32).add(c * plane), plane) };
                normalize_plane(self.simd, &input[c * plane..][..plane], o, self.mean[c], self.recip[c]);
            }
            Ok(())
        };
        run_parts(self.team.as_deref(), parts, &work)?;
        Ok(out)
    }
}

/// out = (x - mean) * recip, compiled for AVX-512 or AVX2 where the CPU has them (the crate's
/// baseline is SSE2).
fn normalize_plane(simd: Option<Simd>, x: &[f32], out: &mut [f32], mean: f32, recip: f32) {
    #[inline(always)]
    fn any(x: &[f32], out: &mut [f32], mean: f32, recip: f32) {
        for (o, &x) in out.iter_mut().zip(x) {
            *o = (x - mean) * recip;
        }
    }
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f,avx2,fma")]
        unsafe fn wide(x: &[f32], out: &mut [f32], mean: f32, recip: f32) {
            any(x, out, mean, recip)
        }
        #[target_feature(enable = "avx2,fma")]
        unsafe fn narrow(x: &[f32], out: &mut [f32], mean: f32, recip: f32) {
            any(x, out, mean, recip)
        }
        // SAFETY: `simd` is what the CPU has (`table::widest_simd`).
        match simd {
            Some(Simd::Avx512) => return unsafe { wide(x, out, mean, recip) },
            Some(Simd::Avx2) => return unsafe { narrow(x, out, mean, recip) },
            None => {}
        }
    }
    let _ = simd;
    any(x, out, mean, recip)
}

/// The tract op standing in for the Sub and the Mul.
#[derive(Clone)]
pub struct FastNormalize {
    pub(super) norm: Arc<Normalize>,
}

impl fmt::Debug for FastNormalize {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        write!(f, "FastNormalize({} channels)", self.norm.mean.len())
    }
}

ppgeo_op!(FastNormalize, "PpgeoNormalize", norm);

impl EvalOp for FastNormalize {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let out = self.norm.run(inputs[0].try_as_plain_ram()?.as_slice::<f32>()?)?;
        Ok(tvec!(out.into_tvalue()))
    }
}

impl TypedOp for FastNormalize {
    fn output_facts(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        Ok(tvec!(f32::fact(&*self.norm.shape)))
    }

    as_op!();
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fastconv::reference::{run_model as run, simd_widths, values};
    use crate::fastconv::rewrite::lower_normalizations;
    use tract_onnx::tract_core::ops::math;

    /// The network's Sub then Mul by per-channel constants, as tract's declutter leaves them.
    fn normalisation(c: usize, h: usize, w: usize, mean: &[f32], recip: &[f32]) -> TypedModel {
        let mut m = TypedModel::default();
        let x = m.add_source("x", f32::fact([1, c, h, w])).unwrap();
        let mean = m.add_const("mean", tensor1(mean).into_shape(&[1, c, 1, 1]).unwrap()).unwrap();
        let recip = m.add_const("recip", tensor1(recip).into_shape(&[1, c, 1, 1]).unwrap()).unwrap();
        let t = m.wire_node("sub", math::sub(), &[x, mean]).unwrap()[0];
        let y = m.wire_node("mul", math::mul(), &[t, recip]).unwrap()[0];
        m.select_output_outlets(&[y]).unwrap();
        m
    }

    /// tract's bits, NaN, infinities and -0.0 included, lowered with one and two threads, and
    /// directly at every vector width the CPU has (the portable one too).
    #[test]
    fn matches_tracts_sub_and_mul_bit_for_bit() {
        let (c, h, w) = (6, 7, 45);
        let (mean, recip) = (values(c, 5, 0.5), values(c, 6, 4.0));
        let mut x = values(c * h * w, 7, 1.0);
        x[3] = f32::NAN;
        x[10] = f32::INFINITY;
        x[11] = -0.0;
        let input = tensor1(&x).into_shape(&[1, c, h, w]).unwrap();
        let want = run(normalisation(c, h, w, &mean, &recip), input.clone());
        let check = |got: &[f32], what: &str| {
            assert_eq!(got.len(), want.len());
            for (i, (a, e)) in got.iter().zip(&want).enumerate() {
                assert_eq!(a.to_bits(), e.to_bits(), "{what} at {i}: {a} vs {e}");
            }
        };
        for team in [None, Some(Arc::new(Team::new(2).unwrap()))] {
            let mut lowered = normalisation(c, h, w, &mean, &recip);
            assert_eq!(lower_normalizations(&mut lowered, team.clone()).unwrap(), 1);
            check(&run(lowered, input.clone()), "lowered");
            for simd in simd_widths("normalisation") {
                let mut norm = Normalize::new(tvec![1, c, h, w], mean.clone(), recip.clone(), team.clone());
                norm.simd = simd;
                let out = norm.run(&x).unwrap();
                check(out.try_as_plain_ram().unwrap().as_slice::<f32>().unwrap(), &format!("{simd:?}"));
            }
        }
    }
}
