//! Assist timing: predicted versus measured swing onsets (the paper's Fig. 8 and Fig. 11).
//!
//! * Onsets are the [`event::swing_onset`] events of the same [`exo_predict::gait::GaitTracker`]
//!   settings on the predicted and on the measured force of a [`TrialRun`]. Per foot, each
//!   measured onset takes the nearest unused predicted onset within ±0.3 s
//!   ([`exo_train::eval::match_events`], [`MATCH_FRAMES`]); a measured onset without one is
//!   *missed*, a predicted one left over is *spurious*.
//! * **Start of walking** ([`start_flags`]): the first swing onset (of either foot) after a pause
//!   of at least 1 s ([`PAUSE_FRAMES`]) during which the measured phase of both feet was a
//!   stance phase. Every other onset is *during walking*. The paper reports the two apart
//!   (0.055 s while walking, 0.093 s at the start).
//! * **Switch** (experiment 2): a press is a rising edge of `assist_switch`; it is classified the
//!   same way (the first press after such a pause is a start) and matched, with the same
//!   matcher, to the nearest predicted and to the nearest measured onset of either foot.
//!   [`switch_diffs`] collects the three comparisons of the paper's Fig. 12 (predicted −
//!   measured, predicted − switch, measured − switch), walking and start apart.
//! * **Statistics** ([`stats`]): n, mean and mean |Δt|, the sample standard deviation (n − 1),
//!   the quartiles of the signed Δt by linear interpolation between order statistics
//!   ([`quantile`], R's type 7), and |Δt| percentiles.

use exo_shared::payload::{FEET, event, phase};
pub use exo_train::eval::MATCH_FRAMES;
use exo_train::eval::match_events;
use serde::Serialize;

use crate::trace::TrialRun;

/// A pause of at least this many frames with both feet loaded makes the next onset a start of
/// walking (1 s at 100 Hz).
pub const PAUSE_FRAMES: usize = 100;

/// Both feet in a stance phase (heel strike, support or toe-off).
pub fn both_loaded(p: &[u32; FEET]) -> bool {
    p.iter()
        .all(|&ph| ph != phase::SWING && ph != phase::UNKNOWN)
}

/// For each event frame in `at` (ascending, indices into `phases`), whether it is a start of
/// walking: at least `pause_frames` consecutive frames before it had both feet loaded, and no
/// other event came between that pause and it. Events in the same frame share the answer.
/// `phases[i]` is the phase after frame `i`, so an event in frame `i` looks at frames `..i`.
pub fn start_flags(phases: &[[u32; FEET]], at: &[usize], pause_frames: usize) -> Vec<bool> {
    let mut flags = Vec::with_capacity(at.len());
    let (mut run, mut armed, mut k) = (0usize, false, 0usize);
    for (i, p) in phases.iter().enumerate() {
        let mut fired = false;
        while k < at.len() && at[k] <= i {
            flags.push(armed && at[k] == i);
            k += 1;
            fired = true;
        }
        if fired {
            armed = false;
            run = 0;
        }
        if both_loaded(p) {
            run += 1;
            if run >= pause_frames {
                armed = true;
            }
        } else {
            run = 0;
        }
    }
    flags.resize(at.len(), false);
    flags
}

/// One measured swing onset and the predicted onset matched to it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OnsetPair {
    pub foot: usize,
    /// Run frame indices.
    pub measured: usize,
    pub predicted: Option<usize>,
    /// Start of walking (else during walking).
    pub start: bool,
    /// predicted − measured, s.
    pub dt_s: Option<f64>,
}

/// One press of the hand switch.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SwitchPress {
    pub frame: usize,
    pub start: bool,
    /// Nearest predicted onset (either foot) within ±0.3 s: predicted − switch, s.
    pub predicted_dt_s: Option<f64>,
    /// Nearest measured onset (either foot) within ±0.3 s: measured − switch, s.
    pub measured_dt_s: Option<f64>,
}

/// The timing of one trial.
#[derive(Debug, Clone, Default, Serialize)]
pub struct TrialTiming {
    pub onsets: Vec<OnsetPair>,
    /// Predicted onsets matched to no measured one.
    pub spurious: usize,
    /// Switch presses, when the trial has the column.
    pub switch: Option<Vec<SwitchPress>>,
}

