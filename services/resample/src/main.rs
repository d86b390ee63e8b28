//! `exo-resample`: raw IMU and insole samples in, 100 Hz frames out.

use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use bytemuck::Zeroable;
use clap::Parser;
use exo_resample::{Config, Resampler};
use exo_shared::bus::Bus;
use exo_shared::payload::{Frame, MAX_IMUS};
use exo_shared::{clock, logging, ready, shutdown::Shutdown, topics};

/// Aligns the raw streams onto the 100 Hz grid by sample time and publishes frames.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// Number of IMUs (sensor ids 0..m).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=MAX_IMUS as i64))]
    imus: u32,
    /// Emit a frame at most this many ms after its grid time when a stream is behind.
    #[arg(long, default_value_t = 60)]
    max_wait_ms: u64,
    /// Interpolate across holes up to this many ms; longer ones are marked as gaps.
    #[arg(long, default_value_t = 50)]
    max_gap_ms: u64,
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
    let shutdown = Shutdown::install().context("installing signal handlers")?;
    let bus = Bus::open("resample").context("joining the bus")?;
    let imu = bus.subscriber(&topics::IMU)?;
    let plantar = bus.subscriber(&topics::PLANTAR)?;
    let frames = bus.publisher(&topics::FRAMES)?;
    let mut r = Resampler::new(Config {
        n_imus: args.imus as usize,
        max_wait_ns: args.max_wait_ms * 1_000_000,
        max_interp_gap_ns: args.max_gap_ms * 1_000_000,
        ..Config::default()
    });
    ready::notify_ready();
    tracing::info!(prefix = bus.prefix(), imus = args.imus, "resampler ready");

    let mut out = Frame::zeroed();
    let mut last_report = clock::now_ns();
    while !shutdown.requested() {
        let now = clock::now_ns();
        // Sleep until samples arrive (both raw streams notify the one event service the IMU
        // listener is on), or until the next frame's deadline passes.
        let timeout = r
            .next_deadline_ns()
            .map(|d| d.saturating_sub(now).clamp(1_000_000, 100_000_000))
            .unwrap_or(100_000_000);
        imu.wait(Duration::from_nanos(timeout))?;
        let a = imu.drain(|s| r.push_imu(s))?;
        let b = plantar.drain(|s| r.push_plantar(s))?;
        if a.publishers_died + b.publishers_died > 0 {
            tracing::warn!("a sample publisher died; waiting for its restart");
        }
        let now = clock::now_ns();
        // At most a few seconds of frames per wake-up, so a stop request is always seen.
        let mut burst = 0;
        while burst < 512 && r.poll(now, &mut out) {
            burst += 1;
            tracing::trace!(index = out.index, "frame");
            frames.send_stamped(out, |f, t| f.t_pub_ns = t)?;
        }
        if now - last_report > 10_000_000_000 {
            last_report = now;
            let s = r.stats();
            tracing::debug!(?s, "resampler stats");
        }
    }
    let s = r.stats();
    tracing::info!(
        frames = s.frames,
        gap_frames = s.gap_frames,
        seq_gaps = s.seq_gaps,
        out_of_order = s.out_of_order,
        "resampler stopped"
    );
    Ok(())
}
