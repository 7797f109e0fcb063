//! int8 convolutions read straight from the quantised input (an implicit matrix product): no
//! im2col.
//!
//! Why: im2col copies each input byte kh*kw times into B panels (9x the input on a 3x3
//! convolution), and on a CPU with an 8-bit dot product that copy was a seventh of the int8
//! encoder's time, the tiles most of the rest. Here the tiles read the input itself.
//!
//! Layout: the quantised input is stored as `groups` = ceil(cin / 4) planes of padded rows,
//! `pitch` pixels apart, each pixel four channels' bytes side by side. For VNNI each byte is
//! offset by 128 (VPDPBUSD's unsigned operand, as the packed VNNI tile reads it; a padded or
//! missing channel is 128, a zero); for the VPMADDUBSW kernel it is the int8 value itself (its
//! sign handled as on the packed path, once for the whole input). K is ordered (group, ky, kx,
//! channel of the group), the weights reordered to match at load (a missing channel's weight is
//! zero). Then the block of 4 k at (group, ky, kx) for output pixel (y, x) is the 4 bytes of
//! padded pixel (s y + ky, s x + kx) of the group's plane, at a fixed offset per block from the
//! pixel's own.
//!
//! Two ways to put that on the vector lanes ([`Lanes`]):
//! - **Channel lanes**: output channels' weights on the lanes, one output pixel's 4 bytes
//!   broadcast per register: on VNNI 32 channels x 8 pixels a tile, on AVX2 16 x 4 (the shape
//!   onnxruntime's AVX2 u8s8 convolution takes too). Only the output pixels are computed, at any
//!   stride.
//! - **Pixel lanes** (stride 1; VNNI and AVX2): 16 (8 on AVX2) consecutive output pixels are one
//!   64-byte (32-byte) load per block of 4 k. Output pixels are numbered over the pitch, so a
//!   tile runs on across the end of a row; the pitch - wo columns past each row's end are
//!   computed and not stored.
//!
//! With zero padding a row's right border is the next row's left one (pitch w + pad: one wasted
//! column per row on a 3x3 convolution, not two); a reflected border differs on each side, and a
//! kernel narrower than the padding's two sides has outputs past w + pad (pitch w + 2 pad for
//! both).

use super::packing::{mirror_columns, mirror_rows};
use super::quant::quantize_activations;
use super::Geometry;

/// Bytes the kernel may read past the last group's plane: a tile's 16 pixels start at most 15
/// before the plane's end.
const SLACK: usize = 64;

/// What packing one byte of a strided convolution's im2col panels costs, in multiply-adds of
/// the tiles: so that the stems (7x7 stride 2 over 3 or 6 channels) take channel lanes even with
/// K grown by a third in groups of 4 channels. On Zen 5 that made the encoder's stem 0.90 -> 0.71
/// ms and PoseNet's 1.38 -> 1.10 (the fastest of 40 interleaved runs each).
const STRIDED_PACK_MACS: usize = 32;

/// Output channels per weight panel on channel lanes (a VNNI tile's two zmm of i32 lanes, two
/// AVX2 tiles), and so the block a team part takes.
pub(super) const CHANNEL_LANES: usize = 32;
/// Output pixels per tile on VNNI's channel lanes, each one broadcast register.
pub(super) const CHANNEL_TILE_PIXELS: usize = 8;

/// What a direct tile's vector lanes hold.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Lanes {
    /// Consecutive output pixels (over the row pitch), one output channel per register.
    Pixels,
    /// Output channels (32 on VNNI, 16 on AVX2), one output pixel per register.
    Channels,
}

/// One convolution's view of its quantised input.
pub(super) struct Direct {
    /// ceil(cin / 4): the input's channel groups.
    groups: usize,
    /// Each byte is the int8 value plus 128 (VNNI's unsigned operand), not the value itself.
    offset: bool,
    cin: usize,
    /// Pixels from one row to the next.
    pub(super) pitch: usize,
    /// Bytes of a group's plane: hp rows, then the last row's right border.
    plane: usize,
    /// Pixels of an input channel (h x w).
    pixels: usize,
    /// Per block of 4 k, the byte offset of its first pixel from output pixel 0's.
    pub(super) k_offsets: Vec<u32>,
    pub(super) lanes: Lanes,
}

