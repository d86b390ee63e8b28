//! `exo-bench`: measures the controller on this machine — one iceoryx2 hop against a Unix
//! socket and a channel, the whole software chain with the real services (and the effect of
//! the supervisor's real-time knobs), the CPU time of each service, and the paper's Table 1 —
//! repeating every measurement and reporting medians over the runs, with the targets as
//! pass/miss. See the crate docs of `exo_bench` and `docs/performance.md`.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, bail};
use clap::{Parser, Subcommand, ValueEnum};
use exo_bench::chain::{self, ChainConfig, ChainPlan, ModelChoice, Spin};
use exo_bench::hop::{self, Mech, Plan};
use exo_bench::report::{ChainResult, HopCollect, Report};
use exo_bench::{BenchError, sys, table1};
use exo_shared::logging;
use exo_shared::shutdown::Shutdown;
use exo_supervisor::{SupervisorError, Tuning};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Part {
    /// One hop: iceoryx2 vs Unix socket vs channel.
    Hop,
    /// The whole chain with the real services, and their CPU time.
    Chain,
    /// The paper's Table 1 (computation time against n).
    Table1,
}

/// Measures latency and CPU of the exoskeleton controller on this machine, with baselines.
///
/// Parts (all by default): `table1` (computation time per prediction for n = 1..40 next to the
/// paper's Raspberry Pi 3B), `hop` (one 200-byte Frame between two processes: iceoryx2 as the
/// services use it vs a Unix socket vs an in-process channel, at 100 Hz and in bursts), and
/// `chain` (exo-resample, exo-predict and exo-actuate with the emulated board, fed at full
/// rate; per-hop latency and CPU per service, with and without SCHED_FIFO and CPU pinning).
/// Every measurement is repeated; medians over the runs are reported. Needs the services
/// built (`cargo build --release --workspace`); they are looked up next to this binary.
#[derive(Parser, Debug)]
#[command(version, about, long_about)]
struct Args {
    #[command(subcommand)]
    cmd: Option<Cmd>,
    /// A short run (about 45 s here): fewer repetitions and messages, chain baseline,
    /// rt+pinned and spin:predict only.
    #[arg(long)]
    quick: bool,
    /// Only these parts (comma separated).
    #[arg(long, value_enum, value_delimiter = ',')]
    only: Vec<Part>,
    /// Repetitions of every hop and chain measurement (default 5 and 3; quick: 3 and 1).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=100))]
    runs: Option<u32>,
    /// Measured seconds per chain run, after the warm-up (default 15; quick: 4).
    #[arg(long)]
    chain_seconds: Option<f64>,
    /// SCHED_FIFO priority of the services in the tuned chain configurations.
    #[arg(long, default_value_t = 50, value_parser = clap::value_parser!(u8).range(1..=99))]
    rt_priority: u8,
    /// CPUs of the services in the rt+pinned configuration (default: the last CPU); the
    /// benchmark's own threads then run on the others.
    #[arg(long, value_delimiter = ',')]
    service_cpus: Vec<usize>,
    /// Chain: only the baseline configuration (no real-time knobs).
    #[arg(long)]
    baseline_only: bool,
    /// Table 1: also time PyTorch on the same network in this run
    /// (tools/bench/pytorch_baseline.py; needs python3 with torch and numpy).
    #[arg(long)]
    pytorch: bool,
    /// Model file for exo-predict (default: its bundled model; a random model of the paper's
    /// shape if it has none).
    #[arg(long, value_name = "FILE")]
    model: Option<PathBuf>,
    /// Directory of exo-resample, exo-predict and exo-actuate (default: next to this binary,
    /// then PATH).
    #[arg(long, value_name = "DIR")]
    bin_dir: Option<PathBuf>,
    /// Output directory: the report (`report.json`) and the services' logs (`logs/`).
    #[arg(long, default_value = "out/bench")]
    out: PathBuf,
    /// Write the JSON report here instead of `<out>/report.json`.
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// The sending side of the hop benchmark (started by exo-bench itself).
    #[command(hide = true)]
    Peer {
        #[arg(long)]
        mech: String,
        #[arg(long)]
        endpoint: String,
        #[arg(long)]
        total: usize,
        #[arg(long)]
        period_ns: u64,
        #[arg(long)]
        burst: usize,
    },
}

