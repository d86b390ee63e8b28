//! Aggregates [`TrialRun`]s into the numbers of experiment 1: mean absolute error (N and % of
//! body weight) overall, per subject and per cell, and the assist timing statistics, walking and
//! start of walking apart, with the switch comparison when the trials have a switch column.
//!
//! The error of a frame is the mean over its cells of |predicted − measured|; percentages divide
//! each frame's error by its subject's body weight (`body_mass_kg · g` from `dataset.toml`), so
//! the pooled percentage weighs subjects by their test frames, like the pooled N figure.
//!
//! **Error while the exoskeleton assists** ([`AssistError`]): the paper's controller turns the
//! motor for 0.1 s from the assist instant ([`ASSIST_FRAMES`]). An *assist window* is the
//! frames `[i, i + 10)` from a trigger at evaluated frame `i`: every predicted swing onset
//! (either foot: the controller's assist), and apart from that every switch press (the switch
//! control of experiment 2). The window error is the mean absolute error of the frames inside
//! at least one window (overlapping windows count a frame once), next to the error of the
//! frames outside every window; a window is cut at the end of the run.

use serde::Serialize;

use crate::timing::{self, OnsetPair, TimingStats, TrialTiming};
use crate::trace::TrialRun;

/// The switch comparison (experiment 2), reference event: the switch press.
#[derive(Debug, Clone, Default, Serialize)]
pub struct SwitchResult {
    pub presses: usize,
    /// predicted onset − switch press.
    pub predicted_walking: TimingStats,
    pub predicted_start: TimingStats,
    /// measured onset − switch press.
    pub measured_walking: TimingStats,
    pub measured_start: TimingStats,
}

/// Frames the motor turns after an assist instant: the paper's "rotate the motor 0.1 s at the
/// assisting timing" at 100 Hz.
pub const ASSIST_FRAMES: usize = 10;

/// The force error inside and outside the assist windows of one kind of trigger.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct WindowError {
    /// Triggers that opened a window.
    pub windows: usize,
    /// Frames inside at least one window.
    pub frames: usize,
    /// Mean absolute error over those frames and every cell, N.
    pub mae_n: Option<f64>,
    /// ... in % of body weight (None if a subject has no body mass).
    pub mae_pct_bw: Option<f64>,
    /// Frames outside every window and their mean absolute error, N.
    pub outside_frames: usize,
    pub outside_mae_n: Option<f64>,
}

/// The force prediction error while the exoskeleton assists (see the module docs).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct AssistError {
    /// Length of a window, s.
    pub window_s: f64,
    /// Windows from each predicted swing onset.
    pub predicted_onset: WindowError,
    /// Windows from each switch press, when the trials have the column.
    pub switch: Option<WindowError>,
}

/// The error inside and outside the windows of `triggers[r]` (evaluated frames of `runs[r]`).
pub fn window_error(runs: &[&TrialRun], triggers: &[Vec<usize>], len: usize) -> WindowError {
    let mut w = WindowError::default();
    let (mut sum_in, mut pct_in, mut sum_out) = (0f64, 0f64, 0f64);
    let mut have_bw = true;
    for (r, trig) in runs.iter().zip(triggers) {
        let k = r.n_cells().max(1);
        let n = r.frames();
        let mut inside = vec![false; n];
        for &i in trig {
            if i < n {
                inside[i..(i + len).min(n)].fill(true);
                w.windows += 1;
            }
        }
        let bw = r.body_weight_n();
        for (i, &is_in) in inside.iter().enumerate() {
            let m = &r.measured[i * k..(i + 1) * k];
            let p = &r.predicted[i * k..(i + 1) * k];
            let e = m
                .iter()
                .zip(p)
                .map(|(m, p)| (p - m).abs() as f64)
                .sum::<f64>()
                / k as f64;
            if is_in {
                sum_in += e;
                w.frames += 1;
                match bw {
                    Some(bw) => pct_in += e / bw * 100.0,
                    None => have_bw = false,
                }
            } else {
                sum_out += e;
                w.outside_frames += 1;
            }
        }
    }
    w.mae_n = (w.frames > 0).then(|| sum_in / w.frames as f64);
    w.mae_pct_bw = (w.frames > 0 && have_bw).then(|| pct_in / w.frames as f64);
    w.outside_mae_n = (w.outside_frames > 0).then(|| sum_out / w.outside_frames as f64);
    w
}

