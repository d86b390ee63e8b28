//! `exo-actuate`: turns predicted swing onsets into assist commands sent `t_dr` ahead to the
//! exoskeleton's motor board.
//!
//! * subscribes `exo/predictions`, publishes every command written to the board on
//!   `exo/commands` and every host and board event on `exo/actuator-events`;
//! * talks to the board over serial (`--board /dev/ttyUSB0`) or to the built-in emulator on a
//!   pseudo-terminal (`--board emulated`, the default), through the same serial driver;
//! * the control loop blocks in a WaitSet on the prediction listener with a timeout equal to the
//!   time until the next planned send, watchdog check or clock round trip, and sleeps the last
//!   millisecond precisely (epoll rounds up to whole milliseconds);
//! * a reader thread decodes the board's frames and publishes ACKED / NACK / STARTED / DONE
//!   through its own bus node (iceoryx2 ports are `!Send`);
//! * every rule lives in the library's [`Controller`](exo_actuate::Controller); this file opens
//!   the ports and drives it;
//! * SIGINT / SIGTERM (also the supervisor's death, by PR_SET_PDEATHSIG): STOP to the board,
//!   retried until the board ACKs it, then exit 0. A panic or an early error writes STOP too
//!   ([`exo_actuate::failsafe`]); `exo-actuate stop --board DEV` writes STOP straight to a board
//!   (the systemd unit's `ExecStopPost=`, for when the actuator was SIGKILLed). SIGUSR1 is an e-stop (STOP now, latched),
//!   SIGUSR2 releases it. The same e-stop comes as a command through the supervisor
//!   (`exo-ctl estop`, the console's button): the latched `estop` of the control state on
//!   `exo/control`, whose listener wakes the control loop at once. Each such state writes STOP
//!   (again, if latched); only `clear-estop` releases it, SIGUSR2 is ignored meanwhile;
//! * every prediction the scheduler takes (the active one, first per frame) is published as an
//!   `ACTED` event with its predictor, for observers that check "one acted-on prediction per
//!   frame" across swaps and crashes.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};
use clap::{Parser, Subcommand};
use iceoryx2::prelude::CallbackProgression;
use serialport::{ClearBuffer, SerialPort, TTYPort};

use exo_actuate::config::ActuatorConfig;
use exo_actuate::controller::{BoardInput, Controller, Outputs};
use exo_actuate::emulator::{Emulator, EmulatorConfig, EmulatorHandle, Faults};
use exo_actuate::failsafe::{self, FailSafe};
use exo_actuate::link::{self, BoardWriter, LinkShared, ReaderStats};
use exo_actuate::scheduler::{DROP_REASON_NAMES, safe_reason};
use exo_shared::bus::{Bus, BusError, Pub};
use exo_shared::payload::{ActuatorEvent, AssistCommand};
use exo_shared::{clock, logging, ready, shutdown::Shutdown, topics};

/// Longest single wait of the control loop (shutdown and e-stop flags are checked this often).
const MAX_WAIT: Duration = Duration::from_millis(20);
/// epoll waits in whole milliseconds, rounded up: the last stretch before a deadline is slept
/// with clock_nanosleep instead.
const EPOLL_GRANULARITY_NS: u64 = 1_000_000;
/// How long startup waits for the board to acknowledge CONFIG.
const CONFIG_ACK_TIMEOUT: Duration = Duration::from_secs(1);
/// How long shutdown retries the final STOP until the board acknowledges it.
const STOP_ACK_TIMEOUT: Duration = Duration::from_millis(300);

