//! Starting, watching and stopping one child process.
//!
//! Every child
//! * runs in its own process group (so the terminal's Ctrl-C reaches only the supervisor, which
//!   then stops the services in its own order), and every signal goes to the whole group;
//! * gets `PR_SET_PDEATHSIG = SIGTERM`, so a SIGKILLed supervisor leaves no orphans. Linux sends
//!   it when the *thread* that spawned the child ends: spawn from a long-lived thread;
//! * has stdin from /dev/null, `NO_COLOR=1` (unless its `env` says otherwise) and stdout+stderr
//!   appended to its log file, after a header line
//!   `=== start #N pid P at T s ===` that the child itself writes between fork and exec (so it
//!   precedes anything the service prints);
//! * gets the write end of a pipe as descriptor 3 (`EXO_READY_FD=3`) when the service uses the
//!   readiness handshake. A single digit, because `sh` (dash) only redirects to fds 0–9
//!   (`echo ready $$ >&$EXO_READY_FD`). The pipe is close-on-exec in the supervisor and is
//!   `dup2`ed onto 3 only inside the forked child, so no other child ever holds it. The
//!   supervisor keeps its own descriptor 3 occupied (see [`reserve_ready_fd`]) so that the
//!   pipe `std` uses to report exec failures can never be 3 in the child.
//!
//! * gets the real-time knobs of its `tuning` (SCHED_FIFO, CPU affinity, RLIMIT_MEMLOCK) applied
//!   last before exec; refused ones are read back as [`crate::tuning::TuningFailure`]s
//!   ([`Proc::tuning_failures`]).
//!
//! Exits are detected with `waitid(WNOWAIT)` first: while the exited leader is an unreaped
//! zombie its process-group id cannot be reused, so leftovers of the group can be SIGKILLed
//! safely before the leader is reaped.

use std::fs::{File, OpenOptions};
use std::io::{self, Read, Seek, SeekFrom, Write};
use std::os::fd::{AsFd, AsRawFd, BorrowedFd, OwnedFd, RawFd};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::Duration;

use exo_shared::clock;

use crate::error::SupervisorError;
use crate::fd;
use crate::pipeline::ServiceSpec;
use crate::tuning::{self, TuningFailure};

/// Longest readiness line accepted.
const READY_LINE_MAX: usize = 256;

/// The descriptor number of the readiness pipe in the child.
pub const READY_FD: RawFd = 3;

/// Makes sure descriptor 3 of this process is open for as long as the process lives: if it is
/// free, `/dev/null` is opened onto it (close-on-exec) and deliberately never closed. Then no
/// descriptor the supervisor or `std` creates for a spawn can be 3, and `dup2(pipe, 3)` in the
/// child clobbers nothing that matters. Idempotent.
pub fn reserve_ready_fd() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // SAFETY: F_GETFD only queries; open/close on a descriptor we just created.
        unsafe {
            if libc::fcntl(READY_FD, libc::F_GETFD) >= 0 {
                return; // in use by someone who keeps it
            }
            let fd = libc::open(c"/dev/null".as_ptr(), libc::O_RDONLY | libc::O_CLOEXEC);
            if fd >= 0 && fd != READY_FD {
                // Someone else took 3 in between (it is in use now) or it was not the lowest.
                libc::close(fd);
            }
        }
    });
}

/// Finds the program of `spec.command`: a path (with `/`) is taken relative to `base_dir`; a
/// bare name is looked up next to the running executable (and, when that is a Cargo `deps`
/// directory, in its parent), then in `PATH`.
pub fn resolve_command(spec: &ServiceSpec, base_dir: &Path) -> Result<PathBuf, SupervisorError> {
    let not_found = |searched: Vec<PathBuf>| SupervisorError::CommandNotFound {
        service: spec.name.clone(),
        command: spec.command.clone(),
        searched,
    };
    if spec.command.contains('/') {
        let p = Path::new(&spec.command);
        let p = if p.is_absolute() {
            p.to_path_buf()
        } else {
            base_dir.join(p)
        };
        return if is_executable(&p) {
            Ok(p)
        } else {
            Err(not_found(vec![p]))
        };
    }
    let mut dirs = Vec::new();
    if let Ok(exe) = std::env::current_exe()
        && let Some(dir) = exe.parent()
    {
        dirs.push(dir.to_path_buf());
        if dir.file_name().is_some_and(|n| n == "deps")
            && let Some(up) = dir.parent()
        {
            dirs.push(up.to_path_buf());
        }
    }
    if let Some(path) = std::env::var_os("PATH") {
        dirs.extend(std::env::split_paths(&path).filter(|d| !d.as_os_str().is_empty()));
    }
    for d in &dirs {
        let candidate = d.join(&spec.command);
        if is_executable(&candidate) {
            return Ok(candidate);
        }
    }
    Err(not_found(dirs))
}

