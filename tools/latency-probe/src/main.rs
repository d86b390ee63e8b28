//! `latency-probe`: attaches to a running pipeline as a read-only observer and times the delay
//! chain of the paper, `t_d = t_dm + t_dc + t_dr`, hop by hop, from the stamps in the messages.
//!
//! One line per second (p50/p99/max per hop and counts, like copper-rs's monitor), and at the end
//! a table and a JSON report that sets `t_d` against the horizon `s × 10 ms` and recommends the
//! smallest `s` whose margin holds at p99, plus an SVG histogram of every hop.
//!
//! The probe only subscribes (with its own buffers, safe overflow on): when it falls behind it
//! loses samples, the pipeline never waits for it.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use exo_observe::{Chain, Hop, Samples, svg};
use exo_shared::bus::Bus;
use exo_shared::payload::{FRAME_PERIOD_NS, ProbeRequest, actuator_event, flags, role};
use exo_shared::{clock, logging, shutdown::Shutdown, topics};

/// Times the delay chain of a running pipeline, read-only.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// Bus prefix of the pipeline (default: EXO_BUS_PREFIX, else "exo_").
    #[arg(long)]
    prefix: Option<String>,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long)]
    duration: Option<f64>,
    /// Write the final report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write a histogram of every hop as SVG here.
    #[arg(long)]
    histogram: Option<PathBuf>,
    /// Margin the recommended horizon keeps over the p99 of t_d, ms.
    #[arg(long, default_value_t = 10.0)]
    margin_ms: f64,
    /// No per-second lines.
    #[arg(long)]
    quiet: bool,
    /// Active mode: ask `acquire` to mark a raw sample (`--rate` per second) and time the marked
    /// sample through every stage to the actuator's write to the board, without needing a
    /// walking subject.
    #[arg(long)]
    active: bool,
    /// Active mode: probes per second.
    #[arg(long, default_value_t = 5.0)]
    rate: f64,
}

/// Active-mode timing of one marked sample at a time.
#[derive(Default)]
struct Active {
    next_id: u64,
    /// (id, request time, marked sample published, frame index and publish time, prediction)
    inflight: Option<Inflight>,
    hops: [Samples; 5],
    sent: u64,
    completed: u64,
    timed_out: u64,
}

#[derive(Clone, Copy)]
struct Inflight {
    t_request: u64,
    t_sample: Option<u64>,
    frame: Option<(u64, u64)>,
    t_pred: Option<u64>,
}

const ACTIVE_HOPS: [&str; 5] = [
    "request→marked sample published",
    "marked sample→frame",
    "frame→prediction",
    "prediction→board write",
    "request→board write (chain)",
];

