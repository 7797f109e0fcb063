//! The daemon as a service: the systemd notify protocol against a real unix datagram socket, and
//! model updates (`ppgeo models install` / `rollback`, SIGHUP) while it runs at its rate.

use std::path::Path;
use std::time::Duration;

use ppgeo_tests::*;

const SEC: Duration = Duration::from_secs(1);

/// The daemon's rate in these tests: a policy tick fits its period with room to spare on every
/// CPU the suite runs on (about 170 ms int8 on a 2-core Skylake-SP without VNNI), so an overrun
/// here is a fault of what is tested, not of the CPU.
const RATE_HZ: f64 = 2.5;

#[test]
fn ready_once_when_warm_watchdog_every_tick_and_none_while_stalled() {
    let _g = serial();
    let rate = RATE_HZ.to_string();
    let env = TestEnv::new("notify", 17481, &[("rate_hz", &rate), ("lane_every", "5"), ("max_frame_age_ms", "1000")]);
    let frames = env.frame_dir();
    let notify = NotifySocket::bind(env.dir.join("notify.sock"));
    let listener = env.listener();
    let mut run = env.ppgeo(&["run"]);
    run.env("NOTIFY_SOCKET", &notify.path).env("WATCHDOG_USEC", "30000000");
    let mut daemon = env.spawn_command("daemon", run);
    let _camera =
        env.spawn("camera", &["camera", "--frames", frames.to_str().unwrap(), "--rate", "10", "--speed", "5"]);
    notify.wait_for("READY=1", 60 * SEC);
    let ready_at = notify.with_line("READY=1")[0].0;
    // The watchdog timeout follows the rate: 10 periods, at least 1 s.
    let want_usec = (10.0 * 1e6 / RATE_HZ).round().max(1e6) as u64;
    assert_eq!(notify.values("WATCHDOG_USEC"), vec![want_usec.to_string()], "{}", daemon.log_text());
    listener.wait_for("10 policy controls", 30 * SEC, |m| m.iter().filter(|(_, v)| is_policy_control(v)).count() >= 10);

    // READY comes before the first tick's outputs, once; the networks were warm by then, so no
    // tick (the first one included) overran its deadline.
    let first_output = listener.messages.lock().unwrap().first().map(|(t, _)| *t).unwrap();
    assert!(ready_at < first_output, "READY after the first output");
    assert_eq!(notify.with_line("READY=1").len(), 1);
    let overruns: Vec<_> =
        listener.of_type("health").into_iter().filter(|h| h["reason"] == "deadline_overrun").collect();
    assert!(overruns.is_empty(), "ticks overran: {overruns:?}");
    let release = listener.of_type("health")[0]["models"].as_str().unwrap().to_string();
    assert_eq!(release.len(), 16);
    assert!(
        notify.values("STATUS").iter().any(|s| s == &format!("OK (none), models {release}")),
        "{:?}",
        notify.values("STATUS")
    );

    // WATCHDOG after every tick: as many pings as ticks over 4 s (10 at 2.5 Hz).
    let count =
        |from: u64, to: u64| notify.with_line("WATCHDOG=1").iter().filter(|(t, _)| (from..to).contains(t)).count();
    let t0 = ppgeo_runtime::clock::monotonic_ns();
    std::thread::sleep(4 * SEC);
    let t1 = ppgeo_runtime::clock::monotonic_ns();
    let pings = count(t0, t1);
    let expected = 4.0 * RATE_HZ;
    assert!((pings as f64 - expected).abs() <= 2.0, "{pings} WATCHDOG pings in 4 s at {RATE_HZ} Hz");
    let ticks = listener
        .of_type("health")
        .into_iter()
        .filter(|h| (t0..t1).contains(&h["publish_ns"].as_u64().unwrap()))
        .count();
    assert!(pings.abs_diff(ticks) <= 1, "{pings} pings for {ticks} ticks");

    // A stalled loop stops the pings (systemd would kill and restart it); they resume after.
    daemon.signal(libc::SIGSTOP);
    let stopped = ppgeo_runtime::clock::monotonic_ns();
    std::thread::sleep(2 * SEC);
    let resumed = ppgeo_runtime::clock::monotonic_ns();
    daemon.signal(libc::SIGCONT);
    assert_eq!(count(stopped + 50_000_000, resumed), 0, "WATCHDOG while the loop was stopped");
    std::thread::sleep(2 * SEC);
    assert!(count(resumed, ppgeo_runtime::clock::monotonic_ns()) >= 2, "no WATCHDOG after SIGCONT");

    daemon.signal(libc::SIGTERM);
    assert!(wait_exit(&mut daemon, 10 * SEC).expect("exits on SIGTERM").success(), "{}", daemon.log_text());
    assert_eq!(notify.with_line("STOPPING=1").len(), 1);
    assert_eq!(notify.with_line("READY=1").len(), 1, "READY only once without a reload");
}

