//! The supervisor proper: start in order, watch, restart by policy, stop in reverse order.

use std::fmt;
use std::path::PathBuf;
use std::process::ExitStatus;
use std::time::Duration;

use exo_shared::clock;
use exo_shared::shutdown::Shutdown;

use crate::error::SupervisorError;
use crate::nodes::{NodeSweep, clean_dead_nodes};
use crate::pipeline::{Pipeline, ServiceSpec};
use crate::process::{self, Proc, ReadyCheck, SpawnRequest, StopHow};
use crate::restart::{Decision, RestartTracker};
use crate::tuning::{self, Knob, Tuning, TuningFailure};

mod live;
mod standby;
pub use live::ESTOP_CONFIRM_TIMEOUT;
pub(crate) use live::Live;
pub use standby::HANG_FRAMES;

/// Lines of a service's log shown in readiness errors.
const LOG_TAIL_LINES: usize = 20;
/// Slice of a blocking readiness wait (responsiveness to exits and stop requests).
const READY_SLICE: Duration = Duration::from_millis(50);

/// Where a service is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ServiceState {
    /// Spawned, waiting for its readiness line.
    Starting,
    /// Ready (or started without the handshake) and alive.
    Running,
    /// Went down; its policy starts it again when the backoff delay is over.
    Backoff,
    /// Down and left down: exited cleanly (policy does not restart it), or stopped on request.
    Stopped,
    /// Down for good: exited with an error under `never`, or the restart budget was used up.
    Failed,
}

impl ServiceState {
    /// Lower-case name (`starting`, `running`, `backoff`, `stopped`, `failed`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Starting => "starting",
            Self::Running => "running",
            Self::Backoff => "backoff",
            Self::Stopped => "stopped",
            Self::Failed => "failed",
        }
    }

    /// Whether the service is up or about to be (starting, running, backoff).
    pub fn is_active(self) -> bool {
        matches!(self, Self::Starting | Self::Running | Self::Backoff)
    }
}

impl fmt::Display for ServiceState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A snapshot of one service.
#[derive(Debug, Clone, PartialEq)]
pub struct ServiceStatus {
    pub name: String,
    pub state: ServiceState,
    /// The current process, if one exists.
    pub pid: Option<u32>,
    /// Processes started so far (the `#N` of the log headers).
    pub starts: u32,
    /// Restarts made by the restart policy since the supervisor started.
    pub restarts: u32,
    /// Of those, the ones inside the current restart window.
    pub restarts_in_window: u32,
    pub max_restarts: u32,
    pub last_exit: Option<ExitStatus>,
    /// Age of the current process.
    pub uptime: Option<Duration>,
    /// In backoff: time until the next start.
    pub next_start_in: Option<Duration>,
    pub log: PathBuf,
}

impl fmt::Display for ServiceStatus {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} {}", self.name, self.state)?;
        if let Some(pid) = self.pid {
            write!(f, " pid {pid}")?;
        }
        if let Some(d) = self.next_start_in {
            write!(f, " in {:.1} s", d.as_secs_f64())?;
        }
        if self.restarts > 0 {
            write!(f, " ({} restarts)", self.restarts)?;
        }
        if !self.state.is_active()
            && let Some(s) = self.last_exit
        {
            write!(f, " [{s}]")?;
        }
        Ok(())
    }
}

/// Something that happened to a service (returned by [`Supervisor::poll`]).
#[derive(Debug, Clone, PartialEq)]
pub enum SupervisorEvent {
    /// The service wrote its readiness line.
    Ready {
        service: String,
        pid: u32,
        after: Duration,
    },
    /// The process ended (and was reaped).
    Exited {
        service: String,
        pid: u32,
        status: ExitStatus,
        uptime: Duration,
    },
    /// No readiness line within `ready_timeout`: the process was killed.
    ReadyTimeout {
        service: String,
        pid: u32,
        waited: Duration,
    },
    /// A step of a live predictor swap (started, refused, handed over, done, rolled back).
    Swap { service: String, message: String },
    /// The hot standby predictor: started, ready, ended, promoted after the active one ended.
    Standby { service: String, message: String },
    /// The operator's control path: e-stop latched or cleared, a service restarted by request.
    Control { message: String },
    /// The policy will start the service again after `delay`.
    RestartScheduled {
        service: String,
        delay: Duration,
        restarts_in_window: u32,
        max_restarts: u32,
        window: Duration,
    },
    /// A new process replaced the old one.
    Restarted {
        service: String,
        pid: u32,
        restarts: u32,
    },
    /// The restart budget is used up: the service stays down.
    GaveUp {
        service: String,
        restarts_in_window: u32,
        window: Duration,
    },
    /// A restart could not be carried out (e.g. the program vanished).
    RestartFailed { service: String, error: String },
    /// Dead iceoryx2 nodes were removed from the bus.
    NodesCleaned { removed: u32, failed: u32 },
    /// A tuning knob of the pipeline file did not take effect for this start (the kernel
    /// refused it, or the service did not lock its memory); the service runs without it.
    TuningNotApplied {
        service: String,
        pid: u32,
        /// The pipeline-file field (`realtime_priority`, `cpu_affinity`, `lock_memory`).
        knob: &'static str,
        /// What failed, with the errno.
        detail: String,
    },
}