fn main() -> ExitCode {
    logging::init();
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("latency-probe: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(args: Args) -> anyhow::Result<()> {
    let shutdown = Shutdown::install().context("installing signal handlers")?;
    let prefix = args
        .prefix
        .clone()
        .unwrap_or_else(exo_shared::bus::prefix_from_env);
    let bus = Bus::open_with_prefix("latency-probe", &prefix)?;
    let frames = bus.observer(&topics::FRAMES, 128)?;
    let preds = bus.observer(&topics::PREDICTIONS, 128)?;
    let cmds = bus.observer(&topics::COMMANDS, 64)?;
    let events = bus.observer(&topics::ACTUATOR_EVENTS, 256)?;
    let probe_pub = if args.active {
        if !(args.rate > 0.0 && args.rate <= 50.0) {
            anyhow::bail!(
                "--rate must be in (0, 50] probes per second, got {}",
                args.rate
            );
        }
        Some((
            bus.publisher(&topics::PROBE)?,
            bus.observer(&topics::IMU, 1024)?,
        ))
    } else {
        None
    };
    let mut active = Active::default();
    let probe_period = (1e9 / args.rate) as u64;
    let mut next_probe = clock::now_ns();
    eprintln!(
        "latency-probe: observing bus {prefix:?}{}; Ctrl-C for the report",
        if args.active {
            " (active: marking samples)"
        } else {
            ""
        }
    );

    let mut chain = Chain::new();
    let mut horizon = 0u32;
    let t0 = clock::now_ns();
    let until = args.duration.map(|d| t0 + (d * 1e9) as u64);
    let mut next_line = t0 + 1_000_000_000;
    let mut prev = chain.counts;
    let line_hops = [
        Hop::MeasureToReceive,
        Hop::ReceiveToFrame,
        Hop::FrameToPrediction,
        Hop::PredictionToCommand,
        Hop::CommandToMotor,
        Hop::Total,
    ];
    while !shutdown.requested() && until.is_none_or(|u| clock::now_ns() < u) {
        frames.wait(Duration::from_millis(if args.active { 20 } else { 100 }))?;
        if let Some((_, imu)) = &probe_pub {
            imu.drain(|v| {
                if v.flags & flags::PROBE != 0
                    && let Some(inf) = active.inflight.as_mut()
                    && inf.t_sample.is_none()
                    && v.t_pub_ns >= inf.t_request
                {
                    inf.t_sample = Some(v.t_pub_ns);
                }
            })?;
        }
        frames.drain(|f| {
            chain.frame(f);
            if f.flags & flags::PROBE != 0
                && let Some(inf) = active.inflight.as_mut()
                && inf.t_sample.is_some()
                && inf.frame.is_none()
            {
                inf.frame = Some((f.index, f.t_pub_ns));
            }
        })?;
        preds.drain(|p| {
            if p.role == role::ACTIVE {
                horizon = p.horizon;
                if let Some(inf) = active.inflight.as_mut()
                    && inf.frame.is_some_and(|(k, _)| k == p.frame_index)
                    && inf.t_pred.is_none()
                {
                    inf.t_pred = Some(p.t_pub_ns);
                }
            }
            chain.prediction(p)
        })?;
        cmds.drain(|c| chain.command(c))?;
        events.drain(|e| {
            chain.actuator_event(e);
            if e.kind == actuator_event::PROBE_ECHO
                && let Some(inf) = active.inflight
                && let (Some(ts), Some((k, tf)), Some(tp)) = (inf.t_sample, inf.frame, inf.t_pred)
                && k == e.frame_index
            {
                let d = |a: u64, b: u64| b.saturating_sub(a);
                active.hops[0].push(d(inf.t_request, ts));
                active.hops[1].push(d(ts, tf));
                active.hops[2].push(d(tf, tp));
                active.hops[3].push(d(tp, e.t_host_ns));
                active.hops[4].push(d(inf.t_request, e.t_host_ns));
                active.completed += 1;
                active.inflight = None;
            }
        })?;
        if let Some((probe, _)) = &probe_pub {
            let now = clock::now_ns();
            if let Some(inf) = active.inflight
                && now > inf.t_request + 1_000_000_000
            {
                active.timed_out += 1;
                active.inflight = None;
            }
            if active.inflight.is_none() && now >= next_probe {
                next_probe = now + probe_period;
                active.next_id += 1;
                probe.send_stamped(
                    ProbeRequest {
                        id: active.next_id,
                        t_request_ns: 0,
                    },
                    |r, t| r.t_request_ns = t,
                )?;
                active.sent += 1;
                active.inflight = Some(Inflight {
                    t_request: clock::now_ns(),
                    t_sample: None,
                    frame: None,
                    t_pred: None,
                });
            }
        }
        let now = clock::now_ns();
        if now >= next_line {
            next_line += 1_000_000_000;
            let c = chain.counts;
            let mut line = format!("[{:5.0} s]", (now - t0) as f64 * 1e-9);
            for h in line_hops {
                let w = chain.take_window(h);
                line.push_str(&format!(" {} {}", h.short(), w.ms(2)));
            }
            for h in Hop::ALL {
                if !line_hops.contains(&h) {
                    chain.take_window(h);
                }
            }
            line.push_str(&format!(
                " ms (p50/p99/max) | frames {} preds {} cmds {} starts {}",
                c.frames - prev.frames,
                c.predictions - prev.predictions,
                c.commands - prev.commands,
                c.motor_starts - prev.motor_starts
            ));
            prev = c;
            if !args.quiet {
                let _ = writeln!(std::io::stdout().lock(), "{line}");
            }
        }
    }
    report(&chain, horizon, &args, args.active.then_some(&active))
}

fn report(chain: &Chain, horizon: u32, args: &Args, active: Option<&Active>) -> anyhow::Result<()> {
    let margin_ns = (args.margin_ms * 1e6) as u64;
    println!(
        "\n{:<28} {:>9} {:>9} {:>9} {:>9} {:>8}",
        "hop", "p50 ms", "p99 ms", "max ms", "mean ms", "count"
    );
    let mut hops = serde_json::Map::new();
    for h in Hop::ALL {
        let s = chain.summary(h);
        let f = |ns: u64| ns as f64 / 1e6;
        println!(
            "{:<28} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>8}",
            h.name(),
            f(s.p50_ns),
            f(s.p99_ns),
            f(s.max_ns),
            s.mean_ns / 1e6,
            s.count
        );
        hops.insert(h.name().into(), serde_json::to_value(s)?);
    }
    let total = chain.summary(Hop::Total);
    let horizon_ms = horizon as f64 * FRAME_PERIOD_NS as f64 / 1e6;
    let rec = chain.recommended_horizon(margin_ns);
    let td_p99_ms = total.p99_ns as f64 / 1e6;
    if total.count > 0 {
        println!(
            "\nt_d p99 {td_p99_ms:.1} ms vs horizon s = {horizon} ({horizon_ms:.0} ms): margin {:.1} ms {}",
            horizon_ms - td_p99_ms,
            if horizon_ms > td_p99_ms {
                "(holds)"
            } else {
                "(DOES NOT HOLD: assists will be late)"
            }
        );
    } else {
        println!(
            "\nno assist was timed end to end yet (no motor start seen); t_d is estimated from the hops"
        );
    }
    match rec {
        Some(s) => println!(
            "recommended horizon: s = {s} frames ({} ms), the smallest with {:.0} ms to spare over p99 t_d",
            s * 10,
            args.margin_ms
        ),
        None => println!("recommended horizon: - (no predictions seen)"),
    }
    let mut active_json = serde_json::Value::Null;
    if let Some(a) = active {
        println!(
            "\nactive probes: {} sent, {} timed through the chain, {} lost or timed out",
            a.sent, a.completed, a.timed_out
        );
        let mut m = serde_json::Map::new();
        for (name, s) in ACTIVE_HOPS.iter().zip(&a.hops) {
            let s = s.summary();
            println!(
                "{:<34} {:>9.3} {:>9.3} {:>9.3} ms (p50/p99/max, n = {})",
                name,
                s.p50_ns as f64 / 1e6,
                s.p99_ns as f64 / 1e6,
                s.max_ns as f64 / 1e6,
                s.count
            );
            m.insert((*name).into(), serde_json::to_value(s)?);
        }
        active_json = serde_json::json!({
            "sent": a.sent, "completed": a.completed, "timed_out": a.timed_out, "hops": m,
        });
    }
    let json = serde_json::json!({
        "active": active_json,
        "counts": chain.counts,
        "hops": hops,
        "horizon_frames": horizon,
        "t_d_p99_ms": (total.count > 0).then_some(td_p99_ms),
        "margin_ms": (total.count > 0).then_some(horizon_ms - td_p99_ms),
        "recommended_horizon_frames": rec,
        "recommendation_margin_ms": args.margin_ms,
    });
    if let Some(p) = &args.json {
        std::fs::write(p, serde_json::to_string_pretty(&json)?)
            .with_context(|| format!("writing {}", p.display()))?;
        println!("report written to {}", p.display());
    }
    if let Some(p) = &args.histogram {
        let panels: Vec<_> = Hop::ALL
            .iter()
            .map(|&h| (h.name(), chain.samples(h).histogram()))
            .collect();
        let figure = svg::histograms(&panels, 3, 360, 180).context("drawing the histograms")?;
        std::fs::write(p, figure).with_context(|| format!("writing {}", p.display()))?;
        println!("histograms written to {}", p.display());
    }
    Ok(())
}
