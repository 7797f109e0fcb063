//! Our int8 matrix kernels. For x86 CPUs without an 8-bit dot product (AVX2, or AVX-512 without
//! VNNI: AMD Zen 2/3, Intel Skylake): VPMADDUBSW (u8 x s8 pairs to i16) then VPMADDWD by ones
//! (i16 pairs to i32) stand in for VNNI's VPDPBUSD, over the same K4 layouts. With AVX-512 VNNI:
//! VPDPBUSD itself, 16 rows x 16 columns, each activation byte read as the u8 b + 128 and the
//! row's 128 x sum(w) taken off at the store: one instruction per row and 4 k whatever the signs.
//!
//! Why it is exact: activations and weights are both in [-127, 127]. An activation block with no
//! negative byte (every convolution fed by a ReLU) is the u8 operand as it is; otherwise the
//! activation's sign moves onto the weight (|b| x sign(b)·a, the `SIGNED` variant, one more op).
//! Either way a pair sums to at most 2 x 127 x 127 = 32258 < 2^15: VPMADDUBSW never saturates,
//! and the i32 sums are the ones every other int8 kernel computes, bit for bit. On VNNI the
//! offset activations (1 to 255) times the weights sum into i32 without saturation (VPDPBUSD, not
//! VPDPBUSDS) for K up to [`VNNI_MAX_K`] (66,311); minus the exact 128 x sum(w), the same
//! sums again.
//!
//! Layout: the vector lanes are output columns. B is the packer's K4 panel (per block of 4 k,
//! each column's 4 bytes: 8 columns in a ymm, 16 in a zmm); A is packed here in panels of
//! [`MR`] rows (per block of 4 k, each row's 4 bytes, broadcast one row at a time). A tile's row
//! of accumulators is then a run of consecutive columns of one output channel, stored as is.

use std::arch::x86_64::*;

/// Output channels per A panel (accumulator registers per tile).
pub(super) const MR: usize = 8;
/// The longest K whose offset sums fit an i32 on VNNI (255 x 127 per term).
pub(super) const VNNI_MAX_K: usize = i32::MAX as usize / (255 * 127);

/// The A panels: weights [cout, k] as int8, rows padded to a multiple of [`MR`] and K to `kp` (a
/// multiple of 4) with zeros. Panel p holds rows p*MR.. ; its bytes are [kb][row][4].
pub(super) struct PackedA {
    bytes: Vec<i32>,
    kp: usize,
    /// Per row, 128 x the sum of its weights: what [`Width::Vnni512`]'s offset activations add.
    offsets: Vec<i32>,
}

impl PackedA {
    pub(super) fn new(q: &[i8], cout: usize, k: usize, kp: usize) -> Self {
        debug_assert!(kp.is_multiple_of(4) && kp >= k && q.len() == cout * k);
        let panels = cout.div_ceil(MR);
        let mut bytes = vec![0i32; panels * MR * kp / 4];
        for (o, row) in q.chunks_exact(k).enumerate() {
            let (p, r) = (o / MR, o % MR);
            for kb in 0..kp / 4 {
                let mut d = [0u8; 4];
                for (i, byte) in d.iter_mut().enumerate() {
                    *byte = row.get(4 * kb + i).map_or(0, |&v| v as u8);
                }
                bytes[(p * kp / 4 + kb) * MR + r] = i32::from_le_bytes(d);
            }
        }
        let offsets = q.chunks_exact(k).map(|row| 128 * row.iter().map(|&v| v as i32).sum::<i32>()).collect();
        PackedA { bytes, kp, offsets }
    }

    /// Panel `p`'s first dword.
    fn panel(&self, p: usize) -> *const i32 {
        self.bytes[p * MR * self.kp / 4..].as_ptr()
    }
}

/// Which register width the kernel runs at (the packer's B panel width follows).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Width {
    /// ymm, 8 columns per B panel.
    Avx2,
    /// zmm, 16 columns per B panel (AVX-512 BW).
    Avx512,
    /// zmm, 16 columns per B panel, VPDPBUSD (AVX-512 VNNI) on the activations offset by 128.
    Vnni512,
}

impl Width {
    pub(super) fn nr(self) -> usize {
        match self {
            Width::Avx2 => 8,
            Width::Avx512 | Width::Vnni512 => 16,
        }
    }
}