fn is_executable(p: &Path) -> bool {
    use std::os::unix::fs::PermissionsExt;
    std::fs::metadata(p).is_ok_and(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
}

fn os_err<'a>(
    service: &'a str,
    op: &'static str,
) -> impl FnOnce(io::Error) -> SupervisorError + 'a {
    move |error| SupervisorError::Os {
        service: service.to_string(),
        op,
        error,
    }
}

/// A close-on-exec pipe: (read end, non-blocking; write end).
fn ready_pipe() -> io::Result<(OwnedFd, OwnedFd)> {
    let (r, w) = fd::pipe()?;
    // The child gets the write end blocking (a plain `echo >&fd` must not see EAGAIN).
    // SAFETY: fcntl on a descriptor we own.
    unsafe {
        let fl = libc::fcntl(w.as_raw_fd(), libc::F_GETFL);
        if fl < 0 || libc::fcntl(w.as_raw_fd(), libc::F_SETFL, fl & !libc::O_NONBLOCK) < 0 {
            return Err(io::Error::last_os_error());
        }
    }
    Ok((r, w))
}

/// Result of looking at the readiness pipe.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReadyCheck {
    /// The child wrote its `ready` line (with the pid it named, if any).
    Ready { reported_pid: Option<u32> },
    /// Nothing yet.
    Pending,
    /// Every write end is closed and no ready line came.
    Closed,
}

/// How a child ended when it was stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopHow {
    /// It had already exited before the stop began.
    AlreadyExited,
    /// It exited after SIGTERM within the grace time.
    Terminated,
    /// It was still running after the grace time and got SIGKILL.
    Killed,
}

/// A running (or exited but unreaped) child.
pub struct Proc {
    child: Child,
    pid: u32,
    started_ns: u64,
    start_no: u32,
    ready: Option<OwnedFd>,
    ready_buf: Vec<u8>,
    tuning_failures: Vec<TuningFailure>,
    /// The CPUs it was pinned to (`cpu_affinity` of its spec; empty: any).
    cpus: Vec<usize>,
}

/// What [`spawn`] needs.
pub struct SpawnRequest<'a> {
    pub spec: &'a ServiceSpec,
    pub program: &'a Path,
    pub bus_prefix: &'a str,
    pub log_path: &'a Path,
    /// 1-based start number (for the log header).
    pub start_no: u32,
}

fn u32_to_dec(mut v: u32, buf: &mut [u8; 10]) -> &[u8] {
    let mut i = buf.len();
    loop {
        i -= 1;
        buf[i] = b'0' + (v % 10) as u8;
        v /= 10;
        if v == 0 {
            return &buf[i..];
        }
    }
}

/// Writes all of `bytes` to `fd`; async-signal-safe (used between fork and exec).
fn write_all_raw(fd: RawFd, mut bytes: &[u8]) {
    while !bytes.is_empty() {
        // SAFETY: writing from a valid buffer to a descriptor; no allocation.
        let n = unsafe { libc::write(fd, bytes.as_ptr().cast(), bytes.len()) };
        if n <= 0 {
            // SAFETY: reading errno is async-signal-safe.
            if n < 0 && unsafe { *libc::__errno_location() } == libc::EINTR {
                continue;
            }
            return;
        }
        bytes = &bytes[n as usize..];
    }
}

