//! What the kernels read: the weights packed once at load into the kernel's A layout, the input
//! padded once per run (zeros, or its own mirror), and im2col written straight into the kernel's
//! B panel layout, one panel of nr output columns at a time.

use super::quant::quantize_activations;
use super::table::{BLayout, KernelChoice, Simd};
use super::Geometry;

use tract_linalg::mmm::{EagerPackedInput, MMMInputFormat, MMMInputValue, PackedExoticFact};
use tract_linalg::pack::PackedFormat;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;

/// Weights [cout, k] packed once with the kernel's own A packer: (the owner of the packed
/// panels, their base address, bytes per panel, their fact).
pub(super) fn pack_weights(
    a_fmt: &dyn MMMInputFormat,
    weights: &Tensor,
) -> TractResult<(Box<dyn MMMInputValue>, usize, usize, PackedExoticFact)> {
    let a_packed = a_fmt.prepare_one(weights, 1, 0)?;
    let eager = a_packed.downcast_ref::<EagerPackedInput>().context("packed weights are not eager")?;
    let (a_base, a_panel_bytes, a_fact) = (eager.packed.as_ptr() as usize, eager.panel_bytes, eager.fact.clone());
    Ok((a_packed, a_base, a_panel_bytes, a_fact))
}

/// K as B panels hold it: padded to the layout's block (4 for int8 K4, 2 for bf16 pairs) and to
/// the kernel's tile (`k_tile`), with zeros.
pub(super) fn padded_k(choice: &KernelChoice, k: usize) -> usize {
    let block = match choice.b {
        BLayout::F32 => 1,
        BLayout::Bf16K2 => 2,
        BLayout::I8K4 => 4,
    };
    let step = block.max(choice.k_tile);
    k.div_ceil(step) * step
}

/// Bytes of one packed B panel (nr output columns over the full K) for `choice`'s kernel.
/// `b_fmt` is tract's B packing, for tract's kernels.
pub(super) fn b_panel_bytes(
    choice: &KernelChoice,
    nr: usize,
    b_fmt: Option<&dyn MMMInputFormat>,
    k: usize,
) -> TractResult<usize> {
    Ok(match choice.b {
        // tract's own panel length (with the record its kernels may read past K).
        BLayout::F32 => {
            let pf = b_fmt.and_then(|f| f.downcast_ref::<PackedFormat>()).context("B packing is not a PackedFormat")?;
            ensure!(pf.r == nr, "B packing width");
            pf.single_panel_len(k) * 4
        }
        // The AMX kernels read whole K tiles of B while their packers pad K only to 2 or 4: the
        // panel holds the tile's zeros so that the last tile never reads the next panel.
        BLayout::Bf16K2 => padded_k(choice, k) * nr * 2,
        BLayout::I8K4 => padded_k(choice, k) * nr,
    })
}

/// Offset in the padded input of im2col row k's first element, for every k = (c, ky, kx).
pub(super) fn k_offsets(cin: usize, g: &Geometry) -> Vec<u32> {
    let (hp, wp) = (g.h + 2 * g.pad, g.w + 2 * g.pad);
    let k = cin * g.kh * g.kw;
    (0..k)
        .map(|i| {
            let (c, r) = (i / (g.kh * g.kw), i % (g.kh * g.kw));
            (c * hp * wp + (r / g.kw) * wp + r % g.kw) as u32
        })
        .collect()
}

/// Writes `input` ([cin, h, w]) into `padded` ([cin, hp, wp], hp >= h + 2 pad, wp >= w + 2 pad)
/// at (pad, pad). A zero border stays zero from allocation; only the interior is rewritten, and
/// rows and columns past h + 2 pad, w + 2 pad are never written. A reflected border is rewritten
/// too: columns from the row's own interior, then rows from rows.
pub(super) fn pad_input(input: &[f32], padded: &mut [f32], cin: usize, g: &Geometry, dims: (usize, usize)) {
    pad_rows(input, padded, cin, g, dims, |src, dst| dst.copy_from_slice(src));
}

/// [`pad_input`] into int8 bytes for the int8 kernels, in the same pass: round_half_even(x *
/// inv_scale) clamped to [-127, 127]. Each input value feeds kh*kw im2col rows, so quantising the
/// input rather than the im2col elements does a ninth of the work on a 3x3 convolution, and the
/// packer then moves bytes, not floats. `padded` holds [`QUANTIZED_SLACK`] bytes past the plane.
pub(super) fn pad_quantized(input: &[f32], padded: &mut [u8], cin: usize, g: &Geometry, inv_scale: f32) {
    let (hp, wp) = (g.h + 2 * g.pad, g.w + 2 * g.pad);
    assert!(padded.len() >= cin * hp * wp + QUANTIZED_SLACK, "quantised input buffer too short");
    let quantize = |src: &[f32], dst: &mut [u8]| quantize_activations(src, inv_scale, dst);
    if g.pad == 0 {
        // Unpadded, the planes are the input's own rows end to end: one pass over all of it.
        quantize(&input[..cin * g.h * g.w], &mut padded[..cin * hp * wp]);
    } else {
        pad_rows(input, padded, cin, g, (hp, wp), quantize);
    }
}