fn half_models() -> std::path::PathBuf {
    let dir = std::env::var_os("PPGEO_TEST_HALF_MODELS")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../target-models/half-control"));
    assert!(dir.join("manifest.json").is_file(), "no models at {}: run `bash scripts/test.sh`", dir.display());
    dir
}

fn release_of(dir: &Path) -> String {
    ppgeo_runtime::Manifest::load(dir).unwrap().release_id().to_string()
}

/// `ppgeo models <args>` for the env's config; its stdout.
fn models_cmd(env: &TestEnv, args: &[&str]) -> Result<String, String> {
    let out = env.ppgeo(&[&["models"], args].concat()).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    if out.status.success() {
        Ok(text)
    } else {
        Err(format!("exit {:?}: {text}", out.status.code()))
    }
}

/// The number of OK ticks on release `id` so far.
fn policy_ticks_of(m: &[(u64, serde_json::Value)], id: &str) -> usize {
    m.iter().filter(|(_, v)| v["type"] == "health" && v["models"] == id && v["state"] == "OK").count()
}

/// Health messages (tick-ordered) and the controls by tick.
fn ticks(listener: &Listener) -> (Vec<serde_json::Value>, std::collections::HashMap<u64, serde_json::Value>) {
    let mut health = listener.of_type("health");
    health.retain(|h| h["reason"] != "shutdown");
    health.sort_by_key(|h| h["tick"].as_u64().unwrap());
    let controls = listener.of_type("control").into_iter().map(|c| (c["tick"].as_u64().unwrap(), c)).collect();
    (health, controls)
}

