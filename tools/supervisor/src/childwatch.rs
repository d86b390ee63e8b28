//! Waking the supervisor when a child exits (SIGCHLD), so that a crashed service is reaped and
//! restarted at once rather than at the next poll (up to `--poll-ms` later, 50 ms by default).
//!
//! A thread takes SIGCHLD through signal-hook's iterator (the handler only writes to a pipe; the
//! thread does the rest) and ends the supervisor's wait with a [`Waker`]. The poll stays: a
//! signal coalesced with another, or one that came before the watcher started, is caught by it.
//! SIGCHLD of any child wakes every supervisor of the process (tests run several); a wake-up with
//! nothing to reap costs one poll.

use std::thread::JoinHandle;

use signal_hook::consts::SIGCHLD;
use signal_hook::iterator::{Handle, Signals};

use crate::control::Waker;

/// The SIGCHLD watcher; stops its thread when dropped.
pub struct ChildWatch {
    handle: Handle,
    thread: Option<JoinHandle<()>>,
}

impl ChildWatch {
    /// Starts watching: every SIGCHLD calls `waker.wake()`.
    pub fn start(waker: Waker) -> std::io::Result<Self> {
        let mut signals = Signals::new([SIGCHLD])?;
        let handle = signals.handle();
        let thread = std::thread::Builder::new()
            .name("sigchld".into())
            .spawn(move || {
                for _ in signals.forever() {
                    waker.wake();
                }
            })?;
        Ok(Self {
            handle,
            thread: Some(thread),
        })
    }
}

impl Drop for ChildWatch {
    fn drop(&mut self) {
        self.handle.close();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use std::time::{Duration, Instant};

    use super::*;
    use crate::control::Server;

    #[test]
    fn a_child_that_exits_ends_the_supervisors_wait() {
        let dir = exo_testkit::temp_dir("childwatch");
        let server = Server::bind(&dir.join("run").join("c.sock")).unwrap();
        let _watch = ChildWatch::start(server.waker()).unwrap();
        let mut child = std::process::Command::new("sleep")
            .arg("0.1")
            .spawn()
            .unwrap();
        let t0 = Instant::now();
        // Without the watcher this waits the whole 30 s (no request comes).
        assert!(server.next(Duration::from_secs(30)).is_none());
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "woken by the child's exit, not by the timeout ({:?})",
            t0.elapsed()
        );
        child.wait().unwrap();
        drop(server);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
