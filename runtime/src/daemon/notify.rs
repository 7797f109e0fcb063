//! The systemd notify protocol (sd_notify(3)), spoken directly: datagrams of `KEY=value` lines to
//! the unix socket named by `$NOTIFY_SOCKET` (a path, or `@name` for the abstract namespace).
//!
//! - `READY=1` once the models are loaded, warmed up, and the loop is about to run its first tick;
//!   again after a reload.
//! - `RELOADING=1` while new models load on SIGHUP; `STOPPING=1` on the way out.
//! - `STATUS=` the health state and reason, whenever they change.
//! - `WATCHDOG=1` from the tick loop after every completed tick, so a hung loop stops the pings and
//!   systemd kills and restarts the daemon. `WATCHDOG_USEC=` sets the timeout from the rate.
//!
//! Without `$NOTIFY_SOCKET` (not started by systemd) every call does nothing. The socket is
//! non-blocking and messages are formatted on the stack: a slow or absent service manager never
//! stalls the tick, and the tick path allocates nothing.

use std::io::Write;
use std::os::unix::net::UnixDatagram;
use std::time::Duration;

pub struct Notifier {
    socket: Option<UnixDatagram>,
    /// `$WATCHDOG_USEC` when systemd enabled the watchdog for this process.
    watchdog: Option<Duration>,
    send_failed: bool,
}

impl Notifier {
    /// A notifier for this process from `$NOTIFY_SOCKET` and `$WATCHDOG_USEC` / `$WATCHDOG_PID`.
    /// An unusable socket is a warning, not an error: the daemon runs unsupervised.
    pub fn from_env() -> Self {
        let Some(addr) = std::env::var_os("NOTIFY_SOCKET") else { return Self::none() };
        let for_us = std::env::var("WATCHDOG_PID").map_or(true, |p| p.parse() == Ok(std::process::id()));
        let watchdog = std::env::var("WATCHDOG_USEC")
            .ok()
            .and_then(|v| v.parse::<u64>().ok())
            .filter(|&us| us > 0 && for_us)
            .map(Duration::from_micros);
        Self::connect(&addr, watchdog).unwrap_or_else(|e| {
            log::warn!("NOTIFY_SOCKET={}: {e}; not reporting to systemd", addr.to_string_lossy());
            Self::none()
        })
    }

    /// A notifier to the socket at `addr` (a path, or `@name`), with the watchdog on when
    /// `watchdog` is given.
    pub fn connect(addr: &std::ffi::OsStr, watchdog: Option<Duration>) -> std::io::Result<Self> {
        Ok(Notifier { socket: Some(connect(addr)?), watchdog, send_failed: false })
    }

    /// A notifier that says nothing (replay, tools).
    pub fn none() -> Self {
        Notifier { socket: None, watchdog: None, send_failed: false }
    }

    pub fn enabled(&self) -> bool {
        self.socket.is_some()
    }

    /// The watchdog timeout systemd gave this process, if any.
    pub fn watchdog(&self) -> Option<Duration> {
        self.watchdog
    }

    /// Set the watchdog timeout (only when systemd enabled a watchdog for this unit).
    pub fn set_watchdog(&mut self, timeout: Duration) {
        if self.watchdog.is_some() {
            self.watchdog = Some(timeout);
            self.send(format_args!("WATCHDOG_USEC={}", timeout.as_micros()));
        }
    }

    pub fn ready(&mut self, status: impl std::fmt::Display) {
        self.send(format_args!("READY=1\nSTATUS={status}"));
    }

    /// Reloading, with the CLOCK_MONOTONIC time systemd's notify-reload units ask for.
    pub fn reloading(&mut self, status: impl std::fmt::Display) {
        let usec = crate::clock::monotonic_ns() / 1000;
        self.send(format_args!("RELOADING=1\nMONOTONIC_USEC={usec}\nSTATUS={status}"));
    }

    pub fn stopping(&mut self) {
        self.send(format_args!("STOPPING=1\nSTATUS=stopping"));
    }

    pub fn status(&mut self, status: impl std::fmt::Display) {
        self.send(format_args!("STATUS={status}"));
    }

    /// The loop completed a tick.
    pub fn watchdog_ping(&mut self) {
        if self.watchdog.is_some() {
            self.send(format_args!("WATCHDOG=1"));
        }
    }

