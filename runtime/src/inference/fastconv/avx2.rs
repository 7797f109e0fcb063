//! 256-bit packing and requantisation (AVX2 + FMA): f32 im2col panels of up to 8 columns (one ymm
//! per k), the int8 quantisation of the input and the int8 panels of every int8 kernel (8 or 16
//! columns), and the i32 -> f32 pass after an int8 kernel. The requantisation is the 512-bit
//! one's lane for lane, so int8 outputs do not depend on the tier.

use std::arch::x86_64::*;

use super::packing::{Im2col, Runs, MAX_RUNS};

/// Lanes 0..n all ones, the others zero: AVX2's load/store mask.
#[inline(always)]
unsafe fn lanes(n: usize) -> __m256i {
    let idx = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    _mm256_cmpgt_epi32(_mm256_set1_epi32(n.min(8) as i32), idx)
}

/// How one f32 panel's nr (<= 8) columns are read from each im2col row: as its runs along
/// input rows ([`Im2col::runs`], masked loads: lanes past a run are not read; AVX2's masked
/// load is fast, unlike its masked store), or by a gather per row.
struct Columns {
    runs: Option<Runs>,
    /// Per run: its lanes; at stride 2, the lanes of its first and second 8 input values.
    lanes: [__m256i; MAX_RUNS],
    first8: [__m256i; MAX_RUNS],
    second8: [__m256i; MAX_RUNS],
    col: __m256i,
    mask: __m256i,
    stride: usize,
}

impl Columns {
    #[inline(always)]
    unsafe fn new(x: &Im2col<f32>, pi: usize, nr: usize) -> Self {
        debug_assert!(nr <= 8);
        let runs = x.runs(pi, nr);
        let l = runs.map(|r| r.lanes(8)).unwrap_or_default();
        Columns {
            runs,
            lanes: l.map(|l| bit_mask(l.columns)),
            first8: l.map(|l| bit_mask(l.first)),
            second8: l.map(|l| bit_mask(l.second)),
            col: _mm256_loadu_si256(x.column_offsets(pi, nr).as_ptr() as *const _),
            mask: lanes(nr),
            stride: x.stride,
        }
    }

    /// The panel's nr columns of im2col row `kk` (lanes past nr are zero).
    #[inline(always)]
    unsafe fn row(&self, x: &Im2col<f32>, kk: usize) -> __m256 {
        let base = x.src.as_ptr().add(*x.k_offsets.get_unchecked(kk) as usize);
        let Some(runs) = &self.runs else {
            return _mm256_mask_i32gather_ps::<4>(_mm256_setzero_ps(), base, self.col, _mm256_castsi256_ps(self.mask));
        };
        // Masked-off lanes load as zeros: the runs' lanes are OR-ed together.
        let mut v = _mm256_setzero_ps();
        for r in 0..runs.count {
            let at = base.add(runs.starts[r] as usize);
            let run = if self.stride == 1 {
                _mm256_maskload_ps(at, self.lanes[r])
            } else {
                // Columns j at 2j: the even values of the run's 16 (per half [a0 a2 b0 b2], then
                // the halves' quarters in order).
                let (a, b) = (_mm256_maskload_ps(at, self.first8[r]), _mm256_maskload_ps(at.add(8), self.second8[r]));
                let pairs = _mm256_shuffle_ps::<0b10_00_10_00>(a, b);
                _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(pairs)))
            };
            v = _mm256_or_ps(v, run);
        }
        v
    }
}

/// Lane i all ones where bit i of `bits` is set (i < 8).
#[inline(always)]
unsafe fn bit_mask(bits: u16) -> __m256i {
    let bit = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
    _mm256_cmpeq_epi32(_mm256_and_si256(_mm256_set1_epi32(bits as i32), bit), bit)
}

