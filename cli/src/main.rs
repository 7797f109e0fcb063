//! `ppgeo`: the ppgeo-rt command line. One subcommand per job; logs go to stderr, data to stdout.
//! Exit status: 0 success, 1 runtime failure, 2 invalid arguments or config.

mod calib;
mod camera_source;
mod listen;
mod models;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use ppgeo_runtime::config::Config;
use ppgeo_runtime::daemon::logging::LogFormat;
use ppgeo_runtime::daemon::RunOptions;
use ppgeo_runtime::Command as NavCommand;

#[derive(Parser)]
#[command(
    name = "ppgeo",
    version,
    about = "PPGeo driving-policy runtime: camera frames in (iceoryx2), controls out (zenoh)"
)]
struct Cli {
    /// TOML config (default: the embedded config/default.toml).
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    /// Override models.dir from the config.
    #[arg(long, global = true)]
    models: Option<PathBuf>,
    /// Log level on stderr: error, warn, info, debug.
    #[arg(long, global = true, default_value = "info")]
    log: log::LevelFilter,
    /// Log format on stderr: text (under systemd with journald priorities) or json (one object a
    /// line, for log collection).
    #[arg(long, global = true, default_value = "text")]
    log_format: LogFormat,
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run the daemon: fixed-rate policy on the newest camera frame, outputs over zenoh. SIGHUP
    /// reloads the models (failsafe while loading; a release that fails its checks is refused and
    /// the running one goes on); SIGINT/SIGTERM stop with a failsafe control. Under systemd it
    /// reports READY, STATUS and WATCHDOG (sd_notify).
    Run {
        /// Stop after this many ticks (default: until SIGINT/SIGTERM).
        #[arg(long)]
        ticks: Option<u64>,
        /// Write a tick log (what every tick consumed) to FILE, for `ppgeo replay --recording FILE`.
        #[arg(long, value_name = "FILE")]
        record: Option<PathBuf>,
    },
    /// Publish camera frames into iceoryx2 (and optionally a vehicle state over zenoh).
    Camera(camera_source::Args),
    /// Subscribe to the daemon's outputs and print them as JSON lines.
    Listen(listen::Args),
    /// Record camera samples from iceoryx2 into a file (for replay one frame a tick, or calibration).
    Record {
        #[arg(long)]
        out: PathBuf,
        /// Stop after this many frames.
        #[arg(long, default_value_t = 100)]
        count: u64,
        /// Give up after this many seconds.
        #[arg(long, default_value_t = 60.0)]
        timeout: f64,
    },
    /// Replay on logical time, every message as a JSON line: a tick log (`run --record`)
    /// reproduces the live run; camera frames run one a tick with a constant vehicle state.
    Replay {
        /// An image folder.
        #[arg(long, conflicts_with = "recording")]
        frames: Option<PathBuf>,
        /// A tick log (`ppgeo run --record`) or a camera recording (`ppgeo record`).
        #[arg(long)]
        recording: Option<PathBuf>,
        /// Output file (default: stdout).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Vehicle speed for camera frames, m/s (a tick log has its own).
        #[arg(long, default_value_t = 5.0)]
        speed: f32,
        /// Navigation command for camera frames (a tick log has its own).
        #[arg(long, default_value = "LANE_FOLLOW", value_parser = parse_command)]
        command: NavCommand,
    },
    /// Camera intrinsics from a recording (PoseNet's heads), and PPGeo's photometric check of them.
    #[command(subcommand)]
    Calib(calib::Cmd),
    /// Validate the config and the models (hashes, shapes, a warm-up run); non-zero exit on failure.
    Check,
    /// The models store on the vehicle: install a release, roll back, list.
    #[command(subcommand)]
    Models(models::Cmd),
}

pub fn parse_command(s: &str) -> Result<NavCommand, String> {
    NavCommand::from_name(s).ok_or_else(|| format!("{s:?} is not one of LEFT, RIGHT, STRAIGHT, LANE_FOLLOW"))
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    ppgeo_runtime::daemon::logging::log_to_stderr("ppgeo", cli.log, cli.log_format);
    let config = match Config::resolve(cli.config.as_deref(), cli.models.as_deref()) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("ppgeo: invalid config: {e}");
            return ExitCode::from(2);
        }
    };
    ppgeo_runtime::daemon::install_signal_handlers();
    let result = match cli.command {
        Cmd::Run { ticks, record } => {
            ppgeo_runtime::daemon::run(&config, &RunOptions { max_ticks: ticks, record }).map_err(|e| e.to_string())
        }
        Cmd::Camera(args) => camera_source::run(&config, args),
        Cmd::Listen(args) => listen::run(&config, args),
        Cmd::Record { out, count, timeout } => record(&config, &out, count, timeout),
        Cmd::Replay { frames, recording, out, speed, command } => {
            replay(&config, cli.models.as_deref(), frames, recording, out, speed, command)
        }
        Cmd::Calib(cmd) => calib::run(&config, cmd),
        Cmd::Check => check(&config),
        Cmd::Models(cmd) => models::run(&config, cmd),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("ppgeo: error: {e}");
            ExitCode::from(1)
        }
    }
}

