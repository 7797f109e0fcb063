//! A fixed team of worker threads for one network's convolutions: started once at load, parked
//! between jobs, joined when the network is dropped.
//!
//! Why not a thread per job: a lowered convolution takes 0.3-3 ms, and a fresh thread costs tens
//! of microseconds to start plus its first AMX use (the kernel traps and allocates the thread's
//! tile state). Why not a shared pool: the policy and the PoseNet/DepthNet lane run on different
//! threads at once, and each network's work must not queue behind the other's. A job is split
//! into fixed parts (part 0 on the caller), so which thread computes what never changes the
//! result.
//!
//! Why spin before parking: a network's convolutions come back to back, tens of microseconds
//! apart, and waking a parked thread costs about as much again (a futex wake, and on a VM the
//! hypervisor's wake of an idle vCPU). So after a job the workers, and the caller waiting for
//! them, spin for up to `SPIN` (200 µs) watching the state's atomic mirror before they park on the
//! condvar; past that (between ticks) they sleep and cost nothing. A spinner yields its CPU every
//! few dozen checks: when the scheduler has put the caller and a worker on one CPU (it does, now
//! and then, on a 2-vCPU VM), a spinner that never yields holds the CPU the other needs, and a
//! 0.2 ms network took 2 ms for as long as they stayed there.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How long a worker watches for the next job, and the caller for the parts' end, before parking.
const SPIN: Duration = Duration::from_micros(200);

/// Spin until `done()` or [`SPIN`] has passed (the caller then checks the state under the lock),
/// yielding the CPU every 64 checks.
fn spin_until(done: impl Fn() -> bool) {
    let start = Instant::now();
    while start.elapsed() <= SPIN {
        for _ in 0..64 {
            if done() {
                return;
            }
            std::hint::spin_loop();
        }
        std::thread::yield_now();
    }
}