/// f32 panel (tract's PackedFormat f32, nr <= 8 wide): for each k, nr consecutive columns.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn pack_f32(x: &Im2col<f32>, pi: usize, nr: usize, dst: *mut u8) {
    let columns = Columns::new(x, pi, nr);
    let dst = dst as *mut f32;
    // A full 8-lane store per row: the lanes past nr land on the next row's first values, which
    // its own store then writes. Only the last row, whose spill would cross into memory another
    // thread may be packing, is masked (AVX2's masked store is microcoded and slow on AMD cores).
    let k = x.k_offsets.len();
    for kk in 0..k.saturating_sub(1) {
        _mm256_storeu_ps(dst.add(kk * nr), columns.row(x, kk));
    }
    if k > 0 {
        _mm256_maskstore_ps(dst.add((k - 1) * nr), columns.mask, columns.row(x, k - 1));
    }
}

/// The input as int8 bytes: round_half_even(x * inv_scale) clamped to [-127, 127], 32 values at a
/// time, then 8 (a row of a small plane), exactly `src.len()` bytes written (the conversion
/// rounds by MXCSR, which Rust leaves at round-to-nearest-even; the tail takes the same
/// arithmetic in scalar code).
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
    while i + 8 <= src.len() {
        // Per 128-bit half, its 4 values as the low 4 bytes; the halves' then joined.
        let v = q(i);
        let p = _mm256_packs_epi16(_mm256_packs_epi32(v, v), _mm256_setzero_si256());
        let bytes = _mm_unpacklo_epi32(_mm256_castsi256_si128(p), _mm256_extracti128_si256::<1>(p));
        _mm_storel_epi64(dst.as_mut_ptr().add(i) as *mut __m128i, bytes);
        i += 8;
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
/// bytes are read as the panel's runs along input rows ([`Im2col::runs`]: one 16-byte load a
/// run, or 32 bytes of which the even ones at stride 2, the runs blended by column); a partial
/// panel, or one at another stride, takes one 4-byte gather per column (whose low byte is kept).
/// Four rows are then interleaved into columns of 4 bytes. Reads stay within
/// [`QUANTIZED_SLACK`](super::packing::QUANTIZED_SLACK) bytes past the input.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn pack_i8_k4(x: &Im2col<u8>, pi: usize, nr: usize, kp: usize, dst: *mut u8) {
    debug_assert!(nr == 8 || nr == 16);
    let k = x.k_offsets.len();
    let src = x.src.as_ptr();
    if let Some(runs) = x.runs(pi, nr) {
        // Run r covers columns firsts[r].. (to the next run's first): its blend mask.
        let idx = _mm_setr_epi8(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
        let from = |r: usize| _mm_cmpgt_epi8(idx, _mm_set1_epi8(runs.firsts[r] as i8 - 1));
        let masks = [
            _mm_setzero_si128(),
            from(1.min(runs.count - 1)),
            from(2.min(runs.count - 1)),
            from(3.min(runs.count - 1)),
        ];
        let even = _mm256_set1_epi16(0xFF);
        let load = |row: *const u8, r: usize| {
            let at = row.add(runs.starts[r] as usize);
            if x.stride == 1 {
                _mm_loadu_si128(at as *const __m128i)
            } else {
                let v = _mm256_and_si256(_mm256_loadu_si256(at as *const __m256i), even);
                _mm_packus_epi16(_mm256_castsi256_si128(v), _mm256_extracti128_si256::<1>(v))
            }
        };
        let row = |kk: usize| -> __m128i {
            if kk >= k {
                return _mm_setzero_si128();
            }
            let base = src.add(*x.k_offsets.get_unchecked(kk) as usize);
            let mut v = load(base, 0);
            for r in 1..runs.count {
                v = _mm_blendv_epi8(v, load(base, r), masks[r]);
            }
            v
        };
        interleave_k4(row, nr, kp, dst);
        return;
    }
    let col = x.column_offsets(pi, nr);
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
        match nr {
            8 => gather8(base, 0),
            _ => _mm_unpacklo_epi64(gather8(base, 0), gather8(base, 1)),
        }
    };
    interleave_k4(row, nr, kp, dst);
}