/// Starts one child. The log file is created (with its directory) if needed.
pub fn spawn(req: &SpawnRequest) -> Result<Proc, SupervisorError> {
    let spec = req.spec;
    let name = spec.name.as_str();
    let log_err = |error| SupervisorError::LogFile {
        service: name.to_string(),
        path: req.log_path.to_path_buf(),
        error,
    };
    if let Some(dir) = req.log_path.parent() {
        std::fs::create_dir_all(dir).map_err(log_err)?;
    }
    let log = OpenOptions::new()
        .create(true)
        .append(true)
        .open(req.log_path)
        .map_err(log_err)?;
    let log = File::from(fd::above_stdio(OwnedFd::from(log)).map_err(log_err)?);
    let stdout = log.try_clone().map_err(log_err)?;
    let stderr = log.try_clone().map_err(log_err)?;

    reserve_ready_fd();
    let pipe = if spec.ready {
        Some(ready_pipe().map_err(os_err(name, "creating the readiness pipe"))?)
    } else {
        None
    };

    let mut cmd = Command::new(req.program);
    cmd.args(&spec.args)
        .current_dir(&spec.cwd)
        .env_remove(exo_shared::ready::READY_FD_ENV)
        // The output goes to a file: no ANSI colours (tracing honours NO_COLOR); a service's
        // own `env` may override it.
        .env("NO_COLOR", "1")
        .envs(&spec.env)
        .env(exo_shared::bus::PREFIX_ENV, req.bus_prefix)
        .stdin(Stdio::null())
        .stdout(stdout)
        .stderr(stderr)
        .process_group(0);
    let ready_w = pipe.as_ref().map(|(_, w)| w.as_raw_fd());
    if ready_w.is_some() {
        cmd.env(exo_shared::ready::READY_FD_ENV, READY_FD.to_string());
    }
    if spec.tuning.lock_memory {
        cmd.env(tuning::LOCK_MEMORY_ENV, "1");
    } else {
        cmd.env_remove(tuning::LOCK_MEMORY_ENV);
    }
    let (tune, tune_report) =
        match tuning::prepare(&spec.tuning).map_err(os_err(name, "preparing the tuning knobs"))? {
            Some((p, r)) => (Some(p), Some(r)),
            None => (None, None),
        };

    // Everything the child needs between fork and exec is prepared here: no allocation there.
    let head = format!("=== start #{} pid ", req.start_no).into_bytes();
    let tail = format!(" at {:.3} s ===\n", clock::secs(clock::now_ns())).into_bytes();
    let log_fd = log.as_raw_fd();
    // SAFETY: getpid is always safe.
    let parent = unsafe { libc::getpid() };
    // SAFETY: the closure only makes async-signal-safe calls (prctl, getppid, umask, getpid, fcntl,
    // dup2, write, sched_setaffinity, setrlimit, sched_setscheduler) on data prepared before
    // the fork, and allocates nothing. The log header is
    // written before the dup2, so a log descriptor numbered 3 is still the log then.
    unsafe {
        cmd.pre_exec(move || {
            if libc::prctl(
                libc::PR_SET_PDEATHSIG,
                libc::SIGTERM as libc::c_ulong,
                0,
                0,
                0,
            ) != 0
            {
                return Err(io::Error::last_os_error());
            }
            // The supervisor died between fork and prctl: do not run as an orphan.
            if libc::getppid() != parent {
                return Err(io::Error::from_raw_os_error(libc::ESRCH));
            }
            // No file or segment of the child is accessible by other users, whatever the
            // command (exo_shared::access).
            libc::umask(libc::umask(0o077) | exo_shared::access::UMASK_OTHERS as libc::mode_t);
            let mut digits = [0u8; 10];
            write_all_raw(log_fd, &head);
            write_all_raw(log_fd, u32_to_dec(libc::getpid() as u32, &mut digits));
            write_all_raw(log_fd, &tail);
            if let Some(fd) = ready_w {
                // dup2 leaves the new descriptor without FD_CLOEXEC; if the pipe already is 3,
                // clear the flag instead.
                let r = if fd == READY_FD {
                    libc::fcntl(fd, libc::F_SETFD, 0)
                } else {
                    libc::dup2(fd, READY_FD)
                };
                if r < 0 {
                    return Err(io::Error::last_os_error());
                }
            }
            // Last, so that nothing above runs at real-time priority.
            if let Some(t) = &tune {
                t.apply_in_child();
            }
            Ok(())
        })
    };
    let child = cmd.spawn().map_err(|error| SupervisorError::Spawn {
        service: name.to_string(),
        program: req.program.to_path_buf(),
        error,
    })?;
    let started_ns = clock::now_ns();
    // `spawn` returns once the child has exec'd: every refused knob is in the pipe by now.
    let tuning_failures = tune_report.map(|r| r.collect()).unwrap_or_default();
    // The parent's copies of the write end and the log go now: EOF on the pipe then means the
    // child (and whatever it forked) closed it.
    let ready = pipe.map(|(r, _w)| r);
    Ok(Proc {
        pid: child.id(),
        child,
        started_ns,
        start_no: req.start_no,
        ready,
        ready_buf: Vec::new(),
        tuning_failures,
        cpus: req.spec.tuning.cpu_affinity.clone(),
    })
}