#[test]
fn sighup_swaps_models_at_one_tick_boundary_and_refuses_a_corrupted_release() {
    let _g = serial();
    let vehicle = std::env::temp_dir().join(format!("ppgeo-e2e-store-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&vehicle);
    std::fs::create_dir_all(&vehicle).unwrap();
    let link = vehicle.join("models");
    let rate = RATE_HZ.to_string();
    let env = TestEnv::new(
        "reload",
        17482,
        &[
            ("rate_hz", &rate),
            ("lane_every", "5"),
            ("max_frame_age_ms", "1000"),
            ("dir", &format!("{:?}", link.display().to_string())),
        ],
    );
    let (a, b) = (models_dir(), half_models());
    let (id_a, id_b) = (release_of(&a), release_of(&b));
    models_cmd(&env, &["install", a.to_str().unwrap()]).unwrap();
    let frames = env.frame_dir();
    let listener = env.listener();
    let mut daemon = env.spawn("daemon", &["run"]);
    let _camera =
        env.spawn("camera", &["camera", "--frames", frames.to_str().unwrap(), "--rate", "10", "--speed", "5"]);
    listener.wait_for("policy ticks on release A", 60 * SEC, |m| policy_ticks_of(m, &id_a) >= 4);

    // Install B under load, then SIGHUP.
    let out = models_cmd(&env, &["install", b.to_str().unwrap()]).unwrap();
    assert!(out.contains(&id_b) && out.contains(&id_a), "{out}");
    daemon.signal(libc::SIGHUP);
    listener.wait_for("policy ticks on release B", 60 * SEC, |m| policy_ticks_of(m, &id_b) >= 4);

    let (health, controls) = ticks(&listener);
    let t: Vec<u64> = health.iter().map(|h| h["tick"].as_u64().unwrap()).collect();
    assert!(t.windows(2).all(|w| w[1] > w[0]), "a tick is repeated: {t:?}");
    // The outputs are published with congestion control Drop (the loop never waits for the
    // transport): on a loaded 2-core machine a message can be dropped on loopback. A lost
    // message is not a lost tick; the swap itself must be seen whole (checked below).
    let lost: Vec<u64> = t.windows(2).flat_map(|w| w[0] + 1..w[1]).collect();
    if !lost.is_empty() {
        eprintln!("health messages not received (dropped by the transport): ticks {lost:?}");
    }
    assert!(lost.len() <= 2, "ticks missing at the listener: {lost:?} of {t:?}");
    // A, then the reload (failsafe, still naming A), then B from one tick on, never back.
    let first_b = health.iter().position(|h| h["models"] == id_b.as_str()).unwrap();
    assert!(health[..first_b].iter().all(|h| h["models"] == id_a.as_str()));
    assert!(health[first_b..].iter().all(|h| h["models"] == id_b.as_str()));
    let reloading: Vec<_> = health.iter().filter(|h| h["reason"] == "models_reloading").collect();
    assert!(!reloading.is_empty(), "no tick reported the reload");
    eprintln!("reload: {} failsafe ticks at {RATE_HZ} Hz ({:.2} s)", reloading.len(), reloading.len() as f64 / RATE_HZ);
    assert!(reloading.iter().all(|h| h["state"] == "FAILSAFE" && h["models"] == id_a.as_str()));
    assert_eq!(health[first_b - 1]["reason"], "models_reloading", "B starts right after the reload's last tick");
    assert_eq!(t[first_b - 1] + 1, t[first_b], "the tick before B's first was not received");
    // Each tick's control comes from the release its health names: B's throttle and brake are
    // exactly half A's (its CILRS output is scaled by 0.5) on the same frame.
    let policy = |id: &str| -> Vec<&serde_json::Value> {
        health
            .iter()
            .filter(|h| h["models"] == id && h["state"] == "OK")
            .map(|h| &controls[&h["tick"].as_u64().unwrap()])
            .collect()
    };
    let (ca, cb) = (policy(&id_a), policy(&id_b));
    let f = |c: &serde_json::Value, k: &str| c[k].as_f64().unwrap() as f32;
    for c in &ca {
        assert_eq!((f(c, "throttle"), f(c, "brake")), (f(ca[0], "throttle"), f(ca[0], "brake")), "{c}");
    }
    for c in &cb {
        assert_eq!(f(c, "throttle"), f(ca[0], "throttle") * 0.5, "{c}");
        assert_eq!(f(c, "brake"), f(ca[0], "brake") * 0.5, "{c}");
    }
    for r in &reloading {
        assert_eq!(controls[&r["tick"].as_u64().unwrap()]["failsafe"], true);
    }

    // A corrupted source is refused by install; the link stays on B.
    let bad = env.dir.join("bad-release");
    std::fs::create_dir_all(&bad).unwrap();
    for e in std::fs::read_dir(&b).unwrap() {
        let e = e.unwrap();
        if e.path().is_file() {
            std::fs::copy(e.path(), bad.join(e.file_name())).unwrap();
        }
    }
    corrupt(&bad.join("cilrs.onnx"));
    let e = models_cmd(&env, &["install", bad.to_str().unwrap()]).unwrap_err();
    assert!(e.contains("exit Some(1)") && e.contains("cilrs.onnx") && e.contains("sha256"), "{e}");
    assert_eq!(release_of(&link), id_b);

    // The release on disk corrupted under the running daemon (a bad disk, a hand edit): the
    // reload refuses it, B goes on, and health says why until a reload succeeds.
    let current = std::fs::canonicalize(&link).unwrap();
    std::fs::copy(bad.join("cilrs.onnx"), current.join("cilrs.onnx")).unwrap();
    let n_before = listener.count();
    daemon.signal(libc::SIGHUP);
    listener.wait_for("models_rejected", 60 * SEC, |m| {
        m[n_before..].iter().any(|(_, v)| v["type"] == "health" && v["reason"] == "models_rejected")
    });
    let rejected = listener.of_type("health").into_iter().find(|h| h["reason"] == "models_rejected").unwrap();
    assert_eq!(rejected["state"], "DEGRADED");
    assert_eq!(rejected["models"], id_b.as_str());
    assert!(rejected["detail"].as_str().unwrap().contains("cilrs.onnx"), "{rejected}");
    let c = &ticks(&listener).1[&rejected["tick"].as_u64().unwrap()];
    assert_eq!(
        (c["failsafe"].clone(), f(c, "throttle")),
        (false.into(), f(ca[0], "throttle") * 0.5),
        "B still drives: {c}"
    );
    assert!(daemon.alive());

    // Roll back to A and reload: A drives again and the health is OK.
    let out = models_cmd(&env, &["rollback"]).unwrap();
    assert!(out.contains(&id_a), "{out}");
    let n_before = listener.count();
    daemon.signal(libc::SIGHUP);
    listener.wait_for("OK on A after the rollback", 60 * SEC, |m| {
        m[n_before..]
            .iter()
            .filter(|(_, v)| v["type"] == "health" && v["models"] == id_a.as_str() && v["state"] == "OK")
            .count()
            >= 2
    });
    let list = models_cmd(&env, &["list"]).unwrap();
    assert!(list.lines().any(|l| l.starts_with("current ") && l.contains(&id_a)), "{list}");
    assert!(list.lines().any(|l| l.starts_with("previous") && l.contains(&id_b)), "{list}");
    // Both releases are seeded random: each line names its untrained networks, not their copies.
    assert!(
        list.lines().all(|l| l.contains("UNTRAINED weights in ") && l.contains("encoder.onnx") && !l.contains("int8")),
        "{list}"
    );
    assert_health_contract(&listener, 1000.0, 500.0);
    daemon.signal(libc::SIGTERM);
    assert!(wait_exit(&mut daemon, 10 * SEC).expect("exits").success(), "{}", daemon.log_text());
    std::fs::remove_dir_all(&vehicle).unwrap();
}

#[test]
fn logs_as_json_lines_and_with_journald_priorities_when_stderr_is_the_journal() {
    use std::os::unix::fs::MetadataExt;
    let _g = serial();
    let env = TestEnv::new("logformat", 17483, &[]);
    // At debug level `check` always logs (which networks have no convolution to lower, at least),
    // whatever the models and the CPU.
    let out = env.ppgeo(&["--log-format", "json", "--log", "debug", "check"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stderr)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not a JSON line ({e}): {l}")))
        .collect();
    assert!(!lines.is_empty(), "check logs at debug level");
    for l in &lines {
        assert!(l["ts_ns"].as_u64().unwrap() > 1_600_000_000_000_000_000, "{l}");
        assert!(["error", "warn", "info", "debug"].contains(&l["level"].as_str().unwrap()), "{l}");
        assert_eq!(l["tool"], "ppgeo");
        assert!(!l["msg"].as_str().unwrap().is_empty());
    }

    // Under systemd stderr is the journal's stream, named by JOURNAL_STREAM=dev:inode.
    let log = env.dir.join("journal.log");
    let file = std::fs::File::create(&log).unwrap();
    let meta = file.metadata().unwrap();
    let status = env
        .ppgeo(&["--log", "debug", "check"])
        .env("JOURNAL_STREAM", format!("{}:{}", meta.dev(), meta.ino()))
        .stdout(std::process::Stdio::null())
        .stderr(file)
        .status()
        .unwrap();
    assert!(status.success());
    let text = std::fs::read_to_string(&log).unwrap();
    let priority = ["<4>[ppgeo warn] ", "<6>[ppgeo info] ", "<7>[ppgeo debug] "];
    assert!(
        text.lines().any(|l| l.starts_with(priority[2]))
            && text.lines().all(|l| priority.iter().any(|p| l.starts_with(p))),
        "{text}"
    );
    // A JOURNAL_STREAM that is not stderr (a wrapper redirected it) gives plain lines.
    let out = env.ppgeo(&["--log", "debug", "check"]).env("JOURNAL_STREAM", "1:1").output().unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).lines().all(|l| l.starts_with("[ppgeo ")));
}
