//! The `exo-actuate` binary with its emulated board, on a bus of its own (unique
//! `EXO_BUS_PREFIX`): readiness, predictions turned into assists, STOP and exit 0 on SIGTERM.
//! Every child is killed and reaped when a test ends, whatever happens.

use std::io::Read;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::os::unix::process::CommandExt;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use bytemuck::Zeroable;

use exo_shared::bus::{Bus, Sub};
use exo_shared::payload::{
    ActuatorEvent, AssistCommand, Control, FRAME_PERIOD_NS, Prediction, actuator_event, event,
    role, stop_cause,
};
use exo_shared::{clock, ready, topics};
use exo_testkit::{BusPrefix, temp_dir, unique_prefix};

const WAIT: Duration = Duration::from_secs(20);

/// A running `exo-actuate`; killed and reaped on drop if still alive.
struct Service {
    child: Option<Child>,
    stderr: Arc<Mutex<String>>,
    reader: Option<std::thread::JoinHandle<()>>,
}

impl Service {
    /// Starts the binary and waits for its readiness line.
    fn start(prefix: &str, extra: &[&str]) -> Self {
        // The readiness pipe is close-on-exec, so that children of tests running in parallel
        // do not inherit it; only this child gets the write end, cleared in `pre_exec`.
        let mut fds = [0i32; 2];
        // SAFETY: `fds` is a valid array of two ints.
        assert_eq!(
            unsafe { libc::pipe2(fds.as_mut_ptr(), libc::O_CLOEXEC) },
            0,
            "pipe2"
        );
        // SAFETY: both descriptors were just created and are owned here only.
        let (rd, wr) = unsafe { (OwnedFd::from_raw_fd(fds[0]), OwnedFd::from_raw_fd(fds[1])) };
        let wr_fd = fds[1];
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_exo-actuate"));
        if !extra.contains(&"--board") {
            cmd.args(["--board", "emulated"]);
        }
        cmd.args(extra)
            .env(exo_shared::bus::PREFIX_ENV, prefix)
            .env(ready::READY_FD_ENV, wr_fd.to_string())
            .env("RUST_LOG", "debug")
            .env("NO_COLOR", "1")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped());
        // SAFETY: only async-signal-safe fcntl between fork and exec.
        unsafe {
            cmd.pre_exec(move || {
                if libc::fcntl(wr_fd, libc::F_SETFD, 0) == -1 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        let mut child = cmd.spawn().expect("spawn exo-actuate");
        drop(wr);
        let stderr = Arc::new(Mutex::new(String::new()));
        let mut pipe = child.stderr.take().unwrap();
        let sink = stderr.clone();
        let reader = std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            while let Ok(n) = pipe.read(&mut buf) {
                if n == 0 {
                    break;
                }
                sink.lock()
                    .unwrap()
                    .push_str(&String::from_utf8_lossy(&buf[..n]));
            }
        });
        let svc = Self {
            child: Some(child),
            stderr,
            reader: Some(reader),
        };
        let line = read_ready_line(rd);
        assert!(
            line.starts_with("ready "),
            "no readiness line within {WAIT:?} (got {line:?}); stderr:\n{}",
            svc.stderr()
        );
        svc
    }

    fn pid(&self) -> i32 {
        self.child.as_ref().unwrap().id() as i32
    }

    fn signal(&self, sig: i32) {
        // SAFETY: plain kill(2) on our own child.
        assert_eq!(unsafe { libc::kill(self.pid(), sig) }, 0);
    }

