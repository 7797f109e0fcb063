//! The daemon's output messages (schema 1, JSON, `application/json`), serialised with
//! serde-json-core into a caller's fixed buffer: no allocation. Every message carries `type`, the
//! tick sequence, the source frame sequence, and capture/publish times (CLOCK_MONOTONIC ns).
//! docs/interfaces.md documents each field.

use serde::Serialize;

use crate::geometry::Intrinsics;
use crate::outputs::{Command, DepthSummary, MotionSource};

pub const SCHEMA: u32 = 1;
/// Large enough for the longest message (health with a detail string).
pub const MAX_MESSAGE_BYTES: usize = 2048;
pub type Buffer = [u8; MAX_MESSAGE_BYTES];

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "UPPERCASE")]
pub enum HealthState {
    Ok,
    Degraded,
    Failsafe,
}

/// Why the health state is what it is. `none` when OK.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Reason {
    None,
    CameraAbsent,
    CameraStale,
    FrameMalformed,
    VehicleStateAbsent,
    VehicleStateStale,
    PolicyOutputInvalid,
    InferenceError,
    DeadlineOverrun,
    TrajectoryInvalid,
    MotionInvalid,
    LaneOutputInvalid,
    PhotometricErrorHigh,
    /// New models are loading (SIGHUP): no network runs until they are ready.
    ModelsReloading,
    /// The last reload was refused (detail: why); the models named in `models` still run.
    ModelsRejected,
    Shutdown,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Stamp {
    pub tick: u64,
    /// Sequence of the camera frame the outputs come from (null without one).
    pub frame_seq: Option<u64>,
    pub capture_ns: Option<u64>,
    pub publish_ns: u64,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ControlMsg {
    #[serde(rename = "type")]
    pub kind: &'static str,
    pub schema: u32,
    #[serde(flatten)]
    pub stamp: Stamp,
    pub steer: f32,
    pub throttle: f32,
    pub brake: f32,
    pub pred_speed: Option<f32>,
    pub command: Command,
    /// true: this is the configured safe control, not the policy's.
    pub failsafe: bool,
    pub reason: Reason,
    pub untrained: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct TrajectoryMsg {
    #[serde(rename = "type")]
    pub kind: &'static str,
    pub schema: u32,
    #[serde(flatten)]
    pub stamp: Stamp,
    pub dt_s: f32,
    pub waypoints: [[f32; 2]; 6],
    pub untrained: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct EgoMotionMsg {
    #[serde(rename = "type")]
    pub kind: &'static str,
    pub schema: u32,
    #[serde(flatten)]
    pub stamp: Stamp,
    pub source: MotionSource,
    pub axisangle: [f32; 3],
    pub translation: [f32; 3],
    pub matrix: [[f32; 4]; 4],
    pub intrinsics: Option<Intrinsics>,
    pub depth: Option<DepthSummary>,
    pub untrained: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize)]
pub struct Counters {
    pub frames_received: u64,
    pub frames_superseded: u64,
    pub frame_drops: u64,
    pub malformed_frames: u64,
    pub overruns: u64,
    pub failsafe_ticks: u64,
    pub lane_runs: u64,
    pub lane_skipped: u64,
    /// vehicle_state messages refused (unparsable, unknown fields, non-finite speed).
    pub vehicle_state_malformed: u64,
    /// Output messages the transport refused to send (counted up to the previous health message).
    pub publish_failures: u64,
}

#[derive(Clone, Copy, Debug, PartialEq, Default, Serialize)]
pub struct Latency {
    pub preprocess_ms: f32,
    pub inference_ms: f32,
    pub tick_ms: f32,
    pub lateness_ms: f32,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct HealthMsg {
    #[serde(rename = "type")]
    pub kind: &'static str,
    pub schema: u32,
    #[serde(flatten)]
    pub stamp: Stamp,
    pub state: HealthState,
    pub reason: Reason,
    pub detail: heapless::String<160>,
    pub frame_age_ms: Option<f32>,
    pub vehicle_state_age_ms: Option<f32>,
    pub counters: Counters,
    /// null in replay (logical time).
    pub latency: Option<Latency>,
    /// The last photometric check of the lane's geometry (null before the first).
    pub photometric: Option<crate::photometric::PhotometricReport>,
    /// The release that produced this tick's outputs: the first 16 hex digits of its manifest's
    /// sha256 (the name `ppgeo models list` shows).
    pub models: ReleaseId,
    pub untrained: bool,
}

pub type ReleaseId = heapless::String<16>;

/// The JSON name of a unit enum value (`"camera_stale"` for Reason::CameraStale), without
/// allocating: for the service manager's STATUS line.
pub fn json_name<'b, T: Serialize>(value: &T, buf: &'b mut [u8; 32]) -> &'b str {
    let n = serde_json_core::to_slice(value, buf).unwrap_or(0);
    std::str::from_utf8(&buf[..n]).unwrap_or("").trim_matches('"')
}

/// Serialise `msg` into `buf`; returns the JSON bytes.
pub fn encode<'b, T: Serialize>(msg: &T, buf: &'b mut Buffer) -> &'b [u8] {
    let n = serde_json_core::to_slice(msg, buf).expect("message fits MAX_MESSAGE_BYTES");
    &buf[..n]
}

