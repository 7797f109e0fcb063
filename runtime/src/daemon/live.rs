//! `ppgeo run`: the fixed-rate loop on the vehicle. Only what is live lives here: the clock
//! (absolute deadlines on CLOCK_MONOTONIC, overruns), draining the camera (iceoryx2 samples read
//! in place), reading the vehicle state (zenoh), publishing, the service manager (READY once the
//! networks are warm, WATCHDOG after every tick), the point between ticks where reloaded models
//! take over ([`super::reload`]), and optionally the tick log. What each tick publishes is decided
//! by the tick driver, the same code replay runs.

use std::path::PathBuf;

use super::reload::{load_models, start_lane, Reload};
use super::DaemonError;
use crate::bus::{self, Outputs};
use crate::camera::{frame_from, CameraSample, CameraSubscriber};
use crate::clock::{monotonic_ns, realtime_setup, sleep_until_ns};
use crate::config::Config;
use crate::driver::{Driver, TickInput};
use crate::engine::{FrameInput, TickMessages};
use crate::messages::*;
use crate::notify::Notifier;
use crate::record::{FrameRecord, LogHeader, TickLogWriter, TickRecord};
use crate::ros2::bus::{self as ros2_bus, Ros2Outputs};
use crate::ros2::messages::{CdrBuffer, MAX_CDR_BYTES};

#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    /// Stop after this many ticks (default: until SIGINT/SIGTERM).
    pub max_ticks: Option<u64>,
    /// Write a tick log here, for `ppgeo replay --recording`.
    pub record: Option<PathBuf>,
}

/// Run until a signal arrives or `max_ticks` have passed.
pub fn run(config: &Config, opts: &RunOptions) -> Result<(), DaemonError> {
    super::install_reload_handler();
    let mut notifier = Notifier::from_env();
    let models = load_models(config)?;
    if !models.untrained_files.is_empty() {
        log::warn!(
            "models in {}: {} UNTRAINED (seeded random weights): what {} computes is meaningless, and its messages say `untrained: true`",
            models.dir.display(),
            models.untrained_files.join(", "),
            if models.untrained_files.len() == 1 { "it" } else { "each" }
        );
    }
    if let Err(e) = &models.warm_up {
        log::warn!("warm-up run: {e}: every tick will publish the failsafe");
    }
    let compute = models.compute;
    let mut log_writer = match &opts.record {
        Some(path) => {
            let header = LogHeader {
                config_toml: toml::to_string(config)
                    .map_err(|e| DaemonError::Config(format!("config as TOML: {e}")))?,
                manifest_sha256: crate::record::manifest_sha256(&models.dir)?,
                conv: compute.conv,
                threads: compute.threads.0 as u32,
                known_k: models.known_k,
            };
            Some(TickLogWriter::create(path, &header)?)
        }
        None => None,
    };
    let input_len = models.loaded.engine.policy.image().len();
    let lane = start_lane(models.loaded.lane, input_len, config.rate.lane_cpu)?;
    let mut driver = Driver::new(models.loaded.engine, lane, config.rate.lane_every);
    let mut reload = Reload::new(models.id);

    let camera = CameraSubscriber::open(&config.camera.iceoryx_prefix, &config.camera.service)?;
    let session = bus::open_session(&config.zenoh)?;
    let outputs = Outputs::declare(&session, &config.zenoh.prefix)?;
    let (vehicle, _vehicle_sub) = bus::subscribe_vehicle_state(&session, &config.zenoh.prefix)?;
    let mut ros2 = match config.ros2.enabled {
        true => {
            let r = Ros2Outputs::declare(&session, &config.ros2)?;
            for e in r.endpoints() {
                log::info!("ROS 2: {} ({}) on {}", e.topic, e.type_name, e.key);
            }
            let inputs = ros2_bus::subscribe_vehicle_state(&session, &config.ros2, vehicle.clone())?;
            log::info!("ROS 2 vehicle state: {} and {}", inputs.velocity_key, inputs.command_key);
            Some((r, inputs))
        }
        false => None,
    };
    let mut cdr: CdrBuffer = [0; MAX_CDR_BYTES];

    for w in realtime_setup("policy", config.rate.policy_cpu, config.rate.realtime_priority) {
        log::warn!("{w}");
    }
    log::info!("running at {} Hz ({} thread(s), convolutions {:?}): models {} ({}), camera {:?} (prefix {}), outputs {}/*, lane every {} ticks{}",
        config.rate.rate_hz, compute.threads.0, compute.conv, reload.running(), models.dir.display(), config.camera.service, config.camera.iceoryx_prefix,
        config.zenoh.prefix, config.rate.lane_every,
        opts.record.as_ref().map(|p| format!(", tick log {}", p.display())).unwrap_or_default());
    if notifier.watchdog().is_some() {
        let timeout = watchdog_timeout(config.period_ns());
        log::info!("systemd watchdog: {} ms ({WATCHDOG_PERIODS} ticks, at least 1 s)", timeout.as_millis());
        notifier.set_watchdog(timeout);
    }
    notifier.ready(format_args!("running, models {}", reload.running()));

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
    let mut reported: Option<(HealthState, Reason)> = None;
    while !super::stop_requested() && opts.max_ticks.is_none_or(|m| driver.ticks() < m) {
        let now = monotonic_ns();
        if now > start + slot * period {
            slot = (now - start).div_ceil(period);
        }
        let deadline = start + slot * period;
        slot += 1;
        sleep_until_ns(deadline);
        let t_start = monotonic_ns();

        // Models change only here, between ticks: a tick runs the old release or the new one.
        if super::take_reload_request() {
            reload.request(config, log_writer.is_some(), &mut notifier)?;
        }
        reload.poll(config, &mut driver, &mut notifier);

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
        let mut msgs: TickMessages = match reload.loading() {
            Some(text) => driver.hold(input, Reason::ModelsReloading, text.clone()),
            None => driver.tick(input, &clock),
        };
        reload.mark(&mut msgs.health);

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
        if let Some((r, _)) = ros2.as_mut() {
            publish_failures += r.publish(&msgs, &mut cdr);
        }
        notifier.watchdog_ping();
        let now_reported = (msgs.health.state, msgs.health.reason);
        if reported != Some(now_reported) {
            reported = Some(now_reported);
            let (mut a, mut b) = ([0; 32], [0; 32]);
            notifier.status(format_args!(
                "{} ({}), models {}",
                json_name(&now_reported.0, &mut a),
                json_name(&now_reported.1, &mut b),
                reload.running()
            ));
        }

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
    notifier.stopping();
    let (control, health) = driver.shutdown(monotonic_ns());
    let ok =
        bus::put(&outputs.control, encode(&control, &mut buf)) & bus::put(&outputs.health, encode(&health, &mut buf));
    let ok = ok & ros2.as_mut().is_none_or(|(r, _)| r.publish_shutdown(&control, &health, &mut cdr) == 0);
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

/// The watchdog fires when this many tick periods pass without a completed tick (at least 1 s):
/// far beyond any overrun the loop recovers from, soon enough to restart a hung loop.
const WATCHDOG_PERIODS: u64 = 10;

fn watchdog_timeout(period_ns: u64) -> std::time::Duration {
    std::time::Duration::from_nanos((WATCHDOG_PERIODS * period_ns).max(1_000_000_000))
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
