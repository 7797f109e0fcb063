//! A tick's messages as standard ROS 2 messages, CDR-serialised into fixed buffers (filling a
//! message is separate from sending it, as the JSON encoder is). docs/ros2.md gives each field's
//! source.

use super::cdr::{ReadError, Reader, Writer};
use crate::config::Ros2Config;
use crate::messages::{json_name, ControlMsg, EgoMotionMsg, HealthMsg, HealthState, TrajectoryMsg};

/// A ROS message fits this (the largest, a DiagnosticArray with its key/values, is under 1 KiB).
pub const MAX_CDR_BYTES: usize = 2048;
pub type CdrBuffer = [u8; MAX_CDR_BYTES];

/// ROS time (CLOCK_REALTIME) of a CLOCK_MONOTONIC stamp: `realtime_offset_ns` is realtime minus
/// monotonic, sampled at publication.
pub fn ros_time_ns(monotonic_ns: u64, realtime_offset_ns: i64) -> i64 {
    monotonic_ns as i64 + realtime_offset_ns
}

fn time(w: &mut Writer, ns: i64) {
    w.i32(ns.div_euclid(1_000_000_000) as i32);
    w.u32(ns.rem_euclid(1_000_000_000) as u32);
}

fn header(w: &mut Writer, stamp_ns: i64, frame_id: &str) {
    time(w, stamp_ns);
    w.string(frame_id);
}

/// ackermann_msgs/msg/AckermannDriveStamped. speed: the policy's predicted speed (0 for the
/// failsafe: stop); acceleration, jerk and steering velocity 0 (the message's "as fast as
/// possible").
pub fn ackermann<'b>(buf: &'b mut CdrBuffer, c: &ControlMsg, stamp_ns: i64, cfg: &Ros2Config) -> Option<&'b [u8]> {
    let mut w = Writer::new(buf);
    header(&mut w, stamp_ns, &cfg.frame_id);
    w.f32(steering_angle(c, cfg));
    w.f32(0.0);
    w.f32(target_speed(c));
    w.f32(0.0);
    w.f32(0.0);
    w.finish()
}

/// The steering angle both control messages ask for: steer > 0 turns right, ROS angles are
/// counter-clockwise (REP-103).
fn steering_angle(c: &ControlMsg, cfg: &Ros2Config) -> f32 {
    -c.steer * cfg.max_steering_angle_rad
}

/// The speed both control messages ask for: the policy's predicted speed, 0 for the failsafe.
fn target_speed(c: &ControlMsg) -> f32 {
    if c.failsafe {
        0.0
    } else {
        c.pred_speed.unwrap_or(0.0)
    }
}

/// autoware_control_msgs/msg/Control: lateral.steering_tire_angle as AckermannDrive's
/// steering_angle, longitudinal.velocity the same target speed; no rate, acceleration or jerk is
/// defined (their is_defined flags are false).
pub fn autoware_control<'b>(
    buf: &'b mut CdrBuffer,
    c: &ControlMsg,
    stamp_ns: i64,
    cfg: &Ros2Config,
) -> Option<&'b [u8]> {
    let mut w = Writer::new(buf);
    // Control's stamp and control_time, then Lateral's.
    for _ in 0..4 {
        time(&mut w, stamp_ns);
    }
    w.f32(steering_angle(c, cfg));
    w.f32(0.0);
    w.bool(false);
    time(&mut w, stamp_ns);
    time(&mut w, stamp_ns);
    w.f32(target_speed(c));
    w.f32(0.0);
    w.f32(0.0);
    w.bool(false);
    w.bool(false);
    w.finish()
}

/// The speed of an autoware_vehicle_msgs/msg/VelocityReport (its longitudinal_velocity).
pub fn velocity_report_speed(cdr: &[u8]) -> Result<f32, ReadError> {
    let mut r = Reader::new(cdr)?;
    r.i32()?; // header.stamp
    r.u32()?;
    r.string()?; // header.frame_id
    let speed = r.f32()?;
    r.f32()?; // lateral_velocity
    r.f32()?; // heading_rate
    Ok(speed)
}

