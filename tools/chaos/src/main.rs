//! `exo-chaos`: runs the pipeline under replay and, for as long as asked, alternately swaps the
//! predictor live (and rolls it back) and kill -9s a random stage; then reports what the
//! actuator did.
//!
//! Report: swaps (done, refused, failed, rollbacks), kills and restarts, frames without an
//! acted-on prediction (within a swap, during a crash outage, otherwise), frames acted on
//! twice, assists from stale data, recovery time (kill → the actuator again acts, fresh and
//! assisting, on a frame made after the kill) p50 and max. Exit code 0 only when no frame was
//! lost across swaps, no assist came from stale data, no frame was acted on twice, and every
//! killed stage came back and recovered.
//!
//! Actions never overlap: a kill waits until no swap is in progress, 1.5 s have passed since
//! the last one settled, and the last kill has recovered; a swap waits for the same. So a
//! frame lost within a second of a handover is the swap's fault alone, and is counted so.
//! A crash outage runs from the last frame the actuator acted on before the kill to the
//! recovery.

mod ledger;

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Parser;
use exo_shared::bus::Bus;
use exo_shared::payload::{ActuatorEvent, AssistCommand, Frame, Prediction};
use exo_shared::shutdown::Shutdown;
use exo_shared::{clock, topics};
use exo_supervisor::control::Request;
use exo_supervisor::{Pipeline, ServiceState, Supervisor, SupervisorEvent};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use ledger::{Figures, Ledger};

const MS: u64 = 1_000_000;
/// The actuator's default `max_prediction_age_ms`: older predictions must never cause an assist.
const MAX_AGE_NS: u64 = 150 * MS;

#[derive(Parser, Debug)]
#[command(
    version,
    about = "Chaos run: live predictor swaps and kill -9 of random stages under replay, with a report"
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
    /// Output directory (logs, report.json).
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
    /// Stages to kill.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "acquire,resample,predict,actuate"
    )]
    kill: Vec<String>,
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
    kills_by_service: std::collections::BTreeMap<String, u32>,
    restarts_by_service: std::collections::BTreeMap<String, u32>,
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

fn pipeline(args: &Args, prefix: &str, dataset: &Path, out: &Path) -> Result<Pipeline> {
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
        "[bus]\nprefix = \"{prefix}\"\n[supervisor]\nlog_dir = {}\nready_timeout_ms = 15000\n\
         stop_grace_ms = 2000\n[swap]\nshadow_frames = {}\n{}{}{}{}",
        toml_str(&out.join("logs").display().to_string()),
        args.shadow_frames,
        service("actuate", "exo-actuate", &["--board", "emulated"]),
        service("predict", "exo-predict", &["--min-horizon", "12"]),
        service("resample", "exo-resample", &[]),
        service(
            "acquire",
            "exo-acquire",
            &["--source", "replay", "--dataset", &dataset, "--loop"]
        ),
    );
    // Bare commands resolve next to the file's directory's supervisor: ours.
    let origin = bin_dir()?.join("chaos-pipeline.toml");
    Ok(Pipeline::from_str(&text, origin)?)
}

