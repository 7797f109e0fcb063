//! ppgeo-runtime: the core of ppgeo-rt. It turns a camera frame and the exported PPGeo models into
//! typed driving outputs, deterministically and without heap allocation in our code per tick.
//!
//! Four folders, one job each:
//! - [`inference`]: the exported networks on tract: manifest and hash-checked files, one network
//!   with its run state, our convolution lowering and its worker team, the accuracy bound of
//!   reduced precision, golden fixtures
//! - [`vision`]: camera frame -> network input (PIL-exact resize), PPGeo's geometry, the
//!   photometric check and camera calibration
//! - [`policy`]: the networks of one tick and the decoding of their outputs, and the tick driver
//!   that decides what every tick publishes, shared by the live daemon and replay
//! - [`daemon`]: what runs on the vehicle around it: config, iceoryx2 camera, zenoh bus, message
//!   encoding, the fixed-rate loop, recordings and replay, clock and signals, the service manager
//!   and the models store
//! - [`ros2`]: the outputs as ROS 2 messages in rmw_zenoh's wire format (CDR, type hashes,
//!   liveliness tokens)
//!
//! The modules keep their short paths (`ppgeo_runtime::camera`, `ppgeo_runtime::pipeline`, ...)
//! through the re-exports below.

pub mod daemon;
pub mod error;
pub mod inference;
pub mod policy;
pub mod ros2;
pub mod vision;

#[cfg(feature = "transport")]
pub use daemon::bus;
pub use daemon::{camera, clock, config, messages, notify, record, release, replay};
pub use inference::fastconv::team;
pub use inference::{accuracy, fastconv, golden, isa, manifest, model};
pub use policy::{driver, engine, lane, outputs, pipeline};
pub use vision::{calibration, geometry, photometric, preprocess, resize};

pub use daemon::DaemonError;
pub use error::{Error, FrameError, Result};
pub use fastconv::ConvPath;
pub use manifest::Manifest;
pub use model::{Compute, Network, Threads};
pub use outputs::{Command, Control, DecodeError, EgoMotion, Trajectory};
pub use pipeline::{GeometryLane, Pipeline, PipelineOptions, Policy, PolicyOutput, TickOutput};
pub use preprocess::{FrameView, PixelFormat, Preprocessor};
