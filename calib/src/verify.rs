//! `ppgeo calib verify`: PPGeo's own check of a calibration. For each target frame t with both
//! neighbours, DepthNet gives t's depth, PoseNet gives t -> t-1 and t -> t+1, and with K from the
//! calibration both neighbours are warped into t; the auto-masked minimum reprojection error is
//! compared against the identity baseline (a static camera). PNGs show the warp and the error.

use std::path::Path;

use ppgeo_runtime::calibration::CalibrationFile;
use ppgeo_runtime::camera::CameraHeader;
use ppgeo_runtime::geometry::{transformation_from_parameters, Intrinsics};
use ppgeo_runtime::photometric::{PhotometricCheck, PhotometricReport, Source};
use ppgeo_runtime::{Compute, GeometryLane, Manifest};

use crate::progress::Progress;

pub struct VerifyOptions<'a> {
    /// Check every n-th target frame.
    pub every: usize,
    pub threads: Compute,
    /// Write `verify_<t>.png` (target | t-1 warped into t | error map) for the first target here.
    pub png_dir: Option<&'a Path>,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct TargetReport {
    pub frame: usize,
    pub report: PhotometricReport,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct VerifyReport {
    pub k_network: Intrinsics,
    pub untrained: bool,
    pub targets: Vec<TargetReport>,
    /// Means over the targets.
    pub mean: PhotometricReport,
    pub pngs: Vec<String>,
}

pub fn verify(
    m: &Manifest,
    frames: &[(CameraHeader, Vec<u8>)],
    calib: &CalibrationFile,
    opts: &VerifyOptions,
) -> Result<VerifyReport, String> {
    let (inputs, (width, height)) = crate::network_inputs(m, frames)?;
    if inputs.len() < 3 {
        return Err(format!("{} frame(s): the check needs at least 3 (a target and both neighbours)", inputs.len()));
    }
    let c = &calib.camera;
    if (c.width, c.height) != (width, height) {
        log::warn!("calibration is for {}x{}, frames are {width}x{height}: scaling it", c.width, c.height);
    }
    // The same camera at the frames' resolution, then at the network input.
    let at_frames = c.at_resolution(width, height);
    let k = at_frames.to_network(&m.preprocessing);
    let (w, h) = (m.input.width as usize, m.input.height as usize);
    let mut lane = GeometryLane::load(m, opts.threads).map_err(|e| e.to_string())?;
    let mut check = PhotometricCheck::new(w, h);
    let targets: Vec<usize> = (1..inputs.len() - 1).step_by(opts.every.max(1)).collect();
    let mut progress = Progress::new("photometric check", targets.len());
    let mut out = VerifyReport {
        k_network: k,
        untrained: m.untrained,
        targets: vec![],
        pngs: vec![],
        mean: PhotometricReport { min_error: 0.0, identity: 0.0, reprojection: 0.0, automask_fraction: 0.0 },
    };
    for &t in &targets {
        let e = |x: ppgeo_runtime::DecodeError| format!("frame {t}: {x}");
        lane.depth(&inputs[t]).map_err(|x| x.to_string())?.map_err(e)?;
        // PoseNet over [t-1, t] inverted, and over [t, t+1] as is: both map t's points to the source.
        let (back, _) = lane.pose(&inputs[t - 1], &inputs[t]).map_err(|x| x.to_string())?;
        let (fwd, _) = lane.pose(&inputs[t], &inputs[t + 1]).map_err(|x| x.to_string())?;
        let (back, fwd) = (back.map_err(e)?, fwd.map_err(e)?);
        let sources = [
            Source {
                image: &inputs[t - 1],
                t_target_to_source: transformation_from_parameters(
                    back.axisangle.into(),
                    back.translation.into(),
                    true,
                ),
            },
            Source {
                image: &inputs[t + 1],
                t_target_to_source: transformation_from_parameters(fwd.axisangle.into(), fwd.translation.into(), false),
            },
        ];
        let report = check.run(&inputs[t], lane.depth_map(), &k, &sources);
        if let (Some(dir), true) = (opts.png_dir, out.pngs.is_empty()) {
            let path = dir.join(format!("verify_{t:05}.png"));
            write_png(&path, &inputs[t], &check.warped, &check.min_reprojection, w, h)?;
            out.pngs.push(path.display().to_string());
        }
        out.targets.push(TargetReport { frame: t, report });
        progress.step();
    }
    let n = out.targets.len() as f32;
    let mean = |f: fn(&PhotometricReport) -> f32| out.targets.iter().map(|t| f(&t.report)).sum::<f32>() / n;
    out.mean = PhotometricReport {
        min_error: mean(|r| r.min_error),
        identity: mean(|r| r.identity),
        reprojection: mean(|r| r.reprojection),
        automask_fraction: mean(|r| r.automask_fraction),
    };
    Ok(out)
}

/// Error 0 -> black, through red and yellow, to white at `FULL_SCALE` and above.
pub const FULL_SCALE: f32 = 0.5;

fn heat(e: f32) -> [u8; 3] {
    let v = (e / FULL_SCALE).clamp(0.0, 1.0) * 3.0;
    let c = |x: f32| (x.clamp(0.0, 1.0) * 255.0).round() as u8;
    [c(v), c(v - 1.0), c(v - 2.0)]
}

/// Target, warped source and error map stacked vertically (CHW [0, 1] inputs).
pub fn write_png(path: &Path, target: &[f32], warped: &[f32], error: &[f32], w: usize, h: usize) -> Result<(), String> {
    let plane = w * h;
    let rgb = |img: &[f32], i: usize| [0, 1, 2].map(|c| (img[c * plane + i].clamp(0.0, 1.0) * 255.0).round() as u8);
    let png = image::RgbImage::from_fn(w as u32, 3 * h as u32, |x, y| {
        let (panel, i) = (y as usize / h, (y as usize % h) * w + x as usize);
        image::Rgb(match panel {
            0 => rgb(target, i),
            1 => rgb(warped, i),
            _ => heat(error[i]),
        })
    });
    png.save(path).map_err(|e| format!("{}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heat_map_ends() {
        assert_eq!(heat(0.0), [0, 0, 0]);
        assert_eq!(heat(FULL_SCALE), [255, 255, 255]);
        assert_eq!(heat(FULL_SCALE / 3.0), [255, 0, 0]);
    }
}
