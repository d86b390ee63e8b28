//! Waking the supervisor when a child exits (SIGCHLD), so that a crashed service is reaped and
//! restarted at once rather than at the next poll (up to `--poll-ms` later, 50 ms by default),
//! and when a (re)started child writes its readiness line ([`watch_ready`]), so that its
//! `ready` is seen, and the control state a restarted actuator waits for is published, in the
//! same ms rather than at the next poll.
//!
//! A thread takes SIGCHLD through signal-hook's iterator (the handler only writes to a pipe; the
//! thread does the rest) and ends the supervisor's wait with a [`Waker`]. The poll stays: a
//! signal coalesced with another, or one that came before the watcher started, is caught by it.
//! SIGCHLD of any child wakes every supervisor of the process (tests run several); a wake-up with
//! nothing to reap costs one poll.

use std::os::fd::{AsFd, BorrowedFd};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use signal_hook::consts::SIGCHLD;
use signal_hook::iterator::{Handle, Signals};

use crate::control::Waker;
use crate::process::wait_readable;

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

/// Wakes the supervisor once `ready` (a child's readiness pipe) has something to read or is
/// closed, or after `timeout` (the ready timeout: the poll handles that case). A thread of its
/// own polls a duplicate of the descriptor, so the supervisor's [`crate::process::Proc`] keeps
/// reading the line itself; the thread ends with the wake-up.
pub fn watch_ready(ready: BorrowedFd<'_>, timeout: Duration, waker: Waker) -> std::io::Result<()> {
    let fd = ready.try_clone_to_owned()?;
    std::thread::Builder::new()
        .name("ready-watch".into())
        .spawn(move || {
            let deadline = Instant::now() + timeout;
            // A signal ends a wait early: wait again for what is left (an error ends it, the
            // poll reads the pipe then).
            while let Ok(false) = wait_readable(
                fd.as_fd(),
                deadline.saturating_duration_since(Instant::now()),
            ) {
                if Instant::now() >= deadline {
                    break;
                }
            }
            waker.wake();
        })?;
    Ok(())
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
    use super::*;
    use crate::control::Server;

    /// The server's wait ends well before its 30 s timeout (no request comes: only a wake-up
    /// can end it), because of `what`.
    fn woken_early(server: &Server, what: &str) {
        let t0 = Instant::now();
        assert!(server.next(Duration::from_secs(30)).is_none());
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "woken by {what}, not by the timeout ({:?})",
            t0.elapsed()
        );
    }

    #[test]
    fn a_child_that_exits_ends_the_supervisors_wait() {
        let dir = exo_testkit::temp_dir("childwatch");
        let server = Server::bind(&dir.join("run").join("c.sock")).unwrap();
        let _watch = ChildWatch::start(server.waker()).unwrap();
        let mut child = std::process::Command::new("sleep")
            .arg("0.1")
            .spawn()
            .unwrap();
        // Without the watcher this waits the whole 30 s.
        woken_early(&server, "the child's exit");
        child.wait().unwrap();
        drop(server);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_readiness_line_ends_the_supervisors_wait() {
        let dir = exo_testkit::temp_dir("readywatch");
        let server = Server::bind(&dir.join("run").join("c.sock")).unwrap();
        let (r, w) = std::io::pipe().unwrap();
        watch_ready(r.as_fd(), Duration::from_secs(30), server.waker()).unwrap();
        let writer = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(100));
            use std::io::Write;
            (&w).write_all(b"ready 1\n").unwrap();
        });
        // Without the watcher this waits the whole 30 s.
        woken_early(&server, "the readiness line");
        writer.join().unwrap();
        // The line is still there for the supervisor to read.
        let mut line = String::new();
        use std::io::Read;
        (&r).take(8).read_to_string(&mut line).unwrap();
        assert_eq!(line, "ready 1\n");
        drop(server);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
