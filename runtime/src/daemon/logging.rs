//! The command-line tools' log: our crates' records on stderr, one line each (data goes to
//! stdout).
//! - text: `[tool level] message`; under systemd (stderr is the journal, `$JOURNAL_STREAM`), each
//!   line starts with its syslog priority (`<3>` error ... `<7>` debug), which journald turns into
//!   the entry's priority, so `journalctl -p warning` works.
//! - json: one object a line, `{"ts_ns":…,"level":"warn","tool":"ppgeo","msg":"…"}` (`ts_ns`:
//!   CLOCK_REALTIME), for fleet log collection.

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LogFormat {
    Text,
    Json,
}

impl std::str::FromStr for LogFormat {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "text" => Ok(LogFormat::Text),
            "json" => Ok(LogFormat::Json),
            _ => Err(format!("{s:?} is not text or json")),
        }
    }
}

struct StderrLogger {
    tag: &'static str,
    format: LogFormat,
    journal: bool,
}

impl log::Log for StderrLogger {
    fn enabled(&self, m: &log::Metadata) -> bool {
        m.target().starts_with("ppgeo")
    }

    fn log(&self, r: &log::Record) {
        if !self.enabled(r.metadata()) {
            return;
        }
        let level = r.level().as_str().to_lowercase();
        match self.format {
            LogFormat::Text if self.journal => {
                eprintln!("<{}>[{} {level}] {}", priority(r.level()), self.tag, r.args())
            }
            LogFormat::Text => eprintln!("[{} {level}] {}", self.tag, r.args()),
            LogFormat::Json => {
                let ts_ns = std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(0, |d| d.as_nanos() as u64);
                let line = serde_json::json!({
                    "ts_ns": ts_ns, "level": level, "tool": self.tag, "msg": r.args().to_string(),
                });
                eprintln!("{line}");
            }
        }
    }

    fn flush(&self) {}
}

/// syslog(3) priority of a log level.
fn priority(level: log::Level) -> u8 {
    match level {
        log::Level::Error => 3,
        log::Level::Warn => 4,
        log::Level::Info => 6,
        log::Level::Debug | log::Level::Trace => 7,
    }
}

/// Whether stderr is the journal: `$JOURNAL_STREAM` is `device:inode` of the stream systemd
/// connected, and stderr is that stream (not redirected elsewhere by a wrapper).
fn stderr_is_journal() -> bool {
    use std::os::unix::fs::MetadataExt;
    let Some((dev, ino)) = std::env::var("JOURNAL_STREAM").ok().and_then(|v| {
        let (d, i) = v.split_once(':')?;
        Some((d.parse::<u64>().ok()?, i.parse::<u64>().ok()?))
    }) else {
        return false;
    };
    std::fs::metadata("/proc/self/fd/2").is_ok_and(|m| m.dev() == dev && m.ino() == ino)
}

/// Log at `level` and above to stderr in `format`. Call once, at start.
pub fn log_to_stderr(tag: &'static str, level: log::LevelFilter, format: LogFormat) {
    let logger: &'static StderrLogger = Box::leak(Box::new(StderrLogger { tag, format, journal: stderr_is_journal() }));
    let _ = log::set_logger(logger);
    log::set_max_level(level);
}