fn main() -> ExitCode {
    if std::env::var_os("RUST_LOG").is_none() {
        // SAFETY: no other thread exists yet. The supervisor's per-service lines would drown
        // the progress lines; the services get RUST_LOG=info in their pipeline instead.
        unsafe { std::env::set_var("RUST_LOG", "warn") };
    }
    logging::init();
    let args = Args::parse();
    if let Some(Cmd::Peer {
        mech,
        endpoint,
        total,
        period_ns,
        burst,
    }) = &args.cmd
    {
        let Some(m) = Mech::parse(mech) else {
            eprintln!("exo-bench peer: unknown transport {mech:?}");
            return ExitCode::from(2);
        };
        let plan = Plan {
            messages: *total,
            warmup: 0,
            period_ns: *period_ns,
            burst: *burst,
        };
        return match hop::peer_main(m, endpoint, &plan) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("exo-bench peer ({mech}): {e}");
                ExitCode::FAILURE
            }
        };
    }
    match run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let interrupted = e
                .downcast_ref::<BenchError>()
                .is_some_and(|b| matches!(b, BenchError::Interrupted));
            eprintln!("exo-bench: {e:#}");
            if interrupted {
                ExitCode::from(130)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}

/// How much of everything a run does.
struct Sizes {
    hop_runs: usize,
    chain_runs: usize,
    rate: Plan,
    burst: Plan,
    chain_seconds: f64,
    warmup: Duration,
    table1: table1::Plan,
}

fn sizes(args: &Args) -> anyhow::Result<Sizes> {
    let q = args.quick;
    let chain_seconds = args.chain_seconds.unwrap_or(if q { 4.0 } else { 15.0 });
    if !(chain_seconds.is_finite() && (0.5..=3600.0).contains(&chain_seconds)) {
        bail!("--chain-seconds must be between 0.5 and 3600, got {chain_seconds}");
    }
    let runs = args.runs.map(|r| r as usize);
    Ok(Sizes {
        hop_runs: runs.unwrap_or(if q { 3 } else { 5 }),
        chain_runs: runs.unwrap_or(if q { 1 } else { 3 }),
        rate: Plan {
            messages: if q { 100 } else { 500 },
            warmup: 20,
            period_ns: 10_000_000,
            burst: 1,
        },
        burst: Plan {
            messages: if q { 20 * 16 } else { 100 * 16 },
            warmup: 16,
            period_ns: 10_000_000,
            burst: 16,
        },
        chain_seconds,
        warmup: Duration::from_millis(if q { 1500 } else { 2000 }),
        table1: if q {
            table1::Plan {
                batches: 21,
                calls: 50,
            }
        } else {
            table1::Plan {
                batches: 101,
                calls: 200,
            }
        },
    })
}

fn configs(args: &Args) -> anyhow::Result<Vec<ChainConfig>> {
    let n_cpus = sys::cpus_online();
    let mut v = vec![ChainConfig {
        name: "baseline".into(),
        tuning: Tuning::default(),
        bench_cpus: vec![],
        spin: None,
    }];
    if args.baseline_only {
        return Ok(v);
    }
    let rt = Tuning {
        realtime_priority: Some(args.rt_priority),
        ..Tuning::default()
    };
    if !args.quick {
        v.push(ChainConfig {
            name: "rt".into(),
            tuning: rt.clone(),
            bench_cpus: vec![],
            spin: None,
        });
    }
    let service_cpus = if args.service_cpus.is_empty() {
        vec![n_cpus - 1]
    } else {
        args.service_cpus.clone()
    };
    if let Some(c) = service_cpus.iter().find(|&&c| c >= n_cpus) {
        bail!("--service-cpus: CPU {c} does not exist (this machine has {n_cpus})");
    }
    let bench_cpus: Vec<usize> = (0..n_cpus).filter(|c| !service_cpus.contains(c)).collect();
    v.push(ChainConfig {
        name: "rt+pinned".into(),
        tuning: Tuning {
            cpu_affinity: service_cpus,
            ..rt
        },
        bench_cpus,
        spin: None,
    });
    // The predictor busy-polling on the last CPU (`wait = "spin"`), everything else on the
    // others: event mode against spin mode for the hop frame → prediction. Without SCHED_FIFO:
    // a real-time task that never sleeps is throttled by the kernel for 50 ms of every second
    // (`kernel.sched_rt_runtime_us`, see docs/deploy-pi.md), which is no way to measure it.
    if n_cpus >= 2 {
        let others: Vec<usize> = (0..n_cpus - 1).collect();
        v.push(ChainConfig {
            name: exo_bench::report::SPIN_CONFIG.into(),
            tuning: Tuning::default(),
            bench_cpus: others.clone(),
            spin: Some(Spin {
                service: "predict",
                cpu: n_cpus - 1,
                others,
            }),
        });
    }
    Ok(v)
}

