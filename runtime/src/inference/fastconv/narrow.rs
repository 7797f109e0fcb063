//! The fp32 path's stride-1 convolutions with few output channels (DepthNet's last decoder
//! stages: 32 -> 16, 16 -> 16 and 16 -> 1 at up to full resolution), computed directly: output
//! pixels on the vector lanes, each weight broadcast, fused multiply-adds over the padded input.
//!
//! Why: as a matrix product these have M = the output channels, 1 to 16, and tract-linalg's FMA
//! kernel computes 16 rows whatever M is (16x the work for one channel), while Winograd's products
//! have K = only the input channels (16) and go by C's loads and stores. On the Zen 3 EPYC at 2
//! threads the 16 -> 1 convolution at 160x320 took 6.1 ms (7.4 M multiply-adds) and the 16 -> 16
//! one 6.6 ms as Winograd.
//!
//! Each output is bias + a chain of fused multiply-adds over (input channel, ky, kx) in that
//! order, starting from zero, whatever tile or thread computes it: bit-identical for any thread
//! count. The work is split by output rows.

use std::sync::{Arc, Mutex};

use super::activation::Elu;
use super::packing::pad_input;
use super::team::{run_parts, Team};
use super::{Activation, Geometry};

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;

/// Most output channels for which the direct computation is taken. At 32 it lost: DepthNet's
/// 96 -> 32 at 80x160 ran about a quarter slower than as Winograd on the Zen 3 EPYC, and its
/// 64 -> 32 tied.
const MAX_COUT: usize = 16;

/// Output channels x vectors of 8 pixels per tile: 8 accumulators either way. One channel takes
/// 64 pixels a tile so that the multiply-adds of a tile do not wait on each other.
const WIDE: (usize, usize) = (4, 2);
const SINGLE: (usize, usize) = (1, 8);

/// A tile of one shape (`avx2::narrow_tile`): (src, tap offsets, weights, bias, relu, dst,
/// channel stride, (channels, pixels) stored).
type Tile = unsafe fn(*const f32, &[usize], &[f32], &[f32], bool, *mut f32, usize, (usize, usize));

/// Whether a convolution of this shape is computed so (on a kernel table entry that asks for it).
pub(super) fn pays(g: &Geometry, cout: usize) -> bool {
    g.stride == 1 && cout <= MAX_COUT
}

/// One convolution: weights reordered per block of channels, the padded input's buffer.
pub(super) struct Narrow {
    pub(super) cin: usize,
    pub(super) cout: usize,
    pub(super) g: Geometry,
    pub(super) activation: Activation,
    elu: Option<Elu>,
    /// Channels per tile and vectors of pixels per tile, and the tile of that shape.
    shape: (usize, usize),
    tile: Tile,
    /// Per block of `shape.0` channels, per tap k = (ci, ky, kx), the block's weights (a missing
    /// channel's zero).
    weights: Vec<f32>,
    bias: Vec<f32>,
    /// Per tap, its offset in the padded input from the output pixel's own.
    offsets: Vec<usize>,
    team: Option<Arc<Team>>,
    padded: Mutex<Vec<f32>>,
}

impl Narrow {
    /// `w`: [cout, cin, kh, kw].
    #[allow(clippy::too_many_arguments)]
    pub(super) fn new(
        w: &[f32],
        bias: &[f32],
        cin: usize,
        cout: usize,
        g: Geometry,
        activation: Activation,
        team: Option<Arc<Team>>,
    ) -> TractResult<Self> {
        ensure!(pays(&g, cout), "the direct fp32 convolution takes stride 1 and at most {MAX_COUT} channels");
        let taps = cin * g.kh * g.kw;
        ensure!(w.len() == cout * taps, "conv weights: {} values for {cout}x{taps}", w.len());
        // The tiles' ISA: checked once here, so that every run may call them.
        ensure!(crate::inference::isa::avx2(), "the direct fp32 convolution needs AVX2 + FMA");
        #[cfg(target_arch = "x86_64")]
        let (shape, tile): (_, Tile) = if cout == 1 {
            (SINGLE, super::avx2::narrow_tile::<{ SINGLE.0 }, { SINGLE.1 }>)
        } else {
            (WIDE, super::avx2::narrow_tile::<{ WIDE.0 }, { WIDE.1 }>)
        };
        #[cfg(not(target_arch = "x86_64"))]
        let (shape, tile): ((usize, usize), Tile) = bail!("no direct fp32 convolution on this architecture");
        let blocks = cout.div_ceil(shape.0);
        let mut weights = vec![0f32; blocks * taps * shape.0];
        for (o, row) in w.chunks_exact(taps).enumerate() {
            for (k, &v) in row.iter().enumerate() {
                weights[((o / shape.0) * taps + k) * shape.0 + o % shape.0] = v;
            }
        }
        let (hp, wp) = (g.h + 2 * g.pad, g.w + 2 * g.pad);
        let offsets = (0..cin)
            .flat_map(|c| (0..g.kh).flat_map(move |ky| (0..g.kw).map(move |kx| (c * hp + ky) * wp + kx)))
            .collect();
        // A tile's last pixels may run past the last row of the last plane: read, not stored.
        let slack = 8 * shape.1;
        Ok(Narrow {
            cin,
            cout,
            g,
            activation,
            elu: Elu::for_activation(activation)?,
            shape,
            tile,
            weights,
            bias: bias.to_vec(),
            offsets,
            team,
            padded: Mutex::new(vec![0.0; cin * hp * wp + slack]),
        })
    }