fn record(config: &Config, out: &std::path::Path, count: u64, timeout: f64) -> Result<(), String> {
    use ppgeo_runtime::camera::CameraSubscriber;
    use ppgeo_runtime::record::RecordingWriter;
    let sub =
        CameraSubscriber::open(&config.camera.iceoryx_prefix, &config.camera.service).map_err(|e| e.to_string())?;
    let file = std::fs::File::create(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let mut w = RecordingWriter::new(std::io::BufWriter::new(file)).map_err(|e| e.to_string())?;
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs_f64(timeout);
    let mut n = 0;
    let mut last_seq = None;
    let mut held = None;
    while n < count && std::time::Instant::now() < deadline && !ppgeo_runtime::daemon::stop_requested() {
        let drained = sub.drain(&mut held, &mut last_seq).map_err(|e| e.to_string())?;
        if let (true, Some(s)) = (drained.received, &held) {
            w.write(s.user_header(), s.payload()).map_err(|e| e.to_string())?;
            n += 1;
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    w.finish().map_err(|e| e.to_string())?;
    log::info!("recorded {n} frames to {}", out.display());
    if n == 0 {
        return Err("no camera frames arrived".into());
    }
    Ok(())
}

fn replay(
    config: &Config,
    models: Option<&std::path::Path>,
    frames: Option<PathBuf>,
    recording: Option<PathBuf>,
    out: Option<PathBuf>,
    speed: f32,
    command: NavCommand,
) -> Result<(), String> {
    use ppgeo_runtime::record::{self, Recording};
    use ppgeo_runtime::replay;
    let input = match (&frames, &recording) {
        (Some(dir), None) => Recording::Camera(replay::frames_from_dir(dir, config.period_ns())?),
        (None, Some(file)) => record::read(file).map_err(|e| e.to_string())?,
        _ => return Err("give --frames DIR or --recording FILE".into()),
    };
    let mut sink: Box<dyn std::io::Write> = match &out {
        Some(p) => {
            Box::new(std::io::BufWriter::new(std::fs::File::create(p).map_err(|e| format!("{}: {e}", p.display()))?))
        }
        None => Box::new(std::io::stdout().lock()),
    };
    let n = match &input {
        Recording::Camera(frames) => replay::replay_frames(config, frames, speed, command, &mut *sink),
        Recording::Ticks(log) => {
            log::info!(
                "a tick log: replaying with its own config, vehicle state and convolution path ({:?})",
                log.header.conv
            );
            replay::replay_log(log, models, &mut *sink)
        }
    }
    .map_err(|e| e.to_string())?;
    sink.flush().map_err(|e| e.to_string())?;
    log::info!("replayed {n} ticks");
    Ok(())
}

fn check(config: &Config) -> Result<(), String> {
    use ppgeo_runtime::{GeometryLane, Manifest, Policy};
    let dir = std::path::Path::new(&config.models.dir);
    let m = Manifest::load(dir).map_err(|e| e.to_string())?;
    m.verify_files().map_err(|e| e.to_string())?;
    let compute = config.compute(config.models.threads, &m);
    let mut policy = Policy::load(&m, compute).map_err(|e| e.to_string())?;
    let out = policy.run(0.0, NavCommand::LaneFollow).map_err(|e| e.to_string())?;
    GeometryLane::load(&m, config.compute(1, &m)).map_err(|e| e.to_string())?;
    println!(
        "config: ok (rate {} Hz, camera {:?}, outputs {}/*)",
        config.rate.rate_hz, config.camera.service, config.zenoh.prefix
    );
    println!(
        "models: ok (release {}: {} files in {}, hashes verified{})",
        m.release_id(),
        m.files.len(),
        std::fs::canonicalize(dir).unwrap_or(dir.to_path_buf()).display(),
        match m.untrained_files() {
            files if files.is_empty() => String::new(),
            files => format!(", UNTRAINED weights in {}", files.join(", ")),
        }
    );
    println!(
        "compute: {} thread(s), convolutions {:?} (models.conv = {:?}{})",
        compute.threads.0,
        compute.conv,
        config.models.conv,
        match &m.int8 {
            Some(c) => format!(
                "; the export's int8 check: {} the accuracy bound",
                if c.within_bound { "within" } else { "OUTSIDE" }
            ),
            None => "; no int8 calibration in the manifest".into(),
        }
    );
    println!("warm-up: control {:?}", out.control.map(|c| (c.steer, c.throttle, c.brake)));
    Ok(())
}
