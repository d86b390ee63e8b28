//! Helpers shared by the integration tests: private temp dirs, unique bus prefixes, polling.
#![allow(dead_code)]

use std::path::Path;
use std::time::{Duration, Instant};

use exo_supervisor::{Pipeline, Supervisor, SupervisorEvent};

/// A directory of its own for one test (the test kit's [`exo_testkit::TempDir`]: removed on
/// drop, kept when the test fails), with the bus prefixes the test used: their shared memory and
/// iceoryx2 files are removed on drop too (the supervisor joins the bus, and iceoryx2 keeps a
/// management segment per prefix; a SIGKILLed supervisor leaves its node's files). Declare it
/// first in a test so it drops last.
pub struct TempDir(exo_testkit::TempDir, std::sync::Mutex<Vec<String>>);

impl TempDir {
    pub fn new(test: &str) -> Self {
        Self(
            exo_testkit::temp_dir(&format!("sup-{test}")),
            std::sync::Mutex::new(Vec::new()),
        )
    }

    /// A fresh bus prefix whose files this directory removes when it drops.
    pub fn prefix(&self) -> String {
        let p = unique_prefix();
        self.1.lock().unwrap().push(p.clone());
        p
    }

    pub fn path(&self) -> &Path {
        self.0.path()
    }

    pub fn read(&self, rel: &str) -> String {
        exo_testkit::read(&self.0.join(rel))
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        for prefix in self.1.lock().unwrap().iter() {
            remove_bus_files(prefix);
        }
    }
}

/// Removes every file of bus `prefix` (the test kit's [`exo_testkit::remove_bus_files`], once
/// its processes are gone), and the control socket and token a SIGKILLed supervisor left.
pub fn remove_bus_files(prefix: &str) {
    exo_testkit::remove_bus_files(prefix);
    exo_supervisor::control::remove_stale_socket(prefix);
}

pub use exo_testkit::unique_prefix;

/// Writes `[bus]` + `[supervisor]` + `services` into `<dir>/pipeline.toml` and loads it.
pub fn pipeline(dir: &TempDir, supervisor: &str, services: &str) -> Pipeline {
    let text = format!(
        "[bus]\nprefix = \"{}\"\n[supervisor]\nlog_dir = \"logs\"\nstate_dir = \"state\"\n{supervisor}\n{services}",
        dir.prefix()
    );
    let path = dir.path().join("pipeline.toml");
    std::fs::write(&path, text).unwrap();
    Pipeline::from_file(&path).unwrap()
}

/// Polls until `done` holds for the events seen so far; panics after `limit`.
pub fn poll_until(
    sup: &mut Supervisor,
    limit: Duration,
    mut done: impl FnMut(&[SupervisorEvent]) -> bool,
) -> Vec<SupervisorEvent> {
    let t0 = Instant::now();
    let mut seen = Vec::new();
    loop {
        seen.extend(sup.poll().unwrap());
        if done(&seen) {
            return seen;
        }
        assert!(
            t0.elapsed() < limit,
            "condition not reached within {limit:?}; events: {seen:#?}; status: {:#?}",
            sup.status()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Whether a process with this pid exists (a zombie counts as gone).
pub fn alive(pid: u32) -> bool {
    // SAFETY: signal 0 only checks existence.
    let r = unsafe { libc::kill(pid as libc::pid_t, 0) };
    if r != 0 {
        return std::io::Error::last_os_error().raw_os_error() != Some(libc::ESRCH);
    }
    // Exists: maybe an orphaned zombie nobody reaps (containers without an init).
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    let state = stat
        .rsplit(')')
        .next()
        .and_then(|r| r.split_whitespace().next());
    state != Some("Z")
}

/// Whether `kill(pid, 0)` fails with ESRCH (the process is gone and reaped).
pub fn esrch(pid: u32) -> bool {
    // SAFETY: signal 0 only checks existence.
    let r = unsafe { libc::kill(pid as libc::pid_t, 0) };
    r != 0 && std::io::Error::last_os_error().raw_os_error() == Some(libc::ESRCH)
}

/// Waits until `cond` holds; panics after `limit`.
pub fn wait_for(limit: Duration, what: &str, mut cond: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !cond() {
        assert!(t0.elapsed() < limit, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Pids from the `=== start #N pid P at ...` headers of a log.
pub fn started_pids(log: &str) -> Vec<u32> {
    log.lines()
        .filter_map(|l| l.strip_prefix("=== start #"))
        .filter_map(|l| l.split(" pid ").nth(1))
        .filter_map(|l| l.split_whitespace().next())
        .filter_map(|p| p.parse().ok())
        .collect()
}
