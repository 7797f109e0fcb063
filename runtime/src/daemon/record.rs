//! Recordings, two kinds in one file format (little-endian throughout):
//!
//! - camera recordings (`ppgeo record`): the samples a camera published, for replay one frame a
//!   tick and for calibration. b"PPGEOREC", u32 version 1, then per frame the 40-byte
//!   [`CameraHeader`], u32 payload length, payload bytes.
//! - tick logs (`ppgeo run --record`): what every tick of a live run consumed, so that replay
//!   reproduces what the daemon published. b"PPGEOREC", u32 version 2, a [`LogHeader`] (the config
//!   the daemon ran, the manifest's sha256, the convolution path and threads, the calibrated K),
//!   then per tick a [`TickRecord`]: b"TICK", the tick number and start time, what the camera
//!   delivered (counts, and the sample when it is new), the vehicle state, whether a lane result
//!   came back, the overrun, and the publish failures.
//!
//! The daemon writes its tick log on a thread of its own, from a small pool of buffers: the loop
//! never waits for the disk. If the writer falls behind the log stops there (with an error in the
//! daemon's log) rather than leave a gap replay could not reproduce.

use std::io::{BufRead, BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::mpsc;

use crate::camera::{header_bytes, header_from_bytes, CameraHeader, Drained};
use crate::engine::VehicleInput;
use crate::fastconv::ConvPath;
use crate::geometry::Intrinsics;
use crate::outputs::Command;

pub const MAGIC: &[u8; 8] = b"PPGEOREC";
const CAMERA_VERSION: u32 = 1;
const TICKS_VERSION: u32 = 2;
const TICK_MAGIC: &[u8; 4] = b"TICK";
/// No camera frame is larger than this (8K RGB is 100 MB).
const MAX_PAYLOAD: usize = 1 << 28;

#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a ppgeo recording (bad magic, or version {version} is not 1 or 2)")]
    NotARecording { path: PathBuf, version: u32 },
    #[error("{path}: {what} (the file is truncated or corrupt)")]
    Corrupt { path: PathBuf, what: String },
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> RecordError + '_ {
    move |source| RecordError::Io { path: path.to_owned(), source }
}

// ---- camera recordings ----

pub struct RecordingWriter<W: Write>(W);

impl<W: Write> RecordingWriter<W> {
    pub fn new(mut w: W) -> std::io::Result<Self> {
        w.write_all(MAGIC)?;
        w.write_all(&CAMERA_VERSION.to_le_bytes())?;
        Ok(RecordingWriter(w))
    }

    pub fn write(&mut self, h: &CameraHeader, payload: &[u8]) -> std::io::Result<()> {
        write_frame(&mut self.0, h, payload)
    }

    pub fn finish(mut self) -> std::io::Result<()> {
        self.0.flush()
    }
}

fn write_frame(w: &mut impl Write, h: &CameraHeader, payload: &[u8]) -> std::io::Result<()> {
    w.write_all(&header_bytes(h))?;
    w.write_all(&(payload.len() as u32).to_le_bytes())?;
    w.write_all(payload)
}

/// A recording of either kind, read whole.
pub enum Recording {
    Camera(Vec<(CameraHeader, Vec<u8>)>),
    Ticks(TickLog),
}

/// Read a recording of either kind.
pub fn read(path: &Path) -> Result<Recording, RecordError> {
    let file = std::fs::File::open(path).map_err(io(path))?;
    let mut r = Reader { inner: std::io::BufReader::new(file), path };
    let mut magic = [0u8; 8];
    r.inner.read_exact(&mut magic).map_err(|_| RecordError::NotARecording { path: path.into(), version: 0 })?;
    let version = r.u32().unwrap_or(0);
    match (&magic == MAGIC, version) {
        (true, CAMERA_VERSION) => {
            let mut frames = vec![];
            while r.more()? {
                frames.push(r.frame()?);
            }
            Ok(Recording::Camera(frames))
        }
        (true, TICKS_VERSION) => Ok(Recording::Ticks(r.tick_log()?)),
        _ => Err(RecordError::NotARecording { path: path.into(), version }),
    }
}

