//! Camera geometry as PPGeo (and monodepth2) define it, on nalgebra types.
//!
//! Owns: axis-angle -> rotation, `transformation_from_parameters`, intrinsics K from the PoseNet
//! heads and its analytic inverse, SE(3) composition for odometry, disparity -> depth, and the
//! pixel back-projection / projection used by the photometric check. All in f32, as the networks.

use nalgebra::{Isometry3, Matrix3, Matrix4, Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// monodepth2/PPGeo depth range (metres).
pub const MIN_DEPTH: f32 = 0.1;
pub const MAX_DEPTH: f32 = 100.0;

/// Rodrigues rotation exactly as PPGeo's `rot_from_axisangle`: angle = |v|, axis = v / (angle +
/// 1e-7). The epsilon makes the axis slightly shorter than unit; we keep it so that the matrix
/// matches the reference bit for bit in spirit (to float rounding), including at v = 0 (identity).
pub fn rot_from_axisangle(v: Vector3<f32>) -> Matrix3<f32> {
    let angle = v.norm();
    let axis = v / (angle + 1e-7);
    let (ca, sa) = (angle.cos(), angle.sin());
    let c = 1.0 - ca;
    let (x, y, z) = (axis.x, axis.y, axis.z);
    let (xs, ys, zs) = (x * sa, y * sa, z * sa);
    let (xc, yc, zc) = (x * c, y * c, z * c);
    let (xyc, yzc, zxc) = (x * yc, y * zc, z * xc);
    Matrix3::new(x * xc + ca, xyc - zs, zxc + ys, xyc + zs, y * yc + ca, yzc - xs, zxc - ys, yzc + xs, z * zc + ca)
}

/// monodepth2's `transformation_from_parameters`: M = T * R, or with `invert`, M = R^T * (-t).
pub fn transformation_from_parameters(
    axisangle: Vector3<f32>,
    translation: Vector3<f32>,
    invert: bool,
) -> Matrix4<f32> {
    let mut r = rot_from_axisangle(axisangle);
    let mut t = translation;
    if invert {
        r = r.transpose();
        t = -t;
    }
    let mut rot4 = Matrix4::identity();
    rot4.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    let mut t4 = Matrix4::identity();
    t4.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
    if invert {
        rot4 * t4
    } else {
        t4 * rot4
    }
}

/// A 4x4 rigid transform as an isometry (re-orthonormalising the rotation), for composition.
pub fn isometry_from_matrix(m: &Matrix4<f32>) -> Isometry3<f32> {
    let r: Matrix3<f32> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Isometry3::from_parts(Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]), rot)
}

/// Pinhole intrinsics in pixels.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Intrinsics {
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

impl Intrinsics {
    /// From PoseNet's heads, which predict focal lengths and principal point normalised by the image
    /// size: fx = f0*W, fy = f1*H, cx = c0*W, cy = c1*H.
    pub fn from_heads(focal: [f32; 2], offset: [f32; 2], width: u32, height: u32) -> Self {
        let (w, h) = (width as f32, height as f32);
        Intrinsics { fx: focal[0] * w, fy: focal[1] * h, cx: offset[0] * w, cy: offset[1] * h }
    }

    /// The same camera at another resolution (intrinsics scale with the image).
    pub fn scaled(&self, sx: f32, sy: f32) -> Self {
        Intrinsics { fx: self.fx * sx, fy: self.fy * sy, cx: self.cx * sx, cy: self.cy * sy }
    }

    pub fn k(&self) -> Matrix3<f32> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// Analytic inverse of K (no general matrix inversion).
    pub fn k_inv(&self) -> Matrix3<f32> {
        Matrix3::new(1.0 / self.fx, 0.0, -self.cx / self.fx, 0.0, 1.0 / self.fy, -self.cy / self.fy, 0.0, 0.0, 1.0)
    }

    pub fn is_valid(&self) -> bool {
        [self.fx, self.fy, self.cx, self.cy].iter().all(|v| v.is_finite()) && self.fx > 0.0 && self.fy > 0.0
    }

    /// Pixel (u, v) at depth d -> camera-frame point.
    pub fn backproject(&self, pixel: Point2<f32>, depth: f32) -> Point3<f32> {
        Point3::new((pixel.x - self.cx) / self.fx * depth, (pixel.y - self.cy) / self.fy * depth, depth)
    }