/// The i32 sums of rows [m0, m1) (m0 a multiple of MR) of A times the B panels at `b` (each
/// `b_panel_bytes` apart, `kp` deep) for output columns [0, cols), stored into `c` (row stride
/// `ldc` i32, column 0 at `c`, row m0 first).
///
/// # Safety
/// `b` holds ceil(cols / nr) panels, `c` has the rows and columns written, and the CPU has the
/// width's ISA (AVX2, or AVX-512 F/BW).
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn matmul(
    width: Width,
    a: &PackedA,
    m0: usize,
    m1: usize,
    b: *const u8,
    b_panel_bytes: usize,
    cols: usize,
    c: *mut i32,
    ldc: usize,
) {
    debug_assert!(m0.is_multiple_of(MR));
    if width == Width::Vnni512 {
        return matmul_vnni512(a, m0, m1, b, b_panel_bytes, cols, c, ldc);
    }
    let nr = width.nr();
    let panels = cols.div_ceil(nr);
    // Each B panel's sign is read once per block of panels, not once per row panel: the check
    // reads the whole panel, and a 64-channel convolution has 8 row panels.
    let mut signed = [false; SIGN_BLOCK];
    for j0 in (0..panels).step_by(SIGN_BLOCK) {
        let j1 = (j0 + SIGN_BLOCK).min(panels);
        for j in j0..j1 {
            signed[j - j0] = has_negative(b.add(j * b_panel_bytes), a.kp * nr);
        }
        for p in m0 / MR..m1.div_ceil(MR) {
            let rows = (m1 - p * MR).min(MR);
            let a_panel = a.panel(p);
            let c_rows = c.add((p * MR - m0) * ldc);
            for j in j0..j1 {
                let bp = b.add(j * b_panel_bytes);
                let (cp, n) = (c_rows.add(j * nr), (cols - j * nr).min(nr));
                let store = [Segment { mask: lanes16(0, n), shift: 0 }];
                match (width, signed[j - j0]) {
                    (Width::Avx2, true) => tile_avx2::<true, false>(a_panel, bp, &[], a.kp, cp, ldc, rows, &store),
                    (Width::Avx2, false) => tile_avx2::<false, false>(a_panel, bp, &[], a.kp, cp, ldc, rows, &store),
                    (Width::Avx512, true) => tile_avx512::<true>(a_panel, bp, a.kp, cp, ldc, rows, n),
                    (Width::Avx512, false) => tile_avx512::<false>(a_panel, bp, a.kp, cp, ldc, rows, n),
                    (Width::Vnni512, _) => unreachable!("the VNNI tiles run in matmul_vnni512"),
                }
            }
        }
    }
}

/// B panels whose signs [`matmul`] checks together (a small stack array).
const SIGN_BLOCK: usize = 64;

/// Whether any of the `len` bytes at `p` (a multiple of 32) is negative: the sign check of a B
/// panel at either width (every CPU with AVX-512 BW has AVX2, and the check is a small part of a
/// tile's time).
#[target_feature(enable = "avx2")]
unsafe fn has_negative(p: *const u8, len: usize) -> bool {
    let mut any = _mm256_setzero_si256();
    for i in (0..len).step_by(32) {
        any = _mm256_or_si256(any, _mm256_loadu_si256(p.add(i) as *const __m256i));
    }
    _mm256_movemask_epi8(any) != 0
}

