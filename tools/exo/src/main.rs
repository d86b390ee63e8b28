//! `exo`: the main job. Runs the whole pipeline (by default: the simulated subject walking the
//! paper's protocol, the bundled model, the emulated board) under the supervisor, shows live what
//! happens, and prints a summary on exit (Ctrl-C or `--duration`).
//!
//! The live view and the summary come from read-only observer subscriptions ([`exo_observe`]):
//! they can fall behind and miss samples, never slow a stage.

mod calibration;

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use exo_observe::{Accuracy, Chain, Hop};
use exo_predict::gait::GaitConfig;
use exo_shared::bus::{self, Bus};
use exo_shared::payload::*;
use exo_shared::{clock, logging, shutdown::Shutdown, topics};
use exo_supervisor::{Pipeline, Supervisor, SupervisorEvent};

/// The default pipeline, also at `tools/exo/pipeline.toml`.
const DEFAULT_PIPELINE: &str = include_str!("../pipeline.toml");
/// The predictor's bundled model (the same file `exo-predict` embeds), read for its training
/// set only: the summary says whether the walked subject is in it.
const BUNDLED_MODEL: &[u8] = include_bytes!("../../../services/predict/models/default.safetensors");

/// Runs the exoskeleton controller end to end with a live view and a summary.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// Stop after this many seconds (default: run until Ctrl-C).
    #[arg(long)]
    duration: Option<f64>,
    /// Pipeline file (default: the built-in one, `tools/exo/pipeline.toml`).
    #[arg(long)]
    pipeline: Option<PathBuf>,
    /// Output directory: service logs in `<out>/logs`, the summary in `<out>/summary.json`.
    #[arg(long, default_value = "out")]
    out: PathBuf,
    /// Bus prefix (default: EXO_BUS_PREFIX, else "exo_").
    #[arg(long)]
    prefix: Option<String>,
    /// No per-second lines, only the summary.
    #[arg(long)]
    quiet: bool,
    /// Do not calibrate the wearer live (by default the wearer's IMU mounting and
    /// quiet-standing load are estimated from the frames and swapped into the predictor once
    /// the wearer has stood and walked, and again when a sensor is strapped on differently).
    #[arg(long)]
    no_calibrate: bool,
    /// First live calibration after this many seconds of frames.
    #[arg(long, default_value_t = 10.0)]
    calibrate_after: f64,
}

fn main() -> ExitCode {
    logging::init();
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("exo: {e:#}");
            ExitCode::FAILURE
        }
    }
}

struct Observers {
    imu: bus::Sub<ImuSample>,
    plantar: bus::Sub<PlantarSample>,
    frames: bus::Sub<Frame>,
    predictions: bus::Sub<Prediction>,
    commands: bus::Sub<AssistCommand>,
    events: bus::Sub<ActuatorEvent>,
}

#[derive(Default)]
struct Live {
    last_active_frame: Option<u64>,
    horizon: u32,
    model_id: u64,
    assists: [u64; FEET],
    restarts: u64,
    /// Model ids of the live calibrations swapped in (kept when the calibrator is gone).
    calibrated_ids: Vec<u64>,
    /// Active predictions seen, and of those marked untrusted by the predictor's mounting
    /// check (no assist on them).
    active: u64,
    untrusted: u64,
    /// Assist commands seen while the acted-on model was not a live calibration.
    assists_uncalibrated: u64,
}

fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.calibrate_after.is_finite() && args.calibrate_after >= 0.0,
        "--calibrate-after {}: expected a number of seconds >= 0",
        args.calibrate_after
    );
    let shutdown = Shutdown::install().context("installing signal handlers")?;
    let mut pipeline = match &args.pipeline {
        Some(p) => Pipeline::from_file(p)?,
        // The built-in pipeline's services run in the current directory.
        None => Pipeline::from_str(
            DEFAULT_PIPELINE,
            std::env::current_dir()?.join("built-in-pipeline.toml"),
        )?,
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let out = std::fs::canonicalize(&args.out)?;
    if args.pipeline.is_none() {
        pipeline.log_dir = out.join("logs");
    }
    if let Some(p) = &args.prefix {
        pipeline.set_bus_prefix(p);
    }
    let prefix = pipeline.bus_prefix.clone();
    let log_dir = pipeline.log_dir.clone();
    let sample = out_of_sample(&pipeline);
    println!(
        "exo: starting {} services on bus prefix {prefix:?} (logs in {})",
        pipeline.services.len(),
        log_dir.display()
    );

    // Observers first, so the first samples are seen.
    let bus = Bus::open_with_prefix("exo-monitor", &prefix)?;
    let obs = Observers {
        imu: bus.observer(&topics::IMU, 1024)?,
        plantar: bus.observer(&topics::PLANTAR, 256)?,
        frames: bus.observer(&topics::FRAMES, 128)?,
        predictions: bus.observer(&topics::PREDICTIONS, 128)?,
        commands: bus.observer(&topics::COMMANDS, 64)?,
        events: bus.observer(&topics::ACTUATOR_EVENTS, 256)?,
    };
    let mut cal = if args.no_calibrate {
        None
    } else {
        let cfg = exo_predict::session::LiveConfig {
            after_s: args.calibrate_after,
            ..Default::default()
        };
        match predictor_model(&pipeline).and_then(|m| {
            calibration::Calibrator::new(m, cfg, &out, &prefix).map_err(anyhow::Error::from)
        }) {
            Ok(c) => Some(c),
            Err(e) => {
                println!("exo: live calibration off: {e:#}");
                None
            }
        }
    };
    let mut sup = match Supervisor::start_with(pipeline, &shutdown) {
        Ok(s) => s,
        Err(e) => {
            // Our observers' node would be left in /dev/shm otherwise.
            drop(obs);
            drop(bus);
            if let Err(e) = exo_supervisor::nodes::remove_idle_bus(&prefix) {
                tracing::debug!("{e}");
            }
            return Err(e.into());
        }
    };
    println!("exo: all services ready; Ctrl-C to stop");

    let t_start = clock::now_ns();
    let until = args.duration.map(|d| t_start + (d * 1e9) as u64);
    let mut chain = Chain::new();
    let mut acc = Accuracy::new(&GaitConfig::default())?;
    // The predictions of the calibrated models only.
    let mut acc_cal = Accuracy::new(&GaitConfig::default())?;
    let mut live = Live::default();
    let mut next_line = t_start + 1_000_000_000;
    let mut prev_counts = chain.counts;
    let stdout = std::io::stdout();
    while !shutdown.requested() && until.is_none_or(|u| clock::now_ns() < u) {
        obs.frames.wait(Duration::from_millis(50))?;
        let mut scores = Scores {
            acc: &mut acc,
            acc_cal: &mut acc_cal,
            cal: cal.as_mut(),
            t_start,
        };
        drain(&obs, &mut chain, &mut scores, &mut live)?;
        if let Some(c) = cal.as_mut() {
            c.poll();
            if c.ids.len() != live.calibrated_ids.len() {
                live.calibrated_ids = c.ids.clone();
            }
        }
        for ev in sup.poll()? {
            if matches!(ev, SupervisorEvent::Restarted { .. }) {
                live.restarts += 1;
            }
            println!("exo: {ev}");
        }
        let now = clock::now_ns();
        if now >= next_line {
            next_line += 1_000_000_000;
            let line = live_line(&mut chain, &mut acc, &live, &prev_counts, now - t_start);
            prev_counts = chain.counts;
            if !args.quiet {
                let mut o = stdout.lock();
                let _ = writeln!(o, "{line}");
            }
        }
    }
    let elapsed = clock::now_ns() - t_start;
    let statuses = sup.status();
    let report = sup.stop()?;
    // What was still in flight when the services stopped.
    let mut scores = Scores {
        acc: &mut acc,
        acc_cal: &mut acc_cal,
        cal: None,
        t_start,
    };
    drain(&obs, &mut chain, &mut scores, &mut live)?;
    let mut summary = summary(&chain, &acc, &live, elapsed, &prefix, &statuses);
    calibration_summary(&mut summary, cal.as_ref(), &acc_cal, args.no_calibrate);
    if let Some((line, json)) = &sample {
        summary.0.push_str(&format!("subject         {line}\n"));
        summary.1["subject"] = json.clone();
    }
    println!("{}", summary.0);
    let path = out.join("summary.json");
    std::fs::write(&path, serde_json::to_string_pretty(&summary.1)?)
        .with_context(|| format!("writing {}", path.display()))?;
    let killed: Vec<&str> = report
        .stopped
        .iter()
        .filter(|s| s.how == exo_supervisor::StopHow::Killed)
        .map(|s| s.name.as_str())
        .collect();
    println!(
        "exo: {} services stopped{}; summary written to {}",
        report.stopped.len(),
        if killed.is_empty() {
            String::new()
        } else {
            format!(" ({} needed SIGKILL)", killed.join(", "))
        },
        path.display()
    );
    for (name, e) in &report.errors {
        eprintln!("exo: stopping {name}: {e}");
    }
    // Our observers' node last; then nothing of the bus is left in /dev/shm.
    drop(obs);
    drop(bus);
    if let Err(e) = exo_supervisor::nodes::remove_idle_bus(&prefix) {
        tracing::debug!("{e}");
    }
    Ok(())
}

