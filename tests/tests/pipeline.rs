//! The whole pipeline as separate processes under the supervisor, each test on its own bus.

use std::path::Path;
use std::time::Duration;

use exo_shared::bus::Bus;
use exo_shared::payload::actuator_event;
use exo_shared::topics;
use exo_tests::pipelines;
use exo_tests::*;

/// A pipeline file running the four services from the build directory.
fn write_pipeline(dir: &Path, prefix: &str, acquire_args: &[&str]) -> std::path::PathBuf {
    pipelines::write(dir, prefix, &pipelines::standard(&[], acquire_args), "")
}

/// Counts of what an observer saw.
#[derive(Default, Debug, Clone, Copy)]
struct Seen {
    frames: u64,
    predictions: u64,
    commands: u64,
    motor_starts: u64,
}

struct Observer {
    _bus: Bus,
    frames: exo_shared::bus::Sub<exo_shared::Frame>,
    predictions: exo_shared::bus::Sub<exo_shared::Prediction>,
    commands: exo_shared::bus::Sub<exo_shared::AssistCommand>,
    events: exo_shared::bus::Sub<exo_shared::ActuatorEvent>,
    seen: Seen,
}

impl Observer {
    fn new(prefix: &str) -> Self {
        let bus = Bus::open_with_prefix("test-observer", prefix).unwrap();
        Self {
            frames: bus.observer(&topics::FRAMES, 128).unwrap(),
            predictions: bus.observer(&topics::PREDICTIONS, 128).unwrap(),
            commands: bus.observer(&topics::COMMANDS, 64).unwrap(),
            events: bus.observer(&topics::ACTUATOR_EVENTS, 256).unwrap(),
            _bus: bus,
            seen: Seen::default(),
        }
    }

    fn poll(&mut self) -> Seen {
        let s = &mut self.seen;
        self.frames.drain(|_| s.frames += 1).unwrap();
        self.predictions.drain(|_| s.predictions += 1).unwrap();
        self.commands.drain(|_| s.commands += 1).unwrap();
        self.events
            .drain(|e| {
                if e.kind == actuator_event::STARTED {
                    s.motor_starts += 1
                }
            })
            .unwrap();
        *s
    }

    /// Polls until `pred` holds or `timeout` passes.
    fn until(&mut self, timeout: Duration, pred: impl Fn(&Seen) -> bool) -> Seen {
        eventually(timeout, || {
            let s = self.poll();
            pred(&s).then_some(s)
        })
        .unwrap_or_else(|| self.poll())
    }
}

fn pid_of(prefix: &str, comm: &str) -> Option<i32> {
    processes_on_bus(prefix).into_iter().find(|pid| {
        std::fs::read_to_string(format!("/proc/{pid}/comm"))
            .is_ok_and(|c| c.trim() == &comm[..comm.len().min(15)])
    })
}

/// Stops the supervisor with SIGINT and checks that no process and no shared memory remain.
fn stop_and_check_clean(mut sup: Proc, prefix: &str, obs: Option<Observer>, logs: &Path) {
    drop(obs); // the test's own node
    sup.signal(libc::SIGINT);
    let status = sup.wait_timeout(Duration::from_secs(20));
    let log = read(&logs.join("supervisor.log"));
    assert!(
        status.is_some(),
        "supervisor did not stop on SIGINT:\n{log}"
    );
    assert!(
        status.unwrap().success(),
        "supervisor exit {status:?}:\n{log}"
    );
    assert_bus_clean(prefix, Duration::from_secs(5));
}

fn start_supervisor(dir: &Path, prefix: &str, acquire_args: &[&str]) -> Proc {
    let pipeline = write_pipeline(dir, prefix, acquire_args);
    let p = pipeline.display().to_string();
    Proc::spawn(
        "exo-supervisor",
        &["--pipeline", &p],
        prefix,
        &dir.join("supervisor.log"),
    )
}