/// Timed assist commands to the exoskeleton board, from predicted swing onsets.
#[derive(Parser, Debug)]
#[command(name = "exo-actuate", version, about, long_about = None)]
struct Args {
    #[command(subcommand)]
    command: Option<Command>,
    /// TOML configuration file; every field is optional (defaults: t_dr_ms = 80,
    /// duration_ms = 100, intensity = 0.6, min_interval_ms = 400, watchdog_ms = 100, ...).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// `emulated` (built-in board on a pseudo-terminal) or the board's serial device.
    #[arg(long, value_name = "emulated|DEVICE", default_value = "emulated")]
    board: String,
    /// Serial baud rate.
    #[arg(long, default_value_t = 115_200)]
    baud: u32,
    /// The board's response time: commands are sent this long before the predicted onset
    /// (overrides `t_dr_ms` of the file).
    #[arg(long, value_name = "MS")]
    t_dr_ms: Option<u32>,
    /// Response time of the emulated board (overrides `[emulated_board] t_dr_ms` of the file;
    /// default: the t_dr in use).
    #[arg(long, value_name = "MS")]
    board_t_dr_ms: Option<u32>,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Write STOP (zero torque) straight to a board and wait for its ACK, without the bus:
    /// the systemd unit's `ExecStopPost=`, for when the actuator could not stop it itself.
    /// Exit 0 when the board acknowledged it, 1 otherwise.
    Stop {
        /// The board's serial device.
        #[arg(long, value_name = "DEVICE")]
        board: String,
        /// Serial baud rate.
        #[arg(long, default_value_t = 115_200)]
        baud: u32,
        /// How long to keep writing STOP until the board acknowledges it.
        #[arg(long, value_name = "MS", default_value_t = 1000)]
        timeout_ms: u64,
    },
}

fn main() -> Result<()> {
    logging::init();
    let args = Args::parse();
    match args.command {
        Some(Command::Stop {
            ref board,
            baud,
            timeout_ms,
        }) => stop_command(board, baud, Duration::from_millis(timeout_ms)),
        None => run(args),
    }
}

fn stop_command(board: &str, baud: u32, timeout: Duration) -> Result<()> {
    let mut port = serialport::new(board, baud)
        .timeout(Duration::from_millis(5))
        .open_native()
        .with_context(|| format!("opening the board's serial port {board} at {baud} baud"))?;
    let r = failsafe::stop_board(&mut port, timeout, Duration::from_millis(20))
        .with_context(|| format!("writing STOP to the board at {board}"))?;
    match r.acked_after {
        Some(t) => {
            tracing::info!(
                written = r.written,
                acked_after_ms = t.as_secs_f64() * 1e3,
                "the board acknowledged STOP"
            );
            Ok(())
        }
        None => bail!(
            "the board at {board} did not acknowledge STOP within {} ms ({} written)",
            timeout.as_millis(),
            r.written
        ),
    }
}

/// The board's side of the bus, owned by the reader thread. Fields drop in order: the
/// publisher before its node.
struct BoardEvents {
    publisher: Pub<ActuatorEvent>,
    _bus: Bus,
    errors: u64,
}

impl BoardEvents {
    fn open() -> Result<Self, BusError> {
        let bus = Bus::open("actuate-board")?;
        let publisher = bus.publisher(&topics::ACTUATOR_EVENTS)?;
        Ok(Self {
            publisher,
            _bus: bus,
            errors: 0,
        })
    }

