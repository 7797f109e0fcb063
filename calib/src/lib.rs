//! ppgeo-calib: camera intrinsics from a recording, without a checkerboard.
//!
//! PPGeo's PoseNet predicts focal lengths and principal point for every frame pair. This crate
//! turns those per-pair estimates into one calibration a fleet operator can trust, and checks it
//! the way PPGeo trains: by warping neighbouring frames into each other.
//!
//! - [`robust`]: median / MAD aggregation that rejects outlying pairs
//! - [`estimate`]: PoseNet over consecutive frame pairs -> calib.toml (`ppgeo calib estimate`)
//! - [`verify`]: DepthNet + PoseNet + K -> photometric error against the identity baseline, with
//!   PNGs of the warp and the error map (`ppgeo calib verify`)
//! - [`progress`]: a progress line on stderr
//!
//! The file format and the warp itself live in the runtime core (`ppgeo_runtime::calibration`,
//! `ppgeo_runtime::photometric`), because the daemon uses them too.

pub mod estimate;
pub mod progress;
pub mod robust;
pub mod verify;

use ppgeo_runtime::camera::{frame_from, CameraHeader};
use ppgeo_runtime::{Manifest, Preprocessor};

/// Network inputs of a frame sequence, and the frames' (width, height).
pub type NetworkInputs = (Vec<Vec<f32>>, (u32, u32));

/// Preprocess every frame into a network input; all frames must have one resolution.
pub fn network_inputs(m: &Manifest, frames: &[(CameraHeader, Vec<u8>)]) -> Result<NetworkInputs, String> {
    let first = frames.first().ok_or("no frames")?.0;
    let mut pre = Preprocessor::new(&m.preprocessing);
    let mut out = Vec::with_capacity(frames.len());
    for (i, (h, payload)) in frames.iter().enumerate() {
        if (h.width, h.height) != (first.width, first.height) {
            return Err(format!(
                "frame {i} is {}x{}, frame 0 is {}x{}: calibrate one camera at one resolution",
                h.width, h.height, first.width, first.height
            ));
        }
        let view = frame_from(h, payload).map_err(|e| format!("frame {i}: {e}"))?;
        let mut t = vec![0.0f32; pre.output_len()];
        pre.run(&view, &mut t).map_err(|e| format!("frame {i}: {e}"))?;
        out.push(t);
    }
    Ok((out, (first.width, first.height)))
}