impl Direct {
    /// Whether a convolution of this geometry reads its input directly, and with which lanes:
    /// where the multiply-adds its tiles compute cost at most what im2col's panels of `nr`
    /// pixels would (plus 3 % for pixel lanes: the packing, about 5 % of a convolution's time on
    /// Zen 5). Channel lanes (`channel_tile`: the kernel has them, in tiles of that many output
    /// channels and pixels: 32 x 8 on VNNI, 16 x 4 on AVX2) round both up to the tile's, at any
    /// stride (a strided im2col's gathers counted too,
    /// [`STRIDED_PACK_MACS`]): every ResNet convolution but the strided 1x1 downsamples takes
    /// them, and DepthNet's decoder down to 32 channels. Pixel lanes (stride 1 only) compute
    /// the columns past each row's end and round up to `nr` pixels: the decoder's 16- and
    /// 1-channel convolutions at full resolution take them, and without channel lanes ResNet's
    /// first stage (1.5 % more than im2col; its last stage would cost 28 % more).
    pub(super) fn lanes(
        g: &Geometry,
        cin: usize,
        cout: usize,
        nr: usize,
        channel_tile: Option<(usize, usize)>,
    ) -> Option<Lanes> {
        let (ho, wo) = g.out_hw();
        let taps = g.kh * g.kw;
        // Multiply-adds, K as each computes it: im2col pads it to 4, the direct path each
        // channel group.
        let (k_im2col, k_direct) = ((cin * taps).div_ceil(4) * 4, cin.div_ceil(4) * 4 * taps);
        let im2col = cout.div_ceil(8) * 8 * (ho * wo).div_ceil(nr) * nr * k_im2col;
        let channels = channel_tile.map(|(tc, tp)| cout.div_ceil(tc) * tc * (ho * wo).div_ceil(tp) * tp * k_direct);
        let pixels = cout.div_ceil(8) * 8 * ((ho - 1) * Self::pitch(g) + wo).div_ceil(nr) * nr * k_direct;
        let stride1 = g.stride == 1;
        // A strided im2col gathers its panels: worth about STRIDED_PACK_MACS multiply-adds a
        // packed byte.
        let strided_packing = if stride1 { 0 } else { STRIDED_PACK_MACS * (ho * wo).div_ceil(nr) * nr * k_im2col };
        // A strided 1x1 convolution reads a quarter of its input's pixels, and interleaving all
        // of them costs more than its small im2col (ResNet's downsamples: +25 to +70 %).
        let reads_all = stride1 || taps > 1;
        let channels_pay = channels.is_some_and(|c| c <= im2col + strided_packing && (!stride1 || c <= pixels));
        if reads_all && channels_pay {
            Some(Lanes::Channels)
        } else {
            (stride1 && 100 * pixels <= 103 * im2col).then_some(Lanes::Pixels)
        }
    }

    /// Pixels from one padded row to the next. A shared border needs every output column inside
    /// the pitch: wo <= w + pad.
    fn pitch(g: &Geometry) -> usize {
        if g.reflect || g.kw <= g.pad {
            g.w + 2 * g.pad
        } else {
            g.w + g.pad
        }
    }

    /// `offset`: the kernel reads each byte as the int8 value plus 128 (VNNI).
    pub(super) fn new(cin: usize, g: &Geometry, offset: bool, lanes: Lanes) -> Self {
        debug_assert!(g.stride == 1 || lanes == Lanes::Channels);
        let (hp, pitch) = (g.h + 2 * g.pad, Self::pitch(g));
        let groups = cin.div_ceil(4);
        let plane = 4 * (hp * pitch + g.pad);
        let mut k_offsets = Vec::with_capacity(groups * g.kh * g.kw);
        for group in 0..groups {
            for ky in 0..g.kh {
                for kx in 0..g.kw {
                    k_offsets.push((group * plane + 4 * (ky * pitch + kx)) as u32);
                }
            }
        }
        Direct { groups, offset, cin, pitch, plane, pixels: g.h * g.w, k_offsets, lanes }
    }

    /// K as the kernel sees it: every group's 4 channels at each kernel position.
    pub(super) fn k(&self) -> usize {
        4 * self.k_offsets.len()
    }

    /// `q` ([cout, cin, kh, kw] int8, K in im2col order) in this K order, missing channels zero.
    pub(super) fn weights(&self, q: &[i8], cout: usize, g: &Geometry) -> Vec<i8> {
        let taps = g.kh * g.kw;
        let k = self.cin * taps;
        debug_assert_eq!(q.len(), cout * k);
        let mut out = vec![0i8; cout * self.k()];
        for (row, dst) in q.chunks_exact(k).zip(out.chunks_exact_mut(self.k())) {
            for c in 0..self.cin {
                for t in 0..taps {
                    dst[((c / 4) * taps + t) * 4 + c % 4] = row[c * taps + t];
                }
            }
        }
        out
    }

