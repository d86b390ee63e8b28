//! `exo-eval`: reproduces the paper's experiment 1 on a dataset directory and writes
//! `metrics.json`, `results.md`, a per-frame CSV and SVG figures; `exo-eval kfold`
//! cross-validates over trials or subjects; `exo-eval predict` writes the live predictor's
//! per-frame predictions of every trial as CSV. See `exo-eval --help`.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand, ValueEnum};
use exo_eval::experiment::{self, Options};
use exo_eval::kfold::{self, KfoldOptions, Over};
use exo_eval::metrics;
use exo_eval::predictions::{self, PredictOptions};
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
///
/// Subcommands: `kfold` (cross-validation over trials or subjects, per-fold table) and
/// `predict` (the live predictor over every trial, per-frame CSV).
#[derive(Debug, Parser)]
#[command(version, args_conflicts_with_subcommands = true)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    paper: Args,
}

#[derive(Debug, Subcommand)]
enum Command {
    Kfold(KfoldArgs),
    Predict(PredictArgs),
}

/// What the folds are made of.
#[derive(Debug, Clone, Copy, ValueEnum)]
enum OverArg {
    /// Within each subject, k folds of its trials (per-subject models).
    Trials,
    /// k folds of subjects (each fold's model never saw its test subjects).
    Subjects,
    /// The paper's split: per subject 8 trials train, 2 test.
    Paper,
}

/// K-fold cross-validation, every trial tested once: over trials within each subject, or over
/// subjects; the paper's 8/2 split as one more mode. Writes kfold-<over>.json and
/// kfold-<over>.md (the per-fold table: MAE over all and over walking frames, toe-off and
/// heel-strike timing first step vs later steps, missed and spurious events). Models are
/// trained with exo-train's defaults and each test trial runs through the live predictor after
/// its own session calibration.
#[derive(Debug, clap::Args)]
struct KfoldArgs {
    /// Dataset directory.
    #[arg(long)]
    data: PathBuf,
    /// Output directory (created).
    #[arg(long, default_value = "docs/results")]
    out: PathBuf,
    /// What the folds are made of.
    #[arg(long, value_enum, default_value = "trials")]
    over: OverArg,
    /// k (capped at the number of trials of a subject, or of subjects).
    #[arg(long, default_value_t = 5)]
    folds: usize,
    /// Maximum epochs of every training (default: exo-train's; --quick: 15).
    #[arg(long)]
    epochs: Option<usize>,
    /// Frames between training windows (default: exo-train's 5).
    #[arg(long)]
    stride: Option<usize>,
    /// Hidden units of the LSTM (default: the paper's 32).
    #[arg(long)]
    hidden: Option<usize>,
    /// At most 15 epochs, patience 3.
    #[arg(long)]
    quick: bool,
    /// Seed of every training.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Trainings run at once (each on one thread). Default: the number of CPUs, at most 4.
    #[arg(long)]
    jobs: Option<usize>,
    /// Gait settings (TOML, the fields of exo-predict's [gait] table) for the timing.
    #[arg(long)]
    gait: Option<PathBuf>,
    /// Keep the trained models in this directory (default: a temporary one, removed).
    #[arg(long)]
    keep_models: Option<PathBuf>,
}

/// Runs the live streaming predictor (exo-predict's PredictionStep, after each trial's session
/// calibration) over every trial of a dataset and writes predictions.csv (one row per frame a
/// prediction is FOR: subject, trial, frame, t, input_frame = frame - s, <cell>_measured,
/// <cell>_predicted, phase and swing-onset / heel-strike events per foot from the predicted
/// force, the same from the measured force) and predictions.json (columns, model, trials).
#[derive(Debug, clap::Args)]
struct PredictArgs {
    /// Dataset directory.
    #[arg(long)]
    data: PathBuf,
    /// Model file.
    #[arg(long)]
    model: PathBuf,
    /// Output directory (created).
    #[arg(long)]
    out: PathBuf,
    /// Gait settings (TOML, the fields of exo-predict's [gait] table).
    #[arg(long)]
    gait: Option<PathBuf>,
    /// Mounting check settings (TOML, the fields of `exo-predict --mounting`) for the
    /// `mounting` column. Default: exo-predict's.
    #[arg(long, value_name = "FILE")]
    mounting: Option<PathBuf>,
    /// Trials run at once. Default: the number of CPUs, at most 4.
    #[arg(long)]
    jobs: Option<usize>,
}

#[derive(Debug, clap::Args)]
struct Args {
    /// Dataset directory (<subject>/<trial>.csv at 100 Hz, dataset.toml with body_mass_kg).
    /// Required without a subcommand.
    #[arg(long)]
    data: Option<PathBuf>,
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

/// Mounting check settings from TOML (the fields of `exo-predict --mounting`), checked.
fn read_mounting(path: &PathBuf) -> anyhow::Result<exo_predict::mounting::MountingConfig> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let cfg: exo_predict::mounting::MountingConfig = toml::from_str(&text)
        .with_context(|| format!("{}: invalid mounting check settings", path.display()))?;
    cfg.validate()
        .with_context(|| format!("{}", path.display()))?;
    Ok(cfg)
}

