//! [`FastMaxPool`]: 2-D max pooling (ResNet's 3x3 stride-2 pool after the stem) over the
//! convolutions' team, in place of tract's single-threaded one.
//!
//! Why: on the int8 path the stem's pool took 5-6 % of the encoder, all of it on one thread,
//! between two convolutions that use every thread. Here each thread takes a share of the
//! channels, and a stride-2 row is split once into its even and odd columns so that every tap
//! is a contiguous run the compiler vectorises.
//!
//! The result is tract's bit for bit: each output starts at `f32::MIN` and takes the window's
//! taps in tract's order (rows, then columns) with tract's comparison (`if out < v { v }`), so
//! NaN taps are skipped and ties keep the first tap, as there.

use std::fmt;
use std::sync::{Arc, Mutex};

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
    /// Per part: one input plane split by column phase (stride 1: unused).
    phases: Vec<Mutex<Vec<f32>>>,
}

impl MaxPool2d {
    pub(super) fn new(channels: usize, g: Geometry, team: Option<Arc<Team>>) -> Self {
        let parts = team.as_ref().map_or(1, |t| t.size());
        let plane = if g.stride > 1 { g.w.div_ceil(g.stride) * g.stride * g.h } else { 0 };
        let phases = (0..parts).map(|_| Mutex::new(vec![0.0; plane])).collect();
        MaxPool2d { channels, g, team, phases }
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
        let parts = self.phases.len().min(self.channels).max(1);
        let work = |part: usize| -> TractResult<()> {
            let mut phases = self.phases[part].lock().unwrap_or_else(|p| p.into_inner());
            for c in self.channels * part / parts..self.channels * (part + 1) / parts {
                // SAFETY: each part writes the output planes of its own channels only.
                let plane = unsafe { std::slice::from_raw_parts_mut((out_base as *mut f32).add(c * ho * wo), ho * wo) };
                pool_plane(&input[c * plane_in..][..plane_in], plane, &g, &mut phases);
            }
            Ok(())
        };
        run_parts(self.team.as_deref(), parts, &work)?;
        Ok(out)
    }
}

/// One channel: `out` [ho, wo] from `x` [h, w]. `phases`: room for the plane split by column
/// phase (stride > 1).
fn pool_plane(x: &[f32], out: &mut [f32], g: &Geometry, phases: &mut [f32]) {
    let (_, wo) = g.out_hw();
    let s = g.stride;
    // Phase r of row y holds its columns r, r + s, r + 2s, ..., at phases[(r * h + y) * len..].
    let len = g.w.div_ceil(s);
    let phase_len = |r: usize| g.w.saturating_sub(r).div_ceil(s);
    if s > 1 {
        split_phases(x, phases, g.w, s, len);
    }
    for (oy, orow) in out.chunks_exact_mut(wo).enumerate() {
        orow.fill(f32::MIN);
        for ky in 0..g.kh {
            let Some(iy) = (oy * s + ky).checked_sub(g.pad).filter(|&iy| iy < g.h) else { continue };
            for kx in 0..g.kw {
                // Tap kx of output column ox is input column ox * s + t: column ox + q of phase r.
                let t = kx as isize - g.pad as isize;
                let (q, r) = (t.div_euclid(s as isize), t.rem_euclid(s as isize) as usize);
                let taps: &[f32] =
                    if s == 1 { &x[iy * g.w..][..g.w] } else { &phases[(r * g.h + iy) * len..][..phase_len(r)] };
                let lo = (-q).max(0) as usize;
                let hi = (taps.len() as isize - q).clamp(0, wo as isize) as usize;
                if lo >= hi {
                    continue;
                }
                let taps = &taps[(lo as isize + q) as usize..];
                for (o, &v) in orow[lo..hi].iter_mut().zip(taps) {
                    *o = if *o < v { v } else { *o };
                }
            }
        }
    }
}

/// Every row of `x` (rows of `w`) split by column phase: phase r of row y at (r * h + y) * len.
fn split_phases(x: &[f32], phases: &mut [f32], w: usize, s: usize, len: usize) {
    let h = x.len() / w;
    for (y, row) in x.chunks_exact(w).enumerate() {
        if s == 2 {
            // The stem's pool: pairs, which the compiler turns into shuffles.
            let (even, odd) = phases.split_at_mut(h * len);
            let (e, o) = (&mut even[y * len..][..len], &mut odd[y * len..][..len]);
            for ((e, o), pair) in e.iter_mut().zip(o.iter_mut()).zip(row.chunks_exact(2)) {
                (*e, *o) = (pair[0], pair[1]);
            }
            if w % 2 == 1 {
                e[len - 1] = row[w - 1];
            }
        } else {
            for (i, &v) in row.iter().enumerate() {
                phases[((i % s) * h + y) * len + i / s] = v;
            }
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

impl PartialEq for FastMaxPool {
    fn eq(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.pool, &other.pool)
    }
}

impl Eq for FastMaxPool {}

impl Op for FastMaxPool {
    fn name(&self) -> StaticName {
        "PpgeoMaxPool".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!("{self:?}")])
    }

    op_as_typed_op!();
}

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
    use crate::fastconv::reference::{f32s, values};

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

    /// Bit for bit against the naive pool: the stem's 3x3/2 pad 1 at odd and even sizes, 2x2/2,
    /// 3x3/1, stride 3, NaN and -0.0 taps, one and two threads.
    #[test]
    fn matches_the_naive_pool_bit_for_bit() {
        let team = Some(Arc::new(Team::new(2).unwrap()));
        for (c, h, w, k, stride, pad) in
            [(5, 12, 16, 3, 2, 1), (3, 9, 11, 3, 2, 1), (4, 8, 8, 2, 2, 0), (2, 7, 9, 3, 1, 1), (3, 10, 13, 3, 3, 1)]
        {
            let g = Geometry { h, w, kh: k, kw: k, stride, pad, batched: true, reflect: false };
            let mut x = values(c * h * w, 7, 1.0);
            x[3] = f32::NAN;
            x[w + 1] = -0.0;
            x[w + 2] = 0.0;
            let want = naive(&x, c, &g);
            for t in [None, team.clone()] {
                let got = MaxPool2d::new(c, g, t).run(&x).unwrap();
                let got = f32s(&got);
                assert_eq!(got.len(), want.len());
                for (i, (a, e)) in got.iter().zip(&want).enumerate() {
                    assert_eq!(a.to_bits(), e.to_bits(), "{g:?} at {i}: {a} vs {e}");
                }
            }
        }
    }
}