/// The assist-window errors of these runs with their timings (same order).
pub fn assist_error(runs: &[&TrialRun], timings: &[&TrialTiming]) -> AssistError {
    let onsets = exo_shared::payload::event::SWING_ONSET_LEFT
        | exo_shared::payload::event::SWING_ONSET_RIGHT;
    let predicted: Vec<Vec<usize>> = runs
        .iter()
        .map(|r| {
            (0..r.frames())
                .filter(|&i| r.events_predicted[i] & onsets != 0)
                .collect()
        })
        .collect();
    let switch = timings.iter().any(|t| t.switch.is_some()).then(|| {
        let (sr, st): (Vec<&TrialRun>, Vec<Vec<usize>>) = runs
            .iter()
            .zip(timings)
            .filter_map(|(r, t)| {
                t.switch
                    .as_ref()
                    .map(|p| (*r, p.iter().map(|p| p.frame).collect()))
            })
            .unzip();
        window_error(&sr, &st, ASSIST_FRAMES)
    });
    AssistError {
        window_s: ASSIST_FRAMES as f64 / exo_shared::dataset::FRAME_RATE_HZ,
        predicted_onset: window_error(runs, &predicted, ASSIST_FRAMES),
        switch,
    }
}

/// Errors and timing of a set of trials.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Scores {
    pub trials: Vec<String>,
    pub frames: usize,
    pub mae_n: f64,
    pub rmse_n: f64,
    /// Mean absolute error in % of body weight (None if a subject has no body mass).
    pub mae_pct_bw: Option<f64>,
    pub mae_per_cell_n: Vec<(String, f64)>,
    /// Swing onset, predicted − measured.
    pub walking: TimingStats,
    pub start: TimingStats,
    /// Predicted onsets with no measured one.
    pub spurious: usize,
    pub switch: Option<SwitchResult>,
    /// The error while the exoskeleton assists.
    pub assist: AssistError,
}

/// One subject's scores.
#[derive(Debug, Clone, Serialize)]
pub struct SubjectScores {
    pub subject: String,
    pub body_mass_kg: Option<f64>,
    #[serde(flatten)]
    pub scores: Scores,
}

/// Everything of (c) and (d).
#[derive(Debug, Clone, Default, Serialize)]
pub struct Evaluation {
    /// All test frames pooled.
    pub overall: Scores,
    /// Mean, smallest and largest of the per-subject MAEs, N.
    pub subject_mae_mean_n: f64,
    pub subject_mae_range_n: (f64, f64),
    /// Largest per-subject mean |Δt|, walking and start, s.
    pub subject_walking_max_s: Option<f64>,
    pub subject_start_max_s: Option<f64>,
    pub subjects: Vec<SubjectScores>,
}

