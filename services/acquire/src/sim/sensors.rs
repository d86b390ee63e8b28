//! What the sensors of one trial do to the truth: drawn afresh for every trial (the insoles
//! and IMUs are put on again before each walk), the same in the live stream and the dataset.
//!
//! Insoles (per cell): a gain error (±[`GAIN_ERR`]), creep while loaded (the reading of a
//! constant load grows by a few per cent over seconds and recovers when unloaded),
//! rate-dependent hysteresis (the reading lags: higher while unloading than while loading),
//! saturation at the ADC limit, and faults: a cell that reads zero for the whole trial or one
//! that sticks at its value for a few seconds. The insole's clock is offset from the IMUs' by up
//! to ±[`INSOLE_OFFSET_S`] and its sample instants jitter.
//!
//! IMUs (per sensor): a mounting rotation re-drawn per trial (up to ±[`MOUNT_YAW_DEG`] about the
//! shank's long axis, ±[`MOUNT_TILT_DEG`] about the others), sometimes strapped on the other way
//! (turned 180° about the long axis: x and y change sign) or upside down (180° about x: y and z
//! change sign), and a slow bias drift (warm-up, temperature).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{SubjectParams, fnv1a, mix};

/// Largest insole cell gain error, fraction.
pub const GAIN_ERR: f64 = 0.15;
/// Largest offset of the insole clock from the IMUs' clock, s.
pub const INSOLE_OFFSET_S: f64 = 0.02;
/// Standard deviation of the jitter of an insole sample instant, s.
pub const INSOLE_JITTER_S: f64 = 0.002;
/// Largest mounting rotation about the shank's long axis, degrees.
pub const MOUNT_YAW_DEG: f64 = 20.0;
/// Largest mounting tilt about the two other axes, degrees.
pub const MOUNT_TILT_DEG: f64 = 8.0;
/// Probability per sensor and trial that it is strapped on facing the other way.
pub const FLIP_BACK_P: f64 = 0.02;
/// Probability per sensor and trial that it is strapped on upside down.
pub const FLIP_UP_P: f64 = 0.01;
/// Probability per cell and trial that the cell reads zero (broken lead).
pub const DEAD_P: f64 = 0.015;
/// Probability per cell and trial that the cell sticks for a few seconds.
pub const STUCK_P: f64 = 0.03;
/// A cell counts as loaded for creep above this, N.
const CREEP_LOAD_N: f64 = 20.0;

/// How a sensor was strapped on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Strap {
    /// As intended.
    Normal,
    /// Facing the other way: turned 180° about the shank's long axis (x, y negated).
    Backwards,
    /// Upside down: turned 180° about the forward axis (y, z negated).
    UpsideDown,
}

/// A fault of one insole cell in one trial.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CellFault {
    None,
    /// Reads zero all trial.
    Dead,
    /// Holds the value it read at `from_s` until `to_s` (trial time).
    Stuck {
        from_s: f64,
        to_s: f64,
    },
}

type Mat3 = [[f64; 3]; 3];

/// The sensors of one trial.
#[derive(Debug, Clone, PartialEq)]
pub struct TrialSensors {
    /// Mounting rotation per IMU on top of the subject's habit: roll, pitch, yaw, degrees.
    pub mount_deg: [[f64; 3]; 2],
    pub strap: [Strap; 2],
    mount: [Mat3; 2],
    /// Bias drift per IMU and axis: amplitude, angular frequency, phase (acc m/s², gyro rad/s).
    acc_drift: [[(f64, f64, f64); 3]; 2],
    gyr_drift: [[(f64, f64, f64); 3]; 2],
    /// Gain of each insole cell (heel, mid, toe), per foot.
    pub gain: [[f64; 3]; 2],
    /// Creep: fractional growth of a sustained reading, and its time constant, s.
    pub creep: f64,
    pub creep_tc_s: f64,
    /// Hysteresis: share of the lag, and the lag's time constant, s.
    pub hysteresis: f64,
    pub hysteresis_tc_s: f64,
    /// ADC limit per insole, N (per cell).
    pub adc_limit_n: [f64; 2],
    pub faults: [[CellFault; 3]; 2],
    /// Insole clock minus IMU clock, s, per insole.
    pub insole_offset_s: [f64; 2],
}