fn run(args: Args) -> Result<bool> {
    if !(args.duration.is_finite() && args.duration > 0.0) {
        bail!("--duration must be a positive number of seconds");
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
    let pipeline = pipeline(&args, &prefix, &dataset, &out)?;

    let bus = Bus::open_with_prefix("exo-chaos", &prefix)?;
    let frames = bus.observer(&topics::FRAMES, 128)?;
    let predictions = bus.observer(&topics::PREDICTIONS, 128)?;
    let commands = bus.observer(&topics::COMMANDS, 64)?;
    let events = bus.observer(&topics::ACTUATOR_EVENTS, 256)?;

    println!(
        "exo-chaos: {} s on bus {prefix:?}, replaying {}, seed {}",
        args.duration,
        dataset.display(),
        args.seed
    );
    let mut sup = Supervisor::start_with(pipeline, &shutdown)?;
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    let mut ledger = Ledger::new();
    let mut counts = Counts::default();
    let t0 = clock::now_ns();
    let end = t0 + (args.duration * 1e9) as u64;
    // No new action in the last seconds: the last one must be seen to settle.
    let last_action = end.saturating_sub(6_000 * MS);
    let mut next_action = t0 + 3_000 * MS;
    let mut next_status = t0;
    let mut next_line = t0 + 10_000 * MS;
    let mut swap_no = 0u32;
    let mut swap_running = false;
    let mut cycle = 0usize;
    let mut seen_report: Option<(String, Option<u32>)> = None;
    // No action within this long after a swap settled: its window stays the swap's alone.
    let mut quiet_until = t0;

    while !shutdown.requested() && clock::now_ns() < end {
        frames.wait(Duration::from_millis(20))?;
        frames.drain(|f: &Frame| ledger.frame(f))?;
        predictions.drain(|p: &Prediction| ledger.prediction(p))?;
        events.drain(|e: &ActuatorEvent| ledger.event(e))?;
        commands.drain(|c: &AssistCommand| ledger.command(c))?;
        for ev in sup.poll()? {
            match &ev {
                SupervisorEvent::Ready { service, .. } => ledger.back(service),
                SupervisorEvent::Restarted { service, .. } => {
                    *counts
                        .restarts_by_service
                        .entry(service.clone())
                        .or_default() += 1;
                }
                _ => {}
            }
            if !matches!(ev, SupervisorEvent::NodesCleaned { .. }) {
                println!("[{:7.2} s] {ev}", clock::secs(clock::now_ns() - t0));
            }
        }
        let now = clock::now_ns();
        if now >= next_status {
            next_status = now + 100 * MS;
            let st = sup.status_report();
            if let Some(sw) = st.predictor.and_then(|p| p.swap) {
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
                                ledger.handover(f);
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
                        clock::secs(now - t0),
                        sw.phase,
                        sw.message.lines().next().unwrap_or(""),
                        sw.agreement
                            .mae_n
                            .map_or("-".into(), |m| format!("{m:.1} N MAE")),
                        sw.agreement.frames
                    );
                }
            }
        }
        let all_running = sup
            .status()
            .iter()
            .all(|s| s.state == ServiceState::Running);
        if now >= next_action
            && now >= quiet_until
            && now < last_action
            && !swap_running
            && ledger.recovered()
            && all_running
        {
            if rng.random_bool(0.5) && !args.kill.is_empty() {
                let name = &args.kill[rng.random_range(0..args.kill.len())];
                if let Some(pid) = sup.service_status(name).and_then(|s| s.pid) {
                    // SAFETY: a signal to our own child.
                    unsafe { libc::kill(pid as i32, libc::SIGKILL) };
                    ledger.kill(name, pid, clock::now_ns());
                    *counts.kills_by_service.entry(name.clone()).or_default() += 1;
                    println!(
                        "[{:7.2} s] kill -9 {name} (pid {pid})",
                        clock::secs(now - t0)
                    );
                }
            } else {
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
                let r = sup.handle(&request);
                println!(
                    "[{:7.2} s] {}: {}",
                    clock::secs(now - t0),
                    match request {
                        Request::Rollback { .. } => "rollback",
                        _ => "swap",
                    },
                    r.message
                );
                if r.ok {
                    counts.swaps_started += 1;
                    swap_running = true;
                }
            }
            let pause = rng.random_range(0.5..1.5) * args.interval;
            next_action = clock::now_ns() + (pause * 1e9) as u64;
        }
        if now >= next_line {
            next_line = now + 10_000 * MS;
            let f = ledger.figures(MAX_AGE_NS, 1_000 * MS);
            println!(
                "[{:7.2} s] frames {} acted {} | lost: swaps {} outages {} other {} | swaps {} \
                 rollbacks {} | kills {} | stale assists {}",
                clock::secs(now - t0),
                f.frames,
                f.frames_acted,
                f.frames_lost_in_swaps,
                f.frames_lost_in_outages,
                f.frames_lost_other,
                counts.swaps_done,
                counts.rollbacks_done,
                f.kills,
                f.stale_assists.len()
            );
        }
    }
    let duration_s = clock::secs(clock::now_ns() - t0);
    // The last samples in flight.
    std::thread::sleep(Duration::from_millis(100));
    frames.drain(|f: &Frame| ledger.frame(f))?;
    predictions.drain(|p: &Prediction| ledger.prediction(p))?;
    events.drain(|e: &ActuatorEvent| ledger.event(e))?;
    commands.drain(|c: &AssistCommand| ledger.command(c))?;
    let stop = sup.stop()?;
    for (name, e) in &stop.errors {
        eprintln!("exo-chaos: stopping {name}: {e}");
    }
    // Our observers' node last; then nothing of the bus is left in /dev/shm.
    drop((frames, predictions, commands, events, bus));
    if let Err(e) = exo_supervisor::nodes::remove_idle_bus(&prefix) {
        tracing::debug!("{e}");
    }

    let figures = ledger.figures(MAX_AGE_NS, 1_000 * MS);
    let mut failures = Vec::new();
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
        failures.push(format!("{} kills never recovered", figures.unrecovered));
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

fn print_report(r: &Report) {
    let f = &r.figures;
    let c = &r.counts;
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
        c.kills_by_service
            .iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect::<Vec<_>>()
            .join(", "),
        f.kills_back,
        c.restarts_by_service
            .iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    println!(
        "frames          {} after the first acted-on one, {} acted on",
        f.frames, f.frames_acted
    );
    println!(
        "without an acted-on prediction: {} across swaps, {} during crash outages, {} other",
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
        "duplicates      {} frames acted on twice ({} frames had two active predictions)",
        f.duplicate_acted_frames, f.frames_with_two_active
    );
    println!(
        "assists         {} sent, {} from stale data",
        f.assists,
        f.stale_assists.len()
    );
    for b in f.stale_assists.iter().take(10) {
        println!(
            "  frame {} ({}): {}",
            b.frame_index, b.predictor_id, b.reason
        );
    }
    println!(
        "recovery        p50 {} ms, max {} ms ({} unrecovered)",
        f.recovery_ms_p50.map_or("-".into(), |v| format!("{v:.0}")),
        f.recovery_ms_max.map_or("-".into(), |v| format!("{v:.0}")),
        f.unrecovered
    );
    for (s, v) in &f.recovery_ms_by_service {
        let mut v = v.clone();
        v.sort_by(f64::total_cmp);
        println!(
            "  {s:<9} n {} p50 {:.0} ms max {:.0} ms",
            v.len(),
            v[v.len() / 2],
            v[v.len() - 1]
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
