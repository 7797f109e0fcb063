//! The zenoh side: session from config, output publishers (congestion control Drop, so a slow
//! subscriber never stalls the loop), and the vehicle-state subscriber.

use std::sync::{Arc, Mutex};

use zenoh::bytes::Encoding;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::{Session, Wait};

use crate::clock::monotonic_ns;
use crate::config::ZenohConfig;
use crate::engine::VehicleInput;
use crate::messages::VehicleStateMsg;

/// Why the zenoh side failed, with what to check.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("zenoh.config_file {path}: {reason} (see config/zenoh/ for examples)")]
    ConfigFile { path: String, reason: String },
    #[error("zenoh setting {key} = {value}: {reason} (check the [zenoh] section)")]
    Setting { key: String, value: String, reason: String },
    #[error(
        "cannot open the zenoh session (listen {listen:?}, connect {connect:?}): {reason} (is another daemon \
             already listening on that port? change zenoh.listen, or stop it)"
    )]
    Open { listen: Vec<String>, connect: Vec<String>, reason: String },
    #[error("cannot declare {what} on {key}: {reason}")]
    Declare { what: &'static str, key: String, reason: String },
}

/// Batches a priority's transmit queue holds on each link. A tick publishes its samples back to
/// back, each express (a batch of its own): on RealTime the JSON control and both ROS 2 controls,
/// on DataHigh four. With zenoh's default of 2 and its 1 ms wait before dropping, the third is lost
/// whenever the transmit task is not scheduled within that millisecond (a loaded 2-core machine).
/// 8 holds two ticks' worth; a subscriber that is truly slow still only costs drops, never a wait.
const TICK_BURST_QUEUE: u64 = 8;
const TICK_BURST_PRIORITIES: [&str; 3] = ["real_time", "interactive_high", "data_high"];
const QUEUE_SIZE: &str = "transport/link/tx/queue/size";

/// A priority's queue size in `cfg` (zenoh's default when the config file leaves it out).
fn queue_size(cfg: &zenoh::Config, priority: &str) -> u64 {
    cfg.get_json(&format!("{QUEUE_SIZE}/{priority}")).ok().and_then(|v| v.parse().ok()).unwrap_or(0)
}

pub fn open_session(c: &ZenohConfig) -> Result<Session, BusError> {
    zenoh::open(session_config(c)?).wait().map_err(|e| BusError::Open {
        listen: c.listen.clone(),
        connect: c.connect.clone(),
        reason: e.to_string(),
    })
}

/// The config file (or zenoh's defaults) with the `[zenoh]` keys on top.
fn session_config(c: &ZenohConfig) -> Result<zenoh::Config, BusError> {
    let mut cfg = if c.config_file.is_empty() {
        zenoh::Config::default()
    } else {
        zenoh::Config::from_file(&c.config_file)
            .map_err(|e| BusError::ConfigFile { path: c.config_file.clone(), reason: e.to_string() })?
    };
    let json = |v: &Vec<String>| serde_json::to_string(v).expect("strings serialise");
    let set = |cfg: &mut zenoh::Config, k: &str, v: String| {
        cfg.insert_json5(k, &v).map_err(|e| BusError::Setting {
            key: k.into(),
            value: v.clone(),
            reason: e.to_string(),
        })
    };
    set(&mut cfg, "mode", format!("{:?}", c.mode))?;
    set(&mut cfg, "listen/endpoints", json(&c.listen))?;
    set(&mut cfg, "connect/endpoints", json(&c.connect))?;
    // Loopback/explicit endpoints only: no multicast discovery on the vehicle network.
    set(&mut cfg, "scouting/multicast/enabled", "false".into())?;
    for key in TICK_BURST_PRIORITIES {
        let size = queue_size(&cfg, key).max(TICK_BURST_QUEUE);
        set(&mut cfg, &format!("{QUEUE_SIZE}/{key}"), size.to_string())?;
    }
    Ok(cfg)
}