/// The text of a std_msgs/msg/String.
pub fn string_data(cdr: &[u8]) -> Result<&str, ReadError> {
    Reader::new(cdr)?.string()
}

/// nav_msgs/msg/Path: the 6 waypoints as poses in the ego frame (x forward, y left, z 0, identity
/// orientation), each stamped with its own time (stamp + (i + 1) * dt).
pub fn path<'b>(buf: &'b mut CdrBuffer, t: &TrajectoryMsg, stamp_ns: i64, cfg: &Ros2Config) -> Option<&'b [u8]> {
    let mut w = Writer::new(buf);
    header(&mut w, stamp_ns, &cfg.frame_id);
    w.len(t.waypoints.len());
    for (i, p) in t.waypoints.iter().enumerate() {
        header(&mut w, stamp_ns + ((i as f64 + 1.0) * t.dt_s as f64 * 1e9) as i64, &cfg.frame_id);
        for v in [p[0] as f64, p[1] as f64, 0.0, 0.0, 0.0, 0.0, 1.0] {
            w.f64(v);
        }
    }
    w.finish()
}

/// geometry_msgs/msg/TwistStamped: the ego-motion over `motion_interval_s` as velocities
/// (translation / interval, axis-angle / interval), in the camera frame the networks use.
pub fn twist<'b>(buf: &'b mut CdrBuffer, e: &EgoMotionMsg, stamp_ns: i64, cfg: &Ros2Config) -> Option<&'b [u8]> {
    let mut w = Writer::new(buf);
    header(&mut w, stamp_ns, &cfg.frame_id);
    let dt = cfg.motion_interval_s as f64;
    for v in e.translation.iter().chain(&e.axisangle) {
        w.f64(*v as f64 / dt);
    }
    w.finish()
}

/// diagnostic_msgs/msg/DiagnosticArray with one status: level OK / WARN (DEGRADED) / ERROR
/// (FAILSAFE), message the reason, hardware_id the models release, key/values the health figures.
pub fn diagnostics<'b>(buf: &'b mut CdrBuffer, h: &HealthMsg, stamp_ns: i64, cfg: &Ros2Config) -> Option<&'b [u8]> {
    let mut w = Writer::new(buf);
    header(&mut w, stamp_ns, &cfg.frame_id);
    w.len(1);
    w.u8(match h.state {
        HealthState::Ok => 0,
        HealthState::Degraded => 1,
        HealthState::Failsafe => 2,
    });
    w.string(&cfg.node_name);
    let (mut a, mut b) = ([0; 32], [0; 32]);
    w.string(json_name(&h.reason, &mut a));
    w.string(&h.models);
    let opt = |v: Option<f32>| Opt(v);
    let c = &h.counters;
    let l = h.latency.unwrap_or_default();
    let values: [(&str, &dyn core::fmt::Display); 12] = [
        ("state", &json_name(&h.state, &mut b)),
        ("detail", &h.detail),
        ("frame_age_ms", &opt(h.frame_age_ms)),
        ("vehicle_state_age_ms", &opt(h.vehicle_state_age_ms)),
        ("frame_drops", &c.frame_drops),
        ("overruns", &c.overruns),
        ("failsafe_ticks", &c.failsafe_ticks),
        ("publish_failures", &c.publish_failures),
        ("tick_ms", &l.tick_ms),
        ("inference_ms", &l.inference_ms),
        ("lateness_ms", &l.lateness_ms),
        ("tick", &h.stamp.tick),
    ];
    w.len(values.len());
    for (k, v) in values {
        w.string(k);
        w.string_fmt(format_args!("{v}"));
    }
    w.finish()
}

/// A value or the empty string.
struct Opt(Option<f32>);

impl core::fmt::Display for Opt {
    fn fmt(&self, f: &mut core::fmt::Formatter) -> core::fmt::Result {
        match self.0 {
            Some(v) => write!(f, "{v}"),
            None => Ok(()),
        }
    }
}
