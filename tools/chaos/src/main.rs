//! `exo-chaos`: runs the pipeline under replay and, for as long as asked, swaps the predictor
//! live (and rolls it back), kill -9s a stage, the actuator or the supervisor itself, and
//! e-stops the pipeline as an operator would; then reports what the wearer got.
//!
//! The pipeline runs under a real `exo-supervisor` process, driven through its control socket
//! like `exo-ctl`; the motor board is an emulated one that lives in this process (the actuator
//! opens it as a serial device), so its motor log — the motor starts as the board made them —
//! survives every kill and is what the run is judged on (see [`ledger`] for the staleness
//! rule).
//!
//! Actions come in rounds: each round has one kill of every target (every service the
//! supervisor's status lists, so a new service is covered, and `supervisor`), one e-stop and a
//! swap and its rollback, in an order shuffled by `--seed`. Actions never overlap: one waits
//! until no swap is in progress, 1.5 s have passed since the last swap settled, and the last
//! kill or e-stop has recovered. So a frame lost within a second of a handover is the swap's
//! fault alone, and is counted so.
//!
//! * a kill -9 of a stage: the supervisor restarts it; the outage runs from the last frame the
//!   actuator acted on before the kill to the recovery (the actuator again acts, fresh and
//!   assisting, on a frame measured after the kill);
//! * a kill -9 of the supervisor: its services get SIGTERM (PR_SET_PDEATHSIG); once they are
//!   gone a new supervisor is started, which by design starts the pipeline **latched** in e-stop
//!   (unclean exit). The run checks that it is latched, holds it `--latched-hold` seconds while
//!   predictions flow (no motor may start), then clears it as an operator would and waits for
//!   the recovery;
//! * an e-stop: `estop` (must answer "motors zeroed"), hold, `clear-estop`, recovery.
//!
//! Exit code 0 only when no frame was lost across swaps, no assist came from stale data, no
//! motor started while the e-stop was latched, no frame was acted on twice, every killed stage
//! came back and recovered, and every e-stop was latched and confirmed.

mod ledger;
mod observe;

use std::collections::BTreeMap;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, ExitCode};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Parser;
use exo_actuate::emulator::{Emulator, EmulatorConfig};
use exo_shared::clock;
use exo_shared::shutdown::Shutdown;
use exo_supervisor::Pipeline;
use exo_supervisor::control::{Client, Request, Response, StatusReport};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use ledger::Figures;
use observe::{Observers, SharedLedger};

const MS: u64 = 1_000_000;

#[derive(Parser, Debug)]
#[command(
    version,
    about = "Chaos run: live predictor swaps, kill -9 of every stage and of the supervisor, \
             e-stops, under replay, with a report of what the wearer got"
)]
struct Args {
    /// Length of the run, seconds.
    #[arg(long, default_value_t = 600.0)]
    duration: f64,
    /// Seed of the action schedule.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Model files to swap to (repeat the flag): swap to the first, roll back, swap to the
    /// next, roll back, …
    #[arg(long = "model", value_name = "FILE", required = true)]
    models: Vec<PathBuf>,
    /// Dataset to replay (looped). Default: `exo-sim` writes a small one into OUT/data.
    #[arg(long, value_name = "DIR")]
    dataset: Option<PathBuf>,
    /// Output directory (logs, pipeline.toml, the e-stop state, report.json).
    #[arg(long, default_value = "out/chaos")]
    out: PathBuf,
    /// Bus prefix (default: chaos_<pid>_).
    #[arg(long)]
    prefix: Option<String>,
    /// Mean pause between two actions, seconds (after the previous one has settled).
    #[arg(long, default_value_t = 3.0)]
    interval: f64,
    /// Frames compared in shadow before each handover.
    #[arg(long, default_value_t = 100)]
    shadow_frames: u32,
    /// Run the predictor with a hot standby (`[swap] standby`), as the main job does: a kill
    /// of the active predictor then costs at most a frame. `--standby false` measures a
    /// predictor that only the supervisor's restart brings back.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    standby: bool,
    /// What to kill: `all` (every service in the supervisor's status, and the supervisor), or
    /// a list of service names and `supervisor`.
    #[arg(long, value_delimiter = ',', default_value = "all")]
    kill: Vec<String>,
    /// E-stops per round (0: none).
    #[arg(long, default_value_t = 1)]
    estops: u32,
    /// How long an e-stop (or the latch after a supervisor kill) is held while predictions
    /// flow, seconds.
    #[arg(long, default_value_t = 2.0)]
    latched_hold: f64,
    /// Staleness allowance over the prediction's horizon, ms: a motor start later than
    /// frame time + horizon + this is stale (default: the actuator's late_tolerance_ms, 40,
    /// plus one frame period).
    #[arg(long, default_value_t = 50)]
    stale_allowance_ms: u64,
    /// Write the report as JSON here too.
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
}