    /// Waits for the child to exit.
    fn wait(&mut self) -> ExitStatus {
        let deadline = Instant::now() + WAIT;
        let child = self.child.as_mut().unwrap();
        loop {
            if let Some(status) = child.try_wait().expect("try_wait") {
                self.child = None;
                if let Some(r) = self.reader.take() {
                    let _ = r.join();
                }
                return status;
            }
            assert!(
                Instant::now() < deadline,
                "exo-actuate did not exit within {WAIT:?}"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn stderr(&self) -> String {
        self.stderr.lock().unwrap().clone()
    }
}

impl Drop for Service {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Reads the readiness line, giving up after [`WAIT`] or when the child closes the pipe.
fn read_ready_line(rd: OwnedFd) -> String {
    let fd = rd.as_raw_fd();
    let deadline = Instant::now() + WAIT;
    let mut file = std::fs::File::from(rd);
    let mut line = Vec::new();
    while !line.ends_with(b"\n") {
        let left = deadline
            .saturating_duration_since(Instant::now())
            .as_millis() as i32;
        if left == 0 {
            break;
        }
        let mut pfd = libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        };
        // SAFETY: one valid pollfd.
        if unsafe { libc::poll(&mut pfd, 1, left) } <= 0 {
            break;
        }
        let mut buf = [0u8; 64];
        match file.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => line.extend_from_slice(&buf[..n]),
        }
    }
    String::from_utf8_lossy(&line).into_owned()
}

/// A control state stamped now (the supervisor's, right after a spawn).
fn current_control(estop: u32) -> Control {
    let mut c = Control::zeroed();
    c.seq = 1;
    c.t_ns = clock::now_ns();
    c.estop = estop;
    c
}

fn drain<T: exo_shared::bus::Payload>(sub: &Sub<T>, out: &mut Vec<T>) {
    sub.drain(|x| out.push(*x)).expect("drain");
}

#[test]
fn help_works() {
    let out = Command::new(env!("CARGO_BIN_EXE_exo-actuate"))
        .arg("--help")
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("stop"),
        "no stop subcommand in --help:\n{text}"
    );
    let out = Command::new(env!("CARGO_BIN_EXE_exo-actuate"))
        .args(["stop", "--help"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let sub = String::from_utf8_lossy(&out.stdout);
    assert!(
        sub.contains("--board") && sub.contains("--timeout-ms"),
        "{sub}"
    );
    for flag in [
        "--config",
        "--board",
        "--baud",
        "--t-dr-ms",
        "--board-t-dr-ms",
    ] {
        assert!(text.contains(flag), "{flag} missing from --help:\n{text}");
    }
}

#[test]
fn bad_configuration_is_refused_with_the_field_name() {
    let dir = temp_dir("actuate");
    let path = dir.join("bad.toml");
    std::fs::write(&path, "intensity = 3.0\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_exo-actuate"))
        .arg("--config")
        .arg(&path)
        .env(exo_shared::bus::PREFIX_ENV, unique_prefix())
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("intensity"), "{err}");
}

#[test]
fn the_emulated_board_takes_its_settings_from_the_config_file() {
    let dir = temp_dir("actuate");
    let path = dir.join("board.toml");
    // STATUS at 50 Hz instead of 10 Hz, and garbage before every second frame to the host.
    std::fs::write(
        &path,
        "[emulated_board]\nstatus_interval_ms = 20\ntx_garbage_every = 2\n",
    )
    .unwrap();
    let prefix = BusPrefix::new();
    let mut svc = Service::start(&prefix, &["--config", path.to_str().unwrap()]);
    std::thread::sleep(Duration::from_millis(1500));
    svc.signal(libc::SIGTERM);
    let status = svc.wait();
    let log = svc.stderr();
    assert!(status.success(), "exit {status:?}; stderr:\n{log}");
    let summary = log
        .lines()
        .find(|l| l.contains("board link summary"))
        .unwrap_or_else(|| panic!("no link summary:\n{log}"));
    let field = |name: &str| -> u64 {
        summary
            .split_whitespace()
            .find_map(|w| w.strip_prefix(&format!("{name}=")))
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("no {name} in {summary}"))
    };
    // 1.5 s at 50 Hz is ~75 STATUS frames (10 Hz would give ~15).
    assert!(field("status_frames") >= 30, "{summary}");
    assert!(field("dropped_bytes") > 0, "{summary}");
    assert!(log.contains("tx_garbage_every: 2"), "{log}");

    // A bad value in the table is named with its table.
    std::fs::write(&path, "[emulated_board]\nstatus_interval_ms = 0\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_exo-actuate"))
        .arg("--config")
        .arg(&path)
        .env(exo_shared::bus::PREFIX_ENV, unique_prefix())
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("emulated_board.status_interval_ms"), "{err}");
}