/// The K4 panel from `row(kk)`, each im2col row's nr (8 or 16) bytes: per block of 4 k, the
/// four rows interleaved into columns of 4 bytes.
#[inline(always)]
unsafe fn interleave_k4(row: impl Fn(usize) -> __m128i, nr: usize, kp: usize, dst: *mut u8) {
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

/// `len` i32 accumulators at `p`, in place: f32 = fma(acc, scale, bias), plus the residual's
/// `len` values if there is one, then ReLU if asked.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn dequantize_row(
    p: *mut f32,
    len: usize,
    scale: f32,
    bias: f32,
    residual: Option<*const f32>,
    relu: bool,
) {
    let (vs, vb, zero) = (_mm256_set1_ps(scale), _mm256_set1_ps(bias), _mm256_setzero_ps());
    let f = |acc: __m256i, r: Option<__m256>| {
        let mut y = _mm256_fmadd_ps(_mm256_cvtepi32_ps(acc), vs, vb);
        if let Some(r) = r {
            y = _mm256_add_ps(y, r);
        }
        if relu {
            _mm256_max_ps(y, zero)
        } else {
            y
        }
    };
    let mut i = 0;
    while i + 8 <= len {
        let r = residual.map(|r| _mm256_loadu_ps(r.add(i)));
        _mm256_storeu_ps(p.add(i), f(_mm256_loadu_si256(p.add(i) as *const __m256i), r));
        i += 8;
    }
    if i < len {
        // The tail masked: the row's neighbour past `len` may be another thread's.
        let m = lanes(len - i);
        let r = residual.map(|r| _mm256_maskload_ps(r.add(i), m));
        _mm256_maskstore_ps(p.add(i), m, f(_mm256_maskload_epi32(p.add(i) as *const i32, m), r));
    }
}

/// A max pool's rows: o[i] = VMAXPS(v[i], o[i]), i.e. `if o < v { v }` (NaN skipped, ties keep o).
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn max_into(o: &mut [f32], v: &[f32]) {
    let n = o.len().min(v.len());
    let mut i = 0;
    while i + 8 <= n {
        let p = o.as_mut_ptr().add(i);
        _mm256_storeu_ps(p, _mm256_max_ps(_mm256_loadu_ps(v.as_ptr().add(i)), _mm256_loadu_ps(p)));
        i += 8;
    }
    for (o, &v) in o[i..n].iter_mut().zip(&v[i..n]) {
        *o = if *o < v { v } else { *o };
    }
}

/// A max pool's stride-2 row: out[ox] = the fold of row[2 ox + kx - pad] over kx = 0..kw, from
/// f32::MIN with `if m < v { v }` (VMAXPS(v, m): NaN taps skipped, ties keep the first), padded
/// taps read as f32::MIN (masked loads at the borders: no lane outside `row` is read).
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn max_row_stride2(row: &[f32], pad: usize, kw: usize, out: &mut [f32]) {
    let (idx, min) = (_mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7), _mm256_set1_ps(f32::MIN));
    let w = row.len() as isize;
    // The 8 values from row[start], lanes outside the row f32::MIN.
    let load = |start: isize| {
        if start >= 0 && start + 8 <= w {
            return _mm256_loadu_ps(row.as_ptr().offset(start));
        }
        let valid = _mm256_and_si256(
            _mm256_cmpgt_epi32(idx, _mm256_set1_epi32((-start - 1).clamp(-1, 8) as i32)),
            _mm256_cmpgt_epi32(_mm256_set1_epi32((w - start).clamp(0, 8) as i32), idx),
        );
        let v = _mm256_maskload_ps(row.as_ptr().wrapping_offset(start), valid);
        _mm256_blendv_ps(min, v, _mm256_castsi256_ps(valid))
    };
    for ox in (0..out.len()).step_by(8) {
        let mut m = min;
        for kx in (0..kw).step_by(2) {
            let start = (2 * ox + kx) as isize - pad as isize;
            let (even, odd) = even_odd(load(start), load(start + 8));
            m = _mm256_max_ps(even, m);
            if kx + 1 < kw {
                m = _mm256_max_ps(odd, m);
            }
        }
        let n = (out.len() - ox).min(8);
        if n == 8 {
            _mm256_storeu_ps(out.as_mut_ptr().add(ox), m);
        } else {
            let mut tail = [0f32; 8];
            _mm256_storeu_ps(tail.as_mut_ptr(), m);
            out[ox..].copy_from_slice(&tail[..n]);
        }
    }
}

