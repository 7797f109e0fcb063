//! Antialiased bilinear resize of 8-bit RGB, bit-exact with PIL's `Image.resize(..., BILINEAR)`,
//! which the export step uses as the reference.
//!
//! Why our own and not fast_image_resize: that crate recomputes its filter coefficients on every
//! call (about W+H heap allocations per frame), and the tick path must not allocate. Here the
//! coefficients are computed once per source size, and the algorithm follows PIL's
//! `libImaging/Resample.c` step for step (triangle filter widened by the scale factor, 22-bit
//! fixed-point weights, horizontal pass then vertical pass, round-half-up), so the result is the
//! same bytes PIL produces. fast_image_resize stays as an independent cross-check in the tests.

const PRECISION_BITS: u32 = 32 - 8 - 2;

/// Filter weights for one axis: for output i, `size[i]` taps starting at source index `start[i]`.
#[derive(Debug, Clone)]
struct Axis {
    start: Vec<usize>,
    size: Vec<usize>,
    ksize: usize,
    weights: Vec<i32>,
}

/// The horizontal taps laid out for 16 output pixels at a time: for tap j and output x, the byte
/// offset of source pixel start[x] + j (start[x] past the taps, whose weight is 0, so that no
/// read leaves the row) and its weight, tap-major.
#[derive(Debug, Clone)]
struct Lanes {
    offsets: Vec<i32>,
    weights: Vec<i32>,
}

impl Lanes {
    fn new(a: &Axis, out: usize) -> Self {
        let padded = out.div_ceil(16) * 16;
        let (mut offsets, mut weights) = (vec![0i32; a.ksize * padded], vec![0i32; a.ksize * padded]);
        for j in 0..a.ksize {
            for x in 0..padded {
                let xi = x.min(out - 1);
                let (x0, k) = a.taps(xi);
                let (off, w) = if j < k.len() && x < out { (x0 + j, k[j]) } else { (x0, 0) };
                offsets[j * padded + x] = (off * 3) as i32;
                weights[j * padded + x] = w;
            }
        }
        Lanes { offsets, weights }
    }
}

fn triangle(x: f64) -> f64 {
    let x = x.abs();
    if x < 1.0 {
        1.0 - x
    } else {
        0.0
    }
}

impl Axis {
    /// PIL's `precompute_coeffs` + `normalize_coeffs_8bpc` for in_size -> out_size over the
    /// whole source range.
    fn new(in_size: usize, out_size: usize) -> Self {
        let scale = in_size as f64 / out_size as f64;
        let filterscale = scale.max(1.0);
        let support = 1.0 * filterscale;
        let ksize = support.ceil() as usize * 2 + 1;
        let mut start = Vec::with_capacity(out_size);
        let mut size = Vec::with_capacity(out_size);
        let mut weights = vec![0i32; out_size * ksize];
        let mut k = vec![0f64; ksize];
        for xx in 0..out_size {
            let center = (xx as f64 + 0.5) * scale;
            let ss = 1.0 / filterscale;
            // C casts truncate towards zero.
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize - xmin;
            let mut ww = 0.0;
            for (x, kx) in k.iter_mut().enumerate().take(xmax) {
                let w = triangle((x as f64 + xmin as f64 - center + 0.5) * ss);
                *kx = w;
                ww += w;
            }
            for (x, kx) in k.iter().enumerate().take(xmax) {
                let v = if ww != 0.0 { kx / ww } else { *kx };
                let fixed = v * (1u32 << PRECISION_BITS) as f64;
                weights[xx * ksize + x] = if v < 0.0 { (-0.5 + fixed) as i32 } else { (0.5 + fixed) as i32 };
            }
            start.push(xmin);
            size.push(xmax);
        }
        Axis { start, size, ksize, weights }
    }

    fn taps(&self, i: usize) -> (usize, &[i32]) {
        (self.start[i], &self.weights[i * self.ksize..i * self.ksize + self.size[i]])
    }
}

#[inline]
fn clip8(acc: i32) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

/// A resampler for one source size; all buffers are made here.
#[derive(Debug, Clone)]
pub struct Resampler {
    src: (usize, usize),
    dst: (usize, usize),
    horiz: Option<Axis>,
    /// `horiz` for the AVX-512 pass, when this CPU has it.
    lanes: Option<Lanes>,
    /// One source row with spare bytes after it, for the AVX-512 pass's 4-byte gathers.
    row: Vec<u8>,
    vert: Option<Axis>,
    /// Horizontal pass output: rows `first_row..last_row` of the source at the target width.
    temp: Vec<u8>,
    /// One output row of vertical-pass accumulators.
    acc: Vec<i32>,
    first_row: usize,
    last_row: usize,
}

