//! `exo-train`: trains the paper's plantar-force network (LSTM + fully connected) with candle on
//! the CPU and writes the model file `exo-predict` loads.
//!
//! * [`trials`]: the trials of a dataset as flat arrays with one channel layout (the layer the
//!   others build on);
//! * [`config`]: the hyper-parameters;
//! * [`data`]: dataset → windows (n frames every `stride`, target `s` frames after the last),
//!   the paper / pooled / leave-subjects-out splits, normalisation fitted on the training part,
//!   the training-data fingerprint;
//! * [`net`]: the candle network with PyTorch's variable names;
//! * [`train`]: AdamW on MSE of normalised targets, seeded shuffling and initialisation, early
//!   stopping on validation trials;
//! * [`progress`]: the epoch and job bars (`indicatif`), plain lines off a terminal;
//! * [`eval`]: test metrics computed with the deployed `Predictor` and `GaitTracker` (MAE in N
//!   overall, per cell and per subject; swing-onset and heel-strike timing versus measured).

pub mod config;
pub mod data;
pub mod eval;
pub mod finetune;
pub mod net;
pub mod progress;
pub mod robust;
pub mod train;
pub mod trials;

use std::path::{Path, PathBuf};

use anyhow::Context;
use exo_predict::align;
use exo_predict::gait::GaitConfig;
use exo_predict::model::{
    AlignMeta, FORMAT_VERSION, InputNorm, LoadMeta, Model, ModelMeta, OutputScale, fingerprint_hex,
};

use crate::config::{TrainConfig, ValMode};
use crate::data::{Prepared, Split};
use crate::eval::Metrics;
use crate::train::Epoch;
use crate::trials::Data;

/// The result of one training run.
pub struct Outcome {
    pub split: Split,
    pub out: PathBuf,
    pub model_id: u64,
    pub metrics: Metrics,
    pub train_windows: usize,
    pub val_windows: usize,
    pub epochs_run: usize,
    pub best_epoch: usize,
    pub best_val_mse: f64,
    pub train_secs: f64,
    pub notes: Vec<String>,
}

/// Trains one model for `split`, evaluates it on the split's test trials and writes it to `out`.
pub fn train_and_save(
    data: &Data,
    split: &Split,
    cfg: &TrainConfig,
    gait: &GaitConfig,
    out: &Path,
    on_epoch: impl FnMut(&Epoch, bool),
) -> anyhow::Result<Outcome> {
    train_from_and_save(data, split, cfg, None, gait, out, on_epoch)
}

