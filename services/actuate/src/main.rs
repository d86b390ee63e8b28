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
//! * SIGINT / SIGTERM: STOP to the board, then exit 0. SIGUSR1 is an e-stop (STOP now, latched),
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
use clap::Parser;
use iceoryx2::prelude::CallbackProgression;
use serialport::{ClearBuffer, SerialPort};

use exo_actuate::config::ActuatorConfig;
use exo_actuate::emulator::{Emulator, EmulatorConfig, EmulatorHandle, Faults};
use exo_actuate::link::{self, BoardWriter, LinkError, LinkShared};
use exo_actuate::protocol::{BoardConfig, status};
use exo_actuate::scheduler::{Action, DROP_REASON_NAMES, Scheduler, safe_reason};
use exo_shared::bus::{Bus, BusError, Pub};
use exo_shared::payload::{ActuatorEvent, AssistCommand, actuator_event, flags, role, side};
use exo_shared::{clock, logging, ready, shutdown::Shutdown, topics};

const MS: u64 = 1_000_000;
/// Longest single wait of the control loop (shutdown and e-stop flags are checked this often).
const MAX_WAIT_NS: u64 = 100 * MS;
/// epoll waits in whole milliseconds, rounded up: the last stretch before a deadline is slept
/// with clock_nanosleep instead.
const EPOLL_GRANULARITY_NS: u64 = MS;
/// Consecutive failed writes after which the link counts as lost and the process exits.
const MAX_CONSECUTIVE_WRITE_ERRORS: u32 = 20;
/// How long startup waits for the board to acknowledge CONFIG.
const CONFIG_ACK_TIMEOUT: Duration = Duration::from_secs(1);
/// How long shutdown waits for the board to acknowledge the final STOP.
const STOP_ACK_TIMEOUT: Duration = Duration::from_millis(300);

/// Timed assist commands to the exoskeleton board, from predicted swing onsets.
#[derive(Parser, Debug)]
#[command(name = "exo-actuate", version, about, long_about = None)]
struct Args {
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

fn main() -> Result<()> {
    logging::init();
    let args = Args::parse();
    run(args)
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
                tracing::warn!(errors = self.errors, "publishing a board event failed: {e}");
            }
        }
    }
}

/// Carries out the scheduler's actions: board writes and bus publications.
struct Executor {
    writer: BoardWriter<Box<dyn SerialPort>>,
    commands: Pub<AssistCommand>,
    events: Pub<ActuatorEvent>,
    publish_errors: u64,
    write_errors: u64,
    consecutive_write_errors: u32,
    last_stop_seq: Option<u8>,
}

