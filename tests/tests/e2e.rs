//! End-to-end over the real transports: `ppgeo camera` -> iceoryx2 -> `ppgeo run` -> zenoh ->
//! subscriber, with real processes, plus the fault cases of docs/faults.md.

use std::time::Duration;

use ppgeo_runtime::{Command, FrameView, Pipeline, PipelineOptions, PixelFormat, Threads};
use ppgeo_tests::*;
use zenoh::Wait;

const SEC: Duration = Duration::from_secs(1);

#[test]
fn controls_arrive_at_the_rate_and_equal_the_runtime_core() {
    let _g = serial();
    let env = TestEnv::new("equal", 17461, &[("rate_hz", "2.0"), ("lane_every", "0"), ("max_frame_age_ms", "1000")]);
    let frames = env.frame_dir();
    let listener = env.listener();
    let _daemon = env.spawn("daemon", &["run"]);
    let _camera = env.spawn(
        "camera",
        &["camera", "--frames", frames.to_str().unwrap(), "--rate", "10", "--speed", "5", "--command", "LEFT"],
    );
    listener.wait_for("8 policy controls", 40 * SEC, |m| m.iter().filter(|(_, v)| is_policy_control(v)).count() >= 8);
    let controls: Vec<_> = listener.of_type("control").into_iter().filter(is_policy_control).collect();

    // Rate: consecutive policy ticks are consecutive tick numbers, 500 ms apart in publish time.
    let ticks: Vec<u64> = controls.iter().map(|c| c["tick"].as_u64().unwrap()).collect();
    assert!(ticks.windows(2).all(|w| w[1] > w[0]), "ticks increase: {ticks:?}");
    let pubs: Vec<u64> = controls.iter().map(|c| c["publish_ns"].as_u64().unwrap()).collect();
    let span_ticks = (ticks[ticks.len() - 1] - ticks[0]) as f64;
    let period_s = (pubs[pubs.len() - 1] - pubs[0]) as f64 / 1e9 / span_ticks;
    assert!((period_s - 0.5).abs() < 0.1, "tick period {period_s} s, configured 0.5 s");

    // Equality with the runtime core on the same frame, speed and command.
    let img = image::open(frames.join("frame_000.png")).unwrap().to_rgb8();
    // The same compute path as the daemon's config (models.conv = "auto" resolved for this CPU).
    let manifest = ppgeo_runtime::Manifest::load(&models_dir()).unwrap();
    let conv = ppgeo_runtime::config::Config::embedded_default().compute(1, &manifest).conv;
    let mut p =
        Pipeline::load(&models_dir(), PipelineOptions { threads: Some(Threads(1)), geometry_lane: false, conv })
            .unwrap();
    let f = FrameView::new(img.as_raw(), 640, 360, 640 * 3, PixelFormat::Rgb8).unwrap();
    let want = p.tick(&f, 5.0, Command::Left).unwrap().policy.control.unwrap();
    for c in &controls {
        // JSON floats are shortest round-trip representations: parsing back gives the same f32.
        assert_eq!(c["steer"].as_f64().unwrap() as f32, want.steer, "{c}");
        assert_eq!(c["throttle"].as_f64().unwrap() as f32, want.throttle);
        assert_eq!(c["brake"].as_f64().unwrap() as f32, want.brake);
        assert_eq!(c["pred_speed"].as_f64().unwrap() as f32, want.pred_speed);
        assert_eq!(c["command"], "LEFT");
        assert_eq!(c["untrained"], true);
    }
    // Every topic arrives, each stamped with tick and frame sequence.
    for t in ["trajectory", "ego_motion", "health"] {
        let m = listener.of_type(t);
        assert!(!m.is_empty(), "no {t}");
        assert!(m[m.len() - 1]["tick"].is_u64() && m[m.len() - 1]["schema"] == 1);
    }
    assert_health_contract(&listener, 1000.0, 500.0);
}

