//! calib.toml: a camera's intrinsics at its own resolution, as `ppgeo calib estimate` writes them
//! (or as measured any other way), and their mapping to and from the network input.
//!
//! Mapping: the preprocessing resizes the source W x H to the resize size and crops; PIL's resize
//! maps pixel centres, x' = (x + 0.5) * s - 0.5, so a principal point moves the same way and focal
//! lengths scale by s. The crop then shifts the principal point by its offset.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::geometry::Intrinsics;
use crate::manifest::Preprocessing;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationFile {
    pub camera: CameraIntrinsics,
    /// How the values were obtained; absent for a hand-written file.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estimate: Option<EstimateInfo>,
}

/// Pinhole intrinsics in pixels of the source camera's image.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraIntrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EstimateInfo {
    /// "posenet-intrinsics-heads, median of inliers (3 x 1.4826 MAD)".
    pub method: String,
    /// true: the PoseNet weights were untrained (seeded random): the values mean nothing.
    pub untrained: bool,
    pub pose_sha256: String,
    pub pairs_total: usize,
    pub pairs_used: usize,
    pub stride: usize,
    /// Robust spread (1.4826 x MAD over the inliers) of each parameter, pixels.
    pub spread: Spread,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Spread {
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

impl CalibrationFile {
    pub fn load(path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
        let c: CalibrationFile =
            toml::from_str(&text).map_err(|e| format!("{}: {}", path.display(), e.to_string().trim_end()))?;
        let k = &c.camera;
        if k.width == 0 || k.height == 0 {
            return Err(format!("{}: camera.width/height must be positive", path.display()));
        }
        if !(k.fx.is_finite() && k.fy.is_finite() && k.fx > 0.0 && k.fy > 0.0 && k.cx.is_finite() && k.cy.is_finite()) {
            return Err(format!("{}: camera.fx/fy must be positive and cx/cy finite", path.display()));
        }
        Ok(c)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("calibration serialises")
    }
}

/// The K the daemon's lane uses from `perception.calibration_file`, at the network input; None
/// when the file is "" (PoseNet's per-pair estimate is used).
pub fn known_k(calibration_file: &str, p: &Preprocessing) -> Result<Option<Intrinsics>, String> {
    if calibration_file.is_empty() {
        return Ok(None);
    }
    let c =
        CalibrationFile::load(Path::new(calibration_file)).map_err(|e| format!("perception.calibration_file: {e}"))?;
    if c.estimate.as_ref().is_some_and(|e| e.untrained) {
        log::warn!("{calibration_file} was estimated with UNTRAINED weights: its K is meaningless");
    }
    Ok(Some(c.camera.to_network(p)))
}

impl CameraIntrinsics {
    /// The same camera at the network input (after resize and crop).
    pub fn to_network(&self, p: &Preprocessing) -> Intrinsics {
        let sx = p.resize.width as f32 / self.width as f32;
        let sy = p.resize.height as f32 / self.height as f32;
        Intrinsics {
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: (self.cx + 0.5) * sx - 0.5 - p.crop.left as f32,
            cy: (self.cy + 0.5) * sy - 0.5 - p.crop.top as f32,
        }
    }

    /// The same camera at another image size (pixel centres scale, as in `to_network`).
    pub fn at_resolution(&self, width: u32, height: u32) -> Self {
        let (sx, sy) = (width as f32 / self.width as f32, height as f32 / self.height as f32);
        CameraIntrinsics {
            width,
            height,
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: (self.cx + 0.5) * sx - 0.5,
            cy: (self.cy + 0.5) * sy - 0.5,
        }
    }

    /// Network-input intrinsics back at a source resolution (the inverse of `to_network`).
    pub fn from_network(k: &Intrinsics, p: &Preprocessing, width: u32, height: u32) -> Self {
        let sx = p.resize.width as f32 / width as f32;
        let sy = p.resize.height as f32 / height as f32;
        CameraIntrinsics {
            width,
            height,
            fx: k.fx / sx,
            fy: k.fy / sy,
            cx: (k.cx + p.crop.left as f32 + 0.5) / sx - 0.5,
            cy: (k.cy + p.crop.top as f32 + 0.5) / sy - 0.5,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn network_mapping_by_hand_and_round_trip() {
        // 1280x720 -> 320x180 is a 1/4 scale; the crop removes 10 rows.
        let cam = CameraIntrinsics { width: 1280, height: 720, fx: 1000.0, fy: 1000.0, cx: 639.5, cy: 359.5 };
        let k = cam.to_network(&Preprocessing::ppgeo());
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (250.0, 250.0, 159.5, 79.5));
        let back = CameraIntrinsics::from_network(&k, &Preprocessing::ppgeo(), 1280, 720);
        assert_eq!(back, cam);
        let half = cam.at_resolution(640, 360);
        assert_eq!((half.fx, half.cx, half.cy), (500.0, 319.5, 179.5));
        assert_eq!(half.to_network(&Preprocessing::ppgeo()), k);
    }

    #[test]
    fn file_round_trips_and_rejects_nonsense() {
        let c = CalibrationFile {
            camera: CameraIntrinsics { width: 640, height: 360, fx: 500.0, fy: 510.0, cx: 320.0, cy: 180.0 },
            estimate: None,
        };
        let dir = std::env::temp_dir().join(format!("ppgeo-calib-{}.toml", std::process::id()));
        std::fs::write(&dir, c.to_toml()).unwrap();
        assert_eq!(CalibrationFile::load(&dir).unwrap(), c);
        std::fs::write(&dir, c.to_toml().replace("fx = 500.0", "fx = -1.0")).unwrap();
        assert!(CalibrationFile::load(&dir).unwrap_err().contains("fx"));
        std::fs::write(&dir, c.to_toml() + "\nextra = 1\n").unwrap();
        assert!(CalibrationFile::load(&dir).unwrap_err().contains("extra"));
        let _ = std::fs::remove_file(&dir);
    }
}
