//! The one service runner every stage's `main` uses.
//!
//! A stage's logic lives in its library as a *step* (copper-rs shape): `new(config)`, then
//! `process(clock, input, output)` / `poll(now)` and `next_deadline()`, driven by a test or an
//! offline tool exactly as by the live process. The live process only opens its ports and hands
//! the step to this module:
//!
//! ```text
//!  main() ─► runner::main(|| {                  logging, umask, exit code, error report
//!              let svc = Service::start("x")?;   SIGINT/SIGTERM (signal-hook), wait mode
//!              let bus = svc.join()?;            the iceoryx2 node of the prefix
//!              ... open ports, build the step ...
//!              svc.ready(..);                    EXO_READY_FD, mlockall if asked
//!              svc.run(&listener, &mut stage)    wake on an event or the step's deadline
//!            })
//! ```
//!
//! [`run_loop`] is the wait/deadline loop: it sleeps on the stage's listener until a publisher
//! notifies, the stage's [`Stage::next_deadline_ns`] passes, or at most
//! [`LoopConfig::max_sleep_ns`]; then it calls [`Stage::wake`] with the time. It never spins,
//! unless the service runs in spin mode ([`WaitMode::Spin`], `wait = "spin"` in the pipeline
//! file, passed as [`WAIT_ENV`]): then it never sleeps and calls the stage back to back, for a
//! core of its own (the supervisor pins it and gives it `SCHED_FIFO` when the pipeline says so).
//! A stop request (signal, [`Shutdown::request`]) ends the loop within one sleep.

use std::fmt::Display;
use std::process::ExitCode;
use std::time::Duration;

use crate::bus::{Bus, BusError};
use crate::shutdown::Shutdown;
use crate::{clock, logging, ready};

/// Environment variable with the wait mode of a service (`event`, the default, or `spin`),
/// set by the supervisor from the pipeline file's `wait` field.
pub const WAIT_ENV: &str = "EXO_WAIT";

/// A source of CLOCK_MONOTONIC nanoseconds: the host clock live, a hand-moved one in tests.
pub trait Clock {
    /// Now, ns.
    fn now_ns(&self) -> u64;
}

/// The host's CLOCK_MONOTONIC ([`crate::clock::now_ns`]).
#[derive(Debug, Default, Clone, Copy)]
pub struct Monotonic;

impl Clock for Monotonic {
    fn now_ns(&self) -> u64 {
        clock::now_ns()
    }
}

/// A clock that moves only when told (tests, offline runs).
#[derive(Debug, Default)]
pub struct ManualClock(core::cell::Cell<u64>);

impl ManualClock {
    /// A clock that reads `t_ns`.
    pub fn new(t_ns: u64) -> Self {
        Self(core::cell::Cell::new(t_ns))
    }
    /// Sets the time.
    pub fn set(&self, t_ns: u64) {
        self.0.set(t_ns)
    }
    /// Moves the time forward by `dt_ns`.
    pub fn advance(&self, dt_ns: u64) {
        self.0.set(self.0.get() + dt_ns)
    }
}

impl Clock for ManualClock {
    fn now_ns(&self) -> u64 {
        self.0.get()
    }
}

/// How a service waits for work.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum WaitMode {
    /// Sleep on the listener until an event or a deadline (the default).
    #[default]
    Event,
    /// Never sleep: poll the stage back to back (a core of its own).
    Spin,
}

/// A [`WAIT_ENV`] value that is neither `event` nor `spin`.
#[derive(Debug, thiserror::Error)]
#[error("{WAIT_ENV}={value:?}: expected \"event\" or \"spin\"")]
pub struct WaitModeError {
    pub value: String,
}

impl WaitMode {
    /// Parses `event` / `spin`.
    pub fn parse(value: &str) -> Result<Self, WaitModeError> {
        match value {
            "event" => Ok(WaitMode::Event),
            "spin" => Ok(WaitMode::Spin),
            _ => Err(WaitModeError {
                value: value.to_string(),
            }),
        }
    }

    /// The mode [`WAIT_ENV`] asks for (unset or empty: [`WaitMode::Event`]).
    pub fn from_env() -> Result<Self, WaitModeError> {
        match std::env::var(WAIT_ENV) {
            Ok(v) if !v.is_empty() => Self::parse(&v),
            _ => Ok(WaitMode::Event),
        }
    }

    /// The name used in the pipeline file.
    pub fn name(self) -> &'static str {
        match self {
            WaitMode::Event => "event",
            WaitMode::Spin => "spin",
        }
    }
}

/// A stage as the loop drives it: the live glue around a library step (its ports and the step).
pub trait Stage {
    /// What ends the loop.
    type Error;

