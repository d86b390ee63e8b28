//! `exo-eval`: the paper's experiment 1 on any dataset in the project's format, and the switch
//! comparison of experiment 2 when the dataset has an `assist_switch` column.
//!
//! * (a) prediction error against the input window n ∈ {1, 5, 10, 20, 50, 100} at s = 20 and
//!   (b) against the horizon s ∈ {1, 10, 20, 50, 100, 150, 200, 500} at n = 20: one model per
//!   point, trained by [`exo_train`] on the pooled split with the same seed ([`experiment`]);
//! * (c) mean absolute error per subject and overall, in N and in % of body weight, with one
//!   model per subject trained on 8 trials and tested on 2 (one patterned, one random), or a
//!   given model evaluated on every subject's test trials;
//! * (d) assist timing, predicted versus measured swing onset (the same
//!   [`exo_predict::gait::GaitTracker`] on both), during walking and at the start of walking
//!   apart ([`timing`]); with a switch column, experiment 2: predicted and measured versus the
//!   switch (n, mean, sd, quartiles; the Fig. 12 box plots) and the force error in the assist
//!   windows after each predicted onset and each press ([`summary::AssistError`]);
//! * (e) hand-written SVG figures ([`svg`]): the Fig. 7 trace of one test trial, the n- and
//!   s-curves, per-subject bars; `metrics.json`, a per-frame CSV and `results.md` with the
//!   paper's numbers side by side ([`report`]).
//!
//! Predictions are made the way the exoskeleton makes them: the streaming
//! [`exo_predict::lstm::Predictor`] over every frame of a test trial ([`trace`]).

pub mod experiment;
pub mod kfold;
pub mod metrics;
pub mod paper;
pub mod predictions;
pub mod report;
pub mod summary;
pub mod svg;
pub mod timing;
pub mod trace;

use std::path::PathBuf;

/// Why an evaluation could not be done. Every variant names the file, trial or option at fault
/// and carries the underlying error in its message (not as a `source`, so error chains print
/// each cause once).
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("reading the dataset: {error}")]
    Dataset {
        path: PathBuf,
        error: Box<exo_shared::dataset::DatasetError>,
    },
    #[error("dataset {path}: {error}")]
    Data {
        path: PathBuf,
        error: Box<exo_train::trials::DataError>,
    },
    #[error("{0}")]
    Model(Box<exo_predict::model::ModelError>),
    #[error("model {file} does not fit the dataset: {detail}")]
    Mismatch { file: String, detail: String },
    /// The session calibration of a trial (IMU rotation, standing load) failed.
    #[error("{trial}: calibrating the model to the trial: {error}")]
    Calibration { trial: String, error: String },
    #[error(transparent)]
    Figure(#[from] exo_svg::FigureError),
    #[error("gait settings: {0}")]
    Gait(exo_predict::gait::GaitConfigError),
    #[error("mounting check settings: {0}")]
    Mounting(exo_predict::mounting::MountingConfigError),
    #[error("{trial}: prediction failed at frame {frame}: {error}")]
    Predict {
        trial: String,
        frame: usize,
        error: exo_predict::lstm::PredictError,
    },
    /// `error` is the trainer's message with its causes, `: `-joined.
    #[error("training {what}: {error}")]
    Train { what: String, error: String },
    #[error("{path}: {error}")]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{option}: {detail}")]
    Option {
        option: &'static str,
        detail: String,
    },
}

impl From<exo_predict::gait::GaitConfigError> for EvalError {
    fn from(e: exo_predict::gait::GaitConfigError) -> EvalError {
        EvalError::Gait(e)
    }
}

impl From<exo_predict::step::StepConfigError> for EvalError {
    fn from(e: exo_predict::step::StepConfigError) -> EvalError {
        match e {
            exo_predict::step::StepConfigError::Gait(e) => EvalError::Gait(e),
            exo_predict::step::StepConfigError::Mounting(e) => EvalError::Mounting(e),
        }
    }
}

impl From<exo_predict::model::ModelError> for EvalError {
    fn from(e: exo_predict::model::ModelError) -> EvalError {
        EvalError::Model(Box::new(e))
    }
}

impl EvalError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> EvalError {
        EvalError::Io {
            path: path.into(),
            error: source,
        }
    }
}
