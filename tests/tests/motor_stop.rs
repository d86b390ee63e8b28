//! The motor stops, whatever dies: the shipped systemd unit's kill order replayed against the
//! emulated board.
//!
//! The board emulator runs in this test process (not inside `exo-actuate`), so its motor log
//! outlives the actuator: the real `exo-supervisor` runs a pipeline of `exo-actuate --board
//! <pty>`, the test SIGKILLs the supervisor as a crash would, then does what systemd does after
//! the main process of `deploy/systemd/exo-supervisor.service` died, read from the unit file
//! itself (`KillMode=`, `TimeoutStopSec=`, `ExecStopPost=`): with `mixed`, SIGKILL to every
//! process left in the unit at once; with `control-group`, SIGTERM to all of them, SIGKILL after
//! the timeout; then the `ExecStopPost=` commands. The board must have received a STOP after
//! the crash and before the actuator was gone.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use exo_actuate::emulator::{Emulator, EmulatorConfig, EmulatorHandle};
use exo_shared::clock;
use exo_tests::pipelines::{self, Svc};
use exo_tests::*;

/// What the test needs of the unit's `[Service]` section.
#[derive(Debug)]
struct Unit {
    kill_mode: String,
    timeout_stop: Duration,
    send_sigkill: bool,
    exec_stop_post: Vec<String>,
}

fn unit_file() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/systemd/exo-supervisor.service")
}

fn parse_unit(path: &Path) -> Unit {
    let text = std::fs::read_to_string(path).unwrap();
    // systemd's defaults
    let mut u = Unit {
        kill_mode: "control-group".into(),
        timeout_stop: Duration::from_secs(90),
        send_sigkill: true,
        exec_stop_post: Vec::new(),
    };
    let mut in_service = false;
    for line in text.lines().map(str::trim) {
        if line.starts_with('[') {
            in_service = line == "[Service]";
            continue;
        }
        if !in_service || line.starts_with('#') {
            continue;
        }
        let Some((k, v)) = line.split_once('=') else {
            continue;
        };
        match k.trim() {
            "KillMode" => u.kill_mode = v.trim().into(),
            "TimeoutStopSec" => {
                u.timeout_stop = Duration::from_secs(v.trim().parse().expect("TimeoutStopSec"))
            }
            "SendSIGKILL" => u.send_sigkill = v.trim() == "yes",
            "ExecStopPost" => u.exec_stop_post.push(v.trim().into()),
            _ => {}
        }
    }
    u
}

/// Whether `pid` is gone (or a zombie nobody reaped yet: it runs no code any more).
fn dead(pid: i32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Err(_) => true,
        Ok(s) => s
            .rsplit_once(") ")
            .is_some_and(|(_, rest)| rest.starts_with('Z') || rest.starts_with('X')),
    }
}

fn signal_all(pids: &[i32], sig: i32) {
    for &p in pids {
        // SAFETY: plain kill(2) of the test's own processes.
        unsafe { libc::kill(p, sig) };
    }
}