impl SupervisorEvent {
    /// The service concerned (`None` for bus-wide events).
    pub fn service(&self) -> Option<&str> {
        match self {
            Self::Ready { service, .. }
            | Self::Exited { service, .. }
            | Self::ReadyTimeout { service, .. }
            | Self::RestartScheduled { service, .. }
            | Self::Restarted { service, .. }
            | Self::GaveUp { service, .. }
            | Self::RestartFailed { service, .. }
            | Self::TuningNotApplied { service, .. }
            | Self::Swap { service, .. }
            | Self::Standby { service, .. } => Some(service),
            Self::NodesCleaned { .. } | Self::Control { .. } => None,
        }
    }
}

impl fmt::Display for SupervisorEvent {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Ready {
                service,
                pid,
                after,
            } => {
                write!(
                    f,
                    "{service}: ready (pid {pid}) after {:.3} s",
                    after.as_secs_f64()
                )
            }
            Self::Exited {
                service,
                pid,
                status,
                uptime,
            } => write!(
                f,
                "{service}: pid {pid} ended ({status}) after {:.3} s",
                uptime.as_secs_f64()
            ),
            Self::ReadyTimeout {
                service,
                pid,
                waited,
            } => write!(
                f,
                "{service}: pid {pid} not ready after {:.3} s, killed",
                waited.as_secs_f64()
            ),
            Self::RestartScheduled {
                service,
                delay,
                restarts_in_window,
                max_restarts,
                window,
            } => write!(
                f,
                "{service}: restart {restarts_in_window}/{max_restarts} within {} s in {:.3} s",
                window.as_secs(),
                delay.as_secs_f64()
            ),
            Self::Restarted {
                service,
                pid,
                restarts,
            } => write!(f, "{service}: restarted as pid {pid} (restart #{restarts})"),
            Self::GaveUp {
                service,
                restarts_in_window,
                window,
            } => write!(
                f,
                "{service}: gave up after {restarts_in_window} restarts within {} s",
                window.as_secs()
            ),
            Self::RestartFailed { service, error } => {
                write!(f, "{service}: restart failed: {error}")
            }
            Self::TuningNotApplied {
                service,
                pid,
                knob: _,
                detail,
            } => write!(f, "{service}: pid {pid}: {detail}; running without it"),
            Self::Swap { service, message } => write!(f, "{service}: swap: {message}"),
            Self::Standby { service, message } => write!(f, "{service}: standby: {message}"),
            Self::Control { message } => write!(f, "control: {message}"),
            Self::NodesCleaned { removed, failed } => write!(
                f,
                "bus: removed {removed} dead iceoryx2 node(s){}",
                if *failed > 0 {
                    format!(", {failed} could not be cleaned")
                } else {
                    String::new()
                }
            ),
        }
    }
}

/// How one service ended in [`Supervisor::stop`] / [`Supervisor::stop_service`].
#[derive(Debug, Clone, PartialEq)]
pub struct StoppedService {
    pub name: String,
    pub pid: u32,
    pub how: StopHow,
    pub status: ExitStatus,
    /// From the SIGTERM to the reap.
    pub took: Duration,
}

/// The outcome of [`Supervisor::stop`].
#[derive(Debug, Clone, PartialEq)]
pub struct StopReport {
    /// In stop order (reverse start order); only services that had a process.
    pub stopped: Vec<StoppedService>,
    /// Services whose stop failed at the OS level (name, error).
    pub errors: Vec<(String, String)>,
    /// The final dead-node sweep, or why it failed.
    pub nodes: Result<NodeSweep, String>,
}

enum Phase {
    Starting { deadline_ns: u64 },
    Running,
    Backoff { due_ns: u64 },
    Stopped,
    Failed,
}

struct Slot {
    spec: ServiceSpec,
    program: PathBuf,
    log: PathBuf,
    proc: Option<Proc>,
    phase: Phase,
    tracker: RestartTracker,
    starts: u32,
    last_exit: Option<ExitStatus>,
}