/// A session for tools (camera source, listener): connects to the daemon's endpoints, listens on none.
pub fn open_peer_of(c: &ZenohConfig) -> Result<Session, BusError> {
    let mut peer = c.clone();
    peer.connect = c.listen.iter().chain(&c.connect).cloned().collect();
    peer.listen = vec![];
    open_session(&peer)
}

pub struct Outputs {
    pub control: zenoh::pubsub::Publisher<'static>,
    pub trajectory: zenoh::pubsub::Publisher<'static>,
    pub ego_motion: zenoh::pubsub::Publisher<'static>,
    pub health: zenoh::pubsub::Publisher<'static>,
}

impl Outputs {
    pub fn declare(session: &Session, prefix: &str) -> Result<Self, BusError> {
        let p = |topic: &str, priority: Priority| {
            let key = format!("{prefix}/{topic}");
            session
                .declare_publisher(key.clone())
                .congestion_control(CongestionControl::Drop)
                .priority(priority)
                .encoding(Encoding::APPLICATION_JSON)
                .express(true)
                .wait()
                .map_err(|e| BusError::Declare { what: "a publisher", key, reason: e.to_string() })
        };
        Ok(Outputs {
            control: p("control", Priority::RealTime)?,
            trajectory: p("trajectory", Priority::InteractiveHigh)?,
            ego_motion: p("ego_motion", Priority::DataHigh)?,
            health: p("health", Priority::DataHigh)?,
        })
    }
}

/// Publish without letting a transport error stop the loop: false when it failed, for the
/// caller to count (health's `publish_failures`).
#[must_use]
pub fn put(publisher: &zenoh::pubsub::Publisher<'static>, bytes: &[u8]) -> bool {
    publisher.put(bytes).wait().is_ok()
}

/// Latest vehicle state, written by zenoh's callback thread, read by the loop.
#[derive(Default)]
pub struct VehicleState {
    pub latest: Option<VehicleInput>,
    /// Messages refused (unparsable, unknown fields, non-finite speed): health's
    /// `vehicle_state_malformed`.
    pub malformed: u64,
}

pub fn subscribe_vehicle_state(
    session: &Session,
    prefix: &str,
) -> Result<(Arc<Mutex<VehicleState>>, zenoh::pubsub::Subscriber<()>), BusError> {
    let state = Arc::new(Mutex::new(VehicleState::default()));
    let s = state.clone();
    let key = format!("{prefix}/vehicle_state");
    let sub = session
        .declare_subscriber(key.clone())
        .callback(move |sample| {
            let parsed = serde_json::from_slice::<VehicleStateMsg>(&sample.payload().to_bytes());
            let mut st = s.lock().unwrap_or_else(|p| p.into_inner());
            match parsed {
                Ok(m) if m.speed_mps.is_finite() => {
                    st.latest =
                        Some(VehicleInput { speed_mps: m.speed_mps, command: m.command, received_ns: monotonic_ns() })
                }
                _ => st.malformed += 1,
            }
        })
        .wait()
        .map_err(|e| BusError::Declare { what: "the vehicle_state subscriber", key, reason: e.to_string() })?;
    Ok((state, sub))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sizes(c: &ZenohConfig) -> Vec<u64> {
        let cfg = session_config(c).unwrap();
        TICK_BURST_PRIORITIES.iter().map(|p| queue_size(&cfg, p)).collect()
    }

    #[test]
    fn a_ticks_burst_fits_the_transmit_queues() {
        assert_eq!(sizes(&crate::config::Config::embedded_default().zenoh), vec![TICK_BURST_QUEUE; 3]);
        let dir = std::env::temp_dir().join(format!("ppgeo-bus-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("zenoh.json5");
        // A file's smaller size is raised, a larger one kept.
        std::fs::write(&file, "{transport: {link: {tx: {queue: {size: {real_time: 1, data_high: 12}}}}}}").unwrap();
        let c = ZenohConfig {
            config_file: file.to_string_lossy().into(),
            ..crate::config::Config::embedded_default().zenoh
        };
        assert_eq!(sizes(&c), vec![TICK_BURST_QUEUE, TICK_BURST_QUEUE, 12]);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
