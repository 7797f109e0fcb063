//! PPGeo's photometric check: monodepth2's view synthesis and per-pixel photometric error, on
//! RGB images in [0, 1] (CHW, 3 channels) at the network input resolution.
//!
//! Owns, once for the calibration tools and the daemon's perception health:
//! - the warp: back-project the target's depth with K^-1, move by T (target camera -> source
//!   camera), project with K (z + 1e-7, as PPGeo), sample the source bilinearly with border
//!   padding; equal to torch `grid_sample(align_corners=True, padding_mode="border")` on PPGeo's
//!   normalised grid, which is why the grid stays in pixels here (normalising and un-normalising
//!   would only add rounding);
//! - SSIM with a 3x3 window and reflection padding, C1 = 0.01^2, C2 = 0.03^2;
//! - the reprojection error 0.85 * (1 - SSIM) / 2 + 0.15 * L1, averaged over channels;
//! - minimum reprojection with auto-masking over several sources. monodepth2 breaks ties with
//!   random noise on the identity errors; we add a constant 1e-5, so the check is deterministic.
//!
//! [`PhotometricCheck`] allocates its buffers once; `run` allocates nothing.

use nalgebra::{Matrix4, Vector4};

use crate::geometry::Intrinsics;

pub const SSIM_WEIGHT: f32 = 0.85;
const C1: f32 = 0.01 * 0.01;
const C2: f32 = 0.03 * 0.03;
/// Added to identity errors so that a tie goes to the warped source (monodepth2 uses noise).
pub const IDENTITY_TIE_BREAK: f32 = 1e-5;

/// For every target pixel, its (x, y) in the source image, in pixels.
pub fn project_grid(
    depth: &[f32],
    k: &Intrinsics,
    t_target_to_source: &Matrix4<f32>,
    width: usize,
    height: usize,
    grid: &mut [[f32; 2]],
) {
    assert_eq!(depth.len(), width * height);
    assert_eq!(grid.len(), width * height);
    let k_inv = k.k_inv();
    let mut k4 = Matrix4::identity();
    k4.fixed_view_mut::<3, 3>(0, 0).copy_from(&k.k());
    let p = k4 * t_target_to_source;
    for y in 0..height {
        for x in 0..width {
            let i = y * width + x;
            let ray = k_inv * nalgebra::Vector3::new(x as f32, y as f32, 1.0);
            let cam = Vector4::new(ray.x * depth[i], ray.y * depth[i], ray.z * depth[i], 1.0);
            let q = p * cam;
            let z = q.z + 1e-7;
            grid[i] = [q.x / z, q.y / z];
        }
    }
}

