//! Per-subject parameters of the simulated wearer and of the sensors they wear, drawn around
//! the paper's subjects (nine healthy males, 72.7 ± 11.3 kg).

use std::collections::BTreeMap;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::{G, mix};

/// White noise of the simulated sensors (the same in the live stream and in the dataset).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorNoise {
    /// Accelerometer white noise, m/s² (standard deviation per sample and axis).
    pub acc: f64,
    /// Gyroscope white noise, rad/s.
    pub gyr: f64,
    /// Insole cell noise, N (readings are then clamped at zero: never negative).
    pub force: f64,
}

/// Noise levels of the simulated TSND151-like IMUs and three-cell insoles.
pub const NOISE: SensorNoise = SensorNoise {
    acc: 0.06,
    gyr: 0.012,
    force: 3.0,
};

/// One simulated subject: body, gait style, sensor mounting and sensor biases. Everything is
/// drawn from `(seed, index)` by [`SubjectParams::generate`].
#[derive(Debug, Clone, PartialEq)]
pub struct SubjectParams {
    /// `s01`, `s02`, … (index + 1).
    pub id: String,
    /// Position in the dataset (0-based).
    pub index: usize,
    /// Seed key of this subject (everything random about its walks derives from it).
    pub key: u64,
    /// Body mass, kg: N(72.7, 11.3) clamped to 45..110.
    pub body_mass_kg: f64,
    /// Steps per minute at normal speed.
    pub cadence_spm: f64,
    /// Step length at normal speed, m (foot ahead of the other foot at heel strike).
    pub step_length_m: f64,
    /// Swing time / stride time.
    pub swing_fraction: f64,
    /// Mean time from the start of the weight shift to the first toe-off of a bout, s.
    pub apa_s: f64,
    /// Per-step timing variability (coefficient of variation).
    pub step_cv: f64,
    /// Shank inclination at toe-off of a full step, degrees (knee ahead of the ankle).
    pub shank_to_deg: f64,
    /// Backward shank inclination at heel strike of a full step, degrees.
    pub shank_hs_deg: f64,
    /// Shank inclination in quiet standing, per side (left, right), degrees.
    pub stand_tilt_deg: [f64; 2],
    /// Lateral lean of the body over the stance foot in walking, degrees.
    pub lateral_lean_deg: f64,
    /// Oscillation of the vertical ground reaction in walking, fraction of body weight.
    pub load_dyn: f64,
    /// Share of body weight on the left foot in quiet standing.
    pub stand_share_left: f64,
    /// Standing load fractions heel, mid, toe per foot (each sums to 1).
    pub stand_cells: [[f64; 3]; 2],
    /// Weight of the mid cell during roll-over, per foot.
    pub mid_weight: [f64; 2],
    /// Roll-over progress where the heel is unloaded, per foot.
    pub heel_end: [f64; 2],
    /// Roll-over progress where the toe starts to load, per foot.
    pub toe_start: [f64; 2],
    /// Distance of the IMU above the ankle joint, m, per shank.
    pub sensor_height_m: [f64; 2],
    /// Mounting rotation of each IMU on its shank: roll, pitch, yaw, degrees.
    pub mount_deg: [[f64; 3]; 2],
    /// Heel-strike impact acceleration at the sensor, m/s² (normal speed, full step).
    pub impact_ms2: f64,
    /// Accelerometer bias per IMU, m/s².
    pub acc_bias: [[f64; 3]; 2],
    /// Gyroscope bias per IMU, rad/s.
    pub gyr_bias: [[f64; 3]; 2],
}

fn normal(rng: &mut ChaCha8Rng, mean: f64, sd: f64, lo: f64, hi: f64) -> f64 {
    Normal::new(mean, sd)
        .map(|d| d.sample(rng))
        .unwrap_or(mean)
        .clamp(lo, hi)
}

