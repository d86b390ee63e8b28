//! Readiness handshake with the supervisor (like `sd_notify`).
//!
//! The supervisor starts a child with the write end of a pipe as a file descriptor named in
//! [`READY_FD_ENV`]. The child calls [`notify_ready`] once its ports exist; the supervisor then
//! starts the next service. Without the variable (started by hand) it does nothing.

use std::io::Write;
use std::os::fd::FromRawFd;
use std::sync::atomic::{AtomicBool, Ordering};

static DONE: AtomicBool = AtomicBool::new(false);

/// Environment variable with the readiness file descriptor.
pub const READY_FD_ENV: &str = "EXO_READY_FD";
/// Environment variable the supervisor sets to `1` for a service with `lock_memory = true`.
pub const LOCK_MEMORY_ENV: &str = "EXO_LOCK_MEMORY";

/// With `EXO_LOCK_MEMORY=1`: locks the process's memory, present and future
/// (`mlockall(MCL_CURRENT | MCL_FUTURE)`), so no page fault stalls the 100 Hz path. The
/// supervisor cannot do this for a service (locks do not survive exec). A refusal is logged, not
/// fatal. Called by [`notify_ready`], i.e. once the ports exist and before the supervisor checks.
pub fn lock_memory_if_asked() {
    if std::env::var(LOCK_MEMORY_ENV).ok().as_deref() != Some("1") {
        return;
    }
    // SAFETY: mlockall takes flags only.
    let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    if rc == 0 {
        tracing::info!("memory locked (mlockall)");
    } else {
        tracing::warn!(
            "{LOCK_MEMORY_ENV}=1 but mlockall failed: {}",
            std::io::Error::last_os_error()
        );
    }
}

/// Tells the supervisor this process is ready. Safe to call more than once (later calls do
/// nothing).
pub fn notify_ready() {
    lock_memory_if_asked();
    let Some(fd) = std::env::var(READY_FD_ENV)
        .ok()
        .and_then(|v| v.parse::<i32>().ok())
    else {
        return;
    };
    if fd < 3 || DONE.swap(true, Ordering::SeqCst) {
        return;
    }
    // SAFETY: the supervisor passed us this descriptor for exactly this purpose; `DONE` makes
    // sure it is taken over (and closed after writing) only once.
    let mut f = unsafe { std::fs::File::from_raw_fd(fd) };
    let _ = writeln!(f, "ready {}", std::process::id());
}
