//! The live glue of `exo-actuate` around its [`Controller`]: the controller's bus outputs
//! ([`BusOutputs`]), the board reader's publications ([`BoardEvents`]), the board handshake and
//! the final STOP ([`Drive`]), and the [`Stage`] the service runner drives ([`Live`]): a
//! WaitSet on the prediction and control listeners, woken at the controller's next deadline,
//! the last millisecond before it slept precisely (epoll rounds up to whole milliseconds).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use serialport::TTYPort;

use exo_shared::bus::{AnyOf, Bus, BusError, Pub, Sub};
use exo_shared::clock;
use exo_shared::payload::{ActuatorEvent, AssistCommand, Control, Prediction};
use exo_shared::runner::{LoopConfig, Stage};
use exo_shared::topics;

use crate::controller::{BoardInput, ControlError, Controller, Outputs};
use crate::failsafe::FailSafe;
use crate::link::{BoardWriter, LinkError, LinkShared, ReaderStats, ReaderThread};
use crate::scheduler::{DROP_REASON_NAMES, safe_reason};

/// Longest single wait of the control loop (shutdown and e-stop flags are checked this often).
pub const MAX_WAIT: Duration = Duration::from_millis(20);
/// epoll waits in whole milliseconds, rounded up: the last stretch before a deadline is slept
/// with clock_nanosleep instead.
const EPOLL_GRANULARITY: Duration = Duration::from_millis(1);
/// How long startup waits for the board to acknowledge CONFIG.
const CONFIG_ACK_TIMEOUT: Duration = Duration::from_secs(1);
/// How long shutdown retries the final STOP until the board acknowledges it.
const STOP_ACK_TIMEOUT: Duration = Duration::from_millis(300);

