//! Test metrics of a model file, computed the way the exoskeleton runs it: the live predictor's
//! own [`PredictionStep`] (streaming network and [`GaitTracker`] on the predicted force) over
//! every frame of each test trial, and a [`GaitTracker`] on the measured force, for the assist
//! timing (the paper's Fig. 8).

use exo_predict::gait::{GaitConfig, GaitTracker, heel_strike_event};
use exo_predict::model::Model;
use exo_predict::step::PredictionStep;
use exo_shared::payload::{FEET, MAX_CELLS, event};
use serde::Serialize;

use crate::trials::{Data, TrialData, unit_to_newton};

/// Swing onsets further apart than this are not matched, frames (0.3 s).
pub const MATCH_FRAMES: i64 = 30;
/// An onset with no measured onset of either foot in the second before it is a start of walking.
pub const START_GAP_FRAMES: i64 = 100;

/// Timing of one kind of event, predicted versus measured.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Timing {
    /// Measured onsets with a predicted one within ±0.3 s.
    pub matched: usize,
    /// Measured onsets without one.
    pub missed: usize,
    /// Predicted onsets without a measured one.
    pub spurious: usize,
    /// Mean |predicted - measured|, ms.
    pub mean_abs_ms: f64,
    /// Mean predicted - measured, ms (negative: early).
    pub mean_ms: f64,
    pub max_abs_ms: f64,
}

#[derive(Debug, Clone, Default)]
struct TimingAcc {
    matched: usize,
    missed: usize,
    spurious: usize,
    sum_abs: f64,
    sum: f64,
    max_abs: f64,
}

impl TimingAcc {
    fn add(&mut self, d_frames: i64, ms_per_frame: f64) {
        let d = d_frames as f64 * ms_per_frame;
        self.matched += 1;
        self.sum_abs += d.abs();
        self.sum += d;
        self.max_abs = self.max_abs.max(d.abs());
    }
    fn finish(&self) -> Timing {
        let m = self.matched.max(1) as f64;
        Timing {
            matched: self.matched,
            missed: self.missed,
            spurious: self.spurious,
            mean_abs_ms: if self.matched == 0 {
                f64::NAN
            } else {
                self.sum_abs / m
            },
            mean_ms: if self.matched == 0 {
                f64::NAN
            } else {
                self.sum / m
            },
            max_abs_ms: self.max_abs,
        }
    }
}

/// Test metrics (stored in the model file under `metrics`).
#[derive(Debug, Clone, Serialize)]
pub struct Metrics {
    /// Predictions compared.
    pub frames: usize,
    /// Mean absolute error over all frames and cells, N.
    pub mae_n: f64,
    pub rmse_n: f64,
    /// MAE per output cell (model order), N.
    pub mae_per_cell_n: Vec<(String, f64)>,
    /// MAE per subject, N, with its frame count.
    pub mae_per_subject_n: Vec<(String, f64, usize)>,
    /// Swing onset (assist timing) while walking.
    pub swing_onset_walking: Timing,
    /// Swing onset at the start of walking (after ≥ 1 s without any onset).
    pub swing_onset_start: Timing,
    /// Heel strike.
    pub heel_strike: Timing,
    /// Test trials.
    pub trials: Vec<String>,
}

/// Events of one kind of a foot as target frame indices.
fn events_of(list: &[(i64, u32)], bit: u32) -> Vec<i64> {
    list.iter()
        .filter(|(_, e)| e & bit != 0)
        .map(|(t, _)| *t)
        .collect()
}

/// Greedy nearest matching of predicted to measured times: each measured time in order takes
/// the nearest unused predicted time within ±[`MATCH_FRAMES`] (`on_match(measured, predicted)`).
/// Returns (measured without a match, predicted left unused).
pub fn match_events(
    measured: &[i64],
    predicted: &[i64],
    mut on_match: impl FnMut(i64, i64),
) -> (usize, usize) {
    let mut used = vec![false; predicted.len()];
    let mut missed = 0;
    for &m in measured {
        let best = predicted
            .iter()
            .enumerate()
            .filter(|(k, p)| !used[*k] && (**p - m).abs() <= MATCH_FRAMES)
            .min_by_key(|(_, p)| (**p - m).abs());
        match best {
            Some((k, &p)) => {
                used[k] = true;
                on_match(m, p);
            }
            None => missed += 1,
        }
    }
    (missed, used.iter().filter(|u| !**u).count())
}

