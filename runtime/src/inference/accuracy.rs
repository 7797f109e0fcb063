//! The accuracy of a reduced-precision compute path against the fp32 reference (tract's own
//! convolutions, which match onnxruntime to 1e-4), on the same frames: the export's golden
//! frames plus real camera frames the int8 calibration did not see.
//!
//! The bound (written by the export into the manifest): |steer|, throttle and brake within 0.02, waypoints within 0.1 m, DepthNet
//! depth within 2 % median relative error. runtime/tests/reduced_precision.rs holds every path to
//! it and `ppgeo-bench` reports it beside the timings.

use std::path::Path;

use crate::error::{Error, Result};
use crate::golden::Index;
use crate::{
    Command, Compute, Control, EgoMotion, FrameView, GeometryLane, Manifest, PixelFormat, Policy, Preprocessor,
    Threads, Trajectory,
};

/// The largest differences a path may show against fp32, as the export wrote them into the
/// manifest (`accuracy_bound`; [`Manifest::accuracy_bound`]).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bound {
    pub control: f32,
    pub waypoints_m: f32,
    pub depth_median_rel: f32,
}

/// Worst differences over the frames compared.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Accuracy {
    pub frames: usize,
    /// max |delta| of steer, throttle, brake.
    pub control: f32,
    /// max |delta| of any waypoint coordinate, metres.
    pub waypoints_m: f32,
    /// max over frames of the median |delta depth| / depth.
    pub depth_median_rel: f32,
    /// max |delta| of PoseNet's translation and axis-angle (reported, not bounded).
    pub motion: f32,
    /// max |delta| of the policy's motion head, translation and axis-angle (reported, not
    /// bounded).
    pub motion_head: f32,
}

impl Accuracy {
    pub fn within(&self, b: &Bound) -> bool {
        self.control <= b.control && self.waypoints_m <= b.waypoints_m && self.depth_median_rel <= b.depth_median_rel
    }
}

/// Network inputs to judge reduced precision on, (name, input) in a fixed order: the images
/// (jpg/png) in `camera` minus any frame the manifest's int8 calibration used, or without a camera
/// folder the golden frames in `m`'s folder.
///
/// The bound is a promise about the camera's own frames: int8's activation scales are calibrated on
/// them, and an image unlike them (the golden set's synthetic checkerboard and gradient) can clip
/// where no camera frame does. The golden frames stand in where no camera frames are given.
pub fn evaluation_frames(m: &Manifest, camera: Option<&Path>) -> Result<Vec<(String, Vec<f32>)>> {
    let mut pre = Preprocessor::new(&m.preprocessing);
    let mut out = vec![];
    let Some(dir) = camera else {
        let index = Index::load(&m.dir)?;
        for fx in &index.fixtures {
            let rgb = index.read_frame(&fx.frame)?;
            let f = FrameView::new(&rgb, fx.frame.width, fx.frame.height, fx.frame.width * 3, PixelFormat::Rgb8)?;
            let mut t = vec![0f32; pre.output_len()];
            // The golden set holds one frame of an unusable size on purpose: it has no input.
            if pre.run(&f, &mut t).is_ok() {
                out.push((fx.name.clone(), t));
            }
        }
        return Ok(out);
    };
    let calibration: Vec<&str> = m
        .files
        .values()
        .filter_map(|e| e.int8.as_ref())
        .flat_map(|c| c.calibration_frames.iter().map(String::as_str))
        .collect();
    let files = crate::replay::image_files(dir)
        .map_err(|e| Error::Io { path: dir.to_path_buf(), source: std::io::Error::other(e) })?;
    for p in files {
        let name = p.file_stem().and_then(|s| s.to_str()).unwrap_or_default().to_string();
        if calibration.contains(&name.as_str()) {
            continue;
        }
        let img =
            image::open(&p).map_err(|e| Error::Io { path: p.clone(), source: std::io::Error::other(e) })?.to_rgb8();
        let f = FrameView::new(img.as_raw(), img.width(), img.height(), img.width() * 3, PixelFormat::Rgb8)?;
        let mut t = vec![0f32; pre.output_len()];
        pre.run(&f, &mut t)?;
        out.push((name, t));
    }
    Ok(out)
}

