//! The actuator's control step: everything `exo-actuate` decides, as a library step that a
//! test drives without a process, a bus or a serial port.
//!
//! A [`Controller`] owns the [`Scheduler`] (which prediction becomes which assist, the
//! watchdog, the e-stop latch), the board's state as the host knows it (configured? faulted?
//! reset?), the STOP that is waiting for the board's ACK, and the keep-alive. It writes to the
//! board through a [`BoardLink`] ([`BoardWriter`] on the real link, a fake in tests) and
//! publishes through [`Outputs`]. The service feeds it:
//!
//! * [`on_prediction`](Controller::on_prediction) for every prediction received;
//! * [`on_control`](Controller::on_control) for every control state of the supervisor;
//! * [`on_board`](Controller::on_board) for what the board answered ([`BoardInput`]: the ACK
//!   of a frame it waits for, see [`awaited_acks`](Controller::awaited_acks), and each STATUS);
//! * [`local_estop`](Controller::local_estop) / [`local_clear`](Controller::local_clear) for
//!   SIGUSR1 / SIGUSR2;
//! * [`poll`](Controller::poll) at [`next_deadline`](Controller::next_deadline) and after each
//!   batch of inputs;
//! * [`shutdown`](Controller::shutdown) on every way out.
//!
//! The rules it adds to the scheduler's:
//!
//! * **STOP is acknowledged.** A STOP written for the watchdog, an e-stop, a board fault or
//!   reset, the start-up or the shutdown is written again every [`STOP_RETRY_MS`] until the
//!   board ACKs one of its copies. Every STOP written is published as `STOPPED` with its
//!   [`stop_cause`]; the reader thread publishes `STOP_ACKED` when the ACK arrives.
//! * **The keep-alive of the safe and e-stop states is STOP**, not TIME: a board that missed
//!   the STOP (or was reset) is told again every `time_sync_interval_ms`.
//! * **A reset board is configured again before any assist.** A STATUS read after the CONFIG
//!   ACK that shows [`fault_bits::UNCONFIGURED`] means the board was reset: `BOARD_RESET`, safe
//!   state (STOP), CONFIG again (retried), and no assist until it is acknowledged.
//! * **A board fault is a safe state**, not a log line: `BOARD_FAULT`, STOP, and no assist until
//!   a STATUS shows the fault cleared.
//! * **A (re)started actuator waits for the current control state.** Until a `Control` sample
//!   stamped at or after the controller's start time arrives, it stays in its start-up safe
//!   state; an older sample (the service's history, from before this process) does not release
//!   it, but an e-stop in it is honoured (latched) all the same.
//! * **A local signal never clears an operator e-stop**: only the control state's own e-stop
//!   1 → 0 releases what the supervisor reports as latched.

use exo_shared::payload::{
    ActuatorEvent, AssistCommand, Control, Prediction, actuator_event, flags, role, stop_cause,
};

use crate::config::{ActuatorConfig, ConfigError};
use crate::link::{BoardStatus, BoardWriter, LinkError, Written};
use crate::protocol::{BoardConfig, board_state, fault_bits, status};
use crate::scheduler::{
    Action, Counters, DROP_REASON_NAMES, Scheduler, State, host_event, inhibit, safe_reason,
};

const MS: u64 = 1_000_000;

/// A STOP the board has not acknowledged is written again this often.
pub const STOP_RETRY_MS: u64 = 20;
/// A CONFIG the board has not acknowledged is written again this often.
pub const CONFIG_RETRY_MS: u64 = 200;
/// Consecutive failed writes after which the link counts as lost ([`ControlError::LinkDown`]).
pub const MAX_CONSECUTIVE_WRITE_ERRORS: u32 = 20;
/// Copies of one STOP whose ACK is still awaited (older copies are forgotten).
const STOP_COPIES: usize = 4;

/// Names of the [`stop_cause`] values, by value.
pub const STOP_CAUSE_NAMES: [&str; 6] =
    ["?", "shutdown", "e-stop", "watchdog", "board", "keep-alive"];

/// The name of a [`stop_cause`] value.
pub fn stop_cause_name(cause: u32) -> &'static str {
    STOP_CAUSE_NAMES.get(cause as usize).copied().unwrap_or("?")
}

/// The [`stop_cause`] of a STOP the scheduler asks for with a [`safe_reason`].
pub fn stop_cause_of(reason: u32) -> u32 {
    match reason {
        // the board learns only that the host has no usable prediction
        safe_reason::WATCHDOG | safe_reason::UNTRUSTED => stop_cause::WATCHDOG,
        safe_reason::ESTOP => stop_cause::ESTOP,
        safe_reason::SHUTDOWN => stop_cause::SHUTDOWN,
        safe_reason::BOARD => stop_cause::BOARD,
        // The start-up STOP is the first keep-alive of the start-up safe state.
        _ => stop_cause::KEEPALIVE,
    }
}

/// The frames the controller writes to the board.
pub trait BoardLink {
    fn assist(&mut self, cmd: &AssistCommand) -> Result<Written, LinkError>;
    fn stop(&mut self, cause: u32) -> Result<Written, LinkError>;
    fn time(&mut self) -> Result<Written, LinkError>;
    fn config(&mut self, cfg: BoardConfig) -> Result<Written, LinkError>;
}

impl<W: std::io::Write> BoardLink for BoardWriter<W> {
    fn assist(&mut self, cmd: &AssistCommand) -> Result<Written, LinkError> {
        BoardWriter::assist(self, cmd)
    }
    fn stop(&mut self, cause: u32) -> Result<Written, LinkError> {
        BoardWriter::stop(self, cause)
    }
    fn time(&mut self) -> Result<Written, LinkError> {
        BoardWriter::time(self)
    }
    fn config(&mut self, cfg: BoardConfig) -> Result<Written, LinkError> {
        BoardWriter::config(self, cfg)
    }
}

/// Where the controller publishes (`exo/commands`, `exo/actuator-events`).
pub trait Outputs {
    /// An assist command that was written to the board (`t_written_ns` set).
    fn command(&mut self, cmd: &AssistCommand);
    fn event(&mut self, ev: &ActuatorEvent);
}