    /// The quantised input's buffer: the interleaved planes, every byte a zero activation (the
    /// zero padding, which [`quantize`](Self::quantize) never writes), then the whole input as
    /// int8 channel planes (ceil(cin / 4) x 4 channels, the missing ones zero), from which
    /// `quantize` interleaves. Quantising the input in one pass and not a row of each channel at
    /// a time: ResNet's later stages have rows of 10-20 pixels, and per row the calls cost more
    /// than the rows (about 60 us a convolution, whatever its size, on Zen 3).
    pub(super) fn buffer(&self) -> Vec<u8> {
        let mut buf = vec![self.flip(); self.scratch_offset()];
        buf.resize(self.scratch_offset() + 4 * self.groups * self.pixels, 0);
        buf
    }

    /// Where the int8 channel planes start in the [`buffer`](Self::buffer).
    pub(super) fn scratch_offset(&self) -> usize {
        self.groups * self.plane + SLACK
    }

    /// Bytes of one channel group's int8 channel planes in the buffer (4 x h x w).
    pub(super) fn scratch_group_bytes(&self) -> usize {
        4 * self.pixels
    }

    /// What each int8 byte is XORed with in the buffer: 0x80 adds 128.
    fn flip(&self) -> u8 {
        if self.offset {
            0x80
        } else {
            0
        }
    }

    /// The input's channel groups: the buffer's planes.
    pub(super) fn groups(&self) -> usize {
        self.groups
    }

    /// Bytes of one channel group's plane in the buffer.
    pub(super) fn plane_bytes(&self) -> usize {
        self.plane
    }

    /// The channel groups [first, first + planes.len() / plane) of `input` ([cin, h, w] f32)
    /// padded, quantised (round_half_even(x * inv_scale) clamped to [-127, 127], as the packed
    /// path) and interleaved into `planes`, those groups' part of the buffer from
    /// [`buffer`](Self::buffer), through `scratch`, those groups' int8 channel planes there. A
    /// reflected border is rewritten from the interior, a zero one is never touched. Parts of a
    /// team each take their own groups.
    pub(super) fn quantize(
        &self,
        input: &[f32],
        planes: &mut [u8],
        scratch: &mut [u8],
        first: usize,
        g: &Geometry,
        inv_scale: f32,
    ) {
        let (w, p, pitch, hw) = (g.w, g.pad, self.pitch, self.pixels);
        let groups = planes.len() / self.plane;
        debug_assert!(planes.len().is_multiple_of(self.plane) && first + groups <= self.groups);
        debug_assert_eq!(scratch.len(), 4 * groups * hw);
        // The groups' channels in one pass; a missing channel's plane stays zero.
        let (c0, c1) = (4 * first, (4 * (first + groups)).min(self.cin));
        if c1 > c0 {
            quantize_activations(&input[c0 * hw..c1 * hw], inv_scale, &mut scratch[..(c1 - c0) * hw]);
        }
        for (plane, channels) in planes.chunks_exact_mut(self.plane).zip(scratch.chunks_exact(4 * hw)) {
            for y in 0..g.h {
                // The row from its left border on (the right one is the next row's left one, or
                // its own where reflected).
                let line = &mut plane[4 * (y + p) * pitch..][..4 * (w + 2 * p)];
                interleave(&channels[y * w..], hw, w, self.flip(), &mut line[4 * p..4 * (p + w)]);
                if g.reflect {
                    mirror_columns(line, p, w, 4);
                }
            }
            if g.reflect {
                mirror_rows(plane, p, g.h, 4 * pitch);
            }
        }
    }
}