/// Bilinear sample of a CHW image at pixel coordinates, border padding (coordinates clamped to
/// the image), for every grid entry; `out` is CHW with the grid's size.
pub fn sample_bilinear_border(image: &[f32], width: usize, height: usize, grid: &[[f32; 2]], out: &mut [f32]) {
    let channels = image.len() / (width * height);
    let n = grid.len();
    assert_eq!(out.len(), channels * n);
    let (xmax, ymax) = ((width - 1) as f32, (height - 1) as f32);
    for (i, &[gx, gy]) in grid.iter().enumerate() {
        // NaN coordinates (only from a broken depth or pose) sample pixel 0 rather than panic.
        let x = if gx.is_nan() { 0.0 } else { gx.clamp(0.0, xmax) };
        let y = if gy.is_nan() { 0.0 } else { gy.clamp(0.0, ymax) };
        let (x0, y0) = (x.floor() as usize, y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(width - 1), (y0 + 1).min(height - 1));
        let (fx, fy) = (x - x0 as f32, y - y0 as f32);
        let w = [(1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy];
        for c in 0..channels {
            let plane = &image[c * width * height..(c + 1) * width * height];
            out[c * n + i] = plane[y0 * width + x0] * w[0]
                + plane[y0 * width + x1] * w[1]
                + plane[y1 * width + x0] * w[2]
                + plane[y1 * width + x1] * w[3];
        }
    }
}

/// Reflection-padded index (-1 -> 1, n -> n - 2), as torch's ReflectionPad2d(1).
fn reflect(i: isize, n: usize) -> usize {
    if i < 0 {
        (-i) as usize
    } else if i as usize >= n {
        2 * n - 2 - i as usize
    } else {
        i as usize
    }
}

/// monodepth2's SSIM loss map, clamp((1 - SSIM) / 2, 0, 1), per channel (CHW in, CHW out).
pub fn ssim_map(x: &[f32], y: &[f32], width: usize, height: usize, out: &mut [f32]) {
    assert!(width >= 2 && height >= 2, "reflection padding needs at least 2x2");
    assert!(x.len() == y.len() && out.len() == x.len());
    let plane = width * height;
    for c in 0..x.len() / plane {
        let (xp, yp) = (&x[c * plane..(c + 1) * plane], &y[c * plane..(c + 1) * plane]);
        for r in 0..height {
            for col in 0..width {
                let (mut sx, mut sy, mut sxx, mut syy, mut sxy) = (0.0f32, 0.0f32, 0.0f32, 0.0f32, 0.0f32);
                for dr in -1..=1isize {
                    let rr = reflect(r as isize + dr, height);
                    for dc in -1..=1isize {
                        let j = rr * width + reflect(col as isize + dc, width);
                        let (a, b) = (xp[j], yp[j]);
                        sx += a;
                        sy += b;
                        sxx += a * a;
                        syy += b * b;
                        sxy += a * b;
                    }
                }
                let (mx, my) = (sx / 9.0, sy / 9.0);
                let vx = sxx / 9.0 - mx * mx;
                let vy = syy / 9.0 - my * my;
                let cxy = sxy / 9.0 - mx * my;
                let n = (2.0 * mx * my + C1) * (2.0 * cxy + C2);
                let d = (mx * mx + my * my + C1) * (vx + vy + C2);
                out[c * plane + r * width + col] = ((1.0 - n / d) / 2.0).clamp(0.0, 1.0);
            }
        }
    }
}

/// Per-pixel reprojection error of `pred` against `target`: 0.85 SSIM + 0.15 L1, channel means.
/// `scratch` holds one CHW map.
pub fn reprojection_error(
    pred: &[f32],
    target: &[f32],
    width: usize,
    height: usize,
    scratch: &mut [f32],
    out: &mut [f32],
) {
    ssim_map(pred, target, width, height, scratch);
    let plane = width * height;
    let channels = pred.len() / plane;
    for i in 0..plane {
        let (mut ssim, mut l1) = (0.0f32, 0.0f32);
        for c in 0..channels {
            ssim += scratch[c * plane + i];
            l1 += (pred[c * plane + i] - target[c * plane + i]).abs();
        }
        out[i] = SSIM_WEIGHT * (ssim / channels as f32) + (1.0 - SSIM_WEIGHT) * (l1 / channels as f32);
    }
}

/// What one check found, all means over the image.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct PhotometricReport {
    /// Per-pixel minimum over identity (+1e-5) and reprojection errors: monodepth2's loss.
    pub min_error: f32,
    /// Per-pixel minimum over the identity errors alone: the static-camera baseline.
    pub identity: f32,
    /// Mean per-pixel minimum over the reprojection errors alone (no auto-mask).
    pub reprojection: f32,
    /// Fraction of pixels where a warped source beats every unwarped one (kept by the auto-mask).
    pub automask_fraction: f32,
}

impl PhotometricReport {
    /// Reprojection error relative to the identity baseline: ~0 for correct geometry, ~1 or more
    /// when depth, pose or K explain the motion no better than a static camera.
    pub fn ratio(&self) -> f32 {
        self.reprojection / self.identity.max(1e-6)
    }
}

/// A source frame and the transform from the target camera to it.
pub struct Source<'a> {
    pub image: &'a [f32],
    pub t_target_to_source: Matrix4<f32>,
}

/// Buffers for the check at one resolution; the per-pixel maps of the last run stay readable.
pub struct PhotometricCheck {
    width: usize,
    height: usize,
    grid: Vec<[f32; 2]>,
    scratch: Vec<f32>,
    err: Vec<f32>,
    /// Last run: the first source warped into the target (CHW).
    pub warped: Vec<f32>,
    /// Last run: per-pixel min over all reprojection errors.
    pub min_reprojection: Vec<f32>,
    /// Last run: per-pixel min over all identity errors (no tie-break).
    pub min_identity: Vec<f32>,
    warped_other: Vec<f32>,
}

impl PhotometricCheck {
    pub fn new(width: usize, height: usize) -> Self {
        let n = width * height;
        PhotometricCheck {
            width,
            height,
            grid: vec![[0.0; 2]; n],
            scratch: vec![0.0; 3 * n],
            err: vec![0.0; n],
            warped: vec![0.0; 3 * n],
            min_reprojection: vec![0.0; n],
            min_identity: vec![0.0; n],
            warped_other: vec![0.0; 3 * n],
        }
    }

