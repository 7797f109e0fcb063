//! Parts 2 and 3 of `ppgeo-bench`, the live run: `ppgeo run` and `ppgeo camera` as child processes
//! on a bench-private config (camera service, iceoryx2 prefix, zenoh prefix and port), this process
//! subscribed over zenoh to `<prefix>/control` and `<prefix>/health` with the receive time
//! (CLOCK_MONOTONIC). Warm-up until the first policy control, then the soak clock; the daemon's
//! memory (VmRSS, RssAnon, RssShmem) every second; SIGTERM at the end. Collects the raw messages; e2e.rs turns them into figures.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use ppgeo_runtime::clock::monotonic_ns;
use ppgeo_runtime::config::Config;
use serde_json::Value;
use zenoh::Wait;

const WARM_UP_LIMIT: Duration = Duration::from_secs(120);
const EXIT_LIMIT: Duration = Duration::from_secs(15);

pub struct Options {
    /// The `ppgeo` binary to start.
    pub ppgeo: PathBuf,
    pub port: u16,
    pub frames: Option<PathBuf>,
    pub soak_secs: u64,
}

/// What the live run saw. Ticks before `first_tick` are the warm-up.
#[derive(Default)]
pub struct Live {
    pub first_tick: u64,
    /// Soak clock start, CLOCK_MONOTONIC ns.
    pub start_ns: u64,
    /// Control messages by tick: (receive ns, message).
    pub controls: BTreeMap<u64, (u64, Value)>,
    /// Health messages by tick (the shutdown message excluded).
    pub health: BTreeMap<u64, Value>,
    /// The daemon's memory, one sample a second.
    pub rss: Vec<Rss>,
    /// The daemon's exit status after SIGTERM, as text.
    pub exit: String,
    /// Fatal findings: the daemon or camera died, no policy control, an unclean exit.
    pub problems: Vec<String>,
}

/// One sample of `/proc/<pid>/status`, KiB: VmRSS = private (RssAnon) + file-backed + shared memory
/// (RssShmem: the pages of the camera's iceoryx2 sample pool this process has touched).
#[derive(Clone, Copy, Debug)]
pub struct Rss {
    pub t_s: f64,
    pub vm: u64,
    pub anon: u64,
    pub shmem: u64,
}

/// A child `ppgeo` process with stderr to a log file; stopped (SIGTERM, then SIGKILL) if still
/// running when dropped, so that it can release its iceoryx2 resources.
struct Proc {
    name: &'static str,
    child: Child,
    log: PathBuf,
}

impl Proc {
    fn spawn(name: &'static str, exe: &Path, dir: &Path, args: &[&str]) -> Result<Proc, String> {
        let log = dir.join(format!("{name}.log"));
        let file = std::fs::File::create(&log).map_err(|e| format!("{}: {e}", log.display()))?;
        let child = std::process::Command::new(exe)
            .arg("--config")
            .arg(dir.join("config.toml"))
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(file)
            .spawn()
            .map_err(|e| format!("cannot start {} ({name}): {e}", exe.display()))?;
        Ok(Proc { name, child, log })
    }

    fn exited(&mut self) -> Option<ExitStatus> {
        self.child.try_wait().ok().flatten()
    }