fn onset_frames(events: &[u32], bits: u32) -> Vec<usize> {
    events
        .iter()
        .enumerate()
        .filter(|(_, e)| **e & bits != 0)
        .map(|(i, _)| i)
        .collect()
}

/// Rising edges of a 0/1 column (a switch held from the first frame counts as a press there).
pub fn presses(switch: &[u8]) -> Vec<usize> {
    let mut prev = 0u8;
    let mut out = Vec::new();
    for (i, &v) in switch.iter().enumerate() {
        if v != 0 && prev == 0 {
            out.push(i);
        }
        prev = v;
    }
    out
}

fn as_i64(v: &[usize]) -> Vec<i64> {
    v.iter().map(|&x| x as i64).collect()
}

/// Matches onsets and switch presses of one run.
pub fn trial_timing(run: &TrialRun) -> TrialTiming {
    let dt = |a: usize, b: usize| run.t[a] - run.t[b];
    let both = event::swing_onset(0) | event::swing_onset(1);
    let all_measured = onset_frames(&run.events_measured, both);
    let all_starts = start_flags(&run.phases_measured, &all_measured, PAUSE_FRAMES);
    let is_start = |frame: usize| {
        all_measured
            .binary_search(&frame)
            .map(|k| all_starts[k])
            .unwrap_or(false)
    };
    let mut timing = TrialTiming::default();
    for foot in 0..FEET {
        let m = onset_frames(&run.events_measured, event::swing_onset(foot));
        let p = onset_frames(&run.events_predicted, event::swing_onset(foot));
        let mut matched: Vec<Option<usize>> = vec![None; m.len()];
        let (_, spurious) = match_events(&as_i64(&m), &as_i64(&p), |mf, pf| {
            if let Ok(k) = m.binary_search(&(mf as usize)) {
                matched[k] = Some(pf as usize);
            }
        });
        timing.spurious += spurious;
        for (k, &mf) in m.iter().enumerate() {
            timing.onsets.push(OnsetPair {
                foot,
                measured: mf,
                predicted: matched[k],
                start: is_start(mf),
                dt_s: matched[k].map(|pf| dt(pf, mf)),
            });
        }
    }
    timing.onsets.sort_by_key(|o| (o.measured, o.foot));
    if let Some(sw) = &run.switch {
        let press = presses(sw);
        let starts = start_flags(&run.phases_measured, &press, PAUSE_FRAMES);
        let all_predicted = onset_frames(&run.events_predicted, both);
        let nearest = |onsets: &[usize]| {
            let mut found: Vec<Option<usize>> = vec![None; press.len()];
            match_events(&as_i64(&press), &as_i64(onsets), |w, o| {
                if let Ok(k) = press.binary_search(&(w as usize)) {
                    found[k] = Some(o as usize);
                }
            });
            found
        };
        let pred = nearest(&all_predicted);
        let meas = nearest(&all_measured);
        timing.switch = Some(
            press
                .iter()
                .enumerate()
                .map(|(k, &w)| SwitchPress {
                    frame: w,
                    start: starts[k],
                    predicted_dt_s: pred[k].map(|o| dt(o, w)),
                    measured_dt_s: meas[k].map(|o| dt(o, w)),
                })
                .collect(),
        );
    }
    timing
}

/// Summary of signed time differences.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct TimingStats {
    /// Reference events (measured onsets or switch presses).
    pub events: usize,
    /// ... with a counterpart within ±0.3 s (the n of the statistics below).
    pub matched: usize,
    pub missed: usize,
    /// Mean |Δt|, s.
    pub mean_abs_s: Option<f64>,
    /// Mean Δt, s (negative: the predicted event comes first).
    pub mean_s: Option<f64>,
    /// Sample standard deviation of Δt (n − 1 in the denominator), s; None below 2 values.
    pub sd_s: Option<f64>,
    /// Quartiles of the signed Δt (linear interpolation between order statistics), s.
    pub q1_s: Option<f64>,
    pub median_s: Option<f64>,
    pub q3_s: Option<f64>,
    pub median_abs_s: Option<f64>,
    pub p90_abs_s: Option<f64>,
    pub max_abs_s: Option<f64>,
}

