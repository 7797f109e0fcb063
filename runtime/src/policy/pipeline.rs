//! One tick: frame -> preprocessing -> encoder -> heads -> decoded outputs, with the optional
//! PoseNet/DepthNet lane. One encoder pass feeds every head. All buffers are made at load time.

use std::path::Path;

use tract_onnx::prelude::{tvec, TValue};

use crate::error::Result;
use crate::fastconv::ConvPath;
use crate::geometry::{transformation_from_parameters, Intrinsics};
use crate::manifest::Manifest;
use crate::model::{as_f32, Compute, InputTensor, Network, Threads};
use crate::outputs::*;
use crate::photometric::{PhotometricCheck, PhotometricReport, Source};
use crate::preprocess::{FrameView, Preprocessor};

/// The encoder and the policy heads, run every tick.
pub struct Policy {
    encoder: Network,
    motion: Network,
    cilrs: Network,
    planner: Network,
    image: InputTensor,
    speed: InputTensor,
    command: InputTensor,
    cilrs_order: [usize; 3], // argument slots of feature, speed, command
    ix: PolicyIndices,
}

struct PolicyIndices {
    feature: usize,
    feature_map: usize,
    axisangle: usize,
    translation: usize,
    control: usize,
    pred_speed: usize,
    waypoints: usize,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PolicyOutput {
    pub control: Result<Control, DecodeError>,
    pub trajectory: Result<Trajectory, DecodeError>,
    pub motion: Result<EgoMotion, DecodeError>,
}

impl Policy {
    pub fn load(m: &Manifest, compute: impl Into<Compute>) -> Result<Self> {
        let threads = compute.into();
        let encoder = Network::load(m, "encoder.onnx", threads)?;
        let motion = Network::load(m, "motion.onnx", threads)?;
        let cilrs = Network::load(m, "cilrs.onnx", threads)?;
        let planner = Network::load(m, "planner.onnx", threads)?;
        let ix = PolicyIndices {
            feature: encoder.output_index("feature")?,
            feature_map: encoder.output_index("feature_map")?,
            axisangle: motion.output_index("axisangle")?,
            translation: motion.output_index("translation")?,
            control: cilrs.output_index("control")?,
            pred_speed: cilrs.output_index("pred_speed")?,
            waypoints: planner.output_index("waypoints")?,
        };
        let cilrs_order = [cilrs.input_index("feature")?, cilrs.input_index("speed")?, cilrs.input_index("command")?];
        Ok(Policy {
            image: InputTensor::zeros(&[1, 3, m.input.height as usize, m.input.width as usize]),
            speed: InputTensor::zeros(&[1, 1]),
            command: InputTensor::zeros(&[1, 4]),
            encoder,
            motion,
            cilrs,
            planner,
            cilrs_order,
            ix,
        })
    }

    /// The image tensor the preprocessor fills.
    pub fn image_mut(&mut self) -> &mut [f32] {
        self.image.as_mut_slice()
    }

    pub fn image(&self) -> &[f32] {
        self.image.as_slice()
    }

