//! The simulated wearer's hand switch: the `assist_switch` column of the paper's second
//! experiment, where the subjects held switches and pressed them "when they would like to be
//! assisted", ahead of the swing to make up for the exoskeleton's delay.
//!
//! # Model
//! The wearer aims a press at each of their own toe-offs (both feet: the paper's subjects held
//! two switches; the column is their OR). A press at a toe-off at `t_TO` starts at
//! `t_TO − lead`, with `lead ~ N(lead_s, sd_s)` while walking; on the first step of a bout (no
//! rhythm to anticipate yet) `lead ~ N(lead_s + start_extra_lead_s, start_sd_factor · sd_s)`.
//! The press is held `hold ~ N(hold_s, 0.03 s)` (0.06..0.3 s) and released at least 20 ms
//! before the next press, so two presses never merge into one. A press is forgotten with
//! probability `miss_rate`.
//!
//! The paper gives no number for the press timing. The choices here, per subject:
//! * `lead_s ~ N(0.10, 0.03)` s (0.03..0.20): about the exoskeleton's measured delay
//!   `t_dm + t_dr ≈ 0.1 s`, which the wearers learn to press ahead of;
//! * `sd_s ~ N(0.05, 0.01)` s (0.03..0.08): the spread of a person tapping along with a rhythm
//!   they anticipate (a few tens of milliseconds);
//! * `start_extra_lead_s ~ N(0.05, 0.02)` s (0..0.12) and `start_sd_factor = 1.5`: at the start
//!   of walking the press follows the wearer's own decision to go, earlier and less regular;
//! * `hold_s = 0.15` s, `miss_rate = 0.02`.
//!
//! The switch draws from its own random stream: a trial with the column has exactly the same
//! IMU and force values as the same trial without it.

use std::collections::BTreeMap;

use exo_shared::dataset::{FRAME_RATE_HZ, Trial};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::{EventKind, SubjectParams, TrialPlan, Walker, fnv1a, mix};

/// How one simulated wearer presses the hand switch (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SwitchParams {
    /// Mean time from the press to the toe-off it is meant for, while walking, s.
    pub lead_s: f64,
    /// Standard deviation of that time, s.
    pub sd_s: f64,
    /// Extra mean lead on the first step of a bout, s.
    pub start_extra_lead_s: f64,
    /// Spread on the first step of a bout, as a multiple of `sd_s`.
    pub start_sd_factor: f64,
    /// Mean time the switch is held down, s.
    pub hold_s: f64,
    /// Probability that a press is forgotten.
    pub miss_rate: f64,
}

/// Spread of the hold time, s.
const HOLD_SD_S: f64 = 0.03;
/// The switch is up at least this long between two presses, s.
const MIN_GAP_S: f64 = 0.02;

fn normal(rng: &mut ChaCha8Rng, mean: f64, sd: f64, lo: f64, hi: f64) -> f64 {
    Normal::new(mean, sd)
        .map(|d| d.sample(rng))
        .unwrap_or(mean)
        .clamp(lo, hi)
}

impl SwitchParams {
    /// The switch behaviour of `subject` (a pure function of its seed key).
    pub fn generate(subject: &SubjectParams) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(mix(subject.key, 0x5717_C400));
        let r = &mut rng;
        Self {
            lead_s: normal(r, 0.10, 0.03, 0.03, 0.20),
            sd_s: normal(r, 0.05, 0.01, 0.03, 0.08),
            start_extra_lead_s: normal(r, 0.05, 0.02, 0.0, 0.12),
            start_sd_factor: 1.5,
            hold_s: 0.15,
            miss_rate: 0.02,
        }
    }

    /// The parameters as text, for the `notes` of `dataset.toml`.
    pub fn notes(&self) -> BTreeMap<String, String> {
        let mut n = BTreeMap::new();
        n.insert("switch_lead_s".into(), format!("{:.3}", self.lead_s));
        n.insert("switch_sd_s".into(), format!("{:.3}", self.sd_s));
        n.insert(
            "switch_start_extra_lead_s".into(),
            format!("{:.3}", self.start_extra_lead_s),
        );
        n.insert(
            "switch_start_sd_factor".into(),
            format!("{}", self.start_sd_factor),
        );
        n.insert("switch_hold_s".into(), format!("{}", self.hold_s));
        n.insert("switch_miss_rate".into(), format!("{}", self.miss_rate));
        n
    }
}

/// One press of the switch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Press {
    /// Switch down and up, trial time, s.
    pub down_s: f64,
    pub up_s: f64,
    /// The toe-off it was meant for, s, and its foot.
    pub toe_off_s: f64,
    pub foot: usize,
    /// Meant for the first step of a bout.
    pub start: bool,
}