#[test]
fn camera_killed_gives_failsafe_then_recovers_after_restart() {
    let _g = serial();
    let env = TestEnv::new("kill", 17462, &[("rate_hz", "2.0"), ("lane_every", "0"), ("max_frame_age_ms", "400")]);
    let listener = env.listener();
    let _daemon = env.spawn("daemon", &["run"]);
    let mut camera = env.spawn("camera", &["camera", "--rate", "10", "--speed", "5"]);
    listener.wait_for("policy controls", 40 * SEC, |m| m.iter().any(|(_, v)| is_policy_control(v)));
    camera.kill();
    let killed_at = listener.count();
    listener.wait_for("camera_stale failsafe", 10 * SEC, |m| {
        m[killed_at..].iter().any(|(_, v)| v["type"] == "control" && v["reason"] == "camera_stale")
    });
    let _camera2 = env.spawn("camera2", &["camera", "--rate", "10", "--speed", "5", "--start-seq", "1000"]);
    let stale_at = listener.count();
    listener.wait_for("recovery", 20 * SEC, |m| m[stale_at..].iter().any(|(_, v)| is_policy_control(v)));
    // No policy control was ever computed from a frame older than max_frame_age (plus one tick).
    for c in listener.of_type("control").iter().filter(|c| is_policy_control(c)) {
        let age_ms = (c["publish_ns"].as_u64().unwrap() - c["capture_ns"].as_u64().unwrap()) as f64 / 1e6;
        assert!(age_ms < 400.0 + 500.0, "policy control from a {age_ms} ms old frame");
    }
    // Failsafe within one tick: between the last policy control on the old camera and the first
    // camera_stale failsafe there is no gap of more than max_frame_age + 2 ticks.
    let controls = listener.of_type("control");
    let first_stale = controls.iter().position(|c| c["reason"] == "camera_stale").unwrap();
    let last_ok = controls[..first_stale].iter().rposition(is_policy_control).unwrap();
    let gap_ms = (controls[first_stale]["publish_ns"].as_u64().unwrap()
        - controls[last_ok]["capture_ns"].as_u64().unwrap()) as f64
        / 1e6;
    assert!(gap_ms <= 400.0 + 2.0 * 500.0 + 50.0, "failsafe came {gap_ms} ms after the last frame");
    assert_health_contract(&listener, 400.0, 500.0);
}

#[test]
fn stalled_camera_gives_camera_stale_within_one_tick() {
    let _g = serial();
    let env = TestEnv::new("stall", 17470, &[("rate_hz", "2.0"), ("lane_every", "0"), ("max_frame_age_ms", "400")]);
    let listener = env.listener();
    let _daemon = env.spawn("daemon", &["run"]);
    listener.wait_for("daemon up", 40 * SEC, |m| m.iter().any(|(_, v)| v["type"] == "health"));
    // The camera process stays alive and keeps sending vehicle state, but stops sending frames.
    let mut camera = env.spawn("camera", &["camera", "--rate", "10", "--speed", "5", "--stall-after", "30"]);
    listener.wait_for("policy controls", 20 * SEC, |m| m.iter().any(|(_, v)| is_policy_control(v)));
    listener.wait_for("camera_stale", 20 * SEC, |m| {
        m.iter().any(|(_, v)| v["type"] == "control" && v["reason"] == "camera_stale")
    });
    assert!(camera.alive(), "the stalled camera must still be running");
    assert_health_contract(&listener, 400.0, 500.0);
}

#[test]
fn a_network_producing_nan_gives_failsafe_every_tick() {
    let _g = serial();
    let nan = std::env::var("PPGEO_TEST_NAN_MODELS").expect(
        "PPGEO_TEST_NAN_MODELS: run bash scripts/test.sh (it makes the NaN models with tests/fixtures/nan_models.py)",
    );
    let env = TestEnv::new(
        "nan",
        17471,
        &[("rate_hz", "2.0"), ("lane_every", "0"), ("max_frame_age_ms", "1000"), ("dir", &format!("{nan:?}"))],
    );
    let listener = env.listener();
    let mut daemon = env.spawn("daemon", &["run"]);
    let _camera = env.spawn("camera", &["camera", "--rate", "10", "--speed", "5"]);
    listener.wait_for("6 invalid-output ticks", 40 * SEC, |m| {
        m.iter().filter(|(_, v)| v["type"] == "control" && v["reason"] == "policy_output_invalid").count() >= 6
    });
    // From the first tick with fresh inputs on, every tick is the failsafe with this reason.
    let health = listener.of_type("health");
    let first = health.iter().position(|h| h["reason"] == "policy_output_invalid").unwrap();
    for h in &health[first..] {
        assert_eq!(h["state"], "FAILSAFE", "{h}");
        assert!(h["reason"] == "policy_output_invalid" || h["reason"] == "deadline_overrun", "{h}");
        assert!(h["detail"].as_str().unwrap().contains("control"), "detail names the output: {h}");
    }
    assert!(listener.of_type("control").iter().all(|c| c["failsafe"] == true && c["brake"] == 1.0));
    assert!(listener.of_type("trajectory").is_empty(), "no trajectory from a tick whose control is invalid");
    assert!(daemon.alive());
    assert_health_contract(&listener, 1000.0, 500.0);
}