/// The padding of [`pad_input`], each input row written by `write_row(input row, its place)`.
fn pad_rows<T: Copy>(
    input: &[f32],
    padded: &mut [T],
    cin: usize,
    g: &Geometry,
    (hp, wp): (usize, usize),
    write_row: impl Fn(&[f32], &mut [T]),
) {
    debug_assert!(hp >= g.h + 2 * g.pad && wp >= g.w + 2 * g.pad);
    let p = g.pad;
    for (c, plane) in padded.chunks_exact_mut(hp * wp).enumerate().take(cin) {
        for y in 0..g.h {
            let row = &mut plane[(y + p) * wp..][..g.w + 2 * p];
            write_row(&input[(c * g.h + y) * g.w..][..g.w], &mut row[p..p + g.w]);
            if g.reflect {
                mirror_columns(row, p, g.w, 1);
            }
        }
        if g.reflect {
            mirror_rows(plane, p, g.h, wp);
        }
    }
}

/// A reflected border's columns from the row's interior: `row` holds a padded row from its left
/// border on, `w` values of `unit` elements each between borders of `p`.
pub(super) fn mirror_columns<T: Copy>(row: &mut [T], p: usize, w: usize, unit: usize) {
    for j in 0..p {
        row.copy_within(unit * (p + 1 + j)..unit * (p + 2 + j), unit * (p - 1 - j));
        row.copy_within(unit * (p + w - 2 - j)..unit * (p + w - 1 - j), unit * (p + w + j));
    }
}

/// A reflected border's rows from the plane's interior rows (`h` of them between borders of `p`,
/// `row` elements apart), once their own columns are written.
pub(super) fn mirror_rows<T: Copy>(plane: &mut [T], p: usize, h: usize, row: usize) {
    for j in 0..p {
        plane.copy_within((p + 1 + j) * row..(p + 2 + j) * row, (p - 1 - j) * row);
        plane.copy_within((p + h - 2 - j) * row..(p + h - 1 - j) * row, (p + h + j) * row);
    }
}

/// Where one run's im2col panels come from: the padded input (f32, or int8 bytes quantised once),
/// the offset of each im2col row k, and the output geometry that maps a column to its input
/// position.
pub(super) struct Im2col<'a, T> {
    pub src: &'a [T],
    pub k_offsets: &'a [u32],
    pub n: usize,
    pub wo: usize,
    pub wp: usize,
    pub stride: usize,
}

impl<T> Im2col<'_, T> {
    /// Per-column source offsets of panel `pi` (nr columns) in the padded input (columns past `n`
    /// repeat the last one: read, never stored), for the packers' gathers.
    #[inline(always)]
    pub fn column_offsets(&self, pi: usize, nr: usize) -> [i32; 16] {
        let n0 = pi * nr;
        let width = nr.min(self.n - n0);
        let mut col = [0i32; 16];
        for (j, c) in col.iter_mut().enumerate() {
            *c = self.column_offset(n0 + j.min(width - 1)) as i32;
        }
        col
    }

    /// Offset in the padded input of output column `nn`'s first tap.
    #[inline(always)]
    fn column_offset(&self, nn: usize) -> usize {
        (nn / self.wo) * self.stride * self.wp + (nn % self.wo) * self.stride
    }

    /// Panel `pi`'s columns as runs along input rows, for packers that load each run whole
    /// instead of gathering column by column: one run per output row the panel touches, column
    /// j of run r at `starts[r] + stride * j` of an im2col row (from column `firsts[r]` on; run 0
    /// from column 0). None for a partial panel, a stride past 2, or more than [`MAX_RUNS`]
    /// runs. Every start is >= 0: an output row's first column is at least as far into the
    /// padded input as the panel's columns before it.
    #[inline(always)]
    pub fn runs(&self, pi: usize, nr: usize) -> Option<Runs> {
        let n0 = pi * nr;
        if n0 + nr > self.n || self.stride > 2 {
            return None;
        }
        let mut runs = Runs { nr, count: 0, starts: [0; MAX_RUNS], firsts: [0; MAX_RUNS] };
        let mut j = 0;
        while j < nr {
            if runs.count == MAX_RUNS {
                return None;
            }
            runs.starts[runs.count] = (self.column_offset(n0 + j) - self.stride * j) as u32;
            runs.firsts[runs.count] = j;
            runs.count += 1;
            j += self.wo - (n0 + j) % self.wo;
        }
        Some(runs)
    }
}

