//! The chaos loop: start the pipeline, then every 20 ms read the supervisor's view, move the
//! supervisor-kill and e-stop sequences on, and start the next action once everything has
//! settled; at the end stop everything in order and judge the ledger.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use exo_actuate::emulator::{Emulator, EmulatorConfig, EmulatorHandle};
use exo_shared::clock;
use exo_shared::shutdown::Shutdown;
use exo_supervisor::control::{Client, Request, StatusReport};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::launch::{self, Sup};
use crate::observe::{Observers, SharedLedger};
use crate::report::{self, Counts, Report};
use crate::{Args, MS};

/// One thing the chaos loop does.
#[derive(Debug, Clone, PartialEq)]
enum Action {
    Kill(String),
    Estop,
    Swap,
}

/// Where the chaos loop is.
#[derive(Debug, Clone)]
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

fn all_running(st: &StatusReport) -> bool {
    !st.services.is_empty() && st.services.iter().all(|s| s.state == "running")
}

/// Runs the chaos run `args` asks for; `Ok(true)` when it passed.
pub(crate) fn run(args: Args) -> Result<bool> {
    let mut chaos = Chaos::start(args)?;
    chaos.wait_until_up()?;
    while !chaos.shutdown.requested() && clock::now_ns() < chaos.end {
        std::thread::sleep(Duration::from_millis(20));
        let now = clock::now_ns();
        if now >= chaos.next_status {
            chaos.next_status = now + 100 * MS;
            chaos.read_status(now);
        }
        chaos.advance_phase(now)?;
        if chaos.may_act(now) {
            chaos.act(now)?;
        }
        if now >= chaos.next_line {
            chaos.next_line = now + 10_000 * MS;
            chaos.progress_line(now);
        }
    }
    let done = chaos.finish()?;
    report::print_report(&done.report);
    let json = serde_json::to_string_pretty(&done.report)?;
    std::fs::write(done.out.join("report.json"), &json)?;
    if let Some(p) = &done.json {
        std::fs::write(p, &json).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(done.report.passed)
}

/// A finished run and where its report goes.
struct Finished {
    report: Report,
    out: PathBuf,
    json: Option<PathBuf>,
}

/// The state of a run.
struct Chaos {
    args: Args,
    shutdown: Shutdown,
    out: PathBuf,
    models: Vec<PathBuf>,
    prefix: String,
    board: EmulatorHandle,
    pipeline_file: PathBuf,
    sup_log: PathBuf,
    ledger: SharedLedger,
    observers: Observers,
    client: Client,
    sup: Option<Sup>,
    counts: Counts,
    rng: ChaCha8Rng,
    t0: u64,
    end: u64,
    /// No new action in the last seconds: the last one must be seen to settle.
    last_action: u64,
    hold_ns: u64,
    allowance_ns: u64,
    next_action: u64,
    next_status: u64,
    next_line: u64,
    swap_no: u32,
    swap_running: bool,
    cycle: usize,
    seen_report: Option<(String, Option<u32>)>,
    /// No action within this long after a swap settled: its window stays the swap's alone.
    quiet_until: u64,
    phase: Phase,
    round: Vec<Action>,
    status: Option<StatusReport>,
    /// The pid of each service last seen running (a new one is a restart).
    last_pid: BTreeMap<String, u32>,
    failures_seen: Vec<String>,
    /// Pids we killed -9.
    killed: BTreeSet<u32>,
}

impl Chaos {
    /// Checks the arguments, writes the dataset and the pipeline file, starts the emulated
    /// board, the observers and the supervisor.
    fn start(args: Args) -> Result<Chaos> {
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
            models
                .push(std::fs::canonicalize(m).with_context(|| format!("model {}", m.display()))?);
        }
        let dataset = match &args.dataset {
            Some(d) => {
                std::fs::canonicalize(d).with_context(|| format!("dataset {}", d.display()))?
            }
            None => launch::make_dataset(&out)?,
        };
        let prefix = args
            .prefix
            .clone()
            .unwrap_or_else(|| format!("chaos_{}_", std::process::id()));
        let (board, board_path) =
            Emulator::spawn(EmulatorConfig::default()).context("starting the emulated board")?;
        let pipeline_file = launch::write_pipeline(&args, &prefix, &dataset, &out, &board_path)?;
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
        let sup = Some(Sup {
            child: launch::spawn_supervisor(&pipeline_file, &sup_log)?,
            client: client.clone(),
        });
        let rng = ChaCha8Rng::seed_from_u64(args.seed);
        let t0 = clock::now_ns();
        let end = t0 + (args.duration * 1e9) as u64;
        Ok(Chaos {
            last_action: end.saturating_sub(6_000 * MS),
            hold_ns: (args.latched_hold * 1e9) as u64,
            allowance_ns: args.stale_allowance_ms * MS,
            args,
            shutdown,
            out,
            models,
            prefix,
            board,
            pipeline_file,
            sup_log,
            ledger,
            observers,
            client,
            sup,
            counts: Counts {
                supervisor_starts: 1,
                ..Counts::default()
            },
            rng,
            t0,
            end,
            next_action: t0 + 3_000 * MS,
            next_status: t0,
            next_line: t0 + 10_000 * MS,
            swap_no: 0,
            swap_running: false,
            cycle: 0,
            seen_report: None,
            quiet_until: t0,
            phase: Phase::Running,
            round: Vec::new(),
            status: None,
            last_pid: BTreeMap::new(),
            failures_seen: Vec::new(),
            killed: BTreeSet::new(),
        })
    }

    fn since(&self, t: u64) -> f64 {
        clock::secs(t.saturating_sub(self.t0))
    }

    /// The pipeline's first start (no latch: a fresh state directory).
    fn wait_until_up(&mut self) -> Result<()> {
        let up_by = clock::now_ns() + 60_000 * MS;
        loop {
            if self.shutdown.requested() {
                break;
            }
            if let Some(st) = self.sup.as_ref().and_then(Sup::status)
                && all_running(&st)
            {
                break;
            }
            if clock::now_ns() > up_by {
                bail!(
                    "the pipeline did not come up within 60 s; see {}",
                    self.sup_log.display()
                );
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        println!("[{:7.2} s] pipeline up", self.since(clock::now_ns()));
        Ok(())
    }

    /// The supervisor's view: restarts of what we killed, and how the latest swap settled.
    fn read_status(&mut self, now: u64) {
        self.status = self.sup.as_ref().and_then(Sup::status);
        let Some(st) = &self.status else {
            return;
        };
        for s in &st.services {
            if let (Some(pid), "running") = (s.pid, s.state.as_str()) {
                let prev = self.last_pid.insert(s.name.clone(), pid);
                // A new pid after our kill is a restart (after a swap, a handover).
                if prev.is_some_and(|p| p != pid && self.killed.contains(&p)) {
                    *self
                        .counts
                        .restarts_by_service
                        .entry(s.name.clone())
                        .or_default() += 1;
                    self.ledger.lock().back(&s.name);
                    println!("[{:7.2} s] {} back (pid {pid})", self.since(now), s.name);
                }
            }
        }
        let Some(sw) = st.predictor.as_ref().and_then(|p| p.swap.as_ref()) else {
            self.swap_running = false;
            return;
        };
        let key = (sw.phase.clone(), sw.candidate_pid);
        let settled = matches!(sw.phase.as_str(), "done" | "refused" | "failed" | "aborted");
        self.swap_running = !settled;
        if !settled || self.seen_report.as_ref() == Some(&key) {
            return;
        }
        self.seen_report = Some(key);
        self.quiet_until = now + 1_500 * MS;
        match sw.phase.as_str() {
            "done" => {
                if let Some(f) = sw.from_frame {
                    self.ledger.lock().handover(f);
                }
                if sw.rollback {
                    self.counts.rollbacks_done += 1;
                } else {
                    self.counts.swaps_done += 1;
                }
            }
            "refused" => self.counts.swaps_refused += 1,
            _ => self.counts.swaps_failed += 1,
        }
        println!(
            "[{:7.2} s] swap {}: {} (agreement {} over {} frames)",
            self.since(now),
            sw.phase,
            sw.message.lines().next().unwrap_or(""),
            sw.agreement
                .mae_n
                .map_or("-".into(), |m| format!("{m:.1} N MAE")),
            sw.agreement.frames
        );
    }

    /// The supervisor kill and e-stop sequences.
    fn advance_phase(&mut self, now: u64) -> Result<()> {
        match self.phase.clone() {
            Phase::Running => {}
            Phase::SupervisorDown { at, old } => self.supervisor_down(now, at, &old)?,
            Phase::SupervisorStarting { at } => self.supervisor_starting(now, at)?,
            Phase::Latched { clear_at } => {
                if now >= clear_at {
                    self.clear_estop();
                }
            }
        }
        Ok(())
    }

    /// Once the killed supervisor's services are gone (or 10 s passed), a new supervisor.
    fn supervisor_down(&mut self, now: u64, at: u64, old: &[u32]) -> Result<()> {
        let all_gone = old.iter().all(|&p| launch::dead(p));
        if !all_gone && now <= at + 10_000 * MS {
            return Ok(());
        }
        if !all_gone {
            let left: Vec<u32> = old.iter().copied().filter(|&p| !launch::dead(p)).collect();
            self.failures_seen.push(format!(
                "services {left:?} still alive 10 s after the supervisor's kill -9"
            ));
            for p in left {
                // SAFETY: a process of the pipeline we started.
                unsafe { libc::kill(p as i32, libc::SIGKILL) };
            }
        }
        let t = clock::now_ns();
        self.sup = Some(Sup {
            child: launch::spawn_supervisor(&self.pipeline_file, &self.sup_log)?,
            client: self.client.clone(),
        });
        self.counts.supervisor_starts += 1;
        self.last_pid.clear();
        self.status = None;
        // From its start on the pipeline must be latched.
        self.ledger
            .lock()
            .latch_open(t, "supervisor restarted after kill -9");
        println!(
            "[{:7.2} s] exo-supervisor started again ({:.0} ms after the kill)",
            self.since(t),
            (t - at) as f64 / 1e6
        );
        self.phase = Phase::SupervisorStarting { at: t };
        Ok(())
    }

    /// The restarted supervisor's pipeline is up: it must be latched; hold it.
    fn supervisor_starting(&mut self, now: u64, at: u64) -> Result<()> {
        let Some(st) = self.status.as_ref().filter(|st| all_running(st)) else {
            if now > at + 60_000 * MS {
                bail!(
                    "the restarted supervisor's pipeline did not come up within 60 s; see {}",
                    self.sup_log.display()
                );
            }
            return Ok(());
        };
        self.ledger.lock().back("supervisor");
        println!(
            "[{:7.2} s] pipeline up again after {:.0} ms: e-stop {} ({})",
            self.since(now),
            (now - at) as f64 / 1e6,
            if st.estop { "latched" } else { "OFF" },
            st.estop_reason.as_deref().unwrap_or("-")
        );
        if st.estop {
            self.counts.supervisor_restarts_latched += 1;
        } else {
            self.counts.supervisor_restarts_not_latched += 1;
        }
        self.phase = Phase::Latched {
            clear_at: now + self.hold_ns,
        };
        Ok(())
    }

    /// The hold is over: clear the e-stop as an operator would.
    fn clear_estop(&mut self) {
        let t = clock::now_ns();
        self.ledger.lock().latch_close(t);
        self.ledger.lock().arm(t);
        let r = self
            .sup
            .as_ref()
            .map(|s| s.request(&Request::ClearEstop))
            .unwrap_or_else(|| Err("no supervisor".into()));
        match &r {
            Ok(r) if r.ok => {}
            _ => self.counts.estop_clears_failed += 1,
        }
        println!(
            "[{:7.2} s] clear-estop: {}",
            self.since(t),
            match r {
                Ok(r) => r.message,
                Err(e) => e,
            }
        );
        self.phase = Phase::Running;
    }

    /// Actions never overlap: no swap in progress, the last one settled and recovered, every
    /// service running, not in the last seconds.
    fn may_act(&self, now: u64) -> bool {
        let all_running = self
            .status
            .as_ref()
            .is_some_and(|st| !st.estop && st.services.iter().all(|s| s.state == "running"));
        matches!(self.phase, Phase::Running)
            && now >= self.next_action
            && now >= self.quiet_until
            && now < self.last_action
            && !self.swap_running
            && all_running
            && self.ledger.lock().recovered()
    }

    /// The next action of the round (a new shuffled round when it is empty).
    fn act(&mut self, now: u64) -> Result<()> {
        if self.round.is_empty() {
            self.round = new_round(&self.args, self.status.as_ref());
            self.round.shuffle(&mut self.rng);
        }
        let action = self.round.pop().context("a round is never empty")?;
        match action {
            Action::Kill(name) if name == "supervisor" => self.kill_supervisor()?,
            Action::Kill(name) => self.kill_stage(now, &name),
            Action::Estop => self.estop(now),
            Action::Swap => self.swap(now),
        }
        let pause = self.rng.random_range(0.5..1.5) * self.args.interval;
        self.next_action = clock::now_ns() + (pause * 1e9) as u64;
        Ok(())
    }

    fn kill_supervisor(&mut self) -> Result<()> {
        let s = self.sup.take().context("the supervisor is running")?;
        let pid = s.child.id();
        let old: Vec<u32> = self
            .status
            .iter()
            .flat_map(|st| st.services.iter().filter_map(|s| s.pid))
            .collect();
        let mut child = s.child;
        let _ = child.kill();
        let t = clock::now_ns();
        let _ = child.wait();
        self.ledger.lock().latched_disruption("supervisor", pid, t);
        *self
            .counts
            .kills_by_service
            .entry("supervisor".into())
            .or_default() += 1;
        println!(
            "[{:7.2} s] kill -9 exo-supervisor (pid {pid})",
            self.since(t)
        );
        self.phase = Phase::SupervisorDown { at: t, old };
        Ok(())
    }

    fn kill_stage(&mut self, now: u64, name: &str) {
        let Some(pid) = self.status.as_ref().and_then(|st| {
            st.services
                .iter()
                .find(|s| s.name == name)
                .and_then(|s| s.pid)
        }) else {
            return;
        };
        // SAFETY: a signal to a process of the pipeline we started.
        unsafe { libc::kill(pid as i32, libc::SIGKILL) };
        self.killed.insert(pid);
        self.ledger.lock().kill(name, pid, clock::now_ns());
        *self
            .counts
            .kills_by_service
            .entry(name.to_string())
            .or_default() += 1;
        println!("[{:7.2} s] kill -9 {name} (pid {pid})", self.since(now));
    }

    fn estop(&mut self, now: u64) {
        let r = self
            .sup
            .as_ref()
            .map(|s| s.request(&Request::Estop))
            .unwrap_or_else(|| Err("no supervisor".into()));
        let t = clock::now_ns();
        let (latched, zeroed, msg) = match &r {
            Ok(r) => (r.ok, r.motors_zeroed == Some(true), r.message.clone()),
            Err(e) => (false, false, e.clone()),
        };
        println!(
            "[{:7.2} s] estop ({:.0} ms): {msg}",
            self.since(t),
            (t - now) as f64 / 1e6
        );
        if latched && zeroed {
            self.counts.estops_confirmed += 1;
        } else {
            self.counts.estops_unconfirmed += 1;
        }
        // Latched from the confirmation on: no motor may start after it.
        self.ledger.lock().latched_disruption("estop", 0, now);
        self.ledger.lock().latch_open(t, "operator e-stop");
        self.phase = Phase::Latched {
            clear_at: t + self.hold_ns,
        };
    }

    /// Swap, roll back, swap to the next model, roll back, …
    fn swap(&mut self, now: u64) {
        self.swap_no += 1;
        let request = if self.swap_no.is_multiple_of(2) {
            Request::Rollback { force: false }
        } else {
            let model = self.models[self.cycle % self.models.len()].clone();
            self.cycle += 1;
            Request::Swap {
                model,
                force: false,
                shadow_frames: None,
            }
        };
        let r = self
            .sup
            .as_ref()
            .map(|s| s.request(&request))
            .unwrap_or_else(|| Err("no supervisor".into()));
        let (ok, msg) = match r {
            Ok(r) => (r.ok, r.message),
            Err(e) => (false, e),
        };
        println!(
            "[{:7.2} s] {}: {msg}",
            self.since(now),
            match request {
                Request::Rollback { .. } => "rollback",
                _ => "swap",
            },
        );
        if ok {
            self.counts.swaps_started += 1;
            self.swap_running = true;
        }
    }

    /// The board's motor starts so far into the ledger.
    fn take_motor_log(&self) {
        self.ledger.lock().motor_log(
            self.board
                .motor_log()
                .iter()
                .map(|m| (m.t_host_ns, m.side, m.torque_permille)),
        );
    }

    /// Every 10 s: the figures so far.
    fn progress_line(&self, now: u64) {
        self.take_motor_log();
        let f = self.ledger.lock().figures(self.allowance_ns, 1_000 * MS);
        println!(
            "[{:7.2} s] frames {} acted {} | lost: swaps {} outages {} other {} | swaps {} \
             rollbacks {} | kills {} estops {} | assists {} stale {} latched {}",
            self.since(now),
            f.frames,
            f.frames_acted,
            f.frames_lost_in_swaps,
            f.frames_lost_in_outages,
            f.frames_lost_other,
            self.counts.swaps_done,
            self.counts.rollbacks_done,
            f.kills,
            f.estops,
            f.assists,
            f.stale_assists.len(),
            f.assists_during_latched_estop
        );
    }

    /// Stops the supervisor, the board and the observers, and judges the ledger.
    fn finish(mut self) -> Result<Finished> {
        let duration_s = clock::secs(clock::now_ns() - self.t0);
        // The last samples in flight.
        std::thread::sleep(Duration::from_millis(100));
        if let Phase::Latched { .. } = self.phase {
            // Ended while latched (a requested stop): the latch ends with the run.
            self.ledger.lock().latch_close(clock::now_ns());
        }
        if let Some(s) = self.sup.take() {
            match s.stop(Duration::from_secs(30)) {
                Some(st) if st.success() => {}
                st => self
                    .failures_seen
                    .push(format!("exo-supervisor ended with {st:?} on SIGTERM")),
            }
        }
        // The motor log, complete: the pipeline is gone.
        self.take_motor_log();
        self.board.stop();
        // Our observers' node last; then nothing of the bus is left in /dev/shm.
        self.observers.finish()?;
        if let Err(e) = exo_supervisor::nodes::remove_idle_bus(&self.prefix) {
            tracing::debug!("{e}");
        }
        let figures = self.ledger.lock().figures(self.allowance_ns, 1_000 * MS);
        let failures = report::verdict(self.failures_seen, &figures, &self.counts);
        Ok(Finished {
            report: Report {
                duration_s,
                seed: self.args.seed,
                passed: failures.is_empty(),
                failures,
                counts: self.counts,
                figures,
            },
            out: self.out,
            json: self.args.json,
        })
    }
}