#[test]
fn sigterm_sends_stop_and_exits_zero() {
    let prefix = BusPrefix::new();
    let mut svc = Service::start(&prefix, &[]);
    let bus = Bus::open_with_prefix("test-observer", &prefix).unwrap();
    let events = bus.observer(&topics::ACTUATOR_EVENTS, 64).unwrap();
    std::thread::sleep(Duration::from_millis(200));
    let t_signal = clock::now_ns();
    svc.signal(libc::SIGTERM);
    let status = svc.wait();
    let log = svc.stderr();
    assert!(status.success(), "exit {status:?}; stderr:\n{log}");
    assert!(log.contains("STOP sent to the board"), "{log}");
    assert!(
        log.contains("the board acknowledged the final STOP"),
        "{log}"
    );
    let mut evs = Vec::new();
    drain(&events, &mut evs);
    let stopped: Vec<&ActuatorEvent> = evs
        .iter()
        .filter(|e| e.kind == actuator_event::STOPPED)
        .collect();
    let shutdown_stop = stopped
        .iter()
        .find(|e| e.status == stop_cause::SHUTDOWN)
        .unwrap_or_else(|| panic!("no STOPPED(shutdown) event: {evs:?}"));
    let acked = evs
        .iter()
        .find(|e| e.kind == actuator_event::STOP_ACKED && e.status == stop_cause::SHUTDOWN)
        .unwrap_or_else(|| panic!("no STOP_ACKED(shutdown) event: {evs:?}"));
    println!(
        "SIGTERM -> STOP written: {:.1} ms, -> board ACK read: {:.1} ms",
        (shutdown_stop.t_host_ns - t_signal) as f64 / 1e6,
        (acked.t_host_ns - t_signal) as f64 / 1e6
    );
    // The board acknowledged it (the reader thread publishes ACKED for STOP).
    assert!(
        evs.iter()
            .any(|e| e.kind == actuator_event::ACKED && e.cmd_seq == 0),
        "{evs:?}"
    );
}

#[test]
fn predictions_become_timed_assists() {
    let prefix = BusPrefix::new();
    let mut svc = Service::start(&prefix, &["--t-dr-ms", "60"]);
    let bus = Bus::open_with_prefix("test-predictor", &prefix).unwrap();
    let publisher = bus.publisher(&topics::PREDICTIONS).unwrap();
    let events = bus.observer(&topics::ACTUATOR_EVENTS, 256).unwrap();
    let commands = bus.observer(&topics::COMMANDS, 16).unwrap();
    // What the supervisor does right after every spawn: the current control state.
    let control = bus.publisher(&topics::CONTROL).unwrap();
    control.send(current_control(0)).unwrap();

    // 100 Hz predictions, a left swing onset predicted every 50 frames (500 ms, above the
    // 400 ms rate limit), 200 ms ahead; each prediction is also published a second time, as by a
    // second predictor during a live swap. A loaded machine may stall this loop long enough for
    // the actuator's watchdog to drop an onset (that is its job), so the stream goes on until one
    // assist has completed, up to 10 s.
    let start = clock::now_ns();
    let mut evs = Vec::new();
    let mut cmds = Vec::new();
    let mut onsets = Vec::new();
    let mut published = 0u64;
    let mut done_at = None;
    for k in 0..1000u64 {
        let t_frame = start + k * FRAME_PERIOD_NS;
        clock::sleep_until_ns(t_frame + 5_000_000);
        let mut p = Prediction::zeroed();
        p.frame_index = t_frame / FRAME_PERIOD_NS;
        p.t_frame_ns = t_frame;
        p.horizon = 20;
        p.t_target_ns = t_frame + 20 * FRAME_PERIOD_NS;
        p.predictor_id = 1;
        p.role = role::ACTIVE;
        if k % 50 == 20 {
            p.events = event::SWING_ONSET_LEFT;
            onsets.push((p.frame_index, p.t_target_ns));
        }
        publisher.send(p).unwrap();
        p.predictor_id = 2;
        publisher.send(p).unwrap();
        published += 1;
        drain(&events, &mut evs);
        drain(&commands, &mut cmds);
        if done_at.is_none() && evs.iter().any(|e| e.kind == actuator_event::DONE) {
            done_at = Some(k);
        }
        if done_at.is_some_and(|d| k >= d + 10) {
            break;
        }
    }
    svc.signal(libc::SIGINT);
    let status = svc.wait();
    let log = svc.stderr();
    assert!(status.success(), "exit {status:?}; stderr:\n{log}");
    drain(&events, &mut evs);
    drain(&commands, &mut cmds);

    let kinds: Vec<&str> = evs
        .iter()
        .map(|e| actuator_event::NAMES[e.kind as usize])
        .collect();
    assert!(!cmds.is_empty(), "no command: events {kinds:?}\n{log}");
    for c in &cmds {
        let &(_, t_target) = onsets
            .iter()
            .find(|(f, _)| *f == c.frame_index)
            .unwrap_or_else(|| panic!("command for a frame without onset: {c:?}"));
        assert_eq!(c.side, 0);
        assert_eq!(c.predictor_id, 1, "the first prediction of a frame wins");
        assert_eq!(c.t_assist_ns, t_target);
        assert_eq!(c.t_send_planned_ns, t_target - 60_000_000);
        assert!(c.t_written_ns >= c.t_send_planned_ns, "never early");
        assert_eq!(c.duration_ms, 100);
    }
    // The command whose assist completed has the whole chain of events.
    let done = evs
        .iter()
        .find(|e| e.kind == actuator_event::DONE)
        .unwrap_or_else(|| panic!("no DONE: {kinds:?}\n{log}"));
    let c: &AssistCommand = cmds
        .iter()
        .find(|c| c.seq == done.cmd_seq)
        .expect("DONE names a published command");
    for kind in [
        actuator_event::RESUMED,
        actuator_event::SENT,
        actuator_event::ACKED,
        actuator_event::STARTED,
    ] {
        assert!(
            evs.iter()
                .any(|e| e.kind == kind && (kind == actuator_event::RESUMED || e.cmd_seq == c.seq)),
            "no {} event for command {}: {kinds:?}\n{log}",
            actuator_event::NAMES[kind as usize],
            c.seq
        );
    }
    let started = evs
        .iter()
        .find(|e| e.kind == actuator_event::STARTED && e.cmd_seq == c.seq)
        .unwrap();
    assert_ne!(
        started.t_board_host_ns, 0,
        "board time mapped onto the host clock"
    );
    assert!(
        log.contains(&format!("duplicates={published}")),
        "{published} duplicates expected:\n{log}"
    );
}