#[test]
fn a_model_corrupted_after_start_up_is_refused_on_restart() {
    let _g = serial();
    let env = TestEnv::new("corrupt-live", 17472, &[("rate_hz", "2.0"), ("lane_every", "0")]);
    let models = models_copy(&env.dir, "encoder.onnx");
    let m = models.to_str().unwrap();
    let listener = env.listener();
    let mut daemon = env.spawn("daemon", &["--models", m, "run"]);
    listener.wait_for("a tick", 40 * SEC, |m| m.iter().any(|(_, v)| v["type"] == "health"));
    corrupt(&models.join("encoder.onnx"));
    // The running daemon holds the verified model in memory and keeps its rate.
    std::thread::sleep(2 * SEC);
    assert!(daemon.alive());
    daemon.signal(libc::SIGTERM);
    assert!(wait_exit(&mut daemon, 10 * SEC).is_some_and(|s| s.success()));
    let out = env.ppgeo(&["--models", m, "run"]).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("encoder.onnx") && err.contains("sha256 mismatch"), "{err}");
}

#[test]
fn malformed_frames_are_counted_and_rejected_without_a_crash() {
    let _g = serial();
    let env =
        TestEnv::new("malformed", 17463, &[("rate_hz", "2.0"), ("lane_every", "0"), ("max_frame_age_ms", "1000")]);
    let listener = env.listener();
    let mut daemon = env.spawn("daemon", &["run"]);
    listener.wait_for("daemon up", 40 * SEC, |m| m.iter().any(|(_, v)| v["type"] == "health"));
    for (i, fault) in ["bad-magic", "bad-version", "short-payload", "huge-dims", "bad-format"].iter().enumerate() {
        let seq = (i * 100).to_string();
        let mut cam = env.spawn(
            fault,
            &[
                "camera",
                "--rate",
                "10",
                "--speed",
                "5",
                "--count",
                "40",
                "--start-seq",
                &seq,
                "--fault",
                fault,
                "--fault-after",
                "10",
                "--fault-count",
                "8",
            ],
        );
        let start = listener.count();
        listener.wait_for(&format!("{fault}: frame_malformed"), 30 * SEC, |m| {
            m[start..].iter().any(|(_, v)| v["type"] == "control" && v["reason"] == "frame_malformed")
        });
        listener.wait_for(&format!("{fault}: recovery"), 30 * SEC, |m| {
            let bad = m[start..].iter().rposition(|(_, v)| v["reason"] == "frame_malformed");
            bad.is_some_and(|b| m[start + b..].iter().any(|(_, v)| is_policy_control(v)))
        });
        assert!(wait_exit(&mut cam, 20 * SEC).is_some());
        assert!(daemon.alive(), "daemon died on {fault}: {}", daemon.log_text());
    }
    let h = listener.of_type("health");
    assert!(
        h[h.len() - 1]["counters"]["malformed_frames"].as_u64().unwrap() >= 5,
        "one per fault kind at least (frames in between are superseded)"
    );
    // Each malformed frame is reported by the tick that received it: wherever the counter rises,
    // that tick's health and control say frame_malformed.
    for w in h.windows(2) {
        if w[1]["counters"]["malformed_frames"].as_u64() > w[0]["counters"]["malformed_frames"].as_u64() {
            assert_eq!(w[1]["reason"], "frame_malformed", "{}", w[1]);
        }
    }
    assert_health_contract(&listener, 1000.0, 500.0);
}

