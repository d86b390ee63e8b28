//! The e-stop latch on disk: it survives a crash, a `kill -9` and a power loss of the
//! supervisor.
//!
//! One small JSON file per bus prefix in the state directory, `<state_dir>/<prefix>estop.json`:
//!
//! ```json
//! {"version":1,"estop":true,"reason":"e-stop requested on the control socket","running":true,"pid":4242,"written_unix_ms":1765000000000}
//! ```
//!
//! * `estop`: the latch;
//! * `running`: `true` while a supervisor runs the pipeline; a clean stop writes `false` (or,
//!   with the e-stop off, removes the file: nothing to restore). A supervisor that finds `true`
//!   at start knows its predecessor did not stop cleanly (crash, `kill -9`, power loss) and
//!   starts **latched** until an operator clears it;
//! * every write is durable before it counts: write a temporary file, `fsync` it, rename it over
//!   the old one, `fsync` the directory. A crash at any instant leaves the old record or the new
//!   one, never a torn one.
//!
//! A file that cannot be read or parsed also starts the pipeline latched (failing toward "no
//! assist"), with the reason in the status. The state directory is `[supervisor] state_dir` of
//! the pipeline file or `exo-supervisor --state-dir`, else [`default_state_dir`].

use std::fs::{DirBuilder, File, OpenOptions};
use std::io::Write;
use std::os::unix::fs::{DirBuilderExt, OpenOptionsExt};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// Version of the record's layout.
pub const STATE_VERSION: u32 = 1;

/// The default state directory: `$STATE_DIRECTORY` (set by systemd's `StateDirectory=`, e.g.
/// `/var/lib/exo`), else `$XDG_STATE_HOME/exo`, else `$HOME/.local/state/exo`, else
/// `/tmp/exo-<uid>/state`.
pub fn default_state_dir() -> PathBuf {
    let var = |k: &str| std::env::var_os(k).filter(|v| !v.is_empty());
    if let Some(d) = var("STATE_DIRECTORY") {
        // systemd joins several directories with ':'; the first is ours.
        let s = d.to_string_lossy().into_owned();
        return PathBuf::from(s.split(':').next().unwrap_or(&s));
    }
    if let Some(d) = var("XDG_STATE_HOME") {
        return PathBuf::from(d).join("exo");
    }
    if let Some(h) = var("HOME") {
        return PathBuf::from(h).join(".local/state/exo");
    }
    // SAFETY: getuid has no preconditions and cannot fail.
    PathBuf::from(format!("/tmp/exo-{}/state", unsafe { libc::getuid() }))
}

/// The latch file of bus prefix `prefix` in `state_dir`.
pub fn latch_path(state_dir: &Path, prefix: &str) -> PathBuf {
    state_dir.join(format!("{prefix}estop.json"))
}

/// What is on disk.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Record {
    pub version: u32,
    pub estop: bool,
    /// Why it is latched, for the status.
    #[serde(default)]
    pub reason: Option<String>,
    /// A supervisor runs (no clean stop recorded since).
    pub running: bool,
    /// The supervisor that wrote it.
    pub pid: u32,
    /// Wall-clock time of the write (for a human reading the file; never compared).
    pub written_unix_ms: u64,
}

impl LatchFile {
    /// Records a clean stop: with the e-stop latched, a record that says so (the next start is
    /// latched, with the reason); without, the file is removed (durably): nothing to restore.
    pub fn record_clean_stop(&self, estop: bool, reason: Option<&str>) -> Result<(), StateError> {
        if estop {
            return self.record(true, reason, false);
        }
        let err = |detail: String| StateError {
            path: self.path.clone(),
            detail,
        };
        match std::fs::remove_file(&self.path) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(err(format!("removing it: {e}"))),
        }
        let dir = self
            .path
            .parent()
            .filter(|d| !d.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        File::open(dir)
            .and_then(|d| d.sync_all())
            .map_err(|e| err(format!("syncing the directory {}: {e}", dir.display())))
    }
}

/// The latch a starting supervisor restores.
#[derive(Debug, Clone, PartialEq)]
pub struct Restored {
    pub estop: bool,
    /// Why it is latched (`None` when it is not).
    pub reason: Option<String>,
}

/// A state file or directory that cannot be used.
#[derive(Debug, thiserror::Error)]
#[error("e-stop state {path}: {detail}")]
pub struct StateError {
    pub path: PathBuf,
    pub detail: String,
}

/// The latch file of one pipeline.
#[derive(Debug)]
pub struct LatchFile {
    path: PathBuf,
}

impl LatchFile {
    /// Creates the state directory (`0700`) if needed and reads what the last supervisor of
    /// `prefix` left there.
    pub fn open(state_dir: &Path, prefix: &str) -> Result<(Self, Restored), StateError> {
        let path = latch_path(state_dir, prefix);
        DirBuilder::new()
            .recursive(true)
            .mode(0o700)
            .create(state_dir)
            .map_err(|e| StateError {
                path: state_dir.to_path_buf(),
                detail: format!("cannot create the state directory: {e}"),
            })?;
        let restored = restore(&path);
        Ok((Self { path }, restored))
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes the record durably (temp file, fsync, rename, fsync of the directory).
    pub fn record(
        &self,
        estop: bool,
        reason: Option<&str>,
        running: bool,
    ) -> Result<(), StateError> {
        let rec = Record {
            version: STATE_VERSION,
            estop,
            reason: reason.map(str::to_string),
            running,
            pid: std::process::id(),
            written_unix_ms: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_millis() as u64),
        };
        let mut text = serde_json::to_string(&rec).expect("records serialise");
        text.push('\n');
        write_durably(&self.path, text.as_bytes()).map_err(|e| StateError {
            path: self.path.clone(),
            detail: e,
        })
    }
}

