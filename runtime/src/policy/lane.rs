//! The PoseNet/DepthNet lane behind a [`Lane`]: the tick driver hands it (previous, current)
//! network inputs and later collects the result, never waiting for it.
//!
//! Two implementations with the same arithmetic (the same [`GeometryLane`], loaded with the same
//! compute settings): [`ThreadLane`] runs on its own thread, on the other core, for the live
//! daemon; [`InlineLane`] runs at hand-over and releases the result in the tick a recording says
//! it came back (or the next tick), for replay.

use std::sync::mpsc;

use crate::clock::realtime_setup;
use crate::messages::Stamp;
use crate::pipeline::{GeometryLane, LaneOutput};

/// What comes back from the lane: the stamp of the tick whose inputs it ran on, and its outputs
/// (or why it failed).
#[derive(Clone, Debug, PartialEq)]
pub struct LaneResult {
    pub stamp: Stamp,
    pub out: Result<LaneOutput, String>,
}

pub trait Lane {
    /// Hand over a job without waiting; false when the lane is still busy with the last one.
    fn submit(&mut self, stamp: Stamp, prev: &[f32], cur: &[f32]) -> bool;
    /// The last job's result, if it is back by now. Called once per tick, before any submit.
    fn poll(&mut self) -> Option<LaneResult>;
}

/// One job's buffers, made once and passed back and forth between the loop and the lane thread.
struct Job {
    stamp: Stamp,
    prev: Box<[f32]>,
    cur: Box<[f32]>,
}

struct Done {
    job: Job,
    out: Result<LaneOutput, String>,
}

/// The live lane: a thread with its own networks, fed through one-slot channels.
pub struct ThreadLane {
    jobs: Option<mpsc::SyncSender<Job>>,
    done: mpsc::Receiver<Done>,
    /// The job buffers while no job is in flight.
    spare: Option<Job>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl ThreadLane {
    /// Start the lane thread on `cpu` (negative: no pinning) for inputs of `input_len` floats.
    pub fn spawn(mut lane: GeometryLane, input_len: usize, cpu: i32) -> std::io::Result<Self> {
        let (jobs_tx, jobs_rx) = mpsc::sync_channel::<Job>(1);
        let (done_tx, done_rx) = mpsc::sync_channel::<Done>(1);
        let thread = std::thread::Builder::new().name("ppgeo-lane".into()).spawn(move || {
            for w in realtime_setup("lane", cpu, 0) {
                log::warn!("{w}");
            }
            while let Ok(job) = jobs_rx.recv() {
                let out = lane.run(&job.prev, &job.cur).map_err(|e| e.to_string());
                if done_tx.send(Done { job, out }).is_err() {
                    return;
                }
            }
        })?;
        let stamp = Stamp { tick: 0, frame_seq: None, capture_ns: None, publish_ns: 0 };
        let spare = Job { stamp, prev: vec![0.0; input_len].into(), cur: vec![0.0; input_len].into() };
        Ok(ThreadLane { jobs: Some(jobs_tx), done: done_rx, spare: Some(spare), thread: Some(thread) })
    }
}

impl Lane for ThreadLane {
    fn submit(&mut self, stamp: Stamp, prev: &[f32], cur: &[f32]) -> bool {
        let (Some(mut job), Some(jobs)) = (self.spare.take(), self.jobs.as_ref()) else { return false };
        job.stamp = stamp;
        job.prev.copy_from_slice(prev);
        job.cur.copy_from_slice(cur);
        match jobs.try_send(job) {
            Ok(()) => true,
            Err(mpsc::TrySendError::Full(job) | mpsc::TrySendError::Disconnected(job)) => {
                self.spare = Some(job);
                false
            }
        }
    }

    fn poll(&mut self) -> Option<LaneResult> {
        let done = self.done.try_recv().ok()?;
        let result = LaneResult { stamp: done.job.stamp, out: done.out };
        self.spare = Some(done.job);
        Some(result)
    }
}

impl Drop for ThreadLane {
    fn drop(&mut self) {
        self.jobs = None; // the thread's recv fails and it returns
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The replay lane: runs the job at hand-over, on the caller's thread, and holds the result until
/// the tick it is released in.
pub struct InlineLane {
    lane: GeometryLane,
    pending: Option<LaneResult>,
    /// Whether the next poll releases a pending result (replay of a live run: as recorded; replay
    /// of camera frames: always, so a result comes back in the tick after its hand-over).
    release: bool,
}

impl InlineLane {
    pub fn new(lane: GeometryLane) -> Self {
        InlineLane { lane, pending: None, release: true }
    }

    /// Whether the result in flight comes back in the coming tick.
    pub fn release_next_poll(&mut self, release: bool) {
        self.release = release;
    }

    pub fn in_flight(&self) -> bool {
        self.pending.is_some()
    }
}

impl Lane for InlineLane {
    fn submit(&mut self, stamp: Stamp, prev: &[f32], cur: &[f32]) -> bool {
        if self.pending.is_some() {
            return false;
        }
        let out = self.lane.run(prev, cur).map_err(|e| e.to_string());
        self.pending = Some(LaneResult { stamp, out });
        true
    }

    fn poll(&mut self) -> Option<LaneResult> {
        if self.release {
            self.pending.take()
        } else {
            None
        }
    }
}
