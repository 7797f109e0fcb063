//! 256-bit packing and requantisation (AVX2 + FMA): im2col panels of up to 8 columns (one ymm per
//! k), int8 quantisation of 8 values at once, and the i32 -> f32 pass after an int8 kernel. The
//! arithmetic is the 512-bit one's lane for lane, so int8 outputs do not depend on the tier.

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
unsafe fn row(x: &Im2col, kk: usize, col: &[i32; 16], vcol: __m256i, contiguous: bool, mask: __m256i) -> __m256 {
    let base = x.src.as_ptr().add(*x.k_offsets.get_unchecked(kk) as usize);
    if contiguous {
        _mm256_maskload_ps(base.add(col[0] as usize), mask)
    } else {
        _mm256_mask_i32gather_ps::<4>(_mm256_setzero_ps(), base, vcol, _mm256_castsi256_ps(mask))
    }
}

/// f32 panel (tract's PackedFormat f32, nr <= 8 wide): for each k, nr consecutive columns.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn pack_f32(x: &Im2col, pi: usize, nr: usize, dst: *mut u8) {
    debug_assert!(nr <= 8);
    let (col, contiguous) = x.column_offsets(pi, nr);
    let (vcol, mask) = (_mm256_loadu_si256(col.as_ptr() as *const _), lanes(nr));
    let dst = dst as *mut f32;
    for kk in 0..x.k_offsets.len() {
        _mm256_maskstore_ps(dst.add(kk * nr), mask, row(x, kk, &col, vcol, contiguous, mask));
    }
}

/// 8 activations to int8 in i32 lanes: round_half_even(x * inv_scale) clamped to [-127, 127]
/// (the conversion rounds by MXCSR, which Rust leaves at round-to-nearest-even).
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn quantize_lanes(v: __m256, inv_scale: __m256) -> __m256i {
    let (lo, hi) = (_mm256_set1_ps(-127.0), _mm256_set1_ps(127.0));
    // Clamp in float first: the conversion turns anything past i32 (and +inf) into i32::MIN.
    let x = _mm256_min_ps(_mm256_max_ps(_mm256_mul_ps(v, inv_scale), lo), hi);
    _mm256_cvtps_epi32(x)
}

/// int8 panel (PackedI8K4(8)): per block of 4 k, 8 columns x (q[4kb..4kb+4, j]) as 4 bytes, K
/// padded with zeros to `kp`.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn pack_i8_k4(x: &Im2col, pi: usize, kp: usize, inv_scale: f32, dst: *mut u8) {
    let (col, contiguous) = x.column_offsets(pi, 8);
    let (vcol, all, byte) = (_mm256_loadu_si256(col.as_ptr() as *const _), lanes(8), _mm256_set1_epi32(0xFF));
    let vinv = _mm256_set1_ps(inv_scale);
    let k = x.k_offsets.len();
    let get = |kk: usize| {
        if kk < k {
            _mm256_and_si256(quantize_lanes(row(x, kk, &col, vcol, contiguous, all), vinv), byte)
        } else {
            _mm256_setzero_si256()
        }
    };
    let dst = dst as *mut __m256i;
    for kb in 0..kp / 4 {
        // Column j's dword holds rows 4kb..4kb+4 as bytes 0..4 (little-endian).
        let d = _mm256_or_si256(
            _mm256_or_si256(get(4 * kb), _mm256_slli_epi32::<8>(get(4 * kb + 1))),
            _mm256_or_si256(_mm256_slli_epi32::<16>(get(4 * kb + 2)), _mm256_slli_epi32::<24>(get(4 * kb + 3))),
        );
        _mm256_storeu_si256(dst.add(kb), d);
    }
}

/// `len` i32 accumulators at `p`, in place: f32 = fma(acc, scale, bias), then ReLU if asked.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn dequantize_row(p: *mut f32, len: usize, scale: f32, bias: f32, relu: bool) {
    let (vs, vb, zero) = (_mm256_set1_ps(scale), _mm256_set1_ps(bias), _mm256_setzero_ps());
    let mut i = 0;
    while i < len {
        let m = lanes(len - i);
        let acc = _mm256_maskload_epi32(p.add(i) as *const i32, m);
        let mut y = _mm256_fmadd_ps(_mm256_cvtepi32_ps(acc), vs, vb);
        if relu {
            y = _mm256_max_ps(y, zero);
        }
        _mm256_maskstore_ps(p.add(i), m, y);
        i += 8;
    }
}
