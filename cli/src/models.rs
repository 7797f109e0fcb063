//! `ppgeo models`: the models store on the vehicle (runtime::release). The daemon runs the release
//! the models link points to; install and rollback swap the link atomically, and the daemon picks
//! the new release up on SIGHUP (`systemctl reload ppgeo`).

use std::path::PathBuf;

use clap::Subcommand;
use ppgeo_runtime::config::Config;
use ppgeo_runtime::release::Store;

#[derive(Subcommand)]
pub enum Cmd {
    /// Verify an exported models folder (manifest and every file's sha256), copy it into the
    /// store next to the current release, and point the models link (models.dir) at it.
    Install {
        /// The folder `python -m ppgeo_export` wrote.
        dir: PathBuf,
    },
    /// Point the models link back at the release before the last install (and that one becomes
    /// the previous).
    Rollback,
    /// The releases in the store, which one is current and which is previous.
    List,
}

pub fn run(config: &Config, cmd: Cmd) -> Result<(), String> {
    let store = Store::for_link(std::path::Path::new(&config.models.dir));
    match cmd {
        Cmd::Install { dir } => {
            log::info!("verifying {} and copying it into {}", dir.display(), store.releases.display());
            let done = store.install(&dir).map_err(|e| e.to_string())?;
            println!(
                "installed {} ({}){}",
                done.id,
                done.release.display(),
                if done.already_stored { ", already in the store" } else { "" }
            );
            match &done.replaced {
                Some(old) => println!("previous: {} (`ppgeo models rollback` goes back to it)", old.display()),
                None => println!("previous: unchanged"),
            }
            println!("{} -> {}", store.link.display(), done.release.display());
            reload_hint();
        }
        Cmd::Rollback => {
            let (now, was) = store.rollback().map_err(|e| e.to_string())?;
            println!("{} -> {} (was {})", store.link.display(), now.display(), was.display());
            reload_hint();
        }
        Cmd::List => {
            let releases = store.list().map_err(|e| e.to_string())?;
            if releases.is_empty() {
                println!("no releases in {} (install one with `ppgeo models install DIR`)", store.releases.display());
            }
            for r in releases {
                let mark = if r.current {
                    "current "
                } else if r.previous {
                    "previous"
                } else {
                    "        "
                };
                let weights = match &r.untrained {
                    Some(files) if files.is_empty() => "trained weights".to_string(),
                    Some(files) => format!("UNTRAINED weights in {}", files.join(", ")),
                    None => "unreadable manifest".to_string(),
                };
                println!("{mark} {} {weights} {}", r.id, r.path.display());
            }
        }
    }
    Ok(())
}

fn reload_hint() {
    eprintln!("a running daemon loads it on SIGHUP: `systemctl reload ppgeo` (or `kill -HUP <pid>`)");
}