/// What the board answered, as the reader thread recorded it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BoardInput {
    /// The ACK of host frame `seq` with its `status`, read as board frame number `rx_no`.
    Ack { seq: u8, status: u8, rx_no: u64 },
    /// A STATUS.
    Status(BoardStatus),
}

/// Why the controller cannot go on: the service stops (after its final STOP).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ControlError {
    #[error("the board refused CONFIG {cfg:?} with status {} ({status})", status::name(*status))]
    ConfigRefused { cfg: BoardConfig, status: u8 },
    #[error("the board link is down: {errors} consecutive write errors")]
    LinkDown { errors: u32 },
}

/// What a local "clear e-stop" (SIGUSR2) did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LocalClear {
    /// The local e-stop was released: assisting resumes after fresh predictions.
    Cleared,
    /// Ignored: the e-stop is the operator's (the control state), only `clear-estop` ends it.
    OperatorLatched,
    /// Ignored: not e-stopped.
    NotEstopped,
}

/// The board's configuration as the host knows it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum BoardPhase {
    /// CONFIG not written yet (before [`Controller::start`]).
    Unconfigured,
    /// CONFIG written as `seq` (None: the write failed), retried at `retry_ns`.
    Configuring { seq: Option<u8>, retry_ns: u64 },
    /// CONFIG acknowledged in board frame `rx_no`.
    Ready { rx_no: u64 },
}

/// A STOP waiting for its ACK.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct PendingStop {
    cause: u32,
    /// The SEQs of the latest copies written.
    copies: [Option<u8>; STOP_COPIES],
    next: usize,
    retry_ns: u64,
    /// When the first copy was asked for.
    since_ns: u64,
}

/// Counters of the controller beyond the scheduler's.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct ControllerCounters {
    pub write_errors: u64,
    /// STOP frames written, all causes and copies.
    pub stops_written: u64,
    /// Of those, copies written because the board had not acknowledged the STOP yet.
    pub stop_retries: u64,
    /// STOPs the board acknowledged (one per STOP, whatever the copies).
    pub stops_acked: u64,
    pub configs_written: u64,
    pub board_resets: u64,
    pub board_faults: u64,
    pub probe_echoes: u64,
}

/// Writes what the scheduler decided and publishes it (the part of the controller the
/// scheduler's callback may borrow while the scheduler is borrowed too).
struct Exec<L> {
    link: L,
    stop: Option<PendingStop>,
    consecutive_write_errors: u32,
    counters: ControllerCounters,
}

impl<L: BoardLink> Exec<L> {
    fn write_ok(&mut self) {
        self.consecutive_write_errors = 0;
    }

    fn write_failed(&mut self, e: &LinkError) {
        self.counters.write_errors += 1;
        self.consecutive_write_errors += 1;
        tracing::error!(errors = self.counters.write_errors, "{e}");
    }

    fn run(&mut self, now_ns: u64, action: Action, out: &mut impl Outputs) {
        match action {
            Action::Assist(cmd) => self.assist(cmd, out),
            Action::Stop { reason } => self.request_stop(now_ns, stop_cause_of(reason), out),
            Action::Event(ev) => {
                log_event(&ev);
                out.event(&ev);
            }
        }
    }

    fn assist(&mut self, mut cmd: AssistCommand, out: &mut impl Outputs) {
        match self.link.assist(&cmd) {
            Ok(w) => {
                self.write_ok();
                cmd.t_written_ns = w.t_written_ns;
                out.command(&cmd);
                out.event(&ActuatorEvent {
                    cmd_seq: cmd.seq,
                    t_host_ns: w.t_written_ns,
                    status: cmd.flags,
                    predictor_id: cmd.predictor_id,
                    side: cmd.side,
                    ..host_event(0, actuator_event::SENT, 0, 0, cmd.frame_index)
                });
                tracing::debug!(
                    cmd_seq = cmd.seq,
                    frame = cmd.frame_index,
                    side = cmd.side,
                    lead_ms = (cmd.t_assist_ns as f64 - w.t_written_ns as f64) / 1e6,
                    late = cmd.flags & flags::LATE != 0,
                    "assist sent"
                );
            }
            Err(e) => self.write_failed(&e),
        }
    }

    /// A STOP that must reach the board: written now, then again until acknowledged. A STOP
    /// already waiting takes the new cause (the latest reason is the one reported).
    fn request_stop(&mut self, now_ns: u64, cause: u32, out: &mut impl Outputs) {
        let mut p = self.stop.take().unwrap_or(PendingStop {
            cause,
            copies: [None; STOP_COPIES],
            next: 0,
            retry_ns: now_ns,
            since_ns: now_ns,
        });
        p.cause = cause;
        self.write_stop(now_ns, &mut p, out);
        self.stop = Some(p);
    }

    fn write_stop(&mut self, now_ns: u64, p: &mut PendingStop, out: &mut impl Outputs) {
        p.retry_ns = now_ns + STOP_RETRY_MS * MS;
        if let Some(seq) = self.write_stop_frame(p.cause, out) {
            p.copies[p.next] = Some(seq);
            p.next = (p.next + 1) % STOP_COPIES;
        }
    }

    /// Writes one STOP frame and publishes `STOPPED`; returns its SEQ.
    fn write_stop_frame(&mut self, cause: u32, out: &mut impl Outputs) -> Option<u8> {
        match self.link.stop(cause) {
            Ok(w) => {
                self.write_ok();
                self.counters.stops_written += 1;
                out.event(&ActuatorEvent {
                    t_host_ns: w.t_written_ns,
                    ..host_event(0, actuator_event::STOPPED, u32::MAX, cause, 0)
                });
                if cause == stop_cause::KEEPALIVE {
                    tracing::trace!("STOP (keep-alive) sent to the board");
                } else {
                    tracing::info!(cause = stop_cause_name(cause), "STOP sent to the board");
                }
                Some(w.seq)
            }
            Err(e) => {
                self.write_failed(&e);
                None
            }
        }
    }
}

