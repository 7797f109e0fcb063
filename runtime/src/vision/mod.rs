//! Pixels and geometry.
//! - [`preprocess`]: borrowed camera frame -> network input tensor
//! - [`resize`]: PIL-exact antialiased bilinear resize with precomputed weights
//! - [`geometry`]: PPGeo's pose conventions, intrinsics, depth, projection (nalgebra)
//! - [`photometric`]: PPGeo's warp and photometric error (SSIM + L1, auto-masking)
//! - [`calibration`]: calib.toml, a camera's intrinsics, and their mapping to the network input

pub mod calibration;
pub mod geometry;
pub mod photometric;
pub mod preprocess;
pub mod resize;