/// What the frames and predictions are scored into, and the live calibration they feed.
struct Scores<'a> {
    acc: &'a mut Accuracy,
    acc_cal: &'a mut Accuracy,
    cal: Option<&'a mut calibration::Calibrator>,
    t_start: u64,
}

fn drain(
    obs: &Observers,
    chain: &mut Chain,
    sc: &mut Scores<'_>,
    live: &mut Live,
) -> anyhow::Result<()> {
    obs.imu.drain(|s| chain.imu(s))?;
    obs.plantar.drain(|s| chain.plantar(s))?;
    obs.frames.drain(|f| {
        chain.frame(f);
        sc.acc.frame(f);
        sc.acc_cal.frame(f);
        if let Some(c) = sc.cal.as_deref_mut() {
            c.frame(f, clock::now_ns().saturating_sub(sc.t_start) as f64 * 1e-9);
        }
    })?;
    let acc = &mut *sc.acc;
    let acc_cal = &mut *sc.acc_cal;
    obs.predictions.drain(|p| {
        chain.prediction(p);
        if p.role == role::ACTIVE && live.last_active_frame.is_none_or(|k| p.frame_index > k) {
            live.last_active_frame = Some(p.frame_index);
            live.horizon = p.horizon;
            live.model_id = p.model_id;
            live.active += 1;
            live.untrusted += u64::from(p.flags & flags::UNTRUSTED != 0);
            acc.prediction(p);
            if live.calibrated_ids.contains(&p.model_id) {
                acc_cal.prediction(p);
            }
        }
    })?;
    obs.commands.drain(|c| {
        chain.command(c);
        if (c.side as usize) < FEET {
            live.assists[c.side as usize] += 1;
        }
        if !live.calibrated_ids.contains(&live.model_id) {
            live.assists_uncalibrated += 1;
        }
    })?;
    obs.events.drain(|e| {
        chain.actuator_event(e);
        if e.kind == actuator_event::STARTED {
            let t = if e.t_board_host_ns != 0 {
                e.t_board_host_ns
            } else {
                e.t_host_ns
            };
            acc.motor_start(e.side, t);
        }
    })?;
    Ok(())
}

