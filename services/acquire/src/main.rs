//! `exo-acquire`: publishes raw IMU and insole samples from the simulated subject, a replayed
//! dataset or recording, or real sensors: TSND151 IMUs over serial (or two emulated ones on
//! pseudo-terminals), BLE devices through BlueZ, a recorded BLE payload stream, or a loadsol
//! export. See `docs/hardware.md` for connecting the devices.
//!
//! The sources and their selection are the library's ([`exo_acquire::source`]); this file opens
//! the source and the ports and hands them to the publisher.

use std::process::ExitCode;
use std::sync::atomic::Ordering;

use anyhow::Context;
use clap::Parser;
use exo_acquire::hw::live;
use exo_acquire::publish;
use exo_acquire::source::{self, Opened, SourceConfig};
use exo_shared::runner::{self, Service};
use exo_shared::{clock, topics};

/// Publishes raw sensor samples at their native rates, in real time.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    #[command(flatten)]
    source: SourceConfig,
    /// Replay pacing: 1 = real time, 10 = ten times faster (sample times are unchanged).
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Stop after this many seconds.
    #[arg(long)]
    duration: Option<f64>,
}

/// The first sample of a paced source is due this long after its ports are open.
const FIRST_SAMPLE_LEAD_NS: u64 = 1_000_000;

fn main() -> ExitCode {
    runner::main(|| run(Args::parse()))
}

fn run(args: Args) -> anyhow::Result<()> {
    if !(args.speed > 0.0 && args.speed.is_finite()) {
        anyhow::bail!("--speed must be a positive number, got {}", args.speed);
    }
    if let Some(d) = args.duration
        && !(d > 0.0 && d.is_finite())
    {
        anyhow::bail!("--duration must be a positive number of seconds, got {d}");
    }
    let svc = Service::start("acquire")?;
    // Open the source before joining the bus, so a bad dataset or a missing device fails
    // before anything starts.
    let t_open = clock::now_ns();
    let opened = source::open(&args.source)?;
    let t_opened = clock::now_ns();
    let bus = svc.join().context("joining the bus")?;
    let imu = bus.publisher(&topics::IMU)?;
    let plantar = bus.publisher(&topics::PLANTAR)?;
    svc.ready();
    match opened {
        Opened::Paced {
            name,
            start,
            assists,
        } => {
            if let Some(inbox) = assists {
                inbox
                    .connect(&bus)
                    .context("subscribing to the assist commands")?;
            }
            let mut probe = publish::Probe::new(bus.subscriber(&topics::PROBE)?);
            // The time base once every port is open: a restart costs what it takes, no more.
            let t0 = clock::now_ns() + FIRST_SAMPLE_LEAD_NS;
            let samples = start(t0);
            tracing::info!(
                prefix = bus.prefix(),
                open_ms = (t_opened - t_open) as f64 / 1e6,
                join_ms = (t0 - FIRST_SAMPLE_LEAD_NS - t_opened) as f64 / 1e6,
                "acquiring: {name}"
            );
            let until = args.duration.map(|d| t0 + (d * 1e9) as u64);
            let n = publish::run_with_probe(
                samples,
                &imu,
                &plantar,
                args.speed,
                svc.shutdown(),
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
        }
        Opened::Live(src) => {
            tracing::info!(prefix = bus.prefix(), "acquiring: {}", src.name);
            let until = args.duration.map(|d| clock::now_ns() + (d * 1e9) as u64);
            let mut sink = live::BusSink::new(&imu, &plantar);
            let result = live::run(&src.rx, &mut sink, svc.shutdown(), until);
            let refused = src.refused.clone();
            src.finish();
            let n = result?;
            tracing::info!(
                imu = n.imu,
                plantar = n.plantar,
                bursts = n.bursts,
                refused = refused.load(Ordering::Relaxed),
                "acquisition stopped"
            );
        }
    }
    Ok(())
}