impl SubjectParams {
    /// The subject `index` (0-based) of the dataset made with `seed`.
    pub fn generate(seed: u64, index: usize) -> Self {
        let key = mix(mix(seed, 0x005B_1EC7), index as u64);
        let mut rng = ChaCha8Rng::seed_from_u64(key);
        let r = &mut rng;
        let body_mass_kg = normal(r, 72.7, 11.3, 45.0, 110.0);
        let cadence_spm = normal(r, 108.0, 6.0, 92.0, 124.0);
        let step_length_m = normal(r, 0.66, 0.05, 0.52, 0.80);
        let swing_fraction = normal(r, 0.385, 0.012, 0.35, 0.42);
        let apa_s = normal(r, 0.30, 0.035, 0.23, 0.37);
        let step_cv = normal(r, 0.025, 0.006, 0.012, 0.04);
        let shank_to_deg = normal(r, 29.0, 2.5, 23.0, 35.0);
        let shank_hs_deg = normal(r, 16.0, 2.0, 11.0, 21.0);
        let tilt = normal(r, 2.0, 1.2, -1.0, 5.0);
        let stand_tilt_deg = [
            tilt + normal(r, 0.0, 0.5, -1.0, 1.0),
            tilt + normal(r, 0.0, 0.5, -1.0, 1.0),
        ];
        let lateral_lean_deg = normal(r, 2.5, 0.5, 1.5, 3.8);
        let load_dyn = normal(r, 0.20, 0.03, 0.12, 0.28);
        let stand_share_left = normal(r, 0.5, 0.03, 0.42, 0.58);
        let mut stand_cells = [[0.0; 3]; 2];
        let mut mid_weight = [0.0; 2];
        let mut heel_end = [0.0; 2];
        let mut toe_start = [0.0; 2];
        let heel0 = normal(r, 0.47, 0.05, 0.35, 0.6);
        let mid0 = normal(r, 0.17, 0.04, 0.07, 0.28);
        let mw = normal(r, 0.45, 0.12, 0.2, 0.75);
        for f in 0..2 {
            let h = (heel0 + normal(r, 0.0, 0.02, -0.05, 0.05)).clamp(0.3, 0.65);
            let m = (mid0 + normal(r, 0.0, 0.02, -0.05, 0.05)).clamp(0.05, 0.3);
            stand_cells[f] = [h, m, 1.0 - h - m];
            mid_weight[f] = (mw + normal(r, 0.0, 0.05, -0.1, 0.1)).clamp(0.15, 0.8);
            heel_end[f] = normal(r, 0.58, 0.04, 0.48, 0.68);
            toe_start[f] = normal(r, 0.16, 0.03, 0.08, 0.24);
        }
        let sensor_height_m = [
            normal(r, 0.10, 0.02, 0.05, 0.15),
            normal(r, 0.10, 0.02, 0.05, 0.15),
        ];
        let mut mount_deg = [[0.0; 3]; 2];
        for m in &mut mount_deg {
            for a in m.iter_mut() {
                *a = normal(r, 0.0, 3.0, -8.0, 8.0);
            }
        }
        let impact_ms2 = normal(r, 16.0, 4.0, 8.0, 26.0);
        let mut acc_bias = [[0.0; 3]; 2];
        let mut gyr_bias = [[0.0; 3]; 2];
        for s in 0..2 {
            for k in 0..3 {
                acc_bias[s][k] = normal(r, 0.0, 0.08, -0.25, 0.25);
                gyr_bias[s][k] = normal(r, 0.0, 0.006, -0.02, 0.02);
            }
        }
        Self {
            id: format!("s{:02}", index + 1),
            index,
            key,
            body_mass_kg,
            cadence_spm,
            step_length_m,
            swing_fraction,
            apa_s,
            step_cv,
            shank_to_deg,
            shank_hs_deg,
            stand_tilt_deg,
            lateral_lean_deg,
            load_dyn,
            stand_share_left,
            stand_cells,
            mid_weight,
            heel_end,
            toe_start,
            sensor_height_m,
            mount_deg,
            impact_ms2,
            acc_bias,
            gyr_bias,
        }
    }

    /// Body weight, N.
    pub fn body_weight_n(&self) -> f64 {
        self.body_mass_kg * G
    }

    /// Step time at walking speed factor `speed` (1 = the subject's normal speed), s.
    pub fn step_time_s(&self, speed: f64) -> f64 {
        60.0 / (self.cadence_spm * speed.max(0.1).powf(0.45))
    }

    /// The parameters as text, for the `notes` of `dataset.toml`.
    pub fn notes(&self) -> BTreeMap<String, String> {
        let mut n = BTreeMap::new();
        let mut put = |k: &str, v: String| {
            n.insert(k.to_string(), v);
        };
        put("simulated", "true".into());
        put("cadence_spm", format!("{:.1}", self.cadence_spm));
        put("step_length_m", format!("{:.3}", self.step_length_m));
        put(
            "speed_m_s",
            format!("{:.2}", self.step_length_m * self.cadence_spm / 60.0),
        );
        put("swing_fraction", format!("{:.3}", self.swing_fraction));
        put("apa_s", format!("{:.3}", self.apa_s));
        put("step_cv", format!("{:.3}", self.step_cv));
        put("shank_to_deg", format!("{:.1}", self.shank_to_deg));
        put("shank_hs_deg", format!("{:.1}", self.shank_hs_deg));
        put(
            "stand_tilt_deg",
            format!(
                "{:.1} {:.1}",
                self.stand_tilt_deg[0], self.stand_tilt_deg[1]
            ),
        );
        put("lateral_lean_deg", format!("{:.2}", self.lateral_lean_deg));
        put("load_dyn", format!("{:.3}", self.load_dyn));
        put("stand_share_left", format!("{:.3}", self.stand_share_left));
        for (f, side) in ["left", "right"].iter().enumerate() {
            let c = self.stand_cells[f];
            put(
                &format!("stand_cells_{side}"),
                format!("{:.3} {:.3} {:.3}", c[0], c[1], c[2]),
            );
            let m = self.mount_deg[f];
            put(
                &format!("mount_deg_{side}"),
                format!("{:.1} {:.1} {:.1}", m[0], m[1], m[2]),
            );
            put(
                &format!("sensor_height_m_{side}"),
                format!("{:.3}", self.sensor_height_m[f]),
            );
        }
        put("impact_ms2", format!("{:.1}", self.impact_ms2));
        n
    }
}