/// Runs the services of a [`Pipeline`].
///
/// All methods are meant to be called from one long-lived thread (see the crate docs about
/// `PR_SET_PDEATHSIG`). Dropping a supervisor that was not [`stop`](Self::stop)ped stops its
/// services the same way.
pub struct Supervisor {
    pipeline: Pipeline,
    slots: Vec<Slot>,
    pending: Vec<SupervisorEvent>,
    stopped: bool,
    started_ns: u64,
    /// The control socket, the control state on the bus, swaps.
    live: Option<Live>,
}

fn ns(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

fn since(t0_ns: u64) -> Duration {
    Duration::from_nanos(clock::now_ns().saturating_sub(t0_ns))
}

impl Supervisor {
    /// Starts every service in file order, each after the previous one is ready.
    ///
    /// Fails (after stopping what was started) when a command is not found, a service cannot
    /// be spawned, exits before it is ready or is not ready within `ready_timeout`.
    pub fn start(pipeline: Pipeline) -> Result<Self, SupervisorError> {
        Self::start_with(pipeline, &Shutdown::never())
    }

    /// Like [`start`](Self::start), but gives up with [`SupervisorError::Interrupted`] (after
    /// stopping what was started) as soon as `shutdown` is requested.
    pub fn start_with(pipeline: Pipeline, shutdown: &Shutdown) -> Result<Self, SupervisorError> {
        pipeline.validate()?;
        let mut slots = Vec::with_capacity(pipeline.services.len());
        for spec in &pipeline.services {
            let program = process::resolve_command(spec, &pipeline.base_dir)?;
            tracing::debug!(service = %spec.name, program = %program.display(), "resolved");
            slots.push(Slot {
                tracker: RestartTracker::new(spec),
                log: pipeline.log_path(&spec.name),
                spec: spec.clone(),
                program,
                proc: None,
                phase: Phase::Stopped,
                starts: 0,
                last_exit: None,
            });
        }
        let mut sup = Self {
            pipeline,
            slots,
            pending: Vec::new(),
            stopped: false,
            started_ns: clock::now_ns(),
            live: None,
        };
        // Leftovers of an earlier run that crashed would block our ports.
        sup.pending.extend(sup.sweep_nodes());
        // The control plane before any service: an e-stop must be possible as soon as
        // anything runs.
        sup.live = Some(Live::open(&sup.pipeline)?);
        if sup.pipeline.swap.standby
            && let Some(name) = &sup.pipeline.swap.service
            && let Some(i) = sup.slots.iter().position(|s| &s.spec.name == name)
            && let Some(live) = sup.live.as_mut()
        {
            live.standby = Some(standby::StandbyRun::new(i, &sup.slots[i].spec));
        }
        tracing::info!(
            pipeline = %sup.pipeline.origin,
            prefix = %sup.pipeline.bus_prefix,
            "starting {} service(s)",
            sup.slots.len()
        );
        for i in 0..sup.slots.len() {
            if let Err(e) = sup.start_blocking(i, shutdown) {
                tracing::debug!("start failed, stopping what was started: {e}");
                sup.stop_all();
                return Err(e);
            }
        }
        Ok(sup)
    }

    /// The pipeline being run.
    pub fn pipeline(&self) -> &Pipeline {
        &self.pipeline
    }

    /// Time since [`start`](Self::start).
    pub fn uptime(&self) -> Duration {
        since(self.started_ns)
    }

    /// Reaps exited services, notices readiness and readiness timeouts, and carries out due
    /// restarts. Never blocks (beyond a SIGKILL'ed child's reap); call it every 50–100 ms.
    pub fn poll(&mut self) -> Result<Vec<SupervisorEvent>, SupervisorError> {
        let mut events = std::mem::take(&mut self.pending);
        self.poll_slots(None, &mut events)?;
        self.poll_live(Duration::ZERO, &mut events);
        Ok(events)
    }

    /// Like [`poll`](Self::poll), but first waits up to `timeout` for a control request
    /// (answered at once when one arrives): the loop of a supervisor that has nothing else to
    /// wait on.
    pub fn wait_and_poll(
        &mut self,
        timeout: Duration,
    ) -> Result<Vec<SupervisorEvent>, SupervisorError> {
        let mut events = std::mem::take(&mut self.pending);
        self.poll_live(timeout, &mut events);
        self.poll_slots(None, &mut events)?;
        self.poll_live(Duration::ZERO, &mut events);
        Ok(events)
    }

    /// A snapshot of every service, in start order.
    pub fn status(&self) -> Vec<ServiceStatus> {
        let now = clock::now_ns();
        self.slots
            .iter()
            .map(|s| ServiceStatus {
                name: s.spec.name.clone(),
                state: match s.phase {
                    Phase::Starting { .. } => ServiceState::Starting,
                    Phase::Running => ServiceState::Running,
                    Phase::Backoff { .. } => ServiceState::Backoff,
                    Phase::Stopped => ServiceState::Stopped,
                    Phase::Failed => ServiceState::Failed,
                },
                pid: s.proc.as_ref().map(Proc::pid),
                starts: s.starts,
                restarts: s.tracker.total(),
                restarts_in_window: s.tracker.in_window(now),
                max_restarts: s.spec.max_restarts,
                last_exit: s.last_exit,
                uptime: s
                    .proc
                    .as_ref()
                    .map(|p| Duration::from_nanos(now.saturating_sub(p.started_ns()))),
                next_start_in: match s.phase {
                    Phase::Backoff { due_ns } => {
                        Some(Duration::from_nanos(due_ns.saturating_sub(now)))
                    }
                    _ => None,
                },
                log: s.log.clone(),
            })
            .collect()
    }

    /// The status of one service.
    pub fn service_status(&self, name: &str) -> Option<ServiceStatus> {
        self.status().into_iter().find(|s| s.name == name)
    }

    /// Whether no service is up or about to be (all stopped or failed).
    pub fn all_down(&self) -> bool {
        self.slots
            .iter()
            .all(|s| matches!(s.phase, Phase::Stopped | Phase::Failed))
    }

    fn index(&self, name: &str) -> Result<usize, SupervisorError> {
        self.slots
            .iter()
            .position(|s| s.spec.name == name)
            .ok_or_else(|| SupervisorError::UnknownService {
                name: name.to_string(),
                known: self.slots.iter().map(|s| s.spec.name.clone()).collect(),
            })
    }

    /// Stops service `name` (SIGTERM, grace, SIGKILL) and starts it again, waiting for its
    /// readiness. Works in any state (a failed service gets a fresh restart budget). Does not
    /// count as a policy restart. If the new process does not become ready, the error is
    /// returned and the service's policy takes over.
    pub fn restart_service(&mut self, name: &str) -> Result<(), SupervisorError> {
        let i = self.index(name)?;
        self.stop_slot(i)?;
        self.slots[i].tracker.reset();
        if let Some(e) = self.sweep_nodes() {
            self.pending.push(e);
        }
        match self.start_blocking(i, &Shutdown::never()) {
            Ok(()) => {
                self.standby_due_again(i);
                Ok(())
            }
            Err(e) => {
                if self.slots[i].spec.restart.restarts_after(true) {
                    let mut events = Vec::new();
                    self.schedule(i, clock::now_ns(), &mut events);
                    self.pending.extend(events);
                }
                Err(e)
            }
        }
    }

    /// Stops service `name` (SIGTERM, grace, SIGKILL) and leaves it down (`stopped`). Returns
    /// how it ended, or `None` if it had no process.
    pub fn stop_service(&mut self, name: &str) -> Result<Option<StoppedService>, SupervisorError> {
        let i = self.index(name)?;
        let r = self.stop_slot(i)?;
        if let Some(e) = self.sweep_nodes() {
            self.pending.push(e);
        }
        Ok(r)
    }

    /// Stops every service in reverse start order (SIGTERM, up to `stop_grace`, SIGKILL),
    /// reaps them and cleans the dead iceoryx2 nodes of the bus.
    pub fn stop(mut self) -> Result<StopReport, SupervisorError> {
        Ok(self.stop_all())
    }

    // ---- internals -----------------------------------------------------------------------

    fn stop_all(&mut self) -> StopReport {
        self.stopped = true;
        let mut report = StopReport {
            stopped: Vec::new(),
            errors: Vec::new(),
            nodes: Ok(NodeSweep::default()),
        };
        for i in (0..self.slots.len()).rev() {
            let name = self.slots[i].spec.name.clone();
            match self.stop_slot(i) {
                Ok(Some(s)) => report.stopped.push(s),
                Ok(None) => {}
                Err(e) => {
                    tracing::error!("{e}");
                    report.errors.push((name, e.to_string()));
                }
            }
        }
        if let Some(mut candidate) = self.live.as_mut().and_then(Live::take_candidate) {
            let _ = self.stop_proc(&mut candidate);
        }
        if let Some(mut standby) = self.live.as_mut().and_then(Live::take_standby) {
            let _ = self.stop_proc(&mut standby);
        }
        report.nodes = clean_dead_nodes(&self.pipeline.bus_prefix).map_err(|e| e.to_string());
        // The latch on disk: a clean stop (a panic is not one: the next start is latched).
        if let Some(live) = self.live.as_mut() {
            live.close(!std::thread::panicking());
        }
        // Our own node last (it is alive: the sweep leaves it); dropping it removes it cleanly.
        self.live = None;
        // The bus's node counter segment, if no node is left (observers of the caller keep it).
        if let Ok(removed) = crate::nodes::remove_idle_bus(&self.pipeline.bus_prefix) {
            for p in removed {
                tracing::debug!("removed {}", p.display());
            }
        }
        match &report.nodes {
            Ok(s) if s.removed > 0 || s.failed > 0 => {
                tracing::info!(
                    "removed {} dead iceoryx2 node(s), {} failed",
                    s.removed,
                    s.failed
                )
            }
            Ok(_) => {}
            Err(e) => tracing::warn!("{e}"),
        }
        tracing::info!("all services stopped");
        report
    }

    /// Stops slot `i`'s process if it has one; the slot ends `Stopped`.
    fn stop_slot(&mut self, i: usize) -> Result<Option<StoppedService>, SupervisorError> {
        self.stop_standby_of(i);
        let slot = &mut self.slots[i];
        slot.phase = Phase::Stopped;
        let Some(mut proc) = slot.proc.take() else {
            return Ok(None);
        };
        let pid = proc.pid();
        tracing::info!(service = %slot.spec.name, pid, "stopping");
        let t0 = clock::now_ns();
        let stopped = self.stop_proc(&mut proc);
        let slot = &mut self.slots[i];
        let (status, how) = match stopped {
            Ok(r) => r,
            Err(error) => {
                // Put it back so a later stop or the drop tries again.
                slot.proc = Some(proc);
                return Err(SupervisorError::Os {
                    service: slot.spec.name.clone(),
                    op: "stopping",
                    error,
                });
            }
        };
        let took = since(t0);
        slot.last_exit = Some(status);
        let how_s = match how {
            StopHow::AlreadyExited => "had already exited",
            StopHow::Terminated => "stopped by SIGTERM",
            StopHow::Killed => "killed by SIGKILL after the grace time",
        };
        process::log_line(
            &slot.log,
            &format!(
                "=== stop #{} pid {pid}: {how_s} ({status}) after {:.3} s ===",
                proc.start_no(),
                took.as_secs_f64()
            ),
        );
        match how {
            StopHow::Killed => tracing::warn!(service = %slot.spec.name, pid, "{how_s}"),
            _ => tracing::info!(service = %slot.spec.name, pid, "{how_s} ({status})"),
        }
        Ok(Some(StoppedService {
            name: slot.spec.name.clone(),
            pid,
            how,
            status,
            took,
        }))
    }

    /// Stops `proc` (SIGTERM, `stop_grace`, SIGKILL), answering e-stops meanwhile.
    fn stop_proc(&mut self, proc: &mut Proc) -> std::io::Result<(ExitStatus, StopHow)> {
        let grace = self.pipeline.stop_grace;
        proc.stop_with(grace, || self.tick())
    }

    /// Sweeps dead nodes off the bus; failures are only logged. An event if something was
    /// found.
    fn sweep_nodes(&self) -> Option<SupervisorEvent> {
        match clean_dead_nodes(&self.pipeline.bus_prefix) {
            Ok(s) if s.removed > 0 || s.failed > 0 => Some(SupervisorEvent::NodesCleaned {
                removed: s.removed,
                failed: s.failed,
            }),
            Ok(_) => None,
            Err(e) => {
                tracing::warn!("dead-node cleanup: {e}");
                None
            }
        }
    }

    /// Spawns slot `i`; it ends `Starting` (handshake) or `Running`. Knobs the kernel refused
    /// are logged and added to `events`.
    fn spawn_slot(
        &mut self,
        i: usize,
        events: &mut Vec<SupervisorEvent>,
    ) -> Result<u32, SupervisorError> {
        let prefix = &self.pipeline.bus_prefix;
        let timeout = self.pipeline.ready_timeout;
        let waker = self.waker();
        let slot = &mut self.slots[i];
        let proc = process::spawn(&SpawnRequest {
            spec: &slot.spec,
            program: &slot.program,
            bus_prefix: prefix,
            log_path: &slot.log,
            start_no: slot.starts + 1,
        })?;
        slot.starts += 1;
        let pid = proc.pid();
        slot.phase = if proc.awaiting_ready() {
            Phase::Starting {
                deadline_ns: proc.started_ns().saturating_add(ns(timeout)),
            }
        } else {
            Phase::Running
        };
        tracing::info!(service = %slot.spec.name, pid, start = slot.starts, "spawned {}", slot.program.display());
        if !slot.spec.tuning.is_default() {
            tracing::debug!(service = %slot.spec.name, pid, "tuning: {}", slot.spec.tuning.describe());
        }
        for f in proc.tuning_failures() {
            let detail = tuning_detail(&slot.spec.tuning, f);
            tracing::warn!(service = %slot.spec.name, pid, "{detail}; started without it");
            process::log_line(
                &slot.log,
                &format!("=== tuning #{} pid {pid}: {detail} ===", slot.starts),
            );
            events.push(SupervisorEvent::TuningNotApplied {
                service: slot.spec.name.clone(),
                pid,
                knob: f.knob.field(),
                detail,
            });
        }
        if let (Some(fd), Some(waker)) = (proc.ready_fd(), waker)
            && let Err(e) = crate::childwatch::watch_ready(fd, timeout, waker)
        {
            tracing::warn!(service = %slot.spec.name, pid, "cannot watch the readiness pipe ({e}): its ready line is read at the next poll");
        }
        slot.proc = Some(proc);
        // A (re)started actuator waits in its safe state for a control state newer than its
        // start: one now, and one when it is ready (`republish_control`).
        self.republish_control("spawned");
        Ok(pid)
    }

    /// Spawns slot `i` and waits until it is ready, keeping the other services watched.
    /// On failure the slot is left `Failed` without a process.
    fn start_blocking(&mut self, i: usize, shutdown: &Shutdown) -> Result<(), SupervisorError> {
        let mut spawned = Vec::new();
        let r = self.spawn_slot(i, &mut spawned);
        self.pending.extend(spawned);
        let pid = match r {
            Ok(pid) => pid,
            Err(e) => {
                self.slots[i].phase = Phase::Failed;
                return Err(e);
            }
        };
        let timeout = self.pipeline.ready_timeout;
        loop {
            // An e-stop never waits for a service to become ready.
            self.tick();
            let mut events = Vec::new();
            self.poll_slots(Some(i), &mut events)?;
            self.pending.extend(events);

            let slot = &mut self.slots[i];
            let name = slot.spec.name.clone();
            // Started without the handshake: nothing to wait for.
            let (Phase::Starting { deadline_ns }, Some(proc)) = (&slot.phase, slot.proc.as_mut())
            else {
                return Ok(());
            };
            let deadline_ns = *deadline_ns;
            if shutdown.requested() {
                return Err(SupervisorError::Interrupted { service: name });
            }
            let waiting = proc.awaiting_ready();
            let check = proc
                .check_ready(READY_SLICE)
                .map_err(|error| SupervisorError::Os {
                    service: name.clone(),
                    op: "reading the readiness pipe",
                    error,
                })?;
            if let ReadyCheck::Ready { reported_pid } = check {
                let after = since(proc.started_ns());
                if reported_pid.is_some_and(|p| p != pid) {
                    tracing::debug!(service = %name, pid, ?reported_pid, "ready line names another pid");
                }
                tracing::info!(service = %name, pid, "ready after {:.3} s", after.as_secs_f64());
                slot.phase = Phase::Running;
                self.pending.push(SupervisorEvent::Ready {
                    service: name,
                    pid,
                    after,
                });
                self.pending
                    .extend(check_locked(&self.slots[i].spec, &self.slots[i].log, pid));
                self.republish_control("ready");
                return Ok(());
            }
            if !waiting {
                // Pipe closed without a ready line: keep watching for the exit or the timeout.
                clock::sleep_until_ns(clock::now_ns() + ns(READY_SLICE));
            }
            let reaped = proc.try_reap().map_err(|error| SupervisorError::Os {
                service: name.clone(),
                op: "waiting for the process",
                error,
            })?;
            if let Some(status) = reaped {
                let uptime = since(proc.started_ns());
                let start_no = proc.start_no();
                slot.proc = None;
                slot.phase = Phase::Failed;
                slot.last_exit = Some(status);
                process::log_line(
                    &slot.log,
                    &format!(
                        "=== exit #{start_no} pid {pid}: {status} before ready after {:.3} s ===",
                        uptime.as_secs_f64()
                    ),
                );
                return Err(SupervisorError::ExitedBeforeReady {
                    service: name,
                    pid,
                    status,
                    log_tail: process::log_tail(&slot.log, LOG_TAIL_LINES),
                    log: slot.log.clone(),
                });
            }
            if clock::now_ns() >= deadline_ns {
                let status = proc.kill().ok();
                let start_no = proc.start_no();
                slot.proc = None;
                slot.phase = Phase::Failed;
                slot.last_exit = status;
                process::log_line(
                    &slot.log,
                    &format!(
                        "=== ready timeout #{start_no} pid {pid}: not ready within {} ms, killed ===",
                        timeout.as_millis()
                    ),
                );
                return Err(SupervisorError::ReadyTimeout {
                    service: name,
                    pid,
                    waited: timeout,
                    log_tail: process::log_tail(&slot.log, LOG_TAIL_LINES),
                    log: slot.log.clone(),
                });
            }
        }
    }

    /// One non-blocking pass over every slot except `skip`.
    fn poll_slots(
        &mut self,
        skip: Option<usize>,
        events: &mut Vec<SupervisorEvent>,
    ) -> Result<(), SupervisorError> {
        let mut swept = false;
        let mut ready_seen = false;
        for i in 0..self.slots.len() {
            if Some(i) == skip {
                continue;
            }
            let now = clock::now_ns();
            let slot = &mut self.slots[i];
            let name = &slot.spec.name;
            if let Some(proc) = slot.proc.as_mut() {
                let pid = proc.pid();
                let os = |op| {
                    move |error| SupervisorError::Os {
                        service: name.clone(),
                        op,
                        error,
                    }
                };
                if matches!(slot.phase, Phase::Starting { .. })
                    && let ReadyCheck::Ready { .. } = proc
                        .check_ready(Duration::ZERO)
                        .map_err(os("reading the readiness pipe"))?
                {
                    let after = since(proc.started_ns());
                    tracing::info!(service = %name, pid, "ready after {:.3} s", after.as_secs_f64());
                    slot.phase = Phase::Running;
                    events.push(SupervisorEvent::Ready {
                        service: name.clone(),
                        pid,
                        after,
                    });
                    events.extend(check_locked(&slot.spec, &slot.log, pid));
                    ready_seen = true;
                }
                if let Some(status) = proc.try_reap().map_err(os("waiting for the process"))? {
                    self.on_exit(i, status, events);
                    // An immediate restart (after a stable run) starts in this pass.
                } else {
                    if let Phase::Starting { deadline_ns } = slot.phase
                        && now >= deadline_ns
                    {
                        let waited = since(proc.started_ns());
                        let status = proc.kill().map_err(os("killing the process"))?;
                        tracing::error!(
                            service = %name,
                            pid,
                            "not ready within {} ms, killed.\n{}",
                            self.pipeline.ready_timeout.as_millis(),
                            process::log_tail(&slot.log, LOG_TAIL_LINES)
                        );
                        events.push(SupervisorEvent::ReadyTimeout {
                            service: name.clone(),
                            pid,
                            waited,
                        });
                        self.on_exit(i, status, events);
                    }
                    continue;
                }
            }
            let now = clock::now_ns();
            if let Phase::Backoff { due_ns } = self.slots[i].phase
                && now >= due_ns
            {
                if !swept {
                    // The crashed process is reaped: its node is dead now, clean it before the
                    // replacement asks for the same ports.
                    swept = true;
                    events.extend(self.sweep_nodes());
                }
                let restarts = self.slots[i].tracker.total();
                match self.spawn_slot(i, events) {
                    Ok(pid) => events.push(SupervisorEvent::Restarted {
                        service: self.slots[i].spec.name.clone(),
                        pid,
                        restarts,
                    }),
                    Err(e) => {
                        tracing::error!("{e}");
                        events.push(SupervisorEvent::RestartFailed {
                            service: self.slots[i].spec.name.clone(),
                            error: e.to_string(),
                        });
                        self.schedule(i, now, events);
                    }
                }
            }
        }
        if ready_seen {
            self.republish_control("ready");
        }
        Ok(())
    }

    /// Slot `i`'s process ended with `status` (already reaped): log it and apply the policy.
    fn on_exit(&mut self, i: usize, status: ExitStatus, events: &mut Vec<SupervisorEvent>) {
        let now = clock::now_ns();
        let slot = &mut self.slots[i];
        let Some(proc) = slot.proc.take() else {
            return;
        };
        let pid = proc.pid();
        let uptime = Duration::from_nanos(now.saturating_sub(proc.started_ns()));
        slot.last_exit = Some(status);
        let failed = !status.success();
        process::log_line(
            &slot.log,
            &format!(
                "=== exit #{} pid {pid}: {status} after {:.3} s ===",
                proc.start_no(),
                uptime.as_secs_f64()
            ),
        );
        if failed {
            tracing::warn!(service = %slot.spec.name, pid, "ended ({status}) after {:.3} s", uptime.as_secs_f64());
        } else {
            tracing::info!(service = %slot.spec.name, pid, "ended ({status}) after {:.3} s", uptime.as_secs_f64());
        }
        events.push(SupervisorEvent::Exited {
            service: slot.spec.name.clone(),
            pid,
            status,
            uptime,
        });
        if slot.spec.restart.restarts_after(failed) {
            // A warm hot standby takes the service over at once (no restart).
            if self.promote_standby(i, pid, events) {
                return;
            }
            self.schedule_after(i, now, Some(uptime), events);
        } else {
            slot.phase = if failed {
                Phase::Failed
            } else {
                Phase::Stopped
            };
            tracing::info!(service = %slot.spec.name, "left down (restart = {:?})", slot.spec.restart);
        }
    }

    /// Slot `i` is down and its policy wants it back: back off or give up.
    fn schedule(&mut self, i: usize, now: u64, events: &mut Vec<SupervisorEvent>) {
        self.schedule_after(i, now, None, events);
    }

    /// [`schedule`](Self::schedule) for a process that ran for `uptime`: after a stable run the
    /// restart is immediate ([`crate::restart::STABLE_UPTIME`]).
    fn schedule_after(
        &mut self,
        i: usize,
        now: u64,
        uptime: Option<Duration>,
        events: &mut Vec<SupervisorEvent>,
    ) {
        let slot = &mut self.slots[i];
        let window = slot.spec.restart_window;
        let decision = match uptime {
            Some(u) => slot.tracker.on_down_after(now, u),
            None => slot.tracker.on_down(now),
        };
        match decision {
            Decision::Restart { delay, in_window } => {
                slot.phase = Phase::Backoff {
                    due_ns: now.saturating_add(ns(delay)),
                };
                tracing::info!(
                    service = %slot.spec.name,
                    "restart {in_window}/{} in {:.3} s",
                    slot.spec.max_restarts,
                    delay.as_secs_f64()
                );
                events.push(SupervisorEvent::RestartScheduled {
                    service: slot.spec.name.clone(),
                    delay,
                    restarts_in_window: in_window,
                    max_restarts: slot.spec.max_restarts,
                    window,
                });
            }
            Decision::GiveUp { in_window } => {
                slot.phase = Phase::Failed;
                tracing::error!(
                    service = %slot.spec.name,
                    "giving up: {in_window} restarts within {} s (max_restarts = {}). Last lines of {}:\n{}",
                    window.as_secs(),
                    slot.spec.max_restarts,
                    slot.log.display(),
                    process::log_tail(&slot.log, LOG_TAIL_LINES)
                );
                events.push(SupervisorEvent::GaveUp {
                    service: slot.spec.name.clone(),
                    restarts_in_window: in_window,
                    window,
                });
            }
        }
    }
}

/// The message of a refused knob, with its value.
fn tuning_detail(t: &Tuning, f: &TuningFailure) -> String {
    let value = match f.knob {
        Knob::RealtimePriority => t.realtime_priority.map_or("?".into(), |p| p.to_string()),
        Knob::CpuAffinity => format!("{:?}", t.cpu_affinity),
        Knob::LockMemory => t.lock_memory.to_string(),
    };
    format!(
        "{} = {value} not applied: {} failed with {} ({})",
        f.knob.field(),
        f.knob.call(),
        tuning::errno_name(f.errno),
        std::io::Error::from_raw_os_error(f.errno)
    )
}

/// With `lock_memory`, once the service is ready: a warning when it locked nothing (memory
/// locks do not survive exec, so only the service itself can lock its memory).
fn check_locked(spec: &ServiceSpec, log: &std::path::Path, pid: u32) -> Option<SupervisorEvent> {
    if !spec.tuning.lock_memory || tuning::locked_kb(pid) != Some(0) {
        return None;
    }
    let detail = format!(
        "lock_memory = true not in effect: VmLck is 0 kB after the readiness line. Memory locks \
         do not survive execve(2), so the service itself must call mlockall(MCL_CURRENT | \
         MCL_FUTURE) when {}=1 (RLIMIT_MEMLOCK was lifted for it)",
        tuning::LOCK_MEMORY_ENV
    );
    tracing::warn!(service = %spec.name, pid, "{detail}");
    process::log_line(log, &format!("=== tuning pid {pid}: {detail} ==="));
    Some(SupervisorEvent::TuningNotApplied {
        service: spec.name.clone(),
        pid,
        knob: Knob::LockMemory.field(),
        detail,
    })
}

impl fmt::Debug for Supervisor {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Supervisor")
            .field("pipeline", &self.pipeline.origin)
            .field("bus_prefix", &self.pipeline.bus_prefix)
            .field("services", &self.status())
            .field("stopped", &self.stopped)
            .finish()
    }
}

impl Drop for Supervisor {
    fn drop(&mut self) {
        let candidate = self
            .live
            .as_ref()
            .is_some_and(|l| l.has_candidate() || l.has_standby());
        if !self.stopped && (candidate || self.slots.iter().any(|s| s.proc.is_some())) {
            tracing::warn!("supervisor dropped without stop(): stopping its services");
            self.stop_all();
        }
    }
}