/// The running state of one insole's cells (creep and hysteresis integrate over time).
#[derive(Debug, Clone, Copy, Default)]
pub struct InsoleState {
    t: Option<f64>,
    creep: [f64; 3],
    lag: [f64; 3],
    held: [Option<f64>; 3],
}

fn rot(axis: usize, deg: f64) -> Mat3 {
    let (s, c) = deg.to_radians().sin_cos();
    match axis {
        0 => [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]],
        1 => [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]],
        _ => [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]],
    }
}

fn mul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    r
}

/// `aᵀ v`
fn tmul(a: &Mat3, v: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|j| a[0][j] * v[0] + a[1][j] * v[1] + a[2][j] * v[2])
}

/// Sensor axes in shank axes: the flip of `strap`, then the small rotation `m` of the strap
/// (roll, pitch, yaw, degrees).
fn mounting(m: &[f64; 3], strap: Strap) -> Mat3 {
    let flip = match strap {
        Strap::Normal => rot(2, 0.0),
        Strap::Backwards => rot(2, 180.0),
        Strap::UpsideDown => rot(0, 180.0),
    };
    mul(
        &mul(&rot(2, m[2]), &rot(1, m[1])),
        &mul(&rot(0, m[0]), &flip),
    )
}

impl TrialSensors {
    /// The same sensors with IMU `sensor` (0 left, 1 right) strapped on as `strap` (its small
    /// mounting rotation kept): a wearer's mis-strapping, on purpose.
    pub fn restrap(&mut self, sensor: usize, strap: Strap) {
        self.strap[sensor] = strap;
        self.mount[sensor] = mounting(&self.mount_deg[sensor], strap);
    }

    /// The sensors of the trial `trial` (its name) walked by `subject` with `seed`.
    pub fn draw(seed: u64, subject: &SubjectParams, trial: &str) -> Self {
        let key = mix(mix(mix(seed, subject.key), fnv1a(trial.as_bytes())), 0x5E45);
        let mut rng = ChaCha8Rng::seed_from_u64(key);
        let r = &mut rng;
        let mut mount_deg = [[0.0; 3]; 2];
        let mut strap = [Strap::Normal; 2];
        let mut mount = [[[0.0; 3]; 3]; 2];
        for s in 0..2 {
            let m = [
                r.random_range(-MOUNT_TILT_DEG..MOUNT_TILT_DEG),
                r.random_range(-MOUNT_TILT_DEG..MOUNT_TILT_DEG),
                r.random_range(-MOUNT_YAW_DEG..MOUNT_YAW_DEG),
            ];
            let u: f64 = r.random();
            strap[s] = if u < FLIP_UP_P {
                Strap::UpsideDown
            } else if u < FLIP_UP_P + FLIP_BACK_P {
                Strap::Backwards
            } else {
                Strap::Normal
            };
            mount[s] = mounting(&m, strap[s]);
            mount_deg[s] = m;
        }
        let drift = |r: &mut ChaCha8Rng, amp: f64| -> [(f64, f64, f64); 3] {
            std::array::from_fn(|_| {
                (
                    amp * r.random_range(0.3..1.0),
                    std::f64::consts::TAU / r.random_range(30.0..120.0),
                    r.random_range(0.0..std::f64::consts::TAU),
                )
            })
        };
        let acc_drift = [drift(r, 0.06), drift(r, 0.06)];
        let gyr_drift = [drift(r, 0.005), drift(r, 0.005)];
        let mut gain = [[1.0; 3]; 2];
        let mut faults = [[CellFault::None; 3]; 2];
        for f in 0..2 {
            for c in 0..3 {
                gain[f][c] = 1.0 + r.random_range(-GAIN_ERR..GAIN_ERR);
                let u: f64 = r.random();
                faults[f][c] = if u < DEAD_P {
                    CellFault::Dead
                } else if u < DEAD_P + STUCK_P {
                    let from_s = r.random_range(2.0..24.0);
                    CellFault::Stuck {
                        from_s,
                        to_s: from_s + r.random_range(2.0..6.0),
                    }
                } else {
                    CellFault::None
                };
            }
        }
        let bw = subject.body_weight_n();
        Self {
            mount_deg,
            strap,
            mount,
            acc_drift,
            gyr_drift,
            gain,
            creep: r.random_range(0.02..0.08),
            creep_tc_s: r.random_range(2.0..6.0),
            hysteresis: r.random_range(0.05..0.15),
            hysteresis_tc_s: r.random_range(0.04..0.1),
            adc_limit_n: [bw * r.random_range(0.9..1.5), bw * r.random_range(0.9..1.5)],
            faults,
            insole_offset_s: [
                r.random_range(-INSOLE_OFFSET_S..INSOLE_OFFSET_S),
                r.random_range(-INSOLE_OFFSET_S..INSOLE_OFFSET_S),
            ],
        }
    }