#[test]
fn frames_flow_end_to_end_and_ctrl_c_leaves_nothing_behind() {
    let dir = temp_dir("flow");
    let prefix = unique_prefix();
    let mut obs = Observer::new(&prefix);
    let sup = start_supervisor(&dir, &prefix, &["--source", "sim"]);
    let seen = obs.until(Duration::from_secs(40), |s| {
        s.frames >= 300 && s.predictions >= 200 && s.motor_starts >= 2
    });
    let logs = dir.join("logs");
    assert!(
        seen.frames >= 300
            && seen.predictions >= 200
            && seen.commands >= 2
            && seen.motor_starts >= 2,
        "{seen:?}\nsupervisor:\n{}\nactuate:\n{}",
        read(&dir.join("supervisor.log")),
        read(&logs.join("actuate.log"))
    );
    stop_and_check_clean(sup, &prefix, Some(obs), &dir);
}

/// Everything the kill -9 test needs to judge the outage: frame times, the horizons of the
/// active predictions, the motor starts as the board reported them (STARTED: the board's motor
/// start on the host clock) and the actuator's fresh, assisting ACTED events.
#[derive(Default)]
struct OutageRecord {
    frame_t: std::collections::HashMap<u64, u64>,
    horizon: std::collections::HashMap<u64, u32>,
    /// (frame index, motor start on the host clock)
    starts: Vec<(u64, u64)>,
    /// (frame index, host time) of ACTED events that were fresh and assisting.
    acted_ok: Vec<(u64, u64)>,
}

struct OutageWatch {
    _bus: Bus,
    frames: exo_shared::bus::Sub<exo_shared::Frame>,
    predictions: exo_shared::bus::Sub<exo_shared::Prediction>,
    events: exo_shared::bus::Sub<exo_shared::ActuatorEvent>,
    rec: OutageRecord,
}

/// The chaos run's staleness allowance over the prediction's horizon (the actuator's 40 ms late
/// tolerance + one frame period; see tools/chaos/src/ledger.rs).
const STALE_ALLOWANCE_NS: u64 = 50_000_000;

impl OutageWatch {
    fn new(prefix: &str) -> Self {
        let bus = Bus::open_with_prefix("test-outage", prefix).unwrap();
        Self {
            frames: bus.observer(&topics::FRAMES, 256).unwrap(),
            predictions: bus.observer(&topics::PREDICTIONS, 256).unwrap(),
            events: bus.observer(&topics::ACTUATOR_EVENTS, 512).unwrap(),
            _bus: bus,
            rec: OutageRecord::default(),
        }
    }

    fn poll(&mut self) {
        let r = &mut self.rec;
        self.frames
            .drain(|f| {
                r.frame_t.insert(f.index, f.t_frame_ns);
            })
            .unwrap();
        self.predictions
            .drain(|p| {
                if p.role == exo_shared::payload::role::ACTIVE {
                    r.horizon.insert(p.frame_index, p.horizon);
                }
            })
            .unwrap();
        self.events
            .drain(|e| match e.kind {
                actuator_event::STARTED => {
                    let t = if e.t_board_host_ns != 0 {
                        e.t_board_host_ns
                    } else {
                        e.t_host_ns
                    };
                    r.starts.push((e.frame_index, t));
                }
                actuator_event::ACTED => {
                    use exo_actuate::scheduler::acted;
                    if e.status & (acted::FRESH | acted::ASSISTING)
                        == acted::FRESH | acted::ASSISTING
                    {
                        r.acted_ok.push((e.frame_index, e.t_host_ns));
                    }
                }
                _ => {}
            })
            .unwrap();
    }

    /// The first time the actuator acted, fresh and assisting, on a frame measured at or after
    /// `t_ns`.
    fn recovered_after(&self, t_ns: u64) -> Option<u64> {
        self.rec
            .acted_ok
            .iter()
            .find(|(k, _)| self.frame_time(*k) >= t_ns)
            .map(|&(_, t)| t)
    }

    fn frame_time(&self, k: u64) -> u64 {
        self.rec
            .frame_t
            .get(&k)
            .copied()
            .unwrap_or(k * exo_shared::payload::FRAME_PERIOD_NS)
    }

