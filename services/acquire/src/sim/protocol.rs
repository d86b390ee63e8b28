//! The paper's walking protocol: trials made of bouts of steps separated by standing pauses.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::gait::nominal_bout_s;
use super::{SubjectParams, mix};

/// How the bouts of a trial are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrialKind {
    /// Bouts of 2..8 steps in a fixed cycle, all starting with the same leg, pauses 1.5–4 s.
    Patterned,
    /// Random step counts, starting legs, speeds and pauses.
    Random,
}

/// One bout: from quiet standing, a weight shift, `steps` steps starting with `start_leg`, and
/// back to quiet standing with the feet side by side.
#[derive(Debug, Clone, PartialEq)]
pub struct Bout {
    /// Trial time the weight shift starts, s.
    pub t_start_s: f64,
    /// Number of steps (each one foot's swing), at least 2: the first and the last are half steps
    /// (from and to feet side by side).
    pub steps: u32,
    /// Leg of the first step: 0 = left, 1 = right.
    pub start_leg: usize,
    /// Walking speed factor (1 = the subject's normal speed).
    pub speed: f64,
}

/// One trial of the protocol.
#[derive(Debug, Clone, PartialEq)]
pub struct TrialPlan {
    /// `t01`, `t02`, …
    pub name: String,
    pub kind: TrialKind,
    /// Length of the trial, s (standing before the first and after the last bout).
    pub duration_s: f64,
    /// The bouts in time order.
    pub bouts: Vec<Bout>,
}

impl TrialPlan {
    /// Leg of the first step of the first bout, if any.
    pub fn first_leg(&self) -> Option<usize> {
        self.bouts.first().map(|b| b.start_leg)
    }

    /// Total number of steps.
    pub fn steps(&self) -> u32 {
        self.bouts.iter().map(|b| b.steps).sum()
    }
}

/// The paper's protocol for one subject: 10 trials of 30 s, 8 patterned (half starting with the
/// right leg, half with the left) then 2 random.
pub fn paper_protocol(seed: u64, subject: &SubjectParams) -> Vec<TrialPlan> {
    protocol(seed, subject, 10, 30.0)
}

/// `trials` trials of `duration_s`: the first 80 % patterned (alternating right, left, right, …
/// as starting leg), the rest (20 %, rounded) random. Deterministic from (seed, subject).
pub fn protocol(
    seed: u64,
    subject: &SubjectParams,
    trials: usize,
    duration_s: f64,
) -> Vec<TrialPlan> {
    let n_random = ((trials as f64) * 0.2).round() as usize;
    let n_random = if trials >= 2 { n_random.max(1) } else { 0 };
    let n_pat = trials - n_random;
    let mut out = Vec::with_capacity(trials);
    for i in 0..trials {
        let mut rng = ChaCha8Rng::seed_from_u64(mix(mix(seed, subject.key), 0x9807 + i as u64));
        let name = format!("t{:02}", i + 1);
        let plan = if i < n_pat {
            let leg = if i % 2 == 0 { 1 } else { 0 };
            patterned(&mut rng, subject, name, duration_s, leg, i)
        } else {
            random(&mut rng, subject, name, duration_s)
        };
        out.push(plan);
    }
    out
}

const END_STANDING_S: f64 = 1.2;

fn patterned(
    rng: &mut ChaCha8Rng,
    subject: &SubjectParams,
    name: String,
    duration_s: f64,
    leg: usize,
    trial: usize,
) -> TrialPlan {
    let mut bouts = Vec::new();
    let trial_speed = 1.0 + rng.random_range(-0.05..0.05);
    let mut t = rng.random_range(1.0..2.5);
    let mut steps = 2 + (trial * 3) % 7; // cycle 2..8 from a per-trial offset
    loop {
        let speed = trial_speed * (1.0 + rng.random_range(-0.03..0.03));
        let n = steps as u32;
        let len = nominal_bout_s(subject, n, speed);
        if t + len > duration_s - END_STANDING_S {
            // a shorter bout may still fit
            if n > 2 && t + nominal_bout_s(subject, 2, speed) <= duration_s - END_STANDING_S {
                steps = 2;
                continue;
            }
            break;
        }
        bouts.push(Bout {
            t_start_s: t,
            steps: n,
            start_leg: leg,
            speed,
        });
        t += len + rng.random_range(1.5..4.0);
        steps = if steps >= 8 { 2 } else { steps + 1 };
    }
    TrialPlan {
        name,
        kind: TrialKind::Patterned,
        duration_s,
        bouts,
    }
}

fn random(
    rng: &mut ChaCha8Rng,
    subject: &SubjectParams,
    name: String,
    duration_s: f64,
) -> TrialPlan {
    let mut bouts = Vec::new();
    let mut t = rng.random_range(0.8..2.5);
    let mut tries = 0;
    loop {
        let n: u32 = rng.random_range(2..=10);
        let speed = rng.random_range(0.8..1.25);
        let leg = rng.random_range(0..2usize);
        let len = nominal_bout_s(subject, n, speed);
        if t + len > duration_s - END_STANDING_S {
            tries += 1;
            if tries > 8 {
                break;
            }
            continue;
        }
        bouts.push(Bout {
            t_start_s: t,
            steps: n,
            start_leg: leg,
            speed,
        });
        t += len + rng.random_range(0.6..4.0);
    }
    TrialPlan {
        name,
        kind: TrialKind::Random,
        duration_s,
        bouts,
    }
}