/// A borrowed job, lifetime erased: [`Team::run`] does not return before every part has finished
/// with it.
#[derive(Clone, Copy)]
struct Job(*const (dyn Fn(usize) + Sync + 'static));

// SAFETY: the pointee is Sync and outlives every use (see Job).
unsafe impl Send for Job {}

struct State {
    epoch: u64,
    job: Option<Job>,
    parts: usize,
    pending: usize,
    panicked: bool,
    shutdown: bool,
}

struct Shared {
    state: Mutex<State>,
    start: Condvar,
    done: Condvar,
    /// Mirrors of `State::epoch` and `State::pending`, written under the lock, read while
    /// spinning. The mutex and condvars stay the protocol: a spin that sees nothing parks.
    epoch: AtomicU64,
    pending: AtomicUsize,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }
}

pub struct Team {
    shared: Arc<Shared>,
    workers: Vec<JoinHandle<()>>,
    /// Held for the length of a job: a second `run` from another thread waits for the first
    /// instead of sharing its workers. (A part must not call `run` on its own team: it would wait
    /// for itself.)
    busy: Mutex<()>,
}

impl Team {
    /// A team of `size` threads in all: the caller of [`run`](Self::run) and `size - 1` workers.
    pub fn new(size: usize) -> std::io::Result<Self> {
        let shared = Arc::new(Shared {
            state: Mutex::new(State { epoch: 0, job: None, parts: 0, pending: 0, panicked: false, shutdown: false }),
            start: Condvar::new(),
            done: Condvar::new(),
            epoch: AtomicU64::new(0),
            pending: AtomicUsize::new(0),
        });
        let mut team = Team { shared, workers: vec![], busy: Mutex::new(()) };
        for part in 1..size.max(1) {
            let shared = team.shared.clone();
            // On an error, dropping `team` stops and joins the workers started so far.
            team.workers.push(
                std::thread::Builder::new().name(format!("ppgeo-conv-{part}")).spawn(move || work(&shared, part))?,
            );
        }
        Ok(team)
    }

    pub fn size(&self) -> usize {
        self.workers.len() + 1
    }

    /// Run `f(0)` .. `f(parts - 1)`, part 0 on this thread, the others on the workers, and return
    /// when all have finished. `parts` is clamped to the team's size. Returns false if a part
    /// panicked (the panic is contained; the team stays usable).
    pub fn run(&self, parts: usize, f: &(dyn Fn(usize) + Sync)) -> bool {
        let parts = parts.clamp(1, self.size());
        if parts == 1 {
            return catch_unwind(AssertUnwindSafe(|| f(0))).is_ok();
        }
        let busy = self.busy.lock().unwrap_or_else(|p| p.into_inner());
        // SAFETY: only the lifetime is erased; this function waits below until no worker holds
        // the job any more.
        let job = Job(unsafe {
            std::mem::transmute::<*const (dyn Fn(usize) + Sync + '_), *const (dyn Fn(usize) + Sync + 'static)>(f)
        });
        {
            let mut s = self.shared.lock();
            s.epoch += 1;
            s.job = Some(job);
            s.parts = parts;
            s.pending = parts - 1;
            s.panicked = false;
            self.shared.pending.store(parts - 1, Ordering::Release);
            self.shared.epoch.store(s.epoch, Ordering::Release);
        }
        self.shared.start.notify_all();
        let mine = catch_unwind(AssertUnwindSafe(|| f(0))).is_ok();
        spin_until(|| self.shared.pending.load(Ordering::Acquire) == 0);
        let mut s = self.shared.lock();
        while s.pending > 0 {
            s = self.shared.done.wait(s).unwrap_or_else(|p| p.into_inner());
        }
        s.job = None;
        drop(busy);
        mine && !s.panicked
    }
}

fn work(shared: &Shared, part: usize) {
    let mut seen = 0;
    loop {
        spin_until(|| shared.epoch.load(Ordering::Acquire) != seen);
        let job = {
            let mut s = shared.lock();
            while s.epoch == seen && !s.shutdown {
                s = shared.start.wait(s).unwrap_or_else(|p| p.into_inner());
            }
            if s.shutdown {
                return;
            }
            seen = s.epoch;
            if part >= s.parts {
                continue;
            }
            s.job.expect("a job is set while parts are pending")
        };
        // SAFETY: Team::run keeps the job alive until `pending` reaches 0, after this call.
        let ok = catch_unwind(AssertUnwindSafe(|| unsafe { (*job.0)(part) })).is_ok();
        let mut s = shared.lock();
        s.panicked |= !ok;
        s.pending -= 1;
        shared.pending.store(s.pending, Ordering::Release);
        if s.pending == 0 {
            shared.done.notify_one();
        }
    }
}

impl Drop for Team {
    fn drop(&mut self) {
        {
            let mut s = self.shared.lock();
            s.shutdown = true;
            // A spinning worker looks at the epoch: make it look at the state.
            s.epoch += 1;
            self.shared.epoch.store(s.epoch, Ordering::Release);
        }
        self.shared.start.notify_all();
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
    }
}

/// Runs `work(0)` .. `work(parts - 1)` over `team` (on this thread alone without one, or for one
/// part) and returns the first error a part reported; a part that panicked is an error too.
pub(super) fn run_parts(
    team: Option<&Team>,
    parts: usize,
    work: &(dyn Fn(usize) -> tract_onnx::prelude::TractResult<()> + Sync),
) -> tract_onnx::prelude::TractResult<()> {
    let team = match team {
        Some(team) if parts > 1 => team,
        _ => return work(0),
    };
    let failure = Mutex::new(None);
    let finished = team.run(parts, &|part| {
        if let Err(e) = work(part) {
            failure.lock().unwrap_or_else(|p| p.into_inner()).get_or_insert(e);
        }
    });
    if let Some(e) = failure.into_inner().unwrap_or_else(|p| p.into_inner()) {
        return Err(e);
    }
    if finished {
        Ok(())
    } else {
        Err(tract_onnx::prelude::TractError::msg("a convolution worker panicked"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    #[test]
    fn every_part_runs_once_per_job() {
        let team = Team::new(3).unwrap();
        let hits: Vec<AtomicUsize> = (0..3).map(|_| AtomicUsize::new(0)).collect();
        for round in 0..200 {
            let parts = 1 + round % 3;
            assert!(team.run(parts, &|p| {
                hits[p].fetch_add(1, Ordering::Relaxed);
            }));
        }
        let counts: Vec<usize> = hits.iter().map(|h| h.load(Ordering::Relaxed)).collect();
        // part 0 in every round, part 1 when parts >= 2 (2 rounds in 3), part 2 in 1 round in 3.
        assert_eq!(counts, vec![200, 133, 66]);
    }

    #[test]
    fn runs_from_two_threads_take_turns() {
        let team = Team::new(2).unwrap();
        let n = AtomicUsize::new(0);
        std::thread::scope(|s| {
            for _ in 0..2 {
                s.spawn(|| {
                    for _ in 0..100 {
                        assert!(team.run(2, &|_| {
                            n.fetch_add(1, Ordering::Relaxed);
                        }));
                    }
                });
            }
        });
        assert_eq!(n.load(Ordering::Relaxed), 400);
    }

    #[test]
    fn a_panicking_part_is_reported_and_the_team_survives() {
        let team = Team::new(2).unwrap();
        assert!(!team.run(2, &|p| assert_ne!(p, 1, "part 1 fails")));
        let n = AtomicUsize::new(0);
        assert!(team.run(2, &|_| {
            n.fetch_add(1, Ordering::Relaxed);
        }));
        assert_eq!(n.load(Ordering::Relaxed), 2);
    }
}
