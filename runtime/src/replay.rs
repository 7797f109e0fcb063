//! Recordings and replay. `ppgeo record` writes camera samples as they arrive; `ppgeo replay`
//! runs a recording or an image folder through the same engine as the daemon, on logical time,
//! and writes every message as a JSON line: byte-identical on every run.
//!
//! Recording format (little-endian): b"PPGEOREC", u32 version = 1, then per frame the 40-byte
//! CameraHeader, u32 payload length, payload bytes.

use std::io::{Read, Write};
use std::path::Path;

use crate::camera::{frame_from, CameraHeader};
use crate::config::Config;
use crate::engine::{Engine, FrameInput, VehicleInput};
use crate::messages::*;
use crate::outputs::Command;
use crate::pipeline::{GeometryLane, Policy};
use crate::preprocess::Preprocessor;
use crate::Manifest;

pub const REC_MAGIC: &[u8; 8] = b"PPGEOREC";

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

pub fn header_from_bytes(b: &[u8; 40]) -> CameraHeader {
    let u32_at = |i: usize| u32::from_le_bytes(b[i..i + 4].try_into().unwrap());
    let u16_at = |i: usize| u16::from_le_bytes(b[i..i + 2].try_into().unwrap());
    let u64_at = |i: usize| u64::from_le_bytes(b[i..i + 8].try_into().unwrap());
    CameraHeader { magic: u32_at(0), version: u16_at(4), format: u16_at(6), width: u32_at(8), height: u32_at(12),
                   stride: u32_at(16), reserved: u32_at(20), sequence: u64_at(24), timestamp_ns: u64_at(32) }
}

pub struct RecordingWriter<W: Write>(W);

impl<W: Write> RecordingWriter<W> {
    pub fn new(mut w: W) -> std::io::Result<Self> {
        w.write_all(REC_MAGIC)?;
        w.write_all(&1u32.to_le_bytes())?;
        Ok(RecordingWriter(w))
    }

    pub fn write(&mut self, h: &CameraHeader, payload: &[u8]) -> std::io::Result<()> {
        self.0.write_all(&header_bytes(h))?;
        self.0.write_all(&(payload.len() as u32).to_le_bytes())?;
        self.0.write_all(payload)
    }

    pub fn finish(mut self) -> std::io::Result<()> {
        self.0.flush()
    }
}

/// All frames of a recording, in order.
pub fn read_recording(path: &Path) -> Result<Vec<(CameraHeader, Vec<u8>)>, String> {
    let mut f = std::io::BufReader::new(std::fs::File::open(path).map_err(|e| format!("{}: {e}", path.display()))?);
    let mut magic = [0u8; 12];
    f.read_exact(&mut magic).map_err(|e| format!("{}: not a recording: {e}", path.display()))?;
    if &magic[..8] != REC_MAGIC || magic[8..] != 1u32.to_le_bytes() {
        return Err(format!("{}: not a ppgeo recording (bad magic or version)", path.display()));
    }
    let mut frames = vec![];
    loop {
        let mut h = [0u8; 40];
        match f.read_exact(&mut h) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Ok(frames),
            Err(e) => return Err(format!("{}: {e}", path.display())),
        }
        let mut len = [0u8; 4];
        f.read_exact(&mut len).map_err(|e| format!("{}: truncated: {e}", path.display()))?;
        let len = u32::from_le_bytes(len) as usize;
        if len > 1 << 28 {
            return Err(format!("{}: frame {} claims {len} bytes", path.display(), frames.len()));
        }
        let mut payload = vec![0u8; len];
        f.read_exact(&mut payload).map_err(|e| format!("{}: truncated: {e}", path.display()))?;
        frames.push((header_from_bytes(&h), payload));
    }
}

/// Image files of a folder (sorted by name) as RGB8 camera frames with sequence 0, 1, ...
pub fn frames_from_dir(dir: &Path, period_ns: u64) -> Result<Vec<(CameraHeader, Vec<u8>)>, String> {
    let names = image_files(dir)?;
    if names.is_empty() {
        return Err(format!("{}: no .jpg/.jpeg/.png images", dir.display()));
    }
    names.iter().enumerate().map(|(i, p)| {
        let img = image::open(p).map_err(|e| format!("{}: {e}", p.display()))?.to_rgb8();
        let (w, h) = img.dimensions();
        let header = CameraHeader { magic: crate::camera::MAGIC, version: 1, format: 0, width: w, height: h, stride: w * 3,
                                    reserved: 0, sequence: i as u64, timestamp_ns: (i as u64 + 1) * period_ns };
        Ok((header, img.into_raw()))
    }).collect()
}