impl Executor {
    fn run(&mut self, action: Action) {
        match action {
            Action::Assist(mut cmd) => match self.writer.assist(&cmd) {
                Ok(w) => {
                    self.write_ok();
                    cmd.t_written_ns = w.t_written_ns;
                    if let Err(e) = self.commands.send(cmd) {
                        self.publish_failed(&e);
                    }
                    self.publish(ActuatorEvent {
                        cmd_seq: cmd.seq,
                        frame_index: cmd.frame_index,
                        t_host_ns: w.t_written_ns,
                        t_board_ns: 0,
                        t_board_host_ns: 0,
                        kind: actuator_event::SENT,
                        side: cmd.side,
                        status: cmd.flags,
                        _pad: 0,
                        predictor_id: cmd.predictor_id,
                    });
                    tracing::debug!(
                        cmd_seq = cmd.seq,
                        frame = cmd.frame_index,
                        side = side::NAMES.get(cmd.side as usize).copied().unwrap_or("?"),
                        lead_ms = (cmd.t_assist_ns as f64 - w.t_written_ns as f64) / 1e6,
                        late = cmd.flags & flags::LATE != 0,
                        "assist sent"
                    );
                }
                Err(e) => self.write_failed(&e),
            },
            Action::Stop { reason } => match self.writer.stop() {
                Ok(w) => {
                    self.write_ok();
                    self.last_stop_seq = Some(w.seq);
                    self.publish(ActuatorEvent {
                        cmd_seq: 0,
                        frame_index: 0,
                        t_host_ns: w.t_written_ns,
                        t_board_ns: 0,
                        t_board_host_ns: 0,
                        kind: actuator_event::STOPPED,
                        side: u32::MAX,
                        status: reason,
                        _pad: 0,
                        predictor_id: 0,
                    });
                    tracing::info!(reason = reason_name(reason), "STOP sent to the board");
                }
                Err(e) => self.write_failed(&e),
            },
            Action::Event(ev) => {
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
                        tracing::info!("safe state until fresh predictions arrive")
                    }
                    actuator_event::SAFE_STATE if ev.status == safe_reason::SHUTDOWN => {
                        tracing::info!("safe state: shutting down")
                    }
                    actuator_event::SAFE_STATE => {
                        tracing::warn!(reason = reason_name(ev.status), "safe state entered")
                    }
                    actuator_event::RESUMED => tracing::info!(
                        after = reason_name(ev.status),
                        frame = ev.frame_index,
                        "fresh predictions: assisting"
                    ),
                    _ => {}
                }
                self.publish(ev);
            }
        }
    }

    fn publish(&mut self, ev: ActuatorEvent) {
        if let Err(e) = self.events.send(ev) {
            self.publish_failed(&e);
        }
    }

    fn publish_failed(&mut self, e: &BusError) {
        self.publish_errors += 1;
        if self.publish_errors == 1 || self.publish_errors.is_multiple_of(100) {
            tracing::warn!(errors = self.publish_errors, "publishing failed: {e}");
        }
    }

    fn write_ok(&mut self) {
        self.consecutive_write_errors = 0;
    }

    fn write_failed(&mut self, e: &LinkError) {
        self.write_errors += 1;
        self.consecutive_write_errors += 1;
        tracing::error!(errors = self.write_errors, "{e}");
    }
}

fn reason_name(reason: u32) -> &'static str {
    safe_reason::NAMES
        .get(reason as usize)
        .copied()
        .unwrap_or("?")
}

