//! Part 2b of `ppgeo-bench`: the bare iceoryx2 camera hand-off, in one process. A CameraPublisher
//! and a CameraSubscriber busy-polling `drain()` on a private prefix and service, 1280x720 RGB8
//! frames; latency = receive time - header timestamp_ns, stamped just before `publish()` (so it
//! includes the copy of the frame into the loaned sample, as in `ppgeo camera`).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};

use ppgeo_runtime::camera::{CameraHeader, CameraPublisher, CameraSubscriber, MAGIC};
use ppgeo_runtime::clock::{monotonic_ns, sleep_until_ns};
use serde_json::{json, Value};

use crate::report::{stats_row, Table};
use crate::stats_json;

pub const WIDTH: u32 = 1280;
pub const HEIGHT: u32 = 720;
const PERIOD_NS: u64 = 5_000_000;

/// Per frame, ms: stamp -> received by the subscriber, the publish() call (loan, copy, send), and
/// received - publish() return (negative: readable before publish() returned).
pub struct Handoff {
    pub latency_ms: Vec<f64>,
    pub publish_ms: Vec<f64>,
    pub after_return_ms: Vec<f64>,
}

/// Subscriber side: (sequence, receive ns) of each new sample until `stop`.
fn poll(prefix: &str, service: &str, ready: mpsc::Sender<()>, stop: &AtomicBool) -> Result<Vec<(u64, u64)>, String> {
    let sub = CameraSubscriber::open(prefix, service).map_err(|e| e.to_string())?;
    let _ = ready.send(());
    let (mut held, mut last_seq, mut seen) = (None, None, None);
    let mut received = vec![];
    while !stop.load(Ordering::Relaxed) {
        sub.drain(&mut held, &mut last_seq).map_err(|e| e.to_string())?;
        if let Some(s) = &held {
            let now = monotonic_ns();
            let seq = s.user_header().sequence;
            if seen != Some(seq) {
                seen = Some(seq);
                received.push((seq, now));
            }
        }
    }
    Ok(received)
}

/// Publish `frames` frames, one every 5 ms, to a subscriber thread in this process.
pub fn measure(frames: u64) -> Result<Handoff, String> {
    let prefix = crate::ICEORYX_PREFIX.to_string();
    let service = format!("ppgeo/bench/{}/handoff", std::process::id());
    let pixels: Vec<u8> = (0..WIDTH * HEIGHT * 3).map(|i| (i % 251) as u8).collect();
    let stop = Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = mpsc::channel();
    let subscriber = {
        let (prefix, service, stop) = (prefix.clone(), service.clone(), stop.clone());
        std::thread::spawn(move || poll(&prefix, &service, ready_tx, &stop))
    };
    let join = |t: std::thread::JoinHandle<Result<Vec<(u64, u64)>, String>>| {
        t.join().map_err(|_| "hand-off subscriber panicked".to_string())?
    };
    if ready_rx.recv().is_err() {
        return Err(format!("hand-off subscriber: {}", join(subscriber).err().unwrap_or_default()));
    }
    let published = (|| {
        let publisher = CameraPublisher::open(&prefix, &service, pixels.len()).map_err(|e| e.to_string())?;
        let mut sent = vec![]; // (stamp, publish() returned), ns, by sequence
        let start = monotonic_ns() + PERIOD_NS;
        for seq in 0..frames {
            sleep_until_ns(start + seq * PERIOD_NS);
            let t = monotonic_ns();
            let header = CameraHeader {
                magic: MAGIC,
                version: 1,
                format: 0,
                width: WIDTH,
                height: HEIGHT,
                stride: WIDTH * 3,
                reserved: 0,
                sequence: seq,
                timestamp_ns: t,
            };
            publisher.publish(&header, &pixels).map_err(|e| e.to_string())?;
            sent.push((t, monotonic_ns()));
        }
        sleep_until_ns(monotonic_ns() + 50_000_000);
        Ok::<_, String>(sent)
    })();
    stop.store(true, Ordering::Relaxed);
    let received = join(subscriber)?;
    let sent = published?;
    let ms = |a: u64, b: u64| (a as f64 - b as f64) / 1e6;
    let of = |seq: u64| sent[seq as usize];
    Ok(Handoff {
        latency_ms: received.iter().map(|&(seq, rx)| ms(rx, of(seq).0)).collect(),
        publish_ms: sent.iter().map(|&(t, done)| ms(done, t)).collect(),
        after_return_ms: received.iter().map(|&(seq, rx)| ms(rx, of(seq).1)).collect(),
    })
}

pub fn table(h: &Handoff) -> Table {
    let rows = [
        ("stamp -> received", &h.latency_ms),
        ("publish() call: loan + copy into shared memory + send", &h.publish_ms),
        ("received - publish() return (negative: before it returned)", &h.after_return_ms),
    ];
    Table {
        title: format!("iceoryx2 camera hand-off in-process, {WIDTH}x{HEIGHT} RGB8 (us)"),
        header: ["stage", "n", "median", "p99", "max"].map(String::from).to_vec(),
        rows: rows.iter().map(|(name, v)| stats_row(name, v, 1e3, 1)).collect(),
        note: "CameraPublisher -> CameraSubscriber busy-polling drain(), one frame every 5 ms".into(),
    }
}

pub fn json(h: &Handoff) -> Value {
    json!({"frame": format!("{WIDTH}x{HEIGHT} RGB8"), "stamp_to_received_ms": stats_json(&h.latency_ms),
           "publish_call_ms": stats_json(&h.publish_ms), "received_minus_publish_return_ms": stats_json(&h.after_return_ms)})
}