/// Waits up to `timeout` until `fd` has something to read or is closed (`true`), else
/// `false`; a signal that interrupts the wait ends it early with `false`.
pub(crate) fn wait_readable(fd: BorrowedFd<'_>, timeout: Duration) -> io::Result<bool> {
    let mut pfd = libc::pollfd {
        fd: fd.as_raw_fd(),
        events: libc::POLLIN,
        revents: 0,
    };
    let ms = timeout.as_millis().min(i32::MAX as u128) as libc::c_int;
    // SAFETY: one valid pollfd on a descriptor borrowed for the call.
    let n = unsafe { libc::poll(&mut pfd, 1, ms) };
    if n < 0 {
        let e = io::Error::last_os_error();
        return if e.kind() == io::ErrorKind::Interrupted {
            Ok(false)
        } else {
            Err(e)
        };
    }
    Ok(n > 0)
}

/// Sends `sig` to the child's process group (or, if it left the group, to the child).
fn signal(pid: u32, sig: libc::c_int) {
    let pid = pid as libc::pid_t;
    // SAFETY: kill with a pid we own (the leader is not reaped yet, so the ids are ours).
    unsafe {
        if libc::kill(-pid, sig) != 0 {
            libc::kill(pid, sig);
        }
    }
}

impl Proc {
    /// The child's pid.
    pub fn pid(&self) -> u32 {
        self.pid
    }

    /// CLOCK_MONOTONIC ns when it was spawned.
    pub fn started_ns(&self) -> u64 {
        self.started_ns
    }

    /// 1-based start number.
    pub fn start_no(&self) -> u32 {
        self.start_no
    }

    /// The tuning knobs the kernel refused for this start (the child runs without them).
    pub fn tuning_failures(&self) -> &[TuningFailure] {
        &self.tuning_failures
    }

    /// The CPUs it was started on (empty: any).
    pub fn cpu_affinity(&self) -> &[usize] {
        &self.cpus
    }

    /// The readiness pipe's read end, while the line has not come.
    pub fn ready_fd(&self) -> Option<BorrowedFd<'_>> {
        self.ready.as_ref().map(|fd| fd.as_fd())
    }

    /// Whether it is still waiting for the readiness line.
    pub fn awaiting_ready(&self) -> bool {
        self.ready.is_some()
    }

    /// Waits up to `timeout` for the readiness pipe, then reads what is there. After `Ready` or
    /// `Closed` the pipe is closed and later calls return `Pending`.
    pub fn check_ready(&mut self, timeout: Duration) -> io::Result<ReadyCheck> {
        let Some(fd) = &self.ready else {
            return Ok(ReadyCheck::Pending);
        };
        if !wait_readable(fd.as_fd(), timeout)? {
            return Ok(ReadyCheck::Pending);
        }
        let fd = fd.as_raw_fd();
        let mut buf = [0u8; 128];
        let mut closed = false;
        loop {
            // SAFETY: reading into a valid stack buffer from our non-blocking descriptor.
            let r = unsafe { libc::read(fd, buf.as_mut_ptr().cast(), buf.len()) };
            if r > 0 {
                let r = r as usize;
                if self.ready_buf.len() + r <= READY_LINE_MAX {
                    self.ready_buf.extend_from_slice(&buf[..r]);
                } else {
                    tracing::warn!(pid = self.pid, "overlong readiness line discarded");
                    self.ready_buf.clear();
                }
                continue;
            }
            if r == 0 {
                closed = true;
                break;
            }
            let e = io::Error::last_os_error();
            match e.kind() {
                io::ErrorKind::Interrupted => continue,
                io::ErrorKind::WouldBlock => break,
                _ => return Err(e),
            }
        }
        while let Some(nl) = self.ready_buf.iter().position(|&b| b == b'\n') {
            let line: Vec<u8> = self.ready_buf.drain(..=nl).collect();
            let line = String::from_utf8_lossy(&line);
            let mut words = line.split_whitespace();
            if words.next() == Some("ready") {
                let reported_pid = words.next().and_then(|w| w.parse().ok());
                self.ready = None;
                return Ok(ReadyCheck::Ready { reported_pid });
            }
            tracing::warn!(
                pid = self.pid,
                "unexpected line on the readiness pipe: {:?}",
                line.trim_end()
            );
        }
        if closed {
            self.ready = None;
            return Ok(ReadyCheck::Closed);
        }
        Ok(ReadyCheck::Pending)
    }

    /// Whether the child has exited (without reaping it).
    fn has_exited(&self) -> io::Result<bool> {
        // SAFETY: zeroed siginfo_t is a valid out-parameter for waitid.
        let mut info: libc::siginfo_t = unsafe { std::mem::zeroed() };
        // SAFETY: waitid on our own child with a valid out-parameter.
        let r = unsafe {
            libc::waitid(
                libc::P_PID,
                self.pid as libc::id_t,
                &mut info,
                libc::WEXITED | libc::WNOHANG | libc::WNOWAIT,
            )
        };
        if r != 0 {
            let e = io::Error::last_os_error();
            // Already reaped elsewhere (should not happen): report it as exited.
            return if e.raw_os_error() == Some(libc::ECHILD) {
                Ok(true)
            } else {
                Err(e)
            };
        }
        // SAFETY: waitid filled `info` (si_pid 0 = no state change).
        Ok(unsafe { info.si_pid() } != 0)
    }

    /// SIGKILLs what is left of the group and reaps the exited leader.
    fn reap(&mut self) -> io::Result<ExitStatus> {
        signal(self.pid, libc::SIGKILL);
        self.child.wait()
    }

    /// Reaps the child if it has exited; `None` while it runs. Leftover processes of its group
    /// are killed first.
    pub fn try_reap(&mut self) -> io::Result<Option<ExitStatus>> {
        if self.has_exited()? {
            self.reap().map(Some)
        } else {
            Ok(None)
        }
    }

    /// Stops the child: SIGTERM to its group, up to `grace` to exit, then SIGKILL; reaps it.
    pub fn stop(&mut self, grace: Duration) -> io::Result<(ExitStatus, StopHow)> {
        self.stop_with(grace, || {})
    }

    /// Like [`stop`](Self::stop), calling `tick` every few ms while it waits for the exit (the
    /// supervisor answers an e-stop meanwhile).
    pub fn stop_with(
        &mut self,
        grace: Duration,
        mut tick: impl FnMut(),
    ) -> io::Result<(ExitStatus, StopHow)> {
        if self.has_exited()? {
            return Ok((self.reap()?, StopHow::AlreadyExited));
        }
        signal(self.pid, libc::SIGTERM);
        let deadline =
            clock::now_ns().saturating_add(u64::try_from(grace.as_nanos()).unwrap_or(u64::MAX));
        loop {
            if self.has_exited()? {
                return Ok((self.reap()?, StopHow::Terminated));
            }
            let now = clock::now_ns();
            if now >= deadline {
                break;
            }
            clock::sleep_until_ns(now + (deadline - now).min(5_000_000));
            tick();
        }
        Ok((self.reap()?, StopHow::Killed))
    }

    /// Kills the child at once (SIGKILL to its group) and reaps it.
    pub fn kill(&mut self) -> io::Result<ExitStatus> {
        self.reap()
    }
}