    /// Camera-frame point -> pixel, None behind the camera. PPGeo adds 1e-7 to z before dividing.
    pub fn project(&self, p: Point3<f32>) -> Option<Point2<f32>> {
        let z = p.z + 1e-7;
        (p.z > 0.0).then(|| Point2::new(self.fx * p.x / z + self.cx, self.fy * p.y / z + self.cy))
    }
}

/// monodepth2's `disp_to_depth` for a sigmoid disparity: depth = 1 / (1/100 + (10 - 1/100) * disp).
pub fn disp_to_depth(disp: f32) -> f32 {
    let min_disp = 1.0 / MAX_DEPTH;
    let max_disp = 1.0 / MIN_DEPTH;
    1.0 / (min_disp + (max_disp - min_disp) * disp)
}

/// Odometry: accumulates per-step motions T_{t-1 -> t} into the pose of the current frame in the
/// first frame's coordinates.
#[derive(Clone, Copy, Debug)]
pub struct Odometry {
    pub pose: Isometry3<f32>,
}

impl Default for Odometry {
    fn default() -> Self {
        Odometry { pose: Isometry3::identity() }
    }
}

impl Odometry {
    pub fn step(&mut self, motion: &Isometry3<f32>) {
        self.pose *= motion;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn zero_rotation_is_identity() {
        assert_relative_eq!(rot_from_axisangle(Vector3::zeros()), Matrix3::identity());
        let m = transformation_from_parameters(Vector3::zeros(), Vector3::new(1.0, 2.0, 3.0), false);
        assert_eq!(m.fixed_view::<3, 1>(0, 3).into_owned(), Vector3::new(1.0, 2.0, 3.0));
    }

    #[test]
    fn quarter_turn_about_z_by_hand() {
        // 90 degrees about +z maps x to y.
        let r = rot_from_axisangle(Vector3::new(0.0, 0.0, std::f32::consts::FRAC_PI_2));
        let x = r * Vector3::x();
        assert_relative_eq!(x, Vector3::y(), epsilon = 1e-6);
    }

    #[test]
    fn invert_undoes_the_forward_transform() {
        let aa = Vector3::new(0.02, -0.1, 0.05);
        let t = Vector3::new(0.3, -0.1, 1.2);
        let fwd = transformation_from_parameters(aa, t, false);
        let inv = transformation_from_parameters(aa, t, true);
        assert_relative_eq!(fwd * inv, Matrix4::identity(), epsilon = 1e-5);
    }

    #[test]
    fn k_inverse_is_analytic_inverse() {
        let k = Intrinsics::from_heads([0.58, 1.92], [0.5, 0.5], 320, 160);
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (0.58 * 320.0, 1.92 * 160.0, 160.0, 80.0));
        assert_relative_eq!(k.k() * k.k_inv(), Matrix3::identity(), epsilon = 1e-6);
    }

    #[test]
    fn backproject_then_project_round_trips() {
        let k = Intrinsics { fx: 200.0, fy: 210.0, cx: 160.0, cy: 80.0 };
        let p = k.backproject(Point2::new(37.0, 101.0), 7.5);
        let q = k.project(p).unwrap();
        assert_relative_eq!(q, Point2::new(37.0, 101.0), epsilon = 1e-3);
        assert!(k.project(Point3::new(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn depth_range() {
        assert_relative_eq!(disp_to_depth(1.0), MIN_DEPTH, epsilon = 1e-6);
        assert_relative_eq!(disp_to_depth(0.0), MAX_DEPTH, epsilon = 1e-3);
    }

    #[test]
    fn odometry_composes_in_order() {
        let step = isometry_from_matrix(&transformation_from_parameters(
            Vector3::new(0.0, 0.1, 0.0),
            Vector3::new(0.0, 0.0, 1.0),
            false,
        ));
        let mut odo = Odometry::default();
        odo.step(&step);
        odo.step(&step);
        let expect = step * step;
        assert_relative_eq!(odo.pose.to_homogeneous(), expect.to_homogeneous(), epsilon = 1e-6);
    }
}