/// `model` as a wearer would run it on trial `t`: with the session calibration estimated from
/// the trial's own IMU frames (quiet standing + its walking: orientation only, see
/// [`crate::robust::calibrate`]) when the model aligns its inputs, and scaled to the trial's
/// quiet-standing load when the model has `load` metadata. Other models are returned as they
/// are.
pub fn for_trial(model: &Model, data: &Data, t: &TrialData) -> anyhow::Result<Model> {
    let mut m = model.clone();
    if m.file_meta().align.is_some() {
        let c = crate::robust::calibrate(data, t);
        m = m.with_calibration(
            c.rotations,
            Some(c.swing_known),
            &format!("session calibration from {}", t.label()),
        )?;
    }
    if m.file_meta().load.is_some()
        && let Some(l) = crate::robust::standing_load(data, t)
    {
        m = m.with_wearer_load(l, &format!("quiet standing of {}", t.label()))?;
    }
    Ok(m)
}

/// Evaluates `model` on the given trials of `data`.
pub fn evaluate(
    model: &Model,
    data: &Data,
    trials: &[usize],
    gait: &GaitConfig,
) -> anyhow::Result<Metrics> {
    let unit = unit_to_newton(&data.force_unit).ok_or_else(|| {
        anyhow::anyhow!(
            "dataset force unit {:?}: expected N, kgf or lbf",
            data.force_unit
        )
    })?;
    let ms_per_frame = 1000.0 / model.meta().frame_rate_hz;
    let (n, s) = (model.window(), model.horizon());
    let no = model.n_outputs();
    let mut ym = vec![0f32; no];
    let mut abs_cell = vec![0f64; no];
    let mut sq = 0f64;
    let mut frames = 0usize;
    let mut per_subject: Vec<(String, f64, usize)> = Vec::new();
    let (mut walk, mut start, mut hs) = (
        TimingAcc::default(),
        TimingAcc::default(),
        TimingAcc::default(),
    );
    let mask = model.force_mask();
    let mut names = Vec::new();
    for &ti in trials {
        let t = &data.trials[ti];
        names.push(t.label());
        // the wearer's session calibration (IMU rotation, standing load), then the live
        // predictor's own per-frame step
        let model = &for_trial(model, data, t)?;
        let mut step = PredictionStep::new(model.clone(), gait)?;
        let mut gait_m = GaitTracker::new(gait)?;
        let (mut ev_m, mut ev_p) = (Vec::new(), Vec::new());
        let mut subj_abs = 0f64;
        let mut subj_frames = 0usize;
        let mut force = [[0f32; MAX_CELLS]; FEET];
        for e in 0..t.len {
            let Some(p) = step.step(&t.x[e * data.n_inputs()..(e + 1) * data.n_inputs()])? else {
                continue;
            };
            if e + s >= t.len {
                // No measured force for this target: the trial is over.
                break;
            }
            let out = p.outputs;
            let target = e + s;
            let y = &t.y[target * no..(target + 1) * no];
            let mut abs = 0f64;
            for k in 0..no {
                let d = (out[k] - y[k] * unit) as f64;
                abs_cell[k] += d.abs();
                abs += d.abs();
                sq += d * d;
            }
            subj_abs += abs;
            subj_frames += 1;
            frames += 1;
            let ep = p.events;
            for (m, v) in ym.iter_mut().zip(y) {
                *m = v * unit;
            }
            model.scatter_output(&ym, &mut force);
            let (_, em) = gait_m.update(&force, mask);
            if ep != 0 {
                ev_p.push((target as i64, ep));
            }
            if em != 0 {
                ev_m.push((target as i64, em));
            }
        }
        match per_subject.iter_mut().find(|p| p.0 == t.subject) {
            Some(p) => {
                p.1 += subj_abs;
                p.2 += subj_frames;
            }
            None => per_subject.push((t.subject.clone(), subj_abs, subj_frames)),
        }
        // timing, per foot
        let all_onsets_m: Vec<i64> = ev_m
            .iter()
            .filter(|(_, e)| e & (event::SWING_ONSET_LEFT | event::SWING_ONSET_RIGHT) != 0)
            .map(|(t, _)| *t)
            .collect();
        for foot in 0..FEET {
            let m = events_of(&ev_m, event::swing_onset(foot));
            let p = events_of(&ev_p, event::swing_onset(foot));
            let (missed_walk_start, spurious) = {
                let mut missed_start = 0;
                let mut missed_walk = 0;
                let is_start = |tm: i64| {
                    !all_onsets_m
                        .iter()
                        .any(|&o| o < tm && tm - o <= START_GAP_FRAMES)
                };
                let mut used = vec![false; p.len()];
                for &tm in &m {
                    let best = p
                        .iter()
                        .enumerate()
                        .filter(|(k, tp)| !used[*k] && (**tp - tm).abs() <= MATCH_FRAMES)
                        .min_by_key(|(_, tp)| (**tp - tm).abs());
                    let start_event = is_start(tm);
                    match best {
                        Some((k, &tp)) => {
                            used[k] = true;
                            if start_event {
                                start.add(tp - tm, ms_per_frame);
                            } else {
                                walk.add(tp - tm, ms_per_frame);
                            }
                        }
                        None if start_event => missed_start += 1,
                        None => missed_walk += 1,
                    }
                }
                (
                    (missed_walk, missed_start),
                    used.iter().filter(|u| !**u).count(),
                )
            };
            walk.missed += missed_walk_start.0;
            start.missed += missed_walk_start.1;
            walk.spurious += spurious;
            let hm = events_of(&ev_m, heel_strike_event(foot));
            let hp = events_of(&ev_p, heel_strike_event(foot));
            let (missed, spurious) = match_events(&hm, &hp, |a, b| hs.add(b - a, ms_per_frame));
            hs.missed += missed;
            hs.spurious += spurious;
        }
    }
    if frames == 0 {
        anyhow::bail!(
            "no test frame to evaluate (test trials shorter than n + s = {})",
            n + s
        );
    }
    let denom = (frames * no) as f64;
    Ok(Metrics {
        frames,
        mae_n: abs_cell.iter().sum::<f64>() / denom,
        rmse_n: (sq / denom).sqrt(),
        mae_per_cell_n: model
            .meta()
            .outputs
            .iter()
            .zip(&abs_cell)
            .map(|(name, a)| (name.clone(), a / frames as f64))
            .collect(),
        mae_per_subject_n: per_subject
            .into_iter()
            .map(|(s, a, f)| (s, a / (f.max(1) * no) as f64, f))
            .collect(),
        swing_onset_walking: walk.finish(),
        swing_onset_start: start.finish(),
        heel_strike: hs.finish(),
        trials: names,
    })
}