fn default_jobs() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .min(4)
}

fn command_line() -> String {
    std::iter::once("exo-eval".to_string())
        .chain(std::env::args().skip(1))
        .collect::<Vec<_>>()
        .join(" ")
}

fn kfold_main(a: KfoldArgs) -> anyhow::Result<()> {
    let gait = match &a.gait {
        Some(p) => read_gait(p)?,
        None => GaitConfig::default(),
    };
    let mut train = exo_train::config::TrainConfig {
        seed: a.seed,
        ..Default::default()
    };
    if a.quick {
        train.epochs = metrics::QUICK_SUBJECT_EPOCHS;
        train.patience = metrics::QUICK_PATIENCE;
    }
    if let Some(e) = a.epochs {
        train.epochs = e;
    }
    if let Some(s) = a.stride {
        train.stride = s;
    }
    if let Some(h) = a.hidden {
        anyhow::ensure!(h >= 1, "--hidden: expected at least 1");
        train.hidden = h;
    }
    let opts = KfoldOptions {
        data: a.data.clone(),
        out: a.out.clone(),
        over: match a.over {
            OverArg::Trials => Over::Trials,
            OverArg::Subjects => Over::Subjects,
            OverArg::Paper => Over::Paper,
        },
        folds: a.folds,
        train,
        gait,
        jobs: a.jobs.unwrap_or_else(default_jobs),
        keep_models: a.keep_models.clone(),
        command: command_line(),
    };
    let r = kfold::run(&opts).with_context(|| {
        format!(
            "k-fold over {} of {} into {}",
            opts.over.name(),
            a.data.display(),
            a.out.display()
        )
    })?;
    let ms = |v: Option<f64>| {
        v.map(|v| format!("{:.0} ms", v * 1000.0))
            .unwrap_or_else(|| "–".into())
    };
    let o = &r.all;
    let missed = o.toe_off_first.missed + o.toe_off_later.missed;
    let events = o.toe_off_first.events + o.toe_off_later.events;
    println!(
        "{} folds over {}: MAE {:.1} N (walking {}) over {} frames; toe-off first / later {} / {}, missed {missed}/{events}, spurious {}; heel strike first / later {} / {}; results in {}",
        r.folds.len(),
        opts.over.name(),
        o.mae_n,
        o.mae_walking_n
            .map(|v| format!("{v:.1} N"))
            .unwrap_or_else(|| "–".into()),
        o.frames,
        ms(o.toe_off_first.mean_abs_s),
        ms(o.toe_off_later.mean_abs_s),
        o.toe_off_spurious,
        ms(o.heel_strike_first.mean_abs_s),
        ms(o.heel_strike_later.mean_abs_s),
        a.out
            .join(format!("kfold-{}.md", opts.over.name()))
            .display()
    );
    Ok(())
}

fn predict_main(a: PredictArgs) -> anyhow::Result<()> {
    let gait = match &a.gait {
        Some(p) => read_gait(p)?,
        None => GaitConfig::default(),
    };
    let opts = PredictOptions {
        data: a.data.clone(),
        model: a.model.clone(),
        out: a.out.clone(),
        gait,
        mounting: match &a.mounting {
            None => Default::default(),
            Some(p) => read_mounting(p)?,
        },
        jobs: a.jobs.unwrap_or_else(default_jobs),
    };
    let r = predictions::run(&opts).with_context(|| {
        format!(
            "predicting {} with {} into {}",
            a.data.display(),
            a.model.display(),
            a.out.display()
        )
    })?;
    for n in &r.notes {
        eprintln!("note: {n}");
    }
    println!(
        "{} rows from {} trials (n = {}, s = {}) in {}",
        r.rows,
        r.trials.len(),
        r.n,
        r.s,
        a.out.join(predictions::CSV_FILE).display()
    );
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    // SAFETY: no other thread runs yet; candle reads this for its matmul thread count. One
    // thread per training keeps runs reproducible; --jobs trains several at once instead.
    unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    exo_shared::logging::init();
    match cli.command {
        Some(Command::Kfold(a)) => return kfold_main(a),
        Some(Command::Predict(a)) => return predict_main(a),
        None => {}
    }
    let args = cli.paper;
    let Some(data) = args.data.clone() else {
        anyhow::bail!("--data DIR is required (or a subcommand: kfold, predict; see --help)");
    };
    let jobs = args.jobs.unwrap_or_else(default_jobs);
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
        command: command_line(),
        ..Options::new(&data, &args.out)
    };
    let report = experiment::run(&opts)
        .with_context(|| format!("evaluating {} into {}", data.display(), args.out.display()))?;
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
        let pts = |v: &[metrics::SweepPoint], n: bool| {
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