#[derive(Debug, Default, Serialize)]
struct Counts {
    swaps_started: u32,
    swaps_done: u32,
    rollbacks_done: u32,
    swaps_refused: u32,
    swaps_failed: u32,
    kills_by_service: BTreeMap<String, u32>,
    restarts_by_service: BTreeMap<String, u32>,
    supervisor_starts: u32,
    /// Restarted supervisors found latched / not latched after a kill -9.
    supervisor_restarts_latched: u32,
    supervisor_restarts_not_latched: u32,
    estops_confirmed: u32,
    estops_unconfirmed: u32,
    estop_clears_failed: u32,
}

#[derive(Debug, Serialize)]
struct Report {
    duration_s: f64,
    seed: u64,
    counts: Counts,
    figures: Figures,
    passed: bool,
    failures: Vec<String>,
}

fn main() -> ExitCode {
    exo_shared::logging::init();
    match run(Args::parse()) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(1),
        Err(e) => {
            eprintln!("exo-chaos: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn toml_str(s: &str) -> String {
    serde_json::to_string(s).expect("strings serialise")
}

fn bin_dir() -> Result<PathBuf> {
    let exe = std::env::current_exe().context("locating exo-chaos")?;
    Ok(exe.parent().context("exo-chaos has no directory")?.into())
}

fn make_dataset(out: &Path) -> Result<PathBuf> {
    let dir = out.join("data");
    if dir.join("s01").is_dir() {
        return Ok(dir);
    }
    let sim = bin_dir()?.join("exo-sim");
    let st = std::process::Command::new(&sim)
        .args(["--subjects", "1", "--trials", "3", "--out"])
        .arg(&dir)
        .stdout(std::process::Stdio::null())
        .status()
        .with_context(|| format!("running {}", sim.display()))?;
    if !st.success() {
        bail!("{} failed ({st})", sim.display());
    }
    Ok(dir)
}

/// Writes `<out>/pipeline.toml`: the four services, the actuator on the emulated board's pty.
fn write_pipeline(
    args: &Args,
    prefix: &str,
    dataset: &Path,
    out: &Path,
    board: &str,
) -> Result<PathBuf> {
    let service = |name: &str, cmd: &str, extra: &[&str]| {
        let list: Vec<String> = extra.iter().map(|a| toml_str(a)).collect();
        format!(
            "[[service]]\nname = \"{name}\"\ncommand = \"{cmd}\"\nargs = [{}]\nrestart = \
             \"on-failure\"\nrestart_delay_ms = 100\nmax_restart_delay_ms = 400\nmax_restarts = \
             1000\nrestart_window_s = 60\n",
            list.join(", ")
        )
    };
    let dataset = dataset.display().to_string();
    let text = format!(
        "[bus]\nprefix = \"{prefix}\"\n[supervisor]\nlog_dir = {}\nstate_dir = {}\n\
         ready_timeout_ms = 15000\nstop_grace_ms = 2000\n[swap]\nshadow_frames = {}\nstandby = {}\n{}{}{}{}",
        toml_str(&out.join("logs").display().to_string()),
        toml_str(&out.join("state").display().to_string()),
        args.shadow_frames,
        args.standby,
        service("actuate", "exo-actuate", &["--board", board]),
        service("predict", "exo-predict", &["--min-horizon", "12"]),
        service("resample", "exo-resample", &[]),
        service(
            "acquire",
            "exo-acquire",
            &["--source", "replay", "--dataset", &dataset, "--loop"]
        ),
    );
    let path = out.join("pipeline.toml");
    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    // A bad file is our error: say so before any process starts.
    Pipeline::from_file(&path).with_context(|| format!("checking {}", path.display()))?;
    Ok(path)
}

/// Starts `exo-supervisor --pipeline FILE` (stdout and stderr appended to `log`), in its own
/// process group (a terminal's Ctrl-C reaches only us; we stop it in order) and with
/// PR_SET_PDEATHSIG so that it does not outlive us.
fn spawn_supervisor(pipeline: &Path, log: &Path) -> Result<Child> {
    let exe = bin_dir()?.join("exo-supervisor");
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| format!("opening {}", log.display()))?;
    use std::io::Write;
    writeln!(
        f,
        "=== exo-chaos starts exo-supervisor at {:.3} s ===",
        clock::secs(clock::now_ns())
    )?;
    let mut cmd = std::process::Command::new(&exe);
    cmd.arg("--pipeline")
        .arg(pipeline)
        .stdin(std::process::Stdio::null())
        .stdout(f.try_clone()?)
        .stderr(f)
        .process_group(0);
    // SAFETY: prctl is async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    cmd.spawn()
        .with_context(|| format!("starting {}", exe.display()))
}

/// Whether `pid` is gone (or a zombie: it runs no code any more).
fn dead(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Err(_) => true,
        Ok(s) => s
            .rsplit_once(") ")
            .is_some_and(|(_, rest)| rest.starts_with('Z') || rest.starts_with('X')),
    }
}

