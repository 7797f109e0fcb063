//! The models store on the vehicle: verified releases side by side, and the daemon's models folder
//! a symlink to one of them, swapped atomically.
//!
//! For a models link `<dir>/models` (the config's `models.dir`):
//! - `<dir>/models.d/<id>/`: one release a folder, `<id>` the first 16 hex digits of its
//!   manifest's sha256. Written under a temporary name, verified, then renamed into place: a
//!   folder under its final name is always complete.
//! - `<dir>/models` -> `models.d/<id>`: what the daemon loads (at start and on SIGHUP).
//! - `<dir>/models.previous` -> `models.d/<id>`: what `rollback` goes back to.
//!
//! A swap writes a new symlink under a temporary name and renames it over the old one (rename(2)
//! is atomic), so a reader sees the old release or the new one, never a mixture. The daemon
//! resolves the link once per load, so a swap during a load cannot mix two releases either.

use std::fs;
use std::io;
use std::path::{Path, PathBuf};

use crate::manifest::Manifest;

#[derive(Debug, thiserror::Error)]
pub enum ReleaseError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
    #[error("{0} does not pass its checks: {1}")]
    Invalid(PathBuf, crate::Error),
    #[error("{0} is a folder, not a link made by `ppgeo models install`: move it away (or give another --models path), then install")]
    NotALink(PathBuf),
    #[error("{0}: no previous release to roll back to")]
    NoPrevious(PathBuf),
}

type Result<T> = std::result::Result<T, ReleaseError>;

fn io_at(path: &Path) -> impl FnOnce(io::Error) -> ReleaseError + '_ {
    move |source| ReleaseError::Io { path: path.to_path_buf(), source }
}

/// The store around one models link.
#[derive(Clone, Debug)]
pub struct Store {
    pub link: PathBuf,
    pub releases: PathBuf,
    pub previous: PathBuf,
}

/// What an install did.
#[derive(Debug)]
pub struct Installed {
    pub id: String,
    pub release: PathBuf,
    /// The release the link pointed to before, now `previous`.
    pub replaced: Option<PathBuf>,
    /// The release was in the store already (same manifest): nothing was copied.
    pub already_stored: bool,
}

/// A release in the store.
#[derive(Debug)]
pub struct ReleaseInfo {
    pub id: String,
    pub path: PathBuf,
    pub current: bool,
    pub previous: bool,
    /// The networks with untrained weights (none: all trained); None where the manifest is unreadable.
    pub untrained: Option<Vec<String>>,
}

