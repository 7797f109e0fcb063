//! The exported networks on tract.
//! - [`manifest`]: `models/manifest.json` and hash-checked model files
//! - [`model`]: one tract network with a reusable run state
//! - [`fastconv`]: our lowering of convolutions onto tract-linalg's kernels, and the worker team
//!   a network's convolutions are split over
//! - [`accuracy`]: a reduced-precision path against fp32, and the bound it must meet
//! - [`isa`]: the instruction-set tiers our kernels may use (`PPGEO_ISA` caps them)
//! - [`golden`]: the export step's golden fixtures, for parity tests and the bench

pub mod accuracy;
pub mod fastconv;
pub mod golden;
pub mod isa;
pub mod manifest;
pub mod model;