/// Most runs a panel is read in (16 columns over output rows of 5 or more columns).
pub(super) const MAX_RUNS: usize = 4;

/// A panel's columns as runs along input rows ([`Im2col::runs`]).
#[derive(Clone, Copy, Debug)]
pub(super) struct Runs {
    /// The panel's width.
    pub nr: usize,
    pub count: usize,
    pub starts: [u32; MAX_RUNS],
    pub firsts: [usize; MAX_RUNS],
}

/// Which vector lanes one run touches, as bit masks (bit j = lane j): the panel columns it fills,
/// and, for a stride-2 run read as two vectors of `half` input values from its start (column j
/// at input value 2j), the lanes of each vector it needs.
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct RunLanes {
    pub columns: u16,
    pub first: u16,
    pub second: u16,
}

impl Runs {
    /// Every run's lanes, for vectors of `half` lanes (8 or 16); runs past `count` touch none.
    pub fn lanes(&self, half: usize) -> [RunLanes; MAX_RUNS] {
        let mut lanes = [RunLanes::default(); MAX_RUNS];
        for (r, l) in lanes.iter_mut().enumerate().take(self.count) {
            let end = if r + 1 < self.count { self.firsts[r + 1] } else { self.nr };
            for j in self.firsts[r]..end {
                l.columns |= 1 << j;
                match 2 * j {
                    e if e < half => l.first |= 1 << e,
                    e => l.second |= 1 << (e - half),
                }
            }
        }
        lanes
    }
}

