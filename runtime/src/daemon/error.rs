//! The daemon's error: what went wrong at which edge (models, config, camera, bus, recordings,
//! replay), each variant's message saying what to do about it.

#[cfg(feature = "transport")]
use crate::bus::BusError;
use crate::camera::CameraError;
use crate::record::RecordError;

#[derive(Debug, thiserror::Error)]
pub enum DaemonError {
    #[error(transparent)]
    Models(#[from] crate::Error),
    #[error("{0}")]
    Config(String),
    #[error(transparent)]
    Camera(#[from] CameraError),
    #[cfg(feature = "transport")]
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error(transparent)]
    Record(#[from] RecordError),
    #[error("replay at tick {tick}: {what}")]
    Replay { tick: u64, what: String },
    #[error("{what}: {source}")]
    Io {
        what: String,
        #[source]
        source: std::io::Error,
    },
}
