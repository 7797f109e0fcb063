//! Helpers for the end-to-end tests: the `ppgeo` binary, per-test configs (own iceoryx2 service,
//! zenoh prefix and port, so tests never cross), child processes that die with the test, and a
//! zenoh listener that collects the daemon's messages.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use zenoh::Wait;

/// One e2e test at a time: each runs a daemon that wants the machine's two cores.
pub static SERIAL: Mutex<()> = Mutex::new(());

pub fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|p| p.into_inner())
}

/// target/release/ppgeo, next to this test executable's deps/ folder.
pub fn ppgeo_bin() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let bin = exe.parent().unwrap().parent().unwrap().join("ppgeo");
    assert!(bin.is_file(), "{} missing: build with `cargo build --release --workspace` first", bin.display());
    bin
}

pub fn models_dir() -> PathBuf {
    let dir = std::env::var_os("PPGEO_TEST_MODELS")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models"));
    assert!(dir.join("manifest.json").is_file(), "no models at {}: run `bash scripts/test.sh`", dir.display());
    dir.canonicalize().unwrap()
}

pub struct TestEnv {
    pub name: String,
    pub dir: PathBuf,
    pub config: PathBuf,
    pub prefix: String,
    pub endpoint: String,
}

impl TestEnv {
    /// A scratch folder and a config derived from the embedded default with `overrides`
    /// (`key = value` lines replacing the default's).
    pub fn new(name: &str, port: u16, overrides: &[(&str, &str)]) -> Self {
        let dir = std::env::temp_dir().join(format!("ppgeo-e2e-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let prefix = format!("ppgeo/test/{name}");
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let mut values: Vec<(String, String)> = vec![
            ("dir".into(), format!("{:?}", models_dir().display().to_string())),
            ("service".into(), format!("\"ppgeo/test/{name}/camera\"")),
            ("prefix".into(), format!("{prefix:?}")),
            ("listen".into(), format!("[{endpoint:?}]")),
        ];
        values.extend(overrides.iter().map(|(k, v)| (k.to_string(), v.to_string())));
        let text: String = ppgeo_runtime::config::DEFAULT_TOML
            .lines()
            .map(|l| {
                let key = l.split('=').next().unwrap_or("").trim();
                match values.iter().rev().find(|(k, _)| k == key) {
                    Some((k, v)) if l.contains('=') && !l.trim_start().starts_with('#') => format!("{k} = {v}\n"),
                    _ => format!("{l}\n"),
                }
            })
            .collect();
        let config = dir.join("config.toml");
        std::fs::write(&config, text).unwrap();
        TestEnv { name: name.into(), dir, config, prefix, endpoint }
    }

    pub fn ppgeo(&self, args: &[&str]) -> Command {
        let mut c = Command::new(ppgeo_bin());
        c.arg("--config").arg(&self.config).args(args).stdin(Stdio::null());
        c
    }

    /// Spawn `ppgeo <args>` with stderr to a log file in the scratch folder.
    pub fn spawn(&self, tag: &str, args: &[&str]) -> Proc {
        self.spawn_command(tag, self.ppgeo(args))
    }

    /// Spawn a command made by [`TestEnv::ppgeo`] (with extra environment, say), stderr to
    /// `<tag>.log` in the scratch folder.
    pub fn spawn_command(&self, tag: &str, mut command: Command) -> Proc {
        let log = self.dir.join(format!("{tag}.log"));
        let child = command.stdout(Stdio::null()).stderr(std::fs::File::create(&log).unwrap()).spawn().unwrap();
        Proc { child, log }
    }

    /// A frame folder with one deterministic 640x360 PNG.
    pub fn frame_dir(&self) -> PathBuf {
        let d = self.dir.join("frames");
        std::fs::create_dir_all(&d).unwrap();
        let img = image::RgbImage::from_fn(640, 360, |x, y| {
            image::Rgb([(x % 256) as u8, (y * 2 % 256) as u8, ((x ^ y) % 256) as u8])
        });
        img.save(d.join("frame_000.png")).unwrap();
        d
    }

    pub fn listener(&self) -> Listener {
        Listener::connect(&self.endpoint, &format!("{}/*", self.prefix))
    }
}

pub struct Proc {
    pub child: Child,
    pub log: PathBuf,
}

impl Proc {
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    pub fn signal(&mut self, sig: i32) {
        unsafe { libc::kill(self.child.id() as i32, sig) };
    }

    pub fn alive(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill();
    }
}

/// Messages received over zenoh, with the receive time (CLOCK_MONOTONIC ns).
pub struct Listener {
    pub session: zenoh::Session,
    pub messages: Arc<Mutex<Vec<(u64, serde_json::Value)>>>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl Listener {
    pub fn connect(endpoint: &str, key: &str) -> Self {
        let session = peer_session(endpoint);
        let messages = Arc::new(Mutex::new(vec![]));
        let m = messages.clone();
        let sub = session
            .declare_subscriber(key.to_string())
            .callback(move |s| {
                if let Ok(v) = serde_json::from_slice(&s.payload().to_bytes()) {
                    m.lock().unwrap().push((ppgeo_runtime::clock::monotonic_ns(), v));
                }
            })
            .wait()
            .unwrap();
        Listener { session, messages, _sub: sub }
    }

    pub fn of_type(&self, t: &str) -> Vec<serde_json::Value> {
        self.messages.lock().unwrap().iter().filter(|(_, v)| v["type"] == t).map(|(_, v)| v.clone()).collect()
    }

    /// Wait until `pred` holds over the messages so far, or panic after `timeout`.
    pub fn wait_for(&self, what: &str, timeout: Duration, pred: impl Fn(&[(u64, serde_json::Value)]) -> bool) {
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            if pred(&self.messages.lock().unwrap()) {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let msgs = self.messages.lock().unwrap();
        let last: Vec<_> = msgs.iter().rev().take(3).map(|(_, v)| v.to_string()).collect();
        panic!("timed out waiting for {what}; {} messages, last: {last:#?}", msgs.len());
    }

    pub fn count(&self) -> usize {
        self.messages.lock().unwrap().len()
    }
}

pub fn peer_session(endpoint: &str) -> zenoh::Session {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"peer\"").unwrap();
    c.insert_json5("connect/endpoints", &format!("[{endpoint:?}]")).unwrap();
    c.insert_json5("listen/endpoints", "[]").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false").unwrap();
    zenoh::open(c).wait().unwrap()
}

pub fn is_policy_control(v: &serde_json::Value) -> bool {
    v["type"] == "control" && v["failsafe"] == false
}

pub fn wait_exit(p: &mut Proc, timeout: Duration) -> Option<std::process::ExitStatus> {
    let end = Instant::now() + timeout;
    while Instant::now() < end {
        if let Some(s) = p.child.try_wait().unwrap() {
            return Some(s);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    None
}

pub fn read(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap()
}

/// The per-tick safety contract, checked over every health message of a run: the reason the
/// daemon gives follows from the ages it reports *in the same tick*, and the control of that tick
/// is the failsafe exactly when health says FAILSAFE. So "failsafe within one tick" is asserted
/// for every camera and vehicle-state fault, not sampled. Returns the number of ticks checked.
pub fn assert_health_contract(listener: &Listener, max_frame_age_ms: f64, max_state_age_ms: f64) -> usize {
    let controls: std::collections::HashMap<u64, serde_json::Value> = listener
        .of_type("control")
        .into_iter()
        .filter(|c| c["reason"] != "shutdown")
        .map(|c| (c["tick"].as_u64().unwrap(), c))
        .collect();
    let health = listener.of_type("health");
    let near = |a: f64, b: f64| (a - b).abs() < 0.01; // ms; the daemon compares in ns
    let mut checked = 0;
    for h in health.iter().filter(|h| !matches!(h["reason"].as_str(), Some("shutdown" | "deadline_overrun"))) {
        let reason = h["reason"].as_str().unwrap();
        let frame_age = h["frame_age_ms"].as_f64();
        let state_age = h["vehicle_state_age_ms"].as_f64();
        let expected: Option<&[&str]> = match (frame_age, state_age) {
            (None, _) => Some(&["camera_absent", "frame_malformed"]),
            (Some(a), _) if near(a, max_frame_age_ms) => continue,
            (Some(a), _) if a > max_frame_age_ms => Some(&["camera_stale"]),
            (_, None) => Some(&["vehicle_state_absent"]),
            (_, Some(a)) if near(a, max_state_age_ms) => continue,
            (_, Some(a)) if a > max_state_age_ms => Some(&["vehicle_state_stale"]),
            _ => None,
        };
        match expected {
            Some(reasons) => {
                assert!(
                    reasons.contains(&reason) && h["state"] == "FAILSAFE",
                    "tick contract broken: expected {reasons:?}, got {h}"
                );
            }
            None => {
                assert!(!reason.starts_with("camera_") && !reason.starts_with("vehicle_state"), "fresh inputs but {h}")
            }
        }
        if let Some(c) = controls.get(&h["tick"].as_u64().unwrap()) {
            assert_eq!(
                c["failsafe"] == true,
                h["state"] == "FAILSAFE",
                "control and health disagree at tick: {c} / {h}"
            );
            if h["state"] == "FAILSAFE" {
                assert_eq!(c["reason"], h["reason"], "control and health give different reasons: {c} / {h}");
            }
        }
        checked += 1;
    }
    assert!(checked > 0, "no ticks to check");
    checked
}

/// A models folder with the exported files, where `file` is a copy and the others are symlinks
/// (so a test can corrupt that one file without touching the shared export).
pub fn models_copy(dir: &Path, file: &str) -> PathBuf {
    let m = dir.join("models");
    std::fs::create_dir_all(&m).unwrap();
    for e in std::fs::read_dir(models_dir()).unwrap() {
        let e = e.unwrap();
        if e.file_name() == file {
            std::fs::copy(e.path(), m.join(file)).unwrap();
        } else {
            std::os::unix::fs::symlink(e.path(), m.join(e.file_name())).unwrap();
        }
    }
    m
}

/// Flip one bit of a file near its end (inside the weights of an ONNX file).
pub fn corrupt(path: &Path) {
    let mut bytes = std::fs::read(path).unwrap();
    let n = bytes.len();
    bytes[n - 10] ^= 1;
    std::fs::write(path, bytes).unwrap();
}

/// A service manager's end of the sd_notify protocol: a unix datagram socket (pass `path` as
/// NOTIFY_SOCKET) and every datagram received, with the receive time (CLOCK_MONOTONIC ns).
pub struct NotifySocket {
    pub path: PathBuf,
    pub messages: Arc<Mutex<Vec<(u64, String)>>>,
}

impl NotifySocket {
    pub fn bind(path: PathBuf) -> Self {
        let _ = std::fs::remove_file(&path);
        let socket = std::os::unix::net::UnixDatagram::bind(&path).unwrap();
        let messages = Arc::new(Mutex::new(vec![]));
        let m = messages.clone();
        std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            while let Ok(n) = socket.recv(&mut buf) {
                let text = String::from_utf8_lossy(&buf[..n]).into_owned();
                m.lock().unwrap().push((ppgeo_runtime::clock::monotonic_ns(), text));
            }
        });
        NotifySocket { path, messages }
    }

    /// The datagrams that have a line `line` (e.g. "READY=1"), with their receive times.
    pub fn with_line(&self, line: &str) -> Vec<(u64, String)> {
        let m = self.messages.lock().unwrap();
        m.iter().filter(|(_, t)| t.lines().any(|l| l == line)).cloned().collect()
    }

    /// The values of `KEY=` lines, in order.
    pub fn values(&self, key: &str) -> Vec<String> {
        let prefix = format!("{key}=");
        let m = self.messages.lock().unwrap();
        m.iter().flat_map(|(_, t)| t.lines().filter_map(|l| l.strip_prefix(&prefix).map(String::from))).collect()
    }

    pub fn wait_for(&self, line: &str, timeout: Duration) {
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            if !self.with_line(line).is_empty() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        panic!("no {line} within {timeout:?}; got {:?}", self.messages.lock().unwrap());
    }
}
