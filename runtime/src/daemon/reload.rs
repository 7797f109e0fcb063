//! The daemon's models, loaded at start and again on SIGHUP: loading a release (the models link
//! resolved once, every network warmed up), and the reload that swaps it in between two ticks or
//! refuses it. While new models load, every tick publishes the failsafe (`models_reloading`); a
//! refused release leaves the running one in place and health DEGRADED `models_rejected` until a
//! reload succeeds (docs/deployment.md).

use std::path::{Path, PathBuf};
use std::thread::JoinHandle;

use super::DaemonError;
use crate::config::Config;
use crate::driver::{self, Driver, Loaded};
use crate::geometry::Intrinsics;
use crate::lane::ThreadLane;
use crate::messages::{detail, HealthMsg, HealthState, Reason};
use crate::model::Compute;
use crate::notify::Notifier;
use crate::pipeline::GeometryLane;
use crate::Manifest;

pub type Detail = heapless::String<160>;

/// The networks of one release, loaded and warmed up.
pub struct Models {
    /// The release folder the models link resolved to when loading began.
    pub dir: PathBuf,
    pub id: String,
    /// The release's networks with untrained weights (file names).
    pub untrained_files: Vec<String>,
    pub compute: Compute,
    pub known_k: Option<Intrinsics>,
    pub loaded: Loaded,
    /// Why the warm-up run's outputs were unusable, if they were.
    pub warm_up: Result<(), String>,
}

/// Load `models.dir` as it is now: the link (if it is one) is resolved once, so a swap during the
/// load cannot mix two releases. Then every network runs once.
pub fn load_models(config: &Config) -> Result<Models, DaemonError> {
    let link = Path::new(&config.models.dir);
    let dir = std::fs::canonicalize(link)
        .map_err(|source| DaemonError::Io { what: format!("models folder {}", link.display()), source })?;
    let manifest = Manifest::load(&dir)?;
    let compute = config.compute(config.models.threads, &manifest);
    let known_k = crate::calibration::known_k(&config.perception.calibration_file, &manifest.preprocessing)
        .map_err(DaemonError::Config)?;
    let mut loaded = driver::load(config, &manifest, compute, known_k)?;
    let warm_up = loaded.warm_up();
    Ok(Models {
        dir,
        id: manifest.release_id().to_string(),
        untrained_files: manifest.untrained_files(),
        compute,
        known_k,
        loaded,
        warm_up,
    })
}

pub fn start_lane(lane: Option<GeometryLane>, input_len: usize, cpu: i32) -> Result<Option<ThreadLane>, DaemonError> {
    lane.map(|l| ThreadLane::spawn(l, input_len, cpu))
        .transpose()
        .map_err(|source| DaemonError::Io { what: "cannot start the lane thread".into(), source })
}

/// Which release runs, a load in progress, and why the last reload was refused.
pub struct Reload {
    running: String,
    loading: Option<(JoinHandle<Result<Models, DaemonError>>, Detail)>,
    rejected: Option<Detail>,
}

impl Reload {
    pub fn new(running: String) -> Self {
        Reload { running, loading: None, rejected: None }
    }

    /// The release whose networks run now.
    pub fn running(&self) -> &str {
        &self.running
    }

    /// SIGHUP: start loading what the models link names now, unless a load is under way or the
    /// daemon records a tick log (which would no longer replay).
    pub fn request(&mut self, config: &Config, recording: bool, notifier: &mut Notifier) -> Result<(), DaemonError> {
        if recording {
            log::error!("reload refused: a tick log is being recorded, and it would no longer replay; restart the daemon to change models");
            self.rejected = Some(detail("reload refused while recording a tick log: restart to change models"));
            return Ok(());
        }
        if self.loading.is_some() {
            return Ok(());
        }
        let dir = &config.models.dir;
        log::info!("SIGHUP: loading models from {dir} (failsafe until they are ready)");
        notifier.reloading(format_args!("loading models from {dir}"));
        let text = detail(format_args!("loading models from {dir} (was {})", self.running));
        let config = config.clone();
        let handle = std::thread::Builder::new()
            .name("ppgeo-reload".into())
            .spawn(move || load_models(&config))
            .map_err(|source| DaemonError::Io { what: "cannot start the loader thread".into(), source })?;
        self.loading = Some((handle, text));
        Ok(())
    }

    /// At the start of a tick: a load that finished takes effect from this tick on, or is refused.
    pub fn poll(&mut self, config: &Config, driver: &mut Driver<ThreadLane>, notifier: &mut Notifier) {
        if !self.loading.as_ref().is_some_and(|(h, _)| h.is_finished()) {
            return;
        }
        let (handle, _) = self.loading.take().expect("checked");
        let refused = match handle.join() {
            Ok(Ok(Models { warm_up: Ok(()), id, dir, loaded, .. })) => {
                match start_lane(loaded.lane, loaded.engine.policy.image().len(), config.rate.lane_cpu) {
                    Ok(lane) => {
                        let old = driver.replace(loaded.engine, lane);
                        // Dropping a lane thread waits for its job: not on the tick path.
                        std::thread::spawn(move || drop(old));
                        log::info!("models reloaded: now {id} ({}), was {}", dir.display(), self.running);
                        self.running = id;
                        None
                    }
                    Err(e) => Some(e.to_string()),
                }
            }
            Ok(Ok(Models { warm_up: Err(e), dir, .. })) => Some(format!("{}: warm-up run: {e}", dir.display())),
            Ok(Err(e)) => Some(e.to_string()),
            Err(_) => Some("the loader thread panicked".into()),
        };
        self.rejected = refused.map(|why| {
            log::error!("reload refused, keeping models {}: {why}", self.running);
            detail(format_args!("reload refused, still {}: {why}", self.running))
        });
        notifier.ready(format_args!("running, models {}", self.running));
    }

    /// While new models load: the failsafe's detail.
    pub fn loading(&self) -> Option<&Detail> {
        self.loading.as_ref().map(|(_, text)| text)
    }

    /// A tick that is otherwise OK is DEGRADED `models_rejected` after a refused reload.
    pub fn mark(&self, health: &mut HealthMsg) {
        if let (Some(why), HealthState::Ok) = (&self.rejected, health.state) {
            health.state = HealthState::Degraded;
            health.reason = Reason::ModelsRejected;
            health.detail = why.clone();
        }
    }
}