/// What one path gives on one frame.
struct FrameOutputs {
    control: Control,
    waypoints: Trajectory,
    depth: Vec<f32>,
    motion: Option<EgoMotion>,
    motion_head: Option<EgoMotion>,
}

/// The policy and the PoseNet/DepthNet lane on every frame. Frame i is paired with frame i-1
/// for PoseNet; each frame gets command i mod 4 at 5 m/s.
fn run(m: &Manifest, compute: Compute, inputs: &[Vec<f32>]) -> Result<Vec<FrameOutputs>> {
    let (mut policy, mut lane) = (Policy::load(m, compute)?, GeometryLane::load(m, compute)?);
    inputs
        .iter()
        .enumerate()
        .map(|(i, x)| {
            policy.image_mut().copy_from_slice(x);
            let out = policy.run(5.0, Command::ALL[i % 4])?;
            let control =
                out.control.map_err(|_| Error::tract("cilrs.onnx", "a control output did not decode (non-finite?)"))?;
            let waypoints = out
                .trajectory
                .map_err(|_| Error::tract("planner.onnx", "a trajectory did not decode (non-finite?)"))?;
            let motion = lane.run(&inputs[i.saturating_sub(1)], x)?.motion.ok();
            let motion_head = out.motion.ok();
            Ok(FrameOutputs { control, waypoints, depth: lane.depth_map().to_vec(), motion, motion_head })
        })
        .collect()
}

/// max |delta| of two motions' translation and axis-angle (0 where either did not decode).
fn motion_difference(a: Option<EgoMotion>, b: Option<EgoMotion>) -> f32 {
    let (Some(a), Some(b)) = (a, b) else { return 0.0 };
    a.translation
        .iter()
        .chain(&a.axisangle)
        .zip(b.translation.iter().chain(&b.axisangle))
        .fold(0f32, |m, (p, q)| m.max((p - q).abs()))
}

/// Each of `candidates` against fp32 (tract's own convolutions, run once at the first
/// candidate's thread count) on `inputs`: the worst differences, in the order given.
pub fn compare(m: &Manifest, candidates: &[Compute], inputs: &[Vec<f32>]) -> Result<Vec<Accuracy>> {
    let Some(first) = candidates.first() else { return Ok(vec![]) };
    let reference = run(m, Compute::from(Threads(first.threads.0)), inputs)?;
    candidates
        .iter()
        .map(|&c| {
            let mut acc = Accuracy { frames: inputs.len(), ..Default::default() };
            for (a, b) in reference.iter().zip(run(m, c, inputs)?) {
                let (ca, cb) = (a.control, b.control);
                acc.control = acc
                    .control
                    .max((ca.steer - cb.steer).abs())
                    .max((ca.throttle - cb.throttle).abs())
                    .max((ca.brake - cb.brake).abs());
                for (p, q) in a.waypoints.waypoints.iter().zip(&b.waypoints.waypoints) {
                    acc.waypoints_m = acc.waypoints_m.max((p[0] - q[0]).abs()).max((p[1] - q[1]).abs());
                }
                let mut rel: Vec<f32> = a.depth.iter().zip(&b.depth).map(|(p, q)| (p - q).abs() / p).collect();
                rel.sort_by(|p, q| p.total_cmp(q));
                acc.depth_median_rel = acc.depth_median_rel.max(rel[rel.len() / 2]);
                acc.motion = acc.motion.max(motion_difference(a.motion, b.motion));
                acc.motion_head = acc.motion_head.max(motion_difference(a.motion_head, b.motion_head));
            }
            Ok(acc)
        })
        .collect()
}