fn run(args: Args) -> anyhow::Result<()> {
    let shutdown = Shutdown::install().context("installing the SIGINT/SIGTERM handlers")?;
    let sz = sizes(&args)?;
    let parts = if args.only.is_empty() {
        vec![Part::Table1, Part::Hop, Part::Chain]
    } else {
        args.only.clone()
    };
    let exe = std::env::current_exe().context("locating this binary (for the hop peer)")?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating the output directory {}", args.out.display()))?;
    let out = std::fs::canonicalize(&args.out)
        .with_context(|| format!("resolving {}", args.out.display()))?;
    let mut report = Report {
        machine: sys::machine(),
        quick: args.quick,
        command: std::env::args().collect::<Vec<_>>().join(" "),
        hop_runs: sz.hop_runs,
        chain_runs: sz.chain_runs,
        load1_start: sys::load1(),
        ..Report::default()
    };
    eprintln!("exo-bench: {}", report.machine);

    let result = measure(&args, &sz, &parts, &exe, &out, &shutdown, &mut report);

    // Whatever happened: nothing of ours may stay on the bus.
    let stem = sys::own_prefix_stem();
    let _ = exo_shared::bus::remove_bus_files(&stem);
    report.leftovers = exo_shared::bus::bus_files(&stem)
        .iter()
        .map(|p| p.display().to_string())
        .collect();
    report.load1_end = sys::load1();
    report.compute_ratios();
    report.compute_targets();
    println!("{}", report.text());
    let json = args.json.clone().unwrap_or_else(|| out.join("report.json"));
    std::fs::write(&json, serde_json::to_string_pretty(&report)?)
        .with_context(|| format!("writing {}", json.display()))?;
    println!("report written to {}", json.display());
    result
}

