//! How good the predictions are, scored live against the measured force.
//!
//! * **Force error**: a prediction made at frame `f` with horizon `s` is kept until the measured
//!   frame `f + s` arrives; then the absolute error of every cell present in both is added.
//! * **Assist timing**: the same [`GaitTracker`] that the predictor runs on predicted force runs
//!   here on the measured force; its swing onsets are the reference timing. Each reference
//!   onset is matched with the nearest predicted onset of the same foot (and with the nearest
//!   motor start the board reported) within [`MATCH_WINDOW_NS`]. An onset with no swing onset of
//!   either foot in the second before it is a *start of walking* (the first step after a pause)
//!   and is reported apart, as in the paper.

use exo_predict::gait::{GaitConfig, GaitTracker};
use exo_shared::payload::*;

/// Largest distance between a reference onset and the predicted one it is matched with.
pub const MATCH_WINDOW_NS: u64 = 300_000_000;
/// A swing onset with no onset in this time before it starts a walk.
pub const PAUSE_NS: u64 = 1_000_000_000;

const RING: usize = 1024;

#[derive(Clone, Copy, Default)]
struct Pending {
    target: u64,
    mask: u32,
    force: [[f32; MAX_CELLS]; FEET],
}

/// Live scoring of predictions against measurement.
pub struct Accuracy {
    pending: Vec<Pending>,
    abs_sum: f64,
    abs_n: u64,
    per_cell_sum: [[f64; MAX_CELLS]; FEET],
    per_cell_n: [[u64; MAX_CELLS]; FEET],
    window_sum: f64,
    window_n: u64,
    gait: GaitTracker,
    last_ref_onset: Option<u64>,
    /// (foot, time, start of walking)
    reference: Vec<(usize, u64, bool)>,
    predicted: Vec<(usize, u64)>,
    motor: Vec<(usize, u64)>,
    /// Latest measured toe force and the prediction made for the same instant, per foot.
    pub latest_toe: [(f32, Option<f32>); FEET],
}

/// Force error summary.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct AccuracyReport {
    /// Mean absolute error over every scored cell, N.
    pub mae_n: Option<f64>,
    /// Per foot and cell slot, N (None where not scored).
    pub mae_per_cell_n: [[Option<f64>; MAX_CELLS]; FEET],
    /// Scored cell values.
    pub scored: u64,
}

/// Timing differences against the reference (measured-force) timing.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct TimingReport {
    /// Reference swing onsets during walking / at the start of walking.
    pub reference_walking: usize,
    pub reference_start: usize,
    /// Mean |predicted − reference| of the matched onsets, s.
    pub predicted_walking_s: Option<f64>,
    pub predicted_start_s: Option<f64>,
    /// Matched predicted onsets (walking + start), and predicted onsets without a reference.
    pub matched: usize,
    pub unmatched_predicted: usize,
    /// Mean signed (motor start − reference onset), s: how early (−) or late (+) the motor
    /// actually started; and the mean absolute value.
    pub motor_signed_s: Option<f64>,
    pub motor_abs_s: Option<f64>,
    pub motor_matched: usize,
    /// How regularly the wearer walked (measured force): the coefficient of variation of the
    /// stride times while walking (consecutive measured swing onsets of a foot, neither the
    /// first of a bout, at most [`MAX_STRIDE_S`] apart), %, and how many strides. A mistimed
    /// assist disturbs the (simulated) wearer's strides: this is where it shows.
    pub stride_cv_percent: Option<f64>,
    pub strides: usize,
}

/// Longest interval between two swing onsets of a foot that counts as one stride, s.
pub const MAX_STRIDE_S: f64 = 2.0;

/// Stride times of consecutive walking onsets per foot, s.
fn stride_times(reference: &[(usize, u64, bool)]) -> Vec<f64> {
    let mut out = Vec::new();
    for foot in 0..FEET {
        let mut last: Option<u64> = None;
        for &(f, t, is_start) in reference.iter().filter(|r| r.0 == foot) {
            debug_assert_eq!(f, foot);
            if let (Some(l), false) = (last, is_start) {
                let d = t.saturating_sub(l) as f64 * 1e-9;
                if d <= MAX_STRIDE_S {
                    out.push(d);
                }
            }
            last = Some(t);
        }
    }
    out
}

fn cv_percent(v: &[f64]) -> Option<f64> {
    if v.len() < 2 {
        return None;
    }
    let m = mean(v)?;
    let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (v.len() - 1) as f64;
    (m > 0.0).then(|| 100.0 * var.sqrt() / m)
}

fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

impl Accuracy {
    pub fn new(gait: &GaitConfig) -> Result<Self, exo_predict::gait::GaitConfigError> {
        Ok(Self {
            pending: vec![Pending::default(); RING],
            abs_sum: 0.0,
            abs_n: 0,
            per_cell_sum: [[0.0; MAX_CELLS]; FEET],
            per_cell_n: [[0; MAX_CELLS]; FEET],
            window_sum: 0.0,
            window_n: 0,
            gait: GaitTracker::new(gait)?,
            last_ref_onset: None,
            reference: Vec::new(),
            predicted: Vec::new(),
            motor: Vec::new(),
            latest_toe: [(0.0, None); FEET],
        })
    }

    /// An acted-on prediction (callers pass only active, de-duplicated ones).
    pub fn prediction(&mut self, p: &Prediction) {
        let target = p.frame_index + p.horizon as u64;
        self.pending[target as usize % RING] = Pending {
            target,
            mask: p.force_mask,
            force: p.force,
        };
        for foot in 0..FEET {
            if p.events & event::swing_onset(foot) != 0 {
                self.predicted.push((foot, p.t_target_ns));
            }
        }
    }

    /// A board-reported motor start (side, host time).
    pub fn motor_start(&mut self, side: u32, t_ns: u64) {
        if (side as usize) < FEET {
            self.motor.push((side as usize, t_ns));
        }
    }

    /// A measured frame.
    pub fn frame(&mut self, f: &Frame) {
        let slot = self.pending[f.index as usize % RING];
        let scored = slot.target == f.index && slot.mask != 0;
        for foot in 0..FEET {
            self.latest_toe[foot] = (
                f.force[foot][cell::TOE],
                (scored && slot.mask & (1 << (foot * MAX_CELLS + cell::TOE)) != 0)
                    .then_some(slot.force[foot][cell::TOE]),
            );
        }
        if scored {
            let both = slot.mask & f.force_valid;
            for foot in 0..FEET {
                for c in 0..MAX_CELLS {
                    if both & (1 << (foot * MAX_CELLS + c)) != 0 {
                        let e = (slot.force[foot][c] - f.force[foot][c]).abs() as f64;
                        self.abs_sum += e;
                        self.abs_n += 1;
                        self.window_sum += e;
                        self.window_n += 1;
                        self.per_cell_sum[foot][c] += e;
                        self.per_cell_n[foot][c] += 1;
                    }
                }
            }
        }
        if f.force_valid != 0 {
            let (_, events) = self.gait.update(&f.force, f.force_valid);
            for foot in 0..FEET {
                if events & event::swing_onset(foot) != 0 {
                    let start = self
                        .last_ref_onset
                        .is_none_or(|t| f.t_frame_ns.saturating_sub(t) > PAUSE_NS);
                    self.reference.push((foot, f.t_frame_ns, start));
                    self.last_ref_onset = Some(f.t_frame_ns);
                }
            }
        }
    }

    /// Mean absolute force error since the last call, N.
    pub fn take_window_mae(&mut self) -> Option<f64> {
        let r = (self.window_n > 0).then(|| self.window_sum / self.window_n as f64);
        self.window_sum = 0.0;
        self.window_n = 0;
        r
    }

    /// Number of reference swing onsets so far.
    pub fn reference_onsets(&self) -> usize {
        self.reference.len()
    }