    /// Sleeps until an input's publisher notifies or `timeout` passes (a signal may end it
    /// early); returns at once when a notification is pending. Live: the input's listener
    /// ([`crate::bus::Sub::wait`]). Not called in spin mode.
    fn wait(&self, timeout: Duration) -> Result<(), BusError>;

    /// Does the work that is due at `now_ns`: drain the inputs into the step, publish what it
    /// produced. Called after every wake-up (event, deadline or the longest sleep). Must not
    /// block.
    fn wake(&mut self, now_ns: u64) -> Result<(), Self::Error>;

    /// The next instant the step needs to run without an event (a frame's deadline), if any.
    fn next_deadline_ns(&self) -> Option<u64> {
        None
    }
}

/// Settings of [`run_loop`].
#[derive(Debug, Clone, Copy)]
pub struct LoopConfig {
    pub mode: WaitMode,
    /// The longest sleep without an event: the loop sees a stop request within this.
    pub max_sleep_ns: u64,
    /// The shortest sleep for a deadline (a deadline that has passed but produced nothing yet
    /// must not make the loop spin).
    pub min_sleep_ns: u64,
}

impl Default for LoopConfig {
    fn default() -> Self {
        Self {
            mode: WaitMode::Event,
            max_sleep_ns: 100_000_000,
            min_sleep_ns: 1_000_000,
        }
    }
}

/// An error of the loop: the stage's or the wait's.
#[derive(Debug, thiserror::Error)]
pub enum LoopError<E> {
    #[error(transparent)]
    Stage(E),
    #[error("waiting for input: {0}")]
    Wait(#[source] BusError),
}

/// Counters of a finished loop.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct LoopStats {
    /// Calls of [`Stage::wake`].
    pub wakes: u64,
}

/// How long to sleep at `now_ns` before the stage's `deadline`.
pub fn sleep_for(cfg: &LoopConfig, now_ns: u64, deadline: Option<u64>) -> Duration {
    let ns = deadline
        .map(|d| {
            d.saturating_sub(now_ns)
                .clamp(cfg.min_sleep_ns, cfg.max_sleep_ns.max(cfg.min_sleep_ns))
        })
        .unwrap_or(cfg.max_sleep_ns);
    Duration::from_nanos(ns)
}

/// The wait/deadline loop: until `shutdown` is requested, sleep on [`Stage::wait`] (event mode) for at
/// most the time to the stage's next deadline, then [`Stage::wake`] it with `clock`'s time. In
/// spin mode the stage is woken back to back, without sleeping.
pub fn run_loop<S: Stage>(
    cfg: &LoopConfig,
    clock: &impl Clock,
    shutdown: &Shutdown,
    stage: &mut S,
) -> Result<LoopStats, LoopError<S::Error>> {
    let mut stats = LoopStats::default();
    while !shutdown.requested() {
        if cfg.mode == WaitMode::Event {
            let timeout = sleep_for(cfg, clock.now_ns(), stage.next_deadline_ns());
            stage.wait(timeout).map_err(LoopError::Wait)?;
        } else {
            core::hint::spin_loop();
        }
        stage.wake(clock.now_ns()).map_err(LoopError::Stage)?;
        stats.wakes += 1;
    }
    Ok(stats)
}