#[test]
fn stale_vehicle_state_gives_failsafe() {
    let _g = serial();
    let env = TestEnv::new("vehicle", 17464, &[("rate_hz", "2.0"), ("lane_every", "0"), ("max_state_age_ms", "500")]);
    let listener = env.listener();
    let _daemon = env.spawn("daemon", &["run"]);
    let _camera = env.spawn("camera", &["camera", "--rate", "10"]); // frames only
    listener
        .wait_for("vehicle_state_absent", 40 * SEC, |m| m.iter().any(|(_, v)| v["reason"] == "vehicle_state_absent"));
    let key = format!("{}/vehicle_state", env.prefix);
    // Refused messages are counted, not taken: unparsable, an unknown field, a non-finite speed.
    for bad in [
        "{not json",
        r#"{"speed_mps": 3.0, "command": "RIGHT", "extra": 1}"#,
        r#"{"speed_mps": 1e999, "command": "LEFT"}"#,
    ] {
        listener.session.put(&key, bad).wait().unwrap();
    }
    for _ in 0..30 {
        listener.session.put(&key, r#"{"speed_mps": 3.0, "command": "RIGHT"}"#).wait().unwrap();
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(
        listener.of_type("control").iter().any(|c| is_policy_control(c) && c["command"] == "RIGHT"),
        "policy ran with the state"
    );
    let refused = listener.of_type("health").last().unwrap()["counters"]["vehicle_state_malformed"].as_u64().unwrap();
    assert_eq!(refused, 3, "each refused vehicle_state is counted once");
    let stopped = listener.count();
    listener.wait_for("vehicle_state_stale", 10 * SEC, |m| {
        m[stopped..].iter().any(|(_, v)| v["type"] == "control" && v["reason"] == "vehicle_state_stale")
    });
    assert_health_contract(&listener, 250.0, 500.0);
}

#[test]
fn a_subscriber_that_never_reads_does_not_stall_the_loop() {
    let _g = serial();
    let env = TestEnv::new("slow", 17465, &[("rate_hz", "2.0"), ("lane_every", "0")]);
    let listener = env.listener();
    let _daemon = env.spawn("daemon", &["run"]);
    // A subscriber (own process) whose callback blocks forever from the first message on.
    let stuck_bin = ppgeo_bin().with_file_name("stuck-subscriber");
    let log = std::fs::File::create(env.dir.join("stuck.log")).unwrap();
    let _stuck = Proc {
        child: std::process::Command::new(stuck_bin)
            .arg(&env.endpoint)
            .arg(format!("{}/*", env.prefix))
            .stderr(log)
            .spawn()
            .unwrap(),
        log: env.dir.join("stuck.log"),
    };
    let _camera = env.spawn("camera", &["camera", "--rate", "10", "--speed", "5"]);
    listener.wait_for("first tick", 40 * SEC, |m| m.iter().any(|(_, v)| v["type"] == "health"));
    let t0 = listener.of_type("health").last().unwrap()["tick"].as_u64().unwrap();
    std::thread::sleep(4 * SEC);
    let t1 = listener.of_type("health").last().unwrap()["tick"].as_u64().unwrap();
    assert!(t1 - t0 >= 6, "only {} ticks in 4 s at 2 Hz with a stuck subscriber", t1 - t0);
    assert_health_contract(&listener, 250.0, 500.0);
}

#[test]
fn replay_twice_gives_identical_bytes() {
    let _g = serial();
    let env = TestEnv::new("replay", 17466, &[("lane_every", "2")]);
    let frames = env.frame_dir();
    let img = image::RgbImage::from_fn(1280, 720, |x, y| image::Rgb([(x / 5 % 256) as u8, (y / 3 % 256) as u8, 90]));
    img.save(frames.join("frame_001.png")).unwrap();
    std::fs::copy(frames.join("frame_000.png"), frames.join("frame_002.png")).unwrap();
    // The lane runs on tick 2 (every 2 ticks, from the second frame on); its result is back on tick 3.
    std::fs::copy(frames.join("frame_001.png"), frames.join("frame_003.png")).unwrap();
    let run = |out: &str| {
        let o = env.dir.join(out);
        let s = env
            .ppgeo(&["replay", "--frames", frames.to_str().unwrap(), "--out", o.to_str().unwrap()])
            .status()
            .unwrap();
        assert!(s.success());
        read(&o)
    };
    let a = run("a.jsonl");
    let b = run("b.jsonl");
    assert_eq!(a, b, "replay is not byte-identical");
    let text = String::from_utf8(a).unwrap();
    assert_eq!(text.lines().filter(|l| l.contains(r#""type":"control""#)).count(), 4);
    assert!(text.contains(r#""source":"PoseNet""#), "the lane ran in replay");
}

#[test]
fn check_refuses_bad_config_and_corrupted_models() {
    let _g = serial();
    let env = TestEnv::new("check", 17467, &[]);
    let out = env.ppgeo(&["check"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // Invalid values: exit 2, and the error names the field.
    for (key, value, field) in [
        ("rate_hz", "-3.0", "loop.rate_hz"),
        ("threads", "0", "models.threads"),
        ("max_state_age_ms", "0", "vehicle.max_state_age_ms"),
        ("throttle", "0.5", "failsafe"),
        ("iceoryx_prefix", "\"a b\"", "camera.iceoryx_prefix"),
        ("listen", "[\"nowhere\"]", "zenoh.listen"),
        ("rate_hz", "\"fast\"", "rate_hz"),
    ] {
        let bad = TestEnv::new("check-bad", 17468, &[(key, value)]);
        let out = bad.ppgeo(&["check"]).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{key} = {value}: {err}");
        assert!(err.contains(field), "{key} = {value}: error does not name {field}: {err}");
    }
    // A models folder whose encoder was altered after export: refused with the hash mismatch.
    let m = models_copy(&env.dir, "encoder.onnx");
    corrupt(&m.join("encoder.onnx"));
    let out = env.ppgeo(&["--models", m.to_str().unwrap(), "run", "--ticks", "1"]).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("encoder.onnx") && err.contains("sha256 mismatch"), "{err}");
}

#[test]
fn sigterm_stops_cleanly_with_a_failsafe_control() {
    let _g = serial();
    let env = TestEnv::new("sigterm", 17469, &[("lane_every", "0")]);
    let listener = env.listener();
    let mut daemon = env.spawn("daemon", &["run"]);
    listener.wait_for("a tick", 40 * SEC, |m| m.iter().any(|(_, v)| v["type"] == "health"));
    daemon.signal(libc::SIGTERM);
    let status = wait_exit(&mut daemon, 10 * SEC).expect("daemon exits on SIGTERM");
    assert!(status.success(), "{}", daemon.log_text());
    listener.wait_for("shutdown control", 5 * SEC, |m| {
        m.iter().any(|(_, v)| v["type"] == "control" && v["reason"] == "shutdown")
    });
}

#[test]
fn photometric_check_with_a_known_k_becomes_perception_health() {
    let _g = serial();
    // A hand-written calib.toml for the synthetic camera (640x360), and a threshold any real
    // error exceeds: health must turn DEGRADED with the reason, while controls stay the policy's.
    let calib = std::env::temp_dir().join(format!("ppgeo-e2e-calib-{}.toml", std::process::id()));
    std::fs::write(&calib, "[camera]\nwidth = 640\nheight = 360\nfx = 500.0\nfy = 500.0\ncx = 319.5\ncy = 179.5\n")
        .unwrap();
    let env = TestEnv::new(
        "photometric",
        17473,
        &[
            ("rate_hz", "2.0"),
            ("lane_every", "1"),
            ("photometric_every", "1"),
            ("max_photometric_error", "0.000001"),
            ("max_frame_age_ms", "1000"),
            ("calibration_file", &format!("{:?}", calib.display().to_string())),
        ],
    );
    let listener = env.listener();
    let _daemon = env.spawn("daemon", &["run"]);
    let _camera = env.spawn("camera", &["camera", "--rate", "10", "--speed", "5"]);
    listener.wait_for("photometric_error_high", 40 * SEC, |m| {
        m.iter().any(|(_, v)| v["type"] == "health" && v["reason"] == "photometric_error_high")
    });
    let h = listener.of_type("health").into_iter().find(|h| h["reason"] == "photometric_error_high").unwrap();
    assert_eq!(h["state"], "DEGRADED");
    let p = &h["photometric"];
    let (re, id) = (p["reprojection"].as_f64().unwrap(), p["identity"].as_f64().unwrap());
    assert!(re > 0.0 && re <= 1.0 && id > 0.0 && id <= 1.0, "{p}");
    assert!(h["detail"].as_str().unwrap().contains("photometric error"), "{h}");
    // DEGRADED is not the failsafe: the policy still drives.
    let c = listener.of_type("control").into_iter().find(|c| c["tick"] == h["tick"]).unwrap();
    assert_eq!(c["failsafe"], false, "{c}");
    assert_health_contract(&listener, 1000.0, 500.0);
    let _ = std::fs::remove_file(&calib);
}

/// A live run over iceoryx2 + zenoh with a tick log, replayed twice: the replays are
/// byte-identical, and every message the daemon published equals its replayed twin in every field
/// but the wall-clock ones (`publish_ns`, `latency`). With the lane on, and with faults: a policy
/// head producing NaN, and PoseNet producing NaN (the lane's output invalid).
#[test]
fn a_recorded_live_run_replays_field_by_field() {
    let _g = serial();
    let models = |var: &str| {
        std::env::var(var).unwrap_or_else(|_| panic!("{var}: run bash scripts/test.sh (it makes the fault models)"))
    };
    let cases = [
        ("plain", models_dir().display().to_string(), 17480),
        ("nan-policy", models("PPGEO_TEST_NAN_MODELS"), 17481),
        ("nan-lane", models("PPGEO_TEST_NAN_LANE_MODELS"), 17482),
    ];
    for (name, dir, port) in cases {
        let env = TestEnv::new(
            &format!("relive-{name}"),
            port,
            &[("rate_hz", "5.0"), ("lane_every", "2"), ("max_frame_age_ms", "1000"), ("dir", &format!("{dir:?}"))],
        );
        let listener = env.listener();
        let log = env.dir.join("ticks.bin");
        let _camera = env.spawn("camera", &["camera", "--rate", "7", "--speed", "4.5", "--command", "RIGHT"]);
        let mut daemon = env.spawn("daemon", &["run", "--ticks", "40", "--record", log.to_str().unwrap()]);
        let status = wait_exit(&mut daemon, 90 * SEC).expect("the daemon stops after --ticks");
        assert!(status.success(), "{name}: daemon failed: {}", daemon.log_text());
        std::thread::sleep(Duration::from_millis(300)); // the last messages in flight

        let replay = |out: &str| {
            let o = env.dir.join(out);
            let s = env
                .ppgeo(&["replay", "--recording", log.to_str().unwrap(), "--out", o.to_str().unwrap()])
                .status()
                .unwrap();
            assert!(s.success(), "{name}: replay failed");
            read(&o)
        };
        let a = replay("a.jsonl");
        assert_eq!(a, replay("b.jsonl"), "{name}: replay is not byte-identical");

        // Messages by (type, tick, ego-motion source); wall-clock fields removed.
        let key = |v: &serde_json::Value| {
            (
                v["type"].as_str().unwrap().to_string(),
                v["tick"].as_u64().unwrap(),
                v["source"].as_str().unwrap_or("").to_string(),
            )
        };
        let strip = |mut v: serde_json::Value| {
            let o = v.as_object_mut().unwrap();
            o.remove("publish_ns");
            o.remove("latency");
            v
        };
        let replayed: std::collections::HashMap<_, _> = String::from_utf8(a)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
            .map(|v| (key(&v), strip(v)))
            .collect();
        let live: Vec<serde_json::Value> = listener.messages.lock().unwrap().iter().map(|(_, v)| v.clone()).collect();
        let live_ticks: std::collections::BTreeSet<u64> = live.iter().map(|v| v["tick"].as_u64().unwrap()).collect();
        // The listener's session may connect some ticks after the daemon starts publishing.
        assert!(
            live_ticks.len() >= 20 && live_ticks.contains(&40),
            "{name}: the listener heard only ticks {live_ticks:?}"
        );
        for v in live {
            let k = key(&v);
            let twin = replayed.get(&k).unwrap_or_else(|| panic!("{name}: replay has no {k:?}"));
            assert_eq!(&strip(v), twin, "{name}: live and replay differ at {k:?}");
        }
        let health: Vec<_> = replayed.values().filter(|v| v["type"] == "health").collect();
        let reasons: std::collections::BTreeSet<&str> = health.iter().map(|h| h["reason"].as_str().unwrap()).collect();
        let lane_runs = health.iter().map(|h| h["counters"]["lane_runs"].as_u64().unwrap()).max().unwrap();
        match name {
            "plain" => {
                assert!(
                    lane_runs > 0 && replayed.keys().any(|k| k.2 == "PoseNet"),
                    "{name}: the lane ran: {reasons:?}"
                );
            }
            "nan-policy" => assert!(reasons.contains("policy_output_invalid"), "{name}: {reasons:?}"),
            _ => {
                assert!(
                    lane_runs > 0 && reasons.contains("lane_output_invalid"),
                    "{name}: lane faults are health: {reasons:?}"
                );
                assert!(!replayed.keys().any(|k| k.2 == "PoseNet"), "{name}: no PoseNet ego-motion from NaN");
            }
        }
    }
}