    /// Predictions the actuator took as fresh and assisting in `[from, to]` although their frame
    /// was older than the prediction's horizon + the allowance when it took them: each would
    /// plan a stale assist wherever it predicts a swing onset.
    fn stale_decisions(&self, from: u64, to: u64) -> Vec<String> {
        self.rec
            .acted_ok
            .iter()
            .filter(|(_, t)| (from..=to).contains(t))
            .filter_map(|&(k, t)| {
                let h = self.rec.horizon.get(&k).copied().unwrap_or(0);
                let t_frame = self.frame_time(k);
                let covered = u64::from(h) * exo_shared::payload::FRAME_PERIOD_NS;
                (t.saturating_sub(t_frame) > covered + STALE_ALLOWANCE_NS).then(|| {
                    format!(
                        "frame {k}: acted on as fresh {:.1} ms after it was measured (horizon \
                         {:.0} ms)",
                        (t as f64 - t_frame as f64) / 1e6,
                        covered as f64 / 1e6
                    )
                })
            })
            .collect()
    }

    /// Motor starts in `[from, to]` that were not fresh: later after their frame's measurement
    /// than the prediction's horizon + the allowance (or from a frame never seen).
    fn stale_starts(&self, from: u64, to: u64) -> Vec<String> {
        self.rec
            .starts
            .iter()
            .filter(|(_, t)| (from..=to).contains(t))
            .filter_map(|&(k, t)| {
                let Some(&h) = self.rec.horizon.get(&k) else {
                    return Some(format!("frame {k}: motor start, no active prediction seen"));
                };
                let t_frame = self.frame_time(k);
                let covered = u64::from(h) * exo_shared::payload::FRAME_PERIOD_NS;
                (t < t_frame || t - t_frame > covered + STALE_ALLOWANCE_NS).then(|| {
                    format!(
                        "frame {k}: motor started {:.1} ms after the frame was measured, the \
                         prediction covers {:.0} ms",
                        (t as f64 - t_frame as f64) / 1e6,
                        covered as f64 / 1e6
                    )
                })
            })
            .collect()
    }
}

#[test]
fn kill_9_of_a_middle_stage_is_restarted_and_the_flow_resumes() {
    let dir = temp_dir("kill9");
    let prefix = unique_prefix();
    let mut obs = Observer::new(&prefix);
    let mut watch = OutageWatch::new(&prefix);
    let sup = start_supervisor(&dir, &prefix, &["--source", "sim"]);
    let before = obs.until(Duration::from_secs(30), |s| s.predictions >= 100);
    assert!(
        before.predictions >= 100,
        "no flow before the kill: {before:?}"
    );
    for stage in ["exo-resample", "exo-predict"] {
        let pid = pid_of(&prefix, stage).unwrap_or_else(|| panic!("{stage} not running"));
        watch.poll();
        // SAFETY: kill(2) of a process this test's supervisor started.
        unsafe { libc::kill(pid, libc::SIGKILL) };
        let t_kill = exo_shared::clock::now_ns();
        let restarted = eventually(Duration::from_secs(15), || {
            watch.poll();
            pid_of(&prefix, stage).filter(|p| *p != pid)
        });
        let t_restart = exo_shared::clock::now_ns();
        assert!(
            restarted.is_some(),
            "{stage} was not restarted:\n{}",
            read(&dir.join("supervisor.log"))
        );
        let at_kill = obs.poll();
        let after = obs.until(Duration::from_secs(20), |s| {
            s.predictions >= at_kill.predictions + 100
        });
        assert!(
            after.predictions >= at_kill.predictions + 100,
            "flow did not resume after kill -9 of {stage}: {at_kill:?} -> {after:?}\n{}",
            read(&dir.join("logs").join(format!("{}.log", &stage[4..])))
        );
        // The outage: from the kill to the actuator's first fresh, assisting acted-on
        // prediction of a frame measured after the restart. Every motor start in it must be
        // fresh: no assist from what the dead stage or its successor passed on late.
        let recovered = eventually(Duration::from_secs(10), || {
            watch.poll();
            watch.recovered_after(t_restart)
        });
        assert!(
            recovered.is_some(),
            "the actuator never acted, fresh and assisting, after the restart of {stage}"
        );
        // Motor starts of commands sent before the recovery come up to t_dr later.
        std::thread::sleep(Duration::from_millis(300));
        watch.poll();
        let mut stale = watch.stale_starts(t_kill, recovered.unwrap() + 200_000_000);
        stale.extend(watch.stale_decisions(t_kill, recovered.unwrap()));
        assert!(
            stale.is_empty(),
            "assists from stale data during the outage after kill -9 of {stage}:\n{}\nactuate:\n{}",
            stale.join("\n"),
            read(&dir.join("logs").join("actuate.log"))
        );
    }
    drop(watch);
    stop_and_check_clean(sup, &prefix, Some(obs), &dir);
}

