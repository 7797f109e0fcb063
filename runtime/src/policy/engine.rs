//! The per-tick decision shared by the live daemon and replay: given the newest frame (or why
//! there is none) and the vehicle state, run the policy or choose the failsafe, and produce the
//! messages. No transport, no clock: time comes in as numbers, so replay is deterministic.

use crate::camera::HeaderError;
use crate::config::{Config, FailsafeConfig};
use crate::manifest::{Manifest, Untrained};
use crate::messages::*;
use crate::outputs::{Command, EgoMotion, MotionSource, WAYPOINT_DT_S};
use crate::photometric::PhotometricReport;
use crate::pipeline::{LaneOutput, Policy};
use crate::preprocess::{FrameView, Preprocessor};

/// The newest camera input of a tick.
pub enum FrameInput<'a> {
    /// No frame has ever arrived (or the camera publisher is gone and nothing is held).
    Absent,
    /// A frame whose header or payload failed validation.
    Malformed(HeaderError),
    Frame {
        view: FrameView<'a>,
        sequence: u64,
        capture_ns: u64,
    },
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VehicleInput {
    pub speed_mps: f32,
    pub command: Command,
    pub received_ns: u64,
}

/// Everything one tick publishes.
pub struct TickMessages {
    pub control: ControlMsg,
    pub trajectory: Option<TrajectoryMsg>,
    pub ego_motion: Option<EgoMotionMsg>,
    pub health: HealthMsg,
    /// PoseNet's ego-motion from a lane result that came back this tick (stamped with the tick
    /// whose frames it ran on).
    pub lane_ego_motion: Option<EgoMotionMsg>,
    /// The policy ran on this tick's frame (its input tensor is valid for the lane).
    pub policy_ran: bool,
    /// A lane result came back in this tick.
    pub lane_arrived: bool,
    pub preprocess_ns: u64,
    pub inference_ns: u64,
}

pub struct Engine {
    pub preprocessor: Preprocessor,
    pub policy: Policy,
    failsafe: FailsafeConfig,
    max_frame_age_ns: u64,
    max_state_age_ns: u64,
    /// Which outputs come from untrained weights (each message says so for its own networks).
    untrained: Untrained,
    /// The release these networks come from, named in every health message.
    models: ReleaseId,
    max_photometric_error: f32,
    /// The lane's last photometric check: perception health until the next one.
    photometric: Option<PhotometricReport>,
    pub counters: Counters,
}

impl Engine {
    pub fn new(config: &Config, manifest: &Manifest, policy: Policy) -> Self {
        Engine {
            preprocessor: Preprocessor::new(&manifest.preprocessing),
            policy,
            untrained: manifest.untrained_outputs(),
            models: manifest.release_id().try_into().unwrap_or_default(),
            failsafe: config.failsafe,
            max_frame_age_ns: config.camera.max_frame_age_ms * 1_000_000,
            max_state_age_ns: config.vehicle.max_state_age_ms * 1_000_000,
            max_photometric_error: config.perception.max_photometric_error,
            photometric: None,
            counters: Counters::default(),
        }
    }

    fn failsafe_control(&self, stamp: Stamp, command: Command, reason: Reason) -> ControlMsg {
        ControlMsg {
            kind: "control",
            schema: SCHEMA,
            stamp,
            steer: self.failsafe.steer,
            throttle: self.failsafe.throttle,
            brake: self.failsafe.brake,
            pred_speed: None,
            command,
            failsafe: true,
            reason,
            untrained: self.untrained.control,
        }
    }

