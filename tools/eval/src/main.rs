//! `exo-eval`: reproduces the paper's experiment 1 on a dataset directory and writes
//! `metrics.json`, `results.md`, a per-frame CSV and SVG figures. See `exo-eval --help`.

use std::path::PathBuf;

use anyhow::Context;
use clap::Parser;
use exo_eval::experiment::{self, Options};
use exo_predict::gait::GaitConfig;

/// Reproduces the paper's experiment 1: (a) error against n at s = 20 and (b) against s at
/// n = 20 (`--sweep`), (c) error per subject and overall in N and % of body weight, (d) assist
/// timing predicted vs measured, walking and start of walking apart, (e) the Fig. 7 trace.
/// With an `assist_switch` column, also experiment 2: predicted and measured onsets against
/// the switch presses (n, mean, sd, quartiles; Fig. 12 box plots in switch_timing_*.svg) and
/// the force error in the 0.1 s assist windows after each predicted onset and each press.
///
/// Without --model, one model per subject is trained (8 trials train, 2 test). With --model,
/// that model replaces them, evaluated on every subject's 2 test trials; with --model and no
/// --sweep nothing is trained.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// Dataset directory (<subject>/<trial>.csv at 100 Hz, dataset.toml with body_mass_kg).
    #[arg(long)]
    data: PathBuf,
    /// Output directory (created).
    #[arg(long, default_value = "docs/results")]
    out: PathBuf,
    /// Evaluate this model file instead of training per-subject models.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Train the n- and s-curves (one pooled model per point).
    #[arg(long)]
    sweep: bool,
    /// Fewer subjects and epochs (sweep: first 3 subjects, windows every 10 frames, 10 epochs;
    /// per-subject models: 15 epochs; patience 3), for a run of a few minutes on 2 cores.
    #[arg(long)]
    quick: bool,
    /// The n of the n-curve (s = 20).
    #[arg(long, value_delimiter = ',', default_value = "1,5,10,20,50,100")]
    n_values: Vec<usize>,
    /// The s of the s-curve (n = 20).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "1,10,20,50,100,150,200,500"
    )]
    s_values: Vec<usize>,
    /// Maximum epochs of every training (overrides the default and --quick).
    #[arg(long)]
    epochs: Option<usize>,
    /// Frames between training windows (overrides the default 5 and --quick).
    #[arg(long)]
    stride: Option<usize>,
    /// Sweep on the first this many subjects (default: all; --quick: 3).
    #[arg(long)]
    sweep_subjects: Option<usize>,
    /// Seed of every training.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Trainings run at once (each on one thread). Default: the number of CPUs, at most 4.
    #[arg(long)]
    jobs: Option<usize>,
    /// Gait settings (TOML, the fields of exo-predict's [gait] table) for the timing.
    #[arg(long)]
    gait: Option<PathBuf>,
    /// Test trial of the trace figure, `subject/trial` (default: the first subject's patterned
    /// test trial).
    #[arg(long)]
    trace_trial: Option<String>,
    /// Start of the trace figure, s (default: 1 s before the first start of walking).
    #[arg(long)]
    trace_from: Option<f64>,
    /// Length of the trace figure, s.
    #[arg(long, default_value_t = 10.0)]
    trace_seconds: f64,
    /// Keep the trained models in this directory (default: a temporary one, removed).
    #[arg(long)]
    keep_models: Option<PathBuf>,
}

/// Gait settings from TOML: the fields at the top level or under a `[gait]` table.
fn read_gait(path: &PathBuf) -> anyhow::Result<GaitConfig> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let v: toml::Value =
        toml::from_str(&text).with_context(|| format!("{}: invalid TOML", path.display()))?;
    let table = v.get("gait").cloned().unwrap_or(v);
    table
        .try_into()
        .with_context(|| format!("{}: invalid gait settings", path.display()))
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    // SAFETY: no other thread runs yet; candle reads this for its matmul thread count. One
    // thread per training keeps runs reproducible; --jobs trains several at once instead.
    unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    exo_shared::logging::init();
    let jobs = args.jobs.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
            .min(4)
    });
    let gait = match &args.gait {
        Some(p) => read_gait(p)?,
        None => GaitConfig::default(),
    };
    let opts = Options {
        model: args.model.clone(),
        sweep: args.sweep,
        quick: args.quick,
        n_values: args.n_values.clone(),
        s_values: args.s_values.clone(),
        epochs: args.epochs,
        stride: args.stride,
        sweep_subjects: args.sweep_subjects,
        seed: args.seed,
        jobs,
        gait,
        trace_trial: args.trace_trial.clone(),
        trace_from_s: args.trace_from,
        trace_seconds: args.trace_seconds,
        keep_models: args.keep_models.clone(),
        command: std::iter::once("exo-eval".to_string())
            .chain(std::env::args().skip(1))
            .collect::<Vec<_>>()
            .join(" "),
        ..Options::new(&args.data, &args.out)
    };
    let report = experiment::run(&opts).with_context(|| {
        format!(
            "evaluating {} into {}",
            args.data.display(),
            args.out.display()
        )
    })?;
    let o = &report.evaluation.overall;
    let s = |v: Option<f64>| v.map(|v| format!("{v:.3} s")).unwrap_or_else(|| "–".into());
    println!(
        "MAE {:.1} N ({}) over {} test frames; assist timing |dt| {} walking ({} onsets), {} at the start ({} onsets); results in {}",
        o.mae_n,
        o.mae_pct_bw
            .map(|v| format!("{v:.2} % BW"))
            .unwrap_or_else(|| "no body mass".into()),
        o.frames,
        s(o.walking.mean_abs_s),
        o.walking.matched,
        s(o.start.mean_abs_s),
        o.start.matched,
        args.out.join("results.md").display()
    );
    if let Some(sw) = &report.sweep {
        let pts = |v: &[experiment::SweepPoint], n: bool| {
            v.iter()
                .map(|p| {
                    format!(
                        "{}={}: {}",
                        if n { "n" } else { "s" },
                        if n { p.n } else { p.s },
                        p.mae_pct_bw
                            .map(|x| format!("{x:.2}%"))
                            .unwrap_or_else(|| format!("{:.1} N", p.mae_n))
                    )
                })
                .collect::<Vec<_>>()
                .join(", ")
        };
        println!("n-curve (s = 20): {}", pts(&sw.n_curve, true));
        println!("s-curve (n = 20): {}", pts(&sw.s_curve, false));
    }
    Ok(())
}