/// Deinterleaves 16 floats (two vectors) into their even and odd positions.
#[inline(always)]
unsafe fn even_odd(a: __m256, b: __m256) -> (__m256, __m256) {
    // Per 128-bit half: a0 a2 b0 b2 | a4 a6 b4 b6, then the 64-bit quarters back in order.
    let e = _mm256_shuffle_ps::<0b10_00_10_00>(a, b);
    let o = _mm256_shuffle_ps::<0b11_01_11_01>(a, b);
    (
        _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(e))),
        _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(o))),
    )
}

/// Winograd F(2x2, 3x3), the columns' part of Bt d B for one row `t` of Bt d (2 tw + 2 values):
/// v0 = t[2x] - t[2x+2], v1 = t[2x+1] + t[2x+2], v2 = t[2x+2] - t[2x+1], v3 = t[2x+1] - t[2x+3]
/// for tiles x in blocks of 8; returns how many tiles it wrote (the rest is the caller's, with the
/// same operations).
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn winograd_columns(t: &[f32], v: [&mut [f32]; 4]) -> usize {
    let tw = v[0].len();
    debug_assert!(t.len() >= 2 * tw + 2 && v.iter().all(|r| r.len() == tw));
    let p = t.as_ptr();
    let mut x = 0;
    while x + 8 <= tw {
        let (e, o) = even_odd(_mm256_loadu_ps(p.add(2 * x)), _mm256_loadu_ps(p.add(2 * x + 8)));
        let (e2, o2) = even_odd(_mm256_loadu_ps(p.add(2 * x + 2)), _mm256_loadu_ps(p.add(2 * x + 10)));
        _mm256_storeu_ps(v[0].as_mut_ptr().add(x), _mm256_sub_ps(e, e2));
        _mm256_storeu_ps(v[1].as_mut_ptr().add(x), _mm256_add_ps(o, e2));
        _mm256_storeu_ps(v[2].as_mut_ptr().add(x), _mm256_sub_ps(e2, o));
        _mm256_storeu_ps(v[3].as_mut_ptr().add(x), _mm256_sub_ps(o, o2));
        x += 8;
    }
    x
}

