//! `exo-supervisor`: runs the pipeline of a TOML file until SIGINT/SIGTERM or `--duration`.
//!
//! Starts the services in order (each after the previous one is ready), restarts them by their
//! policy, prints a status line to stdout whenever something changes, and stops them in reverse
//! order at the end. Exit code 0 after a requested stop (signal or `--duration`) or when every
//! service ended cleanly, 1 when services ended and at least one failed, 2 on bad arguments.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Parser;
use exo_shared::clock;
use exo_shared::shutdown::Shutdown;
use exo_supervisor::{Pipeline, ServiceState, Supervisor, SupervisorError, status_line};

#[derive(Parser, Debug)]
#[command(
    version,
    about = "Starts the exoskeleton pipeline's services, restarts them by policy, stops them cleanly"
)]
struct Args {
    /// Pipeline file (TOML).
    #[arg(long, value_name = "FILE")]
    pipeline: PathBuf,
    /// Stop after this many seconds (default: run until SIGINT/SIGTERM).
    #[arg(long, value_name = "SECONDS")]
    duration: Option<f64>,
    /// Only check the file and resolve the commands, then exit.
    #[arg(long)]
    check: bool,
    /// Where the e-stop latch is kept across restarts and crashes (default: the pipeline
    /// file's `[supervisor] state_dir`, else $STATE_DIRECTORY, $XDG_STATE_HOME/exo or
    /// ~/.local/state/exo).
    #[arg(long, value_name = "DIR")]
    state_dir: Option<PathBuf>,
    /// How often to look at the services, in ms.
    #[arg(long, value_name = "MS", default_value_t = 50, value_parser = clap::value_parser!(u64).range(10..=1000))]
    poll_ms: u64,
}

fn main() -> Result<()> {
    exo_shared::logging::init();
    let args = Args::parse();
    let duration = match args.duration {
        Some(d) if !(d.is_finite() && d > 0.0) => {
            bail!("--duration must be a positive number of seconds, got {d}")
        }
        Some(d) => Some(Duration::from_secs_f64(d)),
        None => None,
    };
    let mut pipeline = Pipeline::from_file(&args.pipeline)
        .with_context(|| format!("loading pipeline {}", args.pipeline.display()))?;
    if let Some(d) = &args.state_dir {
        pipeline.state_dir =
            std::path::absolute(d).with_context(|| format!("--state-dir {}", d.display()))?;
    }

    if args.check {
        // A report piped into `head` ends quietly when the pipe closes.
        // SAFETY: restoring the default disposition of SIGPIPE before any thread starts.
        unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
        return check(&pipeline);
    }

    let shutdown = Shutdown::install().context("installing the SIGINT/SIGTERM handlers")?;
    let t0 = clock::now_ns();
    let mut sup = match Supervisor::start_with(pipeline, &shutdown) {
        Ok(sup) => sup,
        Err(SupervisorError::Interrupted { service }) => {
            // A requested stop, only earlier: what was started is stopped already.
            tracing::info!("stop requested while starting '{service}'; stopped");
            return Ok(());
        }
        Err(e) => return Err(e).context("starting the pipeline"),
    };
    // Nested supervision: tell our own supervisor (if any) that the pipeline is up.
    exo_shared::ready::notify_ready();
    let stamp = || format!("[{:9.3} s]", clock::secs(clock::now_ns() - t0));
    // The events of the start itself (readiness) are summed up by this first line.
    sup.poll().context("watching the services")?;
    println!("{} {}", stamp(), status_line(&sup.status()));

    let deadline = duration.map(|d| t0 + d.as_nanos() as u64);
    let mut requested = false;
    loop {
        if shutdown.requested() || deadline.is_some_and(|d| clock::now_ns() >= d) {
            requested = true;
            break;
        }
        // Sleeps on the control socket: a request (an e-stop) is answered at once.
        let events = sup
            .wait_and_poll(Duration::from_millis(args.poll_ms))
            .context("watching the services")?;
        if !events.is_empty() {
            println!("{} {}", stamp(), status_line(&sup.status()));
        }
        if sup.all_down() {
            tracing::info!("no service left running");
            break;
        }
    }

    let failed: Vec<String> = sup
        .status()
        .into_iter()
        .filter(|s| s.state == ServiceState::Failed)
        .map(|s| s.name)
        .collect();
    let report = sup.stop().context("stopping the pipeline")?;
    for s in &report.stopped {
        println!(
            "{} stopped {} (pid {}): {:?}, {} after {:.3} s",
            stamp(),
            s.name,
            s.pid,
            s.how,
            s.status,
            s.took.as_secs_f64()
        );
    }
    for (name, e) in &report.errors {
        eprintln!("error stopping {name}: {e}");
    }
    if requested || failed.is_empty() {
        Ok(())
    } else {
        eprintln!("failed services: {}", failed.join(", "));
        std::process::exit(1);
    }
}

fn check(pipeline: &Pipeline) -> Result<()> {
    println!(
        "pipeline {}: bus prefix {:?}, logs in {}, e-stop state in {}, control socket {}, ready \
         timeout {} ms, stop grace {} ms",
        pipeline.origin,
        pipeline.bus_prefix,
        pipeline.log_dir.display(),
        pipeline.state_dir.display(),
        pipeline.control_socket.display(),
        pipeline.ready_timeout.as_millis(),
        pipeline.stop_grace.as_millis()
    );
    let mut missing = 0;
    for s in &pipeline.services {
        match exo_supervisor::process::resolve_command(s, &pipeline.base_dir) {
            Ok(p) => println!(
                "  {:<12} {} {:?} (restart {:?}, ready {}, cwd {}, tuning {})",
                s.name,
                p.display(),
                s.args,
                s.restart,
                s.ready,
                s.cwd.display(),
                s.tuning.describe()
            ),
            Err(e) => {
                missing += 1;
                println!("  {:<12} ERROR: {e}", s.name);
            }
        }
    }
    let sw = &pipeline.swap;
    if let Some(svc) = &sw.service {
        let standby = match (sw.standby, sw.standby_cpu_affinity.as_slice()) {
            (false, _) => "no hot standby".to_string(),
            (true, []) => "a hot standby (the service's CPUs)".to_string(),
            (true, cpus) => format!("a hot standby on CPUs {cpus:?}"),
        };
        println!("swap: predictor service {svc:?} (live swaps), {standby}");
    }
    if missing > 0 {
        bail!("{missing} command(s) not found");
    }
    Ok(())
}
