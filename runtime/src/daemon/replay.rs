//! `ppgeo replay`: inputs through the tick driver on logical time, every message written as a
//! JSON line in the order the daemon publishes them.
//!
//! - A tick log (`ppgeo run --record`) replays the live run: the same config, models and
//!   convolution path, each tick with the frame, vehicle state, lane arrivals, overrun and publish
//!   failures the live tick had. Every field that does not depend on the wall clock (`publish_ns`
//!   and `latency`) equals what the daemon published.
//! - Camera frames (an image folder or a camera recording) replay one frame a tick at the frame's
//!   capture time, with a constant vehicle state, the lane's result back in the next tick.
//!
//! Both are byte-identical on every run.

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::camera::{frame_from, CameraHeader, Drained};
use crate::config::Config;
use crate::driver::{self, Driver, TickInput};
use crate::engine::{FrameInput, TickMessages, VehicleInput};
use crate::lane::InlineLane;
use crate::messages::*;
use crate::model::{Compute, Threads};
use crate::outputs::Command;
use crate::record::{FrameRecord, TickLog};
use crate::Manifest;

use super::DaemonError;

/// Image files of a folder (sorted by name) as RGB8 camera frames with sequence 0, 1, ...
pub fn frames_from_dir(dir: &Path, period_ns: u64) -> Result<Vec<(CameraHeader, Vec<u8>)>, String> {
    let names = image_files(dir)?;
    if names.is_empty() {
        return Err(format!("{}: no .jpg/.jpeg/.png images", dir.display()));
    }
    names
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let img = image::open(p).map_err(|e| format!("{}: {e}", p.display()))?.to_rgb8();
            let (w, h) = img.dimensions();
            let header = CameraHeader {
                magic: crate::camera::MAGIC,
                version: 1,
                format: 0,
                width: w,
                height: h,
                stride: w * 3,
                reserved: 0,
                sequence: i as u64,
                timestamp_ns: (i as u64 + 1) * period_ns,
            };
            Ok((header, img.into_raw()))
        })
        .collect()
}

/// The .jpg/.jpeg/.png files of `dir`, in name order (possibly none).
pub fn image_files(dir: &Path) -> Result<Vec<PathBuf>, String> {
    let mut names: Vec<_> = std::fs::read_dir(dir)
        .map_err(|e| format!("{}: {e}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            matches!(
                p.extension().and_then(|x| x.to_str()).map(|x| x.to_ascii_lowercase()).as_deref(),
                Some("jpg" | "jpeg" | "png")
            )
        })
        .collect();
    names.sort();
    Ok(names)
}

/// The input of `ppgeo calib`: an image folder (timestamps `period_ns` apart) or a recording
/// (its frames), exactly one of them.
pub fn load_frames(
    frames: Option<&Path>,
    recording: Option<&Path>,
    period_ns: u64,
) -> Result<Vec<(CameraHeader, Vec<u8>)>, String> {
    match (frames, recording) {
        (Some(d), None) => frames_from_dir(d, period_ns),
        (None, Some(r)) => crate::record::read_recording(r).map_err(|e| e.to_string()),
        _ => Err("give --frames DIR or --recording FILE".into()),
    }
}

fn write_line(out: &mut dyn Write, bytes: &[u8]) -> std::io::Result<()> {
    out.write_all(bytes).and_then(|_| out.write_all(b"\n"))
}

fn write_tick(msgs: &TickMessages, buf: &mut Buffer, out: &mut dyn Write) -> std::io::Result<()> {
    let mut line = |bytes: &[u8]| write_line(out, bytes);
    line(encode(&msgs.control, buf))?;
    if let Some(t) = &msgs.trajectory {
        line(encode(t, buf))?;
    }
    for e in [&msgs.ego_motion, &msgs.lane_ego_motion].into_iter().flatten() {
        line(encode(e, buf))?;
    }
    line(encode(&msgs.health, buf))
}

fn write_error(source: std::io::Error) -> DaemonError {
    DaemonError::Io { what: "writing the replay's output".into(), source }
}

/// Timing in replay: a constant, so that outputs do not depend on the machine's speed.
fn logical_clock() -> u64 {
    0
}