/// The `p`-quantile (0..=1) of ascending `sorted` values, linear between order statistics
/// (position `(len − 1)·p`, R's type 7); None when empty.
pub fn quantile(sorted: &[f64], p: f64) -> Option<f64> {
    let (first, last) = (sorted.first()?, sorted.last()?);
    let pos = (sorted.len() - 1) as f64 * p.clamp(0.0, 1.0);
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    let v = sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64);
    Some(v.clamp(*first, *last))
}

/// Statistics of the matched differences `diffs` (s) plus `missed` unmatched events.
pub fn stats(diffs: &[f64], missed: usize) -> TimingStats {
    let mut abs: Vec<f64> = diffs.iter().map(|d| d.abs()).collect();
    abs.sort_by(f64::total_cmp);
    let mut signed = diffs.to_vec();
    signed.sort_by(f64::total_cmp);
    let m = diffs.len();
    let q = |p: f64| (m > 0).then(|| abs[((m - 1) as f64 * p).round() as usize]);
    let mean = (m > 0).then(|| diffs.iter().sum::<f64>() / m as f64);
    let sd = mean
        .filter(|_| m > 1)
        .map(|mu| (diffs.iter().map(|d| (d - mu) * (d - mu)).sum::<f64>() / (m - 1) as f64).sqrt());
    TimingStats {
        events: m + missed,
        matched: m,
        missed,
        mean_abs_s: (m > 0).then(|| abs.iter().sum::<f64>() / m as f64),
        mean_s: mean,
        sd_s: sd,
        q1_s: quantile(&signed, 0.25),
        median_s: quantile(&signed, 0.5),
        q3_s: quantile(&signed, 0.75),
        median_abs_s: q(0.5),
        p90_abs_s: q(0.9),
        max_abs_s: abs.last().copied(),
    }
}

/// The signed differences of one comparison, walking and start of walking apart, for box
/// plots and statistics.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Diffs {
    pub walking: Vec<f64>,
    pub start: Vec<f64>,
    /// Reference events without a counterpart, walking and start.
    pub missed: (usize, usize),
}

impl Diffs {
    pub fn push(&mut self, start: bool, d: Option<f64>) {
        match (start, d) {
            (false, Some(d)) => self.walking.push(d),
            (true, Some(d)) => self.start.push(d),
            (false, None) => self.missed.0 += 1,
            (true, None) => self.missed.1 += 1,
        }
    }
    /// Walking and start statistics.
    pub fn stats(&self) -> (TimingStats, TimingStats) {
        (
            stats(&self.walking, self.missed.0),
            stats(&self.start, self.missed.1),
        )
    }
}

/// The three comparisons of experiment 2 (the paper's Fig. 12), each Δt = onset − reference:
/// predicted − measured onset (per measured onset), predicted onset − switch press and measured
/// onset − switch press (per press).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SwitchDiffs {
    pub predicted_measured: Diffs,
    pub predicted_switch: Diffs,
    pub measured_switch: Diffs,
}

/// The differences of these timings (presses only from timings with a switch column).
pub fn switch_diffs<'a>(timings: impl IntoIterator<Item = &'a TrialTiming>) -> SwitchDiffs {
    let mut d = SwitchDiffs::default();
    for t in timings {
        for o in &t.onsets {
            d.predicted_measured.push(o.start, o.dt_s);
        }
        for p in t.switch.iter().flatten() {
            d.predicted_switch.push(p.start, p.predicted_dt_s);
            d.measured_switch.push(p.start, p.measured_dt_s);
        }
    }
    d
}

/// Walking and start-of-walking statistics of onset pairs.
pub fn onset_stats(pairs: &[&OnsetPair]) -> (TimingStats, TimingStats) {
    let part = |start: bool| {
        let sel: Vec<&&OnsetPair> = pairs.iter().filter(|p| p.start == start).collect();
        let d: Vec<f64> = sel.iter().filter_map(|p| p.dt_s).collect();
        stats(&d, sel.len() - d.len())
    };
    (part(false), part(true))
}

#[cfg(test)]
mod tests {
    use super::*;
    use exo_predict::gait::{GaitConfig, GaitTracker};
    use exo_shared::payload::MAX_CELLS;

    const ALL: u32 = 0b0111 | (0b0111 << MAX_CELLS);
    const BW: f32 = 700.0;

