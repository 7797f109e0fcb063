//! [`FastMaxPool`]: 2-D max pooling (ResNet's 3x3 stride-2 pool after the stem) over the
//! convolutions' team, in place of tract's single-threaded one.
//!
//! Why: on the int8 path the stem's pool took 5-6 % of the encoder, all of it on one thread,
//! between two convolutions that use every thread. Here each thread takes a share of the
//! channels. Each input row is folded along its columns once (a stride-2 row through even/odd
//! deinterleaving at the CPU's vector width), and each output row folds the kh rows of those.
//!
//! The result is tract's bit for bit: tract starts each output at `f32::MIN` and takes the
//! window's taps in order (rows, then columns) with `if out < v { v }`, so NaN taps are skipped
//! and ties (+0 and -0) keep the first tap. That fold keeps the first of the maximal taps, so
//! folding each row from `f32::MIN` and then the rows in order keeps the same one. The vector
//! folds read a padded tap as `f32::MIN` (masked loads): a no-op for the fold, as skipping it is.

use std::fmt;
use std::sync::{Arc, Mutex};

use super::table::{self, Simd};
use super::team::{run_parts, Team};
use super::Geometry;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;

/// One max pool: `channels` planes of `g` (kernel kh x kw, one stride and one zero-cost padding
/// for both axes: padded taps are skipped, not zeros).
pub struct MaxPool2d {
    channels: usize,
    g: Geometry,
    team: Option<Arc<Team>>,
    /// The widest vectors the CPU has within `PPGEO_ISA` (None: the portable fold only).
    simd: Option<Simd>,
    /// Per part: every input row of a plane folded along its columns.
    scratch: Vec<Mutex<Vec<f32>>>,
}

impl MaxPool2d {
    pub(super) fn new(channels: usize, g: Geometry, team: Option<Arc<Team>>) -> Self {
        let parts = team.as_ref().map_or(1, |t| t.size());
        let (_, wo) = g.out_hw();
        let scratch = (0..parts).map(|_| Mutex::new(vec![0.0; g.h * wo])).collect();
        MaxPool2d { channels, g, team, simd: table::widest_simd(), scratch }
    }

    /// `input`: [1, channels, h, w] (or without the batch axis). Returns the pooled tensor.
    pub(super) fn run(&self, input: &[f32]) -> TractResult<Tensor> {
        let g = self.g;
        let (plane_in, (ho, wo)) = (g.h * g.w, g.out_hw());
        ensure!(
            input.len() == self.channels * plane_in,
            "max pool input has {} values, expected {}",
            input.len(),
            self.channels * plane_in
        );
        let out = unsafe { Tensor::uninitialized::<f32>(&g.out_shape(self.channels))? };
        let out_base = unsafe { out.as_ptr_unchecked::<f32>() as usize };
        let parts = self.scratch.len().min(self.channels).max(1);
        let work = |part: usize| -> TractResult<()> {
            let mut scratch = self.scratch[part].lock().unwrap_or_else(|p| p.into_inner());
            for c in self.channels * part / parts..self.channels * (part + 1) / parts {
                // SAFETY: each part writes the output planes of its own channels only.
                let plane = unsafe { std::slice::from_raw_parts_mut((out_base as *mut f32).add(c * ho * wo), ho * wo) };
                pool_plane(self.simd, &input[c * plane_in..][..plane_in], plane, &g, &mut scratch);
            }
            Ok(())
        };
        run_parts(self.team.as_deref(), parts, &work)?;
        Ok(out)
    }
}

/// One channel: `out` [ho, wo] from `x` [h, w], at the CPU's vector width: the portable code
/// compiled for AVX-512 or AVX2 (the crate's baseline is SSE2), with their stride-2 row folds.
fn pool_plane(simd: Option<Simd>, x: &[f32], out: &mut [f32], g: &Geometry, scratch: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f,avx512bw,avx2,fma")]
        unsafe fn wide(x: &[f32], out: &mut [f32], g: &Geometry, scratch: &mut [f32]) {
            // SAFETY: the caller checked the CPU has AVX-512 F/BW.
            pool_plane_with(
                x,
                out,
                g,
                scratch,
                |row, o| {
                    unsafe { super::avx512::max_row_stride2(row, g.pad, g.kw, o) };
                    true
                },
                |o, v| unsafe { super::avx512::max_into(o, v) },
            )
        }
        #[target_feature(enable = "avx2,fma")]
        unsafe fn narrow(x: &[f32], out: &mut [f32], g: &Geometry, scratch: &mut [f32]) {
            // SAFETY: the caller checked the CPU has AVX2.
            pool_plane_with(
                x,
                out,
                g,
                scratch,
                |row, o| {
                    unsafe { super::avx2::max_row_stride2(row, g.pad, g.kw, o) };
                    true
                },
                |o, v| unsafe { super::avx2::max_into(o, v) },
            )
        }
        // SAFETY: `simd` is what the CPU has (`table::widest_simd`).
        match simd {
            Some(Simd::Avx512) => return unsafe { wide(x, out, g, scratch) },
            Some(Simd::Avx2) => return unsafe { narrow(x, out, g, scratch) },
            None => {}
        }
    }
    let _ = simd;
    pool_plane_with(x, out, g, scratch, |_, _| false, max_into)
}