fn live_line(
    chain: &mut Chain,
    acc: &mut Accuracy,
    live: &Live,
    prev: &exo_observe::chain::Counts,
    since_ns: u64,
) -> String {
    let c = chain.counts;
    let latest = acc.latest_toe;
    let toe = |foot: usize| {
        let (m, p) = latest[foot];
        match p {
            Some(p) => format!("{m:4.0}/{p:4.0}"),
            None => format!("{m:4.0}/   -"),
        }
    };
    let mae = acc
        .take_window_mae()
        .map_or("   -".to_string(), |m| format!("{m:4.1}"));
    let dm = chain.take_window(Hop::MeasureToReceive);
    let dc = chain.take_window(Hop::FrameToPrediction);
    let dr = chain.take_window(Hop::CommandToMotor);
    for h in Hop::ALL {
        if !matches!(
            h,
            Hop::MeasureToReceive | Hop::FrameToPrediction | Hop::CommandToMotor
        ) {
            chain.take_window(h);
        }
    }
    format!(
        "[{:4.0} s] imu {:4}/s insole {:3}/s frames {:3}/s pred {:3}/s | toe meas/pred L {} R {} N | MAE {mae} N | assists L {} R {} (late {}, dropped {}) | ms p50/p99/max dm {} dc {} dr {}",
        since_ns as f64 * 1e-9,
        c.imu - prev.imu,
        c.plantar - prev.plantar,
        c.frames - prev.frames,
        c.predictions - prev.predictions,
        toe(0),
        toe(1),
        live.assists[0],
        live.assists[1],
        c.late_commands,
        c.dropped_assists,
        dm.ms(1),
        dc.ms(2),
        dr.ms(1),
    )
}

fn opt(v: Option<f64>, unit: &str, digits: usize) -> String {
    v.map_or("-".into(), |v| format!("{v:.digits$} {unit}"))
}

/// What the pipeline's simulated subject is to the model: `(line, json)`, or `None` when acquire
/// does not run the simulator.
fn out_of_sample(pipeline: &Pipeline) -> Option<(String, serde_json::Value)> {
    let arg = |args: &[String], name: &str| -> Option<String> {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1).cloned())
    };
    let acquire = pipeline
        .services
        .iter()
        .find(|s| s.command.ends_with("exo-acquire"))?;
    if arg(&acquire.args, "--source").is_some_and(|s| s != "sim") {
        return None;
    }
    let index: usize = arg(&acquire.args, "--subject-index")
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let seed: u64 = arg(&acquire.args, "--seed")
        .and_then(|s| s.parse().ok())
        .unwrap_or(1);
    let id = format!("s{:02}", index + 1);
    let custom = pipeline
        .services
        .iter()
        .find(|s| s.command.ends_with("exo-predict"))
        .and_then(|s| arg(&s.args, "--model"));
    if let Some(m) = custom {
        let line = format!(
            "simulated {id} (seed {seed}) with the model {m}: whether it saw this subject is not known here"
        );
        return Some((
            line,
            serde_json::json!({"id": id, "seed": seed, "model": m}),
        ));
    }
    let trained: std::collections::BTreeSet<String> =
        exo_predict::model::Model::from_bytes(BUNDLED_MODEL)
            .ok()
            .map(|m| {
                let t = &m.meta().training;
                ["train_trials", "test_trials"]
                    .iter()
                    .flat_map(|k| t[*k].as_array().cloned().unwrap_or_default())
                    .filter_map(|v| {
                        v.as_str()
                            .and_then(|s| s.split('/').next())
                            .map(String::from)
                    })
                    .collect()
            })
            .unwrap_or_default();
    let seen = seed == 1 && trained.contains(&id);
    let list: Vec<&str> = trained.iter().map(String::as_str).collect();
    let line = if seen {
        format!(
            "simulated {id} (seed {seed}) IS IN the bundled model's data set ({}): an in-sample score",
            list.join(" ")
        )
    } else {
        format!(
            "simulated {id} (seed {seed}) and its trials are out of sample: the bundled model was trained on {}, seed 1 (exo-sim defaults)",
            if list.is_empty() {
                "-".to_string()
            } else {
                format!("{}..{}", list[0], list[list.len() - 1])
            }
        )
    };
    Some((
        line,
        serde_json::json!({"id": id, "seed": seed, "model": "bundled", "in_training_data": seen, "trained_on": list}),
    ))
}