fn run(args: Args) -> Result<()> {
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

    // The board: emulated on a pty, or a real serial device, opened by the same driver.
    let (emulator, path): (Option<EmulatorHandle>, String) = if args.board == "emulated" {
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
        (Some(handle), path)
    } else {
        (None, args.board.clone())
    };
    let port = serialport::new(&path, args.baud)
        .timeout(Duration::from_millis(50))
        .open()
        .with_context(|| {
            format!(
                "opening the board's serial port {path} at {} baud",
                args.baud
            )
        })?;
    // Bytes the board sent before we listened (heartbeats) are stale.
    let _ = port.clear(ClearBuffer::Input);
    let reader_port = port
        .try_clone()
        .with_context(|| format!("cloning the serial port {path} for the reader thread"))?;
    let shared = Arc::new(LinkShared::new());

    let bus = Bus::open("actuate").context("joining the bus")?;
    let predictions = bus.subscriber(&topics::PREDICTIONS)?;
    // The supervisor's control state: e-stop from exo-ctl or the console (and, for a restarted
    // actuator, the e-stop still latched).
    let control = bus.subscriber_with_history(&topics::CONTROL, 1)?;
    let commands = bus.publisher(&topics::COMMANDS)?;
    let events = bus.publisher(&topics::ACTUATOR_EVENTS)?;
    let reader = link::spawn_reader(reader_port, shared.clone(), || {
        BoardEvents::open().map(|mut sink| move |ev: &ActuatorEvent| sink.publish(ev))
    })
    .context("starting the board reader")?;

    let mut sched = Scheduler::new(&cfg)?;
    let mut exec = Executor {
        writer: BoardWriter::new(port, shared.clone()),
        commands,
        events,
        publish_errors: 0,
        write_errors: 0,
        consecutive_write_errors: 0,
        last_stop_seq: None,
    };

    // Zero torque first, then the limits; the board must confirm them before we are ready.
    sched.start(clock::now_ns(), &mut |a| exec.run(a));
    let board_cfg = BoardConfig {
        watchdog_ms: cfg.board_watchdog_ms as u16,
        max_intensity_permille: cfg.max_intensity_permille(),
        max_duration_ms: cfg.max_duration_ms as u16,
    };
    let w = exec
        .writer
        .config(board_cfg)
        .context("sending CONFIG to the board")?;
    match shared.wait_ack(w.seq, CONFIG_ACK_TIMEOUT) {
        Some(status::OK) => tracing::info!(
            watchdog_ms = board_cfg.watchdog_ms,
            max_intensity_permille = board_cfg.max_intensity_permille,
            max_duration_ms = board_cfg.max_duration_ms,
            "board configured"
        ),
        Some(st) => bail!(
            "the board refused CONFIG {board_cfg:?} with status {} ({st})",
            status::name(st)
        ),
        None => bail!(
            "the board at {path} did not acknowledge CONFIG within {} ms (wrong device or baud \
             rate?)",
            CONFIG_ACK_TIMEOUT.as_millis()
        ),
    }
    // A few quick round trips so that board times map onto the host clock from the start.
    for _ in 0..3 {
        exec.writer.time().context("sending TIME to the board")?;
        std::thread::sleep(Duration::from_millis(2));
    }

    let ws = exo_shared::bus::waitset()?;
    let guard = ws
        .attach_notification(predictions.listener())
        .map_err(|e| anyhow!("attaching the prediction listener to the WaitSet: {e:?}"))?;
    let control_guard = ws
        .attach_notification(control.listener())
        .map_err(|e| anyhow!("attaching the control listener to the WaitSet: {e:?}"))?;
    // What the last control state said about the e-stop (only its 1 → 0 clears one).
    let mut control_estop = false;
    ready::notify_ready();
    tracing::info!(
        t_dr_ms = cfg.t_dr_ms,
        adapt_t_dr = cfg.adapt_t_dr,
        duration_ms = cfg.duration_ms,
        intensity = %cfg.intensity,
        "exo-actuate ready"
    );

    let sync_interval = u64::from(cfg.time_sync_interval_ms) * MS;
    let mut next_sync = clock::now_ns() + sync_interval;
    let mut predictors_died = 0u64;
    let result: Result<()> = loop {
        if shutdown.requested() {
            break Ok(());
        }
        if estop_requested.swap(false, Ordering::Relaxed) {
            tracing::warn!("e-stop (SIGUSR1): motors off, latched until SIGUSR2");
            sched.estop(clock::now_ns(), &mut |a| exec.run(a));
        }
        if estop_clear.swap(false, Ordering::Relaxed) {
            if control_estop {
                // The operator's e-stop (the supervisor's control state) is cleared only by
                // the operator: a local signal must not release it behind the status's back.
                tracing::warn!(
                    "SIGUSR2 ignored: the e-stop is latched by the control state; clear it \
                     with `exo-ctl clear-estop`"
                );
            } else if sched.clear_estop() {
                tracing::info!(
                    resume_after = cfg.resume_after,
                    "e-stop cleared (SIGUSR2): assisting after fresh predictions"
                );
            } else {
                tracing::info!("SIGUSR2 ignored: not e-stopped");
            }
        }
        if cfg.adapt_t_dr
            && let Some(t) = shared.measured_t_dr_ns()
        {
            sched.set_measured_t_dr_ns(t);
        }

        let now = clock::now_ns();
        let deadline = sched
            .next_deadline()
            .unwrap_or(u64::MAX)
            .min(next_sync)
            .min(now + MAX_WAIT_NS);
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

        // Control before predictions: an e-stop wins over anything that arrived with it.
        let mut latest = None;
        if let Err(e) = control.drain(|c| latest = Some(*c)) {
            break Err(anyhow::Error::new(e).context("receiving the control state"));
        }
        if let Some(c) = latest {
            let want = c.estop != 0;
            // Every control state that says e-stop writes STOP again, latched or not (an
            // operator pressing e-stop twice gets STOP twice); only the control state's own
            // 1 → 0 clears it.
            if want {
                tracing::warn!(
                    seq = c.seq,
                    "e-stop (control command): motors off, latched until cleared"
                );
                sched.estop(clock::now_ns(), &mut |a| exec.run(a));
            } else if control_estop && sched.clear_estop() {
                tracing::info!(
                    resume_after = cfg.resume_after,
                    "e-stop cleared (control command): assisting after fresh predictions"
                );
            }
            control_estop = want;
        }

        let mut probe_frame = None;
        match predictions.drain(|p| {
            let t_in = clock::now_ns();
            tracing::trace!(frame = p.frame_index, events = p.events, "prediction");
            sched.on_prediction(t_in, p, &mut |a| exec.run(a));
            if p.flags & flags::PROBE != 0 && p.role == role::ACTIVE {
                probe_frame = Some(p.frame_index);
            }
        }) {
            Ok(d) if d.publishers_died > 0 => {
                predictors_died += d.publishers_died;
                tracing::warn!("a predictor process died");
            }
            Ok(_) => {}
            Err(e) => break Err(anyhow::Error::new(e).context("receiving predictions")),
        }
        sched.poll(clock::now_ns(), &mut |a| exec.run(a));
        if let Some(frame_index) = probe_frame {
            // latency-probe --active: answer a marked prediction with a write to the board
            // (TIME, which changes nothing there) so the chain is timed to the actuator output.
            match exec.writer.time() {
                Ok(w) => {
                    exec.write_ok();
                    exec.publish(ActuatorEvent {
                        cmd_seq: 0,
                        frame_index,
                        t_host_ns: w.t_written_ns,
                        t_board_ns: 0,
                        t_board_host_ns: 0,
                        kind: actuator_event::PROBE_ECHO,
                        side: u32::MAX,
                        status: 0,
                        _pad: 0,
                        predictor_id: 0,
                    });
                }
                Err(e) => exec.write_failed(&e),
            }
        }

        let now = clock::now_ns();
        if now >= next_sync {
            match exec.writer.time() {
                Ok(_) => exec.write_ok(),
                Err(e) => exec.write_failed(&e),
            }
            next_sync += sync_interval;
            if next_sync <= now {
                next_sync = now + sync_interval;
            }
        }
        if exec.consecutive_write_errors >= MAX_CONSECUTIVE_WRITE_ERRORS {
            break Err(anyhow!(
                "the board link at {path} is down: {} consecutive write errors",
                exec.consecutive_write_errors
            ));
        }
        if !reader.is_running() {
            break Err(anyhow!("the board reader thread ended unexpectedly"));
        }
    };

    // Motors to zero before anything else, whatever ended the loop.
    exec.last_stop_seq = None;
    sched.shutdown(clock::now_ns(), &mut |a| exec.run(a));
    match exec
        .last_stop_seq
        .map(|seq| shared.wait_ack(seq, STOP_ACK_TIMEOUT))
    {
        Some(Some(status::OK)) => tracing::info!("the board acknowledged the final STOP"),
        Some(Some(st)) => tracing::warn!(
            status = status::name(st),
            "the board refused the final STOP"
        ),
        Some(None) => tracing::warn!(
            "no acknowledgement of the final STOP within {} ms",
            STOP_ACK_TIMEOUT.as_millis()
        ),
        None => tracing::error!("the final STOP could not be written"),
    }
    let board = reader.stop().unwrap_or_default();
    drop(emulator);

    let c = sched.counters();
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
    let w = exec.writer.stats();
    tracing::info!(
        predictions = c.predictions,
        duplicates = c.duplicates,
        late_arrivals = c.late_arrivals,
        out_of_order = c.out_of_order,
        shadow_ignored = c.shadow_ignored,
        stale = c.stale,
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
        write_errors = exec.write_errors,
        publish_errors = exec.publish_errors,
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
    result
}