/// The frames of a camera recording (a tick log's new frames, in order, for a tick log).
pub fn read_recording(path: &Path) -> Result<Vec<(CameraHeader, Vec<u8>)>, RecordError> {
    Ok(match read(path)? {
        Recording::Camera(frames) => frames,
        Recording::Ticks(log) => log
            .ticks
            .into_iter()
            .filter_map(|t| match t.frame {
                FrameRecord::New { header, payload } => Some((header, payload)),
                _ => None,
            })
            .collect(),
    })
}

// ---- tick logs ----

/// How the daemon that wrote a tick log ran: what replay needs to run the same arithmetic.
#[derive(Clone, Debug, PartialEq)]
pub struct LogHeader {
    /// The daemon's config, as TOML.
    pub config_toml: String,
    /// sha256 of the models' manifest.json: replay refuses other models.
    pub manifest_sha256: [u8; 32],
    pub conv: ConvPath,
    pub threads: u32,
    /// The calibrated K (network-input pixels) the lane's photometric check used, if any.
    pub known_k: Option<Intrinsics>,
}

/// The camera input of one tick.
#[derive(Clone, Debug, PartialEq)]
pub enum FrameRecord {
    /// No sample held.
    Absent,
    /// The sample of the previous tick, still held.
    Held,
    /// A newly received sample.
    New { header: CameraHeader, payload: Vec<u8> },
}

/// What one tick consumed from outside the tick driver.
#[derive(Clone, Debug, PartialEq)]
pub struct TickRecord {
    pub tick: u64,
    pub now_ns: u64,
    pub camera: Drained,
    pub frame: FrameRecord,
    pub vehicle: Option<VehicleInput>,
    pub vehicle_malformed: u64,
    pub lane_arrived: bool,
    pub overrun_ms: Option<f32>,
    pub publish_failures: u64,
}

pub struct TickLog {
    pub header: LogHeader,
    pub ticks: Vec<TickRecord>,
}

pub fn manifest_sha256(models_dir: &Path) -> Result<[u8; 32], RecordError> {
    use sha2::Digest;
    let path = models_dir.join("manifest.json");
    let bytes = std::fs::read(&path).map_err(io(&path))?;
    Ok(sha2::Sha256::digest(&bytes).into())
}

fn conv_code(c: ConvPath) -> u8 {
    match c {
        ConvPath::Tract => 0,
        ConvPath::Fp32 => 1,
        ConvPath::Bf16 => 2,
        ConvPath::Int8 => 3,
    }
}

fn conv_from_code(c: u8) -> Option<ConvPath> {
    [ConvPath::Tract, ConvPath::Fp32, ConvPath::Bf16, ConvPath::Int8].get(c as usize).copied()
}

fn encode_header(h: &LogHeader, out: &mut Vec<u8>) {
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&TICKS_VERSION.to_le_bytes());
    out.extend_from_slice(&(h.config_toml.len() as u32).to_le_bytes());
    out.extend_from_slice(h.config_toml.as_bytes());
    out.extend_from_slice(&h.manifest_sha256);
    out.push(conv_code(h.conv));
    out.extend_from_slice(&h.threads.to_le_bytes());
    match h.known_k {
        None => out.push(0),
        Some(k) => {
            out.push(1);
            for v in [k.fx, k.fy, k.cx, k.cy] {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
    }
}

/// A tick's fixed-size part into `out`; a new frame's payload bytes follow it.
fn encode_tick(t: &TickRecord, payload_len: usize, out: &mut Vec<u8>) {
    out.extend_from_slice(TICK_MAGIC);
    out.extend_from_slice(&t.tick.to_le_bytes());
    out.extend_from_slice(&t.now_ns.to_le_bytes());
    out.push(t.camera.received as u8);
    out.extend_from_slice(&t.camera.superseded.to_le_bytes());
    out.extend_from_slice(&t.camera.drops.to_le_bytes());
    match &t.frame {
        FrameRecord::Absent => out.push(0),
        FrameRecord::Held => out.push(1),
        FrameRecord::New { header, .. } => {
            out.push(2);
            out.extend_from_slice(&header_bytes(header));
        }
    }
    match t.vehicle {
        None => out.push(0),
        Some(v) => {
            out.push(1);
            out.extend_from_slice(&v.speed_mps.to_le_bytes());
            out.push(v.command as u8);
            out.extend_from_slice(&v.received_ns.to_le_bytes());
        }
    }
    out.extend_from_slice(&t.vehicle_malformed.to_le_bytes());
    out.push(t.lane_arrived as u8);
    match t.overrun_ms {
        None => out.push(0),
        Some(ms) => {
            out.push(1);
            out.extend_from_slice(&ms.to_le_bytes());
        }
    }
    out.extend_from_slice(&t.publish_failures.to_le_bytes());
    if matches!(t.frame, FrameRecord::New { .. }) {
        out.extend_from_slice(&(payload_len as u32).to_le_bytes()); // the payload bytes follow
    }
}

struct Reader<'p, R: BufRead> {
    inner: R,
    path: &'p Path,
}

