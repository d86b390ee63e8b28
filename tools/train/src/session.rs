//! A wearer's session calibration of a model (`exo-calibrate`): from a short recording of the
//! wearer standing still and then walking a few steps, the IMU mounting of each site (the
//! sensor → segment rotation, [`exo_predict::align::estimate`]) and, when the recording has
//! insole force or the load is given, the wearer's quiet-standing load. The result is the model
//! with both folded in ([`Model::with_calibration`], [`Model::with_wearer_load`]), which the live
//! predictor runs at no cost per frame and which `exo-ctl swap` hands to a running pipeline.
//!
//! The same estimate as the evaluation's ([`crate::eval::for_trial`], [`crate::robust`]), with
//! one difference: a site that cannot be calibrated (no quiet standing, too few steps) is an
//! error here, not a note. A live model with a wrong rotation would time the assist wrongly; no
//! calibrated model is the safe outcome, and the wearer records again.

use exo_predict::align::Rotation;
use exo_predict::model::Model;
use exo_shared::dataset::Trial;
use exo_shared::payload::IMU_CHANNELS;

use crate::robust;

/// Where the wearer's quiet-standing load comes from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LoadFrom {
    /// The recording's force columns (the model's cells); an error without them.
    Recording,
    /// Given, in the model's force unit.
    Given(f32),
    /// Keep the model's (its training trials' mean).
    Model,
}

/// A calibration that could not be made.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error("the recording has no IMU site {site:?} (it has {have:?}): the model needs {need:?}")]
    MissingSite {
        site: String,
        have: Vec<String>,
        need: Vec<String>,
    },
    #[error(
        "site {site}: {detail}: record the wearer standing still for a second, then walking at least 10 steps"
    )]
    Site { site: String, detail: String },
    #[error(
        "the recording has no force column {cell} of the model's outputs: give the wearer's quiet-standing load (--standing-load) or keep the model's (--keep-load)"
    )]
    NoForce { cell: String },
    #[error("no quiet-standing load in the recording's force (no still frames with load)")]
    NoLoad,
    #[error(
        "the model was trained without IMU alignment and without load-relative targets: nothing to calibrate (train it with exo-train's defaults)"
    )]
    Nothing,
    #[error("{0}")]
    Model(#[from] exo_predict::model::ModelError),
}

/// What a calibration found.
#[derive(Debug, Clone)]
pub struct Calibrated {
    pub model: Model,
    /// Per model site (empty for a model without alignment).
    pub rotations: Vec<Rotation>,
    /// Sites whose swing axis sign came from the fixed rule of the sensor's axes, not from the
    /// swing's asymmetry: a sensor of such a site strapped facing the other way (turned 180°
    /// about the vertical) is not told apart.
    pub sign_unresolved: Vec<String>,
    /// The wearer's quiet-standing load used, model unit (`None`: the model has no load scaling).
    pub load: Option<f32>,
}

/// Calibrates `model` for the wearer of `trial` (a recording in the dataset format, e.g.
/// `exo-record export` of a session); `label` names the recording in the model's metadata.
pub fn calibrate(
    model: &Model,
    trial: &Trial,
    load: LoadFrom,
    label: &str,
) -> Result<Calibrated, SessionError> {
    if model.file_meta().align.is_none() && model.file_meta().load.is_none() {
        return Err(SessionError::Nothing);
    }
    let sites = model.sites().to_vec();
    let mut index = Vec::with_capacity(sites.len());
    for s in &sites {
        let k =
            trial
                .sites
                .iter()
                .position(|t| t == s)
                .ok_or_else(|| SessionError::MissingSite {
                    site: s.clone(),
                    have: trial.sites.clone(),
                    need: sites.clone(),
                })?;
        index.push(k);
    }
    let ni = sites.len() * IMU_CHANNELS;
    let mut x = Vec::with_capacity(trial.len() * ni);
    for row in &trial.imu {
        for &k in &index {
            x.extend_from_slice(&row[k]);
        }
    }
    let mut m = model.clone();
    let mut rotations = Vec::new();
    let mut sign_unresolved = Vec::new();
    if model.file_meta().align.is_some() {
        for (e, site) in robust::estimate_rows(&x, sites.len())
            .into_iter()
            .zip(&sites)
        {
            let e = e.map_err(|e| SessionError::Site {
                site: site.clone(),
                detail: e.to_string(),
            })?;
            if !e.sign_resolved {
                sign_unresolved.push(site.clone());
            }
            rotations.push(e.rotation);
        }
        m = m.with_calibration(
            rotations.clone(),
            &format!("session calibration from {label}"),
        )?;
    }
    let mut used = None;
    if model.file_meta().load.is_some() {
        let wearer = match load {
            LoadFrom::Model => None,
            LoadFrom::Given(l) => Some(l),
            LoadFrom::Recording => {
                let mut total = vec![0.0f32; trial.len()];
                for (cell, &(foot, slot)) in model.meta().outputs.iter().zip(model.output_cells()) {
                    if !trial.has_force(foot, slot) {
                        return Err(SessionError::NoForce { cell: cell.clone() });
                    }
                    for (t, f) in total.iter_mut().zip(&trial.force) {
                        *t += f[foot][slot];
                    }
                }
                Some(robust::quiet_standing_load(&x, ni, &total).ok_or(SessionError::NoLoad)?)
            }
        };
        if let Some(l) = wearer {
            let source = match load {
                LoadFrom::Given(_) => "given".to_string(),
                _ => format!("quiet standing of {label}"),
            };
            m = m.with_wearer_load(l, &source)?;
        }
        used = m.file_meta().load.as_ref().map(|l| l.wearer_n);
    }
    Ok(Calibrated {
        model: m,
        rotations,
        sign_unresolved,
        load: used,
    })
}
