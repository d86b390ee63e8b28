//! `exo-actuate`: turns predicted swing onsets into assist commands sent `t_dr` ahead to the
//! exoskeleton's motor board.
//!
//! * subscribes `exo/predictions`, publishes every command written to the board on
//!   `exo/commands` and every host and board event on `exo/actuator-events`;
//! * talks to the board over serial (`--board /dev/ttyUSB0`) or to the built-in emulator on a
//!   pseudo-terminal (`--board emulated`, the default), through the same serial driver;
//! * the control loop is the shared service runner driving [`exo_actuate::live::Live`]: it
//!   blocks in a WaitSet on the prediction and control listeners with a timeout equal to the
//!   time until the next planned send, watchdog check or clock round trip, and sleeps the last
//!   millisecond precisely (epoll rounds up to whole milliseconds);
//! * a reader thread decodes the board's frames and publishes ACKED / NACK / STARTED / DONE
//!   through its own bus node (iceoryx2 ports are `!Send`);
//! * every rule lives in the library's [`Controller`](exo_actuate::Controller), the live glue
//!   around it in [`exo_actuate::live`]; this file opens the board and the ports and hands them
//!   to the runner;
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
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use serialport::{ClearBuffer, SerialPort};

use exo_actuate::config::ActuatorConfig;
use exo_actuate::controller::Controller;
use exo_actuate::emulator::{Emulator, EmulatorConfig, EmulatorHandle, Faults};
use exo_actuate::failsafe::{self, FailSafe};
use exo_actuate::link::{self, BoardWriter, LinkShared};
use exo_actuate::live::{BoardEvents, BusOutputs, Drive, Live};
use exo_shared::bus::AnyOf;
use exo_shared::payload::ActuatorEvent;
use exo_shared::runner::{self, Service};
use exo_shared::{clock, topics};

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

fn main() -> ExitCode {
    let args = Args::parse();
    runner::main(|| match args.command {
        Some(Command::Stop {
            ref board,
            baud,
            timeout_ms,
        }) => stop_command(board, baud, Duration::from_millis(timeout_ms)),
        None => run(args),
    })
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

fn run(args: Args) -> Result<()> {
    let start_ns = clock::now_ns();
    let svc = Service::start("actuate")?;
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

    let bus = svc.join().context("joining the bus")?;
    let predictions = bus.subscriber(&topics::PREDICTIONS)?;
    // The supervisor's control state (e-stop from exo-ctl or the console); the one kept in the
    // service's history may predate this process (see Controller::on_control).
    let control = bus.subscriber_with_history(&topics::CONTROL, 1)?;
    let out = BusOutputs::open(&bus)?;
    let reader = link::spawn_reader(Box::new(reader_port), shared.clone(), || {
        BoardEvents::open().map(|mut sink| move |ev: &ActuatorEvent| sink.publish(ev))
    })
    .context("starting the board reader")?;

    let t_bus = clock::now_ns();
    let ctl = Controller::new(&cfg, BoardWriter::new(port, shared.clone()), start_ns)?;
    let mut drive = Drive::new(ctl, shared.clone(), out);
    let t_configured = drive.handshake(&path)?;

    let ws = exo_shared::bus::waitset()?;
    let mut live = Live {
        inputs: AnyOf::attach(&ws, &[predictions.listener(), control.listener()])?,
        drive: &mut drive,
        predictions: &predictions,
        control: &control,
        reader: &reader,
        estop_requested,
        estop_clear,
        adapt_t_dr: cfg.adapt_t_dr,
        path: &path,
        predictors_died: 0,
    };
    svc.ready();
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
    let result = svc.run_with(Live::loop_config(), &mut live);
    let predictors_died = live.predictors_died;
    drop(live);

    // Motors to zero before anything else, whatever ended the loop.
    drive.final_stop(&mut failsafe);
    let board = reader.stop().unwrap_or_default();
    // The fail-safe's STOP (if the final one was not acknowledged) goes out while the board
    // (an emulated one) still listens.
    drop(failsafe);
    drop(emulator);

    drive.log_summary(&board, predictors_died);
    result?;
    Ok(())
}