/// Four rows of `w` int8 bytes (`stride` apart in `rows`) into `dst` (4 w bytes): pixel x's four
/// bytes are the rows' x-th, each XORed with `flip`.
fn interleave(rows: &[u8], stride: usize, w: usize, flip: u8, dst: &mut [u8]) {
    let (r0, r1, r2, r3) = (&rows[..w], &rows[stride..][..w], &rows[2 * stride..][..w], &rows[3 * stride..][..w]);
    let mut x = 0;
    #[cfg(target_arch = "x86_64")]
    // SAFETY: SSE2 is part of x86-64; 16 pixels are read from each row and 64 bytes written.
    unsafe {
        use std::arch::x86_64::*;
        let flip = _mm_set1_epi8(flip as i8);
        while x + 16 <= w {
            let load = |r: &[u8]| _mm_xor_si128(_mm_loadu_si128(r.as_ptr().add(x) as *const __m128i), flip);
            let (a, b, c, d) = (load(r0), load(r1), load(r2), load(r3));
            let (ab0, ab1) = (_mm_unpacklo_epi8(a, b), _mm_unpackhi_epi8(a, b));
            let (cd0, cd1) = (_mm_unpacklo_epi8(c, d), _mm_unpackhi_epi8(c, d));
            let out = dst.as_mut_ptr().add(4 * x) as *mut __m128i;
            _mm_storeu_si128(out, _mm_unpacklo_epi16(ab0, cd0));
            _mm_storeu_si128(out.add(1), _mm_unpackhi_epi16(ab0, cd0));
            _mm_storeu_si128(out.add(2), _mm_unpacklo_epi16(ab1, cd1));
            _mm_storeu_si128(out.add(3), _mm_unpackhi_epi16(ab1, cd1));
            x += 16;
        }
    }
    for x in x..w {
        for (i, r) in [r0, r1, r2, r3].into_iter().enumerate() {
            dst[4 * x + i] = r[x] ^ flip;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fastconv::kernel::{ConvKernel, Precision};
    use crate::fastconv::reference::{f32s, values};
    use crate::fastconv::table::{self, Engine, KernelChoice};
    use crate::fastconv::{maddubs, Activation, ConvPath};

    /// The direct path gives im2col's bits on the same kernel, for each kernel that has one:
    /// zero and reflected borders, a shared border and a full one (a 1x1 kernel under padding 1),
    /// a partial channel group, one output channel, a fused residual with ReLU, ELU, inputs with
    /// and without negative values (VPMADDUBSW's two variants); at 1 and 2 threads.
    #[test]
    fn direct_and_im2col_give_the_same_bits() {
        let kernels: Vec<_> = table::all_runnable(ConvPath::Int8).into_iter().filter(|k| k.direct).collect();
        if kernels.is_empty() {
            eprintln!("SKIPPED: direct int8 convolutions: this CPU has no kernel that reads its input directly");
        }
        for k in kernels {
            eprintln!("direct int8 on {}", k.name);
            direct_matches_im2col(k);
        }
    }

    fn direct_matches_im2col(k: KernelChoice) {
        let Engine::Maddubs(width) = k.engine else { unreachable!("only our kernels read their input directly") };
        let geometry = |h, w, kh, kw, pad, reflect| Geometry { h, w, kh, kw, stride: 1, pad, batched: true, reflect };
        // The lanes each case takes on VNNI and on AVX2 (none: not direct there).
        use Lanes::{Channels, Pixels};
        let cases = [
            (geometry(6, 47, 3, 3, 1, false), 31, 21, Activation::Relu, true, [Some(Pixels); 2]),
            (geometry(4, 300, 3, 3, 1, true), 16, 1, Activation::Elu, false, [Some(Pixels); 2]),
            (geometry(5, 33, 1, 1, 1, false), 12, 18, Activation::Identity, false, [Some(Pixels); 2]),
            (geometry(7, 20, 1, 1, 0, false), 64, 32, Activation::Relu, true, [Some(Channels); 2]),
            // ResNet's last stage in small: 50 pixels, a partial group, a last tile of 2 pixels.
            (geometry(5, 10, 3, 3, 1, false), 15, 64, Activation::Relu, true, [Some(Channels); 2]),
            // A partial block of 32 channels, a reflected border.
            (geometry(3, 7, 3, 3, 1, true), 11, 56, Activation::Elu, false, [Some(Channels), None]),
            // Stride 2 (channel lanes only): a 3x3 convolution whose right taps reach the next
            // row's left border; a stem (7x7 over 3 channels, K grown by a third); a strided 1x1
            // (a downsample) stays on im2col.
            (
                Geometry { stride: 2, ..geometry(10, 21, 3, 3, 1, false) },
                12,
                64,
                Activation::Relu,
                false,
                [Some(Channels); 2],
            ),
            (
                Geometry { stride: 2, ..geometry(20, 30, 7, 7, 3, false) },
                3,
                64,
                Activation::Relu,
                false,
                [Some(Channels); 2],
            ),
            // 40 channels: on AVX2 a panel's second half of 16 has 8 (35 pixels: a last tile
            // of 3); again without negative inputs below.
            (
                Geometry { stride: 2, ..geometry(9, 13, 3, 3, 1, false) },
                8,
                40,
                Activation::Relu,
                true,
                [Some(Channels); 2],
            ),
            (
                Geometry { stride: 2, ..geometry(9, 14, 1, 1, 0, false) },
                16,
                64,
                Activation::Identity,
                false,
                [None, None],
            ),
            (
                Geometry { stride: 2, ..geometry(9, 13, 3, 3, 1, false) },
                8,
                40,
                Activation::Relu,
                true,
                [Some(Channels); 2],
            ),
        ];
        let vnni = width == maddubs::Width::Vnni512;
        for (i, &(g, cin, cout, activation, with_residual, lanes)) in cases.iter().enumerate() {
            let lanes = lanes[usize::from(!vnni)];
            assert_eq!(Direct::lanes(&g, cin, cout, width.nr(), width.channel_tile()), lanes, "case {i}'s lanes");
            if lanes.is_none() {
                continue;
            }
            let (ho, wo) = g.out_hw();
            let seed = 10 * i as u64;
            let mut x = values(cin * g.h * g.w, seed, 2.0);
            if i == 3 || i == 10 {
                // A ReLU's output: no negative value.
                x.iter_mut().for_each(|v| *v = v.abs());
            }
            let (w, b) = (values(cout * cin * g.kh * g.kw, seed + 1, 0.5), values(cout, seed + 2, 0.1));
            let residual = with_residual.then(|| values(cout * ho * wo, seed + 3, 1.0));
            let int8 = Precision::Int8 { act_scale: 2.0 / 127.0 };
            let run = |choice: KernelChoice, threads: usize| {
                let team =
                    (threads > 1).then(|| std::sync::Arc::new(crate::fastconv::team::Team::new(threads).unwrap()));
                let conv = ConvKernel::new(choice, &w, &b, cin, cout, g, activation, int8, team).unwrap();
                assert_eq!(conv.direct.is_some(), choice.direct, "case {i}");
                f32s(&conv.run(&x, residual.as_deref()).unwrap()).to_vec()
            };
            let want = run(KernelChoice { direct: false, ..k }, 1);
            for threads in [1, 2] {
                let got = run(k, threads);
                assert!(want.iter().zip(&got).all(|(a, b)| a.to_bits() == b.to_bits()), "case {i}, {threads} threads");
            }
        }
    }

    /// Every padded pixel's four bytes are its channels' int8 values (plus 128 where offset;
    /// zero outside the input, a mirror of it where reflected), and each block of 4 k's offset
    /// finds the pixel of its kernel position: the layout against plain indexing, with a partial
    /// group.
    #[test]
    fn the_interleaved_input_holds_each_channel_at_its_pixel() {
        for (reflect, offset) in [(false, true), (true, true), (false, false), (true, false)] {
            let g = Geometry { h: 5, w: 19, kh: 3, kw: 2, stride: 1, pad: 1, batched: true, reflect };
            let cin = 6;
            let input: Vec<f32> = (0..cin * g.h * g.w).map(|i| ((i * 37) % 255) as f32 - 127.0).collect();
            let d = Direct::new(cin, &g, offset, Lanes::Pixels);
            let mut buf = d.buffer();
            let groups = d.groups();
            let (planes, scratch) = buf.split_at_mut(d.scratch_offset());
            d.quantize(&input, &mut planes[..groups * d.plane_bytes()], scratch, 0, &g, 1.0);
            let (hp, wp) = (g.h + 2, g.w + 2);
            let pitch = if reflect { wp } else { g.w + 1 };
            let source = |i: usize, n: usize| {
                // The padded coordinate's input index: mirrored, or none in a zero border.
                let i = i as isize - 1;
                if (0..n as isize).contains(&i) {
                    Some(i as usize)
                } else if reflect {
                    Some(if i < 0 { (-i) as usize } else { 2 * n - 2 - i as usize })
                } else {
                    None
                }
            };
            for c in 0..8 {
                for y in 0..hp {
                    // Columns past the pitch are the next row's first ones.
                    for x in 0..wp {
                        let want = match (source(y, g.h), source(x, g.w)) {
                            (Some(sy), Some(sx)) if c < cin => input[(c * g.h + sy) * g.w + sx] as i8,
                            _ => 0,
                        };
                        let got = buf[(c / 4) * d.plane + 4 * (y * pitch + x) + c % 4] as i8;
                        let flip = if offset { 0x80 } else { 0 };
                        assert_eq!(got, (want as u8 ^ flip) as i8, "channel {c} at ({y}, {x}), reflect {reflect}");
                    }
                }
            }
            // Block (group 1, ky 2, kx 1): pixel (2, 1) of the second group's plane.
            assert_eq!(d.k_offsets[(g.kh + 2) * g.kw + 1] as usize, d.plane + 4 * (2 * pitch + 1));
            assert_eq!(d.plane, 4 * (hp * pitch + 1));
            assert_eq!(d.k(), 2 * 4 * g.kh * g.kw);
        }
    }
}