/// o[i] = the fold of (o[i], v[i]): `if o < v { v }`.
fn max_into(o: &mut [f32], v: &[f32]) {
    for (o, &v) in o.iter_mut().zip(v) {
        *o = if *o < v { v } else { *o };
    }
}

/// The pool of one plane. `stride2(row, out)` folds an input row's stride-2 windows into `out`
/// where it can (true); otherwise they are folded here, alike. `rows(o, v)` is [`max_into`].
#[inline(always)]
fn pool_plane_with(
    x: &[f32],
    out: &mut [f32],
    g: &Geometry,
    folded: &mut [f32],
    stride2: impl Fn(&[f32], &mut [f32]) -> bool,
    rows: impl Fn(&mut [f32], &[f32]),
) {
    let (_, wo) = g.out_hw();
    // Each input row folded along its columns: folded[y * wo + ox] over row y's window at ox.
    for (row, cols) in x.chunks_exact(g.w).zip(folded.chunks_exact_mut(wo)) {
        if g.stride == 2 && stride2(row, cols) {
            continue;
        }
        for (ox, c) in cols.iter_mut().enumerate() {
            let mut m = f32::MIN;
            for kx in 0..g.kw {
                if let Some(&v) = (ox * g.stride + kx).checked_sub(g.pad).and_then(|ix| row.get(ix)) {
                    m = if m < v { v } else { m };
                }
            }
            *c = m;
        }
    }
    // Each output row: its window's folded rows, in order.
    for (oy, orow) in out.chunks_exact_mut(wo).enumerate() {
        orow.fill(f32::MIN);
        for ky in 0..g.kh {
            let Some(iy) = (oy * g.stride + ky).checked_sub(g.pad).filter(|&iy| iy < g.h) else { continue };
            rows(orow, &folded[iy * wo..][..wo]);
        }
    }
}

/// The tract op standing in for a max pool.
#[derive(Clone)]
pub struct FastMaxPool {
    pub(super) pool: Arc<MaxPool2d>,
}

impl fmt::Debug for FastMaxPool {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        let g = self.pool.g;
        write!(f, "FastMaxPool({} channels, {}x{}/{} pad {})", self.pool.channels, g.kh, g.kw, g.stride, g.pad)
    }
}

ppgeo_op!(FastMaxPool, "PpgeoMaxPool", pool);

impl EvalOp for FastMaxPool {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let out = self.pool.run(inputs[0].try_as_plain_ram()?.as_slice::<f32>()?)?;
        Ok(tvec!(out.into_tvalue()))
    }
}

impl TypedOp for FastMaxPool {
    fn output_facts(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        Ok(tvec!(f32::fact(self.pool.g.out_shape(self.pool.channels))))
    }

    as_op!();
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fastconv::reference::{f32s, simd_widths, values};

    /// The window's maximum the way tract takes it: from f32::MIN, taps in order, `out < v`.
    fn naive(x: &[f32], c: usize, g: &Geometry) -> Vec<f32> {
        let (ho, wo) = g.out_hw();
        let mut out = vec![f32::MIN; c * ho * wo];
        for ch in 0..c {
            for oy in 0..ho {
                for ox in 0..wo {
                    let o = &mut out[(ch * ho + oy) * wo + ox];
                    for ky in 0..g.kh {
                        for kx in 0..g.kw {
                            let (iy, ix) = (
                                (oy * g.stride + ky) as isize - g.pad as isize,
                                (ox * g.stride + kx) as isize - g.pad as isize,
                            );
                            if (0..g.h as isize).contains(&iy) && (0..g.w as isize).contains(&ix) {
                                let v = x[(ch * g.h + iy as usize) * g.w + ix as usize];
                                *o = if *o < v { v } else { *o };
                            }
                        }
                    }
                }
            }
        }
        out
    }

    /// Bit for bit against the naive pool, portable and at each vector width: the stem's 3x3/2
    /// pad 1 at odd and even sizes (wider than one vector too), 2x2/2, 3x3/1, stride 3, NaN and
    /// -0.0 taps, one and two threads.
    #[test]
    fn matches_the_naive_pool_bit_for_bit() {
        let team = Some(Arc::new(Team::new(2).unwrap()));
        let widths = simd_widths("max pool");
        for (c, h, w, k, stride, pad) in [
            (5, 12, 16, 3, 2, 1),
            (3, 9, 11, 3, 2, 1),
            (2, 6, 75, 3, 2, 1),
            (4, 8, 8, 2, 2, 0),
            (2, 7, 9, 3, 1, 1),
            (3, 10, 13, 3, 3, 1),
        ] {
            let g = Geometry { h, w, kh: k, kw: k, stride, pad, batched: true, reflect: false };
            let mut x = values(c * h * w, 7, 1.0);
            x[3] = f32::NAN;
            x[w + 1] = -0.0;
            x[w + 2] = 0.0;
            let want = naive(&x, c, &g);
            for t in [None, team.clone()] {
                for &simd in &widths {
                    let mut pool = MaxPool2d::new(c, g, t.clone());
                    pool.simd = simd;
                    let got = pool.run(&x).unwrap();
                    let got = f32s(&got);
                    assert_eq!(got.len(), want.len());
                    for (i, (a, e)) in got.iter().zip(&want).enumerate() {
                        assert_eq!(a.to_bits(), e.to_bits(), "{g:?} {simd:?} at {i}: {a} vs {e}");
                    }
                }
            }
        }
    }
}
