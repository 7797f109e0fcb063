//! The ROS 2 side of the daemon's zenoh session: one node token; per output a publisher on its
//! rmw_zenoh data key with its liveliness token, each sample carrying the attachment rmw_zenoh
//! subscribers require; and subscriptions for the vehicle's speed and navigation command.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use zenoh::liveliness::LivelinessToken;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::{Session, Wait};

use super::graph::{self, NodeNames};
use super::messages::{self, CdrBuffer};
use super::typehash;
use crate::bus::{BusError, VehicleState};
use crate::clock::{monotonic_ns, realtime_offset_ns};
use crate::config::Ros2Config;
use crate::engine::TickMessages;
use crate::engine::VehicleInput;
use crate::messages::{ControlMsg, EgoMotionMsg, HealthMsg, TrajectoryMsg};
use crate::outputs::Command;

/// One ROS 2 publisher: its topic and type, and the state of its attachments.
pub struct Endpoint {
    pub topic: String,
    pub type_name: &'static str,
    pub key: String,
    publisher: zenoh::pubsub::Publisher<'static>,
    gid: [u8; 16],
    sequence: i64,
    _token: LivelinessToken,
}

impl Endpoint {
    fn put(&mut self, cdr: Option<&[u8]>, source_timestamp_ns: i64) -> bool {
        let Some(bytes) = cdr else { return false };
        self.sequence += 1;
        let attachment = graph::attachment(self.sequence, source_timestamp_ns, &self.gid);
        self.publisher.put(bytes).attachment(&attachment[..]).wait().is_ok()
    }
}

pub struct Ros2Outputs {
    pub control: Endpoint,
    pub autoware_control: Endpoint,
    pub trajectory: Endpoint,
    pub ego_motion: Endpoint,
    pub health: Endpoint,
    /// frame_id, node name, steering and motion scales for the messages.
    config: Ros2Config,
    _node: LivelinessToken,
}

/// A topic's names on the wire: fully qualified, its DDS type name, type hash and data key.
struct Wire {
    topic: String,
    dds: String,
    hash: String,
    key: String,
}

fn wire(c: &Ros2Config, topic: &str, type_name: &str, what: &'static str) -> Result<Wire, BusError> {
    let topic = graph::qualified(&c.namespace, topic);
    let bad = |reason: String| BusError::Declare { what, key: topic.clone(), reason };
    let dds = graph::dds_type_name(type_name).map_err(bad)?;
    let hash = typehash::rihs01(type_name).map_err(bad)?;
    let key = graph::data_key(c.domain_id, &topic, &dds, &hash);
    Ok(Wire { topic, dds, hash, key })
}

fn declare_token(session: &Session, key: String) -> Result<LivelinessToken, BusError> {
    session.liveliness().declare_token(key.clone()).wait().map_err(|e| BusError::Declare {
        what: "a ROS 2 liveliness token",
        key,
        reason: e.to_string(),
    })
}

fn node_names<'a>(zid: &'a str, c: &'a Ros2Config) -> NodeNames<'a> {
    NodeNames { domain: c.domain_id, zid, node_id: 0, namespace: &c.namespace, node: &c.node_name }
}

pub const CONTROL_TYPE: &str = "ackermann_msgs/msg/AckermannDriveStamped";
pub const AUTOWARE_CONTROL_TYPE: &str = "autoware_control_msgs/msg/Control";
pub const TRAJECTORY_TYPE: &str = "nav_msgs/msg/Path";
pub const EGO_MOTION_TYPE: &str = "geometry_msgs/msg/TwistStamped";
pub const HEALTH_TYPE: &str = "diagnostic_msgs/msg/DiagnosticArray";
/// Keep-last depth in the publishers' QoS.
const DEPTH: u32 = 10;

