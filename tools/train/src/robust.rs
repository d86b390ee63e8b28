//! What makes training hold on real, messy walking rather than on one tidy subject:
//!
//! * [`calibrate`]: each trial's IMU calibration (sensor → segment rotation per site,
//!   [`exo_predict::align::estimate`]) — the trainer rotates every training trial into the
//!   segment frame, and the evaluation calibrates each test trial from its own IMU frames (the
//!   session calibration a wearer would do: standing plus a few steps; orientation only, no
//!   force);
//! * [`standing_load`]: a trial's quiet-standing load (the sum of its force cells while the IMUs
//!   are still), so targets of people of different weight pool (`force × reference / load`);
//! * [`toe_offs`] and [`frame_weights`]: frames near a measured toe-off (the assist instant)
//!   weigh more in the loss;
//! * [`Augment`]: random rotations, axis-sign flips (a sensor strapped on the other way), gains
//!   and IMU-to-force time shifts applied to training windows.

use exo_predict::align::{self, Rotation};
use exo_shared::payload::IMU_CHANNELS;
use rand::Rng;
use serde::Serialize;

use crate::trials::{Data, TrialData};

/// Toe force above this arms a toe-off, N (the evaluation's definition).
pub const TOE_ARM_N: f32 = 100.0;
/// A toe-off is the toe force falling through this after being armed, N.
pub const TOE_OFF_N: f32 = 50.0;

/// The IMU calibration of one trial.
#[derive(Debug, Clone)]
pub struct TrialCalibration {
    /// Per site (a site that could not be calibrated keeps the identity: its raw axes).
    pub rotations: Vec<Rotation>,
    /// Per site: whether the swing decided the axis sign ([`exo_predict::model::AlignMeta::swing_known`]).
    pub swing_known: Vec<bool>,
    /// Which sites could not be calibrated, and why.
    pub note: Option<String>,
}

/// The per-site rotations of one trial.
pub fn calibrate(data: &Data, t: &TrialData) -> TrialCalibration {
    let mut notes = Vec::new();
    let mut swing_known = Vec::new();
    let rotations = estimate_rows(&t.x, data.sites.len())
        .into_iter()
        .zip(&data.sites)
        .map(|(e, site)| match e {
            Ok(e) => {
                swing_known.push(e.sign_resolved);
                e.rotation
            }
            Err(e) => {
                notes.push(format!("{site}: {e}"));
                swing_known.push(false);
                align::IDENTITY
            }
        })
        .collect();
    let note = (!notes.is_empty()).then(|| {
        format!(
            "{}: IMU calibration kept the raw axes for {}",
            t.label(),
            notes.join("; ")
        )
    });
    TrialCalibration {
        rotations,
        swing_known,
        note,
    }
}

pub use exo_predict::session::{estimate_rows, quiet_standing_load};

/// The trial's quiet-standing load ([`quiet_standing_load`]: the median over the still frames of
/// the sum of its force cells), in the dataset's unit. `None` when the trial carries no force.
pub fn standing_load(data: &Data, t: &TrialData) -> Option<f32> {
    let no = data.n_outputs();
    let total: Vec<f32> = t.y.chunks_exact(no).map(|r| r.iter().sum()).collect();
    quiet_standing_load(&t.x, data.n_inputs(), &total)
}

/// Measured toe-offs of a trial (frame indices, both feet): the toe force (N, `unit` = the
/// dataset unit in N) falling through 50 N after being above 100 N.
pub fn toe_offs(data: &Data, t: &TrialData, unit: f32) -> Vec<usize> {
    let no = data.n_outputs();
    let mut out = Vec::new();
    for (k, name) in data.outputs.iter().enumerate() {
        if !name.ends_with("_toe") {
            continue;
        }
        let mut armed = false;
        for (i, row) in t.y.chunks_exact(no).enumerate() {
            let v = row[k] * unit;
            if v > TOE_ARM_N {
                armed = true;
            } else if armed && v < TOE_OFF_N {
                armed = false;
                out.push(i);
            }
        }
    }
    out.sort_unstable();
    out
}

/// Loss weight per frame: `1 + extra · exp(-½ (d / sigma)²)`, `d` the frames to the nearest
/// toe-off.
pub fn frame_weights(len: usize, toe_offs: &[usize], extra: f32, sigma: f32) -> Vec<f32> {
    let mut w = vec![1.0f32; len];
    if extra <= 0.0 || sigma <= 0.0 {
        return w;
    }
    let reach = (4.0 * sigma).ceil() as i64;
    for &t in toe_offs {
        for d in -reach..=reach {
            let i = t as i64 + d;
            if i < 0 || i >= len as i64 {
                continue;
            }
            let g = extra * (-0.5 * (d as f32 / sigma).powi(2)).exp();
            let slot = &mut w[i as usize];
            *slot = slot.max(1.0 + g);
        }
    }
    w
}

/// Augmentation of training windows (drawn per window and site).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Augment {
    /// Random rotation about a random axis, up to this many degrees.
    pub rot_deg: f32,
    /// Probability of a 180° turn about a random sensor axis (a sensor strapped the other
    /// way round or upside down).
    pub flip: f32,
    /// Per-channel gain `1 ± gain` (uniform).
    pub gain: f32,
    /// IMU frames shifted against the force by up to this many frames either way.
    pub shift: usize,
}

impl Default for Augment {
    fn default() -> Self {
        Self {
            rot_deg: 10.0,
            flip: 0.0,
            gain: 0.05,
            shift: 1,
        }
    }
}

impl Augment {
    pub fn none() -> Self {
        Self {
            rot_deg: 0.0,
            flip: 0.0,
            gain: 0.0,
            shift: 0,
        }
    }

    pub fn is_none(&self) -> bool {
        self.rot_deg <= 0.0 && self.flip <= 0.0 && self.gain <= 0.0 && self.shift == 0
    }

    /// One draw per site: (rotation, per-channel gains).
    pub fn draw(&self, rng: &mut impl Rng, sites: usize) -> Vec<(Rotation, [f32; IMU_CHANNELS])> {
        (0..sites)
            .map(|_| {
                let mut r = align::IDENTITY;
                if self.flip > 0.0 && rng.random::<f32>() < self.flip {
                    let mut axis = [0.0; 3];
                    axis[rng.random_range(0..3)] = 1.0;
                    r = align::axis_angle(axis, std::f64::consts::PI);
                }
                if self.rot_deg > 0.0 {
                    let axis = [
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-1.0..1.0f64),
                    ];
                    let a = (self.rot_deg as f64).to_radians() * rng.random_range(-1.0..1.0f64);
                    if axis.iter().map(|v| v * v).sum::<f64>() > 1e-6 {
                        r = align::compose(&align::axis_angle(axis, a), &r);
                    }
                }
                let mut g = [1.0f32; IMU_CHANNELS];
                if self.gain > 0.0 {
                    for v in &mut g {
                        *v = 1.0 + rng.random_range(-self.gain..self.gain);
                    }
                }
                (r, g)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn toe_off_weights_peak_at_the_event() {
        let w = frame_weights(40, &[20], 2.0, 3.0);
        assert_eq!(w[20], 3.0);
        assert!(w[17] > 1.0 && w[17] < w[19]);
        assert_eq!(w[0], 1.0);
        assert_eq!(frame_weights(5, &[2], 0.0, 3.0), vec![1.0; 5]);
    }
}
