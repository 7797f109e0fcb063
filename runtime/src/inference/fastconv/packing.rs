//! What the kernels read: the weights packed once at load into the kernel's A layout, the input
//! padded once per run (zeros, or its own mirror), and im2col written straight into the kernel's
//! B panel layout, one panel of nr output columns at a time.

use super::kernel::Precision;
use super::quant::quantize_lanes;
use super::{ConvPath, Geometry};

use tract_linalg::mmm::{EagerPackedInput, MMMInputFormat, MMMInputValue, MatMatMul, PackedExoticFact};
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

/// Bytes of one packed B panel (nr output columns over the full K) for `precision`'s kernel.
pub(super) fn b_panel_bytes(
    precision: Precision,
    mmm: &dyn MatMatMul,
    b_fmt: &dyn MMMInputFormat,
    k: usize,
) -> TractResult<usize> {
    Ok(match precision {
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

/// Writes `input` ([cin, h, w]) into the interior of `padded` ([cin, h + 2 pad, w + 2 pad]).
/// A zero border stays zero from allocation; only the interior is rewritten. A reflected border
/// is rewritten too: columns from the row's own interior, then rows from rows.
pub(super) fn pad_input(input: &[f32], padded: &mut [f32], cin: usize, g: &Geometry) {
    let (hp, wp) = (g.h + 2 * g.pad, g.w + 2 * g.pad);
    let p = g.pad;
    for (c, plane) in padded.chunks_exact_mut(hp * wp).enumerate().take(cin) {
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
pub(super) unsafe fn pack_panel_f32(
    src: &[f32],
    k_offsets: &[u32],
    dst: *mut u8,
    pi: usize,
    n: usize,
    wo: usize,
    wp: usize,
    stride: usize,
    nr: usize,
) {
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
pub(super) unsafe fn pack_panel_bf16(
    src: &[f32],
    k_offsets: &[u32],
    k: usize,
    dst: *mut u8,
    pi: usize,
    n: usize,
    wo: usize,
    wp: usize,
    stride: usize,
    nr: usize,
) {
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
pub(super) unsafe fn pack_panel_i8(
    src: &[f32],
    k_offsets: &[u32],
    k: usize,
    inv_scale: f32,
    dst: *mut u8,
    pi: usize,
    n: usize,
    wo: usize,
    wp: usize,
    stride: usize,
    nr: usize,
) {
    use std::arch::x86_64::*;
    let (col, contiguous, mask) = column_offsets(pi, n, wo, wp, stride, nr);
    let vcol = _mm512_loadu_si512(col.as_ptr() as *const _);
    let vinv = _mm512_set1_ps(inv_scale);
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
        quantize_lanes(v, vinv)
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

#[cfg(test)]
mod tests {
    use crate::fastconv::kernel::{ConvKernel, Precision};
    use crate::fastconv::reference::{case, f32s, geometry, lacks, reference};
    use crate::fastconv::ConvPath;

    #[test]
    fn reflect_padding_matches_a_mirrored_input() {
        if lacks(ConvPath::Fp32) {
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
}