    /// SIGTERM, then wait up to `limit` for the exit.
    fn terminate(&mut self, limit: Duration) -> Option<ExitStatus> {
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let end = Instant::now() + limit;
        while Instant::now() < end {
            if let Some(s) = self.exited() {
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }

    fn died(&self, status: ExitStatus, when: &str) -> String {
        let log = std::fs::read_to_string(&self.log).unwrap_or_default();
        let tail: Vec<&str> = log.lines().rev().take(5).collect();
        format!(
            "ppgeo {} exited {when} ({status}); last log lines: {}",
            self.name,
            tail.into_iter().rev().collect::<Vec<_>>().join(" | ")
        )
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if self.exited().is_none() && self.terminate(Duration::from_secs(5)).is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// The loaded config with a bench-private camera service, iceoryx2 prefix, zenoh prefix and port
/// (peer mode: the bench and its camera connect straight to the daemon on loopback).
fn private_config(config: &Config, port: u16) -> Result<Config, String> {
    let pid = std::process::id();
    let mut c = config.clone();
    c.models.dir = std::path::absolute(&c.models.dir)
        .map_err(|e| format!("models.dir {}: {e}", c.models.dir))?
        .display()
        .to_string();
    c.camera.service = format!("ppgeo/bench/{pid}/camera");
    c.camera.iceoryx_prefix = crate::ICEORYX_PREFIX.into();
    c.zenoh.prefix = format!("ppgeo/bench/{pid}");
    c.zenoh.mode = "peer".into();
    c.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")];
    c.zenoh.connect = vec![];
    Ok(c)
}

fn rss_of(pid: u32, t_s: f64) -> Option<Rss> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let kib = |key: &str| s.lines().find(|l| l.starts_with(key))?.split_whitespace().nth(1)?.parse().ok();
    Some(Rss { t_s, vm: kib("VmRSS:")?, anon: kib("RssAnon:")?, shmem: kib("RssShmem:")? })
}

impl Live {
    /// File a received message by its type and tick.
    fn record(&mut self, rx_ns: u64, bytes: &[u8]) {
        let Ok(v) = serde_json::from_slice::<Value>(bytes) else { return };
        let Some(tick) = v["tick"].as_u64() else { return };
        if v["reason"] == "shutdown" {
            return;
        }
        match v["type"].as_str() {
            Some("control") => {
                self.controls.insert(tick, (rx_ns, v));
            }
            Some("health") => {
                self.health.insert(tick, v);
            }
            _ => {}
        }
    }
}

/// Run the daemon and the camera, warm up, soak for `opts.soak_secs`, stop. Errors are set-up
/// failures; what goes wrong while running is in `Live::problems`.
pub fn run(config: &Config, opts: &Options) -> Result<Live, String> {
    let cfg = private_config(config, opts.port)?;
    let dir = std::env::temp_dir().join(format!("ppgeo-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let text = toml::to_string(&cfg).map_err(|e| format!("cannot write the bench config: {e}"))?;
    std::fs::write(dir.join("config.toml"), text).map_err(|e| format!("{}: {e}", dir.display()))?;

    let mut daemon = Proc::spawn("daemon", &opts.ppgeo, &dir, &["run"])?;
    let session = ppgeo_runtime::bus::open_peer_of(&cfg.zenoh).map_err(|e| e.to_string())?;
    let (tx, rx) = mpsc::channel::<(u64, Vec<u8>)>();
    let subscribe = |topic: &str| {
        let tx = tx.clone();
        let key = format!("{}/{topic}", cfg.zenoh.prefix);
        session
            .declare_subscriber(&key)
            .callback(move |s| {
                let _ = tx.send((monotonic_ns(), s.payload().to_bytes().into_owned()));
            })
            .wait()
            .map_err(|e| format!("subscribe {key}: {e}"))
    };
    let (_control_sub, _health_sub) = (subscribe("control")?, subscribe("health")?);
    let mut camera_args = vec!["camera".to_string(), "--rate".into(), "30".into(), "--speed".into(), "5".into()];
    match &opts.frames {
        Some(d) => camera_args.extend(["--frames".into(), d.display().to_string()]),
        None => camera_args.extend(["--width", "1280", "--height", "720"].map(String::from)),
    }
    let mut camera =
        Proc::spawn("camera", &opts.ppgeo, &dir, &camera_args.iter().map(String::as_str).collect::<Vec<_>>())?;

    let mut live = Live::default();
    let alive = |live: &mut Live, daemon: &mut Proc, camera: &mut Proc, when: &str| {
        for p in [daemon, camera] {
            if let Some(s) = p.exited() {
                live.problems.push(p.died(s, when));
            }
        }
        live.problems.is_empty()
    };

    log::info!("warm-up: waiting for the first policy control (logs in {})", dir.display());
    let warm_end = Instant::now() + WARM_UP_LIMIT;
    let first = loop {
        if let Ok((rx_ns, bytes)) = rx.recv_timeout(Duration::from_millis(100)) {
            live.record(rx_ns, &bytes);
            if let Some((&tick, _)) = live.controls.iter().find(|(_, (_, c))| c["failsafe"] == false) {
                break Some(tick);
            }
        }
        if !alive(&mut live, &mut daemon, &mut camera, "during the warm-up") {
            break None;
        }
        if Instant::now() >= warm_end {
            live.problems.push(format!("no policy control within {} s of start-up", WARM_UP_LIMIT.as_secs()));
            break None;
        }
    };
    let Some(first) = first else { return Ok(live) };

    live.first_tick = first + 1;
    live.start_ns = monotonic_ns();
    let soak = Duration::from_secs(opts.soak_secs);
    let start = Instant::now();
    log::info!("soak: {} s from tick {}", opts.soak_secs, live.first_tick);
    let mut next_rss = Duration::ZERO;
    while start.elapsed() < soak {
        if start.elapsed() >= next_rss {
            live.rss.extend(rss_of(daemon.child.id(), start.elapsed().as_secs_f64()));
            next_rss += Duration::from_secs(1);
        }
        if let Ok((rx_ns, bytes)) = rx.recv_timeout(Duration::from_millis(100)) {
            live.record(rx_ns, &bytes);
        }
        if !alive(&mut live, &mut daemon, &mut camera, "during the soak") {
            return Ok(live);
        }
    }
    match daemon.terminate(EXIT_LIMIT) {
        Some(s) => {
            live.exit = s.to_string();
            if !s.success() {
                live.problems.push(daemon.died(s, "after SIGTERM"));
            }
        }
        None => live.problems.push(format!("ppgeo run did not exit within {} s of SIGTERM", EXIT_LIMIT.as_secs())),
    }
    if live.problems.is_empty() {
        let _ = std::fs::remove_dir_all(&dir);
    }
    Ok(live)
}