    fn send(&mut self, message: std::fmt::Arguments) {
        let Some(socket) = &self.socket else { return };
        let mut buf = [0u8; 512];
        let mut cursor = std::io::Cursor::new(&mut buf[..]);
        // A message longer than the buffer is cut; STATUS text is the only open-ended part.
        let _ = cursor.write_fmt(message);
        let n = cursor.position() as usize;
        if let Err(e) = socket.send(&buf[..n]) {
            if !self.send_failed {
                log::warn!("cannot notify systemd: {e} (further failures are not logged)");
                self.send_failed = true;
            }
        }
    }
}

fn connect(addr: &std::ffi::OsStr) -> std::io::Result<UnixDatagram> {
    use std::os::unix::ffi::OsStrExt;
    let socket = UnixDatagram::unbound()?;
    let bytes = addr.as_bytes();
    match bytes.first() {
        Some(b'@') => {
            use std::os::linux::net::SocketAddrExt;
            let a = std::os::unix::net::SocketAddr::from_abstract_name(&bytes[1..])?;
            socket.connect_addr(&a)?;
        }
        Some(b'/') => socket.connect(addr)?,
        _ => {
            return Err(std::io::Error::new(std::io::ErrorKind::InvalidInput, "not an absolute path or @abstract name"))
        }
    }
    socket.set_nonblocking(true)?;
    Ok(socket)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn receive(server: &UnixDatagram) -> Vec<String> {
        server.set_nonblocking(true).unwrap();
        let mut out = vec![];
        let mut buf = [0u8; 1024];
        while let Ok(n) = server.recv(&mut buf) {
            out.push(String::from_utf8(buf[..n].to_vec()).unwrap());
        }
        out
    }

    #[test]
    fn messages_reach_a_real_socket_by_path_and_abstract_name() {
        let dir = std::env::temp_dir().join(format!("ppgeo-notify-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("notify.sock");
        let _ = std::fs::remove_file(&path);
        let server = UnixDatagram::bind(&path).unwrap();
        let socket = connect(path.as_os_str()).unwrap();
        let mut n = Notifier { socket: Some(socket), watchdog: Some(Duration::from_secs(2)), send_failed: false };
        n.ready("ok");
        n.watchdog_ping();
        n.set_watchdog(Duration::from_millis(1500));
        n.reloading("loading");
        n.stopping();
        let got = receive(&server);
        assert_eq!(got[0], "READY=1\nSTATUS=ok");
        assert_eq!(got[1], "WATCHDOG=1");
        assert_eq!(got[2], "WATCHDOG_USEC=1500000");
        assert!(
            got[3].starts_with("RELOADING=1\nMONOTONIC_USEC=") && got[3].ends_with("\nSTATUS=loading"),
            "{}",
            got[3]
        );
        assert_eq!(got[4], "STOPPING=1\nSTATUS=stopping");
        assert_eq!(got.len(), 5);

        let name = format!("ppgeo-notify-test-{}", std::process::id());
        use std::os::linux::net::SocketAddrExt;
        let server =
            UnixDatagram::bind_addr(&std::os::unix::net::SocketAddr::from_abstract_name(&name).unwrap()).unwrap();
        let mut n = Notifier { socket: Some(connect(format!("@{name}").as_ref()).unwrap()), ..Notifier::none() };
        n.status("failsafe: camera_absent");
        n.watchdog_ping(); // no watchdog enabled: nothing sent
        assert_eq!(receive(&server), vec!["STATUS=failsafe: camera_absent".to_string()]);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_relative_or_missing_socket_is_refused_with_a_reason() {
        assert!(connect("relative.sock".as_ref()).unwrap_err().to_string().contains("absolute path"));
        assert!(connect("/nonexistent/ppgeo/notify.sock".as_ref()).is_err());
    }

    #[test]
    fn a_long_status_is_cut_not_refused() {
        let name = format!("ppgeo-notify-long-{}", std::process::id());
        use std::os::linux::net::SocketAddrExt;
        let server =
            UnixDatagram::bind_addr(&std::os::unix::net::SocketAddr::from_abstract_name(&name).unwrap()).unwrap();
        let mut n = Notifier { socket: Some(connect(format!("@{name}").as_ref()).unwrap()), ..Notifier::none() };
        n.status("x".repeat(2000));
        let got = receive(&server);
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].len(), 512);
        assert!(got[0].starts_with("STATUS=xxx"));
    }
}