/// Appends a supervisor line to a service's log (best effort).
pub fn log_line(path: &Path, line: &str) {
    if let Ok(mut f) = OpenOptions::new().create(true).append(true).open(path) {
        let _ = writeln!(f, "{line}");
    }
}

/// The last `max_lines` lines of a log that belong to its most recent start.
pub fn log_tail(path: &Path, max_lines: usize) -> String {
    const WINDOW: u64 = 16 * 1024;
    let Ok(mut f) = File::open(path) else {
        return String::new();
    };
    let len = f.metadata().map(|m| m.len()).unwrap_or(0);
    if f.seek(SeekFrom::Start(len.saturating_sub(WINDOW))).is_err() {
        return String::new();
    }
    let mut bytes = Vec::new();
    if f.read_to_end(&mut bytes).is_err() {
        return String::new();
    }
    let text = String::from_utf8_lossy(&bytes);
    let text = match text.rfind("=== start #") {
        Some(i) => &text[i..],
        None => &text[..],
    };
    let lines: Vec<&str> = text.lines().collect();
    let from = lines.len().saturating_sub(max_lines);
    lines[from..].iter().map(|l| format!("  | {l}\n")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimal_digits() {
        let mut b = [0u8; 10];
        assert_eq!(u32_to_dec(0, &mut b), b"0");
        assert_eq!(u32_to_dec(4_294_967_295, &mut b), b"4294967295");
        assert_eq!(u32_to_dec(1203, &mut b), b"1203");
    }

    #[test]
    fn tail_keeps_only_the_last_start() {
        let dir = exo_testkit::temp_dir("sup-tail");
        let p = dir.join("x.log");
        std::fs::write(
            &p,
            "=== start #1 pid 1 at 0 s ===\nold\n=== start #2 pid 2 at 1 s ===\na\nb\nc\n",
        )
        .unwrap();
        let t = log_tail(&p, 2);
        assert_eq!(t, "  | b\n  | c\n");
        let t = log_tail(&p, 10);
        assert!(t.starts_with("  | === start #2"), "{t}");
        assert!(!t.contains("old"));
        assert_eq!(log_tail(&dir.join("missing.log"), 5), "");
    }
}