/// The latch from the file at `path` (see the module docs for each case).
pub fn restore(path: &Path) -> Restored {
    let latched = |reason: String| Restored {
        estop: true,
        reason: Some(reason),
    };
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Restored {
                estop: false,
                reason: None,
            };
        }
        Err(e) => {
            return latched(format!(
                "the e-stop state {} could not be read ({e}); latched until an operator clears it",
                path.display()
            ));
        }
    };
    let rec = match serde_json::from_str::<Record>(&text) {
        Ok(r) if r.version == STATE_VERSION => r,
        Ok(r) => {
            return latched(format!(
                "the e-stop state {} has version {}, expected {STATE_VERSION}; latched until an \
                 operator clears it",
                path.display(),
                r.version
            ));
        }
        Err(e) => {
            return latched(format!(
                "the e-stop state {} is not valid ({e}); latched until an operator clears it",
                path.display()
            ));
        }
    };
    let unclean = rec.running.then(|| {
        format!(
            "the previous supervisor (pid {}) ended without a clean stop (crash, kill -9 or power \
             loss)",
            rec.pid
        )
    });
    match (rec.estop, unclean) {
        (false, None) => Restored {
            estop: false,
            reason: None,
        },
        (true, unclean) => {
            let mut r = format!(
                "restored from {}: {}",
                path.display(),
                rec.reason
                    .as_deref()
                    .unwrap_or("latched before the restart")
            );
            if let Some(u) = unclean {
                r.push_str("; ");
                r.push_str(&u);
            }
            latched(r)
        }
        (false, Some(u)) => latched(format!("{u}; latched until an operator clears it")),
    }
}

/// Replaces `path` with `bytes` so that a crash leaves the old or the new content.
fn write_durably(path: &Path, bytes: &[u8]) -> Result<(), String> {
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp"));
    let mut f = OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(0o600)
        .open(&tmp)
        .map_err(|e| format!("creating {}: {e}", tmp.display()))?;
    f.write_all(bytes)
        .and_then(|()| f.sync_all())
        .map_err(|e| format!("writing {}: {e}", tmp.display()))?;
    drop(f);
    std::fs::rename(&tmp, path)
        .map_err(|e| format!("renaming {} into place: {e}", tmp.display()))?;
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| format!("syncing the directory {}: {e}", dir.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(tag: &str) -> exo_testkit::TempDir {
        exo_testkit::temp_dir(&format!("state-{tag}"))
    }

    #[test]
    fn a_supervisor_that_did_not_stop_cleanly_leaves_the_pipeline_latched() {
        let d = dir("unclean");
        let (f, r) = LatchFile::open(&d, "p_").unwrap();
        assert!(!r.estop, "a first run starts unlatched: {r:?}");
        f.record(false, None, true).unwrap();
        // No clean stop recorded: the next start is latched, and says why.
        let (f, r) = LatchFile::open(&d, "p_").unwrap();
        assert!(r.estop, "{r:?}");
        let why = r.reason.unwrap();
        assert!(why.contains("without a clean stop"), "{why}");
        assert!(why.contains(&std::process::id().to_string()), "{why}");
        // A clean stop with the e-stop off: the next start is not latched, and no file is left.
        f.record(false, None, false).unwrap();
        assert!(!restore(f.path()).estop);
        f.record(false, None, true).unwrap();
        f.record_clean_stop(false, None).unwrap();
        assert!(!f.path().exists());
        assert!(!restore(f.path()).estop);
    }

    #[test]
    fn a_latched_estop_is_restored_with_its_reason_after_a_clean_stop_too() {
        let d = dir("latched");
        let (f, _) = LatchFile::open(&d, "p_").unwrap();
        f.record_clean_stop(true, Some("e-stop requested on the control socket"))
            .unwrap();
        let r = restore(f.path());
        assert!(r.estop);
        assert!(
            r.reason
                .unwrap()
                .contains("requested on the control socket")
        );
        let mode = std::os::unix::fs::PermissionsExt::mode(
            &std::fs::metadata(f.path()).unwrap().permissions(),
        ) & 0o777;
        assert_eq!(mode, 0o600, "{mode:o}");
        assert!(
            !d.join(".p_estop.json.tmp").exists(),
            "the temp file is renamed"
        );
    }

    #[test]
    fn a_corrupt_state_file_starts_latched_and_names_the_file() {
        let d = dir("corrupt");
        std::fs::create_dir_all(&d).unwrap();
        let p = latch_path(&d, "p_");
        std::fs::write(&p, b"{\"estop\":fal").unwrap();
        let r = restore(&p);
        assert!(r.estop);
        let why = r.reason.unwrap();
        assert!(
            why.contains(&p.display().to_string()) && why.contains("not valid"),
            "{why}"
        );
    }
}