fn measure(
    args: &Args,
    sz: &Sizes,
    parts: &[Part],
    exe: &std::path::Path,
    out: &std::path::Path,
    shutdown: &Shutdown,
    report: &mut Report,
) -> anyhow::Result<()> {
    if parts.contains(&Part::Table1) {
        eprintln!("exo-bench: Table 1 (n = 1, 10, 20, 30, 40)");
        report.table1 = table1::run(&sz.table1)?;
        let mut kernels = table1::run_kernels(&sz.table1)?;
        if args.pytorch {
            eprintln!(
                "exo-bench: PyTorch on the same network ({})",
                table1::PYTORCH_SCRIPT
            );
            kernels.pytorch = Some(table1::pytorch_baseline()?);
        }
        report.table1_kernels = Some(kernels);
    }
    if parts.contains(&Part::Hop) {
        let machine0 = sys::CpuTimes::now().ok();
        let mut rate = HopCollect::default();
        let mut burst = HopCollect::default();
        for r in 0..sz.hop_runs {
            for (collect, plan, name) in [
                (&mut rate, &sz.rate, "rate"),
                (&mut burst, &sz.burst, "burst"),
            ] {
                for m in Mech::ALL {
                    eprintln!(
                        "exo-bench: hop {name} {} run {}/{}",
                        m.name(),
                        r + 1,
                        sz.hop_runs
                    );
                    let run = hop::run(m, plan, exe, shutdown)
                        .with_context(|| format!("hop benchmark, {} ({name})", m.name()))?;
                    collect.add(m, run.latencies_ns, run.lost);
                }
            }
            // The wake-up floor: no message, only the sleep every receiver above also does.
            for (name, prio) in [
                (exo_bench::report::TIMER, None),
                (exo_bench::report::TIMER_RT, Some(args.rt_priority)),
            ] {
                eprintln!("exo-bench: hop rate {name} run {}/{}", r + 1, sz.hop_runs);
                match hop::run_timer(&sz.rate, prio) {
                    Ok(run) => rate.add_row(name, run.latencies_ns, run.lost),
                    Err(e) => eprintln!("exo-bench: {name} skipped: {e}"),
                }
            }
        }
        if let (Some(a), Ok(b)) = (machine0, sys::CpuTimes::now()) {
            report.hop_machine_idle_percent = Some(b.since(&a).0);
        }
        report.hop.insert(
            "rate",
            rate.finish(format!(
                "one message every {} ms ({} counted per run)",
                sz.rate.period_ns / 1_000_000,
                sz.rate.messages
            )),
        );
        report.hop.insert(
            "burst",
            burst.finish(format!(
                "{} messages back to back every {} ms ({} counted per run)",
                sz.burst.burst,
                sz.burst.period_ns / 1_000_000,
                sz.burst.messages
            )),
        );
    }
    if parts.contains(&Part::Chain) {
        let configs = configs(args)?;
        let mut plan = ChainPlan {
            duration: Duration::from_secs_f64(sz.chain_seconds),
            warmup: sz.warmup,
            model: args
                .model
                .clone()
                .map_or(ModelChoice::Bundled, ModelChoice::File),
            bin_dir: args.bin_dir.clone(),
            log_dir: out.join("logs"),
            seed: 1,
        };
        report.model = match &plan.model {
            ModelChoice::Bundled => "bundled".into(),
            ModelChoice::File(p) => p.display().to_string(),
        };
        let mut runs: Vec<Vec<chain::ChainRun>> = vec![Vec::new(); configs.len()];
        for r in 0..sz.chain_runs {
            for (cfg, done) in configs.iter().zip(runs.iter_mut()) {
                eprintln!(
                    "exo-bench: chain {} run {}/{} ({:.0} s + {:.1} s warm-up)",
                    cfg.name,
                    r + 1,
                    sz.chain_runs,
                    sz.chain_seconds,
                    sz.warmup.as_secs_f64()
                );
                plan.log_dir = out.join("logs").join(format!("{}-{}", cfg.name, r + 1));
                let res = match chain::run(cfg, &plan, shutdown) {
                    Err(BenchError::Supervisor(SupervisorError::ExitedBeforeReady {
                        service,
                        log_tail,
                        ..
                    })) if service == "predict" && plan.model == ModelChoice::Bundled => {
                        let path = out.join("random-model.safetensors");
                        eprintln!(
                            "exo-bench: exo-predict has no usable bundled model:\n{}\nexo-bench: \
                             using a random model of the paper's shape instead ({}); its \
                             predictions are meaningless, so assist commands will be rare or \
                             absent. Pass --model FILE with a trained model to time the actuator \
                             too.",
                            log_tail.trim_end(),
                            path.display()
                        );
                        chain::write_random_model(&path)?;
                        plan.model = ModelChoice::File(path);
                        report.model = "random (exo-predict has no bundled model)".into();
                        chain::run(cfg, &plan, shutdown)
                    }
                    other => other,
                };
                let run =
                    res.with_context(|| format!("chain benchmark, configuration {}", cfg.name))?;
                done.push(run);
            }
        }
        for (cfg, done) in configs.iter().zip(&runs) {
            let bench_cpus = cfg
                .bench_cpus
                .iter()
                .map(|c| c.to_string())
                .collect::<Vec<_>>()
                .join(",");
            report.chain_order.push(cfg.name.clone());
            report.chain.insert(
                cfg.name.clone(),
                ChainResult::from_runs(cfg.tuning.describe(), bench_cpus, done),
            );
        }
    }
    Ok(())
}