/// Waits until every pid is dead; returns when the last one was seen dead.
fn wait_dead(pids: &[i32], timeout: Duration) -> Option<u64> {
    let end = Instant::now() + timeout;
    loop {
        if pids.iter().all(|&p| dead(p)) {
            return Some(clock::now_ns());
        }
        if Instant::now() >= end {
            return None;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// Runs one `ExecStopPost=` line with the installed paths mapped onto this build and board.
fn exec_stop_post(line: &str, board: &str, log: &Path) -> std::process::ExitStatus {
    let line = line.trim_start_matches(['-', '@', '+', '!']);
    let mut words = line.split_whitespace().map(|w| match w {
        "/dev/exo/board" => board.to_string(),
        w => w.to_string(),
    });
    let program = words.next().expect("a command");
    let name = Path::new(&program).file_name().unwrap().to_string_lossy();
    let out = std::fs::File::create(log).unwrap();
    let err = out.try_clone().unwrap();
    std::process::Command::new(bin(&name))
        .args(words)
        .env("RUST_LOG", "info")
        .stdout(out)
        .stderr(err)
        .status()
        .unwrap()
}

/// Removes the bus files of a prefix when dropped (SIGKILLed processes leave theirs).
struct BusCleanup(String);

impl Drop for BusCleanup {
    fn drop(&mut self) {
        let _ = eventually(Duration::from_secs(5), || {
            processes_on_bus(&self.0).is_empty().then_some(())
        });
        remove_bus_files(&self.0);
    }
}

/// Fields drop in order: the supervisor (killed if alive) before the emulator, the bus files
/// last.
struct Rig {
    supervisor: Proc,
    emu: EmulatorHandle,
    path: String,
    prefix: String,
    dir: TempDir,
    _cleanup: BusCleanup,
}

fn start(tag: &str) -> Rig {
    let dir = temp_dir(tag);
    let prefix = unique_prefix();
    let (emu, path) = Emulator::spawn(EmulatorConfig::default()).unwrap();
    let services = [Svc {
        name: "actuate",
        command: "exo-actuate",
        args: &["--board", &path],
        more: "",
    }];
    let pipeline = pipelines::write(&dir, &prefix, &services, "");
    let supervisor = Proc::spawn(
        "exo-supervisor",
        &["--pipeline", pipeline.to_str().unwrap()],
        &prefix,
        &dir.join("supervisor.log"),
    );
    let rig = Rig {
        supervisor,
        emu,
        path,
        _cleanup: BusCleanup(prefix.clone()),
        prefix,
        dir,
    };
    let ready = eventually(Duration::from_secs(20), || {
        read(&rig.dir.join("logs/actuate.log"))
            .contains("exo-actuate ready")
            .then_some(())
    });
    assert!(
        ready.is_some(),
        "the actuator did not start:\n{}\n{}",
        read(&rig.dir.join("supervisor.log")),
        read(&rig.dir.join("logs/actuate.log"))
    );
    rig
}

#[test]
fn stop_reaches_the_board_before_the_actuator_dies_when_the_supervisor_crashes_under_the_unit() {
    let unit = parse_unit(&unit_file());
    let mut rig = start("motor-stop-unit");
    let sup = rig.supervisor.pid();
    let actuators: Vec<i32> = processes_on_bus(&rig.prefix)
        .into_iter()
        .filter(|&p| p != sup)
        .collect();
    assert!(!actuators.is_empty(), "no actuator process");
    std::thread::sleep(Duration::from_millis(300));

    // The crash, and what systemd does as soon as it sees the main process gone (its SIGCHLD
    // handling takes well under a millisecond: modelled as no delay at all).
    let t_kill = clock::now_ns();
    rig.supervisor.signal(libc::SIGKILL);
    let t_dead = match unit.kill_mode.as_str() {
        "mixed" => {
            signal_all(&actuators, libc::SIGKILL);
            wait_dead(&actuators, Duration::from_secs(5))
        }
        "control-group" => {
            signal_all(&actuators, libc::SIGTERM);
            wait_dead(&actuators, unit.timeout_stop).or_else(|| {
                assert!(unit.send_sigkill, "processes left after the stop timeout");
                signal_all(&actuators, libc::SIGKILL);
                wait_dead(&actuators, Duration::from_secs(5))
            })
        }
        "process" | "none" => wait_dead(&actuators, Duration::from_secs(5)),
        other => panic!("unknown KillMode={other}"),
    }
    .expect("the actuator did not end");
    let _ = rig.supervisor.wait_timeout(Duration::from_secs(5));
    for (i, line) in unit.exec_stop_post.iter().enumerate() {
        let log = rig.dir.join(format!("exec-stop-post-{i}.log"));
        let st = exec_stop_post(line, &rig.path, &log);
        assert!(st.success(), "ExecStopPost={line}: {st:?}\n{}", read(&log));
    }

    let stops = rig.emu.stop_log();
    let first_after = stops.iter().copied().find(|&t| t >= t_kill);
    let log = read(&rig.dir.join("logs/actuate.log"));
    let Some(t_stop) = first_after else {
        panic!(
            "no STOP reached the board after the supervisor's death (KillMode={}): {stops:?}\n{log}",
            unit.kill_mode
        );
    };
    println!(
        "supervisor SIGKILL -> STOP at the board: {:.1} ms; -> actuator gone: {:.1} ms \
         (KillMode={})",
        (t_stop - t_kill) as f64 / 1e6,
        (t_dead - t_kill) as f64 / 1e6,
        unit.kill_mode
    );
    assert!(
        t_stop <= t_dead,
        "the STOP came {:.1} ms after the actuator was gone (ExecStopPost's), not first: {log}",
        (t_stop - t_dead) as f64 / 1e6
    );
    assert_eq!(rig.emu.snapshot().torque_permille, [0, 0]);
    let gone = eventually(Duration::from_secs(5), || {
        processes_on_bus(&rig.prefix).is_empty().then_some(())
    });
    assert!(gone.is_some(), "{:?}", processes_on_bus(&rig.prefix));
}

#[test]
fn stop_subcommand_zeroes_a_board_whose_actuator_was_sigkilled() {
    let mut rig = start("motor-stop-post");
    let sup = rig.supervisor.pid();
    let actuators: Vec<i32> = processes_on_bus(&rig.prefix)
        .into_iter()
        .filter(|&p| p != sup)
        .collect();
    // Everything SIGKILLed at once (the OOM killer, a hang past TimeoutStopSec).
    signal_all(&actuators, libc::SIGKILL);
    rig.supervisor.signal(libc::SIGKILL);
    let _ = rig.supervisor.wait_timeout(Duration::from_secs(5));
    let t_dead = wait_dead(&actuators, Duration::from_secs(5)).expect("actuator gone");
    let unit = parse_unit(&unit_file());
    assert!(
        !unit.exec_stop_post.is_empty(),
        "the unit has no ExecStopPost= that writes STOP"
    );
    let log = rig.dir.join("exec-stop-post.log");
    let st = exec_stop_post(&unit.exec_stop_post[0], &rig.path, &log);
    assert!(st.success(), "{st:?}\n{}", read(&log));
    let stops = rig.emu.stop_log();
    let t_stop = stops
        .iter()
        .copied()
        .find(|&t| t >= t_dead)
        .unwrap_or_else(|| panic!("no STOP from ExecStopPost: {stops:?}\n{}", read(&log)));
    println!(
        "actuator SIGKILL -> STOP from ExecStopPost (run at once): {:.1} ms",
        (t_stop - t_dead) as f64 / 1e6
    );
    assert!(
        read(&log).contains("the board acknowledged STOP"),
        "{}",
        read(&log)
    );
}
