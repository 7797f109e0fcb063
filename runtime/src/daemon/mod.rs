//! What runs on the vehicle around the policy.
//! - [`config`]: TOML config, embedded default, validation naming the field
//! - [`camera`]: the iceoryx2 frame layout, zero-copy subscriber, publisher
//! - [`bus`]: zenoh session, output publishers (congestion control Drop), vehicle state in
//! - [`messages`]: output JSON messages, serialised into fixed buffers
//! - [`live`]: the fixed-rate loop: clock, camera, vehicle state, publishing
//! - [`record`]: camera recordings and the daemon's tick logs
//! - [`replay`]: a tick log or camera frames through the tick driver, as JSON lines
//! - [`clock`]: CLOCK_MONOTONIC, absolute-deadline sleep, real-time set-up
//! - [`signal`]: SIGINT/SIGTERM as a stop request
//! - [`error`]: the daemon's errors

pub mod bus;
pub mod camera;
pub mod clock;
pub mod config;
pub mod error;
pub mod live;
pub mod messages;
pub mod record;
pub mod replay;
pub mod signal;

pub use error::DaemonError;
pub use live::{run, RunOptions};
pub use signal::{install_signal_handlers, stop_requested};