/// The model the pipeline's predictor runs: its `--model FILE` (relative to the service's
/// directory), else the bundled one.
fn predictor_model(pipeline: &Pipeline) -> anyhow::Result<exo_predict::model::Model> {
    let predict = pipeline
        .services
        .iter()
        .find(|s| s.command.ends_with("exo-predict"))
        .context("the pipeline has no exo-predict service")?;
    let file = predict
        .args
        .iter()
        .position(|a| a == "--model")
        .and_then(|i| predict.args.get(i + 1));
    Ok(match file {
        Some(f) => exo_predict::model::ModelFile::load(predict.cwd.join(f))?,
        None => exo_predict::model::Model::from_bytes(BUNDLED_MODEL)
            .map_err(|e| anyhow::anyhow!("the bundled model: {e}"))?,
    })
}

/// The live calibration's lines of the summary.
fn calibration_summary(
    summary: &mut (String, serde_json::Value),
    cal: Option<&calibration::Calibrator>,
    acc_cal: &Accuracy,
    off: bool,
) {
    use std::fmt::Write as _;
    let w = &mut summary.0;
    let Some(c) = cal else {
        let _ = writeln!(
            w,
            "calibration     {}",
            if off {
                "off (--no-calibrate): the model's own IMU mounting and load"
            } else {
                "off: the model has nothing to calibrate"
            }
        );
        summary.1["calibration"] = serde_json::json!({"enabled": false});
        return;
    };
    let swapped: Vec<&calibration::Applied> = c.applied.iter().filter(|a| a.swapped).collect();
    match swapped.first() {
        None => {
            let why = c
                .applied
                .last()
                .map(|a| format!("calibration {} not swapped in: {}", c.applied.len(), a.swap))
                .or_else(|| c.last_reason.clone())
                .unwrap_or_else(|| "the run ended before the first try".into());
            let _ = writeln!(
                w,
                "calibration     none made: {why}; the model's own IMU mounting and load were used"
            );
        }
        Some(first) => {
            let force = acc_cal.force_report();
            let _ = writeln!(
                w,
                "calibration     {} swapped in (first after {:.1} s from {:.0} s of frames: mounting changed by up to {:.1} deg{}); MAE of the calibrated models' predictions {} over {} cell values",
                swapped.len(),
                first.at_s,
                first.from_s,
                first.max_change_deg,
                first
                    .load_n
                    .map_or(String::new(), |l| format!(", load {l:.0} N")),
                opt(force.mae_n, "N", 1),
                force.scored
            );
        }
    }
    summary.1["calibration"] = serde_json::json!({
        "enabled": true,
        "calibrations": c.applied,
        "swapped_in": swapped.len(),
        "force_calibrated": acc_cal.force_report(),
        "last_reason": c.last_reason,
    });
}