/// Winograd F(2x2, 3x3), one output row of At M A for tiles in blocks of 8: `m` is the rows a0..a3,
/// b0..b3, c0..c3 of M (tw values each), s_j = a_j + b_j + c_j (or, `SECOND`, a_j - b_j - c_j),
/// then line[2x] = s0 + s1 + s2 + bias and line[2x+1] = s1 - s2 - s3 + bias, ReLU if asked: the
/// scalar code's operations in its order. Returns how many tiles it wrote.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn winograd_output<const SECOND: bool, const RELU: bool>(
    m: [&[f32]; 12],
    bias: f32,
    line: &mut [f32],
) -> usize {
    let tw = line.len() / 2;
    debug_assert!(m.iter().all(|r| r.len() == tw));
    let (vb, zero) = (_mm256_set1_ps(bias), _mm256_setzero_ps());
    let mut x = 0;
    while x + 8 <= tw {
        let l = |i: usize| _mm256_loadu_ps(m[i].as_ptr().add(x));
        let s = |j: usize| {
            if SECOND {
                _mm256_sub_ps(_mm256_sub_ps(l(j), l(4 + j)), l(8 + j))
            } else {
                _mm256_add_ps(_mm256_add_ps(l(j), l(4 + j)), l(8 + j))
            }
        };
        let (s0, s1, s2, s3) = (s(0), s(1), s(2), s(3));
        let mut y0 = _mm256_add_ps(_mm256_add_ps(_mm256_add_ps(s0, s1), s2), vb);
        let mut y1 = _mm256_add_ps(_mm256_sub_ps(_mm256_sub_ps(s1, s2), s3), vb);
        if RELU {
            // max(y, 0) gives 0 for a NaN, as f32::max does.
            (y0, y1) = (_mm256_max_ps(y0, zero), _mm256_max_ps(y1, zero));
        }
        // Interleave: y0[0] y1[0] y0[1] y1[1] ...
        let (lo, hi) = (_mm256_unpacklo_ps(y0, y1), _mm256_unpackhi_ps(y0, y1));
        let out = line.as_mut_ptr().add(2 * x);
        _mm256_storeu_ps(out, _mm256_permute2f128_ps::<0x20>(lo, hi));
        _mm256_storeu_ps(out.add(8), _mm256_permute2f128_ps::<0x31>(lo, hi));
        x += 8;
    }
    x
}

/// The direct fp32 convolution's tile (`narrow`): CO output channels x PV vectors of 8
/// consecutive output pixels. Per tap k, the pixels' inputs at `src + offsets[k]` (PV loads)
/// times the CO weights of `weights[k CO..]` (broadcast), fused into one accumulator each, from
/// zero; then + bias, ReLU if asked. Stores `stored` = (channels, pixels) at `dst` (channel
/// stride `ld`); a partial vector goes through the stack.
///
/// # Safety
/// Every tap of the tile's 8 PV pixels is readable from `src`; `dst` has the stored values;
/// `weights` holds offsets.len() x CO values and `bias` the stored channels'; the CPU has AVX2
/// and FMA.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn narrow_tile<const CO: usize, const PV: usize>(
    src: *const f32,
    offsets: &[usize],
    weights: &[f32],
    bias: &[f32],
    relu: bool,
    dst: *mut f32,
    ld: usize,
    (channels, pixels): (usize, usize),
) {
    debug_assert!(weights.len() == offsets.len() * CO && channels <= CO && bias.len() == channels);
    let mut acc = [[_mm256_setzero_ps(); PV]; CO];
    let w = weights.as_ptr();
    for (k, &off) in offsets.iter().enumerate() {
        let x: [__m256; PV] = std::array::from_fn(|v| _mm256_loadu_ps(src.add(off + 8 * v)));
        for (c, acc) in acc.iter_mut().enumerate() {
            let wk = _mm256_broadcast_ss(&*w.add(k * CO + c));
            for (acc, &x) in acc.iter_mut().zip(&x) {
                *acc = _mm256_fmadd_ps(wk, x, *acc);
            }
        }
    }
    for (c, (acc, &b)) in acc.iter().zip(bias).enumerate() {
        let b = _mm256_set1_ps(b);
        for (v, acc) in acc.iter().enumerate() {
            let mut y = _mm256_add_ps(*acc, b);
            if relu {
                y = _mm256_max_ps(y, _mm256_setzero_ps());
            }
            let (at, n) = (dst.add(c * ld + 8 * v), pixels.saturating_sub(8 * v).min(8));
            if n == 8 {
                _mm256_storeu_ps(at, y);
            } else if n > 0 {
                let mut lanes = [0f32; 8];
                _mm256_storeu_ps(lanes.as_mut_ptr(), y);
                std::ptr::copy_nonoverlapping(lanes.as_ptr(), at, n);
            }
        }
    }
}