/// One tile: MR rows x 8 columns, `kp` deep; stores `rows` rows of it, each row's lanes as
/// `store` says. B: a packed panel (block kb at b + 32 kb), or, `DIRECT`, the interleaved input
/// (block kb at b + k_offsets[kb]). A partial row goes through the stack: AVX2's masked store is
/// microcoded and slow on AMD cores, and on the direct path a row's end falls inside a tile often.
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
unsafe fn tile_avx2<const SIGNED: bool, const DIRECT: bool>(
    a: *const i32,
    b: *const u8,
    k_offsets: &[u32],
    kp: usize,
    c: *mut i32,
    ldc: usize,
    rows: usize,
    store: &[Segment],
) {
    let ones = _mm256_set1_epi16(1);
    let mut acc = [_mm256_setzero_si256(); MR];
    for kb in 0..kp / 4 {
        let at = if DIRECT { *k_offsets.get_unchecked(kb) as usize } else { kb * 32 };
        let bv = _mm256_loadu_si256(b.add(at) as *const __m256i);
        let ub = if SIGNED { _mm256_abs_epi8(bv) } else { bv };
        let ak = a.add(kb * MR);
        for (r, acc) in acc.iter_mut().enumerate() {
            let av = _mm256_set1_epi32(*ak.add(r));
            let sv = if SIGNED { _mm256_sign_epi8(av, bv) } else { av };
            *acc = _mm256_add_epi32(*acc, _mm256_madd_epi16(_mm256_maddubs_epi16(ub, sv), ones));
        }
    }
    for (r, acc) in acc.iter().enumerate().take(rows) {
        for seg in store {
            let dst = c.wrapping_offset((r * ldc) as isize + seg.shift);
            if seg.mask == 0xFF {
                _mm256_storeu_si256(dst as *mut __m256i, *acc);
            } else {
                let mut lanes = [0i32; 8];
                _mm256_storeu_si256(lanes.as_mut_ptr() as *mut __m256i, *acc);
                for (j, &v) in lanes.iter().enumerate() {
                    if seg.mask & (1 << j) != 0 {
                        *dst.add(j) = v;
                    }
                }
            }
        }
    }
}

/// One tile: MR rows x 16 columns, `kp` deep; stores `rows` x `cols` of it.
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn tile_avx512<const SIGNED: bool>(
    a: *const i32,
    b: *const u8,
    kp: usize,
    c: *mut i32,
    ldc: usize,
    rows: usize,
    cols: usize,
) {
    let (ones, zero) = (_mm512_set1_epi16(1), _mm512_setzero_si512());
    let mut acc = [_mm512_setzero_si512(); MR];
    for kb in 0..kp / 4 {
        let bv = _mm512_loadu_si512(b.add(kb * 64) as *const _);
        // AVX-512 has no VPSIGNB: negate the weight bytes under the activations' sign mask.
        let (ub, neg) = if SIGNED { (_mm512_abs_epi8(bv), _mm512_movepi8_mask(bv)) } else { (bv, 0) };
        let ak = a.add(kb * MR);
        for (r, acc) in acc.iter_mut().enumerate() {
            let av = _mm512_set1_epi32(*ak.add(r));
            let sv = if SIGNED { _mm512_mask_sub_epi8(av, neg, zero, av) } else { av };
            *acc = _mm512_add_epi32(*acc, _mm512_madd_epi16(_mm512_maddubs_epi16(ub, sv), ones));
        }
    }
    let mask = if cols >= 16 { 0xFFFF } else { ((1u32 << cols) - 1) as u16 };
    for (r, acc) in acc.iter().enumerate().take(rows) {
        _mm512_mask_storeu_epi32(c.add(r * ldc), mask, *acc);
    }
}

/// [`matmul`] on AVX-512 VNNI: two A panels (16 rows) a tile, for each B load. No sign check:
/// the offset covers every sign.
#[allow(clippy::too_many_arguments)]
unsafe fn matmul_vnni512(
    a: &PackedA,
    m0: usize,
    m1: usize,
    b: *const u8,
    b_panel_bytes: usize,
    cols: usize,
    c: *mut i32,
    ldc: usize,
) {
    let nr = Width::Vnni512.nr();
    for p in (m0 / MR..m1.div_ceil(MR)).step_by(2) {
        let rows = (m1 - p * MR).min(2 * MR);
        let c_rows = c.add((p * MR - m0) * ldc);
        let offsets = &a.offsets[p * MR..p * MR + rows];
        for j in 0..cols.div_ceil(nr) {
            let n = (cols - j * nr).min(nr);
            let store = [Segment { mask: lanes16(0, n), shift: 0 }];
            tile_vnni512::<false>(
                a.panel(p),
                offsets,
                b.add(j * b_panel_bytes),
                &[],
                a.kp,
                c_rows.add(j * nr),
                ldc,
                &store,
            );
        }
    }
}