    /// Warp each source into `target` with `depth` (the target's, metres) and `k`, and compare.
    pub fn run(&mut self, target: &[f32], depth: &[f32], k: &Intrinsics, sources: &[Source]) -> PhotometricReport {
        let (w, h) = (self.width, self.height);
        assert!(!sources.is_empty() && target.len() == 3 * w * h);
        self.min_reprojection.fill(f32::INFINITY);
        self.min_identity.fill(f32::INFINITY);
        for (s, src) in sources.iter().enumerate() {
            reprojection_error(src.image, target, w, h, &mut self.scratch, &mut self.err);
            for (m, e) in self.min_identity.iter_mut().zip(&self.err) {
                *m = m.min(*e);
            }
            project_grid(depth, k, &src.t_target_to_source, w, h, &mut self.grid);
            let warped = if s == 0 { &mut self.warped } else { &mut self.warped_other };
            sample_bilinear_border(src.image, w, h, &self.grid, warped);
            reprojection_error(warped, target, w, h, &mut self.scratch, &mut self.err);
            for (m, e) in self.min_reprojection.iter_mut().zip(&self.err) {
                *m = m.min(*e);
            }
        }
        let (mut min_sum, mut id_sum, mut re_sum, mut kept) = (0.0f64, 0.0f64, 0.0f64, 0usize);
        for (&id, &re) in self.min_identity.iter().zip(&self.min_reprojection) {
            let id_tb = id + IDENTITY_TIE_BREAK;
            // Strict, as torch's min over [identity..., reprojection...] returns the first of equal
            // values: an exact tie stays with the identity error (the tie-break makes ties rare).
            if re < id_tb {
                kept += 1;
                min_sum += re as f64;
            } else {
                min_sum += id_tb as f64;
            }
            id_sum += id as f64;
            re_sum += re as f64;
        }
        let n = (w * h) as f64;
        PhotometricReport {
            min_error: (min_sum / n) as f32,
            identity: (id_sum / n) as f32,
            reprojection: (re_sum / n) as f32,
            automask_fraction: (kept as f64 / n) as f32,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_transform_with_any_depth_reproduces_the_image() {
        let (w, h) = (16, 8);
        let img: Vec<f32> = (0..3 * w * h).map(|i| ((i * 37) % 101) as f32 / 100.0).collect();
        let depth = vec![5.0; w * h];
        let k = Intrinsics { fx: 10.0, fy: 10.0, cx: 8.0, cy: 4.0 };
        let mut grid = vec![[0.0; 2]; w * h];
        project_grid(&depth, &k, &Matrix4::identity(), w, h, &mut grid);
        let mut out = vec![0.0; 3 * w * h];
        sample_bilinear_border(&img, w, h, &grid, &mut out);
        for (a, b) in img.iter().zip(&out) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
    }

    #[test]
    fn border_padding_clamps_and_midpoints_average() {
        // 2x2 single-channel image [[0, 1], [2, 3]].
        let img = [0.0, 1.0, 2.0, 3.0];
        let grid = [[0.5, 0.0], [-7.0, 0.0], [9.0, 1.0], [0.5, 0.5]];
        let mut out = [0.0; 4];
        sample_bilinear_border(&img, 2, 2, &grid, &mut out);
        assert_eq!(out, [0.5, 0.0, 3.0, 1.5]);
    }

    #[test]
    fn ssim_of_an_image_with_itself_is_zero_loss() {
        let (w, h) = (7, 5);
        let x: Vec<f32> = (0..3 * w * h).map(|i| (i % 13) as f32 / 13.0).collect();
        let mut out = vec![1.0; x.len()];
        ssim_map(&x, &x, w, h, &mut out);
        assert!(out.iter().all(|v| v.abs() < 1e-6));
        let mut e = vec![1.0; w * h];
        reprojection_error(&x, &x, w, h, &mut vec![0.0; x.len()], &mut e);
        assert!(e.iter().all(|v| v.abs() < 1e-6));
    }

    #[test]
    fn reflection_padding_indices() {
        assert_eq!((reflect(-1, 5), reflect(0, 5), reflect(4, 5), reflect(5, 5)), (1, 0, 4, 3));
    }
}