fn log_event(ev: &ActuatorEvent) {
    let reason = |r: u32| safe_reason::NAMES.get(r as usize).copied().unwrap_or("?");
    match ev.kind {
        actuator_event::DROPPED => tracing::debug!(
            reason = DROP_REASON_NAMES
                .get(ev.status as usize)
                .copied()
                .unwrap_or("?"),
            frame = ev.frame_index,
            side = ev.side,
            "assist dropped"
        ),
        actuator_event::SAFE_STATE if ev.status == safe_reason::STARTUP => {
            tracing::info!("safe state until the control state and fresh predictions arrive")
        }
        actuator_event::SAFE_STATE if ev.status == safe_reason::SHUTDOWN => {
            tracing::info!("safe state: shutting down")
        }
        actuator_event::SAFE_STATE => {
            tracing::warn!(reason = reason(ev.status), "safe state entered")
        }
        actuator_event::RESUMED => tracing::info!(
            after = reason(ev.status),
            frame = ev.frame_index,
            "fresh predictions: assisting"
        ),
        _ => {}
    }
}

/// The actuator's control step (see the module docs).
pub struct Controller<L> {
    sched: Scheduler,
    exec: Exec<L>,
    board_cfg: BoardConfig,
    board: BoardPhase,
    /// Latched fault bits of the last STATUS that had any (0: none).
    board_fault: u8,
    /// The board refused CONFIG with this status (reported by the next poll).
    config_refused: Option<u8>,
    start_ns: u64,
    /// A control state at least as new as `start_ns` has arrived.
    control_current: bool,
    /// The last control state said e-stop (only its 1 → 0 clears an e-stop).
    operator_estop: bool,
    keepalive_ns: u64,
    next_keepalive_ns: u64,
    started: bool,
    shut_down: bool,
}

impl<L: BoardLink> Controller<L> {
    /// A controller that started at `start_ns` (CLOCK_MONOTONIC; control states older than
    /// this are history): in its start-up safe state, waiting for the board's CONFIG ACK and
    /// the current control state. Call [`start`](Self::start) once the link is open.
    pub fn new(cfg: &ActuatorConfig, link: L, start_ns: u64) -> Result<Self, ConfigError> {
        let mut sched = Scheduler::new(cfg)?;
        let mut ignore = |_| {};
        sched.inhibit(
            start_ns,
            inhibit::CONTROL,
            safe_reason::STARTUP,
            &mut ignore,
        );
        sched.inhibit(start_ns, inhibit::BOARD, safe_reason::STARTUP, &mut ignore);
        let keepalive_ns = u64::from(cfg.time_sync_interval_ms) * MS;
        Ok(Self {
            sched,
            exec: Exec {
                link,
                stop: None,
                consecutive_write_errors: 0,
                counters: ControllerCounters::default(),
            },
            board_cfg: BoardConfig {
                watchdog_ms: cfg.board_watchdog_ms as u16,
                max_intensity_permille: cfg.max_intensity_permille(),
                max_duration_ms: cfg.max_duration_ms as u16,
            },
            board: BoardPhase::Unconfigured,
            board_fault: 0,
            config_refused: None,
            start_ns,
            control_current: false,
            operator_estop: false,
            keepalive_ns,
            next_keepalive_ns: start_ns + keepalive_ns,
            started: false,
            shut_down: false,
        })
    }

    /// Zero torque first (STOP, retried until acknowledged), then the limits (CONFIG, retried
    /// until acknowledged); no assist before both the CONFIG ACK and the current control state.
    pub fn start(&mut self, now_ns: u64, out: &mut impl Outputs) {
        if self.started {
            return;
        }
        self.started = true;
        let Self { sched, exec, .. } = self;
        sched.start(now_ns, &mut |a| exec.run(now_ns, a, out));
        self.write_config(now_ns);
        self.next_keepalive_ns = now_ns + self.keepalive_ns;
    }

    fn write_config(&mut self, now_ns: u64) {
        let seq = match self.exec.link.config(self.board_cfg) {
            Ok(w) => {
                self.exec.write_ok();
                self.exec.counters.configs_written += 1;
                Some(w.seq)
            }
            Err(e) => {
                self.exec.write_failed(&e);
                None
            }
        };
        self.board = BoardPhase::Configuring {
            seq,
            retry_ns: now_ns + CONFIG_RETRY_MS * MS,
        };
    }

    /// The board's limits the controller configures.
    pub fn board_config(&self) -> BoardConfig {
        self.board_cfg
    }

    /// Whether the board acknowledged the current CONFIG (since the last reset).
    pub fn board_configured(&self) -> bool {
        matches!(self.board, BoardPhase::Ready { .. })
    }

    /// Whether a STOP is still waiting for the board's ACK.
    pub fn stop_pending(&self) -> bool {
        self.exec.stop.is_some()
    }

    /// The scheduler's state.
    pub fn state(&self) -> State {
        self.sched.state()
    }

    /// The scheduler (read-only: its counters, t_dr, pending sends).
    pub fn scheduler(&self) -> &Scheduler {
        &self.sched
    }

    /// The scheduler's counters.
    pub fn counters(&self) -> &Counters {
        self.sched.counters()
    }

    /// The controller's own counters.
    pub fn controller_counters(&self) -> &ControllerCounters {
        &self.exec.counters
    }

    /// The link (for its statistics).
    pub fn link(&self) -> &L {
        &self.exec.link
    }

    /// Whether an operator e-stop (the control state's) is latched.
    pub fn operator_estop(&self) -> bool {
        self.operator_estop
    }

    /// Whether a current control state has arrived.
    pub fn control_current(&self) -> bool {
        self.control_current
    }

    /// Host frames whose ACK the controller waits for: the copies of a pending STOP and a
    /// pending CONFIG. Feed their answers to [`on_board`](Self::on_board).
    pub fn awaited_acks(&self) -> [Option<u8>; STOP_COPIES + 1] {
        let mut out = [None; STOP_COPIES + 1];
        if let Some(p) = &self.exec.stop {
            out[..STOP_COPIES].copy_from_slice(&p.copies);
        }
        if let BoardPhase::Configuring { seq, .. } = self.board {
            out[STOP_COPIES] = seq;
        }
        out
    }

