//! `exo-acquire`: publishes raw IMU and insole samples from the simulated subject, a replayed
//! dataset, or (later) real sensors.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, ValueEnum};
use exo_acquire::{publish, replay, sim};
use exo_shared::bus::Bus;
use exo_shared::{clock, logging, ready, shutdown::Shutdown, topics};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Source {
    /// The built-in simulated subject walking the paper's protocol.
    Sim,
    /// A dataset (directory or one trial CSV) replayed row by row.
    Replay,
    /// A raw recording of `exo-record` (`--session DIR`), replayed sample by sample with its
    /// original timing.
    Recording,
}

/// Publishes raw sensor samples at their native rates, in real time.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// Where the samples come from.
    #[arg(long, value_enum, default_value_t = Source::Sim)]
    source: Source,
    /// Simulated subject: index into the seeded population (0 = s01).
    #[arg(long, default_value_t = 0)]
    subject_index: usize,
    /// Seed of the simulated population (the `exo-sim` dataset with the same seed has the same
    /// subjects).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Replay: dataset directory or one trial CSV.
    #[arg(long, required_if_eq("source", "replay"))]
    dataset: Option<PathBuf>,
    /// Recording: the session directory.
    #[arg(long, required_if_eq("source", "recording"))]
    session: Option<PathBuf>,
    /// Replay: only this subject.
    #[arg(long)]
    subject: Option<String>,
    /// Replay: only this trial.
    #[arg(long)]
    trial: Option<String>,
    /// Replay pacing: 1 = real time, 10 = ten times faster (sample times are unchanged).
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Start over at the end (replay); the simulated subject always goes on.
    #[arg(long = "loop")]
    cycle: bool,
    /// Stop after this many seconds.
    #[arg(long)]
    duration: Option<f64>,
}

fn main() -> ExitCode {
    logging::init();
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(args: Args) -> anyhow::Result<()> {
    if !(args.speed > 0.0 && args.speed.is_finite()) {
        anyhow::bail!("--speed must be a positive number, got {}", args.speed);
    }
    let shutdown = Shutdown::install().context("installing signal handlers")?;
    // Load the source before joining the bus, so a bad dataset fails before anything starts.
    let start = clock::now_ns() + 50_000_000;
    let until = args.duration.map(|d| start + (d * 1e9) as u64);
    let (name, samples): (String, Box<dyn Iterator<Item = exo_resample::Raw>>) = match args.source {
        Source::Sim => {
            let subject = sim::SubjectParams::generate(args.seed, args.subject_index);
            let plans = sim::paper_protocol(args.seed, &subject);
            let name = format!(
                "simulated subject {} ({:.1} kg)",
                subject.id, subject.body_mass_kg
            );
            let stream = sim::RawStream::new(&subject, plans, args.seed, start, true);
            (name, Box::new(stream.map(to_raw)))
        }
        Source::Replay => {
            let path = args.dataset.as_ref().expect("clap requires --dataset");
            let sel = replay::Selection {
                subject: args.subject.clone(),
                trial: args.trial.clone(),
            };
            let trials = replay::Replay::load(path, &sel)
                .with_context(|| format!("loading the dataset {}", path.display()))?;
            let n = trials.len();
            let r = replay::Replay::new(trials, start, args.cycle);
            (
                format!("replay of {n} trial(s) from {}", path.display()),
                Box::new(r),
            )
        }
        Source::Recording => {
            let dir = args.session.as_ref().expect("clap requires --session");
            let session = exo_shared::recording::read_session(dir)
                .with_context(|| format!("reading the recording {}", dir.display()))?;
            let mut raw = exo_resample::merge_by_receipt(&session.imu, &session.plantar);
            exo_resample::shift_for_replay(&mut raw, start);
            (
                format!(
                    "replay of the recording {} ({} samples)",
                    dir.display(),
                    raw.len()
                ),
                Box::new(raw.into_iter()),
            )
        }
    };
    let bus = Bus::open("acquire").context("joining the bus")?;
    let imu = bus.publisher(&topics::IMU)?;
    let plantar = bus.publisher(&topics::PLANTAR)?;
    ready::notify_ready();
    tracing::info!(prefix = bus.prefix(), "acquiring: {name}");
    let mut probe = publish::Probe::new(bus.subscriber(&topics::PROBE)?);
    let n = publish::run_with_probe(
        samples,
        &imu,
        &plantar,
        args.speed,
        &shutdown,
        until,
        Some(&mut probe),
    )?;
    tracing::info!(
        imu = n.imu,
        plantar = n.plantar,
        bursts = n.bursts,
        probes = probe.marked,
        "acquisition stopped"
    );
    Ok(())
}

fn to_raw(s: sim::RawSample) -> exo_resample::Raw {
    match s {
        sim::RawSample::Imu(v) => exo_resample::Raw::Imu(v),
        sim::RawSample::Plantar(v) => exo_resample::Raw::Plantar(v),
    }
}