/// The body of every service's `main`: sets up logging (and the umask), runs `body`, and turns
/// its result into the exit code, logging an error with its whole chain of causes.
pub fn main<E: Display>(body: impl FnOnce() -> Result<(), E>) -> ExitCode {
    logging::init();
    match body() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Starting a service failed.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    #[error("installing signal handlers: {0}")]
    Signals(#[source] std::io::Error),
    #[error(transparent)]
    WaitMode(#[from] WaitModeError),
}

/// One running service: its name, stop flag and wait mode.
pub struct Service {
    name: &'static str,
    shutdown: Shutdown,
    mode: WaitMode,
}

impl Service {
    /// Installs the SIGINT/SIGTERM handlers and reads the wait mode ([`WAIT_ENV`]). Call first
    /// in the body of [`main`], before loading anything slow, so a stop is never lost.
    pub fn start(name: &'static str) -> Result<Self, StartError> {
        let shutdown = Shutdown::install().map_err(StartError::Signals)?;
        let mut mode = WaitMode::from_env()?;
        if mode == WaitMode::Spin {
            mode = spin_or_fall_back(name);
        }
        Ok(Self {
            name,
            shutdown,
            mode,
        })
    }

    /// A service driven by hand (tests): no signal handlers, event mode.
    pub fn detached(name: &'static str, shutdown: Shutdown) -> Self {
        Self {
            name,
            shutdown,
            mode: WaitMode::Event,
        }
    }

    /// Joins the bus of the environment's prefix as a node named after the service.
    pub fn join(&self) -> Result<Bus, BusError> {
        Bus::open(self.name)
    }

    /// The service's name (its node name).
    pub fn name(&self) -> &'static str {
        self.name
    }

    /// The stop flag (set by SIGINT/SIGTERM).
    pub fn shutdown(&self) -> &Shutdown {
        &self.shutdown
    }

    /// The wait mode.
    pub fn mode(&self) -> WaitMode {
        self.mode
    }

    /// Tells the supervisor the ports exist (and locks memory when asked). Call once the
    /// ports are open, before [`Service::run`].
    pub fn ready(&self) {
        ready::notify_ready();
        if self.mode == WaitMode::Spin {
            tracing::info!(service = self.name, "spin mode: polling without sleeping");
        }
    }

    /// Runs the wait/deadline loop ([`run_loop`]) on the host clock with the default sleeps.
    pub fn run<S: Stage>(&self, stage: &mut S) -> Result<LoopStats, LoopError<S::Error>> {
        self.run_with(LoopConfig::default(), stage)
    }

    /// [`Service::run`] with the stage's own sleeps (`cfg.mode` is the service's): a stage
    /// whose deadlines need sub-millisecond precision sleeps the last stretch itself, with
    /// `min_sleep_ns` 0.
    pub fn run_with<S: Stage>(
        &self,
        cfg: LoopConfig,
        stage: &mut S,
    ) -> Result<LoopStats, LoopError<S::Error>> {
        let cfg = LoopConfig {
            mode: self.mode,
            ..cfg
        };
        run_loop(&cfg, &Monotonic, &self.shutdown, stage)
    }
}

/// CPUs this thread may run on, and whether it runs under `SCHED_FIFO`.
pub fn cpus_and_fifo() -> (usize, bool) {
    // SAFETY: a zeroed cpu_set_t is a valid empty set; the size passed is its own.
    let mut set: libc::cpu_set_t = unsafe { core::mem::zeroed() };
    // SAFETY: pid 0 is this thread; `set` is valid and writable for its size.
    let rc =
        unsafe { libc::sched_getaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &mut set) };
    let cpus = if rc == 0 {
        // SAFETY: `set` was filled in by the kernel.
        unsafe { libc::CPU_COUNT(&set) as usize }
    } else {
        0
    };
    // SAFETY: takes a pid only.
    let fifo = unsafe { libc::sched_getscheduler(0) } == libc::SCHED_FIFO;
    (cpus, fifo)
}

