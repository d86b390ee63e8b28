//! The training hyper-parameters (the CLI flags of `exo-train`, and what `exo-eval` trains with).

use serde::Serialize;

use crate::robust::Augment;

/// Hyper-parameters (the CLI flags).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrainConfig {
    pub n: usize,
    pub s: usize,
    pub hidden: usize,
    pub fc: Vec<usize>,
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    pub weight_decay: f64,
    pub seed: u64,
    pub stride: usize,
    pub patience: usize,
    pub val_fraction: f64,
    /// Where validation windows come from.
    pub val_mode: ValMode,
    /// Rotate every trial's IMUs into the segment frame (per-trial calibration).
    pub align: bool,
    /// Scale targets to the training trials' mean quiet-standing load.
    pub load_norm: bool,
    /// Extra loss weight at a measured toe-off (`1 + w` there, Gaussian around it).
    pub toe_off_weight: f32,
    /// Width of that Gaussian, frames.
    pub toe_off_sigma: f32,
    pub augment: Augment,
}

/// Where validation windows come from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ValMode {
    /// Whole training trials (the paper split then trains on 7 of its 8 trials).
    Trials,
    /// 2-s blocks drawn from every training trial; training windows that overlap a block are
    /// dropped, so every training trial still trains.
    Blocks,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            n: 20,
            s: 20,
            hidden: 32,
            fc: vec![16],
            epochs: 40,
            batch: 128,
            lr: 3e-3,
            weight_decay: 0.01,
            seed: 1,
            stride: 5,
            patience: 5,
            val_fraction: 0.1,
            val_mode: ValMode::Blocks,
            align: true,
            load_norm: true,
            toe_off_weight: 2.0,
            toe_off_sigma: 5.0,
            augment: Augment::default(),
        }
    }
}
