//! The built-in simulated subject: a deterministic, seeded gait model that drives two shank
//! IMUs and two three-cell insoles, the paper's walking protocol, and a radio model that
//! delivers the raw samples the way the wireless sensors would.
//!
//! * [`SubjectParams`]: one wearer (body mass ~ N(72.7, 11.3) kg, cadence, step length, gait
//!   style, sensor mounting, sensor biases), drawn from `(seed, index)`;
//! * [`paper_protocol`] / [`protocol`]: the trials ([`TrialPlan`]): bouts of 2..8 steps with
//!   standing pauses, half of the patterned trials starting with the right leg and half with the
//!   left, plus random trials;
//! * [`Walker`]: the continuous-time gait of one trial, the noiseless truth of every sensor at
//!   any time (see the `gait` module docs for the model); its timing is random *as it is
//!   walked* (the `warp` module: a toe-off is not known at the heel strike before it), with
//!   turns, speed changes, shuffles at starts and stops, and pauses that each stand differently;
//! * [`TrialSensors`]: what the sensors of one trial do (re-drawn per trial): IMU mounting and
//!   flips, bias drift, insole gains, creep, hysteresis, saturation, dead and stuck cells, the
//!   insole clock's offset and jitter;
//! * [`Wearer`]: the closed loop, a walker that feels the assist commands it receives
//!   ([`Wearer::on_assist`]); [`ClosedLoop`] feeds a stream's wearer from a command inbox;
//! * [`RawStream`]: [`exo_shared::ImuSample`] at 1000 Hz per shank and
//!   [`exo_shared::PlantarSample`] at 200 Hz per foot, with device clocks (offset, ±50 ppm
//!   drift), the host's estimate of the measurement time, packets, latency jitter and lost
//!   packets, in receipt order;
//! * [`trial_to_dataset`]: the same walk as 100 Hz dataset rows with the same noise and
//!   sensors; [`add_switch_column`]: the wearer's hand switch for those rows (`switch` module
//!   docs).
//!
//! What the simulator is and is not: docs/results/simulator.md.
//!
//! Without assists, everything is a pure function of the seed: same seed, same samples.

mod curve;
mod dataset;
mod gait;
mod protocol;
mod radio;
mod sensors;
mod subject;
mod switch;
#[cfg(test)]
mod tests;
#[cfg(test)]
mod tests_hard;
mod warp;
mod wearer;

pub use dataset::{FORCE_MASK, SITES, trial_to_dataset};
pub use gait::{BoutTiming, EventKind, GaitEvent, Walker};
pub use protocol::{Bout, TrialKind, TrialPlan, paper_protocol, protocol};
pub use radio::{
    ClosedLoop, DEVICES, IMU_PERIOD_NS, PLANTAR_PERIOD_NS, PLANTAR_VALID_MASK, RadioConfig,
    RawSample, RawStream,
};
pub use sensors::{
    CellFault, GAIN_ERR, INSOLE_OFFSET_S, InsoleState, MOUNT_TILT_DEG, MOUNT_YAW_DEG, Strap,
    TrialSensors,
};
pub use subject::{NOISE, SensorNoise, SubjectParams};
pub use switch::{Press, SwitchParams, add_switch_column, presses};
pub use wearer::{AssistEffect, AssistStats, Wearer};

/// Standard gravity used by the model, m/s².
pub const G: f64 = 9.81;

/// SplitMix64 finaliser.
fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Combines a seed with a key into a new seed.
pub(crate) fn mix(seed: u64, key: u64) -> u64 {
    splitmix(seed ^ splitmix(key))
}

/// FNV-1a 64 of bytes (stable across platforms and releases, unlike `std`'s hasher).
pub(crate) use exo_shared::hash::fnv1a64 as fnv1a;
