//! One tick of the driving policy.
//! - [`pipeline`]: the networks of a tick (encoder + heads) and the PoseNet/DepthNet lane
//! - [`outputs`]: decoding raw outputs into checked plain data
//! - [`engine`]: a tick's decision from its inputs: policy or failsafe, and the messages
//! - [`lane`]: the PoseNet/DepthNet lane on its own thread (live) or inline (replay)
//! - [`driver`]: everything that decides what a tick publishes (engine, lane cadence and results,
//!   counters, overruns, shutdown), shared by the live daemon and replay

pub mod driver;
pub mod engine;
pub mod lane;
pub mod outputs;
pub mod pipeline;