/// The .jpg/.jpeg/.png files of `dir`, in name order (possibly none).
pub fn image_files(dir: &Path) -> Result<Vec<std::path::PathBuf>, String> {
    let mut names: Vec<_> = std::fs::read_dir(dir).map_err(|e| format!("{}: {e}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| matches!(p.extension().and_then(|x| x.to_str()).map(|x| x.to_ascii_lowercase()).as_deref(), Some("jpg" | "jpeg" | "png")))
        .collect();
    names.sort();
    Ok(names)
}

/// The input of `ppgeo replay` and `ppgeo calib`: an image folder (timestamps `period_ns` apart)
/// or a recording, exactly one of them.
pub fn load_frames(frames: Option<&Path>, recording: Option<&Path>, period_ns: u64) -> Result<Vec<(CameraHeader, Vec<u8>)>, String> {
    match (frames, recording) {
        (Some(d), None) => frames_from_dir(d, period_ns),
        (None, Some(r)) => read_recording(r),
        _ => Err("give --frames DIR or --recording FILE".into()),
    }
}

/// Run `frames` through the engine on logical time; one JSON line per message into `out`.
/// Tick i happens at the capture time of frame i, with the given constant vehicle state.
pub fn replay(config: &Config, frames: &[(CameraHeader, Vec<u8>)], speed_mps: f32, command: Command,
              out: &mut dyn Write) -> Result<u64, String> {
    let models = Path::new(&config.models.dir);
    let manifest = Manifest::load(models).map_err(|e| e.to_string())?;
    let threads = config.compute(config.models.threads, &manifest);
    let policy = Policy::load(&manifest, threads).map_err(|e| e.to_string())?;
    let mut lane = if config.rate.lane_every > 0 {
        let k = crate::calibration::known_k(&config.perception.calibration_file, &manifest.preprocessing)?;
        Some(GeometryLane::load(&manifest, threads).map_err(|e| e.to_string())?.with_photometric_check(config.perception.photometric_every, k))
    } else {
        None
    };
    let pre = Preprocessor::new(&manifest.preprocessing);
    let mut prev = vec![0.0f32; pre.output_len()];
    let mut have_prev = false;
    let mut engine = Engine::new(config, pre, policy, manifest.untrained);
    let mut buf: Buffer = [0; MAX_MESSAGE_BYTES];
    let line = |bytes: &[u8], out: &mut dyn Write| -> Result<(), String> {
        out.write_all(bytes).and_then(|_| out.write_all(b"\n")).map_err(|e| format!("write: {e}"))
    };
    let constant = || 0u64;
    let mut last_seq = None;
    for (tick, (h, payload)) in frames.iter().enumerate() {
        let now = h.timestamp_ns;
        engine.counters.frames_received += 1;
        if let Some(l) = last_seq {
            if h.sequence > l + 1 {
                engine.counters.frame_drops += h.sequence - l - 1;
            }
        }
        last_seq = Some(h.sequence);
        let frame = match frame_from(h, payload) {
            Ok(view) => FrameInput::Frame { view, sequence: h.sequence, capture_ns: h.timestamp_ns },
            Err(e) => {
                engine.counters.malformed_frames += 1;
                FrameInput::Malformed(e)
            }
        };
        if lane.is_some() {
            prev.copy_from_slice(engine.policy.image());
        }
        let vehicle = Some(VehicleInput { speed_mps, command, received_ns: now });
        let msgs = engine.tick(tick as u64, now, frame, vehicle, &constant);
        line(encode(&msgs.control, &mut buf), out)?;
        if let Some(t) = &msgs.trajectory {
            line(encode(t, &mut buf), out)?;
        }
        if let Some(e) = &msgs.ego_motion {
            line(encode(e, &mut buf), out)?;
        }
        if let Some(lane) = lane.as_mut() {
            if msgs.policy_ran && have_prev && tick as u64 % config.rate.lane_every as u64 == 0 {
                engine.counters.lane_runs += 1;
                let l = lane.run(&prev, engine.policy.image()).map_err(|e| e.to_string())?;
                engine.lane_result(&l);
                if let Ok(m) = l.motion {
                    line(encode(&engine.ego_msg(msgs.control.stamp, &m, Some(&l)), &mut buf), out)?;
                }
            }
        }
        have_prev = msgs.policy_ran;
        let mut health = msgs.health;
        health.counters = engine.counters;
        line(encode(&health, &mut buf), out)?;
    }
    Ok(frames.len() as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recording_round_trips() {
        let dir = std::env::temp_dir().join(format!("ppgeo-rec-{}", std::process::id()));
        let h = CameraHeader { magic: crate::camera::MAGIC, version: 1, format: 1, width: 2, height: 1, stride: 6,
                               reserved: 0, sequence: 9, timestamp_ns: 123 };
        let mut w = RecordingWriter::new(std::fs::File::create(&dir).unwrap()).unwrap();
        w.write(&h, &[1, 2, 3, 4, 5, 6]).unwrap();
        w.write(&CameraHeader { sequence: 10, ..h }, &[7; 6]).unwrap();
        w.finish().unwrap();
        let frames = read_recording(&dir).unwrap();
        assert_eq!(frames.len(), 2);
        assert_eq!(frames[0].0, h);
        assert_eq!(frames[1].1, vec![7; 6]);
        std::fs::write(&dir, b"NOTAREC!....").unwrap();
        assert!(read_recording(&dir).unwrap_err().contains("not a ppgeo recording"));
    }
}