/// The direct path's product (`direct`) at `width` (VNNI or AVX2): rows [m0, m1) (m0 a multiple
/// of MR) of A times the interleaved input `x`, for output pixels [q0, q1) numbered over the
/// input's row pitch `wp` (pixel q at x + 4 q, block kb of 4 k at `k_offsets[kb]` from it; on
/// VNNI each byte offset by 128, on AVX2 as it is, `signed` saying whether any is negative).
/// Stores the i32 sums of the pixels with q % wp < wo into `c` ([cout, ho * wo], row stride
/// `ldc`, row 0 at `c`), the others not at all.
///
/// # Safety
/// `x` holds every byte the offsets reach from pixels [q0, q0 + nr ceil((q1 - q0) / nr)), `c`
/// has the rows and pixels written, and the CPU has the width's ISA.
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn matmul_direct(
    width: Width,
    a: &PackedA,
    m0: usize,
    m1: usize,
    x: *const u8,
    k_offsets: &[u32],
    signed: bool,
    (q0, q1): (usize, usize),
    (wp, wo): (usize, usize),
    c: *mut i32,
    ldc: usize,
) {
    debug_assert!(m0.is_multiple_of(MR) && 4 * k_offsets.len() == a.kp);
    let nr = width.nr();
    // Two A panels a tile on VNNI (16 accumulators), one on AVX2.
    let panels = if width == Width::Vnni512 { 2 } else { 1 };
    let mut store = [Segment { mask: 0, shift: 0 }; 17];
    for p in (m0 / MR..m1.div_ceil(MR)).step_by(panels) {
        let rows = (m1 - p * MR).min(panels * MR);
        let c_rows = c.add((p * MR - m0) * ldc);
        for q in (q0..q1).step_by(nr) {
            // The tile's pixels by output row: row y's stored ones go to y * wo + x = q - y (wp - wo).
            let end = (q + nr).min(q1);
            let mut segments = 0;
            for y in q / wp..=(end - 1) / wp {
                let (lo, hi) = (q.max(y * wp), end.min(y * wp + wo));
                if lo < hi {
                    store[segments] = Segment { mask: lanes16(lo - q, hi - q), shift: -((y * (wp - wo)) as isize) };
                    segments += 1;
                }
            }
            let (b, c, store) = (x.add(4 * q), c_rows.wrapping_add(q), &store[..segments]);
            match (width, signed) {
                (Width::Vnni512, _) => {
                    let offsets = &a.offsets[p * MR..p * MR + rows];
                    tile_vnni512::<true>(a.panel(p), offsets, b, k_offsets, a.kp, c, ldc, store)
                }
                (Width::Avx2, true) => tile_avx2::<true, true>(a.panel(p), b, k_offsets, a.kp, c, ldc, rows, store),
                (Width::Avx2, false) => tile_avx2::<false, true>(a.panel(p), b, k_offsets, a.kp, c, ldc, rows, store),
                (Width::Avx512, _) => unreachable!("no direct path at {width:?}: the kernel table names none"),
            }
        }
    }
}

/// Whether any of the `len` bytes at `p` is negative (int8): the direct path's sign check of its
/// whole input, once a run.
///
/// # Safety
/// `p` has `len` bytes, and the CPU has AVX2.
pub(super) unsafe fn any_negative(p: *const u8, len: usize) -> bool {
    let whole = len / 32 * 32;
    has_negative(p, whole) || (whole..len).any(|i| *p.add(i) >= 0x80)
}

/// Lanes [lo, hi) of a 16-lane mask.
fn lanes16(lo: usize, hi: usize) -> u16 {
    (((1u32 << hi) - 1) & !((1u32 << lo) - 1)) as u16
}

/// Part of a tile's row stored at one place: the lanes of `mask`, `shift` i32 from the tile's
/// column 0.
#[derive(Clone, Copy)]
struct Segment {
    mask: u16,
    shift: isize,
}

