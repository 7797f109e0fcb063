//! 256-bit packing and requantisation (AVX2 + FMA): f32 im2col panels of up to 8 columns (one ymm
//! per k), the int8 quantisation of the input and the int8 panels of every int8 kernel (8 or 16
//! columns), and the i32 -> f32 pass after an int8 kernel. The requantisation is the 512-bit
//! one's lane for lane, so int8 outputs do not depend on the tier.

use std::arch::x86_64::*;

use super::packing::Im2col;

/// Lanes 0..n all ones, the others zero: AVX2's load/store mask.
#[inline(always)]
unsafe fn lanes(n: usize) -> __m256i {
    let idx = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    _mm256_cmpgt_epi32(_mm256_set1_epi32(n.min(8) as i32), idx)
}

/// The panel's nr (<= 8) columns of im2col row `kk` (lanes past nr are zero).
#[inline(always)]
unsafe fn row(x: &Im2col<f32>, kk: usize, col: &[i32; 16], vcol: __m256i, contiguous: bool, mask: __m256i) -> __m256 {
    let base = x.src.as_ptr().add(*x.k_offsets.get_unchecked(kk) as usize);
    if contiguous {
        _mm256_maskload_ps(base.add(col[0] as usize), mask)
    } else {
        _mm256_mask_i32gather_ps::<4>(_mm256_setzero_ps(), base, vcol, _mm256_castsi256_ps(mask))
    }
}

/// f32 panel (tract's PackedFormat f32, nr <= 8 wide): for each k, nr consecutive columns.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn pack_f32(x: &Im2col<f32>, pi: usize, nr: usize, dst: *mut u8) {
    debug_assert!(nr <= 8);
    let (col, contiguous) = x.column_offsets(pi, nr);
    let (vcol, mask) = (_mm256_loadu_si256(col.as_ptr() as *const _), lanes(nr));
    let dst = dst as *mut f32;
    // A full 8-lane store per row: the lanes past nr land on the next row's first values, which
    // its own store then writes. Only the last row, whose spill would cross into memory another
    // thread may be packing, is masked (AVX2's masked store is microcoded and slow on AMD cores).
    let k = x.k_offsets.len();
    for kk in 0..k.saturating_sub(1) {
        _mm256_storeu_ps(dst.add(kk * nr), row(x, kk, &col, vcol, contiguous, mask));
    }
    if k > 0 {
        _mm256_maskstore_ps(dst.add((k - 1) * nr), mask, row(x, k - 1, &col, vcol, contiguous, mask));
    }
}

/// The input as int8 bytes: round_half_even(x * inv_scale) clamped to [-127, 127], 32 values at a
/// time (the conversion rounds by MXCSR, which Rust leaves at round-to-nearest-even; the tail
/// takes the same arithmetic in scalar code).
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn quantize(src: &[f32], inv_scale: f32, dst: &mut [u8]) {
    debug_assert!(dst.len() >= src.len());
    let (vinv, lo, hi) = (_mm256_set1_ps(inv_scale), _mm256_set1_ps(-127.0), _mm256_set1_ps(127.0));
    // Clamp in float first: the conversion turns anything past i32 (and +inf) into i32::MIN.
    let q = |i: usize| {
        let v = _mm256_loadu_ps(src.as_ptr().add(i));
        _mm256_cvtps_epi32(_mm256_min_ps(_mm256_max_ps(_mm256_mul_ps(v, vinv), lo), hi))
    };
    // The packs interleave the two 128-bit halves: this puts the 8 dwords back in order.
    let order = _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7);
    let mut i = 0;
    while i + 32 <= src.len() {
        let (a, b) = (_mm256_packs_epi32(q(i), q(i + 8)), _mm256_packs_epi32(q(i + 16), q(i + 24)));
        let bytes = _mm256_permutevar8x32_epi32(_mm256_packs_epi16(a, b), order);
        _mm256_storeu_si256(dst.as_mut_ptr().add(i) as *mut __m256i, bytes);
        i += 32;
    }
    for (d, &v) in dst[i..].iter_mut().zip(&src[i..]) {
        // max then min, as the vector code: a NaN becomes -127 in both (f32::clamp keeps it).
        #[allow(clippy::manual_clamp)]
        let x = (v * inv_scale).max(-127.0).min(127.0);
        *d = x.round_ties_even() as i8 as u8;
    }
}