impl Resampler {
    pub fn new(src_width: usize, src_height: usize, dst_width: usize, dst_height: usize) -> Self {
        let horiz = (src_width != dst_width).then(|| Axis::new(src_width, dst_width));
        let vert = (src_height != dst_height).then(|| Axis::new(src_height, dst_height));
        let (first_row, last_row) = match &vert {
            Some(v) => (v.start[0], v.start[dst_height - 1] + v.size[dst_height - 1]),
            None => (0, src_height),
        };
        let temp = vec![0u8; (last_row - first_row) * dst_width * 3];
        let acc = vec![0; dst_width * 3];
        let simd = crate::inference::isa::avx512() && src_width * 3 < i32::MAX as usize;
        let lanes = horiz.as_ref().filter(|_| simd).map(|h| Lanes::new(h, dst_width));
        let row = vec![0u8; if lanes.is_some() { src_width * 3 + 4 } else { 0 }];
        Resampler {
            src: (src_width, src_height),
            dst: (dst_width, dst_height),
            horiz,
            lanes,
            row,
            vert,
            temp,
            acc,
            first_row,
            last_row,
        }
    }

    pub fn source_size(&self) -> (usize, usize) {
        self.src
    }

    /// Resize: `row(y)` gives source row y (3 bytes a pixel, at least `src_width` pixels); the
    /// result goes to `out`, packed `dst_width * dst_height * 3` bytes.
    pub fn run<'a>(&mut self, row: impl Fn(usize) -> &'a [u8], out: &mut [u8]) {
        let (dw, dh) = self.dst;
        assert_eq!(out.len(), dw * dh * 3, "resize output size");
        // Horizontal pass into temp (or a plain copy of the needed rows).
        for (t, y) in (self.first_row..self.last_row).enumerate() {
            let src = row(y);
            let dst = &mut self.temp[t * dw * 3..(t + 1) * dw * 3];
            match (&self.horiz, &self.lanes) {
                (None, _) => dst.copy_from_slice(&src[..dw * 3]),
                // SAFETY: the CPU has AVX-512 (checked when `lanes` was made); every offset in
                // `lanes` points inside a source row of this width.
                (Some(h), Some(l)) => {
                    let n = self.src.0 * 3;
                    self.row[..n].copy_from_slice(&src[..n]);
                    unsafe { horizontal_avx512(&self.row, l, h.ksize, dst) }
                }
                (Some(h), None) => {
                    for (xx, d) in dst.chunks_exact_mut(3).enumerate() {
                        let (x0, k) = h.taps(xx);
                        let mut acc = [1i32 << (PRECISION_BITS - 1); 3];
                        // One slice per output pixel: the tap loop runs without bounds checks.
                        for (p, &w) in src[x0 * 3..(x0 + k.len()) * 3].chunks_exact(3).zip(k) {
                            acc[0] += p[0] as i32 * w;
                            acc[1] += p[1] as i32 * w;
                            acc[2] += p[2] as i32 * w;
                        }
                        d[0] = clip8(acc[0]);
                        d[1] = clip8(acc[1]);
                        d[2] = clip8(acc[2]);
                    }
                }
            }
        }
        // Vertical pass from temp (or a plain copy).
        let stride = dw * 3;
        match &self.vert {
            None => out.copy_from_slice(&self.temp[..dh * stride]),
            Some(v) => {
                for yy in 0..dh {
                    let (y0, k) = v.taps(yy);
                    let y0 = y0 - self.first_row;
                    // Tap-outer over a row of accumulators: each pass is a vectorisable row
                    // multiply-add. Integer sums, so the order does not change the result.
                    let acc = &mut self.acc[..stride];
                    acc.fill(1i32 << (PRECISION_BITS - 1));
                    for (j, &w) in k.iter().enumerate() {
                        for (a, &t) in acc.iter_mut().zip(&self.temp[(y0 + j) * stride..(y0 + j + 1) * stride]) {
                            *a += t as i32 * w;
                        }
                    }
                    for (d, &a) in out[yy * stride..(yy + 1) * stride].iter_mut().zip(acc.iter()) {
                        *d = clip8(a);
                    }
                }
            }
        }
    }
}