/// Scores of these runs with their timings (same order).
pub fn scores(runs: &[&TrialRun], timings: &[&TrialTiming]) -> Scores {
    let k = runs.first().map(|r| r.n_cells()).unwrap_or(0);
    let mut abs_cell = vec![0f64; k];
    let (mut sq, mut pct, mut frames) = (0f64, 0f64, 0usize);
    let mut have_bw = true;
    for r in runs {
        let bw = r.body_weight_n();
        have_bw &= bw.is_some();
        for (m, p) in r
            .measured
            .chunks_exact(k.max(1))
            .zip(r.predicted.chunks_exact(k.max(1)))
        {
            let mut frame_abs = 0f64;
            for c in 0..k {
                let d = (p[c] - m[c]) as f64;
                abs_cell[c] += d.abs();
                frame_abs += d.abs();
                sq += d * d;
            }
            if let Some(bw) = bw {
                pct += frame_abs / k as f64 / bw * 100.0;
            }
            frames += 1;
        }
    }
    let f = frames.max(1) as f64;
    let pairs: Vec<&OnsetPair> = timings.iter().flat_map(|t| &t.onsets).collect();
    let (walking, start) = timing::onset_stats(&pairs);
    let presses: Vec<&timing::SwitchPress> = timings
        .iter()
        .filter_map(|t| t.switch.as_ref())
        .flatten()
        .collect();
    let switch = timings.iter().any(|t| t.switch.is_some()).then(|| {
        let part = |start: bool, pick: fn(&timing::SwitchPress) -> Option<f64>| {
            let sel: Vec<&&timing::SwitchPress> =
                presses.iter().filter(|p| p.start == start).collect();
            let d: Vec<f64> = sel.iter().filter_map(|p| pick(p)).collect();
            timing::stats(&d, sel.len() - d.len())
        };
        SwitchResult {
            presses: presses.len(),
            predicted_walking: part(false, |p| p.predicted_dt_s),
            predicted_start: part(true, |p| p.predicted_dt_s),
            measured_walking: part(false, |p| p.measured_dt_s),
            measured_start: part(true, |p| p.measured_dt_s),
        }
    });
    Scores {
        trials: runs.iter().map(|r| r.label()).collect(),
        frames,
        mae_n: abs_cell.iter().sum::<f64>() / (f * k.max(1) as f64),
        rmse_n: (sq / (f * k.max(1) as f64)).sqrt(),
        mae_pct_bw: (have_bw && frames > 0).then_some(pct / f),
        mae_per_cell_n: runs
            .first()
            .map(|r| r.cells.clone())
            .unwrap_or_default()
            .into_iter()
            .zip(abs_cell.iter().map(|a| a / f))
            .collect(),
        walking,
        start,
        spurious: timings.iter().map(|t| t.spurious).sum(),
        switch,
        assist: assist_error(runs, timings),
    }
}