/// Spin mode only on a core of its own: pinned to one CPU (`cpu_affinity = [N]`). Otherwise
/// a busy loop takes a CPU from the other stages, so the service waits on events instead, with
/// a warning. Without `SCHED_FIFO` it spins but may be preempted (warned).
fn spin_or_fall_back(name: &str) -> WaitMode {
    let (cpus, fifo) = cpus_and_fifo();
    if cpus != 1 {
        tracing::warn!(
            service = name,
            cpus,
            "{WAIT_ENV}=spin but the service may run on {cpus} CPUs: spinning would take a CPU \
             from the other stages; waiting on events instead (pin it: cpu_affinity = [N])"
        );
        return WaitMode::Event;
    }
    if !fifo {
        tracing::warn!(
            service = name,
            "spin mode without SCHED_FIFO (realtime_priority): the loop can be preempted"
        );
    }
    WaitMode::Spin
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cell::RefCell;

    /// A stage with a deadline every 10 ms, stopping after a number of wakes. Its wait stands
    /// in for a listener: it records each timeout and moves the clock as a sleep would, to the
    /// timeout or to the next scripted event, whichever comes first.
    struct Ticker<'s> {
        next: u64,
        wakes: Vec<u64>,
        stop_after: usize,
        shutdown: &'s Shutdown,
        fail_at: Option<usize>,
        clock: &'s ManualClock,
        events: RefCell<Vec<u64>>,
        timeouts: RefCell<Vec<u64>>,
    }

    impl Stage for Ticker<'_> {
        type Error = String;
        fn wait(&self, timeout: Duration) -> Result<(), BusError> {
            let now = self.clock.now_ns();
            self.timeouts.borrow_mut().push(timeout.as_nanos() as u64);
            let until = now + timeout.as_nanos() as u64;
            let mut ev = self.events.borrow_mut();
            match ev.first().copied() {
                Some(t) if t <= until => {
                    ev.remove(0);
                    self.clock.set(t.max(now));
                }
                _ => self.clock.set(until),
            }
            Ok(())
        }
        fn wake(&mut self, now: u64) -> Result<(), String> {
            self.wakes.push(now);
            if self.fail_at == Some(self.wakes.len()) {
                return Err(format!("failed at {now}"));
            }
            while self.next <= now {
                self.next += 10_000_000;
            }
            if self.wakes.len() >= self.stop_after {
                self.shutdown.request();
            }
            Ok(())
        }
        fn next_deadline_ns(&self) -> Option<u64> {
            Some(self.next)
        }
    }

    fn ticker<'s>(
        clock: &'s ManualClock,
        shutdown: &'s Shutdown,
        stop_after: usize,
        events: Vec<u64>,
    ) -> Ticker<'s> {
        Ticker {
            next: 10_000_000,
            wakes: Vec::new(),
            stop_after,
            shutdown,
            fail_at: None,
            clock,
            events: RefCell::new(events),
            timeouts: RefCell::new(Vec::new()),
        }
    }

    #[test]
    fn the_loop_wakes_on_the_stages_deadline_without_events() {
        let clock = ManualClock::new(0);
        let shutdown = Shutdown::never();
        let mut s = ticker(&clock, &shutdown, 3, vec![]);
        let stats = run_loop(&LoopConfig::default(), &clock, &shutdown, &mut s).unwrap();
        assert_eq!(stats.wakes, 3);
        assert_eq!(s.wakes, vec![10_000_000, 20_000_000, 30_000_000]);
        assert_eq!(*s.timeouts.borrow(), vec![10_000_000; 3]);
    }

    #[test]
    fn the_loop_wakes_on_an_event_before_the_deadline() {
        let clock = ManualClock::new(0);
        let shutdown = Shutdown::never();
        let mut s = ticker(&clock, &shutdown, 2, vec![3_000_000]);
        run_loop(&LoopConfig::default(), &clock, &shutdown, &mut s).unwrap();
        // The event at 3 ms, then the deadline at 10 ms (7 ms later).
        assert_eq!(s.wakes, vec![3_000_000, 10_000_000]);
        assert_eq!(*s.timeouts.borrow(), vec![10_000_000, 7_000_000]);
    }

    #[test]
    fn a_passed_deadline_sleeps_the_minimum_instead_of_spinning() {
        let cfg = LoopConfig::default();
        assert_eq!(
            sleep_for(&cfg, 50, Some(10)),
            Duration::from_nanos(1_000_000)
        );
        assert_eq!(sleep_for(&cfg, 0, None), Duration::from_millis(100));
        assert_eq!(
            sleep_for(&cfg, 0, Some(u64::MAX)),
            Duration::from_millis(100)
        );
    }

    #[test]
    fn a_stop_request_ends_the_loop_before_the_next_wake() {
        let clock = ManualClock::new(0);
        let shutdown = Shutdown::never();
        shutdown.request();
        let mut s = ticker(&clock, &shutdown, 100, vec![]);
        let stats = run_loop(&LoopConfig::default(), &clock, &shutdown, &mut s).unwrap();
        assert_eq!(stats.wakes, 0);
        assert!(s.timeouts.borrow().is_empty());
    }

    #[test]
    fn a_stage_error_ends_the_loop_with_it() {
        let clock = ManualClock::new(0);
        let shutdown = Shutdown::never();
        let mut s = ticker(&clock, &shutdown, 100, vec![]);
        s.fail_at = Some(2);
        let e = run_loop(&LoopConfig::default(), &clock, &shutdown, &mut s).unwrap_err();
        assert!(matches!(e, LoopError::Stage(ref m) if m == "failed at 20000000"));
    }

    #[test]
    fn spin_mode_never_waits() {
        let clock = ManualClock::new(0);
        let shutdown = Shutdown::never();
        let mut s = ticker(&clock, &shutdown, 50, vec![]);
        let cfg = LoopConfig {
            mode: WaitMode::Spin,
            ..LoopConfig::default()
        };
        let stats = run_loop(&cfg, &clock, &shutdown, &mut s).unwrap();
        assert_eq!(stats.wakes, 50);
        assert!(s.timeouts.borrow().is_empty());
    }

    #[test]
    fn wait_modes_parse_and_refuse_others() {
        assert_eq!(WaitMode::parse("spin").unwrap(), WaitMode::Spin);
        assert_eq!(WaitMode::parse("event").unwrap(), WaitMode::Event);
        let e = WaitMode::parse("busy").unwrap_err();
        assert!(e.to_string().contains("\"busy\""), "{e}");
    }
}
