//! The tick driver: everything that decides what a tick publishes, in one place, for the live
//! daemon and replay alike. Its inputs are plain data ([`TickInput`], the lane's results, whether
//! the tick overran): the daemon fills them from the camera, the bus and the clock, replay from a
//! recording, and both get the same messages from the same inputs.
//!
//! One tick: count what the camera delivered, run the engine (policy or failsafe), take in a lane
//! result that came back (ego-motion from PoseNet, the photometric check, or a degraded health),
//! hand the lane its next (previous, current) pair when due, then [`Driver::finish`] applies an
//! overrun and the publish failures to the counters.

use crate::camera::Drained;
use crate::config::Config;
use crate::engine::{Engine, FrameInput, TickMessages, VehicleInput};
use crate::geometry::Intrinsics;
use crate::lane::{Lane, LaneResult};
use crate::manifest::Manifest;
use crate::messages::*;
use crate::model::{Compute, Threads};
use crate::outputs::Command;
use crate::pipeline::{GeometryLane, Policy};

/// Everything a tick consumes from outside the driver.
pub struct TickInput<'a> {
    /// The tick's start (CLOCK_MONOTONIC ns live; the recorded value in replay).
    pub now_ns: u64,
    pub frame: FrameInput<'a>,
    /// What the camera's drain before this tick found.
    pub camera: Drained,
    pub vehicle: Option<VehicleInput>,
    /// vehicle_state messages refused so far (unparsable, unknown fields, non-finite speed).
    pub vehicle_malformed: u64,
}

pub struct Driver<L: Lane> {
    pub engine: Engine,
    lane: Option<L>,
    lane_every: u32,
    /// The previous tick's network input, PoseNet's first frame.
    prev_input: Vec<f32>,
    have_prev: bool,
    tick: u64,
}

/// The networks of a run, loaded as the daemon and replay both load them.
pub struct Loaded {
    pub engine: Engine,
    pub lane: Option<GeometryLane>,
}

/// Load the policy (and the lane, when `loop.lane_every` > 0) with `compute`; `known_k` is the
/// camera's calibrated K in network-input pixels for the photometric check, if there is one.
pub fn load(
    config: &Config,
    manifest: &Manifest,
    compute: Compute,
    known_k: Option<Intrinsics>,
) -> crate::Result<Loaded> {
    let policy = Policy::load(manifest, compute)?;
    let lane = if config.rate.lane_every > 0 {
        let lane_compute = Compute { threads: Threads(1), conv: compute.conv };
        Some(
            GeometryLane::load(manifest, lane_compute)?
                .with_photometric_check(config.perception.photometric_every, known_k),
        )
    } else {
        None
    };
    let engine = Engine::new(config, manifest, policy);
    Ok(Loaded { engine, lane })
}

impl Loaded {
    /// Run every network once on a zero input, so that the first real tick is not a cold one
    /// (first-run allocations and kernel set-up belong to start-up, not to the vehicle's
    /// deadline). Err says which output was unusable. Leaves no state behind: the next tick
    /// overwrites the inputs, and the lane's check schedule is untouched.
    pub fn warm_up(&mut self) -> Result<(), String> {
        let policy = &mut self.engine.policy;
        let out = policy.run(0.0, Command::LaneFollow).map_err(|e| format!("policy: {e}"))?;
        out.control.map_err(|e| format!("policy control: {e}"))?;
        out.trajectory.map_err(|e| format!("policy trajectory: {e}"))?;
        out.motion.map_err(|e| format!("policy ego-motion: {e}"))?;
        if let Some(lane) = self.lane.as_mut() {
            let zeros = vec![0.0; policy.image().len()];
            let (motion, intrinsics) = lane.pose(&zeros, &zeros).map_err(|e| format!("PoseNet: {e}"))?;
            motion.map_err(|e| format!("PoseNet motion: {e}"))?;
            intrinsics.map_err(|e| format!("PoseNet intrinsics: {e}"))?;
            lane.depth(&zeros).map_err(|e| format!("DepthNet: {e}"))?.map_err(|e| format!("DepthNet depth: {e}"))?;
        }
        Ok(())
    }
}

impl<L: Lane> Driver<L> {
    pub fn new(engine: Engine, lane: Option<L>, lane_every: u32) -> Self {
        let prev_input = vec![0.0; engine.policy.image().len()];
        let lane = lane.filter(|_| lane_every > 0);
        Driver { engine, lane, lane_every, prev_input, have_prev: false, tick: 0 }
    }

    /// The number of the next tick (= ticks run so far).
    pub fn ticks(&self) -> u64 {
        self.tick
    }

    pub fn counters(&self) -> Counters {
        self.engine.counters
    }