impl Ros2Outputs {
    pub fn declare(session: &Session, c: &Ros2Config) -> Result<Self, BusError> {
        let zid = session.zid().to_string();
        let names = node_names(&zid, c);
        let node = declare_token(session, names.node_token())?;
        let mut entity = 0;
        let mut endpoint = |topic: &str, type_name: &'static str, priority: Priority| -> Result<Endpoint, BusError> {
            entity += 1;
            let Wire { topic, dds, hash, key } = wire(c, topic, type_name, "a ROS 2 publisher")?;
            let liveliness = names.endpoint_token("MP", entity, &topic, &dds, &hash, &graph::qos_keep_last(DEPTH));
            let publisher = session
                .declare_publisher(key.clone())
                .congestion_control(CongestionControl::Drop)
                .priority(priority)
                .express(true)
                .wait()
                .map_err(|e| BusError::Declare {
                    what: "a ROS 2 publisher",
                    key: key.clone(),
                    reason: e.to_string(),
                })?;
            Ok(Endpoint {
                gid: graph::gid(&liveliness),
                _token: declare_token(session, liveliness)?,
                topic,
                type_name,
                key,
                publisher,
                sequence: 0,
            })
        };
        Ok(Ros2Outputs {
            control: endpoint(&c.control_topic, CONTROL_TYPE, Priority::RealTime)?,
            autoware_control: endpoint(&c.autoware_control_topic, AUTOWARE_CONTROL_TYPE, Priority::RealTime)?,
            trajectory: endpoint(&c.trajectory_topic, TRAJECTORY_TYPE, Priority::InteractiveHigh)?,
            ego_motion: endpoint(&c.ego_motion_topic, EGO_MOTION_TYPE, Priority::DataHigh)?,
            health: endpoint(&c.health_topic, HEALTH_TYPE, Priority::DataHigh)?,
            config: c.clone(),
            _node: node,
        })
    }

    pub fn endpoints(&self) -> [&Endpoint; 5] {
        [&self.control, &self.autoware_control, &self.trajectory, &self.ego_motion, &self.health]
    }

    /// Publish a tick's ROS 2 twins (after the JSON ones, with the same stamps): the number of
    /// messages that could not be sent. The motion head's ego-motion goes out, the lane's PoseNet
    /// estimate does not (the message has no field to tell them apart).
    pub fn publish(&mut self, msgs: &TickMessages, buf: &mut CdrBuffer) -> u64 {
        self.publish_parts(&msgs.control, msgs.trajectory.as_ref(), msgs.ego_motion.as_ref(), &msgs.health, buf)
    }

    /// The daemon's last control and health (the shutdown failsafe).
    pub fn publish_shutdown(&mut self, control: &ControlMsg, health: &HealthMsg, buf: &mut CdrBuffer) -> u64 {
        self.publish_parts(control, None, None, health, buf)
    }

    fn publish_parts(
        &mut self,
        control: &ControlMsg,
        trajectory: Option<&TrajectoryMsg>,
        ego_motion: Option<&EgoMotionMsg>,
        health: &HealthMsg,
        buf: &mut CdrBuffer,
    ) -> u64 {
        let offset = realtime_offset_ns();
        let now = monotonic_ns();
        let ros = |stamp: &crate::messages::Stamp| {
            messages::ros_time_ns(stamp.capture_ns.unwrap_or(stamp.publish_ns), offset)
        };
        let source = messages::ros_time_ns(now, offset);
        let f = &self.config;
        let mut failed = 0;
        failed += !self.control.put(messages::ackermann(buf, control, ros(&control.stamp), f), source) as u64;
        failed +=
            !self.autoware_control.put(messages::autoware_control(buf, control, ros(&control.stamp), f), source) as u64;
        if let Some(t) = trajectory {
            failed += !self.trajectory.put(messages::path(buf, t, ros(&t.stamp), f), source) as u64;
        }
        if let Some(e) = ego_motion {
            failed += !self.ego_motion.put(messages::twist(buf, e, ros(&e.stamp), f), source) as u64;
        }
        failed += !self.health.put(messages::diagnostics(buf, health, ros(&health.stamp), f), source) as u64;
        failed
    }
}

/// The ROS 2 vehicle-state inputs: their subscriptions and liveliness tokens.
pub struct Ros2Inputs {
    pub velocity_key: String,
    pub command_key: String,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    _tokens: Vec<LivelinessToken>,
}

pub const VELOCITY_TYPE: &str = "autoware_vehicle_msgs/msg/VelocityReport";
pub const COMMAND_TYPE: &str = "std_msgs/msg/String";

