//! Training on from a trained model (`exo-train --init MODEL`): per-wearer fine-tuning of a
//! pooled model with a few minutes of the new wearer's walking.
//!
//! The new training starts from the model's weights and keeps what those weights were trained
//! for: its input normalisation, its output scaling and its reference quiet-standing load (the
//! wearer's own trials are still scaled to it by their own quiet-standing load, and calibrated
//! into the segment frame trial by trial, as in any training). Early stopping counts the start:
//! the model's validation loss before the first epoch is epoch 0, so a fine-tuning that never
//! improves on the wearer's validation blocks returns the model it started from.

use anyhow::{Context, ensure};
use exo_predict::model::{Dense, LstmWeights, Model, OutputScale};

use crate::config::TrainConfig;
use crate::trials::Data;

/// Where a training starts from.
#[derive(Debug, Clone)]
pub struct Init {
    pub lstm: LstmWeights,
    pub fc: Vec<Dense>,
    pub in_mean: Vec<f32>,
    pub in_std: Vec<f32>,
    pub out_mean: Vec<f32>,
    pub out_std: Vec<f32>,
    pub reference_load: Option<f32>,
    /// The model's id (FNV-1a of its file), for the new model's training record.
    pub model_id: u64,
}

impl Init {
    /// Takes `model`'s weights and scaling for a training of `cfg` on `data`; refuses a model
    /// whose shape, channels or measures differ from what `cfg` and `data` train.
    pub fn from_model(model: &Model, cfg: &TrainConfig, data: &Data) -> anyhow::Result<Init> {
        let meta = model.file_meta();
        let lstm = model.file_lstm().clone();
        ensure!(
            meta.inputs == data.inputs,
            "the model's inputs {:?} are not the dataset's {:?}",
            meta.inputs,
            data.inputs
        );
        ensure!(
            meta.outputs == data.outputs,
            "the model's outputs {:?} are not the dataset's {:?}",
            meta.outputs,
            data.outputs
        );
        ensure!(
            meta.n == cfg.n && meta.s == cfg.s,
            "the model has n = {}, s = {}; this training n = {}, s = {}",
            meta.n,
            meta.s,
            cfg.n,
            cfg.s
        );
        let fc_widths: Vec<usize> = model.fc()[..model.fc().len() - 1]
            .iter()
            .map(|d| d.outputs)
            .collect();
        ensure!(
            lstm.hidden == cfg.hidden && fc_widths == cfg.fc,
            "the model is LSTM {} + FC {:?}; this training LSTM {} + FC {:?}",
            lstm.hidden,
            fc_widths,
            cfg.hidden,
            cfg.fc
        );
        ensure!(
            meta.align.is_some() == cfg.align,
            "the model was trained {} IMU alignment; train {} (--no-align)",
            if meta.align.is_some() {
                "with"
            } else {
                "without"
            },
            if meta.align.is_some() {
                "with it"
            } else {
                "without it"
            }
        );
        ensure!(
            meta.load.is_some() == cfg.load_norm,
            "the model was trained {} load-relative targets; train {} (--no-load-norm)",
            if meta.load.is_some() {
                "with"
            } else {
                "without"
            },
            if meta.load.is_some() {
                "with them"
            } else {
                "without them"
            }
        );
        ensure!(
            meta.force_unit == data.force_unit,
            "the model's force unit is {:?}, the dataset's {:?}",
            meta.force_unit,
            data.force_unit
        );
        let (out_mean, out_std) = match &meta.output_scale {
            OutputScale::MeanStd { mean, std } => (mean.clone(), std.clone()),
            OutputScale::Scale { scale } => (vec![0.0; scale.len()], scale.clone()),
        };
        Ok(Init {
            lstm,
            fc: model.fc().to_vec(),
            in_mean: meta.input_norm.mean.clone(),
            in_std: meta.input_norm.std.clone(),
            out_mean,
            out_std,
            reference_load: meta.load.as_ref().map(|l| l.reference_n),
            model_id: model.model_id(),
        })
    }

    /// Loads `path` and takes it as [`Init::from_model`] does.
    pub fn load(path: &std::path::Path, cfg: &TrainConfig, data: &Data) -> anyhow::Result<Init> {
        let model = Model::load(path)?;
        Init::from_model(&model, cfg, data).with_context(|| format!("--init {}", path.display()))
    }
}