/// Also the live session calibration: after 10 s of the wearer standing and walking, the
/// wearer's IMU mounting and load are swapped into the predictor (the simulated s10's sensors
/// sit 20-odd degrees from the bundled model's training mean), and its predictions are scored.
#[test]
fn main_job_prints_a_summary_with_predictions_and_assists() {
    let dir = temp_dir("mainjob");
    let prefix = unique_prefix();
    let out = dir.join("out");
    let o = out.display().to_string();
    let mut exo = Proc::spawn(
        "exo",
        &["--duration", "22", "--out", &o, "--prefix", &prefix],
        &prefix,
        &dir.join("exo.log"),
    );
    let status = exo.wait_timeout(Duration::from_secs(80));
    let log = read(&dir.join("exo.log"));
    assert!(
        status.is_some_and(|s| s.success()),
        "exo failed: {status:?}\n{log}"
    );
    assert!(log.contains("== exo summary"), "{log}");
    let summary: serde_json::Value =
        serde_json::from_str(&read(&out.join("summary.json"))).expect("summary.json");
    let counts = &summary["counts"];
    assert!(counts["frames"].as_u64().unwrap() > 1000, "{summary}");
    assert!(counts["predictions"].as_u64().unwrap() > 1000, "{summary}");
    assert!(counts["commands"].as_u64().unwrap() > 0, "{summary}");
    assert!(summary["force"]["mae_n"].as_f64().is_some(), "{summary}");
    let first = first_live_calibration(&summary, &log);
    assert!(first["max_change_deg"].as_f64().unwrap() > 5.0, "{first}");
    assert_eq!(first["forced"].as_bool(), Some(false), "{first}");
    let cal = &summary["calibration"];
    assert!(
        cal["force_calibrated"]["scored"].as_u64().unwrap() > 1000,
        "the calibrated model's predictions were acted on: {cal}"
    );
    // a normal strapping passes the predictor's mounting check: only the first second after
    // the start (the check settling) is held, and after the live calibration's swap the new
    // predictor's wait for the swing to confirm the IMUs (a joined predictor trusts only what
    // its own check has seen; the old one, trusted by the start's grace, is not waited for)
    let m = &summary["mounting"];
    let held = m["untrusted_predictions"].as_u64().unwrap();
    assert!(held > 0 && held <= 600, "{m}");
    // Regression: every run left its prefix's iceoryx2 node counter segment in /dev/shm.
    let left = exo_tests::bus_files(&prefix);
    assert!(left.is_empty(), "the main job left bus files: {left:?}");
    assert_bus_clean(&prefix, Duration::ZERO);
}

/// The main job's first live calibration in `summary`: it was swapped in, and its model file
/// is the wearer's session calibration the summary names.
fn first_live_calibration(summary: &serde_json::Value, log: &str) -> serde_json::Value {
    let cal = &summary["calibration"];
    assert_eq!(cal["swapped_in"].as_u64(), Some(1), "{cal}\n{log}");
    let first = cal["calibrations"][0].clone();
    let file = first["file"].as_str().unwrap();
    let m = exo_predict::model::ModelFile::load(file).expect("the calibration file loads");
    let align = m
        .file_meta()
        .align
        .as_ref()
        .expect("a calibration of the mounting");
    assert!(
        align
            .source
            .contains("session calibration from the live frames"),
        "{}",
        align.source
    );
    assert_eq!(
        format!("{:016x}", m.model_id()),
        first["model_id"].as_str().unwrap()
    );
    first
}