    /// Writes a TIME round trip now (start-up: the clock offset is known from the start).
    pub fn time_round_trip(&mut self) -> Result<Written, LinkError> {
        let r = self.exec.link.time();
        match &r {
            Ok(_) => self.exec.write_ok(),
            Err(e) => self.exec.write_failed(e),
        }
        r
    }

    /// Takes a measured response time (see [`Scheduler::set_measured_t_dr_ns`]).
    pub fn set_measured_t_dr_ns(&mut self, t_dr_ns: u64) {
        self.sched.set_measured_t_dr_ns(t_dr_ns);
    }

    /// One prediction, received at `now_ns`. A probe-marked active prediction is answered with
    /// a TIME frame to the board and a `PROBE_ECHO` event (`latency-probe --active`).
    pub fn on_prediction(&mut self, now_ns: u64, p: &Prediction, out: &mut impl Outputs) {
        let Self { sched, exec, .. } = self;
        sched.on_prediction(now_ns, p, &mut |a| exec.run(now_ns, a, out));
        if p.flags & flags::PROBE != 0 && p.role == role::ACTIVE && !self.shut_down {
            match self.exec.link.time() {
                Ok(w) => {
                    self.exec.write_ok();
                    self.exec.counters.probe_echoes += 1;
                    out.event(&ActuatorEvent {
                        t_host_ns: w.t_written_ns,
                        ..host_event(0, actuator_event::PROBE_ECHO, u32::MAX, 0, p.frame_index)
                    });
                }
                Err(e) => self.exec.write_failed(&e),
            }
        }
    }

    /// One control state of the supervisor, received at `now_ns`.
    ///
    /// Every state that says e-stop writes STOP (again, if latched), old or current. Only a
    /// current state (`t_ns` ≥ the start time) releases the start-up safe state, and only a
    /// current state's e-stop 1 → 0 clears the e-stop.
    pub fn on_control(&mut self, now_ns: u64, c: &Control, out: &mut impl Outputs) {
        if self.shut_down {
            return;
        }
        let current = c.t_ns >= self.start_ns;
        let Self { sched, exec, .. } = self;
        if c.estop != 0 {
            tracing::warn!(
                seq = c.seq,
                current,
                "e-stop (control state): motors off, latched until cleared"
            );
            sched.estop(now_ns, &mut |a| exec.run(now_ns, a, out));
            self.operator_estop = true;
        } else if current && self.operator_estop {
            self.operator_estop = false;
            if self.sched.clear_estop() {
                tracing::info!("e-stop cleared (control state): assisting after fresh predictions");
            }
        }
        if current && !self.control_current {
            self.control_current = true;
            self.sched.release(inhibit::CONTROL);
            tracing::info!(seq = c.seq, "current control state received");
        } else if !current {
            tracing::info!(
                seq = c.seq,
                "control state from before this process: the start-up safe state holds"
            );
        }
    }

    /// A local e-stop (SIGUSR1): STOP now, latched.
    pub fn local_estop(&mut self, now_ns: u64, out: &mut impl Outputs) {
        tracing::warn!("e-stop (local signal): motors off, latched");
        let Self { sched, exec, .. } = self;
        sched.estop(now_ns, &mut |a| exec.run(now_ns, a, out));
    }

    /// A local "clear e-stop" (SIGUSR2): never clears the operator's e-stop.
    pub fn local_clear(&mut self) -> LocalClear {
        if self.operator_estop {
            tracing::warn!(
                "SIGUSR2 ignored: the e-stop is latched by the control state; clear it with \
                 `exo-ctl clear-estop`"
            );
            LocalClear::OperatorLatched
        } else if self.sched.clear_estop() {
            tracing::info!("e-stop cleared (SIGUSR2): assisting after fresh predictions");
            LocalClear::Cleared
        } else {
            LocalClear::NotEstopped
        }
    }

    /// What the board answered (see [`BoardInput`]).
    pub fn on_board(&mut self, now_ns: u64, input: BoardInput, out: &mut impl Outputs) {
        match input {
            BoardInput::Ack { seq, status, rx_no } => self.on_ack(now_ns, seq, status, rx_no),
            BoardInput::Status(st) => self.on_status(now_ns, st, out),
        }
    }

    fn on_ack(&mut self, now_ns: u64, seq: u8, st: u8, rx_no: u64) {
        if let Some(p) = self.exec.stop
            && p.copies.contains(&Some(seq))
            && st == status::OK
        {
            self.exec.stop = None;
            self.exec.counters.stops_acked += 1;
            tracing::debug!(
                cause = stop_cause_name(p.cause),
                after_ms = (now_ns.saturating_sub(p.since_ns)) as f64 / 1e6,
                "the board acknowledged the STOP"
            );
        }
        if let BoardPhase::Configuring { seq: Some(s), .. } = self.board
            && s == seq
        {
            if st == status::OK {
                self.board = BoardPhase::Ready { rx_no };
                tracing::info!(
                    watchdog_ms = self.board_cfg.watchdog_ms,
                    max_intensity_permille = self.board_cfg.max_intensity_permille,
                    max_duration_ms = self.board_cfg.max_duration_ms,
                    "board configured"
                );
                if self.board_fault == 0 {
                    self.sched.release(inhibit::BOARD);
                }
            } else {
                self.board = BoardPhase::Configuring {
                    seq: None,
                    retry_ns: u64::MAX,
                };
                self.config_refused = Some(st);
            }
        }
    }