impl Metrics {
    /// The JSON object stored in the model file.
    pub fn to_json(&self) -> serde_json::Value {
        let t = |t: &Timing| serde_json::to_value(t).unwrap_or_default();
        serde_json::json!({
            "frames": self.frames,
            "mae_n": self.mae_n,
            "rmse_n": self.rmse_n,
            "mae_per_cell_n": self.mae_per_cell_n.iter().map(|(k, v)| (k.clone(), serde_json::json!(v))).collect::<serde_json::Map<_, _>>(),
            "mae_per_subject_n": self.mae_per_subject_n.iter().map(|(k, v, _)| (k.clone(), serde_json::json!(v))).collect::<serde_json::Map<_, _>>(),
            "swing_onset_walking": t(&self.swing_onset_walking),
            "swing_onset_start": t(&self.swing_onset_start),
            "heel_strike": t(&self.heel_strike),
            "test_trials": self.trials,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matching_is_nearest_and_bounded() {
        let mut pairs = Vec::new();
        let (missed, spurious) = match_events(&[100, 200, 300], &[95, 203, 208, 400], |a, b| {
            pairs.push((a, b))
        });
        assert_eq!(pairs, [(100, 95), (200, 203)]);
        assert_eq!((missed, spurious), (1, 2));
    }
}