/// The presses of one walked trial, in time order (`seed` is the dataset seed).
pub fn presses(
    walker: &Walker,
    subject: &SubjectParams,
    plan: &TrialPlan,
    params: &SwitchParams,
    seed: u64,
) -> Vec<Press> {
    let mut rng = ChaCha8Rng::seed_from_u64(mix(
        mix(mix(seed, subject.key), fnv1a(plan.name.as_bytes())),
        0x0057_17C4,
    ));
    let mut out: Vec<Press> = Vec::new();
    for e in walker
        .events()
        .iter()
        .filter(|e| e.kind == EventKind::ToeOff)
    {
        let start = e.step == 0;
        let (mean, sd) = if start {
            (
                params.lead_s + params.start_extra_lead_s,
                params.sd_s * params.start_sd_factor,
            )
        } else {
            (params.lead_s, params.sd_s)
        };
        // every draw happens whether or not the press is kept, so one forgotten press does
        // not shift the others
        let lead = normal(&mut rng, mean, sd, mean - 3.0 * sd, mean + 3.0 * sd);
        let hold = normal(&mut rng, params.hold_s, HOLD_SD_S, 0.06, 0.30);
        let forgotten = rng.random::<f64>() < params.miss_rate;
        if forgotten {
            continue;
        }
        out.push(Press {
            down_s: (e.t_s - lead).max(0.0),
            up_s: (e.t_s - lead).max(0.0) + hold,
            toe_off_s: e.t_s,
            foot: e.foot,
            start,
        });
    }
    out.sort_by(|a, b| a.down_s.total_cmp(&b.down_s));
    // release before the next press; drop a press that would start before the last one ends
    let mut kept: Vec<Press> = Vec::with_capacity(out.len());
    for p in out {
        if let Some(last) = kept.last_mut() {
            if p.down_s < last.down_s + MIN_GAP_S + 1.0 / FRAME_RATE_HZ {
                continue;
            }
            last.up_s = last.up_s.min(p.down_s - MIN_GAP_S);
        }
        kept.push(p);
    }
    kept
}

/// Adds the `assist_switch` column to a trial of `plan` made by
/// [`super::trial_to_dataset`]`(subject, plan, seed)`: row `k` (t = k / 100 s) reads 1 while
/// the switch is down. Returns the presses.
pub fn add_switch_column(
    trial: &mut Trial,
    subject: &SubjectParams,
    plan: &TrialPlan,
    seed: u64,
) -> Vec<Press> {
    let walker = Walker::new(subject, plan, seed);
    let params = SwitchParams::generate(subject);
    let ps = presses(&walker, subject, plan, &params, seed);
    let mut column = vec![0u8; trial.t.len()];
    for p in &ps {
        let a = (p.down_s * FRAME_RATE_HZ).ceil().max(0.0) as usize;
        let b = (p.up_s * FRAME_RATE_HZ).ceil().max(0.0) as usize;
        let (a, b) = (a.min(column.len()), b.min(column.len()));
        column[a..b].fill(1);
    }
    trial.assist_switch = Some(column);
    ps
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::{paper_protocol, trial_to_dataset};

    fn mean(v: &[f64]) -> f64 {
        v.iter().sum::<f64>() / v.len() as f64
    }

    #[test]
    fn presses_lead_the_toe_offs_as_drawn() {
        let (mut walk, mut start) = (Vec::new(), Vec::new());
        let (mut toe_offs, mut kept) = (0usize, 0usize);
        for i in 0..3 {
            let s = SubjectParams::generate(7, i);
            let params = SwitchParams::generate(&s);
            assert!((0.03..=0.20).contains(&params.lead_s), "{params:?}");
            assert!((0.03..=0.08).contains(&params.sd_s), "{params:?}");
            for plan in paper_protocol(7, &s) {
                let w = Walker::new(&s, &plan, 7);
                toe_offs += w
                    .events()
                    .iter()
                    .filter(|e| e.kind == EventKind::ToeOff)
                    .count();
                let ps = presses(&w, &s, &plan, &params, 7);
                kept += ps.len();
                for (k, p) in ps.iter().enumerate() {
                    assert!(p.up_s > p.down_s, "{p:?}");
                    if let Some(next) = ps.get(k + 1) {
                        assert!(next.down_s - p.up_s >= MIN_GAP_S - 1e-12, "{p:?} {next:?}");
                    }
                    let lead = p.toe_off_s - p.down_s;
                    if p.start {
                        start.push(lead - params.lead_s - params.start_extra_lead_s);
                    } else {
                        walk.push(lead - params.lead_s);
                    }
                }
            }
        }
        // about 2 % forgotten (or merged)
        assert!(
            kept < toe_offs && kept as f64 > 0.9 * toe_offs as f64,
            "{kept}/{toe_offs}"
        );
        // the leads scatter around each subject's mean: residuals centred, sd 0.03..0.08
        assert!(
            walk.len() > 300 && start.len() > 50,
            "{} {}",
            walk.len(),
            start.len()
        );
        assert!(mean(&walk).abs() < 0.01, "{}", mean(&walk));
        assert!(mean(&start).abs() < 0.03, "{}", mean(&start));
        let sd = (walk.iter().map(|x| x * x).sum::<f64>() / walk.len() as f64).sqrt();
        assert!((0.03..0.08).contains(&sd), "{sd}");
    }

    #[test]
    fn the_column_marks_each_press_and_leaves_the_rest_alone() {
        let s = SubjectParams::generate(3, 1);
        let plan = &paper_protocol(3, &s)[2];
        let plain = trial_to_dataset(&s, plan, 3);
        let mut t = plain.clone();
        let ps = add_switch_column(&mut t, &s, plan, 3);
        let col = t.assist_switch.as_ref().unwrap();
        assert_eq!(col.len(), t.len());
        // one rising edge per press, at the first row at or after the press
        let rises: Vec<usize> = (0..col.len())
            .filter(|&k| col[k] == 1 && (k == 0 || col[k - 1] == 0))
            .collect();
        assert_eq!(rises.len(), ps.len());
        for (k, p) in rises.iter().zip(&ps) {
            assert!(
                (t.t[*k] - p.down_s) >= 0.0 && (t.t[*k] - p.down_s) < 0.01,
                "{p:?}"
            );
        }
        // the other columns are those of the trial without the switch, and it is deterministic
        assert_eq!(
            (&t.t, &t.imu, &t.force),
            (&plain.t, &plain.imu, &plain.force)
        );
        let mut again = plain.clone();
        add_switch_column(&mut again, &s, plan, 3);
        assert_eq!(again.assist_switch, t.assist_switch);
        assert!(t.header().last().is_some_and(|h| h == "assist_switch"));
    }
}