/// One tile: up to 2 MR rows (two A panels) x 16 columns, `kp` deep; stores `offsets.len()` rows
/// of it, each row's lanes as `store` says. Each activation byte b is read as the u8 b + 128, so
/// one VPDPBUSD per row and block of 4 k covers every sign; the row's 128 x sum(w) is taken off
/// at the store. B: a packed panel (block kb at b + 64 kb, flipped here), or, `DIRECT`, the
/// interleaved input (block kb at b + k_offsets[kb], flipped already).
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
unsafe fn tile_vnni512<const DIRECT: bool>(
    a: *const i32,
    offsets: &[i32],
    b: *const u8,
    k_offsets: &[u32],
    kp: usize,
    c: *mut i32,
    ldc: usize,
    store: &[Segment],
) {
    let flip = _mm512_set1_epi8(-128);
    let mut acc = [_mm512_setzero_si512(); 2 * MR];
    // The second panel follows the first in memory (MR * kp bytes on). A last panel without a
    // second (8 rows or fewer left) runs alone.
    let second = offsets.len() > MR;
    let a2 = a.add(MR * kp / 4);
    for kb in 0..kp / 4 {
        let ub = if DIRECT {
            _mm512_loadu_si512(b.add(*k_offsets.get_unchecked(kb) as usize) as *const _)
        } else {
            _mm512_xor_si512(_mm512_loadu_si512(b.add(kb * 64) as *const _), flip)
        };
        let ak = a.add(kb * MR);
        for r in 0..MR {
            acc[r] = _mm512_dpbusd_epi32(acc[r], ub, _mm512_set1_epi32(*ak.add(r)));
        }
        if second {
            let ak = a2.add(kb * MR);
            for r in 0..MR {
                acc[MR + r] = _mm512_dpbusd_epi32(acc[MR + r], ub, _mm512_set1_epi32(*ak.add(r)));
            }
        }
    }
    for (r, (acc, &offset)) in acc.iter().zip(offsets).enumerate() {
        let v = _mm512_sub_epi32(*acc, _mm512_set1_epi32(offset));
        for s in store {
            _mm512_mask_storeu_epi32(c.wrapping_offset((r * ldc) as isize + s.shift), s.mask, v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against plain i32 arithmetic, at the extremes (-127 x -127 in every pair, where a
    /// saturating i16 would show) and with mixed signs, odd K and partial tiles, at each width.
    #[test]
    fn tiles_sum_int8_products_exactly() {
        let widths: Vec<Width> = [
            (Width::Avx2, crate::inference::isa::avx2()),
            (Width::Avx512, crate::inference::isa::avx512()),
            (Width::Vnni512, crate::inference::isa::avx512_vnni()),
        ]
        .into_iter()
        .filter_map(|(w, has)| {
            if !has {
                eprintln!("SKIPPED: maddubs int8 kernel at {w:?}: this CPU (within PPGEO_ISA) lacks it");
            }
            has.then_some(w)
        })
        .collect();
        let (cout, k, cols): (usize, usize, usize) = (19, 37, 21);
        let kp = k.div_ceil(4) * 4;
        let mut s = 7u64;
        let mut next = |lo: i32| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (lo + ((s >> 33) % (128 - lo) as u64) as i32) as i8
        };
        for (case, lo) in [("extremes", 127), ("non-negative", 0), ("mixed", -127)] {
            let pick = |next: &mut dyn FnMut(i32) -> i8| if lo == 127 { -127 } else { next(lo) };
            let a: Vec<i8> = (0..cout * k).map(|_| if lo == 127 { -127 } else { next(-127) }).collect();
            let bm: Vec<i8> = (0..k * cols).map(|_| pick(&mut next)).collect(); // [k][col]
            let want: Vec<i32> = (0..cout * cols)
                .map(|i| (0..k).map(|kk| a[i / cols * k + kk] as i32 * bm[kk * cols + i % cols] as i32).sum())
                .collect();
            let packed = PackedA::new(&a, cout, k, kp);
            for &width in &widths {
                let nr = width.nr();
                let panels = cols.div_ceil(nr);
                let mut b = vec![0u8; panels * kp * nr];
                for j in 0..cols {
                    for kk in 0..k {
                        b[(j / nr) * kp * nr + (kk / 4) * nr * 4 + (j % nr) * 4 + kk % 4] = bm[kk * cols + j] as u8;
                    }
                }
                // Rows split as two threads would: [0, 8) and [8, cout) (a pair of panels and a
                // lone one for the VNNI tile), and all at once.
                for split in [&[(0, 8), (8, cout)][..], &[(0, cout)]] {
                    let mut c = vec![i32::MIN; cout * cols];
                    for &(m0, m1) in split {
                        unsafe {
                            matmul(
                                width,
                                &packed,
                                m0,
                                m1,
                                b.as_ptr(),
                                kp * nr,
                                cols,
                                c.as_mut_ptr().add(m0 * cols),
                                cols,
                            )
                        };
                    }
                    assert_eq!(c, want, "{case} at {width:?}, rows split {split:?}");
                }
            }
        }
    }
}