#[test]
fn estop_stop_is_acknowledged_through_a_board_link_that_drops_bytes() {
    // The board loses every 23rd byte from the host and sends garbage before every 3rd frame:
    // about one STOP (7 bytes) in three is lost, and must be written again until the board
    // ACKs one (10 rounds: without the retry, one of them fails with p > 0.97).
    let dir = temp_dir("actuate");
    let path = dir.join("lossy.toml");
    std::fs::write(
        &path,
        "[emulated_board]\nrx_drop_every = 23\ntx_garbage_every = 3\n",
    )
    .unwrap();
    let prefix = BusPrefix::new();
    let mut svc = Service::start(&prefix, &["--config", path.to_str().unwrap()]);
    let bus = Bus::open_with_prefix("test-supervisor", &prefix).unwrap();
    let events = bus.observer(&topics::ACTUATOR_EVENTS, 4096).unwrap();
    let control = bus.publisher(&topics::CONTROL).unwrap();
    control.send(current_control(0)).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let mut evs = Vec::new();
    drain(&events, &mut evs);
    evs.clear();
    let mut times = Vec::new();
    for round in 0..10u64 {
        let t_estop = clock::now_ns();
        let mut c = current_control(1);
        c.seq = 2 + 2 * round;
        control.send(c).unwrap();
        let deadline = Instant::now() + Duration::from_secs(5);
        let acked = loop {
            drain(&events, &mut evs);
            if let Some(a) = evs.iter().find(|e| {
                e.kind == actuator_event::STOP_ACKED
                    && e.status == stop_cause::ESTOP
                    && e.t_host_ns >= t_estop
            }) {
                break *a;
            }
            assert!(
                Instant::now() < deadline,
                "no STOP_ACKED(e-stop) within 5 s (round {round}): {:?}\n{}",
                evs.iter().rev().take(10).collect::<Vec<_>>(),
                svc.stderr()
            );
            std::thread::sleep(Duration::from_millis(2));
        };
        let stopped = evs
            .iter()
            .find(|e| {
                e.kind == actuator_event::STOPPED
                    && e.status == stop_cause::ESTOP
                    && e.t_host_ns >= t_estop
            })
            .expect("STOPPED(e-stop) before its ACK");
        assert!(stopped.t_host_ns <= acked.t_host_ns);
        times.push((
            (stopped.t_host_ns - t_estop) as f64 / 1e6,
            (acked.t_host_ns - t_estop) as f64 / 1e6,
        ));
        evs.clear();
        let mut c = current_control(0);
        c.seq = 3 + 2 * round;
        control.send(c).unwrap();
        std::thread::sleep(Duration::from_millis(100));
    }
    svc.signal(libc::SIGTERM);
    let status = svc.wait();
    let log = svc.stderr();
    assert!(status.success(), "exit {status:?}; stderr:\n{log}");
    let summary = log
        .lines()
        .find(|l| l.contains("board link summary"))
        .unwrap_or_default()
        .to_string();
    println!("e-stop published -> STOPPED / STOP_ACKED (ms), lossy link: {times:?}");
    println!("{summary}");
    assert!(summary.contains("dropped_bytes"), "{log}");
}

