//! `ppgeo calib estimate`: PoseNet over consecutive frame pairs, each pair's intrinsics heads
//! mapped back to the source camera's resolution, aggregated robustly into a calib.toml.

use ppgeo_runtime::calibration::{CalibrationFile, CameraIntrinsics, EstimateInfo, Spread};
use ppgeo_runtime::camera::CameraHeader;
use ppgeo_runtime::{Compute, GeometryLane, Manifest};

use crate::progress::Progress;
use crate::robust::robust_intrinsics;

pub struct EstimateOptions {
    /// Pair frame i with frame i + stride.
    pub stride: usize,
    pub threads: Compute,
}

/// What the estimate found.
pub struct Estimate {
    pub file: CalibrationFile,
    pub pairs_invalid: usize,
}

pub fn estimate(m: &Manifest, frames: &[(CameraHeader, Vec<u8>)], opts: &EstimateOptions) -> Result<Estimate, String> {
    if opts.stride == 0 {
        return Err("stride must be at least 1".into());
    }
    if frames.len() <= opts.stride {
        return Err(format!(
            "{} frame(s) give no pair at stride {}: give at least {}",
            frames.len(),
            opts.stride,
            opts.stride + 1
        ));
    }
    let (inputs, (width, height)) = crate::network_inputs(m, frames)?;
    let mut lane = GeometryLane::load(m, opts.threads).map_err(|e| e.to_string())?;
    let pairs = inputs.len() - opts.stride;
    let mut progress = Progress::new("PoseNet pairs", pairs);
    let mut net_k = Vec::with_capacity(pairs);
    let mut pairs_invalid = 0;
    for i in 0..pairs {
        let (_, k) = lane.pose(&inputs[i], &inputs[i + opts.stride]).map_err(|e| e.to_string())?;
        match k {
            Ok(k) => net_k.push(k),
            Err(e) => {
                log::warn!("pair {i}: {e}");
                pairs_invalid += 1;
            }
        }
        progress.step();
    }
    // Aggregate at the network resolution (the heads' own scale), then map the result back.
    let r = robust_intrinsics(&net_k)?;
    let camera = CameraIntrinsics::from_network(&r.k, &m.preprocessing, width, height);
    let sx = m.preprocessing.resize.width as f32 / width as f32;
    let sy = m.preprocessing.resize.height as f32 / height as f32;
    let pose = m.entry("pose.onnx").map_err(|e| e.to_string())?;
    let info = EstimateInfo {
        method: "PoseNet intrinsics heads per pair; median of inliers within 3 x 1.4826 MAD".into(),
        untrained: m.untrained || !pose.weights.trained,
        pose_sha256: pose.sha256.clone(),
        pairs_total: r.total + pairs_invalid,
        pairs_used: r.used,
        stride: opts.stride,
        spread: Spread { fx: r.spread[0] / sx, fy: r.spread[1] / sy, cx: r.spread[2] / sx, cy: r.spread[3] / sy },
    };
    Ok(Estimate { file: CalibrationFile { camera, estimate: Some(info) }, pairs_invalid })
}