/// What ends the control loop (or its start).
#[derive(Debug, thiserror::Error)]
pub enum LiveError {
    #[error(
        "the board at {path} did not acknowledge CONFIG within {ms} ms (wrong device or baud rate?)"
    )]
    NoConfigAck { path: String, ms: u64 },
    #[error("the board at {path}: sending TIME")]
    Time {
        path: String,
        #[source]
        source: LinkError,
    },
    #[error("the board at {path}")]
    Board {
        path: String,
        #[source]
        source: ControlError,
    },
    #[error("receiving the control state")]
    Control(#[source] BusError),
    #[error("receiving predictions")]
    Predictions(#[source] BusError),
    #[error("the board reader thread ended unexpectedly")]
    ReaderEnded,
}

/// The board's side of the bus, owned by the reader thread. Fields drop in order: the
/// publisher before its node.
pub struct BoardEvents {
    publisher: Pub<ActuatorEvent>,
    _bus: Bus,
    errors: u64,
}

impl BoardEvents {
    pub fn open() -> Result<Self, BusError> {
        let bus = Bus::open("actuate-board")?;
        let publisher = bus.publisher(&topics::ACTUATOR_EVENTS)?;
        Ok(Self {
            publisher,
            _bus: bus,
            errors: 0,
        })
    }

    pub fn publish(&mut self, ev: &ActuatorEvent) {
        if let Err(e) = self.publisher.send(*ev) {
            self.errors += 1;
            if self.errors == 1 || self.errors.is_multiple_of(100) {
                tracing::warn!(
                    errors = self.errors,
                    error = &e as &dyn std::error::Error,
                    "publishing a board event failed"
                );
            }
        }
    }
}

/// The controller's publications on the bus.
pub struct BusOutputs {
    commands: Pub<AssistCommand>,
    events: Pub<ActuatorEvent>,
    errors: u64,
}

impl BusOutputs {
    /// The commands and events publishers of `bus`.
    pub fn open(bus: &Bus) -> Result<Self, BusError> {
        Ok(Self {
            commands: bus.publisher(&topics::COMMANDS)?,
            events: bus.publisher(&topics::ACTUATOR_EVENTS)?,
            errors: 0,
        })
    }

    fn failed(&mut self, e: &BusError) {
        self.errors += 1;
        if self.errors == 1 || self.errors.is_multiple_of(100) {
            tracing::warn!(
                errors = self.errors,
                error = e as &dyn std::error::Error,
                "publishing failed"
            );
        }
    }
}

impl Outputs for BusOutputs {
    fn command(&mut self, cmd: &AssistCommand) {
        if let Err(e) = self.commands.send(*cmd) {
            self.failed(&e);
        }
    }
    fn event(&mut self, ev: &ActuatorEvent) {
        if let Err(e) = self.events.send(*ev) {
            self.failed(&e);
        }
    }
}

/// What the control loop drives: the controller with its board link, the link's shared state
/// (what the reader thread records) and the controller's bus outputs.
pub struct Drive {
    pub ctl: Controller<BoardWriter<TTYPort>>,
    shared: Arc<LinkShared>,
    out: BusOutputs,
    /// The reader's STATUS count last handed to the controller.
    last_status: u64,
}

impl Drive {
    pub fn new(
        ctl: Controller<BoardWriter<TTYPort>>,
        shared: Arc<LinkShared>,
        out: BusOutputs,
    ) -> Self {
        Self {
            ctl,
            shared,
            out,
            last_status: 0,
        }
    }

    /// Does what is due now ([`Controller::poll`]); a board failure names the board at `path`.
    pub fn poll(&mut self, path: &str) -> Result<(), LiveError> {
        self.ctl
            .poll(clock::now_ns(), &mut self.out)
            .map_err(|source| LiveError::Board {
                path: path.to_string(),
                source,
            })
    }

    /// Hands what the reader thread recorded to the controller: the ACKs it waits for and each
    /// new STATUS.
    pub fn feed_board(&mut self) {
        let now = clock::now_ns();
        for seq in self.ctl.awaited_acks().into_iter().flatten() {
            if let Some(status) = self.shared.ack_status(seq) {
                let rx_no = self.shared.ack_rx_no(seq);
                self.ctl
                    .on_board(now, BoardInput::Ack { seq, status, rx_no }, &mut self.out);
            }
        }
        let n = self.shared.status_count();
        if n != self.last_status
            && let Some(st) = self.shared.board_status()
        {
            self.last_status = n;
            self.ctl
                .on_board(now, BoardInput::Status(st), &mut self.out);
        }
    }

    /// Zero torque first, then the limits: the board must confirm CONFIG (within
    /// [`CONFIG_ACK_TIMEOUT`]); then a few quick clock round trips so that board times map onto
    /// the host clock from the start. Returns when CONFIG was acknowledged.
    pub fn handshake(&mut self, path: &str) -> Result<u64, LiveError> {
        self.ctl.start(clock::now_ns(), &mut self.out);
        let deadline = clock::now_ns() + CONFIG_ACK_TIMEOUT.as_nanos() as u64;
        while !self.ctl.board_configured() {
            self.feed_board();
            self.poll(path)?;
            if self.ctl.board_configured() {
                break;
            }
            if clock::now_ns() >= deadline {
                return Err(LiveError::NoConfigAck {
                    path: path.to_string(),
                    ms: CONFIG_ACK_TIMEOUT.as_millis() as u64,
                });
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        let t_configured = clock::now_ns();
        for _ in 0..3 {
            self.ctl
                .time_round_trip()
                .map_err(|source| LiveError::Time {
                    path: path.to_string(),
                    source,
                })?;
            std::thread::sleep(Duration::from_millis(2));
        }
        Ok(t_configured)
    }

    /// Motors to zero, whatever ended the loop: STOP retried until the board acknowledges it
    /// (then the fail-safe is disarmed) or [`STOP_ACK_TIMEOUT`] passes.
    pub fn final_stop(&mut self, failsafe: &mut FailSafe) {
        self.ctl.shutdown(clock::now_ns(), &mut self.out);
        let deadline = clock::now_ns() + STOP_ACK_TIMEOUT.as_nanos() as u64;
        loop {
            self.feed_board();
            if !self.ctl.stop_pending() {
                tracing::info!("the board acknowledged the final STOP");
                failsafe.disarm();
                return;
            }
            if clock::now_ns() >= deadline {
                tracing::warn!(
                    "no acknowledgement of the final STOP within {} ms",
                    STOP_ACK_TIMEOUT.as_millis()
                );
                return;
            }
            let _ = self.ctl.poll(clock::now_ns(), &mut self.out);
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// The actuator's and the board link's summaries (one log line each).
    pub fn log_summary(&self, board: &ReaderStats, predictors_died: u64) {
        let (ctl, shared, out) = (&self.ctl, &self.shared, &self.out);
        let c = ctl.counters();
        let k = ctl.controller_counters();
        let dropped: Vec<String> = c
            .dropped
            .iter()
            .enumerate()
            .filter(|(_, n)| **n > 0)
            .map(|(i, n)| format!("{}={n}", DROP_REASON_NAMES[i]))
            .collect();
        let safe: Vec<String> = c
            .safe_entries
            .iter()
            .enumerate()
            .filter(|(_, n)| **n > 0)
            .map(|(i, n)| format!("{}={n}", safe_reason::NAMES[i]))
            .collect();
        let w = ctl.link().stats();
        tracing::info!(
            predictions = c.predictions,
            duplicates = c.duplicates,
            late_arrivals = c.late_arrivals,
            out_of_order = c.out_of_order,
            shadow_ignored = c.shadow_ignored,
            standby = c.standby,
            standby_taken = c.standby_taken,
            failovers = c.failovers,
            stale = c.stale,
            future = c.future,
            swing_onsets = c.swing_onsets,
            assists_sent = c.sent,
            late = c.late,
            dropped = c.dropped_total(),
            dropped_by_reason = %dropped.join(","),
            safe_state_entries = %safe.join(","),
            resumes = c.resumes,
            stops = c.stops,
            predictors_died,
            "actuator summary"
        );
        tracing::info!(
            frames_written = w.frames,
            write_errors = k.write_errors,
            publish_errors = out.errors,
            stops_written = k.stops_written,
            stop_retries = k.stop_retries,
            stops_acked = k.stops_acked,
            configs = k.configs_written,
            board_resets = k.board_resets,
            board_faults = k.board_faults,
            acks = board.acks,
            nacks = board.nacks,
            started = board.started,
            done = board.done,
            status_frames = board.status,
            dropped_bytes = board.decoder.dropped_bytes,
            bad_frames = board.decoder.bad_frames(),
            clock_offset_ns = shared.clock_offset().map_or(0, |o| o.0),
            clock_rtt_us = shared.clock_offset().map_or(0, |o| o.1 / 1_000),
            measured_t_dr_ms = shared.measured_t_dr_ns().map_or(0.0, |t| t as f64 / 1e6),
            "board link summary"
        );
    }
}

/// The control loop's stage: the [`Drive`], its inputs, the local e-stop flags (SIGUSR1 /
/// SIGUSR2) and the board reader it watches.
pub struct Live<'a> {
    pub drive: &'a mut Drive,
    pub predictions: &'a Sub<Prediction>,
    pub control: &'a Sub<Control>,
    pub inputs: AnyOf<'a>,
    pub reader: &'a ReaderThread,
    pub estop_requested: Arc<AtomicBool>,
    pub estop_clear: Arc<AtomicBool>,
    /// Use the board's measured response time for the send instants.
    pub adapt_t_dr: bool,
    pub path: &'a str,
    /// Predictor processes whose death iceoryx2 reported.
    pub predictors_died: u64,
}

impl Live<'_> {
    /// The runner's sleeps for this stage: at most [`MAX_WAIT`], down to none (the last
    /// stretch before a send is slept precisely by [`Stage::wait`]).
    pub fn loop_config() -> LoopConfig {
        LoopConfig {
            max_sleep_ns: MAX_WAIT.as_nanos() as u64,
            min_sleep_ns: 0,
            ..LoopConfig::default()
        }
    }
}

impl Stage for Live<'_> {
    type Error = LiveError;

    fn wait(&self, timeout: Duration) -> Result<(), BusError> {
        if timeout > EPOLL_GRANULARITY {
            self.inputs.wait(timeout - EPOLL_GRANULARITY)
        } else {
            clock::sleep_until_ns(clock::now_ns() + timeout.as_nanos() as u64);
            Ok(())
        }
    }

    /// The board first (a reset or fault blocks what follows), then control (an e-stop wins
    /// over anything that arrived with it), then predictions, then what is due.
    fn wake(&mut self, _now: u64) -> Result<(), LiveError> {
        let drive = &mut *self.drive;
        if self.estop_requested.swap(false, Ordering::Relaxed) {
            drive.ctl.local_estop(clock::now_ns(), &mut drive.out);
        }
        if self.estop_clear.swap(false, Ordering::Relaxed) {
            drive.ctl.local_clear();
        }
        if self.adapt_t_dr
            && let Some(t) = drive.shared.measured_t_dr_ns()
        {
            drive.ctl.set_measured_t_dr_ns(t);
        }
        drive.feed_board();
        self.control
            .drain(|c| drive.ctl.on_control(clock::now_ns(), c, &mut drive.out))
            .map_err(LiveError::Control)?;
        let d = self
            .predictions
            .drain(|p| {
                let t_in = clock::now_ns();
                tracing::trace!(frame = p.frame_index, events = p.events, "prediction");
                drive.ctl.on_prediction(t_in, p, &mut drive.out);
            })
            .map_err(LiveError::Predictions)?;
        if d.publishers_died > 0 {
            self.predictors_died += d.publishers_died;
            tracing::warn!("a predictor process died");
        }
        drive.poll(self.path)?;
        if !self.reader.is_running() {
            return Err(LiveError::ReaderEnded);
        }
        Ok(())
    }

    fn next_deadline_ns(&self) -> Option<u64> {
        Some(self.drive.ctl.next_deadline())
    }
}