/// Camera frames one a tick, at each frame's capture time, with a constant vehicle state.
pub fn replay_frames(
    config: &Config,
    frames: &[(CameraHeader, Vec<u8>)],
    speed_mps: f32,
    command: Command,
    out: &mut dyn Write,
) -> Result<u64, DaemonError> {
    let manifest = Manifest::load(Path::new(&config.models.dir))?;
    let compute = config.compute(config.models.threads, &manifest);
    let known_k = crate::calibration::known_k(&config.perception.calibration_file, &manifest.preprocessing)
        .map_err(DaemonError::Config)?;
    let loaded = driver::load(config, &manifest, compute, known_k)?;
    let mut driver = Driver::new(loaded.engine, loaded.lane.map(InlineLane::new), config.rate.lane_every);
    let mut buf: Buffer = [0; MAX_MESSAGE_BYTES];
    let mut last_seq = None;
    for (h, payload) in frames {
        let drops = last_seq.map_or(0, |l: u64| h.sequence.saturating_sub(l + 1));
        last_seq = Some(h.sequence);
        let frame = match frame_from(h, payload) {
            Ok(view) => FrameInput::Frame { view, sequence: h.sequence, capture_ns: h.timestamp_ns },
            Err(e) => FrameInput::Malformed(e),
        };
        let now_ns = h.timestamp_ns;
        let input = TickInput {
            now_ns,
            frame,
            camera: Drained { received: true, superseded: 0, drops },
            vehicle: Some(VehicleInput { speed_mps, command, received_ns: now_ns }),
            vehicle_malformed: 0,
        };
        let mut msgs = driver.tick(input, &logical_clock);
        driver.finish(&mut msgs, None, 0);
        write_tick(&msgs, &mut buf, out).map_err(write_error)?;
    }
    Ok(driver.ticks())
}

/// A live run's tick log, with the config, models and convolution path it recorded (`models_dir`
/// overrides where the models are; they must be the same export). Ends with the shutdown
/// messages when the log ends.
pub fn replay_log(log: &TickLog, models_dir: Option<&Path>, out: &mut dyn Write) -> Result<u64, DaemonError> {
    let h = &log.header;
    let mut config =
        Config::parse(&h.config_toml, "the tick log's config").map_err(|e| DaemonError::Config(e.to_string()))?;
    if let Some(dir) = models_dir {
        config.models.dir = dir.display().to_string();
    }
    let dir = PathBuf::from(&config.models.dir);
    let manifest = Manifest::load(&dir)?;
    let mismatch = |what: String| DaemonError::Replay { tick: 0, what };
    if crate::record::manifest_sha256(&dir)? != h.manifest_sha256 {
        return Err(mismatch(format!(
            "{} holds other models than the recording was made with (manifest.json differs): \
            give --models with the export the daemon ran",
            dir.display()
        )));
    }
    if !h.conv.available() {
        return Err(mismatch(format!(
            "recorded with convolutions {:?}, which this CPU cannot run: replay on a machine \
            with the same kernels",
            h.conv
        )));
    }
    let compute = Compute { threads: Threads(h.threads as usize), conv: h.conv };
    let loaded = driver::load(&config, &manifest, compute, h.known_k)?;
    let mut driver = Driver::new(loaded.engine, loaded.lane.map(InlineLane::new), config.rate.lane_every);
    let mut buf: Buffer = [0; MAX_MESSAGE_BYTES];
    let mut held: Option<(&CameraHeader, &[u8])> = None;
    for rec in &log.ticks {
        let fail = |what: String| DaemonError::Replay { tick: rec.tick, what };
        if rec.tick != driver.ticks() {
            return Err(fail(format!("the log jumps from tick {} to {}", driver.ticks(), rec.tick)));
        }
        match &rec.frame {
            FrameRecord::Absent => held = None,
            FrameRecord::Held if held.is_none() => return Err(fail("a held frame with none received before".into())),
            FrameRecord::Held => {}
            FrameRecord::New { header, payload } => held = Some((header, payload.as_slice())),
        }
        let frame = match held {
            None => FrameInput::Absent,
            Some((hd, payload)) => match frame_from(hd, payload) {
                Ok(view) => FrameInput::Frame { view, sequence: hd.sequence, capture_ns: hd.timestamp_ns },
                Err(e) => FrameInput::Malformed(e),
            },
        };
        if matches!(frame, FrameInput::Malformed(_)) {
            held = None; // as live: a malformed sample is released after its tick
        }
        if let Some(lane) = driver.lane_mut() {
            if rec.lane_arrived && !lane.in_flight() {
                return Err(fail("the log has a lane result back with no job in flight".into()));
            }
            lane.release_next_poll(rec.lane_arrived);
        }
        let input = TickInput {
            now_ns: rec.now_ns,
            frame,
            camera: rec.camera,
            vehicle: rec.vehicle,
            vehicle_malformed: rec.vehicle_malformed,
        };
        let mut msgs = driver.tick(input, &logical_clock);
        if msgs.lane_arrived != rec.lane_arrived {
            return Err(fail("the lane result did not come back as recorded".into()));
        }
        driver.finish(&mut msgs, rec.overrun_ms, rec.publish_failures);
        write_tick(&msgs, &mut buf, out).map_err(write_error)?;
    }
    let end_ns = log.ticks.last().map_or(0, |t| t.now_ns);
    let (control, health) = driver.shutdown(end_ns);
    write_line(out, encode(&control, &mut buf)).map_err(write_error)?;
    write_line(out, encode(&health, &mut buf)).map_err(write_error)?;
    Ok(driver.ticks())
}
