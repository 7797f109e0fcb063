//! Signals as requests that the long-running subcommands poll: SIGINT/SIGTERM stop, SIGHUP asks
//! the daemon to reload its models.

use std::sync::atomic::{AtomicBool, Ordering};

static STOP: AtomicBool = AtomicBool::new(false);
static RELOAD: AtomicBool = AtomicBool::new(false);

extern "C" fn on_stop(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

extern "C" fn on_reload(_: libc::c_int) {
    RELOAD.store(true, Ordering::SeqCst);
}

/// SIGINT and SIGTERM become a stop request.
pub fn install_signal_handlers() {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_stop as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_stop as *const () as libc::sighandler_t);
    }
}

/// SIGHUP becomes a reload request (the daemon only: the other tools keep its default, to end).
pub fn install_reload_handler() {
    // SAFETY: as above.
    unsafe {
        libc::signal(libc::SIGHUP, on_reload as *const () as libc::sighandler_t);
    }
}

pub fn stop_requested() -> bool {
    STOP.load(Ordering::SeqCst)
}

/// Whether SIGHUP arrived since the last call (the request is taken).
pub fn take_reload_request() -> bool {
    RELOAD.swap(false, Ordering::SeqCst)
}