    /// `input`: [1, cin, h, w]. Returns [1, cout, ho, wo].
    pub(super) fn run(&self, input: &[f32]) -> TractResult<Tensor> {
        let g = self.g;
        g.check_input(input, self.cin)?;
        let (ho, wo) = g.out_hw();
        let wp = g.w + 2 * g.pad;
        let mut padded = self.padded.lock().unwrap_or_else(|p| p.into_inner());
        pad_input(input, &mut padded, self.cin, &g, (g.h + 2 * g.pad, wp));
        let padded: &[f32] = &padded;
        let out = unsafe { Tensor::uninitialized::<f32>(&[self.cout, ho * wo])? };
        let out_base = unsafe { out.as_ptr_unchecked::<f32>() as usize };
        let parts = self.team.as_ref().map_or(1, |t| t.size()).min(ho).max(1);
        let work = |ti: usize| -> TractResult<()> {
            for y in ho * ti / parts..ho * (ti + 1) / parts {
                // SAFETY: each part writes its own output rows; the padded input has the slack a
                // tile reads past its end; `new` checked the tiles' ISA.
                unsafe { self.row(padded, wp, y, out_base as *mut f32)? };
            }
            Ok(())
        };
        run_parts(self.team.as_deref(), parts, &work)?;
        out.into_shape(&g.out_shape(self.cout))
    }

    /// Output row `y` of every channel into `out` ([cout, ho * wo]).
    ///
    /// # Safety
    /// `out` has the row, written by this thread only; `padded` is the padded input plus slack.
    unsafe fn row(&self, padded: &[f32], wp: usize, y: usize, out: *mut f32) -> TractResult<()> {
        let (ho, wo) = self.g.out_hw();
        let (co, pv) = self.shape;
        let taps = self.offsets.len();
        let relu = self.activation == Activation::Relu;
        for block in 0..self.cout.div_ceil(co) {
            let channels = (self.cout - block * co).min(co);
            let weights = &self.weights[block * taps * co..][..taps * co];
            let bias = &self.bias[block * co..][..channels];
            let dst = out.add((block * co * ho + y) * wo);
            let mut x = 0;
            while x < wo {
                let pixels = (wo - x).min(8 * pv);
                let src = padded.as_ptr().add(y * wp + x);
                (self.tile)(src, &self.offsets, weights, bias, relu, dst.add(x), ho * wo, (channels, pixels));
                x += pixels;
            }
            if let Some(elu) = &self.elu {
                for c in 0..channels {
                    elu.run(dst.add(c * ho * wo), wo)?;
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fastconv::reference::{case, f32s, reference};
    use crate::fastconv::Geometry;

    /// Against the naive convolution with the same arithmetic (a fused multiply-add chain from
    /// zero, then the bias), bit for bit, for one channel, a partial block, zero and reflect
    /// padding, rows that end inside a tile (ELU within 1e-6: the reference's exp is not tract's);
    /// and the same bits on 1 and 2 threads.
    #[test]
    fn matches_the_reference_and_any_split() {
        if !crate::inference::isa::avx2() {
            eprintln!("SKIPPED: the direct fp32 convolution: this CPU (within PPGEO_ISA) lacks AVX2 + FMA");
            return;
        }
        let team = Some(Arc::new(Team::new(2).unwrap()));
        for (cin, cout, reflect, activation) in
            [(5, 1, true, Activation::Identity), (3, 6, false, Activation::Relu), (16, 16, true, Activation::Elu)]
        {
            let g = Geometry { h: 7, w: 29, kh: 3, kw: 3, stride: 1, pad: 1, batched: true, reflect };
            let (x, w, b) = case(cin, cout, &g, 3, 2.0);
            let want = reference(&x, &w, &b, cin, cout, &g, activation, |_, terms| {
                terms.iter().fold(0f32, |acc, &(w, v)| w.mul_add(v, acc))
            });
            let run = |t| Narrow::new(&w, &b, cin, cout, g, activation, t).unwrap().run(&x).unwrap();
            let (one, two) = (run(None), run(team.clone()));
            assert_eq!(one.shape(), &[1, cout, 7, 29]);
            for (i, ((a, e), t)) in f32s(&one).iter().zip(&want).zip(f32s(&two)).enumerate() {
                assert_eq!(a.to_bits(), t.to_bits(), "{cin}->{cout} at {i}: 1 thread {a}, 2 threads {t}");
                if activation == Activation::Elu {
                    assert!((a - e).abs() <= 1e-6 * e.abs().max(1.0), "{cin}->{cout} at {i}: {a} vs {e}");
                } else {
                    assert_eq!(a.to_bits(), e.to_bits(), "{cin}->{cout} at {i}: {a} vs {e}");
                }
            }
        }
    }
}