    pub fn run(&mut self, speed_mps: f32, command: Command) -> Result<PolicyOutput> {
        self.speed.as_mut_slice()[0] = speed_mps;
        self.command.as_mut_slice().copy_from_slice(&command.one_hot());
        let enc = self.encoder.run(tvec![self.image.value()])?;
        let feature = enc[self.ix.feature].clone();

        let mut args: [Option<TValue>; 3] = [None, None, None];
        args[self.cilrs_order[0]] = Some(feature.clone());
        args[self.cilrs_order[1]] = Some(self.speed.value());
        args[self.cilrs_order[2]] = Some(self.command.value());
        let [a, b, c] = args;
        let out = self.cilrs.run(tvec![a.unwrap(), b.unwrap(), c.unwrap()])?;
        let control = decode_control(
            as_f32("cilrs.onnx", &out[self.ix.control])?,
            as_f32("cilrs.onnx", &out[self.ix.pred_speed])?,
            command,
        );
        drop(out);

        let out = self.planner.run(tvec![feature])?;
        let trajectory = decode_trajectory(as_f32("planner.onnx", &out[self.ix.waypoints])?);
        drop(out);

        let out = self.motion.run(tvec![enc[self.ix.feature_map].clone()])?;
        let motion = decode_motion(
            as_f32("motion.onnx", &out[self.ix.axisangle])?,
            as_f32("motion.onnx", &out[self.ix.translation])?,
            MotionSource::MotionHead,
        );
        Ok(PolicyOutput { control, trajectory, motion })
    }
}

/// PoseNet over [previous, current] and DepthNet over the current frame: the slower lane, with
/// PPGeo's photometric check of their geometry every few runs.
pub struct GeometryLane {
    pose: Network,
    depth: Network,
    pair: InputTensor,
    image: InputTensor,
    width: u32,
    height: u32,
    ix: [usize; 5], // axisangle, translation, focal, offset, depth
    depth_map: Vec<f32>,
    check: Option<LaneCheck>,
}

/// The lane's photometric check: which K, how often, and its buffers.
struct LaneCheck {
    photometric: PhotometricCheck,
    known_k: Option<Intrinsics>,
    every: u32,
    runs: u64,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LaneOutput {
    pub motion: Result<EgoMotion, DecodeError>,
    pub intrinsics: Result<Intrinsics, DecodeError>,
    pub depth: Result<DepthSummary, DecodeError>,
    /// The previous frame warped into the current one with this run's depth and motion (and the
    /// known K, or PoseNet's): present on the runs the check is due and the outputs are valid.
    pub photometric: Option<PhotometricReport>,
}

impl GeometryLane {
    pub fn load(m: &Manifest, compute: impl Into<Compute>) -> Result<Self> {
        let threads = compute.into();
        let pose = Network::load(m, "pose.onnx", threads)?;
        let depth = Network::load(m, "depth.onnx", threads)?;
        let (h, w) = (m.input.height as usize, m.input.width as usize);
        let ix = [
            pose.output_index("axisangle")?,
            pose.output_index("translation")?,
            pose.output_index("focal")?,
            pose.output_index("offset")?,
            depth.output_index("depth")?,
        ];
        Ok(GeometryLane {
            pose,
            depth,
            ix,
            pair: InputTensor::zeros(&[1, 6, h, w]),
            image: InputTensor::zeros(&[1, 3, h, w]),
            width: m.input.width,
            height: m.input.height,
            depth_map: vec![0.0; h * w],
            check: None,
        })
    }

    /// Run the photometric check every `every` lane runs (0: never), with `known_k` (network
    /// input pixels, e.g. from calib.toml) or else PoseNet's per-pair intrinsics.
    pub fn with_photometric_check(mut self, every: u32, known_k: Option<Intrinsics>) -> Self {
        self.check = (every > 0).then(|| LaneCheck {
            photometric: PhotometricCheck::new(self.width as usize, self.height as usize),
            known_k,
            every,
            runs: 0,
        });
        self
    }

    /// PoseNet over [a, b] (preprocessed \[1,3,H,W\] inputs): motion and intrinsics.
    pub fn pose(
        &mut self,
        a: &[f32],
        b: &[f32],
    ) -> Result<(std::result::Result<EgoMotion, DecodeError>, std::result::Result<Intrinsics, DecodeError>)> {
        let n = a.len();
        {
            let pair = self.pair.as_mut_slice();
            pair[..n].copy_from_slice(a);
            pair[n..].copy_from_slice(b);
        }
        let out = self.pose.run(tvec![self.pair.value()])?;
        let f = |i: usize| as_f32("pose.onnx", &out[self.ix[i]]);
        Ok((
            decode_motion(f(0)?, f(1)?, MotionSource::PoseNet),
            decode_intrinsics(f(2)?, f(3)?, self.width, self.height),
        ))
    }

