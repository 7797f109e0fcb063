//! ppgeo-runtime: the core of ppgeo-rt. It turns a camera frame and the exported PPGeo models into
//! typed driving outputs, deterministically and without heap allocation in our code per tick.
//!
//! Modules, one concept each:
//! - [`manifest`]: `models/manifest.json` and hash-checked model files
//! - [`model`]: one tract network with a reusable run state
//! - [`fastconv`]: our lowering of convolutions onto tract-linalg's kernels (f32, AMX bf16, AMX int8)
//! - [`team`]: the worker threads a network's convolutions are split over
//! - [`accuracy`]: a reduced-precision path against fp32, and the bound it must meet
//! - [`preprocess`]: borrowed camera frame -> network input tensor
//! - [`resize`]: PIL-exact antialiased bilinear resize with precomputed weights
//! - [`geometry`]: PPGeo's pose conventions, intrinsics, depth, projection (nalgebra)
//! - [`outputs`]: decoding raw outputs into checked plain data
//! - [`pipeline`]: one tick, encoder + heads, and the PoseNet/DepthNet lane
//! - [`photometric`]: PPGeo's warp and photometric error (SSIM + L1, auto-masking)
//! - [`calibration`]: calib.toml, a camera's intrinsics, and their mapping to the network input
//!
//! The daemon around it:
//! - [`config`]: TOML config, embedded default, validation naming the field
//! - [`camera`]: the iceoryx2 frame layout, zero-copy subscriber, publisher
//! - [`bus`]: zenoh session, output publishers (congestion control Drop), vehicle state in
//! - [`messages`]: output JSON messages, serialised into fixed buffers
//! - [`engine`]: the per-tick decision (policy or failsafe), shared by live and replay
//! - [`daemon`]: the fixed-rate loop with the PoseNet/DepthNet lane thread
//! - [`replay`]: recordings and deterministic replay on logical time
//! - [`clock`]: CLOCK_MONOTONIC, absolute-deadline sleep, real-time set-up
//! - [`golden`]: the export step's golden fixtures, for parity tests and the bench

pub mod accuracy;
pub mod bus;
pub mod calibration;
pub mod camera;
pub mod clock;
pub mod config;
pub mod daemon;
pub mod engine;
pub mod error;
pub mod fastconv;
pub mod geometry;
pub mod golden;
pub mod messages;
pub mod manifest;
pub mod model;
pub mod outputs;
pub mod photometric;
pub mod pipeline;
pub mod preprocess;
pub mod replay;
pub mod resize;
pub use fastconv::team;

pub use error::{Error, FrameError, Result};
pub use manifest::Manifest;
pub use fastconv::ConvPath;
pub use model::{Compute, Network, Threads};
pub use outputs::{Command, Control, DecodeError, EgoMotion, Trajectory};
pub use pipeline::{GeometryLane, Pipeline, PipelineOptions, Policy, PolicyOutput, TickOutput};
pub use preprocess::{FrameView, PixelFormat, Preprocessor};
