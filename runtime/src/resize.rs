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

fn triangle(x: f64) -> f64 {
    let x = x.abs();
    if x < 1.0 { 1.0 - x } else { 0.0 }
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
    vert: Option<Axis>,
    /// Horizontal pass output: rows `first_row..last_row` of the source at the target width.
    temp: Vec<u8>,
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
        Resampler { src: (src_width, src_height), dst: (dst_width, dst_height), horiz, vert, temp, first_row, last_row }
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
            match &self.horiz {
                None => dst.copy_from_slice(&src[..dw * 3]),
                Some(h) => {
                    for xx in 0..dw {
                        let (x0, k) = h.taps(xx);
                        let mut acc = [1i32 << (PRECISION_BITS - 1); 3];
                        for (j, &w) in k.iter().enumerate() {
                            let p = &src[(x0 + j) * 3..(x0 + j) * 3 + 3];
                            acc[0] += p[0] as i32 * w;
                            acc[1] += p[1] as i32 * w;
                            acc[2] += p[2] as i32 * w;
                        }
                        dst[xx * 3] = clip8(acc[0]);
                        dst[xx * 3 + 1] = clip8(acc[1]);
                        dst[xx * 3 + 2] = clip8(acc[2]);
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
                    let dst = &mut out[yy * stride..(yy + 1) * stride];
                    for (x, d) in dst.iter_mut().enumerate() {
                        let mut acc = 1i32 << (PRECISION_BITS - 1);
                        for (j, &w) in k.iter().enumerate() {
                            acc += self.temp[(y0 + j) * stride + x] as i32 * w;
                        }
                        *d = clip8(acc);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
        Resizer::new().resize(&src_img, &mut dst,
            &ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::Bilinear))).unwrap();
        let worst = ours.iter().zip(dst.buffer()).map(|(a, b)| (*a as i32 - *b as i32).abs()).max().unwrap();
        assert!(worst <= 1, "differs from fast_image_resize by {worst} levels");
    }
}
