//! CLOCK_MONOTONIC time in nanoseconds (and its offset to CLOCK_REALTIME), absolute-deadline sleep, and best-effort real-time set-up
//! (CPU pinning, SCHED_FIFO) that warns instead of failing when not permitted.

/// CLOCK_MONOTONIC now, in ns: the clock camera drivers stamp frames with.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: valid pointer to a timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// CLOCK_REALTIME minus CLOCK_MONOTONIC, now (ROS stamps are wall-clock time).
pub fn realtime_offset_ns() -> i64 {
    let real = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as i64);
    real - monotonic_ns() as i64
}

/// Sleep until the absolute CLOCK_MONOTONIC time `deadline_ns` (no drift from wake-up latency).
pub fn sleep_until_ns(deadline_ns: u64) {
    let ts = libc::timespec { tv_sec: (deadline_ns / 1_000_000_000) as _, tv_nsec: (deadline_ns % 1_000_000_000) as _ };
    loop {
        // SAFETY: valid timespec; a null remainder is allowed with TIMER_ABSTIME.
        let r = unsafe { libc::clock_nanosleep(libc::CLOCK_MONOTONIC, libc::TIMER_ABSTIME, &ts, std::ptr::null_mut()) };
        if r != libc::EINTR {
            return;
        }
    }
}

/// Pin the calling thread to `cpu` (if >= 0) and request SCHED_FIFO at `priority` (if > 0).
/// Returns warnings for what could not be done; never fails.
pub fn realtime_setup(what: &str, cpu: i32, priority: i32) -> Vec<String> {
    let mut warnings = vec![];
    if cpu >= 0 {
        // SAFETY: cpu_set_t is plain data; CPU_SET bounds are checked by the config (< 1024).
        unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            libc::CPU_SET(cpu as usize, &mut set);
            if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
                warnings.push(format!("{what}: cannot pin to CPU {cpu}: {}", std::io::Error::last_os_error()));
            }
        }
    }
    if priority > 0 {
        let param = libc::sched_param { sched_priority: priority };
        // SAFETY: valid sched_param for the calling thread (pid 0).
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
            warnings.push(format!(
                "{what}: SCHED_FIFO priority {priority} not permitted ({}); running with normal scheduling",
                std::io::Error::last_os_error()
            ));
        }
    }
    warnings
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_advances_and_sleep_reaches_deadline() {
        let t0 = monotonic_ns();
        sleep_until_ns(t0 + 2_000_000);
        assert!(monotonic_ns() >= t0 + 2_000_000);
    }
}