/// [`train_and_save`] starting from `init`'s weights and scaling when given (a fine-tuning,
/// [`finetune`]).
pub fn train_from_and_save(
    data: &Data,
    split: &Split,
    cfg: &TrainConfig,
    init: Option<&finetune::Init>,
    gait: &GaitConfig,
    out: &Path,
    on_epoch: impl FnMut(&Epoch, bool),
) -> anyhow::Result<Outcome> {
    anyhow::ensure!(cfg.n >= 1, "--n must be at least 1");
    anyhow::ensure!(cfg.stride >= 1, "--stride must be at least 1");
    anyhow::ensure!(cfg.batch >= 1, "--batch must be at least 1");
    anyhow::ensure!(cfg.hidden >= 1, "--hidden must be at least 1");
    anyhow::ensure!(
        cfg.fc.iter().all(|&w| w >= 1),
        "--fc widths must be at least 1"
    );
    anyhow::ensure!(cfg.lr > 0.0 && cfg.lr.is_finite(), "--lr must be > 0");
    anyhow::ensure!(
        (0.0..0.9).contains(&cfg.val_fraction),
        "--val-fraction must be in [0, 0.9)"
    );
    let unit = trials::unit_to_newton(&data.force_unit);
    anyhow::ensure!(
        unit.is_some(),
        "dataset.toml force_unit {:?}: expected N, kgf or lbf",
        data.force_unit
    );
    let windows_of =
        |i: usize| data::window_ends(data.trials[i].len, cfg.n, cfg.s, cfg.stride).count();
    // with validation blocks inside every training trial, no trial is taken away for it
    let trial_val = match cfg.val_mode {
        ValMode::Trials => cfg.val_fraction,
        ValMode::Blocks => 0.0,
    };
    let (mut parts, mut notes) = data::split(data, split, windows_of, trial_val, cfg.seed)?;
    if cfg.val_mode == ValMode::Blocks && parts.val_tail_of_train {
        parts.val_tail_of_train = false;
        notes.retain(|n| !n.starts_with("a single training trial"));
    }
    let prep = Prepared::new(data, &parts, cfg, init);
    notes.extend(prep.notes.iter().cloned());
    tracing::info!(
        "split {split}: {} training windows from {} trials, {} validation windows from {} trials, test trials {}",
        prep.train.len(),
        parts.train.len(),
        prep.val.len(),
        if parts.val_tail_of_train {
            1
        } else {
            parts.val.len()
        },
        parts
            .test
            .iter()
            .map(|&i| data.trials[i].label())
            .collect::<Vec<_>>()
            .join(", ")
    );
    anyhow::ensure!(!prep.train.is_empty(), "split {split}: no training windows");
    let trained = train::train(&prep, cfg, init, on_epoch)?;
    let (lstm, fc) = trained.net.export()?;
    let seen: Vec<usize> = parts.train.iter().chain(&parts.val).copied().collect();
    let labels = |v: &[usize]| {
        v.iter()
            .map(|&i| data.trials[i].label())
            .collect::<Vec<_>>()
    };
    let training = serde_json::json!({
        "tool": concat!("exo-train ", env!("CARGO_PKG_VERSION")),
        "config": cfg,
        "split": split.to_string(),
        "train_trials": labels(&parts.train),
        "val_trials": if cfg.val_mode == ValMode::Blocks { vec![format!("2-s blocks of every training trial ({} % of the frames)", cfg.val_fraction * 100.0)] } else if parts.val_tail_of_train { vec!["last 10 % of the training windows".to_string()] } else { labels(&parts.val) },
        "test_trials": labels(&parts.test),
        "train_windows": prep.train.len(),
        "val_windows": prep.val.len(),
        "epochs_run": trained.history.len(),
        "best_epoch": trained.best_epoch,
        "best_val_mse": trained.best_val_mse,
        "stopped_early": trained.stopped_early,
        "loss": if cfg.toe_off_weight > 0.0 { "MSE of normalised targets, weighted around measured toe-offs" } else { "MSE of normalised targets" },
        "optimizer": "AdamW",
        "history": trained.history.iter().map(|e| serde_json::json!([e.epoch, e.train_mse, e.val_mse])).collect::<Vec<_>>(),
        "notes": &notes,
        "init": init.map(|i| format!("{:016x}", i.model_id)),
    });
    let meta = ModelMeta {
        format: FORMAT_VERSION,
        n: cfg.n,
        s: cfg.s,
        frame_rate_hz: exo_shared::dataset::FRAME_RATE_HZ,
        inputs: data.inputs.clone(),
        outputs: data.outputs.clone(),
        input_norm: InputNorm {
            mean: prep.in_mean.clone(),
            std: prep.in_std.clone(),
        },
        output_scale: OutputScale::MeanStd {
            mean: prep.out_mean.clone(),
            std: prep.out_std.clone(),
        },
        force_unit: data.force_unit.clone(),
        data_fingerprint: fingerprint_hex(data::fingerprint(data, &seen)),
        training,
        metrics: serde_json::json!({}),
        align: if cfg.align {
            let rots: Vec<Vec<align::Rotation>> = parts
                .train
                .iter()
                .map(|&i| prep.rotations[i].clone())
                .collect();
            let per_site = (0..data.sites.len())
                .map(|k| {
                    let v: Vec<align::Rotation> = rots.iter().map(|r| r[k]).collect();
                    align::mean_rotation(&v).unwrap_or(align::IDENTITY)
                })
                .collect();
            let swing_known = (0..data.sites.len())
                .map(|k| parts.train.iter().all(|&i| prep.swing_known[i][k]))
                .collect();
            Some(AlignMeta {
                rotations: per_site,
                source: format!("mean of the {} training trials' calibrations", rots.len()),
                swing_known: Some(swing_known),
            })
        } else {
            None
        },
        load: prep.reference_load.map(|r| LoadMeta {
            reference_n: r,
            wearer_n: r,
            source: "the training trials' mean quiet-standing load".into(),
        }),
    };
    let model = Model::new(meta.clone(), lstm.clone(), fc.clone())
        .context("the trained model is not valid")?;
    let metrics = eval::evaluate(&model, data, &parts.test, gait)?;
    let meta = ModelMeta {
        metrics: metrics.to_json(),
        ..meta
    };
    let model = Model::new(meta, lstm, fc).context("the trained model is not valid")?;
    let model_id = model.save(out)?;
    Ok(Outcome {
        split: split.clone(),
        out: out.to_path_buf(),
        model_id,
        metrics,
        train_windows: prep.train.len(),
        val_windows: prep.val.len(),
        epochs_run: trained.history.len(),
        best_epoch: trained.best_epoch,
        best_val_mse: trained.best_val_mse,
        train_secs: trained.secs,
        notes,
    })
}

/// The output path of a per-subject model: `{subject}` in `out` is replaced; otherwise, with
/// several subjects, `.<subject>` goes before the extension.
pub fn subject_out(out: &Path, subject: &str, several: bool) -> PathBuf {
    let s = out.to_string_lossy();
    if s.contains("{subject}") {
        return PathBuf::from(s.replace("{subject}", subject));
    }
    if !several {
        return out.to_path_buf();
    }
    let stem = out
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let name = match out.extension() {
        Some(e) => format!("{stem}.{subject}.{}", e.to_string_lossy()),
        None => format!("{stem}.{subject}"),
    };
    out.with_file_name(name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn subject_paths() {
        let p = Path::new("/m/model.safetensors");
        assert_eq!(
            subject_out(p, "s01", true),
            Path::new("/m/model.s01.safetensors")
        );
        assert_eq!(subject_out(p, "s01", false), p);
        assert_eq!(
            subject_out(Path::new("/m/{subject}/m.safetensors"), "s02", true),
            Path::new("/m/s02/m.safetensors")
        );
    }
}