/// Writes float B panel `pi` (nr columns over the full K) at `dst` in `choice`'s layout.
///
/// # Safety
/// `dst` has the panel's bytes (`b_panel_bytes`), and the offsets were computed for `src`.
pub(super) unsafe fn pack_panel(choice: &KernelChoice, nr: usize, x: &Im2col<f32>, pi: usize, dst: *mut u8) {
    #[cfg(target_arch = "x86_64")]
    {
        use super::{avx2, avx512};
        let kp = padded_k(choice, x.k_offsets.len());
        match (choice.b, choice.simd) {
            (BLayout::F32, Simd::Avx512) => avx512::pack_f32(x, pi, nr, dst),
            (BLayout::F32, Simd::Avx2) => avx2::pack_f32(x, pi, nr, dst),
            (BLayout::Bf16K2, Simd::Avx512) => avx512::pack_bf16_k2(x, pi, kp, dst),
            (b, s) => unreachable!("no {s:?} float packing for {b:?}: the kernel table names only written ones"),
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("no kernels of ours on this architecture: {choice:?} {nr} {pi} {dst:?} {}", x.n)
}

/// Bytes of slack the quantised input needs past its end: the int8 packer reads a run of 16
/// columns at stride 2 as 32 bytes from its first, up to 31 past the last value it keeps.
pub(super) const QUANTIZED_SLACK: usize = 32;

/// Writes int8 B panel `pi` (PackedI8K4(nr)) at `dst` from the quantised input.
///
/// # Safety
/// `dst` has the panel's bytes (`b_panel_bytes`), the offsets were computed for `src`, and `src`
/// has [`QUANTIZED_SLACK`] bytes past the input.
pub(super) unsafe fn pack_panel_i8(choice: &KernelChoice, nr: usize, x: &Im2col<u8>, pi: usize, dst: *mut u8) {
    debug_assert_eq!(choice.b, BLayout::I8K4);
    #[cfg(target_arch = "x86_64")]
    super::avx2::pack_i8_k4(x, pi, nr, padded_k(choice, x.k_offsets.len()), dst);
    #[cfg(not(target_arch = "x86_64"))]
    unreachable!("no kernels of ours on this architecture: {choice:?} {nr} {pi} {dst:?} {}", x.n)
}

#[cfg(test)]
mod tests {
    use crate::fastconv::kernel::{ConvKernel, Precision};
    use crate::fastconv::reference::{case, f32s, geometry, lacks, reference};
    use crate::fastconv::{table, Activation, ConvPath};

    #[test]
    fn reflect_padding_matches_a_mirrored_input() {
        if lacks(ConvPath::Fp32) {
            return;
        }
        let (cin, cout, g) = (4, 17, geometry(true));
        let (x, w, b) = case(cin, cout, &g, 4, 1.0);
        let choice = table::choose(ConvPath::Fp32).unwrap();
        let k =
            ConvKernel::new(choice, &w, &b, cin, cout, g, Activation::Identity, Precision::Float(ConvPath::Fp32), None)
                .unwrap();
        let want =
            reference(&x, &w, &b, cin, cout, &g, Activation::Identity, |_, t| t.iter().map(|(a, b)| a * b).sum());
        // Twice: the border is rewritten on every run, not only at the first.
        for _ in 0..2 {
            let got = k.run(&x, None).unwrap();
            for (a, e) in f32s(&got).iter().zip(&want) {
                assert!((a - e).abs() <= 1e-5, "{a} vs {e}");
            }
        }
    }

    /// Every int8 panel, at both widths, against im2col written out naively from the quantised
    /// input: contiguous panels, panels over two or more output rows, stride 2, partial last
    /// panels (output widths 5, 10, 11, 12, 40), K not a multiple of 4.
    #[test]
    fn int8_panels_hold_the_quantised_im2col() {
        use super::{k_offsets, pack_panel_i8, pad_quantized, Im2col, QUANTIZED_SLACK};
        use crate::fastconv::table::{BLayout, Engine, KernelChoice, Simd};
        use crate::fastconv::Geometry;
        if !crate::inference::isa::avx2() {
            eprintln!("SKIPPED: int8 packing: this CPU (within PPGEO_ISA) has no AVX2");
            return;
        }
        let choice = KernelChoice {
            name: "test",
            engine: Engine::Tract,
            packing: 0,
            b: BLayout::I8K4,
            simd: Simd::Avx2,
            k_tile: 1,
            winograd: false,
            direct: false,
            narrow: false,
        };
        let mut seed = 3u32;
        for (cin, h, w, kh, stride, pad) in [
            (3, 9, 40, 3, 1, 1),
            (2, 7, 20, 3, 2, 1),
            (5, 6, 10, 1, 1, 0),
            (3, 11, 24, 7, 2, 3),
            (1, 4, 5, 3, 1, 1),
            (2, 5, 12, 2, 1, 0),
        ] {
            let g = Geometry { h, w, kh, kw: kh, stride, pad, batched: true, reflect: false };
            let (hp, wp) = (h + 2 * pad, w + 2 * pad);
            let x: Vec<f32> = (0..cin * h * w)
                .map(|_| {
                    seed = seed.wrapping_mul(1664525).wrapping_add(1013904223);
                    (seed >> 8) as f32 / (1 << 24) as f32 * 4.0 - 2.0
                })
                .collect();
            let inv_scale = 70.0;
            let mut q = vec![0u8; cin * hp * wp + QUANTIZED_SLACK];
            pad_quantized(&x, &mut q, cin, &g, inv_scale);
            // The interior quantised (every row length: the 8-value steps and the scalar tail),
            // the border zero.
            for (i, &b) in q[..cin * hp * wp].iter().enumerate() {
                let (c, y, xx) = (i / (hp * wp), i / wp % hp, i % wp);
                let inside = (pad..pad + h).contains(&y) && (pad..pad + w).contains(&xx);
                let want = if inside {
                    let v = x[(c * h + y - pad) * w + xx - pad];
                    (v * inv_scale).round_ties_even().clamp(-127.0, 127.0) as i8
                } else {
                    0
                };
                assert_eq!(b as i8, want, "{g:?} at {i}");
            }
            let offsets = k_offsets(cin, &g);
            let (ho, wo) = g.out_hw();
            let (n, k) = (ho * wo, offsets.len());
            let kp = k.div_ceil(4) * 4;
            let im2col = Im2col { src: &q[..], k_offsets: &offsets, n, wo, wp, stride };
            for nr in [8, 16] {
                for pi in 0..n.div_ceil(nr) {
                    let mut got = vec![0xAAu8; kp * nr];
                    unsafe { pack_panel_i8(&choice, nr, &im2col, pi, got.as_mut_ptr()) };
                    for kb in 0..kp / 4 {
                        for j in 0..nr.min(n - pi * nr) {
                            let c = pi * nr + j;
                            let at = (c / wo) * stride * wp + (c % wo) * stride;
                            for i in 0..4 {
                                let kk = 4 * kb + i;
                                let want = if kk < k { q[offsets[kk] as usize + at] } else { 0 };
                                let pos = (kb * nr + j) * 4 + i;
                                assert_eq!(got[pos], want, "{g:?} nr {nr} panel {pi} column {j} k {kk}");
                            }
                        }
                    }
                }
            }
        }
    }
}
