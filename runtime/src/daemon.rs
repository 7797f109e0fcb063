//! `ppgeo run`: the fixed-rate loop on the vehicle. Camera frames from iceoryx2 (read in place),
//! vehicle state from zenoh, policy every tick, PoseNet/DepthNet lane on another thread every N
//! ticks, outputs to zenoh. Absolute deadlines on CLOCK_MONOTONIC; SIGINT/SIGTERM stop it cleanly.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;

use crate::bus::{self, Outputs};
use crate::camera::{frame_from, CameraSample, CameraSubscriber};
use crate::clock::{monotonic_ns, realtime_setup, sleep_until_ns};
use crate::config::Config;
use crate::engine::{Engine, FrameInput, TickMessages};
use crate::messages::*;
use crate::pipeline::{GeometryLane, LaneOutput, Policy};
use crate::preprocess::Preprocessor;
use crate::Manifest;

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

pub fn install_signal_handlers() {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
}

pub fn stop_requested() -> bool {
    STOP.load(Ordering::SeqCst)
}

struct LaneJob {
    tick: u64,
    stamp: Stamp,
    prev: Box<[f32]>,
    cur: Box<[f32]>,
}

struct LaneDone {
    job: LaneJob,
    out: Result<LaneOutput, String>,
}

/// Run until a signal arrives or `max_ticks` (if given) have passed.
pub fn run(config: &Config, max_ticks: Option<u64>) -> Result<(), String> {
    let models = std::path::Path::new(&config.models.dir);
    let manifest = Manifest::load(models).map_err(|e| e.to_string())?;
    let threads = config.compute(config.models.threads, &manifest);
    let policy = Policy::load(&manifest, threads).map_err(|e| e.to_string())?;
    let lane = if config.rate.lane_every > 0 {
        let k = crate::calibration::known_k(&config.perception.calibration_file, &manifest.preprocessing)?;
        Some(GeometryLane::load(&manifest, config.compute(1, &manifest)).map_err(|e| e.to_string())?
            .with_photometric_check(config.perception.photometric_every, k))
    } else {
        None
    };
    if manifest.untrained {
        log::warn!("models in {} are UNTRAINED (seeded random weights): outputs are meaningless", models.display());
    }
    let preprocessor = Preprocessor::new(&manifest.preprocessing);
    let input_len = preprocessor.output_len();
    let mut engine = Engine::new(config, preprocessor, policy, manifest.untrained);

    let camera = CameraSubscriber::open(&config.camera.iceoryx_prefix, &config.camera.service)?;
    let session = bus::open_session(&config.zenoh)?;
    let outputs = Outputs::declare(&session, &config.zenoh.prefix)?;
    let (vehicle, _vehicle_sub) = bus::subscribe_vehicle_state(&session, &config.zenoh.prefix)?;

    // The lane thread: its own networks, fed by a one-slot channel so the loop never waits.
    let (lane_tx, lane_rx) = mpsc::sync_channel::<LaneJob>(1);
    let (done_tx, done_rx) = mpsc::sync_channel::<LaneDone>(1);
    let mut spare: Option<LaneJob> = None;
    let lane_thread = lane.map(|mut lane| {
        spare = Some(LaneJob { tick: 0, stamp: Stamp { tick: 0, frame_seq: None, capture_ns: None, publish_ns: 0 },
                               prev: vec![0.0; input_len].into(), cur: vec![0.0; input_len].into() });
        let cpu = config.rate.lane_cpu;
        std::thread::Builder::new().name("ppgeo-lane".into()).spawn(move || {
            for w in realtime_setup("lane", cpu, 0) {
                log::warn!("{w}");
            }
            while let Ok(job) = lane_rx.recv() {
                let out = lane.run(&job.prev, &job.cur).map_err(|e| e.to_string());
                if done_tx.send(LaneDone { job, out }).is_err() {
                    return;
                }
            }
        }).expect("spawn lane thread")
    });

    for w in realtime_setup("policy", config.rate.policy_cpu, config.rate.realtime_priority) {
        log::warn!("{w}");
    }
    log::info!("running at {} Hz ({} thread(s), convolutions {:?}): camera {:?} (prefix {}), outputs {}/*, lane every {} ticks",
        config.rate.rate_hz, threads.threads.0, threads.conv, config.camera.service, config.camera.iceoryx_prefix, config.zenoh.prefix, config.rate.lane_every);

    let period = config.period_ns();
    let mut prev_input = vec![0.0f32; input_len];
    let mut have_prev = false;
    let mut held: Option<CameraSample> = None;
    let mut last_seq: Option<u64> = None;
    let mut buf: Buffer = [0; MAX_MESSAGE_BYTES];
    let start = monotonic_ns() + period;
    let mut tick = 0u64;
    // Deadline slots: slot k starts at start + k*period. After an overrun the loop resumes at the
    // next future slot instead of running late ticks back to back (they are counted as overruns).
    let mut slot = 0u64;
    let clock = || monotonic_ns();
    while !stop_requested() && max_ticks.is_none_or(|m| tick < m) {
        let now = monotonic_ns();
        if now > start + slot * period {
            slot = (now - start).div_ceil(period);
        }
        let deadline = start + slot * period;
        slot += 1;
        sleep_until_ns(deadline);
        let t_start = monotonic_ns();

        // Newest camera frame; older ones are released inside drain.
        let before = held.as_ref().map(|s| s.user_header().sequence);
        match camera.drain(&mut held, &mut last_seq) {
            Ok(d) => {
                engine.counters.frames_superseded += d.superseded;
                engine.counters.frame_drops += d.drops;
            }
            Err(e) => log::error!("{e}"),
        }
        if held.as_ref().map(|s| s.user_header().sequence) != before && held.is_some() {
            engine.counters.frames_received += 1;
        }
        let frame = match &held {
            None => FrameInput::Absent,
            Some(s) => match frame_from(s.user_header(), s.payload()) {
                Err(e) => FrameInput::Malformed(e),
                Ok(view) => FrameInput::Frame { view, sequence: s.user_header().sequence, capture_ns: s.user_header().timestamp_ns },
            },
        };
        // A malformed sample is released right after its tick (below), so each one is seen once.
        let malformed = matches!(frame, FrameInput::Malformed(_));
        if malformed {
            engine.counters.malformed_frames += 1;
        }
        let vehicle_now = vehicle.lock().unwrap_or_else(|p| p.into_inner()).latest;
        if config.rate.lane_every > 0 {
            prev_input.copy_from_slice(engine.policy.image()); // last tick's input, for PoseNet
        }
        let mut msgs: TickMessages = engine.tick(tick, t_start, frame, vehicle_now, &clock);
        // A malformed frame is dropped at once: it is reported once, then the camera is absent
        // until a valid frame arrives.
        if malformed {
            held = None;
        }

        // Lane: hand over (prev, cur) without waiting; collect results of earlier hand-overs.
        if let Ok(done) = done_rx.try_recv() {
            engine.counters.lane_runs += 1;
            if let Ok(l) = &done.out {
                engine.lane_result(l);
            }
            match &done.out {
                Ok(l) => match l.motion {
                    Ok(m) => {
                        let mut stamp = done.job.stamp;
                        stamp.publish_ns = monotonic_ns();
                        let msg = engine.ego_msg(stamp, &m, Some(l));
                        bus::put(&outputs.ego_motion, encode(&msg, &mut buf));
                    }
                    Err(e) => {
                        msgs.health.state = msgs.health.state.max_with(HealthState::Degraded);
                        msgs.health.reason = Reason::LaneOutputInvalid;
                        msgs.health.detail = detail(e);
                    }
                },
                Err(e) => log::error!("lane: {e}"),
            }
            spare = Some(done.job);
        }
        let lane_due = config.rate.lane_every > 0 && tick % config.rate.lane_every as u64 == 0;
        if lane_due && msgs.policy_ran && have_prev {
            match spare.take() {
                Some(mut job) => {
                    job.tick = tick;
                    job.stamp = msgs.control.stamp;
                    job.prev.copy_from_slice(&prev_input);
                    job.cur.copy_from_slice(engine.policy.image());
                    if let Err(mpsc::TrySendError::Full(job) | mpsc::TrySendError::Disconnected(job)) = lane_tx.try_send(job) {
                        spare = Some(job);
                        engine.counters.lane_skipped += 1;
                    }
                }
                None => engine.counters.lane_skipped += 1,
            }
        }
        have_prev = msgs.policy_ran;

        let t_end = monotonic_ns();
        let lateness = t_end.saturating_sub(deadline + period);
        if t_end > deadline + period {
            engine.overrun(&mut msgs, lateness as f32 / 1e6);
        }
        msgs.health.latency = Some(Latency {
            preprocess_ms: msgs.preprocess_ns as f32 / 1e6,
            inference_ms: msgs.inference_ns as f32 / 1e6,
            tick_ms: (t_end - t_start) as f32 / 1e6,
            lateness_ms: t_start.saturating_sub(deadline) as f32 / 1e6,
        });
        msgs.health.counters = engine.counters;
        let publish_ns = monotonic_ns();
        msgs.control.stamp.publish_ns = publish_ns;
        bus::put(&outputs.control, encode(&msgs.control, &mut buf));
        if let Some(t) = &mut msgs.trajectory {
            t.stamp.publish_ns = publish_ns;
            bus::put(&outputs.trajectory, encode(t, &mut buf));
        }
        if let Some(e) = &mut msgs.ego_motion {
            e.stamp.publish_ns = publish_ns;
            bus::put(&outputs.ego_motion, encode(e, &mut buf));
        }
        msgs.health.stamp.publish_ns = publish_ns;
        bus::put(&outputs.health, encode(&msgs.health, &mut buf));
        tick += 1;
    }

    // Leave the vehicle in the safe state, and say why.
    let f = config.failsafe;
    let stamp = Stamp { tick, frame_seq: None, capture_ns: None, publish_ns: monotonic_ns() };
    let control = ControlMsg { kind: "control", schema: SCHEMA, stamp, steer: f.steer, throttle: f.throttle, brake: f.brake,
        pred_speed: None, command: Default::default(), failsafe: true, reason: Reason::Shutdown, untrained: manifest.untrained };
    bus::put(&outputs.control, encode(&control, &mut buf));
    let health = HealthMsg { kind: "health", schema: SCHEMA, stamp, state: HealthState::Failsafe, reason: Reason::Shutdown,
        detail: detail("daemon stopping"), frame_age_ms: None, vehicle_state_age_ms: None, counters: engine.counters,
        latency: None, photometric: None, untrained: manifest.untrained };
    bus::put(&outputs.health, encode(&health, &mut buf));
    drop(lane_tx);
    if let Some(t) = lane_thread {
        let _ = t.join();
    }
    log::info!("stopped after {tick} ticks: {:?}", engine.counters);
    Ok(())
}

impl HealthState {
    /// The worse of two states.
    pub fn max_with(self, other: HealthState) -> HealthState {
        let rank = |s: HealthState| match s { HealthState::Ok => 0, HealthState::Degraded => 1, HealthState::Failsafe => 2 };
        if rank(other) > rank(self) { other } else { self }
    }
}