/// int8 panel (PackedI8K4(nr), nr 8 or 16) from the quantised input: per block of 4 k, nr
/// columns x (q[4kb..4kb+4, j]) as 4 bytes, K padded with zeros to `kp`. Each im2col row's nr
/// bytes are one load where the panel's columns are a contiguous run, else one 4-byte gather per
/// column (whose low byte is kept: the input has
/// [`QUANTIZED_SLACK`](super::packing::QUANTIZED_SLACK) bytes past its end); four rows are then
/// interleaved into columns of 4 bytes.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn pack_i8_k4(x: &Im2col<u8>, pi: usize, nr: usize, kp: usize, dst: *mut u8) {
    debug_assert!(nr == 8 || nr == 16);
    let (col, contiguous) = x.column_offsets(pi, nr);
    let k = x.k_offsets.len();
    let src = x.src.as_ptr();
    let byte = _mm256_set1_epi32(0xFF);
    let vcol =
        [_mm256_loadu_si256(col.as_ptr() as *const __m256i), _mm256_loadu_si256(col.as_ptr().add(8) as *const __m256i)];
    // 8 gathered columns' bytes, in order, in the low 8 bytes.
    let gather8 = |row: *const u8, half: usize| {
        let g = _mm256_and_si256(_mm256_i32gather_epi32::<1>(row as *const i32, vcol[half]), byte);
        let p = _mm256_packus_epi16(_mm256_packus_epi32(g, g), _mm256_setzero_si256());
        _mm_unpacklo_epi32(_mm256_castsi256_si128(p), _mm256_extracti128_si256::<1>(p))
    };
    let row = |kk: usize| -> __m128i {
        if kk >= k {
            return _mm_setzero_si128();
        }
        let base = src.add(*x.k_offsets.get_unchecked(kk) as usize);
        match (contiguous, nr) {
            (true, 8) => _mm_loadl_epi64(base.add(col[0] as usize) as *const __m128i),
            (true, _) => _mm_loadu_si128(base.add(col[0] as usize) as *const __m128i),
            (false, 8) => gather8(base, 0),
            (false, _) => _mm_unpacklo_epi64(gather8(base, 0), gather8(base, 1)),
        }
    };
    let dst = dst as *mut __m128i;
    for kb in 0..kp / 4 {
        let (r0, r1, r2, r3) = (row(4 * kb), row(4 * kb + 1), row(4 * kb + 2), row(4 * kb + 3));
        // (r0 r1) and (r2 r3) byte pairs per column, then the pairs' pairs: 4 bytes a column.
        let (a, b) = (_mm_unpacklo_epi8(r0, r1), _mm_unpacklo_epi8(r2, r3));
        let out = dst.add(kb * nr / 4);
        _mm_storeu_si128(out, _mm_unpacklo_epi16(a, b));
        _mm_storeu_si128(out.add(1), _mm_unpackhi_epi16(a, b));
        if nr == 16 {
            let (a, b) = (_mm_unpackhi_epi8(r0, r1), _mm_unpackhi_epi8(r2, r3));
            _mm_storeu_si128(out.add(2), _mm_unpacklo_epi16(a, b));
            _mm_storeu_si128(out.add(3), _mm_unpackhi_epi16(a, b));
        }
    }
}

/// `len` i32 accumulators at `p`, in place: f32 = fma(acc, scale, bias), then ReLU if asked.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn dequantize_row(p: *mut f32, len: usize, scale: f32, bias: f32, relu: bool) {
    let (vs, vb, zero) = (_mm256_set1_ps(scale), _mm256_set1_ps(bias), _mm256_setzero_ps());
    let f = |acc: __m256i| {
        let y = _mm256_fmadd_ps(_mm256_cvtepi32_ps(acc), vs, vb);
        if relu {
            _mm256_max_ps(y, zero)
        } else {
            y
        }
    };
    let mut i = 0;
    while i + 8 <= len {
        _mm256_storeu_ps(p.add(i), f(_mm256_loadu_si256(p.add(i) as *const __m256i)));
        i += 8;
    }
    if i < len {
        // The tail masked: the row's neighbour past `len` may be another thread's.
        let m = lanes(len - i);
        _mm256_maskstore_ps(p.add(i), m, f(_mm256_maskload_epi32(p.add(i) as *const i32, m)));
    }
}