/// Feeds `n` fresh 100 Hz predictions without events (keeps the watchdog quiet).
fn feed(publisher: &exo_shared::bus::Pub<Prediction>, n: u64) {
    for _ in 0..n {
        let t_frame = clock::now_ns();
        let mut p = Prediction::zeroed();
        p.frame_index = t_frame / FRAME_PERIOD_NS;
        p.t_frame_ns = t_frame;
        p.horizon = 20;
        p.t_target_ns = t_frame + 20 * FRAME_PERIOD_NS;
        p.predictor_id = 1;
        p.role = role::ACTIVE;
        publisher.send(p).unwrap();
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn a_board_reset_or_fault_stops_the_motors_and_a_reset_board_is_configured_again() {
    use exo_actuate::emulator::{Emulator, EmulatorConfig};
    use exo_actuate::protocol::fault_bits;
    let (emu, path) = Emulator::spawn(EmulatorConfig::default()).unwrap();
    let prefix = BusPrefix::new();
    let mut svc = Service::start(&prefix, &["--board", &path]);
    let bus = Bus::open_with_prefix("test-supervisor", &prefix).unwrap();
    let events = bus.observer(&topics::ACTUATOR_EVENTS, 4096).unwrap();
    let control = bus.publisher(&topics::CONTROL).unwrap();
    let predictions = bus.publisher(&topics::PREDICTIONS).unwrap();
    control.send(current_control(0)).unwrap();
    feed(&predictions, 20);
    let mut evs = Vec::new();
    drain(&events, &mut evs);
    assert!(
        evs.iter().any(|e| e.kind == actuator_event::RESUMED),
        "not assisting: {evs:?}\n{}",
        svc.stderr()
    );
    assert_eq!(emu.stats().configs, 1);

    // Reset: BOARD_RESET, a STOP, CONFIG again before assisting resumes.
    let t_reset = clock::now_ns();
    emu.reset();
    let deadline = Instant::now() + WAIT;
    while emu.stats().configs < 2 {
        feed(&predictions, 1);
        assert!(
            Instant::now() < deadline,
            "no second CONFIG\n{}",
            svc.stderr()
        );
    }
    feed(&predictions, 10);
    drain(&events, &mut evs);
    let reset = *evs
        .iter()
        .find(|e| e.kind == actuator_event::BOARD_RESET && e.t_host_ns >= t_reset)
        .unwrap_or_else(|| panic!("no BOARD_RESET: {evs:?}\n{}", svc.stderr()));
    let t_stop = emu
        .stop_log()
        .into_iter()
        .find(|&t| t >= t_reset)
        .expect("a STOP after the reset");
    assert!(
        evs.iter()
            .any(|e| e.kind == actuator_event::RESUMED && e.t_host_ns > reset.t_host_ns),
        "assisting again after the new CONFIG: {evs:?}"
    );
    println!(
        "board reset -> BOARD_RESET: {:.1} ms, -> STOP at the board: {:.1} ms",
        (reset.t_host_ns - t_reset) as f64 / 1e6,
        (t_stop - t_reset) as f64 / 1e6
    );

    // A latched fault: BOARD_FAULT and a STOP; no resume while it lasts.
    let t_fault = clock::now_ns();
    emu.set_latched_faults(fault_bits::OVERTEMP);
    feed(&predictions, 40);
    drain(&events, &mut evs);
    let fault = *evs
        .iter()
        .find(|e| e.kind == actuator_event::BOARD_FAULT && e.t_host_ns >= t_fault)
        .unwrap_or_else(|| panic!("no BOARD_FAULT: {evs:?}\n{}", svc.stderr()));
    assert!(
        !evs.iter()
            .any(|e| e.kind == actuator_event::RESUMED && e.t_host_ns > fault.t_host_ns),
        "resumed during the fault"
    );
    let t_stop = emu
        .stop_log()
        .into_iter()
        .find(|&t| t >= t_fault)
        .expect("a STOP after the fault");
    println!(
        "board fault -> BOARD_FAULT: {:.1} ms, -> STOP at the board: {:.1} ms",
        (fault.t_host_ns - t_fault) as f64 / 1e6,
        (t_stop - t_fault) as f64 / 1e6
    );
    emu.set_latched_faults(0);
    feed(&predictions, 30);
    drain(&events, &mut evs);
    assert!(
        evs.iter()
            .any(|e| e.kind == actuator_event::RESUMED && e.t_host_ns > fault.t_host_ns),
        "not resumed after the fault cleared"
    );
    svc.signal(libc::SIGTERM);
    let status = svc.wait();
    assert!(status.success(), "{status:?}\n{}", svc.stderr());
}

#[test]
fn stop_subcommand_names_a_missing_board_device() {
    let out = Command::new(env!("CARGO_BIN_EXE_exo-actuate"))
        .args([
            "stop",
            "--board",
            "/dev/exo-no-such-board",
            "--timeout-ms",
            "100",
        ])
        .env("NO_COLOR", "1")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/dev/exo-no-such-board"), "{err}");
}