    /// One tick at time `now_ns`. `clock` measures the compute stages (live: CLOCK_MONOTONIC;
    /// replay: a constant, so that outputs do not depend on the machine's speed).
    pub fn tick(
        &mut self,
        tick: u64,
        now_ns: u64,
        frame: FrameInput,
        vehicle: Option<VehicleInput>,
        clock: &dyn Fn() -> u64,
    ) -> TickMessages {
        let (stamp, frame_age_ns, vehicle_age_ns) = stamp_and_ages(tick, now_ns, &frame, vehicle);
        let command = vehicle.map(|v| v.command).unwrap_or_default();

        let mut state = HealthState::Ok;
        let mut reason = Reason::None;
        let mut text = heapless::String::new();
        let mut trajectory = None;
        let mut ego_motion = None;
        let mut policy_ran = false;
        let (mut preprocess_ns, mut inference_ns) = (0, 0);

        let blocked = match (&frame, vehicle) {
            (FrameInput::Absent, _) => Some((Reason::CameraAbsent, detail("no camera frame received"))),
            (FrameInput::Malformed(e), _) => Some((Reason::FrameMalformed, detail(e))),
            (FrameInput::Frame { .. }, _) if frame_age_ns.unwrap() > self.max_frame_age_ns => Some((
                Reason::CameraStale,
                detail(format_args!("newest frame is {} ms old", frame_age_ns.unwrap() / 1_000_000)),
            )),
            (_, None) => Some((Reason::VehicleStateAbsent, detail("no vehicle_state received"))),
            (_, Some(_)) if vehicle_age_ns.unwrap() > self.max_state_age_ns => Some((
                Reason::VehicleStateStale,
                detail(format_args!("vehicle_state is {} ms old", vehicle_age_ns.unwrap() / 1_000_000)),
            )),
            _ => None,
        };

        let control = if let Some((r, d)) = blocked {
            state = HealthState::Failsafe;
            reason = r;
            text = d;
            self.failsafe_control(stamp, command, r)
        } else {
            let FrameInput::Frame { view, .. } = frame else { unreachable!("checked above") };
            let v = vehicle.expect("checked above");
            let t0 = clock();
            // Validated already; only the size floor can still refuse it.
            let pre = self.preprocessor.run(&view, self.policy.image_mut());
            let t1 = clock();
            preprocess_ns = t1 - t0;
            match pre {
                Err(e) => {
                    state = HealthState::Failsafe;
                    reason = Reason::FrameMalformed;
                    text = detail(e);
                    self.failsafe_control(stamp, command, reason)
                }
                Ok(()) => match self.policy.run(v.speed_mps, v.command) {
                    Err(e) => {
                        inference_ns = clock() - t1;
                        state = HealthState::Failsafe;
                        reason = Reason::InferenceError;
                        text = detail(e);
                        self.failsafe_control(stamp, command, reason)
                    }
                    Ok(out) => {
                        inference_ns = clock() - t1;
                        policy_ran = true;
                        match out.trajectory {
                            Ok(t) => {
                                trajectory = Some(TrajectoryMsg {
                                    kind: "trajectory",
                                    schema: SCHEMA,
                                    stamp,
                                    dt_s: WAYPOINT_DT_S,
                                    waypoints: t.waypoints,
                                    untrained: self.untrained.trajectory,
                                })
                            }
                            Err(e) => {
                                state = HealthState::Degraded;
                                reason = Reason::TrajectoryInvalid;
                                text = detail(e);
                            }
                        }
                        match out.motion {
                            Ok(m) => ego_motion = Some(self.ego_msg(stamp, &m, None)),
                            Err(e) => {
                                state = HealthState::Degraded;
                                reason = Reason::MotionInvalid;
                                text = detail(e);
                            }
                        }
                        match out.control {
                            Ok(c) => ControlMsg {
                                kind: "control",
                                schema: SCHEMA,
                                stamp,
                                steer: c.steer,
                                throttle: c.throttle,
                                brake: c.brake,
                                pred_speed: Some(c.pred_speed),
                                command: c.command,
                                failsafe: false,
                                reason: Reason::None,
                                untrained: self.untrained.control,
                            },
                            Err(e) => {
                                state = HealthState::Failsafe;
                                reason = Reason::PolicyOutputInvalid;
                                text = detail(e);
                                trajectory = None;
                                self.failsafe_control(stamp, command, reason)
                            }
                        }
                    }
                },
            }
        };
        if control.failsafe {
            self.counters.failsafe_ticks += 1;
        }
        if let (Some(p), HealthState::Ok) = (self.photometric, state) {
            if p.reprojection > self.max_photometric_error {
                state = HealthState::Degraded;
                reason = Reason::PhotometricErrorHigh;
                text = detail(format_args!(
                    "photometric error {:.3} > {:.3} (static-camera baseline {:.3})",
                    p.reprojection, self.max_photometric_error, p.identity
                ));
            }
        }
        let mut health = self.health(stamp, (frame_age_ns, vehicle_age_ns), state, reason, text);
        health.photometric = self.photometric;
        TickMessages {
            control,
            trajectory,
            ego_motion,
            lane_ego_motion: None,
            health,
            policy_ran,
            lane_arrived: false,
            preprocess_ns,
            inference_ns,
        }
    }

