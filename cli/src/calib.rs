//! `ppgeo calib estimate|verify`: camera intrinsics from a recording with PoseNet's heads, and
//! PPGeo's photometric check of them. The work is in the ppgeo-calib crate; this is the CLI.

use std::path::{Path, PathBuf};

use ppgeo_calib::estimate::{estimate, EstimateOptions};
use ppgeo_calib::verify::{verify, VerifyOptions};
use ppgeo_runtime::calibration::CalibrationFile;
use ppgeo_runtime::camera::CameraHeader;
use ppgeo_runtime::config::Config;
use ppgeo_runtime::{Compute, Manifest, Threads};

#[derive(clap::Subcommand)]
pub enum Cmd {
    /// Estimate K from consecutive frame pairs; write calib.toml.
    Estimate {
        #[command(flatten)]
        input: Input,
        /// Where to write the calibration (TOML).
        #[arg(long)]
        out: PathBuf,
        /// Pair frame i with frame i + stride.
        #[arg(long, default_value_t = 1)]
        stride: usize,
    },
    /// Warp neighbouring frames into each other with DepthNet, PoseNet and K; report the error.
    Verify {
        #[command(flatten)]
        input: Input,
        #[arg(long)]
        calib: PathBuf,
        /// Check every n-th target frame.
        #[arg(long, default_value_t = 1)]
        every: usize,
        /// Folder for the PNG (target | warped | error map) and report.json.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Exit 1 when the mean reprojection error is above this.
        #[arg(long)]
        max_error: Option<f32>,
    },
}

#[derive(clap::Args)]
#[group(required = true, multiple = false)]
pub struct Input {
    /// Folder of .jpg/.png frames, in name order.
    #[arg(long)]
    frames: Option<PathBuf>,
    /// A camera recording (`ppgeo record`) or a tick log (`ppgeo run --record`): its frames.
    #[arg(long)]
    recording: Option<PathBuf>,
}

fn load(input: &Input) -> Result<Vec<(CameraHeader, Vec<u8>)>, String> {
    ppgeo_runtime::replay::load_frames(input.frames.as_deref(), input.recording.as_deref(), 1)
}

const UNTRAINED: &str = "UNTRAINED PoseNet/DepthNet weights (seeded random): these numbers are meaningless";

pub fn run(config: &Config, cmd: Cmd) -> Result<(), String> {
    let m = Manifest::load(Path::new(&config.models.dir)).map_err(|e| e.to_string())?;
    // Offline, so accuracy over speed: the fp32 reference path whatever models.conv says (an int8
    // PoseNet moves K by ~1e-5, which is enough to change which pairs the MAD rule keeps).
    let threads = Compute::from(Threads(config.models.threads));
    match cmd {
        Cmd::Estimate { input, out, stride } => {
            let frames = load(&input)?;
            log::info!("estimating intrinsics from {} frames (stride {stride})", frames.len());
            let e = estimate(&m, &frames, &EstimateOptions { stride, threads })?;
            let info = e.file.estimate.as_ref().expect("estimate sets it");
            let mut text = String::from(
                "# Camera intrinsics from `ppgeo calib estimate` (pixels at camera.width x camera.height).\n",
            );
            if info.untrained {
                text += &format!("# {UNTRAINED}.\n");
            }
            text += &e.file.to_toml();
            std::fs::write(&out, text).map_err(|e| format!("{}: {e}", out.display()))?;
            let c = &e.file.camera;
            let s = &info.spread;
            println!("{}x{}: fx {:.2} (+-{:.2}) fy {:.2} (+-{:.2}) cx {:.2} (+-{:.2}) cy {:.2} (+-{:.2}) px; {} of {} pairs used{}",
                     c.width, c.height, c.fx, s.fx, c.fy, s.fy, c.cx, s.cx, c.cy, s.cy, info.pairs_used, info.pairs_total,
                     if e.pairs_invalid > 0 { format!(" ({} invalid)", e.pairs_invalid) } else { String::new() });
            if info.untrained {
                println!("{UNTRAINED}");
            }
            if info.pairs_used < 5 {
                log::warn!("only {} pairs support the estimate: record more frames", info.pairs_used);
            }
            println!("wrote {}", out.display());
            Ok(())
        }
        Cmd::Verify { input, calib, every, out, max_error } => {
            let frames = load(&input)?;
            let file = CalibrationFile::load(&calib)?;
            if let Some(d) = &out {
                std::fs::create_dir_all(d).map_err(|e| format!("{}: {e}", d.display()))?;
            }
            let r = verify(&m, &frames, &file, &VerifyOptions { every, threads, png_dir: out.as_deref() })?;
            let k = &r.k_network;
            println!("K at the network input: fx {:.2} fy {:.2} cx {:.2} cy {:.2}", k.fx, k.fy, k.cx, k.cy);
            println!("{:>7} {:>12} {:>12} {:>12} {:>9}", "frame", "min error", "reprojection", "identity", "automask");
            for t in &r.targets {
                let p = &t.report;
                println!(
                    "{:>7} {:>12.4} {:>12.4} {:>12.4} {:>9.3}",
                    t.frame, p.min_error, p.reprojection, p.identity, p.automask_fraction
                );
            }
            let p = &r.mean;
            println!(
                "{:>7} {:>12.4} {:>12.4} {:>12.4} {:>9.3}",
                "mean", p.min_error, p.reprojection, p.identity, p.automask_fraction
            );
            println!(
                "reprojection / identity = {:.3} (near 0: depth, motion and K explain the images; near 1 or above: \
                      no better than a static camera)",
                p.ratio()
            );
            if r.untrained {
                println!("{UNTRAINED}");
            }
            for png in &r.pngs {
                println!("wrote {png}");
            }
            if let Some(d) = &out {
                let path = d.join("report.json");
                std::fs::write(&path, serde_json::to_string_pretty(&r).expect("serialises"))
                    .map_err(|e| format!("{}: {e}", path.display()))?;
            }
            match max_error {
                Some(limit) if p.reprojection > limit => {
                    Err(format!("mean reprojection error {:.4} is above --max-error {limit}", p.reprojection))
                }
                _ => Ok(()),
            }
        }
    }
}
