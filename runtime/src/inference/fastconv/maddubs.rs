//! Our int8 matrix kernels. For x86 CPUs without an 8-bit dot product (AVX2, or AVX-512 without
//! VNNI: AMD Zen 2/3, Intel Skylake): VPMADDUBSW (u8 x s8 pairs to i16) then VPMADDWD by ones
//! (i16 pairs to i32) stand in for VNNI's VPDPBUSD, over the same K4 layouts. With AVX-512 VNNI:
//! VPDPBUSD itself, tiles of 8 rows x 32 columns, each activation byte read as the u8 b + 128 and
//! the row's 128 x sum(w) taken off at the store: one instruction per row, 16 columns and 4 k
//! whatever the signs.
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
//! of accumulators is then a run of consecutive columns of one output channel, stored as is. The
//! direct path's channel lanes ([`matmul_direct_channels`]) swap the roles: 32 channels' weights
//! on the lanes (16 at a time on AVX2), one output pixel's input bytes broadcast.
//!
//! Why 8 x 32 on VNNI: each broadcast row feeds two VPDPBUSD, 10 loads for 16 of them where a
//! 16 x 16 tile needs 17; in isolation on Zen 5 (data in L1) that shape ran at 430-450 GMAC/s
//! against 370-410.

use std::arch::x86_64::*;

use super::direct::{CHANNEL_LANES, CHANNEL_TILE_PIXELS};

/// Output channels per A panel (accumulator registers per tile).
pub(super) const MR: usize = 8;
/// The longest K whose offset sums fit an i32 on VNNI (255 x 127 per term).
pub(super) const VNNI_MAX_K: usize = i32::MAX as usize / (255 * 127);

/// The A panels: weights [cout, k] as int8, rows padded to a multiple of the panel height
/// ([`MR`], or [`CHANNEL_LANES`] for [`matmul_direct_channels`]) and K to `kp` (a multiple of 4)
/// with zeros. Panel p holds rows p*height.. ; its bytes are [kb][row][4].
pub(super) struct PackedA {
    bytes: Vec<i32>,
    kp: usize,
    height: usize,
    /// Per row (padded rows 0), 128 x the sum of its weights: what [`Width::Vnni512`]'s offset
    /// activations add.
    offsets: Vec<i32>,
}

impl PackedA {
    pub(super) fn new(q: &[i8], cout: usize, k: usize, kp: usize, height: usize) -> Self {
        debug_assert!(kp.is_multiple_of(4) && kp >= k && q.len() == cout * k);
        let panels = cout.div_ceil(height);
        let mut bytes = vec![0i32; panels * height * kp / 4];
        for (o, row) in q.chunks_exact(k).enumerate() {
            let (p, r) = (o / height, o % height);
            for kb in 0..kp / 4 {
                let mut d = [0u8; 4];
                for (i, byte) in d.iter_mut().enumerate() {
                    *byte = row.get(4 * kb + i).map_or(0, |&v| v as u8);
                }
                bytes[(p * kp / 4 + kb) * height + r] = i32::from_le_bytes(d);
            }
        }
        let mut offsets: Vec<i32> =
            q.chunks_exact(k).map(|row| 128 * row.iter().map(|&v| v as i32).sum::<i32>()).collect();
        offsets.resize(panels * height, 0);
        PackedA { bytes, kp, height, offsets }
    }

