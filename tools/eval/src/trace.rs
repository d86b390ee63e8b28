//! One test trial run through a model the way the exoskeleton runs it: every frame goes through
//! the live predictor's own [`PredictionStep`]; from the first full window on, the prediction for frame
//! `e + s` is compared with the force measured at `e + s`. The same [`GaitTracker`] settings
//! run on the predicted and on the measured force over exactly the same frames, so their
//! swing onsets can be compared ([`crate::timing`]).

use exo_predict::gait::{GaitConfig, GaitTracker};
use exo_predict::model::Model;
use exo_predict::mounting::{Mounting, MountingConfig};
use exo_predict::step::PredictionStep;
use exo_shared::payload::{FEET, MAX_CELLS};
use exo_train::trials::{Data, TrialData};

use crate::EvalError;

/// The per-frame result of one trial. Index `i` is trial frame `first + i`.
#[derive(Debug, Clone)]
pub struct TrialRun {
    pub subject: String,
    pub trial: String,
    /// Listed in the subject's `random_trials`.
    pub random: bool,
    /// Body mass from `dataset.toml`, kg.
    pub body_mass_kg: Option<f64>,
    /// Trial frame of the first evaluated frame: `n - 1 + s`.
    pub first: usize,
    /// Model window and horizon, frames.
    pub n: usize,
    pub s: usize,
    /// Time of each evaluated frame, s (the trial's `t` column).
    pub t: Vec<f64>,
    /// Output cell names, model order.
    pub cells: Vec<String>,
    /// `[frame][cell]`, N.
    pub measured: Vec<f32>,
    /// `[frame][cell]`, N: the prediction made `s` frames earlier for this frame.
    pub predicted: Vec<f32>,
    /// Phase per foot from the measured force, after each frame.
    pub phases_measured: Vec<[u32; FEET]>,
    /// Phase per foot from the predicted force (the live predictor's gait tracker).
    pub phases_predicted: Vec<[u32; FEET]>,
    /// Trial frame of the last input frame of each evaluated frame's prediction (target − s).
    pub made_at: Vec<usize>,
    /// Event bits ([`exo_shared::payload::event`]) of each frame, measured and predicted.
    pub events_measured: Vec<u32>,
    pub events_predicted: Vec<u32>,
    /// The trial's `assist_switch` column over the same frames.
    pub switch: Option<Vec<u8>>,
    /// The live predictor's mounting check when it made each frame's prediction (anything but
    /// `Ok`: the actuator would not have assisted on it).
    pub mounting: Vec<Mounting>,
}

impl TrialRun {
    /// `subject/trial`.
    pub fn label(&self) -> String {
        format!("{}/{}", self.subject, self.trial)
    }
    /// Evaluated frames.
    pub fn frames(&self) -> usize {
        self.t.len()
    }
    pub fn n_cells(&self) -> usize {
        self.cells.len()
    }
    /// Body weight, N.
    pub fn body_weight_n(&self) -> Option<f64> {
        self.body_mass_kg
            .filter(|m| *m > 0.0)
            .map(|m| m * exo_predict::gait::G as f64)
    }
}

/// Checks that `model` reads this dataset's channels and predicts its cells at 100 Hz.
pub fn check_model(model: &Model, data: &Data, file: &str) -> Result<(), EvalError> {
    let meta = model.meta();
    let mismatch = |detail: String| EvalError::Mismatch {
        file: file.to_string(),
        detail,
    };
    if meta.inputs != data.inputs {
        return Err(mismatch(format!(
            "the model reads inputs {:?}, the dataset has {:?}",
            meta.inputs, data.inputs
        )));
    }
    if meta.outputs != data.outputs {
        return Err(mismatch(format!(
            "the model predicts cells {:?}, the dataset measures {:?}",
            meta.outputs, data.outputs
        )));
    }
    if (meta.frame_rate_hz - exo_shared::dataset::FRAME_RATE_HZ).abs() > 1e-9 {
        return Err(mismatch(format!(
            "the model runs at {} Hz, the dataset format is {} Hz",
            meta.frame_rate_hz,
            exo_shared::dataset::FRAME_RATE_HZ
        )));
    }
    Ok(())
}

/// What [`run_trial`] needs besides the flattened trial.
pub struct TrialInput<'a> {
    pub data: &'a TrialData,
    /// The trial's `t` column (same length as the trial).
    pub t: &'a [f64],
    /// The trial's `assist_switch` column.
    pub switch: Option<&'a [u8]>,
    pub body_mass_kg: Option<f64>,
    /// Dataset force unit → N.
    pub unit_to_n: f32,
    pub n_inputs: usize,
    /// The live predictor's mounting check settings.
    pub mounting: &'a MountingConfig,
}

