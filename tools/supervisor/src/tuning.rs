//! Real-time tuning knobs of a service, applied to the child between fork and exec.
//!
//! Per `[[service]]` of the pipeline file:
//!
//! | field | effect | applied with |
//! |---|---|---|
//! | `realtime_priority = 1..99` | SCHED_FIFO at that priority (threads the service starts inherit it) | `sched_setscheduler(0, SCHED_FIFO)` |
//! | `cpu_affinity = [1]` | the service (and its threads) run only on these CPUs | `sched_setaffinity(0)` |
//! | `lock_memory = true` | lifts `RLIMIT_MEMLOCK` and asks the service to lock itself (`EXO_LOCK_MEMORY=1`) | `setrlimit(RLIMIT_MEMLOCK, ∞)` |
//!
//! Both scheduling attributes survive `execve(2)`. Memory locks do not: `mlockall(2)` says that
//! locks, `MCL_FUTURE` included, "are not inherited by a child created via fork(2) and are
//! automatically removed (unlocked) during an execve(2)". So the supervisor cannot lock a
//! service's memory for it. `lock_memory` therefore only makes locking possible (the limit
//! would otherwise stop an unprivileged service at 8 MiB) and sets [`LOCK_MEMORY_ENV`]; the
//! service calls `mlockall(MCL_CURRENT | MCL_FUTURE)` itself (every service of this repository
//! does, in `exo_shared::ready::notify_ready`). Once the service is ready the supervisor reads
//! its `VmLck` from `/proc/<pid>/status` and warns when nothing is locked.
//!
//! A knob that the kernel refuses (no `CAP_SYS_NICE` for SCHED_FIFO, a CPU that does not
//! exist) does not stop the start: the child records the failed call and its `errno` in a pipe
//! (async-signal-safe writes only), execs anyway, and the supervisor reports a
//! [`TuningFailure`] naming the service, the knob and the errno.

use std::io;
use std::os::fd::{AsRawFd, OwnedFd, RawFd};

/// Environment variable set to `1` for a service with `lock_memory = true`: a request to call
/// `mlockall(MCL_CURRENT | MCL_FUTURE)` at startup (the supervisor cannot do it across exec).
pub const LOCK_MEMORY_ENV: &str = exo_shared::ready::LOCK_MEMORY_ENV;

/// Highest SCHED_FIFO priority on Linux.
pub const MAX_RT_PRIORITY: u64 = 99;
/// CPU numbers must be below this (`CPU_SETSIZE` of glibc's `cpu_set_t`).
pub const MAX_CPUS: u64 = 1024;

/// The real-time settings of one service (all off by default).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Tuning {
    /// SCHED_FIFO priority 1..=99; `None` keeps the normal scheduler (SCHED_OTHER).
    pub realtime_priority: Option<u8>,
    /// CPUs the service may run on; empty = no pinning.
    pub cpu_affinity: Vec<usize>,
    /// Lift `RLIMIT_MEMLOCK` and set [`LOCK_MEMORY_ENV`] (see the module docs).
    pub lock_memory: bool,
}

impl Tuning {
    /// Whether every knob is off.
    pub fn is_default(&self) -> bool {
        self.realtime_priority.is_none() && self.cpu_affinity.is_empty() && !self.lock_memory
    }

    /// A short description, e.g. `SCHED_FIFO 50, CPUs [1], lock_memory` (`default` when off).
    pub fn describe(&self) -> String {
        let mut parts = Vec::new();
        if let Some(p) = self.realtime_priority {
            parts.push(format!("SCHED_FIFO {p}"));
        }
        if !self.cpu_affinity.is_empty() {
            parts.push(format!("CPUs {:?}", self.cpu_affinity));
        }
        if self.lock_memory {
            parts.push("lock_memory".to_string());
        }
        if parts.is_empty() {
            "default".to_string()
        } else {
            parts.join(", ")
        }
    }
}

/// Which knob a [`TuningFailure`] is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Knob {
    RealtimePriority,
    CpuAffinity,
    LockMemory,
}

impl Knob {
    /// The pipeline-file field.
    pub fn field(self) -> &'static str {
        match self {
            Self::RealtimePriority => "realtime_priority",
            Self::CpuAffinity => "cpu_affinity",
            Self::LockMemory => "lock_memory",
        }
    }

    /// The system call that applies it.
    pub fn call(self) -> &'static str {
        match self {
            Self::RealtimePriority => "sched_setscheduler(SCHED_FIFO)",
            Self::CpuAffinity => "sched_setaffinity",
            Self::LockMemory => "setrlimit(RLIMIT_MEMLOCK)",
        }
    }

    fn code(self) -> u32 {
        match self {
            Self::RealtimePriority => 1,
            Self::CpuAffinity => 2,
            Self::LockMemory => 3,
        }
    }

    fn from_code(c: u32) -> Option<Self> {
        match c {
            1 => Some(Self::RealtimePriority),
            2 => Some(Self::CpuAffinity),
            3 => Some(Self::LockMemory),
            _ => None,
        }
    }
}