/// The main job's pipeline (the simulated s10, seed 1, horizon ≥ 12) with the left IMU strapped
/// on as `strap` says (`--sim-strap-left`) and `extra` TOML (the `[swap]` table).
fn mis_strapped_pipeline(dir: &Path, prefix: &str, strap: &str, extra: &str) -> std::path::PathBuf {
    let acquire = [
        "--source",
        "sim",
        "--subject-index",
        "9",
        "--seed",
        "1",
        "--sim-strap-left",
        strap,
    ];
    let services = pipelines::standard(&["--min-horizon", "12"], &acquire);
    pipelines::write(dir, prefix, &services, extra)
}

/// A sensor strapped on upside down must not matter: the simulated wearer's left IMU is upside
/// down for the whole run; the live calibration finds it (a turn of about 180°), swaps the
/// calibrated model in past the agreement gate (the running model's inputs are known to be
/// wrong, so agreeing with it tests nothing), and the force error falls to that of a sensor
/// strapped on right.
#[test]
fn a_sensor_strapped_upside_down_is_calibrated_away_live() {
    let dir = temp_dir("upsidedown");
    let prefix = unique_prefix();
    let pipeline = mis_strapped_pipeline(&dir, &prefix, "upside-down", "");
    let out = dir.join("out");
    let mut exo = Proc::spawn(
        "exo",
        &[
            "--pipeline",
            &pipeline.display().to_string(),
            "--duration",
            "24",
            "--out",
            &out.display().to_string(),
            "--quiet",
        ],
        &prefix,
        &dir.join("exo.log"),
    );
    let status = exo.wait_timeout(Duration::from_secs(90));
    let log = read(&dir.join("exo.log"));
    assert!(
        status.is_some_and(|s| s.success()),
        "exo failed: {status:?}\n{log}"
    );
    let summary: serde_json::Value =
        serde_json::from_str(&read(&out.join("summary.json"))).expect("summary.json");
    let first = first_live_calibration(&summary, &log);
    let turn = first["max_change_deg"].as_f64().unwrap();
    assert!(
        turn > 150.0,
        "the upside-down sensor was found turned by {turn} deg"
    );
    assert_eq!(first["forced"].as_bool(), Some(true), "{first}");
    // until then the predictor's mounting check held every assist: the upside-down sensor's
    // wrong predictions never reached the motors
    let held = summary["mounting"]["untrusted_predictions"]
        .as_u64()
        .unwrap();
    assert!(held > 500, "{}", summary["mounting"]);
    assert_eq!(
        summary["assists_before_calibration"].as_u64(),
        Some(0),
        "assists were sent on the upside-down sensor's predictions\n{log}"
    );
    assert!(
        summary["counts"]["commands"].as_u64().unwrap() > 0,
        "{summary}"
    );
    // the error of the calibrated model's predictions, and of the ones before it
    let all = &summary["force"];
    let cal = &summary["calibration"]["force_calibrated"];
    let (n_all, mae_all) = (
        all["scored"].as_f64().unwrap(),
        all["mae_n"].as_f64().unwrap(),
    );
    let (n_cal, mae_cal) = (
        cal["scored"].as_f64().unwrap(),
        cal["mae_n"].as_f64().unwrap(),
    );
    assert!(n_cal > 1000.0 && n_all > n_cal + 1000.0, "{all} {cal}");
    let mae_before = (n_all * mae_all - n_cal * mae_cal) / (n_all - n_cal);
    assert!(
        mae_cal < 40.0 && mae_before > 1.5 * mae_cal,
        "MAE {mae_before:.1} N with the sensor upside down, {mae_cal:.1} N once calibrated"
    );
    assert_bus_clean(&prefix, Duration::from_secs(5));
}