    pub fn force_report(&self) -> AccuracyReport {
        let mut per = [[None; MAX_CELLS]; FEET];
        for (foot, row) in per.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                let n = self.per_cell_n[foot][c];
                if n > 0 {
                    *v = Some(self.per_cell_sum[foot][c] / n as f64);
                }
            }
        }
        AccuracyReport {
            mae_n: (self.abs_n > 0).then(|| self.abs_sum / self.abs_n as f64),
            mae_per_cell_n: per,
            scored: self.abs_n,
        }
    }

    pub fn timing_report(&self) -> TimingReport {
        let nearest = |list: &[(usize, u64)], foot: usize, t: u64| -> Option<(usize, i64)> {
            list.iter()
                .enumerate()
                .filter(|(_, (f, _))| *f == foot)
                .map(|(i, (_, tp))| (i, *tp as i64 - t as i64))
                .filter(|(_, d)| d.unsigned_abs() <= MATCH_WINDOW_NS)
                .min_by_key(|(_, d)| d.unsigned_abs())
        };
        let (mut walk, mut start) = (Vec::new(), Vec::new());
        let mut used = vec![false; self.predicted.len()];
        let (mut motor_signed, mut motor_abs) = (Vec::new(), Vec::new());
        for &(foot, t, is_start) in &self.reference {
            if let Some((i, d)) = nearest(&self.predicted, foot, t) {
                used[i] = true;
                let s = d.unsigned_abs() as f64 * 1e-9;
                if is_start {
                    start.push(s)
                } else {
                    walk.push(s)
                }
            }
            if let Some((_, d)) = nearest(&self.motor, foot, t) {
                motor_signed.push(d as f64 * 1e-9);
                motor_abs.push(d.unsigned_abs() as f64 * 1e-9);
            }
        }
        let strides = stride_times(&self.reference);
        TimingReport {
            reference_walking: self.reference.iter().filter(|r| !r.2).count(),
            reference_start: self.reference.iter().filter(|r| r.2).count(),
            predicted_walking_s: mean(&walk),
            predicted_start_s: mean(&start),
            matched: walk.len() + start.len(),
            unmatched_predicted: used.iter().filter(|u| !**u).count(),
            motor_signed_s: mean(&motor_signed),
            motor_abs_s: mean(&motor_abs),
            motor_matched: motor_abs.len(),
            stride_cv_percent: cv_percent(&strides),
            strides: strides.len(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bytemuck::Zeroable;

    const MS: u64 = 1_000_000;

    fn frame(index: u64, toe_left: f32) -> Frame {
        let mut f = Frame::zeroed();
        f.index = index;
        f.t_frame_ns = index * FRAME_PERIOD_NS;
        f.force_valid = 0b111 | (0b111 << MAX_CELLS);
        f.force[0] = [0.0, 0.0, toe_left, 0.0];
        f.force[1] = [300.0, 200.0, 200.0, 0.0];
        f
    }

    #[test]
    fn force_error_is_scored_at_the_target_frame() {
        let mut a = Accuracy::new(&GaitConfig::default()).unwrap();
        let mut p = Prediction::zeroed();
        p.frame_index = 10;
        p.horizon = 20;
        p.force_mask = 1 << cell::TOE;
        p.force[0][cell::TOE] = 110.0;
        a.prediction(&p);
        a.frame(&frame(29, 100.0)); // not yet
        assert_eq!(a.force_report().scored, 0);
        a.frame(&frame(30, 100.0));
        let r = a.force_report();
        assert_eq!(r.scored, 1);
        assert_eq!(r.mae_n, Some(10.0));
        assert_eq!(a.latest_toe[0], (100.0, Some(110.0)));
    }

    #[test]
    fn stride_regularity_counts_walking_strides_only() {
        let s = 1_000_000_000u64;
        // left: a start at 0 s, strides of 1.0 and 1.2 s, a pause (3 s), a new start
        // right: strides of 1.1 s twice
        let reference = vec![
            (0, 0, true),
            (0, s, false),
            (0, s + 1_200 * MS, false),
            (0, 5 * s, true),
            (1, 500 * MS, false),
            (1, 1_600 * MS, false),
            (1, 2_700 * MS, false),
        ];
        let t = stride_times(&reference);
        assert_eq!(t.len(), 4, "{t:?}");
        let cv = cv_percent(&t).unwrap();
        // mean 1.1 s, sample sd of [1.0, 1.2, 1.1, 1.1] = 0.0816
        assert!((cv - 7.42).abs() < 0.01, "{cv}");
        assert_eq!(cv_percent(&[1.0]), None);
    }

    #[test]
    fn timing_matches_reference_onsets() {
        let mut a = Accuracy::new(&GaitConfig::default()).unwrap();
        // left foot loaded for 2 s, then unloaded: one reference onset at frame 200 (a start)
        for i in 0..200 {
            a.frame(&frame(i, 400.0));
        }
        for i in 200..260 {
            a.frame(&frame(i, 0.0));
        }
        assert_eq!(a.reference_onsets(), 1);
        let mut p = Prediction::zeroed();
        p.events = event::swing_onset(0);
        p.t_target_ns = 200 * FRAME_PERIOD_NS + 40 * MS;
        a.prediction(&p);
        a.motor_start(0, 200 * FRAME_PERIOD_NS - 10 * MS);
        let t = a.timing_report();
        assert_eq!(t.reference_start, 1);
        assert_eq!(t.matched, 1);
        assert!((t.predicted_start_s.unwrap() - 0.04).abs() < 0.011, "{t:?}");
        assert!((t.motor_signed_s.unwrap() + 0.01).abs() < 0.011, "{t:?}");
    }
}
