//! Helpers for the end-to-end tests in `tests/tests/`: they start the real binaries (built by
//! `cargo build --release` into the same target directory as the tests), each test on its own
//! iceoryx2 prefix, and check that nothing is left behind. The generic helpers (prefixes, temp
//! dirs, bus files, polling) are the workspace's test kit, [`exo_testkit`], re-exported here.

pub mod pipelines;
pub mod webdriver;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub use exo_testkit::{
    BusPrefix, TempDir, alive, bus_files, eventually, is_persistent, processes_on_bus, read,
    temp_dir, unique_prefix,
};

/// The directory holding the workspace's binaries (`target/<profile>`).
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("current exe");
    let mut dir = exe.parent().expect("exe dir").to_path_buf();
    if dir.file_name().is_some_and(|n| n == "deps") {
        dir.pop();
    }
    dir
}

/// Path of a workspace binary; panics with the command to run when it was not built.
pub fn bin(name: &str) -> PathBuf {
    let p = bin_dir().join(name);
    assert!(
        p.exists(),
        "{} not found: build the workspace first (`cargo build --release --workspace`, then `cargo test --release --workspace`)",
        p.display()
    );
    p
}

/// Checks that a test's pipeline left nothing: no process on bus `prefix` (waiting up to
/// `wait` for the last ones to exit) and no shared memory or service file but the persistent
/// management segment; then removes what remains ([`remove_bus_files`]).
pub fn assert_bus_clean(prefix: &str, wait: Duration) {
    let gone = eventually(wait, || processes_on_bus(prefix).is_empty().then_some(()));
    assert!(
        gone.is_some(),
        "processes left on the bus: {:?}",
        processes_on_bus(prefix)
    );
    let files: Vec<_> = bus_files(prefix)
        .into_iter()
        .filter(|p| !is_persistent(p))
        .collect();
    assert!(
        files.is_empty(),
        "shared memory / service files left behind: {files:?}"
    );
    remove_bus_files(prefix);
}

/// Removes what a test's bus left by design (call once every process is gone:
/// [`exo_testkit::remove_bus_files`]), and the control socket and token a SIGKILLed supervisor
/// of that prefix left.
pub fn remove_bus_files(prefix: &str) {
    exo_testkit::remove_bus_files(prefix);
    exo_supervisor::control::remove_stale_socket(prefix);
}

/// A child process that is killed (and reaped) when dropped.
pub struct Proc {
    pub child: Child,
    pub name: String,
}

impl Proc {
    /// Starts `bin(name)` with `args` on bus `prefix`; stdout/stderr go to `log`. A supervisor
    /// without a `state_dir` keeps its e-stop state under `$XDG_STATE_HOME/exo`: that is the
    /// log's directory (the test's own), so nothing lands in the user's `~/.local/state`.
    pub fn spawn(name: &str, args: &[&str], prefix: &str, log: &Path) -> Proc {
        let out = std::fs::File::create(log).unwrap();
        let err = out.try_clone().unwrap();
        let state_home = log.parent().unwrap_or(Path::new("."));
        let child = Command::new(bin(name))
            .args(args)
            .env("EXO_BUS_PREFIX", prefix)
            .env("XDG_STATE_HOME", state_home)
            .env_remove("STATE_DIRECTORY")
            .env("RUST_LOG", "info")
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .spawn()
            .unwrap_or_else(|e| panic!("starting {name}: {e}"));
        Proc {
            child,
            name: name.to_string(),
        }
    }

    pub fn pid(&self) -> i32 {
        self.child.id() as i32
    }

    /// Sends `sig`.
    pub fn signal(&self, sig: i32) {
        // SAFETY: plain kill(2) on our own child.
        unsafe { libc::kill(self.pid(), sig) };
    }

    /// Waits up to `timeout` for the exit; returns the status.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            if let Ok(Some(s)) = self.child.try_wait() {
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}