impl<R: BufRead> Reader<'_, R> {
    fn corrupt(&self, what: impl Into<String>) -> RecordError {
        RecordError::Corrupt { path: self.path.into(), what: what.into() }
    }

    fn bytes<const N: usize>(&mut self) -> Result<[u8; N], RecordError> {
        let mut b = [0u8; N];
        self.inner.read_exact(&mut b).map_err(|e| self.corrupt(format!("ends inside a record: {e}")))?;
        Ok(b)
    }

    fn u8(&mut self) -> Result<u8, RecordError> {
        Ok(self.bytes::<1>()?[0])
    }

    fn u32(&mut self) -> Result<u32, RecordError> {
        Ok(u32::from_le_bytes(self.bytes()?))
    }

    fn u64(&mut self) -> Result<u64, RecordError> {
        Ok(u64::from_le_bytes(self.bytes()?))
    }

    fn f32(&mut self) -> Result<f32, RecordError> {
        Ok(f32::from_le_bytes(self.bytes()?))
    }

    fn flag(&mut self, what: &str) -> Result<bool, RecordError> {
        match self.u8()? {
            0 => Ok(false),
            1 => Ok(true),
            v => Err(self.corrupt(format!("{what} flag is {v}"))),
        }
    }

    /// Whether another record follows (false at a clean end of file).
    fn more(&mut self) -> Result<bool, RecordError> {
        Ok(!self.inner.fill_buf().map_err(io(self.path))?.is_empty())
    }

    fn payload(&mut self) -> Result<Vec<u8>, RecordError> {
        let len = self.u32()? as usize;
        if len > MAX_PAYLOAD {
            return Err(self.corrupt(format!("a frame claims {len} bytes")));
        }
        let mut payload = vec![0u8; len];
        self.inner.read_exact(&mut payload).map_err(|e| self.corrupt(format!("ends inside a frame: {e}")))?;
        Ok(payload)
    }

    fn frame(&mut self) -> Result<(CameraHeader, Vec<u8>), RecordError> {
        let header = header_from_bytes(&self.bytes()?);
        Ok((header, self.payload()?))
    }

    fn tick_log(&mut self) -> Result<TickLog, RecordError> {
        let len = self.u32()? as usize;
        if len > 1 << 20 {
            return Err(self.corrupt(format!("config claims {len} bytes")));
        }
        let mut text = vec![0u8; len];
        self.inner.read_exact(&mut text).map_err(|e| self.corrupt(format!("ends inside the config: {e}")))?;
        let config_toml = String::from_utf8(text).map_err(|_| self.corrupt("config is not UTF-8"))?;
        let manifest_sha256 = self.bytes()?;
        let code = self.u8()?;
        let conv = conv_from_code(code).ok_or_else(|| self.corrupt(format!("convolution path code {code}")))?;
        let threads = self.u32()?;
        let known_k = if self.flag("known K")? {
            Some(Intrinsics { fx: self.f32()?, fy: self.f32()?, cx: self.f32()?, cy: self.f32()? })
        } else {
            None
        };
        let header = LogHeader { config_toml, manifest_sha256, conv, threads, known_k };
        let mut ticks = vec![];
        while self.more()? {
            ticks.push(self.tick()?);
        }
        Ok(TickLog { header, ticks })
    }

    fn tick(&mut self) -> Result<TickRecord, RecordError> {
        if &self.bytes::<4>()? != TICK_MAGIC {
            return Err(self.corrupt("a tick record does not start with TICK"));
        }
        let tick = self.u64()?;
        let now_ns = self.u64()?;
        let camera = Drained { received: self.flag("received")?, superseded: self.u64()?, drops: self.u64()? };
        // A new frame's payload follows the record's fixed part.
        let new_frame = match self.u8()? {
            0 => None,
            1 => Some(None),
            2 => Some(Some(header_from_bytes(&self.bytes()?))),
            v => return Err(self.corrupt(format!("tick {tick}: frame kind {v}"))),
        };
        let vehicle = if self.flag("vehicle")? {
            let speed_mps = self.f32()?;
            let code = self.u8()?;
            let command =
                *Command::ALL.get(code as usize).ok_or_else(|| self.corrupt(format!("command code {code}")))?;
            Some(VehicleInput { speed_mps, command, received_ns: self.u64()? })
        } else {
            None
        };
        let vehicle_malformed = self.u64()?;
        let lane_arrived = self.flag("lane")?;
        let overrun_ms = if self.flag("overrun")? { Some(self.f32()?) } else { None };
        let publish_failures = self.u64()?;
        let frame = match new_frame {
            None => FrameRecord::Absent,
            Some(None) => FrameRecord::Held,
            Some(Some(header)) => FrameRecord::New { header, payload: self.payload()? },
        };
        Ok(TickRecord {
            tick,
            now_ns,
            camera,
            frame,
            vehicle,
            vehicle_malformed,
            lane_arrived,
            overrun_ms,
            publish_failures,
        })
    }
}

