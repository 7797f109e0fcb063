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
use crate::pipeline::{GeometryLane, Policy};
use crate::preprocess::Preprocessor;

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
    let engine = Engine::new(config, Preprocessor::new(&manifest.preprocessing), policy, manifest.untrained);
    Ok(Loaded { engine, lane })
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
        let c = &mut self.engine.counters;
        c.frames_received += input.camera.received as u64;
        c.frames_superseded += input.camera.superseded;
        c.frame_drops += input.camera.drops;
        c.vehicle_state_malformed = input.vehicle_malformed;
        if matches!(input.frame, FrameInput::Malformed(_)) {
            c.malformed_frames += 1;
        }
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