    fn publish(&mut self, ev: &ActuatorEvent) {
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
struct BusOutputs {
    commands: Pub<AssistCommand>,
    events: Pub<ActuatorEvent>,
    errors: u64,
}

impl BusOutputs {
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

/// Opens the board: the emulator on a pty, or the serial device.
fn open_board(args: &Args, cfg: &ActuatorConfig) -> Result<(Option<EmulatorHandle>, String)> {
    if args.board != "emulated" {
        return Ok((None, args.board.clone()));
    }
    let eb = &cfg.emulated_board;
    let board_t_dr = args.board_t_dr_ms.or(eb.t_dr_ms).unwrap_or(cfg.t_dr_ms);
    let faults = Faults {
        rx_drop_every: eb.rx_drop_every,
        rx_flip_every: eb.rx_flip_every,
        tx_garbage_every: eb.tx_garbage_every,
    };
    let (handle, path) = Emulator::spawn(EmulatorConfig {
        t_dr: Duration::from_millis(u64::from(board_t_dr)),
        status_interval: Duration::from_millis(u64::from(eb.status_interval_ms)),
        battery_mv: u16::try_from(eb.battery_mv).unwrap_or(u16::MAX),
        faults,
        ..EmulatorConfig::default()
    })
    .context("starting the board emulator")?;
    tracing::info!(
        %path,
        board_t_dr_ms = board_t_dr,
        ?faults,
        "emulated board on a pseudo-terminal"
    );
    Ok((Some(handle), path))
}

/// What the control loop drives: the controller with its board link, the link's shared state
/// (what the reader thread records) and the controller's bus outputs.
struct Drive {
    ctl: Controller<BoardWriter<TTYPort>>,
    shared: Arc<LinkShared>,
    out: BusOutputs,
    /// The reader's STATUS count last handed to the controller.
    last_status: u64,
}

impl Drive {
    /// Hands what the reader thread recorded to the controller: the ACKs it waits for and each
    /// new STATUS.
    fn feed_board(&mut self) {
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
    fn handshake(&mut self, path: &str) -> Result<u64> {
        self.ctl.start(clock::now_ns(), &mut self.out);
        let deadline = clock::now_ns() + CONFIG_ACK_TIMEOUT.as_nanos() as u64;
        while !self.ctl.board_configured() {
            self.feed_board();
            self.ctl.poll(clock::now_ns(), &mut self.out)?;
            if self.ctl.board_configured() {
                break;
            }
            if clock::now_ns() >= deadline {
                bail!(
                    "the board at {path} did not acknowledge CONFIG within {} ms (wrong device \
                     or baud rate?)",
                    CONFIG_ACK_TIMEOUT.as_millis()
                );
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        let t_configured = clock::now_ns();
        for _ in 0..3 {
            self.ctl
                .time_round_trip()
                .context("sending TIME to the board")?;
            std::thread::sleep(Duration::from_millis(2));
        }
        Ok(t_configured)
    }

    /// Motors to zero, whatever ended the loop: STOP retried until the board acknowledges it
    /// (then the fail-safe is disarmed) or [`STOP_ACK_TIMEOUT`] passes.
    fn final_stop(&mut self, failsafe: &mut FailSafe) {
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
    fn log_summary(&self, board: &ReaderStats, predictors_died: u64) {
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

fn run(args: Args) -> Result<()> {
    let start_ns = clock::now_ns();
    let mut cfg = match &args.config {
        Some(path) => ActuatorConfig::load(path)?,
        None => ActuatorConfig::default(),
    };
    if let Some(t) = args.t_dr_ms {
        cfg.t_dr_ms = t;
    }
    cfg.validate()
        .context("invalid configuration after the command-line overrides")?;
    tracing::debug!(?cfg, "configuration");

    let shutdown = Shutdown::install().context("installing the SIGINT/SIGTERM handlers")?;
    let estop_requested = Arc::new(AtomicBool::new(false));
    let estop_clear = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGUSR1, estop_requested.clone())
        .context("installing the SIGUSR1 (e-stop) handler")?;
    signal_hook::flag::register(signal_hook::consts::SIGUSR2, estop_clear.clone())
        .context("installing the SIGUSR2 (clear e-stop) handler")?;

    let (emulator, path) = open_board(&args, &cfg)?;
    let port = serialport::new(&path, args.baud)
        .timeout(Duration::from_millis(50))
        .open_native()
        .with_context(|| {
            format!(
                "opening the board's serial port {path} at {} baud",
                args.baud
            )
        })?;
    // From here on, every way out writes STOP: a panic through the hook, an early error when
    // the guard drops, the loop's end through the controller's acknowledged shutdown STOP.
    let mut failsafe = FailSafe::arm(&port).context("arming the fail-safe STOP")?;
    // Bytes the board sent before we listened (heartbeats) are stale.
    let _ = port.clear(ClearBuffer::Input);
    let reader_port = port
        .try_clone_native()
        .with_context(|| format!("cloning the serial port {path} for the reader thread"))?;
    let shared = Arc::new(LinkShared::new());

    let bus = Bus::open("actuate").context("joining the bus")?;
    let predictions = bus.subscriber(&topics::PREDICTIONS)?;
    // The supervisor's control state (e-stop from exo-ctl or the console); the one kept in the
    // service's history may predate this process (see Controller::on_control).
    let control = bus.subscriber_with_history(&topics::CONTROL, 1)?;
    let out = BusOutputs {
        commands: bus.publisher(&topics::COMMANDS)?,
        events: bus.publisher(&topics::ACTUATOR_EVENTS)?,
        errors: 0,
    };
    let reader = link::spawn_reader(Box::new(reader_port), shared.clone(), || {
        BoardEvents::open().map(|mut sink| move |ev: &ActuatorEvent| sink.publish(ev))
    })
    .context("starting the board reader")?;

    let t_bus = clock::now_ns();
    let mut drive = Drive {
        ctl: Controller::new(&cfg, BoardWriter::new(port, shared.clone()), start_ns)?,
        shared: shared.clone(),
        out,
        last_status: 0,
    };
    let t_configured = drive.handshake(&path)?;

    let ws = exo_shared::bus::waitset()?;
    let guard = ws
        .attach_notification(predictions.listener())
        .map_err(|e| anyhow!("attaching the prediction listener to the WaitSet: {e:?}"))?;
    let control_guard = ws
        .attach_notification(control.listener())
        .map_err(|e| anyhow!("attaching the control listener to the WaitSet: {e:?}"))?;
    ready::notify_ready();
    let ms = |a: u64, b: u64| b.saturating_sub(a) as f64 / 1e6;
    let t_ready = clock::now_ns();
    tracing::info!(
        board_and_bus_ms = ms(start_ns, t_bus),
        config_acked_ms = ms(t_bus, t_configured),
        clock_sync_ms = ms(t_configured, t_ready),
        "ready {:.1} ms after the start",
        ms(start_ns, t_ready)
    );
    tracing::info!(
        t_dr_ms = cfg.t_dr_ms,
        adapt_t_dr = cfg.adapt_t_dr,
        duration_ms = cfg.duration_ms,
        intensity = %cfg.intensity,
        "exo-actuate ready"
    );

    let mut predictors_died = 0u64;
    let result: Result<()> = loop {
        if shutdown.requested() {
            break Ok(());
        }
        if estop_requested.swap(false, Ordering::Relaxed) {
            drive.ctl.local_estop(clock::now_ns(), &mut drive.out);
        }
        if estop_clear.swap(false, Ordering::Relaxed) {
            drive.ctl.local_clear();
        }
        if cfg.adapt_t_dr
            && let Some(t) = shared.measured_t_dr_ns()
        {
            drive.ctl.set_measured_t_dr_ns(t);
        }

        let now = clock::now_ns();
        let deadline = drive
            .ctl
            .next_deadline()
            .min(now + MAX_WAIT.as_nanos() as u64);
        if deadline > now {
            let remaining = deadline - now;
            if remaining > EPOLL_GRANULARITY_NS {
                let timeout = Duration::from_nanos(remaining - EPOLL_GRANULARITY_NS);
                if let Err(e) = ws.wait_and_process_once_with_timeout(
                    |id| {
                        if id.has_event_from(&guard) {
                            tracing::trace!("predictions waiting");
                        }
                        if id.has_event_from(&control_guard) {
                            tracing::trace!("control state waiting");
                        }
                        CallbackProgression::Continue
                    },
                    timeout,
                ) {
                    break Err(anyhow!("waiting for predictions failed: {e:?}"));
                }
            } else {
                clock::sleep_until_ns(deadline);
            }
        }

        // The board first (a reset or fault blocks what follows), then control (an e-stop wins
        // over anything that arrived with it), then predictions.
        drive.feed_board();
        if let Err(e) = control.drain(|c| drive.ctl.on_control(clock::now_ns(), c, &mut drive.out))
        {
            break Err(anyhow::Error::new(e).context("receiving the control state"));
        }
        match predictions.drain(|p| {
            let t_in = clock::now_ns();
            tracing::trace!(frame = p.frame_index, events = p.events, "prediction");
            drive.ctl.on_prediction(t_in, p, &mut drive.out);
        }) {
            Ok(d) if d.publishers_died > 0 => {
                predictors_died += d.publishers_died;
                tracing::warn!("a predictor process died");
            }
            Ok(_) => {}
            Err(e) => break Err(anyhow::Error::new(e).context("receiving predictions")),
        }
        if let Err(e) = drive.ctl.poll(clock::now_ns(), &mut drive.out) {
            break Err(anyhow::Error::new(e).context(format!("the board at {path}")));
        }
        if !reader.is_running() {
            break Err(anyhow!("the board reader thread ended unexpectedly"));
        }
    };

    // Motors to zero before anything else, whatever ended the loop.
    drive.final_stop(&mut failsafe);
    let board = reader.stop().unwrap_or_default();
    // The fail-safe's STOP (if the final one was not acknowledged) goes out while the board
    // (an emulated one) still listens.
    drop(failsafe);
    drop(emulator);

    drive.log_summary(&board, predictors_died);
    result
}
