//! The closed loop: the simulated wearer feels the assists the controller sends.
//!
//! The paper assists at the swing onset (the predicted toe force falls to 50 N). An assist
//! whose motor starts in the push-off window of that leg (from [`EASED_BEFORE_S`] before its
//! toe-off to [`EASED_AFTER_S`] after) adds propulsion: the swing that follows is faster
//! (rate + [`EASE_RATE`] × intensity until heel strike). An assist earlier in stance pushes a
//! loaded leg: the wearer braces (rate − [`BRACE_RATE`] × intensity for 0.3 s), the shank is
//! jolted, and the next strides are irregular (step-to-step variability ×(1 + intensity) for
//! [`IRREGULAR_S`]). An assist later, in mid or late swing, jolts the swinging shank and makes the
//! next strides irregular too. An assist while standing jolts the shank. So a badly timed
//! controller shows up as worse walking: more variable strides and jolts the IMUs see.
//!
//! Changes start no earlier than the latest instant any sensor has already been sampled at:
//! the past that the sensors delivered does not change.

use exo_shared::AssistCommand;

use super::sensors::TrialSensors;
use super::{EventKind, SubjectParams, TrialPlan, Walker};

/// The push-off window of a leg around its toe-off, s.
pub const EASED_BEFORE_S: f64 = 0.10;
pub const EASED_AFTER_S: f64 = 0.05;
/// Rate added to the swing after a well-timed assist at full intensity.
pub const EASE_RATE: f64 = 0.06;
/// Rate taken off for 0.3 s by an assist pushing a loaded leg, at full intensity.
pub const BRACE_RATE: f64 = 0.08;
/// How long the strides stay irregular after a mistimed assist, s.
pub const IRREGULAR_S: f64 = 2.0;
/// An assist farther than this from any toe-off of its leg meets a standing wearer, s.
const STANDING_S: f64 = 0.6;

/// What an assist did to the wearer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum AssistEffect {
    /// In the push-off window: the swing was eased. `dt_s` = motor start − toe-off.
    Eased { dt_s: f64 },
    /// Before the window, the leg still loaded: a push the wearer braces against.
    Early { dt_s: f64 },
    /// After the window, in swing: a jolt.
    Late { dt_s: f64 },
    /// No step of that leg near: the wearer was standing.
    Standing,
    /// The command is for a time this wearer does not walk (another trial).
    Elsewhere,
}

/// Counts of [`AssistEffect`]s.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AssistStats {
    pub eased: u64,
    pub early: u64,
    pub late: u64,
    pub standing: u64,
}

impl AssistStats {
    pub(crate) fn count(&mut self, e: AssistEffect) {
        match e {
            AssistEffect::Eased { .. } => self.eased += 1,
            AssistEffect::Early { .. } => self.early += 1,
            AssistEffect::Late { .. } => self.late += 1,
            AssistEffect::Standing => self.standing += 1,
            AssistEffect::Elsewhere => {}
        }
    }
}

/// One trial walked by a subject who responds to the assists: the walk, the sensors of the
/// trial, and the host time of trial time 0.
#[derive(Debug, Clone)]
pub struct Wearer {
    walker: Walker,
    sensors: TrialSensors,
    t0_host_ns: u64,
    t_sampled: f64,
    stats: AssistStats,
}

impl Wearer {
    /// `plan` walked by `subject` (per-step variability from `seed`), starting at host time
    /// `t0_host_ns`.
    pub fn new(subject: &SubjectParams, plan: &TrialPlan, seed: u64, t0_host_ns: u64) -> Self {
        Self {
            walker: Walker::new(subject, plan, seed),
            sensors: TrialSensors::draw(seed, subject, &plan.name),
            t0_host_ns,
            t_sampled: f64::NEG_INFINITY,
            stats: AssistStats::default(),
        }
    }

    /// [`Wearer::new`] with the sensors of another trial still strapped on (a live session).
    pub fn with_sensors(
        subject: &SubjectParams,
        plan: &TrialPlan,
        seed: u64,
        t0_host_ns: u64,
        sensors: TrialSensors,
    ) -> Self {
        Self {
            sensors,
            ..Self::new(subject, plan, seed, t0_host_ns)
        }
    }

    /// The walk as it stands (events change with the assists received).
    pub fn walker(&self) -> &Walker {
        &self.walker
    }

    /// The sensors of this trial.
    pub fn sensors(&self) -> &TrialSensors {
        &self.sensors
    }

    /// The effects of the assists received so far.
    pub fn stats(&self) -> AssistStats {
        self.stats
    }

    /// Trial time of a host time, s.
    pub fn trial_time(&self, t_host_ns: u64) -> f64 {
        (t_host_ns as f64 - self.t0_host_ns as f64) * 1e-9
    }

    /// A sensor has delivered the walk up to trial time `t_s`: it cannot change any more.
    pub fn mark_sampled(&mut self, t_s: f64) {
        self.t_sampled = self.t_sampled.max(t_s);
    }

    /// The wearer feels `cmd` (the motor starts at `t_assist_ns`, or when the bytes were written
    /// if that was later); `now_ns` is the host time it is received.
    pub fn on_assist(&mut self, cmd: &AssistCommand, now_ns: u64) -> AssistEffect {
        let t_motor = self.trial_time(cmd.t_assist_ns.max(cmd.t_written_ns));
        if !(0.0..=self.walker.duration_s()).contains(&t_motor) {
            return AssistEffect::Elsewhere;
        }
        let t_eff = t_motor.max(self.trial_time(now_ns)).max(self.t_sampled);
        let foot = (cmd.side as usize).min(1);
        let k = (cmd.intensity as f64).clamp(0.0, 1.0);
        let events = self.walker.events();
        let to = events
            .iter()
            .filter(|e| e.foot == foot && e.kind == EventKind::ToeOff)
            .min_by(|a, b| (a.t_s - t_motor).abs().total_cmp(&(b.t_s - t_motor).abs()))
            .copied();
        let effect = match to {
            Some(to) if (to.t_s - t_motor).abs() <= STANDING_S => {
                let dt_s = t_motor - to.t_s;
                if (-EASED_BEFORE_S..=EASED_AFTER_S).contains(&dt_s) {
                    let hs = events
                        .iter()
                        .find(|e| {
                            e.foot == foot && e.kind == EventKind::HeelStrike && e.t_s > to.t_s
                        })
                        .map(|e| e.t_s)
                        .unwrap_or(to.t_s + 0.4);
                    if hs > t_eff {
                        self.walker.modulate(t_eff, hs, EASE_RATE * k, 1.0);
                    }
                    AssistEffect::Eased { dt_s }
                } else if dt_s < 0.0 {
                    self.walker.kick(t_eff, foot, 0.6 * k);
                    self.walker
                        .modulate(t_eff, t_eff + 0.3, -BRACE_RATE * k, 1.0);
                    self.walker
                        .modulate(t_eff, t_eff + IRREGULAR_S, 0.0, 1.0 + k);
                    AssistEffect::Early { dt_s }
                } else {
                    self.walker.kick(t_eff, foot, 0.8 * k);
                    self.walker
                        .modulate(t_eff, t_eff + IRREGULAR_S, 0.0, 1.0 + k);
                    AssistEffect::Late { dt_s }
                }
            }
            _ => {
                self.walker.kick(t_eff, foot, 0.5 * k);
                AssistEffect::Standing
            }
        };
        self.stats.count(effect);
        effect
    }
}
