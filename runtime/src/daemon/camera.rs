//! Camera frames: the wire layout camera drivers publish over iceoryx2 shared memory and its
//! validation; with the `transport` feature, the daemon's zero-copy subscriber and a publisher
//! (used by `ppgeo camera` and the tests), in [`super::shm`].
//!
//! Service: publish-subscribe, payload `[u8]` (type name "u8", dynamic), user header
//! [`CameraHeader`] (type name "CameraHeader"). See docs/interfaces.md for driver authors.

#[cfg(feature = "transport")]
use iceoryx2::prelude::*;

use crate::error::FrameError;
use crate::preprocess::{FrameView, PixelFormat};

pub const MAGIC: u32 = 0x5050_4746; // "PPGF"
pub const VERSION: u16 = 1;

/// The user header of every camera sample, exactly as camera drivers write it (40 bytes).
#[derive(Default, Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "transport", derive(ZeroCopySend), type_name("CameraHeader"))]
#[repr(C)]
pub struct CameraHeader {
    pub magic: u32,
    pub version: u16,
    /// 0 = RGB8, 1 = BGR8.
    pub format: u16,
    pub width: u32,
    pub height: u32,
    /// Bytes per row, >= 3 * width.
    pub stride: u32,
    pub reserved: u32,
    /// Increments by one per frame; a gap is a dropped frame.
    pub sequence: u64,
    /// Capture time, CLOCK_MONOTONIC, ns.
    pub timestamp_ns: u64,
}

/// Why a frame's header was rejected (the frame-level checks are in [`FrameError`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum HeaderError {
    #[error("bad magic {0:#010x} (expected 0x50504746)")]
    BadMagic(u32),
    #[error("unsupported header version {0} (expected 1)")]
    BadVersion(u16),
    #[error(transparent)]
    Frame(#[from] FrameError),
}

/// Validate a header and its payload into a frame view borrowing the payload.
pub fn frame_from<'a>(h: &CameraHeader, payload: &'a [u8]) -> Result<FrameView<'a>, HeaderError> {
    if h.magic != MAGIC {
        return Err(HeaderError::BadMagic(h.magic));
    }
    if h.version != VERSION {
        return Err(HeaderError::BadVersion(h.version));
    }
    let format = PixelFormat::from_code(h.format)?;
    Ok(FrameView::new(payload, h.width, h.height, h.stride, format)?)
}

/// The header's wire bytes (little-endian, the `repr(C)` layout), as recordings store it.
pub fn header_bytes(h: &CameraHeader) -> [u8; 40] {
    let mut b = [0u8; 40];
    b[0..4].copy_from_slice(&h.magic.to_le_bytes());
    b[4..6].copy_from_slice(&h.version.to_le_bytes());
    b[6..8].copy_from_slice(&h.format.to_le_bytes());
    b[8..12].copy_from_slice(&h.width.to_le_bytes());
    b[12..16].copy_from_slice(&h.height.to_le_bytes());
    b[16..20].copy_from_slice(&h.stride.to_le_bytes());
    b[20..24].copy_from_slice(&h.reserved.to_le_bytes());
    b[24..32].copy_from_slice(&h.sequence.to_le_bytes());
    b[32..40].copy_from_slice(&h.timestamp_ns.to_le_bytes());
    b
}

/// The inverse of [`header_bytes`].
pub fn header_from_bytes(b: &[u8; 40]) -> CameraHeader {
    let u32_at = |i: usize| u32::from_le_bytes(b[i..i + 4].try_into().unwrap());
    let u16_at = |i: usize| u16::from_le_bytes(b[i..i + 2].try_into().unwrap());
    let u64_at = |i: usize| u64::from_le_bytes(b[i..i + 8].try_into().unwrap());
    CameraHeader {
        magic: u32_at(0),
        version: u16_at(4),
        format: u16_at(6),
        width: u32_at(8),
        height: u32_at(12),
        stride: u32_at(16),
        reserved: u32_at(20),
        sequence: u64_at(24),
        timestamp_ns: u64_at(32),
    }
}

/// Why the camera transport failed, with what to check.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    #[error("{what} {value:?} is not a valid iceoryx2 name: {reason}")]
    BadName { what: &'static str, value: String, reason: String },
    #[error("cannot create the iceoryx2 node {node:?} (prefix {prefix:?}): {reason} (check that /dev/shm is writable and not \
             full, and that files under this prefix are not another user's)")]
    Node { node: String, prefix: String, reason: String },
    #[error(
        "cannot open the iceoryx2 camera service {service:?}: {reason} (a camera driver created it with another \
             payload or header type, or smaller limits: restart the driver; see docs/interfaces.md)"
    )]
    Service { service: String, reason: String },
    #[error(
        "cannot create the camera {port} on {service:?}: {reason} (too many ports: a driver or daemon with the same \
             service is already running?)"
    )]
    Port { port: &'static str, service: String, reason: String },
    #[error("camera receive failed: {0}")]
    Receive(String),
    #[error("camera publish failed: {0} (is the frame larger than the publisher's maximum?)")]
    Publish(String),
}

/// What one drain of the subscriber found.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Drained {
    /// Samples received and released at once because a newer one followed in the same drain.
    pub superseded: u64,
    /// Sequence numbers skipped between consecutive received samples: frames lost before they
    /// reached this subscriber (a restarted camera starting lower is not a loss).
    pub drops: u64,
    /// A new sample is held (not the one of an earlier drain).
    pub received: bool,
}

#[cfg(feature = "transport")]
pub use super::shm::{CameraPublisher, CameraSample, CameraSubscriber};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_layout_is_the_documented_one() {
        assert_eq!(std::mem::size_of::<CameraHeader>(), 40);
        assert_eq!(std::mem::align_of::<CameraHeader>(), 8);
        let h = CameraHeader { sequence: 1, ..Default::default() };
        let base = &h as *const _ as usize;
        assert_eq!(&h.format as *const _ as usize - base, 6);
        assert_eq!(&h.reserved as *const _ as usize - base, 20);
        assert_eq!(&h.sequence as *const _ as usize - base, 24);
        assert_eq!(&h.timestamp_ns as *const _ as usize - base, 32);
    }

    #[test]
    fn header_validation() {
        let ok = CameraHeader {
            magic: MAGIC,
            version: 1,
            format: 0,
            width: 320,
            height: 180,
            stride: 960,
            ..Default::default()
        };
        let data = vec![0u8; 960 * 180];
        assert!(frame_from(&ok, &data).is_ok());
        assert_eq!(frame_from(&CameraHeader { magic: 1, ..ok }, &data).unwrap_err(), HeaderError::BadMagic(1));
        assert_eq!(frame_from(&CameraHeader { version: 2, ..ok }, &data).unwrap_err(), HeaderError::BadVersion(2));
        assert!(matches!(
            frame_from(&CameraHeader { format: 5, ..ok }, &data),
            Err(HeaderError::Frame(FrameError::UnsupportedFormat(5)))
        ));
        assert!(matches!(frame_from(&ok, &data[..100]), Err(HeaderError::Frame(FrameError::PayloadTooShort { .. }))));
    }
}