/// Overall and per-subject scores (subjects in order of first appearance).
pub fn evaluate(runs: &[TrialRun], timings: &[TrialTiming]) -> Evaluation {
    let all_r: Vec<&TrialRun> = runs.iter().collect();
    let all_t: Vec<&TrialTiming> = timings.iter().collect();
    let mut ids: Vec<&str> = Vec::new();
    for r in runs {
        if !ids.contains(&r.subject.as_str()) {
            ids.push(&r.subject);
        }
    }
    let subjects: Vec<SubjectScores> = ids
        .iter()
        .map(|id| {
            let idx: Vec<usize> = (0..runs.len())
                .filter(|&i| runs[i].subject == *id)
                .collect();
            let r: Vec<&TrialRun> = idx.iter().map(|&i| &runs[i]).collect();
            let t: Vec<&TrialTiming> = idx.iter().map(|&i| &timings[i]).collect();
            SubjectScores {
                subject: id.to_string(),
                body_mass_kg: r[0].body_mass_kg,
                scores: scores(&r, &t),
            }
        })
        .collect();
    let maes: Vec<f64> = subjects.iter().map(|s| s.scores.mae_n).collect();
    let max_of =
        |f: fn(&SubjectScores) -> Option<f64>| subjects.iter().filter_map(f).reduce(f64::max);
    Evaluation {
        overall: scores(&all_r, &all_t),
        subject_mae_mean_n: if maes.is_empty() {
            f64::NAN
        } else {
            maes.iter().sum::<f64>() / maes.len() as f64
        },
        subject_mae_range_n: (
            maes.iter().copied().fold(f64::INFINITY, f64::min),
            maes.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        ),
        subject_walking_max_s: max_of(|s| s.scores.walking.mean_abs_s),
        subject_start_max_s: max_of(|s| s.scores.start.mean_abs_s),
        subjects,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(subject: &str, mass: Option<f64>, err: f32, frames: usize) -> TrialRun {
        TrialRun {
            subject: subject.into(),
            trial: "t01".into(),
            random: false,
            body_mass_kg: mass,
            first: 0,
            n: 1,
            s: 0,
            t: (0..frames).map(|i| i as f64 * 0.01).collect(),
            cells: vec!["left_toe".into(), "right_toe".into()],
            measured: vec![100.0; frames * 2],
            predicted: (0..frames * 2)
                .map(|i| 100.0 + if i % 2 == 0 { err } else { -err })
                .collect(),
            phases_measured: vec![[0; 2]; frames],
            phases_predicted: vec![[0; 2]; frames],
            made_at: (0..frames).collect(),
            events_measured: vec![0; frames],
            events_predicted: vec![0; frames],
            switch: None,
            mounting: Vec::new(),
        }
    }

    #[test]
    fn pooled_and_per_subject_errors() {
        let g = exo_predict::gait::G as f64;
        let runs = vec![
            run("a", Some(100.0 / g), 10.0, 100),
            run("b", Some(50.0 / g), 40.0, 300),
        ];
        let t = vec![TrialTiming::default(), TrialTiming::default()];
        let e = evaluate(&runs, &t);
        assert_eq!(e.subjects.len(), 2);
        assert!((e.subjects[0].scores.mae_n - 10.0).abs() < 1e-9);
        assert!((e.subjects[0].scores.mae_pct_bw.unwrap() - 10.0).abs() < 1e-9); // 10 N of 100 N
        assert!((e.subjects[1].scores.mae_pct_bw.unwrap() - 80.0).abs() < 1e-9);
        // pooled: frame weighted
        assert_eq!(e.overall.frames, 400);
        assert!((e.overall.mae_n - (10.0 * 100.0 + 40.0 * 300.0) / 400.0).abs() < 1e-9);
        assert!(
            (e.overall.mae_pct_bw.unwrap() - (10.0 * 100.0 + 80.0 * 300.0) / 400.0).abs() < 1e-9
        );
        assert!((e.subject_mae_mean_n - 25.0).abs() < 1e-9);
        assert_eq!(e.subject_mae_range_n, (10.0, 40.0));
        assert_eq!(e.overall.mae_per_cell_n[1].0, "right_toe");
        assert!(e.overall.switch.is_none());
        // a subject without a body mass: no pooled percentage
        let runs = vec![run("a", None, 10.0, 10), run("b", Some(70.0), 1.0, 10)];
        let e = evaluate(&runs, &t);
        assert!(e.overall.mae_pct_bw.is_none());
        assert!(e.subjects[1].scores.mae_pct_bw.is_some());
        // no predicted onset, no switch column: no window, every frame outside
        let a = &e.overall.assist;
        assert_eq!(
            (a.predicted_onset.windows, a.predicted_onset.frames),
            (0, 0)
        );
        assert_eq!(a.predicted_onset.outside_frames, 20);
        assert!(a.predicted_onset.mae_n.is_none() && a.switch.is_none());
    }

    #[test]
    fn assist_windows_pick_the_frames_after_each_trigger() {
        let g = exo_predict::gait::G as f64;
        // error 50 N in frames 20..30 and 95..100, 2 N elsewhere
        let mut r = run("a", Some(100.0 / g), 2.0, 100);
        for i in (20..30).chain(95..100) {
            r.predicted[2 * i] = 150.0;
            r.predicted[2 * i + 1] = 50.0;
        }
        // predicted onsets at 20 and 25 (overlapping windows) and 95 (cut at the end)
        for i in [20, 25, 95] {
            r.events_predicted[i] = exo_shared::payload::event::SWING_ONSET_LEFT;
        }
        let w = window_error(&[&r], &[vec![20, 95]], ASSIST_FRAMES);
        assert_eq!((w.windows, w.frames, w.outside_frames), (2, 15, 85));
        assert!((w.mae_n.unwrap() - 50.0).abs() < 1e-9);
        assert!((w.mae_pct_bw.unwrap() - 50.0).abs() < 1e-9); // 50 N of 100 N
        assert!((w.outside_mae_n.unwrap() - 2.0).abs() < 1e-9);
        // a press two frames late: frames 22..32, of which 8 at 50 N and 2 at 2 N
        let mut t = TrialTiming {
            switch: Some(vec![crate::timing::SwitchPress {
                frame: 22,
                start: false,
                predicted_dt_s: None,
                measured_dt_s: None,
            }]),
            ..TrialTiming::default()
        };
        let a = assist_error(&[&r], &[&t]);
        assert_eq!(a.window_s, 0.1);
        assert_eq!(a.predicted_onset.windows, 3);
        assert_eq!(a.predicted_onset.frames, 20); // 20..35 and 95..100
        let sw = a.switch.unwrap();
        assert_eq!((sw.windows, sw.frames), (1, 10));
        assert!((sw.mae_n.unwrap() - (8.0 * 50.0 + 2.0 * 2.0) / 10.0).abs() < 1e-9);
        t.switch = None;
        assert!(assist_error(&[&r], &[&t]).switch.is_none());
    }
}