/// `detail` text, truncated to fit.
pub fn detail(text: impl core::fmt::Display) -> heapless::String<160> {
    use core::fmt::Write;
    let mut s = heapless::String::new();
    let mut w = Truncating(&mut s);
    let _ = write!(w, "{text}");
    s
}

struct Truncating<'a>(&'a mut heapless::String<160>);

impl core::fmt::Write for Truncating<'_> {
    fn write_str(&mut self, s: &str) -> core::fmt::Result {
        for c in s.chars() {
            if self.0.push(c).is_err() {
                break;
            }
        }
        Ok(())
    }
}

/// Vehicle state in (`<prefix>/vehicle_state`), from the vehicle interface.
#[derive(Clone, Copy, Debug, PartialEq, serde::Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleStateMsg {
    pub speed_mps: f32,
    pub command: Command,
    #[serde(default)]
    pub timestamp_ns: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_json_is_flat_and_parses() {
        let m = ControlMsg {
            kind: "control",
            schema: SCHEMA,
            stamp: Stamp { tick: 3, frame_seq: Some(7), capture_ns: Some(100), publish_ns: 200 },
            steer: -0.25,
            throttle: 0.5,
            brake: 0.0,
            pred_speed: None,
            command: Command::LaneFollow,
            failsafe: false,
            reason: Reason::None,
            untrained: true,
        };
        let mut buf = [0u8; MAX_MESSAGE_BYTES];
        let bytes = encode(&m, &mut buf);
        let v: serde_json::Value = serde_json::from_slice(bytes).unwrap();
        assert_eq!(v["type"], "control");
        assert_eq!(v["tick"], 3);
        assert_eq!(v["frame_seq"], 7);
        assert_eq!(v["steer"], -0.25);
        assert_eq!(v["pred_speed"], serde_json::Value::Null);
        assert_eq!(v["command"], "LANE_FOLLOW");
        assert_eq!(v["reason"], "none");
    }

    #[test]
    fn detail_truncates() {
        let d = detail("x".repeat(500));
        assert_eq!(d.len(), 160);
    }

    #[test]
    fn vehicle_state_parses_and_rejects_unknown() {
        let v: VehicleStateMsg = serde_json::from_str(r#"{"speed_mps": 4.5, "command": "LEFT"}"#).unwrap();
        assert_eq!((v.speed_mps, v.command), (4.5, Command::Left));
        assert!(serde_json::from_str::<VehicleStateMsg>(r#"{"speed": 1, "command": "LEFT"}"#).is_err());
    }
}