/// The daemon's tick log writer: the loop hands over each tick's record without waiting; a
/// thread writes them. Frame payloads are copied into buffers that cycle between the two.
pub struct TickLogWriter {
    path: PathBuf,
    records: Option<mpsc::SyncSender<(TickRecord, Vec<u8>)>>,
    buffers: mpsc::Receiver<Vec<u8>>,
    thread: Option<std::thread::JoinHandle<Result<u64, RecordError>>>,
    stopped: bool,
}

/// Records in flight between the loop and the writer thread (a second of ticks at 20 Hz).
const IN_FLIGHT: usize = 20;
/// Frame buffers cycling between them.
const BUFFERS: usize = 8;

impl TickLogWriter {
    pub fn create(path: &Path, header: &LogHeader) -> Result<Self, RecordError> {
        let file = std::fs::File::create(path).map_err(io(path))?;
        let mut w = BufWriter::with_capacity(1 << 20, file);
        let mut head = vec![];
        encode_header(header, &mut head);
        w.write_all(&head).map_err(io(path))?;
        let (records_tx, records_rx) = mpsc::sync_channel::<(TickRecord, Vec<u8>)>(IN_FLIGHT);
        let (buffers_tx, buffers_rx) = mpsc::sync_channel::<Vec<u8>>(BUFFERS);
        for _ in 0..BUFFERS {
            buffers_tx.send(vec![]).expect("room for every buffer");
        }
        let p = path.to_owned();
        let thread = std::thread::Builder::new()
            .name("ppgeo-record".into())
            .spawn(move || {
                let mut fixed = Vec::with_capacity(256);
                let mut n = 0;
                while let Ok((record, payload)) = records_rx.recv() {
                    fixed.clear();
                    encode_tick(&record, payload.len(), &mut fixed);
                    w.write_all(&fixed).map_err(io(&p))?;
                    if matches!(record.frame, FrameRecord::New { .. }) {
                        w.write_all(&payload).map_err(io(&p))?;
                    }
                    let _ = buffers_tx.try_send(payload);
                    n += 1;
                }
                w.flush().map_err(io(&p))?;
                Ok(n)
            })
            .map_err(io(path))?;
        Ok(TickLogWriter {
            path: path.into(),
            records: Some(records_tx),
            buffers: buffers_rx,
            thread: Some(thread),
            stopped: false,
        })
    }

    /// Hand over one tick (`payload`: the new sample's bytes when `record.frame` is `New`, whose
    /// own payload field is left empty). Never waits: if the writer is behind, the log ends here.
    pub fn log(&mut self, record: TickRecord, payload: &[u8]) {
        if self.stopped {
            return;
        }
        let Ok(mut buf) = self.buffers.try_recv() else {
            return self.stop("the disk is slower than the camera's frames");
        };
        buf.clear();
        if matches!(record.frame, FrameRecord::New { .. }) {
            buf.extend_from_slice(payload);
        }
        let sent = self.records.as_ref().is_some_and(|tx| tx.try_send((record, buf)).is_ok());
        if !sent {
            self.stop("the writer is behind or has failed");
        }
    }

