//! The workspace's one test kit (ripgrep's `tests/util.rs` is the model): every crate's tests
//! take their bus prefix, scratch directories, bus cleanup and polling from here, so the rules
//! (a prefix no other test uses, nothing left in `/dev/shm`, logs kept when a test fails) are
//! written once. The end-to-end helpers that start the workspace's binaries are `exo-tests`'
//! (`tests/src`), built on this.
//!
//! [`dataset`] writes the synthetic walking dataset the training
//! and evaluation tests share.
//!
//! Property tests need no shared configuration: proptest's default (256 cases) already reads
//! `PROPTEST_CASES`.

pub mod dataset;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

static COUNTER: AtomicU32 = AtomicU32::new(0);

/// A prefix no other test (or run) uses: fixed width, so none is a prefix of another.
pub fn unique_prefix() -> String {
    let n = COUNTER.fetch_add(1, Ordering::SeqCst);
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .subsec_nanos();
    format!(
        "t{:06x}{:04x}{:04x}_",
        std::process::id() & 0xff_ffff,
        n & 0xffff,
        t & 0xffff
    )
}

/// A fresh temporary directory for one test.
pub fn temp_dir(tag: &str) -> TempDir {
    let d = std::env::temp_dir().join(format!("exo-test-{tag}-{}", unique_prefix()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    TempDir(d)
}

/// A test's scratch directory (logs, datasets, recordings): removed when the test passes, kept
/// when it fails (its logs are what the failure message points to).
#[derive(Debug)]
pub struct TempDir(PathBuf);

impl TempDir {
    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl std::ops::Deref for TempDir {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for TempDir {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("kept for the failed test: {}", self.0.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// A bus prefix whose files are removed when the guard drops (iceoryx2 keeps a management
/// segment per prefix after its last node is gone). Declare it before what joins the bus, so it
/// drops after it.
#[derive(Debug)]
pub struct BusPrefix(String);

impl BusPrefix {
    /// A fresh prefix ([`unique_prefix`]).
    pub fn new() -> Self {
        Self(unique_prefix())
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl Default for BusPrefix {
    fn default() -> Self {
        Self::new()
    }
}

impl std::ops::Deref for BusPrefix {
    type Target = str;
    fn deref(&self) -> &str {
        &self.0
    }
}

impl std::fmt::Display for BusPrefix {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl Drop for BusPrefix {
    fn drop(&mut self) {
        remove_bus_files(&self.0);
    }
}

/// Bus files that may outlive a test's pipeline: iceoryx2's node counter segment of the prefix
/// (`…global_mgmt`), which the supervisor and `exo` remove only once no node of the prefix is
/// left (a test's own observer keeps it).
pub fn is_persistent(p: &Path) -> bool {
    p.to_string_lossy().ends_with("global_mgmt")
}

/// Removes what a test's bus left in shared memory and iceoryx2's directory, node directories
/// included (call once every process is gone: [`exo_shared::bus::remove_bus_files`]). A
/// supervisor's control socket is not the bus's: `exo_tests::remove_bus_files` and the
/// supervisor's tests remove it too.
pub fn remove_bus_files(prefix: &str) {
    let _ = exo_shared::bus::remove_bus_files(prefix);
}

pub use exo_shared::bus::bus_files;

/// Whether a process with this pid exists (zombies count as gone only once reaped).
pub fn alive(pid: i32) -> bool {
    // SAFETY: signal 0 only checks for existence.
    unsafe { libc::kill(pid, 0) == 0 }
}

/// All processes whose environment names this bus prefix (to find leftovers of a test).
pub fn processes_on_bus(prefix: &str) -> Vec<i32> {
    let mut pids = Vec::new();
    let needle = format!("EXO_BUS_PREFIX={prefix}");
    let Ok(rd) = std::fs::read_dir("/proc") else {
        return pids;
    };
    for e in rd.flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        if let Ok(env) = std::fs::read(e.path().join("environ")) {
            // zombies have an empty environ
            if env.split(|b| *b == 0).any(|kv| kv == needle.as_bytes()) {
                pids.push(pid);
            }
        }
    }
    pids
}

/// Polls `f` every 50 ms until it returns `Some` or `timeout` passes.
pub fn eventually<T>(timeout: Duration, mut f: impl FnMut() -> Option<T>) -> Option<T> {
    let end = Instant::now() + timeout;
    loop {
        if let Some(v) = f() {
            return Some(v);
        }
        if Instant::now() >= end {
            return None;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Reads a file to a string ("" when missing).
pub fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prefixes_are_unique_and_none_is_a_prefix_of_another() {
        let v: Vec<String> = (0..1000).map(|_| unique_prefix()).collect();
        for (i, a) in v.iter().enumerate() {
            assert!(a.ends_with('_'));
            for b in &v[i + 1..] {
                assert!(
                    !a.starts_with(b.as_str()) && !b.starts_with(a.as_str()),
                    "{a} {b}"
                );
            }
        }
    }

    #[test]
    fn a_temp_dir_is_fresh_and_removed_on_drop() {
        let d = temp_dir("kit");
        let p = d.path().to_path_buf();
        assert!(p.is_dir());
        std::fs::write(p.join("x"), "1").unwrap();
        assert_eq!(read(&p.join("x")), "1");
        drop(d);
        assert!(!p.exists());
    }

    #[test]
    fn bus_files_of_a_prefix_are_found_and_removed() {
        let prefix = BusPrefix::new();
        let f = Path::new("/dev/shm").join(format!("{}kit_test", prefix.as_str()));
        if std::fs::write(&f, b"x").is_err() {
            return; // no /dev/shm here: nothing to find
        }
        assert_eq!(bus_files(&prefix), vec![f.clone()]);
        drop(prefix);
        assert!(!f.exists());
    }

    #[test]
    fn eventually_gives_up_after_its_timeout() {
        let mut n = 0;
        assert_eq!(
            eventually(Duration::from_secs(5), || {
                n += 1;
                (n == 3).then_some(n)
            }),
            Some(3)
        );
        assert_eq!(eventually(Duration::from_millis(10), || None::<()>), None);
        assert!(alive(std::process::id() as i32));
    }
}
