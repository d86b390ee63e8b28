//! Operating-system helpers: bus prefixes and their files, child processes that cannot outlive
//! the benchmark, and CPU time from `/proc`.

use std::path::PathBuf;
use std::process::{Child, Command};
use std::sync::atomic::{AtomicU32, Ordering};

use exo_shared::clock;

/// Something read from `/proc` that did not have the expected form.
#[derive(Debug, thiserror::Error)]
pub enum ProcError {
    #[error("cannot read {path}: {error}")]
    Read { path: String, error: std::io::Error },
    #[error("{path}: {detail}")]
    Format { path: String, detail: String },
}

static PREFIXES: AtomicU32 = AtomicU32::new(0);

/// A bus prefix for one measurement: fixed width (`xb<pid:6><n:3>_`), so none is a prefix of
/// another, and distinct from the pipeline's `exo_` and the tests' prefixes.
pub fn unique_prefix() -> String {
    let n = PREFIXES.fetch_add(1, Ordering::SeqCst);
    format!("xb{:06x}{:03x}_", std::process::id() & 0xff_ffff, n & 0xfff)
}

/// The part every prefix of this process starts with (for the final sweep).
pub fn own_prefix_stem() -> String {
    format!("xb{:06x}", std::process::id() & 0xff_ffff)
}

/// Removes what is left of bus `prefix` once every process that used it is gone: iceoryx2
/// keeps a global management segment per prefix by design, and a killed process leaves its
/// node. Dead nodes are cleaned through iceoryx2 first (never delete the files of a live or
/// uncleaned node by hand); then the remaining files are removed. Returns the files that could
/// not be removed.
pub fn remove_bus(prefix: &str) -> Vec<PathBuf> {
    if let Err(e) = exo_supervisor::clean_dead_nodes(prefix) {
        tracing::warn!("dead-node cleanup of bus {prefix:?}: {e}");
    }
    let left = exo_shared::bus::remove_bus_files(prefix);
    for p in &left {
        tracing::warn!("cannot remove {}", p.display());
    }
    left
}

/// A child process that is killed and reaped when dropped, and gets SIGKILL if the benchmark
/// dies first (`PR_SET_PDEATHSIG`). It runs in its own process group, so a Ctrl-C at the
/// terminal reaches only the benchmark, which then stops it.
pub struct Peer {
    child: Child,
}