    /// One foot over a 1 s gait cycle at `u` in [0, 1): stance 0..0.6, then swing.
    fn step(u: f32) -> [f32; MAX_CELLS] {
        if u >= 0.6 {
            return [0.0; MAX_CELLS];
        }
        let p = u / 0.6;
        let total = BW * (std::f32::consts::PI * p).sin().sqrt();
        let heel = (1.0 - p / 0.5).clamp(0.0, 1.0);
        let toe = ((p - 0.3) / 0.5).clamp(0.0, 1.0);
        let mid = (1.0 - heel - toe).max(0.0) + 0.1;
        let s = heel + mid + toe;
        [total * heel / s, total * mid / s, total * toe / s, 0.0]
    }

    fn stand(frames: usize, out: &mut Vec<[[f32; MAX_CELLS]; FEET]>) {
        out.extend(std::iter::repeat_n(
            [[BW * 0.2, BW * 0.15, BW * 0.15, 0.0]; FEET],
            frames,
        ));
    }

    /// `cycles` gait cycles, the left foot lifting first: it starts at the end of its stance.
    fn walk(cycles: usize, out: &mut Vec<[[f32; MAX_CELLS]; FEET]>) {
        for i in 0..cycles * 100 {
            let u = i as f32 / 100.0;
            out.push([step((u + 0.5).fract()), step(u.fract())]);
        }
    }

    fn phases_and_onsets(frames: &[[[f32; MAX_CELLS]; FEET]]) -> (Vec<[u32; FEET]>, Vec<usize>) {
        let mut tr = GaitTracker::new(&GaitConfig::default()).unwrap();
        let mut phases = Vec::new();
        let mut onsets = Vec::new();
        for (i, f) in frames.iter().enumerate() {
            let (p, e) = tr.update(f, ALL);
            phases.push(p);
            if e & (event::SWING_ONSET_LEFT | event::SWING_ONSET_RIGHT) != 0 {
                onsets.push(i);
            }
        }
        (phases, onsets)
    }

    #[test]
    fn start_of_walking_on_a_hand_made_trace() {
        // 1.5 s standing, 3 cycles walking, 0.6 s standing (too short a pause), 2 cycles,
        // 1.2 s standing, 2 cycles.
        let mut f = Vec::new();
        stand(150, &mut f);
        let bout1 = f.len();
        walk(3, &mut f);
        stand(60, &mut f);
        let bout2 = f.len();
        walk(2, &mut f);
        stand(120, &mut f);
        let bout3 = f.len();
        walk(2, &mut f);
        let (phases, onsets) = phases_and_onsets(&f);
        let starts = start_flags(&phases, &onsets, PAUSE_FRAMES);
        let start_frames: Vec<usize> = onsets
            .iter()
            .zip(&starts)
            .filter(|(_, s)| **s)
            .map(|(o, _)| *o)
            .collect();
        // exactly two starts: the first onset of bout 1 and of bout 3
        assert_eq!(start_frames.len(), 2, "onsets {onsets:?} starts {starts:?}");
        let first_after = |from: usize| *onsets.iter().find(|&&o| o >= from).unwrap();
        assert_eq!(start_frames[0], first_after(bout1));
        assert_eq!(start_frames[1], first_after(bout3));
        // the left foot lifts first, within the first half cycle of its bout
        assert!(start_frames[0] - bout1 < 50, "{start_frames:?}");
        // the first onset of bout 2 (after 0.6 s) is a walking onset
        let b2 = first_after(bout2);
        assert!(!starts[onsets.iter().position(|&o| o == b2).unwrap()]);
        // and there are many walking onsets
        assert!(starts.iter().filter(|s| !**s).count() >= 8, "{onsets:?}");
    }

    #[test]
    fn start_flags_edge_cases() {
        let st = [phase::SUPPORT; FEET];
        let sw = [phase::SWING, phase::SUPPORT];
        // exactly 100 frames loaded, event in frame 100: a start; 99: not
        let mut p = vec![st; 100];
        p.push(sw);
        assert_eq!(start_flags(&p, &[100], 100), [true]);
        let mut p = vec![st; 99];
        p.push(sw);
        assert_eq!(start_flags(&p, &[99], 100), [false]);
        // two events in the same frame share the answer, the next one is not a start
        let mut p = vec![st; 120];
        p.extend([sw; 5]);
        assert_eq!(start_flags(&p, &[120, 120, 123], 100), [true, true, false]);
        // an event disarms even while both feet stay loaded (a switch press while standing):
        // the next one needs a fresh full pause
        let p = vec![st; 400];
        assert_eq!(start_flags(&p, &[150, 200, 360], 100), [true, false, true]);
        // unknown phases do not count as loaded; events past the end are not starts
        let mut p = vec![[phase::UNKNOWN; FEET]; 200];
        p.push(sw);
        assert_eq!(start_flags(&p, &[200, 999], 100), [false, false]);
    }

