//! `exo-record`: records a running pipeline's raw streams and frames, or exports a recording to
//! the dataset format.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use clap::{Parser, Subcommand};
use exo_recorder::{Recorder, export};
use exo_shared::bus::Bus;
use exo_shared::recording::{SessionMeta, read_session};
use exo_shared::{clock, logging, ready, shutdown::Shutdown, topics};

/// Records a running pipeline (read-only) or exports a recording.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Records raw IMU and insole samples (device and host times) and frames to a session
    /// directory, flushed every `--flush-ms`.
    Record {
        /// Session directory to create.
        #[arg(long)]
        out: PathBuf,
        /// Bus prefix of the pipeline (default: EXO_BUS_PREFIX, else "exo_").
        #[arg(long)]
        prefix: Option<String>,
        /// Stop after this many seconds (default: until Ctrl-C).
        #[arg(long)]
        duration: Option<f64>,
        /// IMU site names in sensor-id order (the dataset header on export).
        #[arg(long, value_delimiter = ',', default_value = "shank_left,shank_right")]
        sites: Vec<String>,
        /// Flush cadence: a crash loses at most this much.
        #[arg(long, default_value_t = 500)]
        flush_ms: u64,
    },
    /// Resamples a recording's raw streams (with the live resampler's code) into
    /// `<out>/<subject>/<trial>.csv`.
    Export {
        /// Session directory.
        #[arg(long)]
        session: PathBuf,
        /// Dataset directory to write into.
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value = "s01")]
        subject: String,
        #[arg(long, default_value = "t01")]
        trial: String,
        /// Cut the session into trials of this many seconds (`<trial>_01`, `<trial>_02`, …).
        #[arg(long)]
        trial_seconds: Option<f64>,
    },
    /// Checks a recording (after copying it off the Pi's SD card, say): every stream's header,
    /// records and checksums. Exits 1 if a record is corrupt or a file unreadable.
    Verify {
        /// Session directory.
        #[arg(long)]
        session: PathBuf,
    },
}

fn main() -> ExitCode {
    logging::init();
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("exo-record: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(args: Args) -> anyhow::Result<()> {
    match args.cmd {
        Cmd::Record {
            out,
            prefix,
            duration,
            sites,
            flush_ms,
        } => {
            let shutdown = Shutdown::install()?;
            let prefix = prefix.unwrap_or_else(exo_shared::bus::prefix_from_env);
            let bus = Bus::open_with_prefix("recorder", &prefix)?;
            // Observers: large buffers (bursts at 2 kHz), but never more than the service allows.
            let imu = bus.observer(&topics::IMU, topics::IMU.max_buffer)?;
            let plantar = bus.observer(&topics::PLANTAR, topics::PLANTAR.max_buffer)?;
            let frames = bus.observer(&topics::FRAMES, topics::FRAMES.max_buffer)?;
            let started = clock::now_ns();
            let mut rec = Recorder::create(
                &out,
                &SessionMeta {
                    prefix: prefix.clone(),
                    started_ns: started,
                    sites,
                    description: String::new(),
                },
            )?;
            ready::notify_ready();
            eprintln!(
                "exo-record: recording bus {prefix:?} into {}",
                out.display()
            );
            let until = duration.map(|d| started + (d * 1e9) as u64);
            let mut next_flush = started + flush_ms * 1_000_000;
            let mut err: Option<anyhow::Error> = None;
            while !shutdown.requested()
                && until.is_none_or(|u| clock::now_ns() < u)
                && err.is_none()
            {
                imu.wait(Duration::from_millis(50))?;
                imu.drain(|s| {
                    if let Err(e) = rec.imu.push(s) {
                        err.get_or_insert(e.into());
                    }
                })?;
                plantar.drain(|s| {
                    if let Err(e) = rec.plantar.push(s) {
                        err.get_or_insert(e.into());
                    }
                })?;
                frames.drain(|s| {
                    if let Err(e) = rec.frames.push(s) {
                        err.get_or_insert(e.into());
                    }
                })?;
                let now = clock::now_ns();
                if now >= next_flush {
                    next_flush = now + flush_ms * 1_000_000;
                    rec.flush()?;
                }
            }
            rec.flush()?;
            eprintln!(
                "exo-record: {} IMU samples, {} insole samples, {} frames in {}",
                rec.imu.records(),
                rec.plantar.records(),
                rec.frames.records(),
                out.display()
            );
            match err {
                Some(e) => Err(e),
                None => Ok(()),
            }
        }
        Cmd::Verify { session } => verify(&session),
        Cmd::Export {
            session,
            out,
            subject,
            trial,
            trial_seconds,
        } => {
            let s = read_session(&session)
                .with_context(|| format!("reading the session {}", session.display()))?;
            if s.trailing_bytes() > 0 {
                eprintln!(
                    "exo-record: the session was cut ({} bytes of a partial last record ignored)",
                    s.trailing_bytes()
                );
            }
            for line in s.corrupt_summary() {
                eprintln!("exo-record: {line}");
            }
            if trial_seconds.is_some_and(|t| !(t >= 1.0 && t.is_finite())) {
                anyhow::bail!("--trial-seconds must be at least 1");
            }
            for r in export(&s, &out, &subject, &trial, trial_seconds)? {
                println!(
                    "exported {} rows to {} ({} rows without insole data trimmed, {} rows with force held across insole gaps)",
                    r.rows,
                    r.path.display(),
                    r.trimmed,
                    r.held_force_rows
                );
            }
            Ok(())
        }
    }
}

/// `exo-record verify`: one line per stream file, then the verdict.
fn verify(session: &std::path::Path) -> anyhow::Result<()> {
    let s = read_session(session)?;
    println!(
        "{}: prefix {:?}, sites {}",
        session.join(exo_shared::recording::META_FILE).display(),
        s.meta.prefix,
        s.meta.sites.join(",")
    );
    let span_s = |ts: &mut dyn Iterator<Item = u64>| {
        let (lo, hi) = ts.fold((u64::MAX, 0), |(lo, hi), t| (lo.min(t), hi.max(t)));
        if hi >= lo {
            (hi - lo) as f64 / 1e9
        } else {
            0.0
        }
    };
    for (name, i) in &s.streams {
        let (n, span) = match *name {
            exo_shared::recording::IMU_FILE => {
                (s.imu.len(), span_s(&mut s.imu.iter().map(|r| r.t_recv_ns)))
            }
            exo_shared::recording::PLANTAR_FILE => (
                s.plantar.len(),
                span_s(&mut s.plantar.iter().map(|r| r.t_recv_ns)),
            ),
            _ => (
                s.frames.len(),
                span_s(&mut s.frames.iter().map(|f| f.t_frame_ns)),
            ),
        };
        println!(
            "{name:<12} {:<22} {n:>9} records over {span:>8.1} s, {}, {} corrupt, {} trailing bytes",
            i.type_name,
            if i.checksummed {
                "checksummed"
            } else {
                "no checksums (EXOREC1)"
            },
            i.corrupt_records,
            i.trailing_bytes
        );
    }
    if let Some((name, at)) = s
        .streams
        .iter()
        .find_map(|(name, i)| i.first_corrupt_offset.map(|at| (name, at)))
    {
        anyhow::bail!(
            "{}: {} corrupt record(s), the first at {name} byte {at} (they are skipped on export \
             and replay; the rest is intact)",
            session.display(),
            s.corrupt_records()
        );
    }
    match s.trailing_bytes() {
        0 => println!("OK"),
        t => {
            println!("OK, cut: {t} bytes of a partial last record (the recording was interrupted)")
        }
    }
    Ok(())
}