/// Why a ROS 2 input sample was refused.
fn check_sample(sample: &zenoh::sample::Sample, key: &str) -> Result<Vec<u8>, String> {
    if sample.key_expr().as_str() != key {
        return Err(format!("{}: another type or type hash than {key}", sample.key_expr()));
    }
    let attachment = sample.attachment().map(|a| a.to_bytes().into_owned());
    if attachment.as_deref().and_then(graph::parse_attachment).is_none() {
        return Err(format!("{key}: no rmw_zenoh attachment (33 bytes)"));
    }
    Ok(sample.payload().to_bytes().into_owned())
}

/// Count a refused input sample (and log the first one).
fn refuse(state: &Mutex<VehicleState>, why: String, warned: &AtomicBool) {
    if !warned.swap(true, Ordering::Relaxed) {
        log::warn!("ROS 2 input refused: {why} (counted in vehicle_state_malformed; further refusals are not logged)");
    }
    state.lock().unwrap_or_else(|p| p.into_inner()).malformed += 1;
}

/// Subscribe to the vehicle's ROS 2 speed and navigation command; both feed `state` as the JSON
/// vehicle_state does. Everything under each topic is received, so that a sample of another type
/// hash is counted as malformed instead of silently missed.
pub fn subscribe_vehicle_state(
    session: &Session,
    c: &Ros2Config,
    state: Arc<Mutex<VehicleState>>,
) -> Result<Ros2Inputs, BusError> {
    let zid = session.zid().to_string();
    let names = node_names(&zid, c);
    let command = Arc::new(Mutex::new(Command::LaneFollow));
    let warned = Arc::new(AtomicBool::new(false));
    let mut tokens = vec![];
    let mut subscribers = vec![];
    let mut keys = vec![];
    for (entity, (topic, type_name)) in
        [(&c.velocity_topic, VELOCITY_TYPE), (&c.command_topic, COMMAND_TYPE)].into_iter().enumerate()
    {
        let Wire { topic, dds, hash, key } = wire(c, topic, type_name, "a ROS 2 subscription")?;
        let token = names.endpoint_token("MS", 100 + entity as u64, &topic, &dds, &hash, &graph::qos_keep_last(DEPTH));
        tokens.push(declare_token(session, token)?);
        let (state, command, warned, expected) = (state.clone(), command.clone(), warned.clone(), key.clone());
        let is_velocity = type_name == VELOCITY_TYPE;
        let all = format!("{}/{}/**", c.domain_id, topic.trim_matches('/'));
        let sub = session
            .declare_subscriber(all.clone())
            .callback(move |sample| {
                let cdr = match check_sample(&sample, &expected) {
                    Ok(b) => b,
                    Err(why) => return refuse(&state, why, &warned),
                };
                if is_velocity {
                    match messages::velocity_report_speed(&cdr) {
                        Ok(speed) if speed.is_finite() => {
                            let command = *command.lock().unwrap_or_else(|p| p.into_inner());
                            state.lock().unwrap_or_else(|p| p.into_inner()).latest =
                                Some(VehicleInput { speed_mps: speed, command, received_ns: monotonic_ns() });
                        }
                        Ok(speed) => refuse(&state, format!("{expected}: speed {speed}"), &warned),
                        Err(e) => refuse(&state, format!("{expected}: {e}"), &warned),
                    }
                } else {
                    match messages::string_data(&cdr).map(Command::from_name) {
                        Ok(Some(cmd)) => *command.lock().unwrap_or_else(|p| p.into_inner()) = cmd,
                        Ok(None) => {
                            refuse(&state, format!("{expected}: not LEFT, RIGHT, STRAIGHT or LANE_FOLLOW"), &warned)
                        }
                        Err(e) => refuse(&state, format!("{expected}: {e}"), &warned),
                    }
                }
            })
            .wait()
            .map_err(|e| BusError::Declare { what: "a ROS 2 subscription", key: all, reason: e.to_string() })?;
        subscribers.push(sub);
        keys.push(key);
    }
    let command_key = keys.pop().expect("two keys");
    let velocity_key = keys.pop().expect("two keys");
    Ok(Ros2Inputs { velocity_key, command_key, _subscribers: subscribers, _tokens: tokens })
}
