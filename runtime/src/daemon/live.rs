//! `ppgeo run`: the fixed-rate loop on the vehicle. Only what is live lives here: the clock
//! (absolute deadlines on CLOCK_MONOTONIC, overruns), draining the camera (iceoryx2 samples read
//! in place), reading the vehicle state (zenoh), publishing, and optionally the tick log. What
//! each tick publishes is decided by the tick driver, the same code replay runs.

use std::path::{Path, PathBuf};

use super::DaemonError;
use crate::bus::{self, Outputs};
use crate::camera::{frame_from, CameraSample, CameraSubscriber};
use crate::clock::{monotonic_ns, realtime_setup, sleep_until_ns};
use crate::config::Config;
use crate::driver::{self, Driver, TickInput};
use crate::engine::{FrameInput, TickMessages};
use crate::lane::ThreadLane;
use crate::messages::*;
use crate::record::{FrameRecord, LogHeader, TickLogWriter, TickRecord};
use crate::Manifest;

#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    /// Stop after this many ticks (default: until SIGINT/SIGTERM).
    pub max_ticks: Option<u64>,
    /// Write a tick log here, for `ppgeo replay --recording`.
    pub record: Option<PathBuf>,
}

/// Run until a signal arrives or `max_ticks` have passed.
pub fn run(config: &Config, opts: &RunOptions) -> Result<(), DaemonError> {
    let models = Path::new(&config.models.dir);
    let manifest = Manifest::load(models)?;
    let compute = config.compute(config.models.threads, &manifest);
    let known_k = crate::calibration::known_k(&config.perception.calibration_file, &manifest.preprocessing)
        .map_err(DaemonError::Config)?;
    if manifest.untrained {
        log::warn!("models in {} are UNTRAINED (seeded random weights): outputs are meaningless", models.display());
    }
    let mut log_writer = match &opts.record {
        Some(path) => {
            let header = LogHeader {
                config_toml: toml::to_string(config)
                    .map_err(|e| DaemonError::Config(format!("config as TOML: {e}")))?,
                manifest_sha256: crate::record::manifest_sha256(models)?,
                conv: compute.conv,
                threads: compute.threads.0 as u32,
                known_k,
            };
            Some(TickLogWriter::create(path, &header)?)
        }
        None => None,
    };
    let loaded = driver::load(config, &manifest, compute, known_k)?;
    let input_len = loaded.engine.policy.image().len();
    let lane = match loaded.lane {
        Some(l) => Some(
            ThreadLane::spawn(l, input_len, config.rate.lane_cpu)
                .map_err(|source| DaemonError::Io { what: "cannot start the lane thread".into(), source })?,
        ),
        None => None,
    };
    let mut driver = Driver::new(loaded.engine, lane, config.rate.lane_every);

    let camera = CameraSubscriber::open(&config.camera.iceoryx_prefix, &config.camera.service)?;
    let session = bus::open_session(&config.zenoh)?;
    let outputs = Outputs::declare(&session, &config.zenoh.prefix)?;
    let (vehicle, _vehicle_sub) = bus::subscribe_vehicle_state(&session, &config.zenoh.prefix)?;

    for w in realtime_setup("policy", config.rate.policy_cpu, config.rate.realtime_priority) {
        log::warn!("{w}");
    }
    log::info!("running at {} Hz ({} thread(s), convolutions {:?}): camera {:?} (prefix {}), outputs {}/*, lane every {} ticks{}",
        config.rate.rate_hz, compute.threads.0, compute.conv, config.camera.service, config.camera.iceoryx_prefix,
        config.zenoh.prefix, config.rate.lane_every,
        opts.record.as_ref().map(|p| format!(", tick log {}", p.display())).unwrap_or_default());

    let period = config.period_ns();
    let mut held: Option<CameraSample> = None;
    let mut last_seq: Option<u64> = None;
    let mut buf: Buffer = [0; MAX_MESSAGE_BYTES];
    let mut publish_failures = 0u64;
    let start = monotonic_ns() + period;
    // Deadline slots: slot k starts at start + k*period. After an overrun the loop resumes at the
    // next future slot instead of running late ticks back to back (they are counted as overruns).
    let mut slot = 0u64;
    let clock = || monotonic_ns();
    while !super::stop_requested() && opts.max_ticks.is_none_or(|m| driver.ticks() < m) {
        let now = monotonic_ns();
        if now > start + slot * period {
            slot = (now - start).div_ceil(period);
        }
        let deadline = start + slot * period;
        slot += 1;
        sleep_until_ns(deadline);
        let t_start = monotonic_ns();

        // Newest camera frame; older ones are released inside drain.
        let drained = camera.drain(&mut held, &mut last_seq).unwrap_or_else(|e| {
            log::error!("{e}");
            Default::default()
        });
        let frame = match &held {
            None => FrameInput::Absent,
            Some(s) => match frame_from(s.user_header(), s.payload()) {
                Err(e) => FrameInput::Malformed(e),
                Ok(view) => FrameInput::Frame {
                    view,
                    sequence: s.user_header().sequence,
                    capture_ns: s.user_header().timestamp_ns,
                },
            },
        };
        let malformed = matches!(frame, FrameInput::Malformed(_));
        let (vehicle_now, vehicle_malformed) = {
            let v = vehicle.lock().unwrap_or_else(|p| p.into_inner());
            (v.latest, v.malformed)
        };
        let input = TickInput { now_ns: t_start, frame, camera: drained, vehicle: vehicle_now, vehicle_malformed };
        let mut msgs: TickMessages = driver.tick(input, &clock);

        let t_end = monotonic_ns();
        let overrun_ms = (t_end > deadline + period).then(|| (t_end - deadline - period) as f32 / 1e6);
        let failures_before = std::mem::take(&mut publish_failures);
        driver.finish(&mut msgs, overrun_ms, failures_before);
        msgs.health.latency = Some(Latency {
            preprocess_ms: msgs.preprocess_ns as f32 / 1e6,
            inference_ms: msgs.inference_ns as f32 / 1e6,
            tick_ms: (t_end - t_start) as f32 / 1e6,
            lateness_ms: t_start.saturating_sub(deadline) as f32 / 1e6,
        });
        publish_failures += publish(&outputs, &mut msgs, monotonic_ns(), &mut buf);

        if let Some(w) = log_writer.as_mut() {
            let (frame, payload) = match (&held, drained.received) {
                (None, _) => (FrameRecord::Absent, &[][..]),
                (Some(_), false) => (FrameRecord::Held, &[][..]),
                (Some(s), true) => (FrameRecord::New { header: *s.user_header(), payload: vec![] }, s.payload()),
            };
            let record = TickRecord {
                tick: msgs.control.stamp.tick,
                now_ns: t_start,
                camera: drained,
                frame,
                vehicle: vehicle_now,
                vehicle_malformed,
                lane_arrived: msgs.lane_arrived,
                overrun_ms,
                publish_failures: failures_before,
            };
            w.log(record, payload);
        }
        // A malformed sample is released after its tick: it is reported once, then the camera
        // is absent until a valid frame arrives.
        if malformed {
            held = None;
        }
    }

    // Leave the vehicle in the safe state, and say why.
    let (control, health) = driver.shutdown(monotonic_ns());
    let ok =
        bus::put(&outputs.control, encode(&control, &mut buf)) & bus::put(&outputs.health, encode(&health, &mut buf));
    if !ok {
        log::error!("could not publish the shutdown failsafe control");
    }
    let ticks = driver.ticks();
    let counters = driver.counters();
    drop(driver); // stops and joins the lane thread
    if let Some(w) = log_writer {
        match w.finish() {
            Ok(n) => log::info!("tick log: {n} ticks in {}", opts.record.as_ref().expect("set").display()),
            Err(e) => log::error!("tick log: {e}"),
        }
    }
    log::info!("stopped after {ticks} ticks: {counters:?}");
    Ok(())
}

/// Publish a tick's messages, restamped with the publication time; the number of failed puts.
fn publish(outputs: &Outputs, msgs: &mut TickMessages, publish_ns: u64, buf: &mut Buffer) -> u64 {
    let mut failed = 0;
    let mut put =
        |publisher: &zenoh::pubsub::Publisher<'static>, bytes: &[u8]| failed += !bus::put(publisher, bytes) as u64;
    msgs.control.stamp.publish_ns = publish_ns;
    put(&outputs.control, encode(&msgs.control, buf));
    if let Some(t) = &mut msgs.trajectory {
        t.stamp.publish_ns = publish_ns;
        put(&outputs.trajectory, encode(t, buf));
    }
    for e in [&mut msgs.ego_motion, &mut msgs.lane_ego_motion].into_iter().flatten() {
        e.stamp.publish_ns = publish_ns;
        put(&outputs.ego_motion, encode(e, buf));
    }
    msgs.health.stamp.publish_ns = publish_ns;
    put(&outputs.health, encode(&msgs.health, buf));
    failed
}