/// A knob the kernel refused for one start of a service (it was started without it).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TuningFailure {
    pub knob: Knob,
    /// The `errno` of the failed call.
    pub errno: i32,
}

impl std::fmt::Display for TuningFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} not applied: {} failed with {} ({})",
            self.knob.field(),
            self.knob.call(),
            errno_name(self.errno),
            io::Error::from_raw_os_error(self.errno)
        )
    }
}

/// The symbolic name of the errnos these calls return (`errno 1234` otherwise).
pub fn errno_name(errno: i32) -> String {
    match errno {
        libc::EPERM => "EPERM".into(),
        libc::EINVAL => "EINVAL".into(),
        libc::ESRCH => "ESRCH".into(),
        libc::EFAULT => "EFAULT".into(),
        libc::ENOMEM => "ENOMEM".into(),
        libc::EAGAIN => "EAGAIN".into(),
        e => format!("errno {e}"),
    }
}

/// Size of one failure record in the report pipe: knob code, errno (both native-endian u32).
const RECORD: usize = 8;

/// Everything the child needs between fork and exec, prepared before the fork (no allocation
/// happens in [`Prepared::apply_in_child`]).
pub struct Prepared {
    priority: Option<libc::c_int>,
    cpus: Option<libc::cpu_set_t>,
    lock_memory: bool,
    /// Write end of the report pipe (close-on-exec: the child's copy closes at exec).
    report_w: RawFd,
}

/// The parent's side of the report pipe.
pub struct Report {
    read: OwnedFd,
    write: Option<OwnedFd>,
}

/// Prepares `tuning` for a spawn. `None` when every knob is off (nothing to do in the child).
pub fn prepare(tuning: &Tuning) -> io::Result<Option<(Prepared, Report)>> {
    if tuning.is_default() {
        return Ok(None);
    }
    let cpus = if tuning.cpu_affinity.is_empty() {
        None
    } else {
        // SAFETY: cpu_set_t is a plain bit array; all-zero is the empty set.
        let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
        for &c in &tuning.cpu_affinity {
            if c as u64 >= MAX_CPUS {
                return Err(io::Error::new(
                    io::ErrorKind::InvalidInput,
                    format!("cpu_affinity: CPU {c} is not below {MAX_CPUS}"),
                ));
            }
            // SAFETY: `c` is below CPU_SETSIZE (checked above).
            unsafe { libc::CPU_SET(c, &mut set) };
        }
        Some(set)
    };
    // Not a standard descriptor, which the child's stdio setup (before pre_exec) would clobber.
    let (r, w) = crate::fd::pipe()?;
    // The write end is non-blocking too: a full pipe (impossible with three records) must not
    // hang the child before exec.
    let prepared = Prepared {
        priority: tuning.realtime_priority.map(libc::c_int::from),
        cpus,
        lock_memory: tuning.lock_memory,
        report_w: w.as_raw_fd(),
    };
    Ok(Some((
        prepared,
        Report {
            read: r,
            write: Some(w),
        },
    )))
}

fn errno() -> i32 {
    // SAFETY: reading errno is async-signal-safe.
    unsafe { *libc::__errno_location() }
}

impl Prepared {
    /// Applies the knobs to the calling process. Runs in the forked child before exec: only
    /// async-signal-safe system calls, no allocation. A refused knob is written to the report
    /// pipe and skipped; this never fails the start.
    pub fn apply_in_child(&self) {
        let report = |knob: Knob, e: i32| {
            let mut rec = [0u8; RECORD];
            rec[..4].copy_from_slice(&knob.code().to_ne_bytes());
            rec[4..].copy_from_slice(&(e as u32).to_ne_bytes());
            // SAFETY: writing a stack buffer to our descriptor.
            unsafe { libc::write(self.report_w, rec.as_ptr().cast(), RECORD) };
        };
        // Affinity first, so a real-time process never runs on a CPU it should not.
        if let Some(set) = &self.cpus {
            // SAFETY: a valid cpu_set_t of the right size; pid 0 = this process.
            let r =
                unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), set) };
            if r != 0 {
                report(Knob::CpuAffinity, errno());
            }
        }
        if self.lock_memory {
            let lim = libc::rlimit {
                rlim_cur: libc::RLIM_INFINITY,
                rlim_max: libc::RLIM_INFINITY,
            };
            // SAFETY: a valid rlimit.
            if unsafe { libc::setrlimit(libc::RLIMIT_MEMLOCK, &lim) } != 0 {
                report(Knob::LockMemory, errno());
            }
        }
        if let Some(p) = self.priority {
            let param = libc::sched_param { sched_priority: p };
            // SAFETY: a valid sched_param; pid 0 = this process.
            if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
                report(Knob::RealtimePriority, errno());
            }
        }
    }
}

