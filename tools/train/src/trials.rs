//! The trials of a dataset as flat training arrays with one channel layout: the layer under
//! the splits, the robustness helpers, the training loop and the test metrics.

use exo_predict::model::ModelMeta;
use exo_shared::dataset::Dataset;
use exo_shared::payload::{FEET, IMU_CHANNELS, MAX_CELLS};

/// A dataset that cannot be used for training.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{subject}/{trial}: {detail}")]
    Trial {
        subject: String,
        trial: String,
        detail: String,
    },
    #[error("{0}")]
    Split(String),
}

/// One trial, flattened: `x[t * inputs + i]` raw inputs, `y[t * outputs + k]` measured force.
#[derive(Debug, Clone)]
pub struct TrialData {
    pub subject: String,
    pub trial: String,
    /// Listed in the subject's `random_trials`.
    pub random: bool,
    pub len: usize,
    pub x: Vec<f32>,
    pub y: Vec<f32>,
}

impl TrialData {
    pub fn label(&self) -> String {
        format!("{}/{}", self.subject, self.trial)
    }
}

/// All trials of a dataset with a common channel layout.
#[derive(Debug, Clone)]
pub struct Data {
    pub sites: Vec<String>,
    pub force_mask: u32,
    pub inputs: Vec<String>,
    pub outputs: Vec<String>,
    pub force_unit: String,
    pub trials: Vec<TrialData>,
    /// Subject ids in order.
    pub subjects: Vec<String>,
}

impl Data {
    pub fn from_dataset(ds: &Dataset) -> Result<Data, DataError> {
        let first = ds
            .subjects
            .iter()
            .flat_map(|s| s.trials.iter().map(move |t| (s, t)))
            .next()
            .ok_or_else(|| DataError::Split(format!("{}: no trials", ds.root.display())))?;
        let sites = first.1.sites.clone();
        let force_mask = first.1.force_mask;
        if force_mask == 0 {
            return Err(DataError::Trial {
                subject: first.0.id.clone(),
                trial: first.1.name.clone(),
                detail: "no force columns: training needs measured plantar force".into(),
            });
        }
        let cells: Vec<(usize, usize)> = (0..FEET)
            .flat_map(|f| (0..MAX_CELLS).map(move |s| (f, s)))
            .filter(|(f, s)| force_mask & (1 << (f * MAX_CELLS + s)) != 0)
            .collect();
        let n_in = sites.len() * IMU_CHANNELS;
        let mut trials = Vec::new();
        for subj in &ds.subjects {
            for t in &subj.trials {
                if t.force_mask != force_mask {
                    return Err(DataError::Trial {
                        subject: subj.id.clone(),
                        trial: t.name.clone(),
                        detail: format!(
                            "force columns {:?} differ from {:?} in {}/{}: every trial must have the same cells",
                            ModelMeta::output_names(t.force_mask),
                            ModelMeta::output_names(force_mask),
                            first.0.id,
                            first.1.name
                        ),
                    });
                }
                let mut x = Vec::with_capacity(t.len() * n_in);
                let mut y = Vec::with_capacity(t.len() * cells.len());
                for r in 0..t.len() {
                    for site in &t.imu[r][..sites.len()] {
                        x.extend_from_slice(site);
                    }
                    for &(f, s) in &cells {
                        y.push(t.force[r][f][s]);
                    }
                }
                trials.push(TrialData {
                    subject: subj.id.clone(),
                    trial: t.name.clone(),
                    random: subj.meta.random_trials.contains(&t.name),
                    len: t.len(),
                    x,
                    y,
                });
            }
        }
        Ok(Data {
            inputs: ModelMeta::input_names(&sites),
            outputs: ModelMeta::output_names(force_mask),
            sites,
            force_mask,
            force_unit: ds.meta.force_unit.clone(),
            subjects: ds.subjects.iter().map(|s| s.id.clone()).collect(),
            trials,
        })
    }

    pub fn n_inputs(&self) -> usize {
        self.inputs.len()
    }
    pub fn n_outputs(&self) -> usize {
        self.outputs.len()
    }
}

/// Force unit → N.
pub fn unit_to_newton(unit: &str) -> Option<f32> {
    match unit {
        "N" => Some(1.0),
        "kgf" => Some(9.80665),
        "lbf" => Some(4.448_222),
        _ => None,
    }
}