    fn on_status(&mut self, now_ns: u64, st: BoardStatus, out: &mut impl Outputs) {
        if self.shut_down {
            return;
        }
        // A reset: the board says it runs on its defaults in a STATUS it sent after it had
        // acknowledged our CONFIG.
        if let BoardPhase::Ready { rx_no } = self.board
            && st.rx_no > rx_no
            && st.faults & fault_bits::UNCONFIGURED != 0
        {
            self.exec.counters.board_resets += 1;
            tracing::warn!("the board was reset: safe state, CONFIG again");
            out.event(&host_event(
                now_ns,
                actuator_event::BOARD_RESET,
                u32::MAX,
                u32::from(st.faults),
                0,
            ));
            self.board_not_ready(now_ns, out);
            self.write_config(now_ns);
        }
        let latched = st.faults & fault_bits::LATCHED;
        let fault = if st.state == board_state::FAULT && latched == 0 {
            // A FAULT state without a known bit is a fault all the same.
            0x80
        } else {
            latched
        };
        if fault != 0 && self.board_fault == 0 {
            self.exec.counters.board_faults += 1;
            tracing::error!(
                faults = format_args!("0x{:02X}", st.faults),
                state = board_state::name(st.state),
                "board fault: safe state until it clears"
            );
            out.event(&host_event(
                now_ns,
                actuator_event::BOARD_FAULT,
                u32::MAX,
                u32::from(st.faults),
                0,
            ));
            self.board_fault = fault;
            self.board_not_ready(now_ns, out);
        } else if fault == 0 && self.board_fault != 0 {
            tracing::info!("the board's fault cleared");
            self.board_fault = 0;
            if self.board_configured() {
                self.sched.release(inhibit::BOARD);
            }
        }
    }

    /// Safe state for a board reason: STOP (retried) whatever the state, no assist until the
    /// board is ready again.
    fn board_not_ready(&mut self, now_ns: u64, out: &mut impl Outputs) {
        let Self { sched, exec, .. } = self;
        let was_active = sched.is_active();
        sched.inhibit(now_ns, inhibit::BOARD, safe_reason::BOARD, &mut |a| {
            exec.run(now_ns, a, out)
        });
        if !was_active {
            // Already safe (no STOP came from the scheduler): the board must hear it anyway.
            self.exec.request_stop(now_ns, stop_cause::BOARD, out);
        }
    }

    /// Fires due sends, retries an unacknowledged STOP or CONFIG, checks the watchdog and
    /// writes the keep-alive (TIME while assisting, STOP in the safe and e-stop states).
    pub fn poll(&mut self, now_ns: u64, out: &mut impl Outputs) -> Result<(), ControlError> {
        if let Some(st) = self.config_refused.take() {
            return Err(ControlError::ConfigRefused {
                cfg: self.board_cfg,
                status: st,
            });
        }
        if let BoardPhase::Configuring { retry_ns, .. } = self.board
            && now_ns >= retry_ns
            && !self.shut_down
        {
            tracing::warn!("no ACK of CONFIG from the board: sending it again");
            self.write_config(now_ns);
        }
        let Self { sched, exec, .. } = self;
        sched.poll(now_ns, &mut |a| exec.run(now_ns, a, out));
        if let Some(mut p) = self.exec.stop
            && now_ns >= p.retry_ns
        {
            self.exec.counters.stop_retries += 1;
            tracing::debug!(
                cause = stop_cause_name(p.cause),
                "no ACK of the STOP yet: sending it again"
            );
            self.exec.write_stop(now_ns, &mut p, out);
            self.exec.stop = Some(p);
            // A STOP copy is also the keep-alive.
            self.next_keepalive_ns = now_ns + self.keepalive_ns;
        }
        if now_ns >= self.next_keepalive_ns {
            if self.sched.is_active() {
                match self.exec.link.time() {
                    Ok(_) => self.exec.write_ok(),
                    Err(e) => self.exec.write_failed(&e),
                }
            } else if self.exec.stop.is_none() && !self.shut_down {
                self.exec.write_stop_frame(stop_cause::KEEPALIVE, out);
            }
            self.next_keepalive_ns += self.keepalive_ns;
            if self.next_keepalive_ns <= now_ns {
                self.next_keepalive_ns = now_ns + self.keepalive_ns;
            }
        }
        if self.exec.consecutive_write_errors >= MAX_CONSECUTIVE_WRITE_ERRORS {
            return Err(ControlError::LinkDown {
                errors: self.exec.consecutive_write_errors,
            });
        }
        Ok(())
    }

    /// The next time [`poll`](Self::poll) has work.
    pub fn next_deadline(&self) -> u64 {
        let mut d = self.next_keepalive_ns;
        if let Some(t) = self.sched.next_deadline() {
            d = d.min(t);
        }
        if let Some(p) = &self.exec.stop {
            d = d.min(p.retry_ns);
        }
        if let BoardPhase::Configuring { retry_ns, .. } = self.board {
            d = d.min(retry_ns);
        }
        d
    }

