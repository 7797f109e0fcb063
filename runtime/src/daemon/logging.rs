//! The command-line tools' log: our crates' records on stderr, one line each, tagged with the tool
//! (data goes to stdout).

struct StderrLogger {
    tag: &'static str,
}

impl log::Log for StderrLogger {
    fn enabled(&self, m: &log::Metadata) -> bool {
        m.target().starts_with("ppgeo")
    }

    fn log(&self, r: &log::Record) {
        if self.enabled(r.metadata()) {
            eprintln!("[{} {}] {}", self.tag, r.level().as_str().to_lowercase(), r.args());
        }
    }

    fn flush(&self) {}
}

/// Log at `level` and above to stderr as `[tag level] message`. Call once, at start.
pub fn log_to_stderr(tag: &'static str, level: log::LevelFilter) {
    let logger: &'static StderrLogger = Box::leak(Box::new(StderrLogger { tag }));
    let _ = log::set_logger(logger);
    log::set_max_level(level);
}
