//! What an evaluation produced, as `metrics.json` holds it and `results.md` shows it: the
//! settings used, the sweep's curves, the models, the dataset. Filled by [`crate::experiment`],
//! written by [`crate::report`].

use std::collections::BTreeMap;

use exo_predict::gait::GaitConfig;
use exo_train::config::TrainConfig;
use serde::Serialize;

use crate::paper;
use crate::summary::Evaluation;

/// `--quick`: the sweep uses the first this many subjects...
pub const QUICK_SWEEP_SUBJECTS: usize = 3;
/// ... windows every 10 frames, at most 10 epochs, patience 3.
pub const QUICK_SWEEP_STRIDE: usize = 10;
pub const QUICK_SWEEP_EPOCHS: usize = 10;
/// `--quick`: per-subject models: all subjects, windows every 5 frames, at most 15 epochs.
pub const QUICK_SUBJECT_EPOCHS: usize = 15;
pub const QUICK_PATIENCE: usize = 3;

/// The settings actually used (in `metrics.json` and `results.md`).
#[derive(Debug, Clone, Serialize)]
pub struct Settings {
    pub quick: bool,
    pub jobs: usize,
    pub seed: u64,
    pub sweep: Option<SweepSettings>,
    /// Training of the per-subject models (None with `--model`).
    pub per_subject: Option<TrainConfig>,
    pub model: Option<String>,
    pub gait: GaitConfig,
    /// Start of walking: a pause of at least this long with both feet loaded, s.
    pub start_pause_s: f64,
    /// Onsets further apart than this are not matched, s.
    pub match_window_s: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct SweepSettings {
    pub subjects: Vec<String>,
    pub split: String,
    pub n_values: Vec<usize>,
    pub s_values: Vec<usize>,
    /// n and s are replaced per point.
    pub train: TrainConfig,
}

/// One trained point of a curve (errors on the pooled test trials of the sweep subjects).
#[derive(Debug, Clone, Serialize)]
pub struct SweepPoint {
    pub n: usize,
    pub s: usize,
    pub mae_n: f64,
    pub rmse_n: f64,
    pub mae_pct_bw: Option<f64>,
    /// Mean |predicted − measured| swing onset over all onsets (exo-train's matching), ms.
    pub onset_abs_ms: Option<f64>,
    pub onsets_matched: usize,
    pub onsets_missed: usize,
    pub test_frames: usize,
    pub train_windows: usize,
    pub epochs_run: usize,
    pub best_epoch: usize,
    pub train_secs: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct SweepResult {
    pub n_curve: Vec<SweepPoint>,
    pub s_curve: Vec<SweepPoint>,
}

/// A model used for (c)-(e).
#[derive(Debug, Clone, Serialize)]
pub struct ModelInfo {
    /// Subject id, or the model file.
    pub label: String,
    pub model_id: String,
    pub n: usize,
    pub s: usize,
    pub test_trials: Vec<String>,
    pub epochs_run: Option<usize>,
    pub best_epoch: Option<usize>,
    pub train_windows: Option<usize>,
    pub train_secs: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct DatasetInfo {
    pub path: String,
    pub description: String,
    pub subjects: Vec<String>,
    pub trials: usize,
    pub frames: usize,
    pub force_unit: String,
    pub cells: Vec<String>,
    pub switch_column: bool,
    pub body_mass_kg: BTreeMap<String, Option<f64>>,
}

/// The trace figure's trial and time span.
#[derive(Debug, Clone, Serialize)]
pub struct TraceInfo {
    pub trial: String,
    pub from_s: f64,
    pub to_s: f64,
}

/// Everything `metrics.json` holds.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub tool: String,
    pub command: String,
    pub dataset: DatasetInfo,
    /// "per-subject models" or "given model".
    pub mode: String,
    pub settings: Settings,
    pub sweep: Option<SweepResult>,
    pub evaluation: Evaluation,
    pub models: Vec<ModelInfo>,
    pub trace: TraceInfo,
    pub files: Vec<String>,
    pub notes: Vec<String>,
    pub paper: paper::PaperNumbers,
    pub wall_s: f64,
}