impl Peer {
    /// Spawns `cmd` (stdio as configured by the caller).
    pub fn spawn(mut cmd: Command) -> std::io::Result<Self> {
        use std::os::unix::process::CommandExt;
        // SAFETY: prctl is async-signal-safe; nothing is allocated in the closure.
        unsafe {
            cmd.pre_exec(|| {
                if libc::prctl(
                    libc::PR_SET_PDEATHSIG,
                    libc::SIGKILL as libc::c_ulong,
                    0,
                    0,
                    0,
                ) != 0
                {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        cmd.process_group(0);
        Ok(Self {
            child: cmd.spawn()?,
        })
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Whether it has exited (the status is kept for [`Peer::finish`]).
    pub fn exited(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(Some(_)))
    }

    /// Waits up to `timeout_ns` for the exit; kills it after that. Returns the exit status
    /// (`None` when it had to be killed).
    pub fn finish(mut self, timeout_ns: u64) -> Option<std::process::ExitStatus> {
        let end = clock::now_ns() + timeout_ns;
        loop {
            match self.child.try_wait() {
                Ok(Some(s)) => return Some(s),
                Ok(None) if clock::now_ns() < end => {
                    clock::sleep_until_ns(clock::now_ns() + 5_000_000)
                }
                _ => return None, // Drop kills and reaps
            }
        }
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Clock ticks per second of `/proc/*/stat` times.
pub fn clock_ticks() -> u64 {
    // SAFETY: sysconf has no preconditions.
    let t = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if t > 0 { t as u64 } else { 100 }
}

/// Fields 14 and up of a `stat` line (after the `(comm)`, which may hold spaces).
fn stat_fields(path: &str) -> Result<Vec<String>, ProcError> {
    let text = std::fs::read_to_string(path).map_err(|error| ProcError::Read {
        path: path.to_string(),
        error,
    })?;
    let rest = text
        .rsplit_once(')')
        .map(|(_, r)| r)
        .ok_or_else(|| ProcError::Format {
            path: path.to_string(),
            detail: "no ')' after the command name".into(),
        })?;
    // rest starts at field 3 (state).
    Ok(rest.split_whitespace().map(str::to_string).collect())
}

fn field(fields: &[String], n: usize, path: &str) -> Result<u64, ProcError> {
    fields
        .get(n - 3)
        .and_then(|v| v.parse().ok())
        .ok_or_else(|| ProcError::Format {
            path: path.to_string(),
            detail: format!("field {n} missing or not a number"),
        })
}

/// utime + stime of a process (all its threads) or one thread, in clock ticks.
pub fn cpu_ticks(path: &str) -> Result<u64, ProcError> {
    let f = stat_fields(path)?;
    Ok(field(&f, 14, path)? + field(&f, 15, path)?)
}

/// `/proc/<pid>/stat`.
pub fn process_stat(pid: u32) -> String {
    format!("/proc/{pid}/stat")
}

/// `/proc/self/task/<tid>/stat`.
pub fn thread_stat(tid: i32) -> String {
    format!("/proc/self/task/{tid}/stat")
}

/// The calling thread's id.
pub fn gettid() -> i32 {
    // SAFETY: gettid has no preconditions.
    unsafe { libc::gettid() }
}

/// Scheduling policy name and real-time priority of a process (`SCHED_OTHER 0`,
/// `SCHED_FIFO 50`), from fields 41 and 40 of its `stat`.
pub fn sched_of(pid: u32) -> Result<String, ProcError> {
    sched_at(&process_stat(pid))
}

/// [`sched_of`] for a thread of this process.
pub fn thread_sched(tid: i32) -> Result<String, ProcError> {
    sched_at(&thread_stat(tid))
}

fn sched_at(path: &str) -> Result<String, ProcError> {
    let path = path.to_string();
    let f = stat_fields(&path)?;
    let policy = field(&f, 41, &path)?;
    let prio = field(&f, 40, &path)?;
    let name = match policy as i32 {
        libc::SCHED_OTHER => "SCHED_OTHER",
        libc::SCHED_FIFO => "SCHED_FIFO",
        libc::SCHED_RR => "SCHED_RR",
        libc::SCHED_BATCH => "SCHED_BATCH",
        libc::SCHED_IDLE => "SCHED_IDLE",
        _ => "SCHED_?",
    };
    Ok(format!("{name} {prio}"))
}

/// `Cpus_allowed_list` of a process.
pub fn cpus_of(pid: u32) -> Result<String, ProcError> {
    cpus_at(format!("/proc/{pid}/status"))
}

/// [`cpus_of`] for a thread of this process.
pub fn thread_cpus(tid: i32) -> Result<String, ProcError> {
    cpus_at(format!("/proc/self/task/{tid}/status"))
}

fn cpus_at(path: String) -> Result<String, ProcError> {
    let text = std::fs::read_to_string(&path).map_err(|error| ProcError::Read {
        path: path.clone(),
        error,
    })?;
    text.lines()
        .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
        .map(|v| v.trim().to_string())
        .ok_or(ProcError::Format {
            path,
            detail: "no Cpus_allowed_list line".into(),
        })
}

/// Jiffies of all CPUs from the first line of `/proc/stat`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CpuTimes {
    /// idle + iowait.
    pub idle: u64,
    /// Time the hypervisor ran something else on our virtual CPUs.
    pub steal: u64,
    /// Everything, steal included.
    pub total: u64,
}

impl CpuTimes {
    /// Reads `/proc/stat`.
    pub fn now() -> Result<Self, ProcError> {
        let path = "/proc/stat";
        let text = std::fs::read_to_string(path).map_err(|error| ProcError::Read {
            path: path.into(),
            error,
        })?;
        Self::parse(text.lines().next().unwrap_or("")).ok_or(ProcError::Format {
            path: path.into(),
            detail: "first line is not `cpu user nice system idle iowait irq softirq steal`".into(),
        })
    }

    fn parse(line: &str) -> Option<Self> {
        let mut it = line.split_whitespace();
        if it.next()? != "cpu" {
            return None;
        }
        let v: Vec<u64> = it.take(8).map(|x| x.parse().ok()).collect::<Option<_>>()?;
        if v.len() < 8 {
            return None;
        }
        Some(Self {
            idle: v[3] + v[4],
            steal: v[7],
            total: v.iter().sum(),
        })
    }

    /// (idle %, steal %) of all CPUs between `self` and a later reading.
    pub fn since(&self, earlier: &CpuTimes) -> (f64, f64) {
        let total = self.total.saturating_sub(earlier.total).max(1) as f64;
        (
            self.idle.saturating_sub(earlier.idle) as f64 / total * 100.0,
            self.steal.saturating_sub(earlier.steal) as f64 / total * 100.0,
        )
    }
}

/// The 1-minute load average (runnable + uninterruptible tasks), 0 when unknown.
pub fn load1() -> f64 {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|t| t.split_whitespace().next().and_then(|v| v.parse().ok()))
        .unwrap_or(0.0)
}

/// Number of CPUs online.
pub fn cpus_online() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// One-line description of the machine: CPU model, CPUs, kernel.
pub fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find_map(|l| l.strip_prefix("model name"))
                .map(|v| v.trim_start_matches([' ', '\t', ':']).to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease")
        .map(|s| s.trim().to_string())
        .unwrap_or_default();
    format!(
        "{cpu}, {} CPU(s), Linux {kernel}, {}",
        cpus_online(),
        std::env::consts::ARCH
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prefixes_are_unique_fixed_width_and_valid() {
        let a = unique_prefix();
        let b = unique_prefix();
        assert_ne!(a, b);
        assert_eq!(a.len(), b.len());
        assert!(!b.starts_with(&a));
        exo_shared::bus::config_for(&a).unwrap();
    }

    #[test]
    fn own_cpu_time_and_sched_read() {
        let t = cpu_ticks(&process_stat(std::process::id())).unwrap();
        let _ = t; // any value; the point is that it parses
        cpu_ticks(&thread_stat(gettid())).unwrap();
        let s = sched_of(std::process::id()).unwrap();
        assert!(s.starts_with("SCHED_"), "{s}");
        assert!(!cpus_of(std::process::id()).unwrap().is_empty());
        assert!(thread_sched(gettid()).unwrap().starts_with("SCHED_"));
        assert!(!thread_cpus(gettid()).unwrap().is_empty());
        assert!(matches!(
            cpu_ticks("/proc/self/task/0/stat"),
            Err(ProcError::Read { .. })
        ));
        assert!(clock_ticks() > 0);
    }

    #[test]
    fn machine_cpu_times() {
        let a = CpuTimes::parse("cpu  100 5 50 800 20 0 5 20 0 0").unwrap();
        assert_eq!((a.idle, a.steal, a.total), (820, 20, 1000));
        let b = CpuTimes::parse("cpu  200 5 50 1700 20 0 5 20 0 0").unwrap();
        assert_eq!(b.since(&a), (90.0, 0.0));
        assert_eq!(CpuTimes::parse("cpu0 1 2 3"), None);
        assert_eq!(CpuTimes::parse("cpu 1 2 3"), None);
        CpuTimes::now().unwrap();
    }

    #[test]
    fn stat_with_spaces_in_the_name() {
        let dir = std::env::temp_dir().join(format!("exo-bench-stat-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("stat");
        // pid (comm) state ppid ... utime=field 14, stime=field 15
        let mut line = String::from("42 (a b) c) S");
        for i in 4..=52 {
            line.push_str(&format!(" {i}"));
        }
        std::fs::write(&p, line).unwrap();
        assert_eq!(cpu_ticks(p.to_str().unwrap()).unwrap(), 14 + 15);
        std::fs::write(&p, "42 no paren").unwrap();
        assert!(matches!(
            cpu_ticks(p.to_str().unwrap()),
            Err(ProcError::Format { .. })
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