    #[test]
    fn a_known_switch_offset_is_recovered() {
        // two bouts; the wearer presses 10 or 14 frames (alternately) before every measured
        // onset and holds 5 frames; the prediction is the measured events 3 frames late
        let mut f = Vec::new();
        stand(150, &mut f);
        walk(4, &mut f);
        stand(150, &mut f);
        walk(3, &mut f);
        let (phases, onsets) = phases_and_onsets(&f);
        let mut tr = GaitTracker::new(&GaitConfig::default()).unwrap();
        let events: Vec<u32> = f.iter().map(|x| tr.update(x, ALL).1).collect();
        let mut predicted = vec![0u32; f.len()];
        for (i, &e) in events.iter().enumerate().take(f.len() - 3) {
            predicted[i + 3] |= e;
        }
        let mut switch = vec![0u8; f.len()];
        let lead: Vec<usize> = (0..onsets.len()).map(|k| 10 + 4 * (k % 2)).collect();
        for (&o, &l) in onsets.iter().zip(&lead) {
            switch[o - l..o - l + 5].fill(1);
        }
        let run = TrialRun {
            subject: "s01".into(),
            trial: "t01".into(),
            random: false,
            body_mass_kg: None,
            first: 0,
            n: 1,
            s: 0,
            t: (0..f.len()).map(|i| i as f64 * 0.01).collect(),
            cells: vec![],
            measured: vec![],
            predicted: vec![],
            phases_predicted: vec![[0; FEET]; phases.len()],
            made_at: (0..phases.len()).collect(),
            phases_measured: phases,
            events_measured: events,
            events_predicted: predicted,
            switch: Some(switch),
            mounting: Vec::new(),
        };
        let tt = trial_timing(&run);
        let d = switch_diffs([&tt]);
        // the truth, per onset: measured − switch = lead, predicted − switch = lead + 0.03
        let truth: Vec<f64> = lead.iter().map(|&l| l as f64 * 0.01).collect();
        let starts = start_flags(&run.phases_measured, &onsets, PAUSE_FRAMES);
        assert_eq!(starts.iter().filter(|s| **s).count(), 2);
        let pick = |start: bool| -> Vec<f64> {
            truth
                .iter()
                .zip(&starts)
                .filter(|(_, s)| **s == start)
                .map(|(t, _)| *t)
                .collect()
        };
        let (tw, ts) = (pick(false), pick(true));
        assert_eq!(d.measured_switch.missed, (0, 0));
        assert_eq!(d.measured_switch.walking.len(), tw.len());
        assert_eq!(d.measured_switch.start.len(), 2);
        let (mw, ms) = d.measured_switch.stats();
        let (pw, ps) = d.predicted_switch.stats();
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let sd = |v: &[f64]| {
            let m = mean(v);
            (v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (v.len() - 1) as f64).sqrt()
        };
        let close = |a: Option<f64>, b: f64| assert!((a.unwrap() - b).abs() < 1e-9, "{a:?} {b}");
        close(mw.mean_s, mean(&tw));
        close(mw.sd_s, sd(&tw));
        close(pw.mean_s, mean(&tw) + 0.03);
        close(pw.sd_s, sd(&tw));
        close(ms.mean_s, mean(&ts));
        close(ps.mean_s, mean(&ts) + 0.03);
        // quartiles of a two-valued sample: the smaller, the middle, the larger
        close(mw.q1_s, 0.10);
        close(mw.q3_s, 0.14);
        let mut sorted = tw.clone();
        sorted.sort_by(f64::total_cmp);
        close(mw.median_s, quantile(&sorted, 0.5).unwrap());
        assert_eq!(mw.matched, tw.len());
        // predicted − measured: 0.03 everywhere, no spread
        let (w, st) = d.predicted_measured.stats();
        close(w.mean_s, 0.03);
        close(w.median_s, 0.03);
        close(w.sd_s, 0.0);
        close(st.mean_s, 0.03);
        assert_eq!(w.matched + st.matched, onsets.len());
    }