/// One row of the horizontal pass, 16 output pixels per step and channel: per tap a gather of
/// the 16 source bytes and a multiply-add into i32 lanes. Integer sums: the same result as the
/// scalar pass, in any order. `row` is the source row followed by at least 3 spare bytes (each
/// gather reads 4 bytes at an offset).
#[target_feature(enable = "avx512f")]
unsafe fn horizontal_avx512(row: &[u8], l: &Lanes, ksize: usize, dst: &mut [u8]) {
    use std::arch::x86_64::*;
    let out = dst.len() / 3;
    let padded = out.div_ceil(16) * 16;
    let (byte, half, lo, hi) = (
        _mm512_set1_epi32(0xFF),
        _mm512_set1_epi32(1 << (PRECISION_BITS - 1)),
        _mm512_setzero_si512(),
        _mm512_set1_epi32(255),
    );
    let mut lanes = [0i32; 16];
    for c in 0..3 {
        let base = row.as_ptr().add(c) as *const i32;
        for x0 in (0..out).step_by(16) {
            let mut acc = half;
            for j in 0..ksize {
                let offs = _mm512_loadu_si512(l.offsets.as_ptr().add(j * padded + x0) as *const _);
                let w = _mm512_loadu_si512(l.weights.as_ptr().add(j * padded + x0) as *const _);
                let v = _mm512_i32gather_epi32::<1>(offs, base as *const _);
                acc = _mm512_add_epi32(acc, _mm512_mullo_epi32(_mm512_and_si512(v, byte), w));
            }
            let q = _mm512_min_epi32(_mm512_max_epi32(_mm512_srai_epi32::<{ PRECISION_BITS }>(acc), lo), hi);
            _mm512_storeu_si512(lanes.as_mut_ptr() as *mut _, q);
            for (i, &v) in lanes.iter().enumerate().take(out - x0) {
                *dst.get_unchecked_mut((x0 + i) * 3 + c) = v as u8;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn simd_and_scalar_horizontal_passes_are_identical() {
        if !crate::inference::isa::avx512() {
            eprintln!("SKIPPED: AVX-512 horizontal resize pass: this CPU (within PPGEO_ISA) has no AVX-512");
            // Absent: the resampler takes the scalar pass.
            assert!(Resampler::new(1280, 720, 320, 180).lanes.is_none());
            return;
        }
        for (w, h, dw, dh) in [
            (1280usize, 720usize, 320usize, 180usize),
            (1000, 563, 320, 180),
            (333, 200, 320, 180),
            (641, 181, 320, 180),
        ] {
            let src: Vec<u8> = (0..w * h * 3).map(|i| ((i * 7919) % 251) as u8 ^ ((i / 3000) as u8)).collect();
            let row = |y: usize| &src[y * w * 3..(y + 1) * w * 3];
            let mut simd = Resampler::new(w, h, dw, dh);
            assert!(simd.lanes.is_some());
            let mut scalar = simd.clone();
            scalar.lanes = None;
            let (mut a, mut b) = (vec![0u8; dw * dh * 3], vec![1u8; dw * dh * 3]);
            simd.run(row, &mut a);
            scalar.run(row, &mut b);
            assert!(a == b, "{w}x{h} -> {dw}x{dh}: the AVX-512 pass differs from the scalar one");
        }
    }

    #[test]
    fn weights_sum_to_one_in_fixed_point() {
        for (i, o) in [(1280, 320), (333, 320), (720, 180), (197, 180), (640, 320)] {
            let a = Axis::new(i, o);
            for xx in 0..o {
                let s: i64 = a.taps(xx).1.iter().map(|&w| w as i64).sum();
                assert!((s - (1 << PRECISION_BITS)).abs() <= a.ksize as i64, "{i}->{o} at {xx}: {s}");
            }
        }
    }

    #[test]
    fn constant_image_stays_constant() {
        let src = vec![77u8; 640 * 3];
        let mut r = Resampler::new(640, 360, 320, 180);
        let mut out = vec![0u8; 320 * 180 * 3];
        r.run(|_| &src[..], &mut out);
        assert!(out.iter().all(|&v| v == 77));
    }

    #[test]
    fn agrees_with_fast_image_resize_within_one_level() {
        use fast_image_resize::images::{Image, ImageRef};
        use fast_image_resize::{FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer};
        let (w, h) = (1000usize, 563usize);
        let src: Vec<u8> = (0..w * h * 3).map(|i| ((i * 7919) % 251) as u8 ^ ((i / 3000) as u8)).collect();
        let mut ours = vec![0u8; 320 * 180 * 3];
        Resampler::new(w, h, 320, 180).run(|y| &src[y * w * 3..(y + 1) * w * 3], &mut ours);
        let src_img = ImageRef::new(w as u32, h as u32, &src, PixelType::U8x3).unwrap();
        let mut dst = Image::new(320, 180, PixelType::U8x3);
        Resizer::new()
            .resize(&src_img, &mut dst, &ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::Bilinear)))
            .unwrap();
        let worst = ours.iter().zip(dst.buffer()).map(|(a, b)| (*a as i32 - *b as i32).abs()).max().unwrap();
        assert!(worst <= 1, "differs from fast_image_resize by {worst} levels");
    }
}