fn summary(
    chain: &Chain,
    acc: &Accuracy,
    live: &Live,
    elapsed_ns: u64,
    prefix: &str,
    statuses: &[exo_supervisor::ServiceStatus],
) -> (String, serde_json::Value) {
    let c = chain.counts;
    let force = acc.force_report();
    let timing = acc.timing_report();
    let mut s = String::new();
    let w = &mut s;
    use std::fmt::Write as _;
    let _ = writeln!(
        w,
        "\n== exo summary: {:.1} s on bus {prefix:?} ==",
        elapsed_ns as f64 * 1e-9
    );
    let _ = writeln!(w, "raw samples     {} IMU, {} insole", c.imu, c.plantar);
    let _ = writeln!(w, "frames          {}", c.frames);
    let _ = writeln!(
        w,
        "predictions     {} acted-on (horizon s = {} frames, model {:016x}), {} of the hot \
         standby, {} shadow (swap candidates)",
        c.predictions, live.horizon, live.model_id, c.standby_predictions, c.shadow_predictions
    );
    let _ = writeln!(
        w,
        "assists         {} sent (left {}, right {}; {} late), {} dropped, {} motor starts, {} safe-state entries",
        c.commands,
        live.assists[0],
        live.assists[1],
        c.late_commands,
        c.dropped_assists,
        c.motor_starts,
        c.safe_states
    );
    let _ = writeln!(
        w,
        "mounting check  {} of {} acted-on predictions held (an IMU not as the model expects, or a new predictor settling or waiting for the swing to confirm the IMUs: no assist on them)",
        live.untrusted, live.active
    );
    if live.untrusted > 200 && 2 * live.untrusted > live.active {
        let _ = writeln!(
            w,
            "  most were held: the predictor's log names the IMU that does not sit as the model \
             expects (upside down, back to front?); strap it right, or calibrate the model to \
             this wearer (the live calibration, exo-calibrate)"
        );
    }
    let _ = writeln!(
        w,
        "force error     MAE {} over {} cell values   (paper: 33.9 N without, 40.3 N with the exoskeleton)",
        opt(force.mae_n, "N", 1),
        force.scored
    );
    let mut cells = String::new();
    for foot in 0..FEET {
        for slot in 0..MAX_CELLS {
            if let Some(v) = force.mae_per_cell_n[foot][slot] {
                let _ = write!(cells, " {}_{} {v:.1}", side::NAMES[foot], cell::NAMES[slot]);
            }
        }
    }
    let _ = writeln!(w, "  per cell (N) {cells}");
    let _ = writeln!(
        w,
        "assist timing   predicted vs measured swing onset: walking {} (n = {}), start of walking {} (n = {})   (paper: 0.055 s, 0.093 s)",
        opt(timing.predicted_walking_s, "s", 3),
        timing.reference_walking,
        opt(timing.predicted_start_s, "s", 3),
        timing.reference_start
    );
    let _ = writeln!(
        w,
        "  motor start − measured swing onset: mean {} (|mean| {}, n = {}); {} predicted onsets unmatched",
        opt(timing.motor_signed_s, "s", 3),
        opt(timing.motor_abs_s, "s", 3),
        timing.motor_matched,
        timing.unmatched_predicted
    );
    let _ = writeln!(
        w,
        "gait            stride time CV {} over {} strides while walking (measured; mistimed assists make it irregular)",
        opt(timing.stride_cv_percent, "%", 1),
        timing.strides
    );
    let _ = writeln!(
        w,
        "latency (ms)    {:<28} {:>8} {:>8} {:>8} {:>8}",
        "hop", "p50", "p99", "max", "count"
    );
    let mut hops = serde_json::Map::new();
    for h in Hop::ALL {
        let m = chain.summary(h);
        let f = |ns: u64| ns as f64 / 1e6;
        let _ = writeln!(
            w,
            "                {:<28} {:>8.3} {:>8.3} {:>8.3} {:>8}",
            h.name(),
            f(m.p50_ns),
            f(m.p99_ns),
            f(m.max_ns),
            m.count
        );
        hops.insert(
            h.name().to_string(),
            serde_json::to_value(m).unwrap_or_default(),
        );
    }
    let total = chain.summary(Hop::Total);
    let horizon_ns = live.horizon as u64 * FRAME_PERIOD_NS;
    let rec = chain.recommended_horizon(10_000_000);
    if total.count > 0 {
        let _ = writeln!(
            w,
            "t_d             p99 {:.1} ms against the horizon s × 10 ms = {} ms: margin {:.1} ms; smallest s with 10 ms to spare at p99: {}",
            total.p99_ns as f64 / 1e6,
            horizon_ns / 1_000_000,
            (horizon_ns as f64 - total.p99_ns as f64) / 1e6,
            rec.map_or("-".into(), |s| s.to_string())
        );
    }
    let restarts: Vec<String> = statuses
        .iter()
        .map(|st| format!("{} {}", st.name, st.restarts))
        .collect();
    let _ = writeln!(w, "restarts        {}", restarts.join(", "));
    let json = serde_json::json!({
        "elapsed_s": elapsed_ns as f64 * 1e-9,
        "prefix": prefix,
        "counts": c,
        "horizon_frames": live.horizon,
        "model_id": format!("{:016x}", live.model_id),
        "force": force,
        "mounting": {
            "untrusted_predictions": live.untrusted,
            "predictions": live.active,
        },
        "assists_before_calibration": live.assists_uncalibrated,
        "timing": timing,
        "latency": hops,
        "recommended_horizon_frames": rec,
        "restarts": statuses.iter().map(|st| (st.name.clone(), st.restarts)).collect::<std::collections::BTreeMap<_, _>>(),
    });
    (s, json)
}
