//! The camera's iceoryx2 ports: the daemon's zero-copy subscriber (holding at most one sample)
//! and a camera driver's publisher. Service: publish-subscribe, payload `[u8]` (type name "u8",
//! dynamic), user header [`CameraHeader`] (type name "CameraHeader").

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;

use crate::camera::{CameraError, CameraHeader, Drained};

pub type CameraSample = Sample<ipc::Service, [u8], CameraHeader>;

fn node(prefix: &str, name: &str) -> Result<Node<ipc::Service>, CameraError> {
    // iceoryx2 logs to stdout/stderr on its own; keep only its errors (ours go through `log`).
    set_log_level(LogLevel::Error);
    let mut cfg = Config::global_config().clone();
    cfg.global.prefix = FileName::new(prefix.as_bytes()).map_err(|e| CameraError::BadName {
        what: "camera.iceoryx_prefix",
        value: prefix.into(),
        reason: format!("{e:?}"),
    })?;
    let node_name = NodeName::new(name).map_err(|e| CameraError::BadName {
        what: "node name",
        value: name.into(),
        reason: format!("{e:?}"),
    })?;
    NodeBuilder::new().name(&node_name).config(&cfg).create::<ipc::Service>().map_err(|e| CameraError::Node {
        node: name.into(),
        prefix: prefix.into(),
        reason: format!("{e:?}"),
    })
}

fn service(
    node: &Node<ipc::Service>,
    service: &str,
) -> Result<PortFactory<ipc::Service, [u8], CameraHeader>, CameraError> {
    let name = ServiceName::new(service).map_err(|e| CameraError::BadName {
        what: "camera.service",
        value: service.into(),
        reason: format!("{e:?}"),
    })?;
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
        .map_err(|e| CameraError::Service { service: service.into(), reason: format!("{e:?}") })
}

/// The daemon's side: receives the newest frame, holding at most one sample.
pub struct CameraSubscriber {
    _node: Node<ipc::Service>,
    _port: PortFactory<ipc::Service, [u8], CameraHeader>,
    subscriber: Subscriber<ipc::Service, [u8], CameraHeader>,
}

impl CameraSubscriber {
    pub fn open(prefix: &str, service_name: &str) -> Result<Self, CameraError> {
        let node = node(prefix, "ppgeo_daemon")?;
        let port = service(&node, service_name)?;
        let subscriber = port.subscriber_builder().buffer_size(4).create().map_err(|e| CameraError::Port {
            port: "subscriber",
            service: service_name.into(),
            reason: format!("{e:?}"),
        })?;
        Ok(CameraSubscriber { _node: node, _port: port, subscriber })
    }

    /// Take every waiting sample, keep only the newest (replacing `held`), release the rest.
    pub fn drain(&self, held: &mut Option<CameraSample>, last_seq: &mut Option<u64>) -> Result<Drained, CameraError> {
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
                    d.received = true;
                    *held = None; // release the older one before holding the next
                    *held = Some(s);
                }
                Ok(None) => return Ok(d),
                Err(e) => return Err(CameraError::Receive(format!("{e:?}"))),
            }
        }
    }
}

/// A camera driver's side: loans a sample, writes the header and pixels, sends.
pub struct CameraPublisher {
    _node: Node<ipc::Service>,
    _port: PortFactory<ipc::Service, [u8], CameraHeader>,
    publisher: Publisher<ipc::Service, [u8], CameraHeader>,
}

impl CameraPublisher {
    pub fn open(prefix: &str, service_name: &str, max_frame_bytes: usize) -> Result<Self, CameraError> {
        let node = node(prefix, "ppgeo_camera")?;
        let port = service(&node, service_name)?;
        let publisher = port
            .publisher_builder()
            .initial_max_slice_len(max_frame_bytes)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| CameraError::Port {
                port: "publisher",
                service: service_name.into(),
                reason: format!("{e:?}"),
            })?;
        Ok(CameraPublisher { _node: node, _port: port, publisher })
    }

    /// Publish `payload` (stride * height bytes, or anything for fault tests) with `header`.
    pub fn publish(&self, header: &CameraHeader, payload: &[u8]) -> Result<(), CameraError> {
        let mut sample = self
            .publisher
            .loan_slice_uninit(payload.len())
            .map_err(|e| CameraError::Publish(format!("loan of {} bytes: {e:?}", payload.len())))?;
        *sample.user_header_mut() = *header;
        let sample = sample.write_from_slice(payload);
        sample.send().map_err(|e| CameraError::Publish(format!("send: {e:?}")))?;
        Ok(())
    }
}