    /// The final STOP (retried by [`poll`](Self::poll) until acknowledged, see
    /// [`stop_pending`](Self::stop_pending)); nothing but STOP is written afterwards.
    pub fn shutdown(&mut self, now_ns: u64, out: &mut impl Outputs) {
        if self.shut_down {
            return;
        }
        self.shut_down = true;
        let Self { sched, exec, .. } = self;
        sched.shutdown(now_ns, &mut |a| exec.run(now_ns, a, out));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::board_state;
    use bytemuck::Zeroable;
    use exo_shared::payload::{FRAME_PERIOD_NS, event};

    const T0: u64 = 1_000_000 * MS;

    #[derive(Debug, Clone, Copy, PartialEq)]
    enum Sent {
        Assist(AssistCommand),
        Stop(u32),
        Time,
        Config,
    }

    #[derive(Default)]
    struct FakeLink {
        sent: Vec<(u8, Sent)>,
        seq: u8,
        fail: bool,
    }

    impl FakeLink {
        fn push(&mut self, s: Sent) -> Result<Written, LinkError> {
            if self.fail {
                return Err(LinkError::Write {
                    ty: "test",
                    seq: self.seq,
                    source: std::io::Error::other("unplugged"),
                });
            }
            let seq = self.seq;
            self.seq = self.seq.wrapping_add(1);
            self.sent.push((seq, s));
            Ok(Written {
                seq,
                t_written_ns: T0,
            })
        }
    }

    impl BoardLink for FakeLink {
        fn assist(&mut self, cmd: &AssistCommand) -> Result<Written, LinkError> {
            self.push(Sent::Assist(*cmd))
        }
        fn stop(&mut self, cause: u32) -> Result<Written, LinkError> {
            self.push(Sent::Stop(cause))
        }
        fn time(&mut self) -> Result<Written, LinkError> {
            self.push(Sent::Time)
        }
        fn config(&mut self, _: BoardConfig) -> Result<Written, LinkError> {
            self.push(Sent::Config)
        }
    }

    #[derive(Default)]
    struct Sink {
        commands: Vec<AssistCommand>,
        events: Vec<ActuatorEvent>,
    }

    impl Outputs for Sink {
        fn command(&mut self, cmd: &AssistCommand) {
            self.commands.push(*cmd);
        }
        fn event(&mut self, ev: &ActuatorEvent) {
            self.events.push(*ev);
        }
    }

    impl Sink {
        fn kinds(&self, kind: u32) -> Vec<ActuatorEvent> {
            self.events
                .iter()
                .filter(|e| e.kind == kind)
                .copied()
                .collect()
        }
    }

    type Ctl = Controller<FakeLink>;

    fn pred(index: u64, events: u32) -> Prediction {
        let mut p = Prediction::zeroed();
        p.frame_index = index;
        p.t_frame_ns = T0 + index * FRAME_PERIOD_NS;
        p.horizon = 20;
        p.t_target_ns = p.t_frame_ns + 20 * FRAME_PERIOD_NS;
        p.predictor_id = 7;
        p.role = role::ACTIVE;
        p.events = events;
        p
    }

    fn arrival(p: &Prediction) -> u64 {
        p.t_frame_ns + 30 * MS
    }

    fn control(t_ns: u64, estop: u32) -> Control {
        let mut c = Control::zeroed();
        c.t_ns = t_ns;
        c.estop = estop;
        c
    }

    fn status(state: u8, faults: u8, rx_no: u64) -> BoardInput {
        BoardInput::Status(BoardStatus {
            state,
            faults,
            battery_mv: 24_000,
            rx_no,
        })
    }

    /// Acknowledges every frame the controller waits for, as board frame `rx_no`.
    fn ack_all(c: &mut Ctl, now: u64, rx_no: u64, out: &mut Sink) {
        for seq in c.awaited_acks().into_iter().flatten() {
            c.on_board(
                now,
                BoardInput::Ack {
                    seq,
                    status: status::OK,
                    rx_no,
                },
                out,
            );
        }
    }

    /// Frames written so far, forgetting them.
    fn take(c: &mut Ctl) -> Vec<Sent> {
        c.exec.link.sent.drain(..).map(|(_, s)| s).collect()
    }

    fn stops(sent: &[Sent]) -> Vec<u32> {
        sent.iter()
            .filter_map(|s| match s {
                Sent::Stop(c) => Some(*c),
                _ => None,
            })
            .collect()
    }

    /// Started, configured (ACK in board frame 10), current control state, frames 0..3 fed:
    /// assisting. Returns the next frame index.
    fn assisting(cfg: &ActuatorConfig) -> (Ctl, Sink, u64) {
        let mut c = Controller::new(cfg, FakeLink::default(), T0).unwrap();
        let mut out = Sink::default();
        c.start(T0, &mut out);
        ack_all(&mut c, T0, 10, &mut out);
        assert!(c.board_configured());
        c.on_control(T0, &control(T0, 0), &mut out);
        for i in 0..u64::from(cfg.resume_after) {
            let p = pred(i, 0);
            c.on_prediction(arrival(&p), &p, &mut out);
        }
        assert_eq!(c.state(), State::Active);
        take(&mut c);
        (c, Sink::default(), u64::from(cfg.resume_after))
    }

    #[test]
    fn start_writes_stop_then_config_and_nothing_assists_before_both_are_acknowledged() {
        let mut c = Controller::new(&ActuatorConfig::default(), FakeLink::default(), T0).unwrap();
        let mut out = Sink::default();
        c.start(T0, &mut out);
        let sent = take(&mut c);
        assert_eq!(sent, vec![Sent::Stop(stop_cause::KEEPALIVE), Sent::Config]);
        c.on_control(T0, &control(T0, 0), &mut out);
        // CONFIG not acknowledged: fresh predictions do not resume.
        for i in 0..10 {
            let p = pred(i, event::SWING_ONSET_LEFT * u32::from(i == 5));
            c.on_prediction(arrival(&p), &p, &mut out);
        }
        assert!(out.kinds(actuator_event::RESUMED).is_empty());
        assert!(out.commands.is_empty());
        // The CONFIG is retried until acknowledged.
        c.poll(T0 + CONFIG_RETRY_MS * MS, &mut out).unwrap();
        assert!(take(&mut c).contains(&Sent::Config));
        ack_all(&mut c, T0, 10, &mut out);
        for i in 10..13 {
            let p = pred(i, 0);
            c.on_prediction(arrival(&p), &p, &mut out);
        }
        assert_eq!(c.state(), State::Active);
    }

    #[test]
    fn a_refused_config_stops_the_service() {
        let mut c = Controller::new(&ActuatorConfig::default(), FakeLink::default(), T0).unwrap();
        let mut out = Sink::default();
        c.start(T0, &mut out);
        let seq = c.awaited_acks()[STOP_COPIES].unwrap();
        c.on_board(
            T0,
            BoardInput::Ack {
                seq,
                status: status::RANGE,
                rx_no: 1,
            },
            &mut out,
        );
        let err = c.poll(T0, &mut out).unwrap_err();
        assert!(
            matches!(err, ControlError::ConfigRefused { status: 2, .. }),
            "{err}"
        );
    }

    #[test]
    fn a_local_signal_never_clears_an_operator_estop() {
        let (mut c, mut out, _) = assisting(&ActuatorConfig::default());
        c.on_control(T0 + MS, &control(T0 + MS, 1), &mut out);
        assert_eq!(
            c.state(),
            State::Latched {
                reason: safe_reason::ESTOP
            }
        );
        assert_eq!(c.local_clear(), LocalClear::OperatorLatched);
        assert_eq!(
            c.state(),
            State::Latched {
                reason: safe_reason::ESTOP
            }
        );
        // Only the operator's own 1 → 0 clears it.
        c.on_control(T0 + 2 * MS, &control(T0 + 2 * MS, 0), &mut out);
        assert!(matches!(c.state(), State::Safe { .. }));
        // A local e-stop is cleared locally.
        c.local_estop(T0 + 3 * MS, &mut out);
        assert_eq!(c.local_clear(), LocalClear::Cleared);
        assert_eq!(c.local_clear(), LocalClear::NotEstopped);
    }

    #[test]
    fn an_estop_stop_is_retried_until_the_board_acks_it() {
        let (mut c, mut out, _) = assisting(&ActuatorConfig::default());
        let t = T0 + 40 * MS;
        c.local_estop(t, &mut out);
        assert_eq!(stops(&take(&mut c)), vec![stop_cause::ESTOP]);
        assert!(c.stop_pending());
        assert_eq!(c.next_deadline(), t + STOP_RETRY_MS * MS);
        // No ACK: the STOP goes out again every STOP_RETRY_MS, each one published as STOPPED.
        for k in 1..=3 {
            c.poll(t + k * STOP_RETRY_MS * MS, &mut out).unwrap();
            assert_eq!(stops(&take(&mut c)), vec![stop_cause::ESTOP], "retry {k}");
        }
        let stopped = out.kinds(actuator_event::STOPPED);
        assert_eq!(stopped.len(), 4);
        assert!(stopped.iter().all(|e| e.status == stop_cause::ESTOP));
        assert_eq!(c.controller_counters().stop_retries, 3);
        // The ACK of an earlier copy counts: the motors are zeroed.
        let first = c.awaited_acks()[0].unwrap();
        c.on_board(
            t + 70 * MS,
            BoardInput::Ack {
                seq: first,
                status: status::OK,
                rx_no: 20,
            },
            &mut out,
        );
        assert!(!c.stop_pending());
        c.poll(t + 4 * STOP_RETRY_MS * MS, &mut out).unwrap();
        assert!(stops(&take(&mut c)).is_empty(), "no retry after the ACK");
    }

    #[test]
    fn a_watchdog_stop_is_retried_until_the_board_acks_it() {
        let (mut c, mut out, i) = assisting(&ActuatorConfig::default());
        let last = pred(i - 1, 0);
        let wd = arrival(&last) + 100 * MS;
        c.poll(wd, &mut out).unwrap();
        assert_eq!(stops(&take(&mut c)), vec![stop_cause::WATCHDOG]);
        c.poll(wd + STOP_RETRY_MS * MS, &mut out).unwrap();
        assert_eq!(stops(&take(&mut c)), vec![stop_cause::WATCHDOG]);
        ack_all(&mut c, wd, 30, &mut out);
        assert!(!c.stop_pending());
    }

    #[test]
    fn the_keepalive_of_the_safe_and_estop_states_is_stop_not_time() {
        let cfg = ActuatorConfig::default();
        let (mut c, mut out, i) = assisting(&cfg);
        let ka = u64::from(cfg.time_sync_interval_ms) * MS;
        // Assisting: TIME. Keep predictions coming so that the watchdog stays quiet.
        let p = pred(i, 0);
        c.on_prediction(T0 + ka - MS, &p, &mut out);
        c.poll(T0 + ka, &mut out).unwrap();
        assert_eq!(take(&mut c), vec![Sent::Time]);
        // E-stopped: STOP (after the e-stop's own STOP was acknowledged).
        c.local_estop(T0 + ka + MS, &mut out);
        ack_all(&mut c, T0 + ka + MS, 40, &mut out);
        take(&mut c);
        c.poll(T0 + 2 * ka, &mut out).unwrap();
        assert_eq!(take(&mut c), vec![Sent::Stop(stop_cause::KEEPALIVE)]);
        c.poll(T0 + 3 * ka, &mut out).unwrap();
        assert_eq!(take(&mut c), vec![Sent::Stop(stop_cause::KEEPALIVE)]);
    }

    #[test]
    fn a_board_reset_is_configured_again_before_any_assist() {
        let (mut c, mut out, i) = assisting(&ActuatorConfig::default());
        // A STATUS after the CONFIG ACK (frame 10) that shows the board on its defaults.
        let t = T0 + 40 * MS;
        c.on_board(
            t,
            status(board_state::IDLE, fault_bits::UNCONFIGURED, 11),
            &mut out,
        );
        assert_eq!(out.kinds(actuator_event::BOARD_RESET).len(), 1);
        let sent = take(&mut c);
        assert_eq!(sent, vec![Sent::Stop(stop_cause::BOARD), Sent::Config]);
        assert!(!c.board_configured());
        assert_eq!(
            c.state(),
            State::Safe {
                reason: safe_reason::BOARD
            }
        );
        // Fresh predictions with swing onsets: no assist until the new CONFIG is acknowledged.
        for k in i..i + 10 {
            let p = pred(k, event::SWING_ONSET_LEFT * u32::from(k == i + 5));
            c.on_prediction(arrival(&p), &p, &mut out);
            c.poll(arrival(&p), &mut out).unwrap();
        }
        assert!(out.commands.is_empty());
        assert!(out.kinds(actuator_event::RESUMED).is_empty());
        ack_all(&mut c, t, 12, &mut out);
        assert!(c.board_configured());
        for k in i + 10..i + 13 {
            let p = pred(k, 0);
            c.on_prediction(arrival(&p), &p, &mut out);
        }
        assert_eq!(c.state(), State::Active);
        // The same STATUS read again (frame 11 < the new ACK's 12) is not another reset.
        c.on_board(
            t,
            status(board_state::IDLE, fault_bits::UNCONFIGURED, 11),
            &mut out,
        );
        assert_eq!(out.kinds(actuator_event::BOARD_RESET).len(), 1);
    }

    #[test]
    fn a_status_sent_before_the_config_ack_is_not_a_reset() {
        let (mut c, mut out, _) = assisting(&ActuatorConfig::default());
        // Frame 9 came before the CONFIG ACK (frame 10): the board was still on its defaults.
        c.on_board(
            T0,
            status(board_state::IDLE, fault_bits::UNCONFIGURED, 9),
            &mut out,
        );
        assert!(out.kinds(actuator_event::BOARD_RESET).is_empty());
        assert_eq!(c.state(), State::Active);
    }

    #[test]
    fn a_board_fault_puts_the_actuator_in_its_safe_state() {
        let (mut c, mut out, i) = assisting(&ActuatorConfig::default());
        let p = pred(i, event::SWING_ONSET_LEFT);
        c.on_prediction(arrival(&p), &p, &mut out);
        assert_eq!(c.scheduler().pending(), 1);
        let t = arrival(&p) + MS;
        c.on_board(
            t,
            status(board_state::FAULT, fault_bits::OVERTEMP, 11),
            &mut out,
        );
        let faults = out.kinds(actuator_event::BOARD_FAULT);
        assert_eq!(faults.len(), 1);
        assert_eq!(faults[0].status, u32::from(fault_bits::OVERTEMP));
        assert_eq!(stops(&take(&mut c)), vec![stop_cause::BOARD]);
        assert_eq!(
            c.scheduler().pending(),
            0,
            "the planned assist is cancelled"
        );
        // While the fault lasts, fresh predictions do not resume.
        for k in i + 1..i + 10 {
            let q = pred(k, 0);
            c.on_prediction(arrival(&q), &q, &mut out);
            c.on_board(
                arrival(&q),
                status(board_state::FAULT, fault_bits::OVERTEMP, 11 + k),
                &mut out,
            );
        }
        assert!(out.kinds(actuator_event::RESUMED).is_empty());
        assert_eq!(
            out.kinds(actuator_event::BOARD_FAULT).len(),
            1,
            "reported once"
        );
        // Cleared: resumes after fresh predictions.
        c.on_board(t, status(board_state::STOPPED, 0, 40), &mut out);
        for k in i + 10..i + 13 {
            let q = pred(k, 0);
            c.on_prediction(arrival(&q), &q, &mut out);
        }
        assert_eq!(c.state(), State::Active);
    }

    #[test]
    fn a_restarted_actuator_waits_for_the_current_control_state() {
        let start = T0 + 5_000 * MS;
        let mut c =
            Controller::new(&ActuatorConfig::default(), FakeLink::default(), start).unwrap();
        let mut out = Sink::default();
        c.start(start, &mut out);
        ack_all(&mut c, start, 10, &mut out);
        // The history's sample, published before this process started: not current.
        c.on_control(start, &control(start - MS, 0), &mut out);
        assert!(!c.control_current());
        let base = (start - T0) / FRAME_PERIOD_NS;
        for k in base..base + 10 {
            let p = pred(k, 0);
            c.on_prediction(arrival(&p), &p, &mut out);
        }
        assert!(out.kinds(actuator_event::RESUMED).is_empty());
        assert_eq!(
            c.state(),
            State::Safe {
                reason: safe_reason::STARTUP
            }
        );
        // The supervisor's sample right after the spawn.
        c.on_control(start + MS, &control(start + MS, 0), &mut out);
        assert!(c.control_current());
        for k in base + 10..base + 13 {
            let p = pred(k, 0);
            c.on_prediction(arrival(&p), &p, &mut out);
        }
        assert_eq!(c.state(), State::Active);
    }

    #[test]
    fn an_estop_in_the_control_history_is_latched_at_start() {
        let start = T0 + 5_000 * MS;
        let mut c =
            Controller::new(&ActuatorConfig::default(), FakeLink::default(), start).unwrap();
        let mut out = Sink::default();
        c.start(start, &mut out);
        ack_all(&mut c, start, 10, &mut out);
        take(&mut c);
        c.on_control(start, &control(start - MS, 1), &mut out);
        assert_eq!(stops(&take(&mut c)), vec![stop_cause::ESTOP]);
        assert_eq!(
            c.state(),
            State::Latched {
                reason: safe_reason::ESTOP
            }
        );
        // An old sample's 0 would not clear it (there is none after it), a local one neither.
        assert_eq!(c.local_clear(), LocalClear::OperatorLatched);
        // The current state still says e-stop: STOP again, still latched.
        c.on_control(start + MS, &control(start + MS, 1), &mut out);
        assert_eq!(stops(&take(&mut c)), vec![stop_cause::ESTOP]);
        let base = (start - T0) / FRAME_PERIOD_NS;
        for k in base..base + 10 {
            let p = pred(k, 0);
            c.on_prediction(arrival(&p), &p, &mut out);
        }
        assert!(out.kinds(actuator_event::RESUMED).is_empty());
        c.on_control(start + 2 * MS, &control(start + 2 * MS, 0), &mut out);
        for k in base + 10..base + 13 {
            let p = pred(k, 0);
            c.on_prediction(arrival(&p), &p, &mut out);
        }
        assert_eq!(c.state(), State::Active);
    }

    #[test]
    fn shutdown_stop_is_retried_and_nothing_else_is_written() {
        let (mut c, mut out, i) = assisting(&ActuatorConfig::default());
        let p = pred(i, event::SWING_ONSET_LEFT);
        c.on_prediction(arrival(&p), &p, &mut out);
        let t = arrival(&p) + MS;
        c.shutdown(t, &mut out);
        assert_eq!(stops(&take(&mut c)), vec![stop_cause::SHUTDOWN]);
        c.poll(t + STOP_RETRY_MS * MS, &mut out).unwrap();
        assert_eq!(take(&mut c), vec![Sent::Stop(stop_cause::SHUTDOWN)]);
        ack_all(&mut c, t, 50, &mut out);
        for k in 1..30 {
            let q = pred(i + k, event::SWING_ONSET_RIGHT);
            c.on_prediction(arrival(&q), &q, &mut out);
            c.on_control(arrival(&q), &control(arrival(&q), 1), &mut out);
            c.poll(q.t_target_ns, &mut out).unwrap();
        }
        assert!(take(&mut c).is_empty());
        assert!(out.commands.is_empty());
    }

    #[test]
    fn a_dead_link_is_an_error_after_consecutive_write_failures() {
        let (mut c, mut out, _) = assisting(&ActuatorConfig::default());
        c.exec.link.fail = true;
        c.local_estop(T0, &mut out);
        let mut t = T0;
        let err = loop {
            t += STOP_RETRY_MS * MS;
            if let Err(e) = c.poll(t, &mut out) {
                break e;
            }
            assert!(t < T0 + 10_000 * MS);
        };
        assert!(matches!(err, ControlError::LinkDown { .. }));
    }
}