/// One thing the chaos loop does.
#[derive(Debug, Clone, PartialEq)]
enum Action {
    Kill(String),
    Estop,
    Swap,
}

/// Where the chaos loop is.
#[derive(Debug)]
enum Phase {
    /// Normal running: actions may start once everything has settled.
    Running,
    /// The supervisor was killed at `at`; waiting for its services to exit.
    SupervisorDown { at: u64, old: Vec<u32> },
    /// A new supervisor was started at `at`; waiting for its pipeline (latched).
    SupervisorStarting { at: u64 },
    /// Latched (after a supervisor restart or an e-stop) until `clear_at`.
    Latched { clear_at: u64 },
}

/// The supervisor as we run it: the child and the client of its control socket.
struct Sup {
    child: Child,
    client: Client,
}

impl Sup {
    fn request(&self, req: &Request) -> Result<Response, String> {
        self.client.request(req).map_err(|e| e.to_string())
    }

    fn status(&self) -> Option<StatusReport> {
        self.request(&Request::Status).ok().and_then(|r| r.status)
    }

    /// SIGTERM, then SIGKILL after `grace`; reaps it.
    fn stop(mut self, grace: Duration) -> Option<std::process::ExitStatus> {
        // SAFETY: a signal to our own child.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let t_end = clock::now_ns() + grace.as_nanos() as u64;
        while clock::now_ns() < t_end {
            if let Ok(Some(st)) = self.child.try_wait() {
                return Some(st);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        eprintln!("exo-chaos: exo-supervisor did not stop within {grace:?}; SIGKILL");
        let _ = self.child.kill();
        self.child.wait().ok()
    }
}

fn run(args: Args) -> Result<bool> {
    if !(args.duration.is_finite() && args.duration > 0.0) {
        bail!("--duration must be a positive number of seconds");
    }
    if !(args.latched_hold.is_finite() && args.latched_hold >= 0.0) {
        bail!("--latched-hold must be a number of seconds ≥ 0");
    }
    let shutdown = Shutdown::install().context("installing the signal handlers")?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let out = std::fs::canonicalize(&args.out)?;
    let mut models: Vec<PathBuf> = Vec::new();
    for m in &args.models {
        models.push(std::fs::canonicalize(m).with_context(|| format!("model {}", m.display()))?);
    }
    let dataset = match &args.dataset {
        Some(d) => std::fs::canonicalize(d).with_context(|| format!("dataset {}", d.display()))?,
        None => make_dataset(&out)?,
    };
    let prefix = args
        .prefix
        .clone()
        .unwrap_or_else(|| format!("chaos_{}_", std::process::id()));
    let (board, board_path) =
        Emulator::spawn(EmulatorConfig::default()).context("starting the emulated board")?;
    let pipeline_file = write_pipeline(&args, &prefix, &dataset, &out, &board_path)?;
    let sup_log = out.join("supervisor.log");

    let ledger = SharedLedger::default();
    let observers = Observers::start(&prefix, ledger.clone())?;

    println!(
        "exo-chaos: {} s on bus {prefix:?}, replaying {}, seed {}, board {board_path}",
        args.duration,
        dataset.display(),
        args.seed
    );
    let client = Client::for_prefix(&prefix).with_timeout(Duration::from_millis(1500));
    let mut sup = Some(Sup {
        child: spawn_supervisor(&pipeline_file, &sup_log)?,
        client: client.clone(),
    });
    let mut counts = Counts {
        supervisor_starts: 1,
        ..Counts::default()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    let t0 = clock::now_ns();
    let end = t0 + (args.duration * 1e9) as u64;
    // No new action in the last seconds: the last one must be seen to settle.
    let last_action = end.saturating_sub(6_000 * MS);
    let hold_ns = (args.latched_hold * 1e9) as u64;
    let allowance_ns = args.stale_allowance_ms * MS;
    let mut next_action = t0 + 3_000 * MS;
    let mut next_status = t0;
    let mut next_line = t0 + 10_000 * MS;
    let mut swap_no = 0u32;
    let mut swap_running = false;
    let mut cycle = 0usize;
    let mut seen_report: Option<(String, Option<u32>)> = None;
    // No action within this long after a swap settled: its window stays the swap's alone.
    let mut quiet_until = t0;
    let mut phase = Phase::Running;
    let mut round: Vec<Action> = Vec::new();
    let mut status: Option<StatusReport> = None;
    // The pid of each service last seen running (a new one is a restart).
    let mut last_pid: BTreeMap<String, u32> = BTreeMap::new();
    let mut failures_seen: Vec<String> = Vec::new();
    // Pids we killed -9.
    let mut killed: std::collections::BTreeSet<u32> = std::collections::BTreeSet::new();
    let since = |t: u64| clock::secs(t.saturating_sub(t0));

    // The pipeline's first start (no latch: a fresh state directory).
    let up_by = clock::now_ns() + 60_000 * MS;
    loop {
        if shutdown.requested() {
            break;
        }
        if let Some(st) = sup.as_ref().and_then(Sup::status)
            && !st.services.is_empty()
            && st.services.iter().all(|s| s.state == "running")
        {
            break;
        }
        if clock::now_ns() > up_by {
            bail!(
                "the pipeline did not come up within 60 s; see {}",
                sup_log.display()
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    println!("[{:7.2} s] pipeline up", since(clock::now_ns()));

    while !shutdown.requested() && clock::now_ns() < end {
        std::thread::sleep(Duration::from_millis(20));
        let now = clock::now_ns();

        // The supervisor's view, every 100 ms.
        if now >= next_status {
            next_status = now + 100 * MS;
            status = sup.as_ref().and_then(Sup::status);
            if let Some(st) = &status {
                for s in &st.services {
                    if let (Some(pid), "running") = (s.pid, s.state.as_str()) {
                        let prev = last_pid.insert(s.name.clone(), pid);
                        // A new pid after our kill is a restart (after a swap, a handover).
                        if prev.is_some_and(|p| p != pid && killed.contains(&p)) {
                            *counts
                                .restarts_by_service
                                .entry(s.name.clone())
                                .or_default() += 1;
                            ledger.lock().back(&s.name);
                            println!("[{:7.2} s] {} back (pid {pid})", since(now), s.name);
                        }
                    }
                }
                if let Some(sw) = st.predictor.as_ref().and_then(|p| p.swap.as_ref()) {
                    let key = (sw.phase.clone(), sw.candidate_pid);
                    let settled =
                        matches!(sw.phase.as_str(), "done" | "refused" | "failed" | "aborted");
                    swap_running = !settled;
                    if settled && seen_report.as_ref() != Some(&key) {
                        seen_report = Some(key);
                        quiet_until = now + 1_500 * MS;
                        match sw.phase.as_str() {
                            "done" => {
                                if let Some(f) = sw.from_frame {
                                    ledger.lock().handover(f);
                                }
                                if sw.rollback {
                                    counts.rollbacks_done += 1;
                                } else {
                                    counts.swaps_done += 1;
                                }
                            }
                            "refused" => counts.swaps_refused += 1,
                            _ => counts.swaps_failed += 1,
                        }
                        println!(
                            "[{:7.2} s] swap {}: {} (agreement {} over {} frames)",
                            since(now),
                            sw.phase,
                            sw.message.lines().next().unwrap_or(""),
                            sw.agreement
                                .mae_n
                                .map_or("-".into(), |m| format!("{m:.1} N MAE")),
                            sw.agreement.frames
                        );
                    }
                } else {
                    swap_running = false;
                }
            }
        }

        // The supervisor kill and e-stop sequences.
        match &phase {
            Phase::Running => {}
            Phase::SupervisorDown { at, old } => {
                let all_gone = old.iter().all(|&p| dead(p));
                if all_gone || now > at + 10_000 * MS {
                    if !all_gone {
                        let left: Vec<u32> = old.iter().copied().filter(|&p| !dead(p)).collect();
                        failures_seen.push(format!(
                            "services {left:?} still alive 10 s after the supervisor's kill -9"
                        ));
                        for p in left {
                            // SAFETY: a process of the pipeline we started.
                            unsafe { libc::kill(p as i32, libc::SIGKILL) };
                        }
                    }
                    let t = clock::now_ns();
                    sup = Some(Sup {
                        child: spawn_supervisor(&pipeline_file, &sup_log)?,
                        client: client.clone(),
                    });
                    counts.supervisor_starts += 1;
                    last_pid.clear();
                    status = None;
                    // From its start on the pipeline must be latched.
                    ledger
                        .lock()
                        .latch_open(t, "supervisor restarted after kill -9");
                    println!(
                        "[{:7.2} s] exo-supervisor started again ({:.0} ms after the kill)",
                        since(t),
                        (t - at) as f64 / 1e6
                    );
                    phase = Phase::SupervisorStarting { at: t };
                }
            }
            Phase::SupervisorStarting { at } => {
                let up = status.as_ref().is_some_and(|st| {
                    !st.services.is_empty() && st.services.iter().all(|s| s.state == "running")
                });
                if up {
                    let st = status.as_ref().expect("checked");
                    ledger.lock().back("supervisor");
                    println!(
                        "[{:7.2} s] pipeline up again after {:.0} ms: e-stop {} ({})",
                        since(now),
                        (now - at) as f64 / 1e6,
                        if st.estop { "latched" } else { "OFF" },
                        st.estop_reason.as_deref().unwrap_or("-")
                    );
                    if st.estop {
                        counts.supervisor_restarts_latched += 1;
                    } else {
                        counts.supervisor_restarts_not_latched += 1;
                    }
                    phase = Phase::Latched {
                        clear_at: now + hold_ns,
                    };
                } else if now > at + 60_000 * MS {
                    bail!(
                        "the restarted supervisor's pipeline did not come up within 60 s; see {}",
                        sup_log.display()
                    );
                }
            }
            Phase::Latched { clear_at } => {
                if now >= *clear_at {
                    let t = clock::now_ns();
                    ledger.lock().latch_close(t);
                    ledger.lock().arm(t);
                    let r = sup
                        .as_ref()
                        .map(|s| s.request(&Request::ClearEstop))
                        .unwrap_or_else(|| Err("no supervisor".into()));
                    match &r {
                        Ok(r) if r.ok => {}
                        _ => counts.estop_clears_failed += 1,
                    }
                    println!(
                        "[{:7.2} s] clear-estop: {}",
                        since(t),
                        match r {
                            Ok(r) => r.message,
                            Err(e) => e,
                        }
                    );
                    phase = Phase::Running;
                }
            }
        }

        let all_running = status
            .as_ref()
            .is_some_and(|st| !st.estop && st.services.iter().all(|s| s.state == "running"));
        if matches!(phase, Phase::Running)
            && now >= next_action
            && now >= quiet_until
            && now < last_action
            && !swap_running
            && ledger.lock().recovered()
            && all_running
        {
            if round.is_empty() {
                round = new_round(&args, status.as_ref());
                round.shuffle(&mut rng);
            }
            let action = round.pop().expect("a round is never empty");
            let st = status.as_ref().expect("all running");
            match action {
                Action::Kill(name) if name == "supervisor" => {
                    let s = sup.take().expect("running");
                    let pid = s.child.id();
                    let old: Vec<u32> = st.services.iter().filter_map(|s| s.pid).collect();
                    let mut child = s.child;
                    let _ = child.kill();
                    let t = clock::now_ns();
                    let _ = child.wait();
                    ledger.lock().latched_disruption("supervisor", pid, t);
                    *counts
                        .kills_by_service
                        .entry("supervisor".into())
                        .or_default() += 1;
                    println!("[{:7.2} s] kill -9 exo-supervisor (pid {pid})", since(t));
                    phase = Phase::SupervisorDown { at: t, old };
                }
                Action::Kill(name) => {
                    if let Some(pid) = st
                        .services
                        .iter()
                        .find(|s| s.name == name)
                        .and_then(|s| s.pid)
                    {
                        // SAFETY: a signal to a process of the pipeline we started.
                        unsafe { libc::kill(pid as i32, libc::SIGKILL) };
                        killed.insert(pid);
                        ledger.lock().kill(&name, pid, clock::now_ns());
                        *counts.kills_by_service.entry(name.clone()).or_default() += 1;
                        println!("[{:7.2} s] kill -9 {name} (pid {pid})", since(now));
                    }
                }
                Action::Estop => {
                    let r = sup.as_ref().expect("running").request(&Request::Estop);
                    let t = clock::now_ns();
                    let (latched, zeroed, msg) = match &r {
                        Ok(r) => (r.ok, r.motors_zeroed == Some(true), r.message.clone()),
                        Err(e) => (false, false, e.clone()),
                    };
                    println!(
                        "[{:7.2} s] estop ({:.0} ms): {msg}",
                        since(t),
                        (t - now) as f64 / 1e6
                    );
                    if latched && zeroed {
                        counts.estops_confirmed += 1;
                    } else {
                        counts.estops_unconfirmed += 1;
                    }
                    // Latched from the confirmation on: no motor may start after it.
                    ledger.lock().latched_disruption("estop", 0, now);
                    ledger.lock().latch_open(t, "operator e-stop");
                    phase = Phase::Latched {
                        clear_at: t + hold_ns,
                    };
                }
                Action::Swap => {
                    swap_no += 1;
                    // Swap, roll back, swap to the next model, roll back, …
                    let request = if swap_no.is_multiple_of(2) {
                        Request::Rollback { force: false }
                    } else {
                        let model = models[cycle % models.len()].clone();
                        cycle += 1;
                        Request::Swap {
                            model,
                            force: false,
                            shadow_frames: None,
                        }
                    };
                    let r = sup.as_ref().expect("running").request(&request);
                    let (ok, msg) = match r {
                        Ok(r) => (r.ok, r.message),
                        Err(e) => (false, e),
                    };
                    println!(
                        "[{:7.2} s] {}: {msg}",
                        since(now),
                        match request {
                            Request::Rollback { .. } => "rollback",
                            _ => "swap",
                        },
                    );
                    if ok {
                        counts.swaps_started += 1;
                        swap_running = true;
                    }
                }
            }
            let pause = rng.random_range(0.5..1.5) * args.interval;
            next_action = clock::now_ns() + (pause * 1e9) as u64;
        }
        if now >= next_line {
            next_line = now + 10_000 * MS;
            ledger.lock().motor_log(
                board
                    .motor_log()
                    .iter()
                    .map(|m| (m.t_host_ns, m.side, m.torque_permille)),
            );
            let f = ledger.lock().figures(allowance_ns, 1_000 * MS);
            println!(
                "[{:7.2} s] frames {} acted {} | lost: swaps {} outages {} other {} | swaps {} \
                 rollbacks {} | kills {} estops {} | assists {} stale {} latched {}",
                since(now),
                f.frames,
                f.frames_acted,
                f.frames_lost_in_swaps,
                f.frames_lost_in_outages,
                f.frames_lost_other,
                counts.swaps_done,
                counts.rollbacks_done,
                f.kills,
                f.estops,
                f.assists,
                f.stale_assists.len(),
                f.assists_during_latched_estop
            );
        }
    }
    let duration_s = clock::secs(clock::now_ns() - t0);
    // The last samples in flight.
    std::thread::sleep(Duration::from_millis(100));
    if let Phase::Latched { .. } = phase {
        // Ended while latched (a requested stop): the latch ends with the run.
        ledger.lock().latch_close(clock::now_ns());
    }
    if let Some(s) = sup.take() {
        match s.stop(Duration::from_secs(30)) {
            Some(st) if st.success() => {}
            st => failures_seen.push(format!("exo-supervisor ended with {st:?} on SIGTERM")),
        }
    }
    // The motor log, complete: the pipeline is gone.
    ledger.lock().motor_log(
        board
            .motor_log()
            .iter()
            .map(|m| (m.t_host_ns, m.side, m.torque_permille)),
    );
    board.stop();
    // Our observers' node last; then nothing of the bus is left in /dev/shm.
    observers.finish()?;
    if let Err(e) = exo_supervisor::nodes::remove_idle_bus(&prefix) {
        tracing::debug!("{e}");
    }

    let figures = ledger.lock().figures(allowance_ns, 1_000 * MS);
    let mut failures = failures_seen;
    if figures.frames_lost_in_swaps > 0 {
        failures.push(format!(
            "{} frames without an acted-on prediction across swaps",
            figures.frames_lost_in_swaps
        ));
    }
    if !figures.stale_assists.is_empty() {
        failures.push(format!(
            "{} assists from stale data",
            figures.stale_assists.len()
        ));
    }
    if figures.assists_during_latched_estop > 0 || figures.commands_during_latched_estop > 0 {
        failures.push(format!(
            "{} assists ({} commands) during a latched e-stop",
            figures.assists_during_latched_estop, figures.commands_during_latched_estop
        ));
    }
    if figures.duplicate_acted_frames > 0 {
        failures.push(format!(
            "{} frames acted on twice",
            figures.duplicate_acted_frames
        ));
    }
    if figures.kills_back < figures.kills {
        failures.push(format!(
            "{} of {} killed stages did not come back",
            figures.kills - figures.kills_back,
            figures.kills
        ));
    }
    if figures.unrecovered > 0 {
        failures.push(format!(
            "{} kills or e-stops never recovered",
            figures.unrecovered
        ));
    }
    if counts.supervisor_restarts_not_latched > 0 {
        failures.push(format!(
            "{} supervisor restarts after kill -9 were not latched in e-stop",
            counts.supervisor_restarts_not_latched
        ));
    }
    if counts.estops_unconfirmed > 0 {
        failures.push(format!(
            "{} e-stops not latched with the motors zeroed",
            counts.estops_unconfirmed
        ));
    }
    if counts.estop_clears_failed > 0 {
        failures.push(format!(
            "{} clear-estop requests failed",
            counts.estop_clears_failed
        ));
    }
    let report = Report {
        duration_s,
        seed: args.seed,
        passed: failures.is_empty(),
        failures,
        counts,
        figures,
    };
    print_report(&report);
    let json = serde_json::to_string_pretty(&report)?;
    std::fs::write(out.join("report.json"), &json)?;
    if let Some(p) = &args.json {
        std::fs::write(p, &json).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(report.passed)
}

/// One round of actions: a kill of every target, the e-stops, a swap and its rollback.
fn new_round(args: &Args, status: Option<&StatusReport>) -> Vec<Action> {
    let mut v = Vec::new();
    if args.kill.iter().any(|k| k == "all") {
        for s in status.map(|s| s.services.as_slice()).unwrap_or_default() {
            v.push(Action::Kill(s.name.clone()));
        }
        v.push(Action::Kill("supervisor".into()));
    } else {
        v.extend(args.kill.iter().cloned().map(Action::Kill));
    }
    for _ in 0..args.estops {
        v.push(Action::Estop);
    }
    v.push(Action::Swap);
    v.push(Action::Swap);
    v
}

fn print_report(r: &Report) {
    let f = &r.figures;
    let c = &r.counts;
    let list = |m: &BTreeMap<String, u32>| {
        m.iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let opt = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.0}"));
    println!(
        "\nexo-chaos report ({:.1} s, seed {})",
        r.duration_s, r.seed
    );
    println!(
        "swaps           {} started, {} done, {} rollbacks done, {} refused, {} failed",
        c.swaps_started, c.swaps_done, c.rollbacks_done, c.swaps_refused, c.swaps_failed
    );
    println!(
        "kills           {} ({}), {} back; restarts {}",
        f.kills,
        list(&c.kills_by_service),
        f.kills_back,
        list(&c.restarts_by_service)
    );
    println!(
        "supervisor      {} starts; after kill -9: {} latched, {} NOT latched",
        c.supervisor_starts, c.supervisor_restarts_latched, c.supervisor_restarts_not_latched
    );
    println!(
        "e-stops         {} ({} confirmed \"motors zeroed\", {} not; {} clears failed); {} \
         latched windows",
        f.estops,
        c.estops_confirmed,
        c.estops_unconfirmed,
        c.estop_clears_failed,
        f.latched_estop_windows
    );
    println!(
        "frames          {} after the first acted-on one, {} acted on",
        f.frames, f.frames_acted
    );
    println!(
        "without an acted-on prediction: {} across swaps, {} during outages and e-stops, {} other",
        f.frames_lost_in_swaps, f.frames_lost_in_outages, f.frames_lost_other
    );
    for (what, ranges) in [
        ("across swaps", &f.lost_swap_ranges),
        ("other", &f.lost_other_ranges),
    ] {
        if !ranges.is_empty() {
            println!(
                "  lost {what}: {}",
                ranges
                    .iter()
                    .map(|l| format!("{}–{} at {:.1} s ({})", l.first, l.last, l.at_s, l.after))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
    }
    println!(
        "duplicates      {} frames acted on twice ({} frames had two active predictions); \
         {} frames published again by a restarted resampler ({} with other held values)",
        f.duplicate_acted_frames,
        f.frames_with_two_active,
        f.frames_republished,
        f.frames_republished_gap_changed
    );
    println!(
        "assists         {} motor starts on the board ({} commands), {} from stale data \
         (allowance {:.0} ms), {} during a latched e-stop ({} commands; {} onsets predicted \
         while latched)",
        f.assists,
        f.commands,
        f.stale_assists.len(),
        f.stale_allowance_ms,
        f.assists_during_latched_estop,
        f.commands_during_latched_estop,
        f.predicted_onsets_while_latched
    );
    if let Some(ms) = f.latest_start_past_horizon_ms {
        println!(
            "  the latest fresh motor start came {ms:.1} ms after the end of its prediction's \
             horizon (stale beyond {:.0} ms)",
            f.stale_allowance_ms
        );
    }
    for b in f.stale_assists.iter().take(10) {
        println!(
            "  frame {} ({}): {}",
            b.frame_index, b.predictor_id, b.reason
        );
    }
    println!(
        "swing onsets    {} measured; outside outages {} of {} assisted; {} missed during \
         outages",
        f.measured_onsets,
        f.onsets_outside_outages_assisted,
        f.onsets_outside_outages,
        f.assists_missed_in_outages
    );
    println!(
        "recovery        p50 {} ms, max {} ms over kills ({} unrecovered)",
        opt(f.recovery_ms_p50),
        opt(f.recovery_ms_max),
        f.unrecovered
    );
    println!(
        "  {:<11} {:>5} {:>14} {:>14} {:>16}",
        "stage", "kills", "frames p50/max", "ms p50/max", "onsets missed"
    );
    for (s, v) in &f.recovery_by_stage {
        println!(
            "  {s:<11} {:>5} {:>14} {:>14} {:>16}",
            v.kills,
            format!(
                "{}/{}",
                v.frames_p50.map_or("-".into(), |x| x.to_string()),
                v.frames_max.map_or("-".into(), |x| x.to_string())
            ),
            format!("{}/{}", opt(v.recovery_ms_p50), opt(v.recovery_ms_max)),
            format!("{} of {}", v.assists_missed, v.onsets_in_outages)
        );
    }
    println!(
        "result          {}",
        if r.passed {
            "PASS".to_string()
        } else {
            format!("FAIL: {}", r.failures.join("; "))
        }
    );
}