    pub fn lane_mut(&mut self) -> Option<&mut L> {
        self.lane.as_mut()
    }

    /// Run one tick. `clock` times the compute stages (live: CLOCK_MONOTONIC; replay: a
    /// constant). Every message is stamped `publish_ns = input.now_ns`; the daemon restamps at
    /// publication.
    pub fn tick(&mut self, input: TickInput, clock: &dyn Fn() -> u64) -> TickMessages {
        self.count_inputs(&input);
        if self.lane.is_some() {
            self.prev_input.copy_from_slice(self.engine.policy.image());
        }
        let now_ns = input.now_ns;
        let mut msgs = self.engine.tick(self.tick, now_ns, input.frame, input.vehicle, clock);

        if let Some(lane) = self.lane.as_mut() {
            if let Some(result) = lane.poll() {
                msgs.lane_arrived = true;
                take_lane_result(&mut self.engine, &mut msgs, result, now_ns);
            }
            let due = self.tick.is_multiple_of(self.lane_every as u64);
            if due
                && msgs.policy_ran
                && self.have_prev
                && !lane.submit(msgs.control.stamp, &self.prev_input, self.engine.policy.image())
            {
                self.engine.counters.lane_skipped += 1;
            }
        }
        self.have_prev = msgs.policy_ran;
        self.tick += 1;
        msgs
    }

    /// A tick that runs no network: the failsafe with `reason` (live, while new models load). The
    /// inputs are counted as in any tick; the lane gets nothing.
    pub fn hold(&mut self, input: TickInput, reason: Reason, text: heapless::String<160>) -> TickMessages {
        self.count_inputs(&input);
        let msgs = self.engine.hold(self.tick, input.now_ns, &input.frame, input.vehicle, reason, text);
        self.have_prev = false;
        self.tick += 1;
        msgs
    }

    /// Run new networks from the next tick on: the tick number and the counters go on, the
    /// photometric and pose history starts afresh. Gives back the old networks (dropping a lane
    /// thread waits for its job, so the caller may do it off the tick path).
    pub fn replace(&mut self, mut engine: Engine, lane: Option<L>) -> (Engine, Option<L>) {
        engine.counters = self.engine.counters;
        let old_engine = std::mem::replace(&mut self.engine, engine);
        let old_lane = std::mem::replace(&mut self.lane, lane.filter(|_| self.lane_every > 0));
        self.prev_input = vec![0.0; self.engine.policy.image().len()];
        self.have_prev = false;
        (old_engine, old_lane)
    }

    fn count_inputs(&mut self, input: &TickInput) {
        let c = &mut self.engine.counters;
        c.frames_received += input.camera.received as u64;
        c.frames_superseded += input.camera.superseded;
        c.frame_drops += input.camera.drops;
        c.vehicle_state_malformed = input.vehicle_malformed;
        if matches!(input.frame, FrameInput::Malformed(_)) {
            c.malformed_frames += 1;
        }
    }

    /// Close a tick: `overrun_ms` (how late it finished, if past its deadline) turns it into the
    /// failsafe; `publish_failures` (puts that failed since the last health message) are counted.
    /// The health message then carries the counters.
    pub fn finish(&mut self, msgs: &mut TickMessages, overrun_ms: Option<f32>, publish_failures: u64) {
        if let Some(late) = overrun_ms {
            self.engine.overrun(msgs, late);
        }
        self.engine.counters.publish_failures += publish_failures;
        msgs.health.counters = self.engine.counters;
    }

    /// The last messages of a run: the failsafe control and a health message saying why.
    pub fn shutdown(&self, now_ns: u64) -> (ControlMsg, HealthMsg) {
        self.engine.shutdown(self.tick, now_ns)
    }
}

/// A lane result into this tick: its ego-motion becomes a message, its photometric check the
/// perception health from the next tick on, and a failed or invalid run degrades this tick.
fn take_lane_result(engine: &mut Engine, msgs: &mut TickMessages, result: LaneResult, now_ns: u64) {
    engine.counters.lane_runs += 1;
    let problem = match &result.out {
        Ok(lane) => {
            engine.lane_result(lane);
            match lane.motion {
                Ok(m) => {
                    let stamp = Stamp { publish_ns: now_ns, ..result.stamp };
                    msgs.lane_ego_motion = Some(engine.ego_msg(stamp, &m, Some(lane)));
                    None
                }
                Err(e) => Some(detail(format_args!("lane: {e}"))),
            }
        }
        Err(e) => Some(detail(format_args!("lane failed: {e}"))),
    };
    if let Some(text) = problem {
        if msgs.health.state != HealthState::Failsafe {
            msgs.health.state = HealthState::Degraded;
            msgs.health.reason = Reason::LaneOutputInvalid;
            msgs.health.detail = text;
        }
    }
}