impl Store {
    pub fn for_link(link: &Path) -> Self {
        let name = link.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "models".into());
        let parent = link.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        Store {
            link: parent.join(&name),
            releases: parent.join(format!("{name}.d")),
            previous: parent.join(format!("{name}.previous")),
        }
    }

    /// Verify `src` (manifest and every file's sha256), copy it into the store (unless the same
    /// release is there), verify the copy, and point the link at it. The release the link pointed
    /// to becomes `previous`.
    pub fn install(&self, src: &Path) -> Result<Installed> {
        let manifest = verify(src)?;
        let id = manifest.release_id().to_string();
        let release = self.releases.join(&id);
        let current = self.target(&self.link)?;
        fs::create_dir_all(&self.releases).map_err(io_at(&self.releases))?;
        let already_stored = release.is_dir();
        if already_stored {
            verify(&release)?;
        } else {
            let staging = self.releases.join(format!(".{id}.partial-{}", std::process::id()));
            let _ = fs::remove_dir_all(&staging);
            copy_release(src, &staging, &manifest)?;
            if let Err(e) = verify(&staging) {
                let _ = fs::remove_dir_all(&staging);
                return Err(e);
            }
            fs::rename(&staging, &release).map_err(io_at(&release))?;
            sync_dir(&self.releases)?;
        }
        let replaced = current.filter(|c| c.file_name() != release.file_name());
        if let Some(old) = &replaced {
            self.point(&self.previous, old)?;
        }
        self.point(&self.link, &release)?;
        Ok(Installed { id, release, replaced, already_stored })
    }

    /// Swap the link and `previous`: the release before the last install runs again (after the
    /// daemon's reload), and the one it replaced becomes `previous`.
    pub fn rollback(&self) -> Result<(PathBuf, PathBuf)> {
        let back = self.target(&self.previous)?.ok_or_else(|| ReleaseError::NoPrevious(self.link.clone()))?;
        verify(&back)?;
        let current = self.target(&self.link)?;
        self.point(&self.link, &back)?;
        match &current {
            Some(c) => self.point(&self.previous, c)?,
            None => fs::remove_file(&self.previous).map_err(io_at(&self.previous))?,
        }
        Ok((back, current.unwrap_or_default()))
    }

    /// Every release in the store, oldest folder first, with which is current and previous.
    pub fn list(&self) -> Result<Vec<ReleaseInfo>> {
        let current = self.target(&self.link)?;
        let previous = self.target(&self.previous)?;
        let mut out = vec![];
        let entries = match fs::read_dir(&self.releases) {
            Ok(e) => e,
            Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(out),
            Err(e) => return Err(io_at(&self.releases)(e)),
        };
        let mut dirs: Vec<(std::time::SystemTime, PathBuf)> = entries
            .filter_map(|e| e.ok())
            .filter(|e| !e.file_name().to_string_lossy().starts_with('.'))
            .filter_map(|e| Some((e.metadata().ok()?.modified().ok()?, e.path())))
            .collect();
        dirs.sort();
        for (_, path) in dirs {
            let name = path.file_name().map(PathBuf::from);
            let is = |t: &Option<PathBuf>| t.as_ref().and_then(|t| t.file_name()).map(PathBuf::from) == name;
            out.push(ReleaseInfo {
                id: path.file_name().unwrap_or_default().to_string_lossy().into_owned(),
                untrained: Manifest::load(&path).ok().map(|m| m.untrained_files()),
                current: is(&current),
                previous: is(&previous),
                path,
            });
        }
        Ok(out)
    }

    /// Where a link of the store points (None: no link). A real folder in its place is refused.
    pub fn target(&self, link: &Path) -> Result<Option<PathBuf>> {
        match fs::symlink_metadata(link) {
            Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(io_at(link)(e)),
            Ok(m) if m.file_type().is_symlink() => {
                let t = fs::read_link(link).map_err(io_at(link))?;
                Ok(Some(link.parent().unwrap_or(Path::new(".")).join(t)))
            }
            Ok(_) => Err(ReleaseError::NotALink(link.to_path_buf())),
        }
    }

    /// Point `link` at `release` atomically: a new symlink under a temporary name, renamed over.
    fn point(&self, link: &Path, release: &Path) -> Result<()> {
        if fs::symlink_metadata(link).is_ok_and(|m| !m.file_type().is_symlink()) {
            return Err(ReleaseError::NotALink(link.to_path_buf()));
        }
        // Relative, so that the store can move (or be mounted elsewhere) as a whole.
        let name = release.file_name().expect("a release has a name");
        let relative = Path::new(self.releases.file_name().expect("the store has a name")).join(name);
        let tmp = link.with_file_name(format!(
            ".{}.new-{}",
            link.file_name().unwrap_or_default().to_string_lossy(),
            std::process::id()
        ));
        let _ = fs::remove_file(&tmp);
        std::os::unix::fs::symlink(&relative, &tmp).map_err(io_at(&tmp))?;
        fs::rename(&tmp, link).map_err(io_at(link))?;
        sync_dir(link.parent().unwrap_or(Path::new(".")))
    }
}

/// The manifest and every file it names, hashes checked.
pub fn verify(dir: &Path) -> Result<Manifest> {
    let invalid = |e| ReleaseError::Invalid(dir.to_path_buf(), e);
    let m = Manifest::load(dir).map_err(invalid)?;
    m.verify_files().map_err(invalid)?;
    Ok(m)
}

/// The manifest and the files it names (nothing else: golden fixtures stay with the export),
/// each fsynced, then the folder.
fn copy_release(src: &Path, dst: &Path, manifest: &Manifest) -> Result<()> {
    fs::create_dir_all(dst).map_err(io_at(dst))?;
    for name in std::iter::once("manifest.json").chain(manifest.files.keys().map(String::as_str)) {
        let (from, to) = (src.join(name), dst.join(name));
        fs::copy(&from, &to).map_err(io_at(&from))?;
        fs::File::open(&to).and_then(|f| f.sync_all()).map_err(io_at(&to))?;
    }
    sync_dir(dst)
}

