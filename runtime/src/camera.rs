//! Camera frames over iceoryx2 shared memory: the wire layout camera drivers publish, the
//! daemon's zero-copy subscriber, and a publisher (used by `ppgeo camera` and the tests).
//!
//! Service: publish-subscribe, payload `[u8]` (type name "u8", dynamic), user header
//! [`CameraHeader`] (type name "CameraHeader"). See docs/camera.md for driver authors.

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use iceoryx2::service::port_factory::PortFactory as _;

use crate::error::FrameError;
use crate::preprocess::{FrameView, PixelFormat};

pub const MAGIC: u32 = 0x5050_4746; // "PPGF"
pub const VERSION: u16 = 1;

/// The user header of every camera sample, exactly as camera drivers write it (40 bytes).
#[derive(Default, Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("CameraHeader")]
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

pub type CameraSample = Sample<ipc::Service, [u8], CameraHeader>;

fn node(prefix: &str, name: &str) -> Result<Node<ipc::Service>, String> {
    // iceoryx2 logs to stdout/stderr on its own; keep only its errors (ours go through `log`).
    set_log_level(LogLevel::Error);
    let mut cfg = Config::global_config().clone();
    cfg.global.prefix = FileName::new(prefix.as_bytes()).map_err(|e| format!("iceoryx prefix {prefix:?}: {e:?}"))?;
    let node_name = NodeName::new(name).map_err(|e| format!("node name: {e:?}"))?;
    NodeBuilder::new().name(&node_name).config(&cfg).create::<ipc::Service>()
        .map_err(|e| format!("cannot create iceoryx2 node: {e:?}"))
}

fn service(node: &Node<ipc::Service>, service: &str) -> Result<PortFactory<ipc::Service, [u8], CameraHeader>, String> {
    let name = ServiceName::new(service).map_err(|e| format!("camera.service {service:?}: {e:?}"))?;
    // Published settings are minima when opening: a driver that created the service with at
    // least these is compatible.
    node.service_builder(&name)
        .publish_subscribe::<[u8]>()
        .user_header::<CameraHeader>()
        .max_publishers(2)
        .max_subscribers(4)
        .subscriber_max_buffer_size(4)
        .subscriber_max_borrowed_samples(3)
        .history_size(0)
        .open_or_create()
        .map_err(|e| format!("cannot open iceoryx2 service {service:?}: {e:?} (a driver that created it with an \
            incompatible type or smaller limits must be restarted)"))
}

/// The daemon's side: receives the newest frame, holding at most one sample.
pub struct CameraSubscriber {
    node: Node<ipc::Service>,
    port: PortFactory<ipc::Service, [u8], CameraHeader>,
    subscriber: Subscriber<ipc::Service, [u8], CameraHeader>,
}

/// What one drain of the subscriber found.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Drained {
    /// Samples received and released at once because a newer one followed in the same drain.
    pub superseded: u64,
    /// Sequence numbers skipped between consecutive received samples: frames lost before they
    /// reached this subscriber (a restarted camera starting lower is not a loss).
    pub drops: u64,
}

impl CameraSubscriber {
    pub fn open(prefix: &str, service_name: &str) -> Result<Self, String> {
        let node = node(prefix, "ppgeo_daemon")?;
        let port = service(&node, service_name)?;
        let subscriber = port.subscriber_builder().buffer_size(4).create()
            .map_err(|e| format!("cannot create camera subscriber: {e:?}"))?;
        Ok(CameraSubscriber { node, port, subscriber })
    }

    /// Take every waiting sample, keep only the newest (replacing `held`), release the rest.
    pub fn drain(&self, held: &mut Option<CameraSample>, last_seq: &mut Option<u64>) -> Result<Drained, String> {
        let mut d = Drained::default();
        let mut received = false; // the held sample is this drain's (not the previous tick's)
        loop {
            match self.subscriber.receive() {
                Ok(Some(s)) => {
                    let seq = s.user_header().sequence;
                    if let Some(l) = *last_seq {
                        if seq > l + 1 {
                            d.drops += seq - l - 1;
                        }
                    }
                    *last_seq = Some(seq);
                    if held.is_some() && received {
                        d.superseded += 1;
                    }
                    received = true;
                    *held = None; // release the older one before holding the next
                    *held = Some(s);
                }
                Ok(None) => return Ok(d),
                Err(e) => return Err(format!("camera receive failed: {e:?}")),
            }
        }
    }

    /// Number of live camera publishers (after reclaiming those of dead processes).
    pub fn publishers(&self) -> usize {
        let _ = self.node.try_cleanup_dead_nodes();
        self.port.dynamic_config().number_of_publishers()
    }
}

/// A camera driver's side: loans a sample, writes the header and pixels, sends.
pub struct CameraPublisher {
    _node: Node<ipc::Service>,
    _port: PortFactory<ipc::Service, [u8], CameraHeader>,
    publisher: Publisher<ipc::Service, [u8], CameraHeader>,
}

impl CameraPublisher {
    pub fn open(prefix: &str, service_name: &str, max_frame_bytes: usize) -> Result<Self, String> {
        let node = node(prefix, "ppgeo_camera")?;
        let port = service(&node, service_name)?;
        let publisher = port.publisher_builder()
            .initial_max_slice_len(max_frame_bytes)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| format!("cannot create camera publisher: {e:?}"))?;
        Ok(CameraPublisher { _node: node, _port: port, publisher })
    }

    /// Publish `payload` (stride * height bytes, or anything for fault tests) with `header`.
    pub fn publish(&self, header: &CameraHeader, payload: &[u8]) -> Result<(), String> {
        let mut sample = self.publisher.loan_slice_uninit(payload.len()).map_err(|e| format!("loan failed: {e:?}"))?;
        *sample.user_header_mut() = *header;
        let sample = sample.write_from_slice(payload);
        sample.send().map_err(|e| format!("send failed: {e:?}"))?;
        Ok(())
    }
}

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
        let ok = CameraHeader { magic: MAGIC, version: 1, format: 0, width: 320, height: 180, stride: 960, ..Default::default() };
        let data = vec![0u8; 960 * 180];
        assert!(frame_from(&ok, &data).is_ok());
        assert_eq!(frame_from(&CameraHeader { magic: 1, ..ok }, &data).unwrap_err(), HeaderError::BadMagic(1));
        assert_eq!(frame_from(&CameraHeader { version: 2, ..ok }, &data).unwrap_err(), HeaderError::BadVersion(2));
        assert!(matches!(frame_from(&CameraHeader { format: 5, ..ok }, &data), Err(HeaderError::Frame(FrameError::UnsupportedFormat(5)))));
        assert!(matches!(frame_from(&ok, &data[..100]), Err(HeaderError::Frame(FrameError::PayloadTooShort { .. }))));
    }
}
