//! ROS 2 interop without a bridge: the daemon's outputs as standard ROS 2 messages in rmw_zenoh's
//! wire format, on the zenoh session the daemon already has (docs/ros2.md).
//! - [`typehash`]: RIHS01 type hashes from the .msg definitions in `msg/`
//! - [`cdr`]: CDR (XCDR1, little-endian) into fixed buffers, and a bounds-checked reader
//! - [`messages`]: a tick's messages as AckermannDriveStamped, Path, TwistStamped, DiagnosticArray
//! - [`graph`]: key expressions, liveliness tokens, the per-sample attachment
//! - [`bus`]: the publishers and tokens on a zenoh session (with the `transport` feature)

#[cfg(feature = "transport")]
pub mod bus;
pub mod cdr;
pub mod graph;
pub mod messages;
pub mod typehash;