fn sync_dir(dir: &Path) -> Result<()> {
    fs::File::open(dir).and_then(|f| f.sync_all()).map_err(io_at(dir))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::manifest::sha256_hex;

    /// A minimal valid release: a manifest naming one file, with its real hash.
    fn make_release(dir: &Path, content: &[u8]) {
        fs::create_dir_all(dir).unwrap();
        fs::write(dir.join("net.onnx"), content).unwrap();
        let manifest = format!(
            r#"{{"schema":1,"untrained":true,"input":{{"height":160,"width":320}},
            "preprocessing":{{"resize":{{"width":320,"height":180}},"crop":{{"top":10,"left":0,"height":160,"width":320}}}},
            "files":{{"net.onnx":{{"sha256":"{}","inputs":[],"outputs":[],"weights":{{"trained":false}}}}}}}}"#,
            sha256_hex(content)
        );
        fs::write(dir.join("manifest.json"), manifest).unwrap();
    }

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("ppgeo-release-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        fs::create_dir_all(&d).unwrap();
        d
    }

    fn points_at(store: &Store, link: &Path, release: &Path) -> bool {
        fs::canonicalize(link).unwrap() == fs::canonicalize(release).unwrap() && store.target(link).unwrap().is_some()
    }

    #[test]
    fn install_swap_and_rollback() {
        let d = scratch("swap");
        let (a, b) = (d.join("src-a"), d.join("src-b"));
        make_release(&a, b"network a");
        make_release(&b, b"network b");
        let store = Store::for_link(&d.join("vehicle").join("models"));
        fs::create_dir_all(d.join("vehicle")).unwrap();

        let first = store.install(&a).unwrap();
        assert!(!first.already_stored && first.replaced.is_none());
        assert!(points_at(&store, &store.link, &first.release));
        assert_eq!(fs::read(store.link.join("net.onnx")).unwrap(), b"network a");
        assert!(store.target(&store.previous).unwrap().is_none());

        let second = store.install(&b).unwrap();
        assert_ne!(first.id, second.id);
        assert_eq!(fs::read(store.link.join("net.onnx")).unwrap(), b"network b");
        assert!(points_at(&store, &store.previous, &first.release));

        // Installing the current release again copies nothing and keeps `previous`.
        let again = store.install(&b).unwrap();
        assert!(again.already_stored && again.replaced.is_none());
        assert!(points_at(&store, &store.previous, &first.release));

        store.rollback().unwrap();
        assert_eq!(fs::read(store.link.join("net.onnx")).unwrap(), b"network a");
        assert!(points_at(&store, &store.previous, &second.release));
        let list = store.list().unwrap();
        assert_eq!(list.len(), 2);
        assert!(list.iter().any(|r| r.current && r.id == first.id));
        assert!(list.iter().any(|r| r.previous && r.id == second.id));
        // No temporary name is left behind.
        let leftovers: Vec<_> = fs::read_dir(d.join("vehicle"))
            .unwrap()
            .chain(fs::read_dir(&store.releases).unwrap())
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with('.'))
            .collect();
        assert!(leftovers.is_empty(), "{leftovers:?}");
        fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_corrupted_source_is_refused_and_the_link_is_untouched() {
        let d = scratch("corrupt");
        let (a, bad) = (d.join("src-a"), d.join("src-bad"));
        make_release(&a, b"network a");
        make_release(&bad, b"network b");
        fs::write(bad.join("net.onnx"), b"network B").unwrap();
        let store = Store::for_link(&d.join("models"));
        let first = store.install(&a).unwrap();
        let e = store.install(&bad).unwrap_err().to_string();
        assert!(e.contains("net.onnx") && e.contains("sha256"), "{e}");
        assert!(points_at(&store, &store.link, &first.release));
        assert_eq!(store.list().unwrap().len(), 1, "nothing of the refused release is stored");
        fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_plain_folder_in_place_of_the_link_is_refused_not_replaced() {
        let d = scratch("folder");
        make_release(&d.join("src"), b"network a");
        make_release(&d.join("models"), b"hand copied");
        let store = Store::for_link(&d.join("models"));
        let e = store.install(&d.join("src")).unwrap_err();
        assert!(matches!(e, ReleaseError::NotALink(_)), "{e}");
        assert_eq!(fs::read(d.join("models/net.onnx")).unwrap(), b"hand copied");
        assert!(matches!(store.rollback().unwrap_err(), ReleaseError::NotALink(_) | ReleaseError::NoPrevious(_)));
        fs::remove_dir_all(&d).unwrap();
    }
}
