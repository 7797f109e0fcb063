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

pub fn open_session(c: &ZenohConfig) -> Result<Session, String> {
    let mut cfg = if c.config_file.is_empty() {
        zenoh::Config::default()
    } else {
        zenoh::Config::from_file(&c.config_file).map_err(|e| format!("zenoh.config_file {}: {e}", c.config_file))?
    };
    let json = |v: &Vec<String>| serde_json::to_string(v).expect("strings serialise");
    let set = |cfg: &mut zenoh::Config, k: &str, v: String| {
        cfg.insert_json5(k, &v).map_err(|e| format!("zenoh config {k} = {v}: {e}"))
    };
    set(&mut cfg, "mode", format!("{:?}", c.mode))?;
    set(&mut cfg, "listen/endpoints", json(&c.listen))?;
    set(&mut cfg, "connect/endpoints", json(&c.connect))?;
    // Loopback/explicit endpoints only: no multicast discovery on the vehicle network.
    set(&mut cfg, "scouting/multicast/enabled", "false".into())?;
    zenoh::open(cfg).wait().map_err(|e| format!("cannot open zenoh session: {e}"))
}

/// A session for tools (camera source, listener): connects to the daemon's endpoints, listens on none.
pub fn open_peer_of(c: &ZenohConfig) -> Result<Session, String> {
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
    pub fn declare(session: &Session, prefix: &str) -> Result<Self, String> {
        let p = |topic: &str, priority: Priority| {
            session.declare_publisher(format!("{prefix}/{topic}"))
                .congestion_control(CongestionControl::Drop)
                .priority(priority)
                .encoding(Encoding::APPLICATION_JSON)
                .express(true)
                .wait()
                .map_err(|e| format!("cannot declare {prefix}/{topic}: {e}"))
        };
        Ok(Outputs {
            control: p("control", Priority::RealTime)?,
            trajectory: p("trajectory", Priority::InteractiveHigh)?,
            ego_motion: p("ego_motion", Priority::DataHigh)?,
            health: p("health", Priority::DataHigh)?,
        })
    }
}

/// Publish without letting a transport error stop the loop (it is counted by the caller).
pub fn put(publisher: &zenoh::pubsub::Publisher<'static>, bytes: &[u8]) -> bool {
    publisher.put(bytes).wait().is_ok()
}

/// Latest vehicle state, written by zenoh's callback thread, read by the loop.
#[derive(Default)]
pub struct VehicleState {
    pub latest: Option<VehicleInput>,
    pub malformed: u64,
}

pub fn subscribe_vehicle_state(session: &Session, prefix: &str) -> Result<(Arc<Mutex<VehicleState>>, zenoh::pubsub::Subscriber<()>), String> {
    let state = Arc::new(Mutex::new(VehicleState::default()));
    let s = state.clone();
    let sub = session.declare_subscriber(format!("{prefix}/vehicle_state"))
        .callback(move |sample| {
            let parsed = serde_json::from_slice::<VehicleStateMsg>(&sample.payload().to_bytes());
            let mut st = s.lock().unwrap_or_else(|p| p.into_inner());
            match parsed {
                Ok(m) if m.speed_mps.is_finite() => {
                    st.latest = Some(VehicleInput { speed_mps: m.speed_mps, command: m.command, received_ns: monotonic_ns() })
                }
                _ => st.malformed += 1,
            }
        })
        .wait()
        .map_err(|e| format!("cannot subscribe to {prefix}/vehicle_state: {e}"))?;
    Ok((state, sub))
}