    fn stop(&mut self, why: &str) {
        log::error!("tick log {}: stopped at this tick ({why}); it replays up to here", self.path.display());
        self.stopped = true;
        self.records = None;
    }

    /// Flush and close; the number of ticks written.
    pub fn finish(mut self) -> Result<u64, RecordError> {
        self.records = None;
        match self.thread.take().map(|t| t.join()) {
            Some(Ok(r)) => r,
            _ => Err(RecordError::Corrupt { path: self.path.clone(), what: "the writer thread panicked".into() }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("ppgeo-rec-{name}-{}", std::process::id()))
    }

    #[test]
    fn camera_recording_round_trips() {
        let path = scratch("camera");
        let h = CameraHeader {
            magic: crate::camera::MAGIC,
            version: 1,
            format: 1,
            width: 2,
            height: 1,
            stride: 6,
            reserved: 0,
            sequence: 9,
            timestamp_ns: 123,
        };
        let mut w = RecordingWriter::new(std::fs::File::create(&path).unwrap()).unwrap();
        w.write(&h, &[1, 2, 3, 4, 5, 6]).unwrap();
        w.write(&CameraHeader { sequence: 10, ..h }, &[7; 6]).unwrap();
        w.finish().unwrap();
        let frames = read_recording(&path).unwrap();
        assert_eq!(frames.len(), 2);
        assert_eq!(frames[0].0, h);
        assert_eq!(frames[1].1, vec![7; 6]);
        std::fs::write(&path, b"NOTAREC!....").unwrap();
        assert!(matches!(read(&path), Err(RecordError::NotARecording { .. })));
    }

    #[test]
    fn tick_log_round_trips_and_refuses_truncation() {
        let path = scratch("ticks");
        let header = LogHeader {
            config_toml: "[models]\n".into(),
            manifest_sha256: [7; 32],
            conv: ConvPath::Int8,
            threads: 2,
            known_k: Some(Intrinsics { fx: 1.5, fy: 2.5, cx: 3.5, cy: 4.5 }),
        };
        let h = CameraHeader {
            magic: crate::camera::MAGIC,
            version: 1,
            format: 0,
            width: 1,
            height: 1,
            stride: 3,
            reserved: 0,
            sequence: 4,
            timestamp_ns: 99,
        };
        let vehicle = Some(VehicleInput { speed_mps: 4.25, command: Command::Right, received_ns: 77 });
        let ticks = vec![
            TickRecord {
                tick: 0,
                now_ns: 100,
                camera: Drained::default(),
                frame: FrameRecord::Absent,
                vehicle: None,
                vehicle_malformed: 0,
                lane_arrived: false,
                overrun_ms: None,
                publish_failures: 0,
            },
            TickRecord {
                tick: 1,
                now_ns: 200,
                camera: Drained { received: true, superseded: 2, drops: 1 },
                frame: FrameRecord::New { header: h, payload: vec![9, 8, 7] },
                vehicle,
                vehicle_malformed: 3,
                lane_arrived: true,
                overrun_ms: Some(12.5),
                publish_failures: 5,
            },
            TickRecord {
                tick: 2,
                now_ns: 300,
                camera: Drained::default(),
                frame: FrameRecord::Held,
                vehicle,
                vehicle_malformed: 3,
                lane_arrived: false,
                overrun_ms: None,
                publish_failures: 0,
            },
        ];
        let mut w = TickLogWriter::create(&path, &header).unwrap();
        for t in &ticks {
            let payload = match &t.frame {
                FrameRecord::New { payload, .. } => payload.clone(),
                _ => vec![],
            };
            let mut record = t.clone();
            if let FrameRecord::New { payload, .. } = &mut record.frame {
                payload.clear();
            }
            w.log(record, &payload);
        }
        assert_eq!(w.finish().unwrap(), 3);
        let Recording::Ticks(log) = read(&path).unwrap() else { panic!("not a tick log") };
        assert_eq!(log.header, header);
        assert_eq!(log.ticks, ticks);
        assert_eq!(read_recording(&path).unwrap(), vec![(h, vec![9, 8, 7])]);

        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 3]).unwrap();
        assert!(matches!(read(&path), Err(RecordError::Corrupt { .. })), "a truncated log is refused");
    }
}
