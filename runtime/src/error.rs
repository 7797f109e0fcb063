//! The runtime's error type: every failure names the file, field or tensor involved and, where
//! there is one, what the operator should do about it.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error("{path}: invalid manifest: {msg} (re-run the export step: python -m ppgeo_export)")]
    Manifest { path: PathBuf, msg: String },

    #[error("model file {file} named by the manifest is missing at {path}")]
    MissingModelFile { file: String, path: PathBuf },

    #[error("the manifest has no entry for {file} (the models/ folder is incomplete or from another version)")]
    NotInManifest { file: String },

    #[error("{file}: sha256 mismatch: manifest says {expected}, file is {actual} (corrupted or replaced; re-export or re-deploy models/)")]
    HashMismatch { file: String, expected: String, actual: String },

    #[error("{file}: tract could not load or run it: {msg}")]
    Tract { file: String, msg: String },

    #[error("{file}: tensor {tensor} has shape {actual:?}, expected {expected:?}")]
    ShapeMismatch { file: String, tensor: String, expected: Vec<usize>, actual: Vec<usize> },

    #[error("{file}: has no tensor named {name}")]
    MissingTensor { file: String, name: String },

    #[error("malformed frame: {0}")]
    Frame(#[from] FrameError),

    #[error("golden fixture: {0}")]
    Golden(String),
}

/// Why a camera frame was rejected before preprocessing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("unsupported pixel format {0} (0 = RGB8, 1 = BGR8)")]
    UnsupportedFormat(u16),
    #[error("frame {width}x{height} is smaller than the network's resize target {min_width}x{min_height}")]
    TooSmall { width: u32, height: u32, min_width: u32, min_height: u32 },
    #[error("frame {width}x{height} exceeds the supported maximum {max}x{max}")]
    TooLarge { width: u32, height: u32, max: u32 },
    #[error("stride {stride} is shorter than a row of {width} RGB pixels ({} bytes)", width * 3)]
    StrideTooShort { stride: u32, width: u32 },
    #[error("payload of {len} bytes is shorter than stride*height = {need}")]
    PayloadTooShort { len: usize, need: usize },
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub(crate) fn tract(file: &str, e: impl std::fmt::Display) -> Self {
        Error::Tract { file: file.to_string(), msg: format!("{e:#}") }
    }
}