/// The mounting check's hold is a rule of the control stages themselves: with a sensor upside
/// down and no live calibration, killing the active predictor (its hot standby takes over, a
/// new one warms up on the kept frames) and then the actuator (it restarts in its safe state)
/// lets no assist through.
#[test]
fn an_upside_down_sensor_gets_no_assist_through_kill_9_of_predictor_and_actuator() {
    let dir = temp_dir("upsidedown-kill9");
    let prefix = unique_prefix();
    let pipeline = mis_strapped_pipeline(&dir, &prefix, "upside-down", "[swap]\nstandby = true\n");
    let out = dir.join("out");
    let mut exo = Proc::spawn(
        "exo",
        &[
            "--pipeline",
            &pipeline.display().to_string(),
            "--duration",
            "20",
            "--no-calibrate",
            "--out",
            &out.display().to_string(),
            "--quiet",
        ],
        &prefix,
        &dir.join("exo.log"),
    );
    // the active predictor: the exo-predict on the bus started without --role
    let active = || {
        processes_on_bus(&prefix).into_iter().find(|pid| {
            std::fs::read(format!("/proc/{pid}/cmdline")).is_ok_and(|c| {
                let args: Vec<&[u8]> = c.split(|b| *b == 0).collect();
                args.first().is_some_and(|a| a.ends_with(b"exo-predict"))
                    && !args.contains(&&b"--role"[..])
            })
        })
    };
    let first = eventually(Duration::from_secs(30), active).expect("no active predictor");
    std::thread::sleep(Duration::from_secs(4));
    for (what, pid) in [
        ("the active predictor", Some(first)),
        ("the actuator", pid_of(&prefix, "exo-actuate")),
    ] {
        let pid = pid.unwrap_or_else(|| panic!("{what} not running"));
        // SAFETY: kill(2) of a process this test's main job started.
        unsafe { libc::kill(pid, libc::SIGKILL) };
        std::thread::sleep(Duration::from_secs(4));
    }
    let status = exo.wait_timeout(Duration::from_secs(90));
    let log = read(&dir.join("exo.log"));
    assert!(
        status.is_some_and(|s| s.success()),
        "exo failed: {status:?}\n{log}"
    );
    let summary: serde_json::Value =
        serde_json::from_str(&read(&out.join("summary.json"))).expect("summary.json");
    let restarts = &summary["restarts"];
    assert!(
        restarts["predict"].as_u64() >= Some(1) && restarts["actuate"].as_u64() >= Some(1),
        "{restarts}"
    );
    let m = &summary["mounting"];
    let predictions = m["predictions"].as_u64().unwrap();
    assert!(predictions > 1000, "{m}");
    assert_eq!(
        m["untrusted_predictions"].as_u64(),
        Some(predictions),
        "{m}"
    );
    assert_eq!(
        summary["counts"]["commands"].as_u64(),
        Some(0),
        "an assist was sent on the upside-down sensor's predictions\n{log}"
    );
    assert_bus_clean(&prefix, Duration::from_secs(5));
}