    /// A tick that runs no network and publishes the failsafe with `reason` (the daemon while
    /// its new models load).
    pub fn hold(
        &mut self,
        tick: u64,
        now_ns: u64,
        frame: &FrameInput,
        vehicle: Option<VehicleInput>,
        reason: Reason,
        text: heapless::String<160>,
    ) -> TickMessages {
        let (stamp, frame_age_ns, vehicle_age_ns) = stamp_and_ages(tick, now_ns, frame, vehicle);
        self.counters.failsafe_ticks += 1;
        let control = self.failsafe_control(stamp, vehicle.map(|v| v.command).unwrap_or_default(), reason);
        let health = self.health(stamp, (frame_age_ns, vehicle_age_ns), HealthState::Failsafe, reason, text);
        TickMessages {
            control,
            trajectory: None,
            ego_motion: None,
            lane_ego_motion: None,
            health,
            policy_ran: false,
            lane_arrived: false,
            preprocess_ns: 0,
            inference_ns: 0,
        }
    }

    /// A health message with the counters; `ages` are the frame's and the vehicle state's, in ns.
    fn health(
        &self,
        stamp: Stamp,
        ages: (Option<u64>, Option<u64>),
        state: HealthState,
        reason: Reason,
        detail: heapless::String<160>,
    ) -> HealthMsg {
        let ms = |ns: Option<u64>| ns.map(|a| a as f32 / 1e6);
        HealthMsg {
            kind: "health",
            schema: SCHEMA,
            stamp,
            state,
            reason,
            detail,
            frame_age_ms: ms(ages.0),
            vehicle_state_age_ms: ms(ages.1),
            counters: self.counters,
            latency: None,
            photometric: None,
            models: self.models.clone(),
            untrained: self.untrained.release,
        }
    }

    pub fn ego_msg(&self, stamp: Stamp, m: &EgoMotion, lane: Option<&LaneOutput>) -> EgoMotionMsg {
        EgoMotionMsg {
            kind: "ego_motion",
            schema: SCHEMA,
            stamp,
            source: m.source,
            axisangle: m.axisangle,
            translation: m.translation,
            matrix: m.matrix,
            intrinsics: lane.and_then(|l| l.intrinsics.ok()),
            depth: lane.and_then(|l| l.depth.ok()),
            untrained: match m.source {
                MotionSource::MotionHead => self.untrained.motion_head,
                MotionSource::PoseNet => self.untrained.lane,
            },
        }
    }

    /// Take in a lane result: its photometric check, when it ran, is the perception health from
    /// the next tick on.
    pub fn lane_result(&mut self, lane: &LaneOutput) {
        if lane.photometric.is_some() {
            self.photometric = lane.photometric;
        }
    }

    /// Turn a deadline overrun into the failsafe for this tick: a late control is not trusted.
    pub fn overrun(&mut self, msgs: &mut TickMessages, lateness_ms: f32) {
        self.counters.overruns += 1;
        if !msgs.control.failsafe {
            self.counters.failsafe_ticks += 1;
        }
        msgs.control = self.failsafe_control(msgs.control.stamp, msgs.control.command, Reason::DeadlineOverrun);
        msgs.health.state = HealthState::Failsafe;
        msgs.health.reason = Reason::DeadlineOverrun;
        msgs.health.detail = detail(format_args!("tick finished {lateness_ms:.1} ms after its deadline"));
        msgs.health.counters = self.counters;
    }

    /// The last messages of a run at tick `tick`: the failsafe control and a health message
    /// saying the daemon stops.
    pub fn shutdown(&self, tick: u64, now_ns: u64) -> (ControlMsg, HealthMsg) {
        let stamp = Stamp { tick, frame_seq: None, capture_ns: None, publish_ns: now_ns };
        let control = self.failsafe_control(stamp, Command::default(), Reason::Shutdown);
        (control, self.health(stamp, (None, None), HealthState::Failsafe, Reason::Shutdown, detail("daemon stopping")))
    }
}

/// A tick's stamp, and the ages of its frame and vehicle state at `now_ns`.
fn stamp_and_ages(
    tick: u64,
    now_ns: u64,
    frame: &FrameInput,
    vehicle: Option<VehicleInput>,
) -> (Stamp, Option<u64>, Option<u64>) {
    let (frame_seq, capture_ns) = match frame {
        FrameInput::Frame { sequence, capture_ns, .. } => (Some(*sequence), Some(*capture_ns)),
        _ => (None, None),
    };
    let stamp = Stamp { tick, frame_seq, capture_ns, publish_ns: now_ns };
    let frame_age_ns = capture_ns.map(|c| now_ns.saturating_sub(c));
    let vehicle_age_ns = vehicle.map(|v| now_ns.saturating_sub(v.received_ns));
    (stamp, frame_age_ns, vehicle_age_ns)
}
