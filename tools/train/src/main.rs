//! `exo-train`: trains the plantar-force network on a dataset directory and writes the model
//! file(s) `exo-predict` loads. See `exo-train --help`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::{Parser, ValueEnum};
use exo_predict::gait::GaitConfig;
use exo_train::config::{TrainConfig, ValMode};
use exo_train::data::Split;
use exo_train::finetune::Init;
use exo_train::progress::Progress;
use exo_train::robust::Augment;
use exo_train::trials::Data;
use exo_train::{Outcome, subject_out, train_from_and_save};

#[derive(Debug, Clone, Copy, PartialEq, ValueEnum)]
enum ValKind {
    Blocks,
    Trials,
}

#[derive(Debug, Clone, Copy, PartialEq, ValueEnum)]
enum SplitKind {
    /// One model per subject: 8 trials train, 2 test (last patterned + first random).
    Paper,
    /// One model on all subjects, each split as in the paper.
    Pooled,
    /// One model tested on --test-subjects, trained on all others.
    Loso,
    /// One model trained on --train-trials, tested on --test-trials (`subject/trial` labels).
    Trials,
}

/// Trains the paper's LSTM + FC plantar-force network (candle, CPU) and writes a model file
/// with PyTorch tensor names and the exo metadata (normalisation, data fingerprint, test
/// metrics).
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// Dataset directory (<subject>/<trial>.csv at 100 Hz, optional dataset.toml).
    #[arg(long)]
    data: PathBuf,
    /// Output model file. With --split paper and several subjects, `{subject}` in the path is
    /// replaced by the subject id, or `.<subject>` is inserted before the extension.
    #[arg(long)]
    out: PathBuf,
    /// Input window, frames (0.2 s at 100 Hz).
    #[arg(long, default_value_t = 20)]
    n: usize,
    /// Prediction horizon, frames.
    #[arg(long, default_value_t = 20)]
    s: usize,
    /// LSTM hidden size.
    #[arg(long, default_value_t = 32)]
    hidden: usize,
    /// Hidden FC layer widths, comma separated (the paper: 16).
    #[arg(long, value_delimiter = ',', default_value = "16")]
    fc: Vec<usize>,
    #[arg(long, default_value_t = 40)]
    epochs: usize,
    #[arg(long, default_value_t = 128)]
    batch: usize,
    #[arg(long, default_value_t = 3e-3)]
    lr: f64,
    /// AdamW weight decay.
    #[arg(long, default_value_t = 0.01)]
    weight_decay: f64,
    /// Seed of the initialisation, the validation choice and the shuffling.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Frames between window starts (0.05 s in the paper).
    #[arg(long, default_value_t = 5)]
    stride: usize,
    /// Epochs without a better validation loss before stopping.
    #[arg(long, default_value_t = 5)]
    patience: usize,
    /// Share of training windows held out for validation.
    #[arg(long, default_value_t = 0.1)]
    val_fraction: f64,
    /// Validation from 2-s blocks of every training trial (`blocks`: all trials train) or from
    /// whole training trials (`trials`).
    #[arg(long, value_enum, default_value_t = ValKind::Blocks)]
    val_mode: ValKind,
    /// Do not rotate the IMUs into the segment frame (train on raw sensor axes).
    #[arg(long)]
    no_align: bool,
    /// Do not scale targets to a reference quiet-standing load.
    #[arg(long)]
    no_load_norm: bool,
    /// Extra loss weight at measured toe-offs (0: plain MSE).
    #[arg(long, default_value_t = 2.0)]
    toe_off_weight: f32,
    /// Width of the toe-off weighting, frames.
    #[arg(long, default_value_t = 5.0)]
    toe_off_sigma: f32,
    /// Augmentation: random rotation up to this many degrees per window and site.
    #[arg(long, default_value_t = 10.0)]
    aug_rot_deg: f32,
    /// Augmentation: probability of a 180° turn of a sensor about one of its axes.
    #[arg(long, default_value_t = 0.0)]
    aug_flip: f32,
    /// Augmentation: per-channel gain 1 ± this.
    #[arg(long, default_value_t = 0.05)]
    aug_gain: f32,
    /// Augmentation: IMU shifted against the force by up to this many frames.
    #[arg(long, default_value_t = 1)]
    aug_shift: usize,
    /// No augmentation at all (overrides the --aug-* flags).
    #[arg(long)]
    no_augment: bool,
    #[arg(long, value_enum, default_value_t = SplitKind::Pooled)]
    split: SplitKind,
    /// Test subjects of --split loso, comma separated.
    #[arg(long, value_delimiter = ',')]
    test_subjects: Vec<String>,
    /// Training trials of --split trials, `subject/trial`, comma separated.
    #[arg(long, value_delimiter = ',')]
    train_trials: Vec<String>,
    /// Test trials of --split trials, `subject/trial`, comma separated.
    #[arg(long, value_delimiter = ',')]
    test_trials: Vec<String>,
    /// Start from this model's weights, normalisation and reference load instead of a fresh
    /// network (per-wearer fine-tuning of a pooled model). n, s, --hidden and --fc are the
    /// model's; --no-align and --no-load-norm must match how it was trained. Its validation loss
    /// before the first epoch counts as epoch 0 (with --epochs 0: the model itself, evaluated
    /// on the test trials).
    #[arg(long)]
    init: Option<PathBuf>,
    /// Subjects to train with --split paper (default: all), comma separated.
    #[arg(long, value_delimiter = ',')]
    subject: Vec<String>,
    /// Gait settings (TOML, the fields of exo-predict's [gait] table) for the timing metrics.
    #[arg(long)]
    gait: Option<PathBuf>,
    /// Matmul threads. 1 keeps runs bit-for-bit reproducible and is as fast for this size.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Also write the test metrics of every model as JSON to this file.
    #[arg(long)]
    metrics_json: Option<PathBuf>,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    anyhow::ensure!(args.threads >= 1, "--threads must be at least 1");
    anyhow::ensure!(
        args.split != SplitKind::Loso || !args.test_subjects.is_empty(),
        "--split loso needs --test-subjects (e.g. --test-subjects s08,s09)"
    );
    anyhow::ensure!(
        args.split == SplitKind::Loso || args.test_subjects.is_empty(),
        "--test-subjects is for --split loso"
    );
    anyhow::ensure!(
        args.split == SplitKind::Paper || args.subject.is_empty(),
        "--subject is for --split paper"
    );
    anyhow::ensure!(
        args.split != SplitKind::Trials
            || !(args.train_trials.is_empty() || args.test_trials.is_empty()),
        "--split trials needs --train-trials and --test-trials (e.g. --train-trials s09/t01 --test-trials s09/t05,s09/t06)"
    );
    anyhow::ensure!(
        args.split == SplitKind::Trials
            || (args.train_trials.is_empty() && args.test_trials.is_empty()),
        "--train-trials and --test-trials are for --split trials"
    );
    // SAFETY: nothing else runs yet; candle reads this variable for its matmul thread count.
    unsafe { std::env::set_var("RAYON_NUM_THREADS", args.threads.to_string()) };
    exo_shared::logging::init();

    let gait = match &args.gait {
        None => GaitConfig::default(),
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml_gait(&text).with_context(|| format!("{}: invalid gait settings", p.display()))?
        }
    };
    let t0 = Instant::now();
    let ds = exo_shared::dataset::read_dataset(&args.data)
        .with_context(|| format!("reading the dataset {}", args.data.display()))?;
    let data = Data::from_dataset(&ds)?;
    tracing::info!(
        "dataset {}: {} subjects, {} trials, {} frames, inputs {:?}, outputs {:?} ({}), read in {:.1} s",
        args.data.display(),
        data.subjects.len(),
        data.trials.len(),
        data.trials.iter().map(|t| t.len).sum::<usize>(),
        data.sites,
        data.outputs,
        data.force_unit,
        t0.elapsed().as_secs_f64()
    );
    let mut cfg = TrainConfig {
        n: args.n,
        s: args.s,
        hidden: args.hidden,
        fc: args.fc.clone(),
        epochs: args.epochs,
        batch: args.batch,
        lr: args.lr,
        weight_decay: args.weight_decay,
        seed: args.seed,
        stride: args.stride,
        patience: args.patience,
        val_fraction: args.val_fraction,
        val_mode: match args.val_mode {
            ValKind::Blocks => ValMode::Blocks,
            ValKind::Trials => ValMode::Trials,
        },
        align: !args.no_align,
        load_norm: !args.no_load_norm,
        toe_off_weight: args.toe_off_weight,
        toe_off_sigma: args.toe_off_sigma,
        augment: if args.no_augment {
            Augment::none()
        } else {
            Augment {
                rot_deg: args.aug_rot_deg,
                flip: args.aug_flip,
                gain: args.aug_gain,
                shift: args.aug_shift,
            }
        },
    };
    let init = match &args.init {
        None => None,
        Some(p) => {
            let model = exo_predict::model::Model::load(p)?;
            let m = model.file_meta();
            cfg.n = m.n;
            cfg.s = m.s;
            cfg.hidden = model.lstm().hidden;
            cfg.fc = model.fc()[..model.fc().len() - 1]
                .iter()
                .map(|d| d.outputs)
                .collect();
            let init = Init::from_model(&model, &cfg, &data)
                .with_context(|| format!("--init {}", p.display()))?;
            tracing::info!(
                "starting from {} (id {:016x}): n = {}, s = {}, LSTM {} + FC {:?}",
                p.display(),
                init.model_id,
                cfg.n,
                cfg.s,
                cfg.hidden,
                cfg.fc
            );
            Some(init)
        }
    };
    let jobs: Vec<(Split, PathBuf)> = match args.split {
        SplitKind::Trials => vec![(
            Split::Trials {
                train: args.train_trials.clone(),
                test: args.test_trials.clone(),
            },
            args.out.clone(),
        )],
        SplitKind::Pooled => vec![(Split::Pooled, args.out.clone())],
        SplitKind::Loso => vec![(Split::Loso(args.test_subjects.clone()), args.out.clone())],
        SplitKind::Paper => {
            let subjects = if args.subject.is_empty() {
                data.subjects.clone()
            } else {
                args.subject.clone()
            };
            let several = subjects.len() > 1;
            subjects
                .iter()
                .map(|s| (Split::Paper(s.clone()), subject_out(&args.out, s, several)))
                .collect()
        }
    };
    let mut outcomes: Vec<Outcome> = Vec::new();
    for (split, out) in &jobs {
        let progress = Progress::epochs(&split.to_string(), cfg.epochs);
        let o = train_from_and_save(&data, split, &cfg, init.as_ref(), &gait, out, |e, best| {
            progress.epoch(e, best)
        })
        .with_context(|| format!("training split {split}"))?;
        progress.finish();
        for n in &o.notes {
            tracing::warn!("{n}");
        }
        let m = &o.metrics;
        tracing::info!(
            "[{split}] wrote {} (id {:016x}): best epoch {}/{} in {:.0} s; test MAE {:.1} N, RMSE {:.1} N over {} frames; swing onset |dt| {:.0} ms walking ({} matched, {} missed, {} spurious), {:.0} ms at start ({} matched, {} missed)",
            o.out.display(),
            o.model_id,
            o.best_epoch,
            o.epochs_run,
            o.train_secs,
            m.mae_n,
            m.rmse_n,
            m.frames,
            m.swing_onset_walking.mean_abs_ms,
            m.swing_onset_walking.matched,
            m.swing_onset_walking.missed,
            m.swing_onset_walking.spurious,
            m.swing_onset_start.mean_abs_ms,
            m.swing_onset_start.matched,
            m.swing_onset_start.missed,
        );
        let cells: Vec<String> = m
            .mae_per_cell_n
            .iter()
            .map(|(k, v)| format!("{k} {v:.1}"))
            .collect();
        tracing::info!("[{split}] MAE per cell (N): {}", cells.join(", "));
        outcomes.push(o);
    }
    if outcomes.len() > 1 {
        let mean = outcomes.iter().map(|o| o.metrics.mae_n).sum::<f64>() / outcomes.len() as f64;
        tracing::info!("mean test MAE over {} models: {mean:.1} N", outcomes.len());
    }
    if let Some(p) = &args.metrics_json {
        let all: Vec<serde_json::Value> = outcomes
            .iter()
            .map(|o| {
                serde_json::json!({
                    "split": o.split.to_string(),
                    "model": o.out.display().to_string(),
                    "model_id": format!("{:016x}", o.model_id),
                    "train_secs": o.train_secs,
                    "epochs_run": o.epochs_run,
                    "best_epoch": o.best_epoch,
                    "train_windows": o.train_windows,
                    "val_windows": o.val_windows,
                    "metrics": o.metrics.to_json(),
                })
            })
            .collect();
        std::fs::write(p, serde_json::to_string_pretty(&all)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    tracing::info!("done in {:.0} s", t0.elapsed().as_secs_f64());
    Ok(())
}

/// Gait settings from TOML: either the fields at the top level or under a `[gait]` table.
fn toml_gait(text: &str) -> anyhow::Result<GaitConfig> {
    let v: toml::Value = toml::from_str(text)?;
    let table = match v.get("gait") {
        Some(g) => g.clone(),
        None => v,
    };
    Ok(table.try_into()?)
}