    /// Panel `p`'s first dword.
    fn panel(&self, p: usize) -> *const i32 {
        self.bytes[p * self.height * self.kp / 4..].as_ptr()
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
    /// (output channels, output pixels) per tile on the direct path's channel lanes, where the
    /// width has them.
    pub(super) fn channel_tile(self) -> Option<(usize, usize)> {
        match self {
            Width::Avx2 => Some((AVX2_CHANNELS, AVX2_CHANNEL_TILE_PIXELS)),
            Width::Vnni512 => Some((CHANNEL_LANES, CHANNEL_TILE_PIXELS)),
            Width::Avx512 => None,
        }
    }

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
    debug_assert!(m0.is_multiple_of(MR) && a.height == MR);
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

/// [`matmul`] on AVX-512 VNNI: tiles of one A panel (8 rows) x up to [`VNNI_B`] B panels, A
/// outermost, so an A panel stays in L1 while the tiles pass over the B chunk (in L2). No sign
/// check: the offset covers every sign.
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
    let panels = cols.div_ceil(nr);
    for p in m0 / MR..m1.div_ceil(MR) {
        let rows = (m1 - p * MR).min(MR);
        let c = c.add((p * MR - m0) * ldc);
        let mut j = 0;
        while j < panels {
            let nb = (panels - j).min(VNNI_B);
            let segments: [[Segment; 1]; VNNI_B] = std::array::from_fn(|v| {
                [Segment { mask: lanes16(0, cols.saturating_sub((j + v) * nr).min(nr)), shift: 0 }]
            });
            let stores = segments.each_ref().map(|s| &s[..]);
            let (b, c) = (b.add(j * b_panel_bytes), c.add(j * nr));
            tile_vnni512_n::<false>(
                nb,
                a.panel(p),
                &a.offsets[p * MR..p * MR + rows],
                b,
                b_panel_bytes,
                &[],
                a.kp,
                c,
                ldc,
                &stores,
            );
            j += nb;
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
    debug_assert!(m0.is_multiple_of(MR) && a.height == MR && 4 * k_offsets.len() == a.kp);
    let nr = width.nr();
    let tile = |p: usize, q: usize, nb: usize, stores: &Stores| {
        let rows = (m1 - p * MR).min(MR);
        let (b, c) = (x.add(4 * q), c.wrapping_add(q + (p * MR - m0) * ldc));
        match (width, signed) {
            (Width::Vnni512, _) => {
                let offsets = &a.offsets[p * MR..p * MR + rows];
                tile_vnni512_n::<true>(nb, a.panel(p), offsets, b, 4 * nr, k_offsets, a.kp, c, ldc, stores)
            }
            (Width::Avx2, true) => tile_avx2::<true, true>(a.panel(p), b, k_offsets, a.kp, c, ldc, rows, stores[0]),
            (Width::Avx2, false) => tile_avx2::<false, true>(a.panel(p), b, k_offsets, a.kp, c, ldc, rows, stores[0]),
            (Width::Avx512, _) => unreachable!("no direct path at {width:?}: the kernel table names none"),
        }
    };
    // Each tile of pixels in turn: at q, over nb panels of nr pixels (up to VNNI_B on VNNI, one
    // on AVX2), with each panel's stores by output row.
    let group = if width == Width::Vnni512 { VNNI_B } else { 1 };
    let mut segments = [[Segment { mask: 0, shift: 0 }; 17]; VNNI_B];
    let mut each_tile = |f: &mut dyn FnMut(usize, usize, &Stores)| {
        let mut q = q0;
        while q < q1 {
            let (nb, mut counts) = ((q1 - q).div_ceil(nr).min(group), [0; VNNI_B]);
            for v in 0..nb {
                counts[v] = pixel_segments(q + v * nr, (q + (v + 1) * nr).min(q1), (wp, wo), &mut segments[v]);
            }
            f(q, nb, &std::array::from_fn(|v| &segments[v][..counts[v]]));
            q += nb * nr;
        }
    };
    let panels = m0 / MR..m1.div_ceil(MR);
    if width == Width::Vnni512 && (m1 - m0) * a.kp <= PIXELS_OUTER_A_BYTES {
        // Pixels outermost: a tile's two panels of input stay in L1 while every A panel passes
        // (from L2: A is small).
        each_tile(&mut |q, nb, stores| panels.clone().for_each(|p| tile(p, q, nb, stores)));
    } else {
        // A outermost: one 8-row panel stays in L1 while the tiles pass over the input (in L2),
        // and A (up to 2.4 MB in ResNet's last stage) is read once.
        for p in panels {
            each_tile(&mut |q, nb, stores| tile(p, q, nb, stores));
        }
    }
}

/// The stores of a direct tile's panel of pixels [start, end) (numbered over the row pitch
/// `wp`): per output row y it crosses, the lanes with x < wo, to y * wo + x = q - y (wp - wo).
/// Returns how many it wrote.
fn pixel_segments(start: usize, end: usize, (wp, wo): (usize, usize), out: &mut [Segment; 17]) -> usize {
    let mut count = 0;
    for y in start / wp..=(end - 1) / wp {
        let (lo, hi) = (start.max(y * wp), end.min(y * wp + wo));
        if lo < hi {
            out[count] = Segment { mask: lanes16(lo - start, hi - start), shift: -((y * (wp - wo)) as isize) };
            count += 1;
        }
    }
    count
}

/// The direct path with the output channels on the vector lanes: tiles of
/// [`Width::channel_tile`]'s output pixels x [`CHANNEL_LANES`] channels, each pixel's 4 bytes
/// per block of 4 k broadcast against the channels' weights (on VNNI 32 channels a tile, in two
/// zmm; on AVX2 16 at a time, in two ymm, the panel's two halves in turn). No pixel is computed
/// and thrown away (the pixel lanes compute the columns past each row's end and round the pixels
/// up to a panel), and a pixel's bytes can be anywhere: any stride. Rows [m0, m1) (m0 a multiple
/// of 32) of `a` (panels of [`CHANNEL_LANES`] rows) times the interleaved input `x` (as
/// [`matmul_direct`] reads it: offset by 128 on VNNI, `signed` saying on AVX2 whether any byte
/// is negative), for output pixels [n0, n1) (pixel n = y * wo + x at x + 4 stride (y * wp + x));
/// the i32 sums stored into `c` ([cout, ho * wo], row stride `ldc`, row 0 at `c`). Channels
/// outermost: a panel of weights (up to 147 KB) is read from memory once, then from L2 for each
/// tile of pixels.
///
/// # Safety
/// `x` holds every byte the offsets reach from those pixels, `c` has the rows and pixels
/// written, and the CPU has the width's ISA.
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn matmul_direct_channels(
    width: Width,
    a: &PackedA,
    m0: usize,
    m1: usize,
    x: *const u8,
    k_offsets: &[u32],
    signed: bool,
    (n0, n1): (usize, usize),
    (wp, wo, stride): (usize, usize, usize),
    c: *mut i32,
    ldc: usize,
) {
    debug_assert!(m0.is_multiple_of(CHANNEL_LANES) && a.height == CHANNEL_LANES && 4 * k_offsets.len() == a.kp);
    let (_, tile_pixels) = width.channel_tile().expect("matmul_direct_channels on a width without channel lanes");
    // Pixel r of the tile at t (a partial tile repeats its last pixel: read, never stored).
    fn pixels<const P: usize>(
        x: *const u8,
        t: usize,
        count: usize,
        (wp, wo, stride): (usize, usize, usize),
    ) -> [*const u8; P] {
        std::array::from_fn(|r| {
            let n = t + r.min(count - 1);
            x.wrapping_add(4 * stride * (n / wo * wp + n % wo))
        })
    }
    let geometry = (wp, wo, stride);
    for p in m0 / CHANNEL_LANES..m1.div_ceil(CHANNEL_LANES) {
        let rows = (m1 - p * CHANNEL_LANES).min(CHANNEL_LANES);
        let c = c.add((p * CHANNEL_LANES - m0) * ldc);
        for t in (n0..n1).step_by(tile_pixels) {
            let count = (n1 - t).min(tile_pixels);
            match width {
                Width::Vnni512 => tile_vnni512_channels(
                    a.panel(p),
                    &a.offsets[p * CHANNEL_LANES..][..CHANNEL_LANES],
                    pixels(x, t, count, geometry),
                    k_offsets,
                    a.kp,
                    c.add(t),
                    ldc,
                    (rows, count),
                ),
                Width::Avx2 => {
                    let px = pixels(x, t, count, geometry);
                    for half in 0..rows.div_ceil(AVX2_CHANNELS) {
                        // The half's 16 channels: 64 bytes into each block of 4 k's 128.
                        let a = (a.panel(p) as *const u8).add(4 * AVX2_CHANNELS * half);
                        let c = c.add(AVX2_CHANNELS * half * ldc + t);
                        let tile = ((rows - AVX2_CHANNELS * half).min(AVX2_CHANNELS), count);
                        if signed {
                            tile_avx2_channels::<true>(a, px, k_offsets, c, ldc, tile)
                        } else {
                            tile_avx2_channels::<false>(a, px, k_offsets, c, ldc, tile)
                        }
                    }
                }
                Width::Avx512 => unreachable!("no channel lanes at {width:?}"),
            }
        }
    }
}

/// One tile of [`matmul_direct_channels`]: pixel r's block kb at px[r] + k_offsets[kb], the
/// weights' at `a` + 128 kb; stores `rows` channels x `pixels` pixels of it into `c` (channel
/// row stride `ldc`), transposed: the lanes are channels, and a channel is an output row.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
unsafe fn tile_vnni512_channels(
    a: *const i32,
    offsets: &[i32],
    px: [*const u8; CHANNEL_TILE_PIXELS],
    k_offsets: &[u32],
    kp: usize,
    c: *mut i32,
    ldc: usize,
    (rows, pixels): (usize, usize),
) {
    let mut acc = [[_mm512_setzero_si512(); 2]; CHANNEL_TILE_PIXELS];
    let a = a as *const u8;
    for kb in 0..kp / 4 {
        let at = *k_offsets.get_unchecked(kb) as usize;
        let w = [_mm512_loadu_si512(a.add(128 * kb) as *const _), _mm512_loadu_si512(a.add(128 * kb + 64) as *const _)];
        for (acc, px) in acc.iter_mut().zip(px) {
            let b = _mm512_set1_epi32((px.add(at) as *const i32).read_unaligned());
            acc[0] = _mm512_dpbusd_epi32(acc[0], b, w[0]);
            acc[1] = _mm512_dpbusd_epi32(acc[1], b, w[1]);
        }
    }
    for v in 0..2 {
        let offset = _mm512_loadu_si512(offsets.as_ptr().add(16 * v) as *const _);
        let sums: [__m512i; CHANNEL_TILE_PIXELS] = std::array::from_fn(|r| _mm512_sub_epi32(acc[r][v], offset));
        let rows = rows.saturating_sub(16 * v).min(16);
        store_transposed(&sums, c.add(16 * v * ldc), ldc, (rows, pixels));
    }
}

/// Channels a tile of AVX2's channel lanes computes: two ymm of i32 lanes, half a panel.
const AVX2_CHANNELS: usize = 16;
/// Output pixels per tile of AVX2's channel lanes: 4 x 2 accumulators, with the two weight
/// registers, the ones and the broadcast about all that 16 ymm registers hold.
const AVX2_CHANNEL_TILE_PIXELS: usize = 4;

/// One tile of [`matmul_direct_channels`] on AVX2: pixel r's block kb at px[r] + k_offsets[kb],
/// 16 channels' weights at `a` + 128 kb (half a panel of [`CHANNEL_LANES`]); stores `rows`
/// channels x `pixels` pixels of it into `c` (channel row stride `ldc`), transposed. `SIGNED`:
/// some activation bytes are negative, and their sign moves onto the weights (as
/// [`tile_avx2`]'s).
#[target_feature(enable = "avx2")]
unsafe fn tile_avx2_channels<const SIGNED: bool>(
    a: *const u8,
    px: [*const u8; AVX2_CHANNEL_TILE_PIXELS],
    k_offsets: &[u32],
    c: *mut i32,
    ldc: usize,
    (rows, pixels): (usize, usize),
) {
    let ones = _mm256_set1_epi16(1);
    let mut acc = [[_mm256_setzero_si256(); 2]; AVX2_CHANNEL_TILE_PIXELS];
    for (kb, &at) in k_offsets.iter().enumerate() {
        let w = [_mm256_loadu_si256(a.add(128 * kb) as *const _), _mm256_loadu_si256(a.add(128 * kb + 32) as *const _)];
        for (acc, px) in acc.iter_mut().zip(px) {
            let b = _mm256_set1_epi32((px.add(at as usize) as *const i32).read_unaligned());
            let ub = if SIGNED { _mm256_abs_epi8(b) } else { b };
            for (acc, &w) in acc.iter_mut().zip(&w) {
                let sw = if SIGNED { _mm256_sign_epi8(w, b) } else { w };
                *acc = _mm256_add_epi32(*acc, _mm256_madd_epi16(_mm256_maddubs_epi16(ub, sw), ones));
            }
        }
    }
    if rows < AVX2_CHANNELS || pixels < AVX2_CHANNEL_TILE_PIXELS {
        let mut lanes = [[0i32; AVX2_CHANNELS]; AVX2_CHANNEL_TILE_PIXELS];
        for (l, s) in lanes.iter_mut().zip(&acc) {
            _mm256_storeu_si256(l.as_mut_ptr() as *mut _, s[0]);
            _mm256_storeu_si256(l.as_mut_ptr().add(8) as *mut _, s[1]);
        }
        for o in 0..rows {
            for (r, l) in lanes.iter().enumerate().take(pixels) {
                *c.add(o * ldc + r) = l[o];
            }
        }
        return;
    }
    // Per ymm v (channels 8v..8v+8) and 128-bit lane L: t interleaves the pixel pairs, u then
    // holds channel 8v + j's pixels 0-3 in lane 0 and 8v + 4 + j's in lane 1.
    for v in 0..2 {
        let (t0, t1) = (_mm256_unpacklo_epi32(acc[0][v], acc[1][v]), _mm256_unpackhi_epi32(acc[0][v], acc[1][v]));
        let (t2, t3) = (_mm256_unpacklo_epi32(acc[2][v], acc[3][v]), _mm256_unpackhi_epi32(acc[2][v], acc[3][v]));
        let u = [
            _mm256_unpacklo_epi64(t0, t2),
            _mm256_unpackhi_epi64(t0, t2),
            _mm256_unpacklo_epi64(t1, t3),
            _mm256_unpackhi_epi64(t1, t3),
        ];
        for (j, u) in u.into_iter().enumerate() {
            let o = 8 * v + j;
            _mm_storeu_si128(c.add(o * ldc) as *mut __m128i, _mm256_castsi256_si128(u));
            _mm_storeu_si128(c.add((o + 4) * ldc) as *mut __m128i, _mm256_extracti128_si256::<1>(u));
        }
    }
}

/// `sums[r]` holds pixel r's 16 channels: channel o's pixels [0, pixels) go to c + o * ldc, for
/// o < rows. A full tile is transposed in registers (two 8x8 blocks of dwords), a partial one
/// through the stack.
#[target_feature(enable = "avx512f")]
unsafe fn store_transposed(
    sums: &[__m512i; CHANNEL_TILE_PIXELS],
    c: *mut i32,
    ldc: usize,
    (rows, pixels): (usize, usize),
) {
    if pixels < CHANNEL_TILE_PIXELS {
        let mut lanes = [[0i32; 16]; CHANNEL_TILE_PIXELS];
        for (l, s) in lanes.iter_mut().zip(sums) {
            _mm512_storeu_si512(l.as_mut_ptr() as *mut _, *s);
        }
        for o in 0..rows {
            for (r, l) in lanes.iter().enumerate().take(pixels) {
                *c.add(o * ldc + r) = l[o];
            }
        }
        return;
    }
    // Per 128-bit lane L (channels 4L..4L+4): t interleaves pixel pairs, u then holds channel
    // 4L + j's pixels 0-3 (u[j]) and 4-7 (u[4 + j]).
    let t: [__m512i; 8] = std::array::from_fn(|i| {
        let (a, b) = (sums[2 * (i / 2) % 8], sums[2 * (i / 2) % 8 + 1]);
        if i % 2 == 0 {
            _mm512_unpacklo_epi32(a, b)
        } else {
            _mm512_unpackhi_epi32(a, b)
        }
    });
    // t[0], t[1]: pixels 0,1 (lo, hi); t[2], t[3]: pixels 2,3; t[4..8]: pixels 4-7.
    let half = |t0: __m512i, t1: __m512i, t2: __m512i, t3: __m512i| {
        [
            _mm512_unpacklo_epi64(t0, t2),
            _mm512_unpackhi_epi64(t0, t2),
            _mm512_unpacklo_epi64(t1, t3),
            _mm512_unpackhi_epi64(t1, t3),
        ]
    };
    let (lo, hi) = (half(t[0], t[1], t[2], t[3]), half(t[4], t[5], t[6], t[7]));
    for j in 0..4 {
        // [lo.L0, lo.L1, hi.L0, hi.L1] then [lo.L0, hi.L0, lo.L1, hi.L1]: channels j and 4 + j.
        let a = _mm512_shuffle_i32x4::<0b01_00_01_00>(lo[j], hi[j]);
        let a = _mm512_shuffle_i32x4::<0b11_01_10_00>(a, a);
        let b = _mm512_shuffle_i32x4::<0b11_10_11_10>(lo[j], hi[j]);
        let b = _mm512_shuffle_i32x4::<0b11_01_10_00>(b, b);
        for (o, row) in [
            (j, _mm512_castsi512_si256(a)),
            (4 + j, _mm512_extracti64x4_epi64::<1>(a)),
            (8 + j, _mm512_castsi512_si256(b)),
            (12 + j, _mm512_extracti64x4_epi64::<1>(b)),
        ] {
            if o < rows {
                _mm256_storeu_si256(c.add(o * ldc) as *mut __m256i, row);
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

/// B panels a VNNI tile multiplies at once: 2 x 16 columns x 8 rows is 16 accumulators.
const VNNI_B: usize = 2;

/// Per B panel of a tile, how its rows are stored.
type Stores<'a> = [&'a [Segment]; VNNI_B];

/// The most A bytes (rows x K) for which [`matmul_direct`] on VNNI puts the pixels outermost
/// (every A panel read once per tile of pixels, from L2).
const PIXELS_OUTER_A_BYTES: usize = 256 * 1024;

/// [`tile_vnni512`] over `nb` (1 to [`VNNI_B`]) B panels.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
unsafe fn tile_vnni512_n<const DIRECT: bool>(
    nb: usize,
    a: *const i32,
    offsets: &[i32],
    b: *const u8,
    b_step: usize,
    k_offsets: &[u32],
    kp: usize,
    c: *mut i32,
    ldc: usize,
    stores: &Stores,
) {
    if nb >= 2 {
        tile_vnni512::<DIRECT, 2>(a, offsets, b, b_step, k_offsets, kp, c, ldc, [stores[0], stores[1]])
    } else {
        tile_vnni512::<DIRECT, 1>(a, offsets, b, b_step, k_offsets, kp, c, ldc, [stores[0]])
    }
}

/// One tile: up to MR rows (one A panel) x NB panels of 16 columns, `kp` deep; stores
/// `offsets.len()` rows of it, panel v's lanes of each row as `store[v]` says (shifts from the
/// panel's column 0, 16 v from `c`). Each activation byte b is read as the u8 b + 128, so one
/// VPDPBUSD per row, panel and block of 4 k covers every sign; the row's 128 x sum(w) is taken
/// off at the store. B: packed panels `b_step` apart (block kb at + 64 kb, flipped here), or,
/// `DIRECT`, the interleaved input (block kb at + k_offsets[kb], flipped already).
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
unsafe fn tile_vnni512<const DIRECT: bool, const NB: usize>(
    a: *const i32,
    offsets: &[i32],
    b: *const u8,
    b_step: usize,
    k_offsets: &[u32],
    kp: usize,
    c: *mut i32,
    ldc: usize,
    store: [&[Segment]; NB],
) {
    let flip = _mm512_set1_epi8(-128);
    let mut acc = [[_mm512_setzero_si512(); NB]; MR];
    for kb in 0..kp / 4 {
        let at = if DIRECT { *k_offsets.get_unchecked(kb) as usize } else { kb * 64 };
        let ub: [__m512i; NB] = std::array::from_fn(|v| {
            let bv = _mm512_loadu_si512(b.add(v * b_step + at) as *const _);
            if DIRECT {
                bv
            } else {
                _mm512_xor_si512(bv, flip)
            }
        });
        let ak = a.add(kb * MR);
        for (r, acc) in acc.iter_mut().enumerate() {
            let w = _mm512_set1_epi32(*ak.add(r));
            for (acc, &ub) in acc.iter_mut().zip(&ub) {
                *acc = _mm512_dpbusd_epi32(*acc, ub, w);
            }
        }
    }
    for (r, (acc, &offset)) in acc.iter().zip(offsets).enumerate() {
        let offset = _mm512_set1_epi32(offset);
        for (v, (acc, segments)) in acc.iter().zip(store).enumerate() {
            let v_acc = _mm512_sub_epi32(*acc, offset);
            for s in segments {
                let at = (r * ldc + 16 * v) as isize + s.shift;
                _mm512_mask_storeu_epi32(c.wrapping_offset(at), s.mask, v_acc);
            }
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
        // 37 columns: on VNNI a tile of two panels, then a lone and partial third.
        let (cout, k, cols): (usize, usize, usize) = (19, 37, 37);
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
            let packed = PackedA::new(&a, cout, k, kp, MR);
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
