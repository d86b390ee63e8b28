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

/// Tells the supervisor this process is ready. Safe to call more than once (later calls do
/// nothing).
pub fn notify_ready() {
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