/// Regression: a predictor restarted mid-walk gave a back-to-front sensor its first strides
/// again. The first predictor found the sensor reversed once the wearer walked and held every
/// assist; killed (no hot standby), its restart started afresh, and until its own strides told
/// it trusted the sensor and the actuator assisted on wrong predictions. Now the restart judges
/// the swing on the frames the bus kept, and a check started while walking waits for its own
/// confirmation: no assist after the kill.
#[test]
fn a_restarted_predictor_mid_walk_gave_a_back_to_front_sensor_its_first_strides_again() {
    let dir = temp_dir("backwards-restart");
    let prefix = unique_prefix();
    let pipeline = mis_strapped_pipeline(&dir, &prefix, "backwards", "[swap]\nstandby = false\n");
    let p = pipeline.display().to_string();
    let bus = Bus::open_with_prefix("test-observer", &prefix).unwrap();
    let predictions = bus.observer(&topics::PREDICTIONS, 128).unwrap();
    let commands = bus.observer(&topics::COMMANDS, 64).unwrap();
    let sup = Proc::spawn(
        "exo-supervisor",
        &["--pipeline", &p],
        &prefix,
        &dir.join("supervisor.log"),
    );
    // per predictor pid: (trusted, untrusted, untrusted in a row) of its active predictions
    let mut by_pid = std::collections::BTreeMap::<u32, (u64, u64, u64)>::new();
    let mut sent = 0u64;
    let poll = |by_pid: &mut std::collections::BTreeMap<u32, (u64, u64, u64)>, sent: &mut u64| {
        predictions
            .drain(|p| {
                if p.role == exo_shared::payload::role::ACTIVE {
                    let e = by_pid.entry((p.predictor_id >> 32) as u32).or_default();
                    if p.flags & exo_shared::payload::flags::UNTRUSTED != 0 {
                        e.1 += 1;
                        e.2 += 1;
                    } else {
                        e.0 += 1;
                        e.2 = 0;
                    }
                }
            })
            .unwrap();
        commands.drain(|_| *sent += 1).unwrap();
    };
    // the first predictor finds the reversed sensor once the wearer walks: trusted after its
    // settling second, then held (2 s in a row)
    let first = eventually(Duration::from_secs(60), || {
        poll(&mut by_pid, &mut sent);
        by_pid
            .iter()
            .find(|(_, (t, _, run))| *t > 0 && *run >= 200)
            .map(|(pid, _)| *pid)
    });
    let log = || read(&dir.join("logs").join("predict.log"));
    let first = first.unwrap_or_else(|| panic!("the reversed sensor was never found\n{}", log()));
    let before = sent;
    // SAFETY: kill(2) of a process this test's supervisor started.
    unsafe { libc::kill(first as i32, libc::SIGKILL) };
    let restarted = eventually(Duration::from_secs(20), || {
        poll(&mut by_pid, &mut sent);
        by_pid.keys().find(|pid| **pid != first).copied()
    })
    .unwrap_or_else(|| panic!("no restarted predictor\n{}", log()));
    // 8 s of walking on the restarted predictor
    let end = std::time::Instant::now() + Duration::from_secs(8);
    while std::time::Instant::now() < end {
        poll(&mut by_pid, &mut sent);
        std::thread::sleep(Duration::from_millis(20));
    }
    let (trusted, untrusted, _) = by_pid[&restarted];
    drop((predictions, commands, bus));
    stop_and_check_clean(sup, &prefix, None, &dir.join("logs"));
    assert!(
        untrusted > 500,
        "the restarted predictor ran {untrusted} frames"
    );
    assert_eq!(
        (trusted, sent - before),
        (0, 0),
        "the restarted predictor trusted the back-to-front sensor (trusted predictions, \
         assists after the kill)"
    );
}

#[test]
fn ctrl_c_to_the_main_job_stops_everything() {
    let dir = temp_dir("ctrlc");
    let prefix = unique_prefix();
    let out = dir.join("out").display().to_string();
    let mut exo = Proc::spawn(
        "exo",
        &["--out", &out, "--prefix", &prefix, "--quiet"],
        &prefix,
        &dir.join("exo.log"),
    );
    // Wait until the services run, then Ctrl-C.
    let up = eventually(Duration::from_secs(30), || {
        (processes_on_bus(&prefix).len() >= 5).then_some(())
    });
    assert!(
        up.is_some(),
        "pipeline did not start:\n{}",
        read(&dir.join("exo.log"))
    );
    std::thread::sleep(Duration::from_secs(2));
    exo.signal(libc::SIGINT);
    let status = exo.wait_timeout(Duration::from_secs(30));
    let log = read(&dir.join("exo.log"));
    assert!(status.is_some_and(|s| s.success()), "{status:?}\n{log}");
    assert!(log.contains("== exo summary"), "{log}");
    assert_bus_clean(&prefix, Duration::from_secs(5));
}