    #[test]
    fn quantiles_interpolate() {
        let v = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(quantile(&v, 0.25), Some(1.75));
        assert_eq!(quantile(&v, 0.5), Some(2.5));
        assert_eq!(quantile(&v, 1.0), Some(4.0));
        assert_eq!(quantile(&[7.0], 0.75), Some(7.0));
        assert_eq!(quantile(&[], 0.5), None);
        let s = stats(&[0.2], 0);
        assert_eq!((s.sd_s, s.median_s), (None, Some(0.2)));
    }

    #[test]
    fn presses_are_rising_edges() {
        assert_eq!(presses(&[0, 1, 1, 0, 0, 1, 0, 1]), [1, 5, 7]);
        assert_eq!(presses(&[1, 1, 0]), [0]);
        assert!(presses(&[0, 0]).is_empty());
    }

    #[test]
    fn stats_of_differences() {
        let s = stats(&[0.01, -0.03, 0.02, -0.10], 2);
        assert_eq!((s.events, s.matched, s.missed), (6, 4, 2));
        assert!((s.mean_abs_s.unwrap() - 0.04).abs() < 1e-12);
        assert!((s.mean_s.unwrap() + 0.025).abs() < 1e-12);
        assert_eq!(s.max_abs_s, Some(0.10));
        assert_eq!(s.median_abs_s, Some(0.03)); // sorted |d|: .01 .02 .03 .10, index round(1.5)
        let e = stats(&[], 3);
        assert_eq!((e.events, e.mean_abs_s, e.max_abs_s), (3, None, None));
    }

    #[test]
    fn trial_timing_pairs_and_switch() {
        let mut f = Vec::new();
        stand(150, &mut f);
        walk(3, &mut f);
        let (phases, onsets) = phases_and_onsets(&f);
        let mut tr = GaitTracker::new(&GaitConfig::default()).unwrap();
        let events: Vec<u32> = f.iter().map(|x| tr.update(x, ALL).1).collect();
        // the prediction: the same events 4 frames late, one dropped, one extra
        let mut predicted = vec![0u32; f.len()];
        for (i, &e) in events.iter().enumerate() {
            if i + 4 < f.len() && i != onsets[2] {
                predicted[i + 4] |= e;
            }
        }
        predicted[10] |= event::SWING_ONSET_RIGHT;
        let mut switch = vec![0u8; f.len()];
        for &o in &onsets[..2] {
            switch[o - 10..o - 5].fill(1);
        }
        let run = TrialRun {
            subject: "s01".into(),
            trial: "t01".into(),
            random: false,
            body_mass_kg: Some(70.0),
            first: 0,
            n: 1,
            s: 0,
            t: (0..f.len()).map(|i| i as f64 * 0.01).collect(),
            cells: vec![],
            measured: vec![],
            predicted: vec![],
            phases_predicted: vec![[0; FEET]; phases.len()],
            made_at: (0..phases.len()).collect(),
            phases_measured: phases,
            events_measured: events,
            events_predicted: predicted,
            switch: Some(switch),
            mounting: Vec::new(),
        };
        let tt = trial_timing(&run);
        assert_eq!(tt.onsets.len(), onsets.len());
        assert_eq!(tt.spurious, 1);
        let missed: Vec<&OnsetPair> = tt.onsets.iter().filter(|o| o.predicted.is_none()).collect();
        assert_eq!(missed.len(), 1);
        assert_eq!(missed[0].measured, onsets[2]);
        for o in tt.onsets.iter().filter(|o| o.predicted.is_some()) {
            assert!((o.dt_s.unwrap() - 0.04).abs() < 1e-9);
        }
        assert!(tt.onsets[0].start && tt.onsets[1..].iter().all(|o| !o.start));
        let (walking, start) = onset_stats(&tt.onsets.iter().collect::<Vec<_>>());
        assert_eq!((start.matched, start.missed), (1, 0));
        assert_eq!(walking.missed, 1);
        let sw = tt.switch.unwrap();
        assert_eq!(sw.len(), 2);
        assert!(sw[0].start && !sw[1].start);
        assert!((sw[0].measured_dt_s.unwrap() - 0.10).abs() < 1e-9);
        assert!((sw[0].predicted_dt_s.unwrap() - 0.14).abs() < 1e-9);
    }
}