    /// The IMU `sensor` reading at trial time `t_s` of a shank that truly feels `acc`, `gyr`
    /// (noiseless): mounting, flips and bias drift applied (white noise and the subject's fixed
    /// biases are added by the caller).
    pub fn imu(
        &self,
        sensor: usize,
        t_s: f64,
        acc: [f32; 3],
        gyr: [f32; 3],
    ) -> ([f32; 3], [f32; 3]) {
        let s = sensor.min(1);
        let a = tmul(&self.mount[s], acc.map(f64::from));
        let g = tmul(&self.mount[s], gyr.map(f64::from));
        let d = |p: &(f64, f64, f64)| p.0 * (p.1 * t_s + p.2).sin();
        (
            std::array::from_fn(|i| (a[i] + d(&self.acc_drift[s][i])) as f32),
            std::array::from_fn(|i| (g[i] + d(&self.gyr_drift[s][i])) as f32),
        )
    }

    /// The analogue side of insole `foot` at trial time `t_s` for the true cell forces `f`:
    /// gain, creep and hysteresis (stateful: call in time order per insole).
    pub fn insole_analog(
        &self,
        foot: usize,
        st: &mut InsoleState,
        t_s: f64,
        f: [f32; 3],
    ) -> [f64; 3] {
        let foot = foot.min(1);
        let dt = st.t.map(|t0| (t_s - t0).max(0.0)).unwrap_or(0.0);
        let first = st.t.is_none();
        st.t = Some(t_s);
        let kc = 1.0 - (-dt / self.creep_tc_s).exp();
        let kh = 1.0 - (-dt / self.hysteresis_tc_s).exp();
        std::array::from_fn(|c| {
            let x = f[c] as f64;
            let loaded = if x > CREEP_LOAD_N { 1.0 } else { 0.0 };
            if first {
                st.creep[c] = loaded;
                st.lag[c] = x;
            } else {
                st.creep[c] += kc * (loaded - st.creep[c]);
                st.lag[c] += kh * (x - st.lag[c]);
            }
            let h = x + self.hysteresis * (st.lag[c] - x);
            self.gain[foot][c] * h * (1.0 + self.creep * st.creep[c])
        })
    }

    /// The digital side of one cell: a noisy analogue value `v` at trial time `t_s` to the
    /// reading (clamped to 0..ADC limit, faults).
    pub fn insole_adc(
        &self,
        foot: usize,
        cell: usize,
        st: &mut InsoleState,
        t_s: f64,
        v: f64,
    ) -> f32 {
        let foot = foot.min(1);
        let v = v.clamp(0.0, self.adc_limit_n[foot]);
        match self.faults[foot][cell] {
            CellFault::None => v as f32,
            CellFault::Dead => 0.0,
            CellFault::Stuck { from_s, to_s } => {
                if t_s >= from_s && t_s < to_s {
                    *st.held[cell].get_or_insert(v) as f32
                } else {
                    st.held[cell] = None;
                    v as f32
                }
            }
        }
    }
}