/// Runs `model` over one trial. A trial shorter than `n + s` frames gives a run with no frame.
pub fn run_trial(
    model: &Model,
    input: &TrialInput,
    gait: &GaitConfig,
) -> Result<TrialRun, EvalError> {
    let td = input.data;
    let (n, s) = (model.window(), model.horizon());
    let no = model.n_outputs();
    let ni = input.n_inputs;
    let mask = model.force_mask();
    let first = n - 1 + s;
    let frames = td.len.saturating_sub(first);
    let mut run = TrialRun {
        subject: td.subject.clone(),
        trial: td.trial.clone(),
        random: td.random,
        body_mass_kg: input.body_mass_kg,
        first,
        n,
        s,
        t: Vec::with_capacity(frames),
        cells: model.meta().outputs.clone(),
        measured: Vec::with_capacity(frames * no),
        predicted: Vec::with_capacity(frames * no),
        phases_measured: Vec::with_capacity(frames),
        phases_predicted: Vec::with_capacity(frames),
        made_at: Vec::with_capacity(frames),
        events_measured: Vec::with_capacity(frames),
        events_predicted: Vec::with_capacity(frames),
        switch: input.switch.map(|_| Vec::with_capacity(frames)),
        mounting: Vec::with_capacity(frames),
    };
    let mut step = PredictionStep::with_mounting(model.clone(), gait, input.mounting)?;
    let mut gait_m = GaitTracker::new(gait)?;
    let mut ym = vec![0f32; no];
    let mut force = [[0f32; MAX_CELLS]; FEET];
    for e in 0..td.len {
        let predicted =
            step.step(&td.x[e * ni..(e + 1) * ni])
                .map_err(|error| EvalError::Predict {
                    trial: run.label(),
                    frame: e,
                    error,
                })?;
        let Some(p) = predicted else { continue };
        if e + s >= td.len {
            // No measured force for this target: the trial is over.
            break;
        }
        let target = e + s;
        for (m, v) in ym.iter_mut().zip(&td.y[target * no..(target + 1) * no]) {
            *m = v * input.unit_to_n;
        }
        let ep = p.events;
        model.scatter_output(&ym, &mut force);
        let (pm, em) = gait_m.update(&force, mask);
        run.t.push(input.t[target]);
        run.measured.extend_from_slice(&ym);
        run.predicted.extend_from_slice(p.outputs);
        run.phases_measured.push(pm);
        run.phases_predicted.push(p.phase);
        run.made_at.push(e);
        run.events_measured.push(em);
        run.events_predicted.push(ep);
        run.mounting.push(p.mounting);
        if let (Some(dst), Some(src)) = (run.switch.as_mut(), input.switch) {
            dst.push(src[target]);
        }
    }
    Ok(run)
}

#[cfg(test)]
mod tests {
    use super::*;
    use exo_predict::lstm::reference_forward;
    use exo_predict::model::testing::random_model;

    fn trial(len: usize) -> TrialData {
        TrialData {
            subject: "s01".into(),
            trial: "t01".into(),
            random: false,
            len,
            x: (0..len * 12).map(|i| ((i * 7) % 13) as f32 * 0.1).collect(),
            y: (0..len * 6).map(|i| (i % 50) as f32 * 10.0).collect(),
        }
    }

    #[test]
    fn run_aligns_predictions_with_their_target_frames() {
        let model = random_model(3, 2, 2, 8, &[4], 7);
        let td = trial(10);
        let t: Vec<f64> = (0..10).map(|i| 5.0 + i as f64 * 0.01).collect();
        let switch: Vec<u8> = (0..10).map(|i| (i % 3 == 0) as u8).collect();
        let input = TrialInput {
            data: &td,
            t: &t,
            switch: Some(&switch),
            body_mass_kg: Some(70.0),
            unit_to_n: 2.0,
            n_inputs: 12,
            mounting: &MountingConfig::default(),
        };
        let run = run_trial(&model, &input, &GaitConfig::default()).unwrap();
        // first prediction after n = 3 frames (ends at frame 2) is for frame 2 + s = 4
        assert_eq!(run.first, 4);
        assert_eq!(run.frames(), 6);
        assert_eq!(run.t, &t[4..]);
        assert_eq!(run.switch.as_deref(), Some(&switch[4..]));
        for i in 0..run.frames() {
            let target = 4 + i;
            let end = target - 2;
            for c in 0..6 {
                assert_eq!(run.measured[i * 6 + c], td.y[target * 6 + c] * 2.0);
            }
            let window: Vec<Vec<f32>> = (end - 2..=end)
                .map(|e| td.x[e * 12..(e + 1) * 12].to_vec())
                .collect();
            let want = reference_forward(&model, &window);
            for (c, w) in want.iter().enumerate() {
                let got = run.predicted[i * 6 + c];
                assert!((got - w).abs() < 1e-3 * (1.0 + w.abs()), "{got} {w}");
            }
        }
        assert_eq!(run.phases_measured.len(), 6);
        assert_eq!(run.phases_predicted.len(), 6);
        assert_eq!(run.made_at, [2, 3, 4, 5, 6, 7]);
        assert!((run.body_weight_n().unwrap() - 70.0 * 9.80665).abs() < 1e-3);
        // shorter than n + s: no frame, no error
        let short = trial(4);
        let input = TrialInput {
            data: &short,
            t: &t[..4],
            switch: None,
            ..input
        };
        assert_eq!(
            run_trial(&model, &input, &GaitConfig::default())
                .unwrap()
                .frames(),
            0
        );
    }

    #[test]
    fn a_model_for_other_channels_is_refused() {
        let data = Data {
            sites: vec!["shank_left".into(), "shank_right".into()],
            force_mask: 0b0111 | (0b0111 << MAX_CELLS),
            inputs: exo_predict::model::ModelMeta::input_names(&[
                "shank_left".into(),
                "shank_right".into(),
            ]),
            outputs: exo_predict::model::ModelMeta::output_names(0b0111 | (0b0111 << MAX_CELLS)),
            force_unit: "N".into(),
            trials: vec![],
            subjects: vec![],
        };
        assert!(check_model(&random_model(3, 2, 2, 8, &[4], 1), &data, "m").is_ok());
        let e = check_model(&random_model(3, 2, 1, 8, &[4], 1), &data, "m.safetensors")
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("model m.safetensors does not fit the dataset"),
            "{e}"
        );
        assert!(e.contains("shank_right_acc_x"), "{e}");
        let mut d2 = data.clone();
        d2.outputs.pop();
        let e = check_model(&random_model(3, 2, 2, 8, &[4], 1), &d2, "m")
            .unwrap_err()
            .to_string();
        assert!(e.contains("predicts cells"), "{e}");
    }
}