    /// DepthNet over `image`; the map (metres, H x W) stays readable in `depth_map`.
    pub fn depth(&mut self, image: &[f32]) -> Result<std::result::Result<DepthSummary, DecodeError>> {
        self.image.as_mut_slice().copy_from_slice(image);
        let out = self.depth.run(tvec![self.image.value()])?;
        let d = as_f32("depth.onnx", &out[self.ix[4]])?;
        self.depth_map.copy_from_slice(d);
        Ok(summarise_depth(d, self.width as usize, self.height as usize))
    }

    pub fn depth_map(&self) -> &[f32] {
        &self.depth_map
    }

    /// `prev` and `cur` are preprocessed \[1,3,H,W\] inputs.
    pub fn run(&mut self, prev: &[f32], cur: &[f32]) -> Result<LaneOutput> {
        let (motion, intrinsics) = self.pose(prev, cur)?;
        let depth = self.depth(cur)?;
        let mut photometric = None;
        if let (Some(c), Ok(m), Ok(_)) = (self.check.as_mut(), &motion, &depth) {
            let k = c.known_k.or(intrinsics.ok());
            if let (true, Some(k)) = (c.runs % c.every as u64 == 0, k) {
                // PoseNet over [t-1, t] gives t-1 -> t; the warp needs t -> t-1 (monodepth2's invert).
                let t = transformation_from_parameters(m.axisangle.into(), m.translation.into(), true);
                photometric =
                    Some(c.photometric.run(cur, &self.depth_map, &k, &[Source { image: prev, t_target_to_source: t }]));
            }
            c.runs += 1;
        }
        Ok(LaneOutput { motion, intrinsics, depth, photometric })
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct PipelineOptions {
    pub threads: Option<Threads>,
    /// How convolutions are computed (default: tract's own).
    pub conv: ConvPath,
    /// Load PoseNet/DepthNet and run them on every tick that has a previous frame.
    pub geometry_lane: bool,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TickOutput {
    pub policy: PolicyOutput,
    pub lane: Option<LaneOutput>,
}

/// Frame in, outputs out: the runtime core in one call.
pub struct Pipeline {
    pub manifest: Manifest,
    preprocessor: Preprocessor,
    policy: Policy,
    lane: Option<GeometryLane>,
    prev: Vec<f32>,
    have_prev: bool,
}

impl Pipeline {
    pub fn load(models: &Path, opts: PipelineOptions) -> Result<Self> {
        let manifest = Manifest::load(models)?;
        let threads = Compute { threads: opts.threads.unwrap_or(Threads(1)), conv: opts.conv };
        let policy = Policy::load(&manifest, threads)?;
        let lane = if opts.geometry_lane { Some(GeometryLane::load(&manifest, threads)?) } else { None };
        let preprocessor = Preprocessor::new(&manifest.preprocessing);
        let prev = vec![0.0; preprocessor.output_len()];
        Ok(Pipeline { manifest, preprocessor, policy, lane, prev, have_prev: false })
    }

    pub fn tick(&mut self, frame: &FrameView, speed_mps: f32, command: Command) -> Result<TickOutput> {
        if self.lane.is_some() && self.have_prev {
            self.prev.copy_from_slice(self.policy.image());
        }
        self.preprocessor.run(frame, self.policy.image_mut())?;
        let policy = self.policy.run(speed_mps, command)?;
        let lane = match (&mut self.lane, self.have_prev) {
            (Some(lane), true) => Some(lane.run(&self.prev, self.policy.image())?),
            _ => None,
        };
        self.have_prev = true;
        Ok(TickOutput { policy, lane })
    }

    /// The preprocessed input of the last tick.
    pub fn input(&self) -> &[f32] {
        self.policy.image()
    }

    pub fn preprocessor(&mut self) -> &mut Preprocessor {
        &mut self.preprocessor
    }
}