impl Report {
    /// Call once the child has exec'd (`Command::spawn` returned): closes the parent's write
    /// end and reads the failures the child recorded.
    pub fn collect(mut self) -> Vec<TuningFailure> {
        self.write = None;
        let mut bytes = Vec::new();
        let mut buf = [0u8; 64];
        loop {
            // SAFETY: reading into a stack buffer from our non-blocking descriptor.
            let n =
                unsafe { libc::read(self.read.as_raw_fd(), buf.as_mut_ptr().cast(), buf.len()) };
            if n > 0 {
                bytes.extend_from_slice(&buf[..n as usize]);
                continue;
            }
            if n < 0 && errno() == libc::EINTR {
                continue;
            }
            break; // EOF, or EAGAIN: everything written before exec is here
        }
        decode(&bytes)
    }
}

/// Decodes failure records (unknown knob codes and a trailing partial record are ignored).
fn decode(bytes: &[u8]) -> Vec<TuningFailure> {
    bytes
        .chunks_exact(RECORD)
        .filter_map(|r| {
            let code = u32::from_ne_bytes(r[..4].try_into().ok()?);
            let errno = u32::from_ne_bytes(r[4..].try_into().ok()?) as i32;
            Knob::from_code(code).map(|knob| TuningFailure { knob, errno })
        })
        .collect()
}

/// `VmLck` of a process, in kB (`None` when `/proc/<pid>/status` cannot be read).
pub fn locked_kb(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmLck:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_roundtrip_and_junk_is_ignored() {
        let mut bytes = Vec::new();
        for (k, e) in [
            (1u32, libc::EPERM),
            (2, libc::EINVAL),
            (9, 1),
            (3, libc::EPERM),
        ] {
            bytes.extend_from_slice(&k.to_ne_bytes());
            bytes.extend_from_slice(&(e as u32).to_ne_bytes());
        }
        bytes.extend_from_slice(&[1, 2, 3]); // partial record
        let f = decode(&bytes);
        assert_eq!(
            f,
            [
                TuningFailure {
                    knob: Knob::RealtimePriority,
                    errno: libc::EPERM
                },
                TuningFailure {
                    knob: Knob::CpuAffinity,
                    errno: libc::EINVAL
                },
                TuningFailure {
                    knob: Knob::LockMemory,
                    errno: libc::EPERM
                },
            ]
        );
        let msg = f[0].to_string();
        assert!(
            msg.starts_with(
                "realtime_priority not applied: sched_setscheduler(SCHED_FIFO) failed with EPERM"
            ),
            "{msg}"
        );
    }

    #[test]
    fn describe_and_default() {
        assert!(Tuning::default().is_default());
        assert_eq!(Tuning::default().describe(), "default");
        let t = Tuning {
            realtime_priority: Some(50),
            cpu_affinity: vec![1],
            lock_memory: true,
        };
        assert!(!t.is_default());
        assert_eq!(t.describe(), "SCHED_FIFO 50, CPUs [1], lock_memory");
        assert_eq!(errno_name(libc::EPERM), "EPERM");
        assert_eq!(errno_name(4242), "errno 4242");
    }

    #[test]
    fn prepare_builds_the_cpu_set_and_rejects_huge_cpus() {
        assert!(prepare(&Tuning::default()).unwrap().is_none());
        let t = Tuning {
            cpu_affinity: vec![0, 3],
            ..Tuning::default()
        };
        let (p, report) = prepare(&t).unwrap().unwrap();
        let set = p.cpus.unwrap();
        // SAFETY: indices below CPU_SETSIZE.
        unsafe {
            assert!(libc::CPU_ISSET(0, &set));
            assert!(!libc::CPU_ISSET(1, &set));
            assert!(libc::CPU_ISSET(3, &set));
        }
        assert!(report.collect().is_empty());
        let bad = Tuning {
            cpu_affinity: vec![MAX_CPUS as usize],
            ..Tuning::default()
        };
        assert!(prepare(&bad).is_err());
    }

    #[test]
    fn locked_kb_of_this_process_reads() {
        assert!(locked_kb(std::process::id()).is_some());
        assert_eq!(locked_kb(u32::MAX), None);
    }
}
