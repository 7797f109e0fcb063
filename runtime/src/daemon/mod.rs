//! What runs on the vehicle around the policy.
//! - [`config`]: TOML config, embedded default, validation naming the field
//! - [`camera`]: the camera frame layout and its validation; [`shm`]: its iceoryx2 subscriber and
//!   publisher
//! - [`bus`]: zenoh session, output publishers (congestion control Drop), vehicle state in
//! - [`messages`]: output JSON messages, serialised into fixed buffers
//! - [`live`]: the fixed-rate loop: clock, camera, vehicle state, publishing; [`reload`]: its
//!   models, loaded at start and swapped in or refused on SIGHUP
//! - [`record`]: camera recordings and the daemon's tick logs
//! - [`replay`]: a tick log or camera frames through the tick driver, as JSON lines
//! - [`clock`]: CLOCK_MONOTONIC, absolute-deadline sleep, real-time set-up
//! - [`signal`]: SIGINT/SIGTERM as a stop request, SIGHUP as a reload; [`logging`]: the tools' log
//!   on stderr (text or JSON lines, journald priorities)
//! - [`notify`]: the systemd notify protocol (READY, STATUS, WATCHDOG)
//! - [`release`]: the models store on the vehicle: install, swap, roll back
//! - [`error`]: the daemon's errors; [`stats`]: latency summaries for the tools
//!
//! The transports (iceoryx2, zenoh: `shm`, `bus`, `live`) come with the `transport` feature (on by
//! default); without it the crate still reads recordings, replays and validates frames.

#[cfg(feature = "transport")]
pub mod bus;
pub mod camera;
pub mod clock;
pub mod config;
pub mod error;
#[cfg(feature = "transport")]
pub mod live;
pub mod logging;
pub mod messages;
pub mod notify;
pub mod record;
pub mod release;
#[cfg(feature = "transport")]
pub mod reload;
pub mod replay;
#[cfg(feature = "transport")]
pub mod shm;
pub mod signal;
pub mod stats;

pub use error::DaemonError;
#[cfg(feature = "transport")]
pub use live::{run, RunOptions};
pub use signal::{install_reload_handler, install_signal_handlers, stop_requested, take_reload_request};
