//! The continuous-time gait of one trial: one walking plan drives both shank IMUs and both
//! insoles.
//!
//! # Model
//! Each bout of the plan becomes a schedule of events: the weight shift (anticipatory postural
//! adjustment, APA) starts at `t0`, the leading foot leaves the ground at `TO₀ = t0 + τ`
//! (τ ≈ 0.2–0.4 s), and then step `k` (foot `l_k`, alternating) swings from `TO_k` to `HS_k`,
//! followed by a double support `DS_k` before the other foot's `TO_{k+1}`. The first step goes
//! from feet side by side to a shortened step, the last one brings the foot back beside the
//! other, and the body settles into quiet standing. Amplitudes (step lengths, shuffles, turns)
//! vary per step; the schedule's durations are nominal, and the timing varies as the trial is
//! walked: every channel is evaluated at τ(t), the wearer's clock (`super::warp`), so no
//! stance curve knows its coming toe-off. Pauses each stand with their own weight share, and
//! the insoles' sway is independent of the IMUs'.
//!
//! From that schedule smooth channels are built (piecewise cubic Hermite curves, see
//! [`super::curve`]):
//! * `θ_f(t)`: inclination of each shank in the sagittal plane (knee ahead of the ankle is
//!   positive), forward rotation through stance, a fast backward swing (−3..−5 rad/s) that ends
//!   before heel strike;
//! * `λ(t)`: lateral lean of the body over the stance foot (rolls both shanks);
//! * the ankle path of each foot: heel rise at the end of stance, the swing (quintic, with a
//!   lift bump) and a damped impact transient after heel strike;
//! * `s_L(t)`: the share of the body's load on the left foot, `A(t)·c(t)`: the double-hump
//!   oscillation of the vertical load in walking, and per foot the roll-over progress `r_f(t)`
//!   (heel → mid → toe) blended with the standing distribution by `b_f(t)`.
//!
//! The IMU reading is the specific force (acceleration minus gravity) and the angular velocity
//! of a point `d` above the ankle on a shank with orientation `Rz(ψ)·Ry(θ)·Rx(φ)`, rotated by the
//! sensor's mounting rotation. The insole reading is `share × W(1 + A·c) × cell fraction`, so the
//! six cells sum to body weight in quiet standing, a swinging foot reads exactly zero and the
//! weight transfers smoothly in double support.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::curve::{Curve, bump, quintic};
use super::warp::{Ou, RateMod, Warp};
use super::{Bout, G, SubjectParams, TrialPlan, fnv1a, mix};

/// Gait event kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EventKind {
    /// The foot leaves the ground (swing starts).
    ToeOff,
    /// The foot touches down (stance starts).
    HeelStrike,
}

/// One gait event of a trial.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GaitEvent {
    /// Trial time, s.
    pub t_s: f64,
    /// 0 = left, 1 = right.
    pub foot: usize,
    pub kind: EventKind,
    /// Index of the bout in the plan.
    pub bout: usize,
    /// Step within the bout (0 = first).
    pub step: u32,
}

/// The timing of one bout as walked.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoutTiming {
    /// Start of the weight shift, s.
    pub t_shift_s: f64,
    /// First toe-off, s.
    pub t_first_toe_off_s: f64,
    /// Last heel strike, s.
    pub t_last_heel_strike_s: f64,
    /// Back in quiet standing, s.
    pub t_still_s: f64,
    pub steps: u32,
    pub start_leg: usize,
}

/// Nominal length of a bout from the start of the weight shift to quiet standing, s (the
/// protocol uses it to lay out the bouts; the walked bout varies around it).
pub(crate) fn nominal_bout_s(subject: &SubjectParams, steps: u32, speed: f64) -> f64 {
    subject.apa_s + steps as f64 * subject.step_time_s(speed) + 0.15 + 0.6
}

/// One swing of one foot with the heel rise before it and the impact after it.
#[derive(Debug, Clone, Copy)]
struct FootMove {
    t_ho: f64,
    t_to: f64,
    t_hs: f64,
    /// Ankle forward / up displacement during the heel rise, and velocities at toe-off.
    x_r: f64,
    h_r: f64,
    vx_to: f64,
    vz_to: f64,
    /// Total forward displacement of the swing (from the stance position), m.
    dx: f64,
    vx_hs: f64,
    vz_hs: f64,
    lift: f64,
    impact: f64,
    roll: f64,
    yaw: f64,
}

/// What the ankle path contributes at one instant.
#[derive(Debug, Clone, Copy, Default)]
struct Motion {
    ax: f64,
    az: f64,
    roll: f64,
    roll_d: f64,
    yaw: f64,
    yaw_d: f64,
    gyro_impact: f64,
}

const IMPACT_TAU_S: f64 = 0.012;
const IMPACT_HZ: f64 = 28.0;
/// Share of load moved by 1 rad of lateral sway in quiet standing.
const K_ML: f64 = 3.0;
/// Heel → toe load fraction moved by 1 rad of forward sway in quiet standing.
const K_AP: f64 = 3.0;

/// Probability that a bout starts (and, apart, ends) with a shuffle: a short repositioning step.
const SHUFFLE_P: f64 = 0.25;
/// Probability that a bout of 4 or more steps turns (45–180°) in its middle steps.
const TURN_P: f64 = 0.3;
/// Standard deviation of the slow (speed) component of the wearer's rate.
const SLOW_SD: f64 = 0.04;
/// Extra step-to-step variability at gait initiation and termination (factor − 1).
const TRANSITION_BOOST: f64 = 1.0;

/// Gain of the timing noise at τ: 0 in quiet standing, 1 in steady walking, more at the start
/// and the end of a bout.
fn noise_gain_at(activity: &Curve, transitions: &[(f64, f64)], tau: f64) -> f64 {
    let a = activity.value(tau).clamp(0.0, 1.0);
    let boost = transitions.iter().any(|&(a0, a1)| tau >= a0 && tau < a1);
    a * if boost { 1.0 + TRANSITION_BOOST } else { 1.0 }
}

/// Sum of three slow sinusoids: postural sway in quiet standing.
#[derive(Debug, Clone, Copy)]
struct Sway {
    c: [(f64, f64, f64); 3],
}

impl Sway {
    fn new(rng: &mut ChaCha8Rng, amps_deg: [f64; 3], hz: [f64; 3]) -> Self {
        let mut c = [(0.0, 0.0, 0.0); 3];
        for i in 0..3 {
            let a = amps_deg[i].to_radians() * rng.random_range(0.7..1.3);
            let w = std::f64::consts::TAU * hz[i] * rng.random_range(0.85..1.15);
            c[i] = (a, w, rng.random_range(0.0..std::f64::consts::TAU));
        }
        Self { c }
    }
    fn eval(&self, t: f64) -> (f64, f64) {
        let mut v = 0.0;
        let mut d = 0.0;
        for &(a, w, p) in &self.c {
            let (s, c) = (w * t + p).sin_cos();
            v += a * s;
            d += a * w * c;
        }
        (v, d)
    }
}

type Mat3 = [[f64; 3]; 3];

fn rot_x(a: f64) -> Mat3 {
    let (s, c) = a.sin_cos();
    [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]
}
fn rot_y(a: f64) -> Mat3 {
    let (s, c) = a.sin_cos();
    [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
}
fn rot_z(a: f64) -> Mat3 {
    let (s, c) = a.sin_cos();
    [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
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
    [
        a[0][0] * v[0] + a[1][0] * v[1] + a[2][0] * v[2],
        a[0][1] * v[0] + a[1][1] * v[1] + a[2][1] * v[2],
        a[0][2] * v[0] + a[1][2] * v[1] + a[2][2] * v[2],
    ]
}

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    rng.sample::<f64, _>(StandardNormal)
}

/// The continuous-time gait of one trial (noiseless truth of all four sensors).
#[derive(Debug, Clone)]
pub struct Walker {
    duration_s: f64,
    weight_n: f64,
    theta: [Curve; 2],
    rollover: [Curve; 2],
    blend: [Curve; 2],
    lean: Curve,
    share_left: Curve,
    dyn_amp: Curve,
    activity: Curve,
    /// Intervals between double-support centres where the vertical load oscillates.
    cycles: Vec<(f64, f64)>,
    moves: [Vec<FootMove>; 2],
    /// Events and bouts on the nominal time τ of the schedule, and on real time.
    events_tau: Vec<GaitEvent>,
    bouts_tau: Vec<BoutTiming>,
    events: Vec<GaitEvent>,
    bouts: Vec<BoutTiming>,
    /// Heading of the body (turns), rad, on τ.
    heading: Curve,
    heading_now: f64,
    /// Standing weight share and heel-toe shift of the coming pause.
    pause_share: f64,
    pause_ap: Curve,
    /// τ intervals of gait initiation and termination (more variable timing).
    transitions: Vec<(f64, f64)>,
    /// The wearer's clock (real time → τ), see [`super::warp`].
    warp: Warp,
    /// Push-off strength (unit OU on real time): scales the load oscillation and the toe load.
    push: Ou,
    /// Disturbances of the shank by mistimed assists: (real time, foot, rad/s).
    kicks: Vec<(f64, usize, f64)>,
    /// IMU sway (shank tilt) and force sway (centre of pressure) are independent processes.
    sway_ap: Sway,
    sway_ml: Sway,
    fsway_ap: Sway,
    fsway_ml: Sway,
    // subject constants
    stand_tilt: [f64; 2],
    stand_share_left: f64,
    stand_cells: [[f64; 3]; 2],
    mid_weight: [f64; 2],
    heel_end: [f64; 2],
    toe_start: [f64; 2],
    sensor_height: [f64; 2],
    mount: [Mat3; 2],
}

/// One bout's schedule on τ (the wearer's own clock, before the warp) and what its steps look
/// like: toe-offs, heel strikes, swing and double-support durations, step lengths and shank
/// angles. Drawn by [`BoutPlan::draw`]; the channels of the bout are built from it.
struct BoutPlan {
    /// Index of the bout in the trial.
    index: usize,
    t0: f64,
    n: usize,
    lead: usize,
    trail: usize,
    /// Speed factor (clamped) and the amplitude factor it gives.
    v: f64,
    amp_v: f64,
    ds_nom: f64,
    stance_nom: f64,
    /// Nominal step length, m.
    len: f64,
    /// The anticipatory postural adjustment before the first toe-off, s.
    tau: f64,
    lean_fwd: f64,
    pre_shift: f64,
    to: Vec<f64>,
    hs: Vec<f64>,
    sw: Vec<f64>,
    ds: Vec<f64>,
    ahead: Vec<f64>,
    behind: Vec<f64>,
    /// Back in quiet standing.
    t_end: f64,
    th_to: Vec<f64>,
    th_hs: Vec<f64>,
}

impl BoutPlan {
    /// The leg of step `k`.
    fn leg(&self, k: usize) -> usize {
        if k.is_multiple_of(2) {
            self.lead
        } else {
            self.trail
        }
    }

    /// Draws the schedule of bout `index` starting at `t0`.
    fn draw(
        sp: &SubjectParams,
        rng: &mut ChaCha8Rng,
        index: usize,
        t0: f64,
        bout: &Bout,
    ) -> BoutPlan {
        let n = bout.steps.max(2) as usize;
        let lead = bout.start_leg.min(1);
        let v = bout.speed.clamp(0.5, 1.6);
        let amp_v = v.powf(0.55);
        let t_step = sp.step_time_s(v);
        let sw_nom = sp.swing_fraction * 2.0 * t_step;
        let ds_nom = t_step - sw_nom;
        let stance_nom = sw_nom + 2.0 * ds_nom;
        let len = sp.step_length_m * amp_v;
        let trail = 1 - lead;
        let leg = |k: usize| if k.is_multiple_of(2) { lead } else { trail };

        // --- the schedule -----------------------------------------------------------------
        // Durations on τ are the nominal ones: the random part of the timing comes from the
        // warp, as the step is walked (see `super::warp`), so nothing here knows it in advance.
        let tau = sp.apa_s;
        let lean_fwd = rng.random_range(1.5f64..4.0).to_radians();
        let pre_shift = rng.random_range(0.02..0.10);
        let mut to = vec![0.0; n];
        let mut hs = vec![0.0; n];
        let mut sw = vec![0.0; n];
        let mut ds = vec![ds_nom; n];
        let mut ahead = vec![0.0; n];
        let mut behind = vec![0.0; n];
        let mut x = [0.0f64; 2];
        to[0] = t0 + tau;
        for k in 0..n {
            let f = leg(k);
            let o = 1 - f;
            behind[k] = (x[o] - x[f]).max(0.0);
            ahead[k] = if k == 0 && rng.random_bool(SHUFFLE_P) {
                // a shuffle: a short repositioning step before walking off
                len * rng.random_range(0.12..0.3)
            } else if k == 0 {
                len * rng.random_range(0.5..0.85)
            } else if k == n - 1 && rng.random_bool(SHUFFLE_P) {
                // stopping with the feet not side by side, then shuffling: a short step
                len * rng.random_range(0.1..0.25)
            } else if k == n - 1 {
                len * 0.03 * gauss(rng)
            } else if k == n - 2 {
                len * rng.random_range(0.8..1.0)
            } else {
                len * (1.0 + 0.03 * gauss(rng))
            };
            x[f] = x[o] + ahead[k];
            let mut s = sw_nom;
            if k == 0 {
                s *= 0.95;
            } else if k == n - 1 {
                s *= 0.92;
            }
            sw[k] = s;
            hs[k] = to[k] + s;
            if k + 1 < n {
                let mut d = ds_nom;
                if k == 0 {
                    d *= 1.3;
                }
                ds[k] = d;
                to[k + 1] = hs[k] + d;
            }
        }
        let t_end = hs[n - 1] + rng.random_range(0.35..0.8);
        let th_to_full = sp.shank_to_deg.to_radians() * amp_v;
        let th_hs_full = sp.shank_hs_deg.to_radians() * amp_v;
        let th_to: Vec<f64> = (0..n)
            .map(|k| {
                th_to_full * (0.45 + 0.55 * (behind[k] / len).min(1.3)) * (1.0 + 0.04 * gauss(rng))
            })
            .collect();
        let th_hs: Vec<f64> = (0..n)
            .map(|k| {
                -th_hs_full
                    * (0.15 + 0.85 * (ahead[k] / len).clamp(-0.1, 1.3))
                    * (1.0 + 0.04 * gauss(rng))
            })
            .collect();
        BoutPlan {
            index,
            t0,
            n,
            lead,
            trail,
            v,
            amp_v,
            ds_nom,
            stance_nom,
            len,
            tau,
            lean_fwd,
            pre_shift,
            to,
            hs,
            sw,
            ds,
            ahead,
            behind,
            t_end,
            th_to,
            th_hs,
        }
    }
}

impl Walker {
    /// The walk of `plan` by `subject`; the per-step variability is drawn from
    /// (`seed`, subject, plan name), so the same arguments give the same walk.
    pub fn new(subject: &SubjectParams, plan: &TrialPlan, seed: u64) -> Self {
        let mut rng =
            ChaCha8Rng::seed_from_u64(mix(mix(seed, subject.key), fnv1a(plan.name.as_bytes())));
        let sway_ap = Sway::new(&mut rng, [0.25, 0.15, 0.07], [0.17, 0.35, 0.7]);
        let sway_ml = Sway::new(&mut rng, [0.18, 0.10, 0.05], [0.13, 0.3, 0.8]);
        // the centre of pressure: its own sway plus a slow drift within a pause
        let fsway_ap = Sway::new(&mut rng, [0.35, 0.15, 0.06], [0.03, 0.21, 0.55]);
        let fsway_ml = Sway::new(&mut rng, [0.7, 0.12, 0.05], [0.025, 0.19, 0.6]);
        let pause_share = (subject.stand_share_left + 0.05 * gauss(&mut rng)).clamp(0.35, 0.65);
        let push = Ou::new(mix(rng.random::<u64>(), 0x9054), plan.duration_s, 0.3);
        let warp_seed = rng.random::<u64>();
        let mount = std::array::from_fn(|s| {
            let m = subject.mount_deg[s];
            mul(
                &mul(&rot_z(m[2].to_radians()), &rot_y(m[1].to_radians())),
                &rot_x(m[0].to_radians()),
            )
        });
        let stand_tilt = subject.stand_tilt_deg.map(f64::to_radians);
        let mut w = Walker {
            duration_s: plan.duration_s,
            weight_n: subject.body_weight_n(),
            theta: Default::default(),
            rollover: Default::default(),
            blend: Default::default(),
            lean: Curve::default(),
            share_left: Curve::default(),
            dyn_amp: Curve::default(),
            activity: Curve::default(),
            cycles: Vec::new(),
            moves: Default::default(),
            events_tau: Vec::new(),
            bouts_tau: Vec::new(),
            events: Vec::new(),
            bouts: Vec::new(),
            heading: Curve::default(),
            heading_now: 0.0,
            pause_share,
            pause_ap: Curve::default(),
            transitions: Vec::new(),
            warp: Warp::new(0, 0.0, 0.0, 0.0, &|_| 0.0),
            push,
            kicks: Vec::new(),
            sway_ap,
            sway_ml,
            fsway_ap,
            fsway_ml,
            stand_tilt,
            stand_share_left: subject.stand_share_left,
            stand_cells: subject.stand_cells,
            mid_weight: subject.mid_weight,
            heel_end: subject.heel_end,
            toe_start: subject.toe_start,
            sensor_height: subject.sensor_height_m,
            mount,
        };
        for (f, &tilt) in stand_tilt.iter().enumerate() {
            w.theta[f].push(0.0, tilt, 0.0);
            w.rollover[f].push(0.0, 0.3, 0.0);
            w.blend[f].push(0.0, 0.0, 0.0);
        }
        w.lean.push(0.0, 0.0, 0.0);
        w.share_left.push(0.0, pause_share, 0.0);
        w.heading.push(0.0, 0.0, 0.0);
        w.pause_ap.push(0.0, 0.04 * gauss(&mut rng), 0.0);
        w.dyn_amp.push(0.0, 0.0, 0.0);
        w.activity.push(0.0, 0.0, 0.0);
        let mut t_free = 0.0f64;
        for (bi, bout) in plan.bouts.iter().enumerate() {
            let t0 = bout.t_start_s.max(t_free + 0.3);
            t_free = w.add_bout(subject, &mut rng, bi, t0, bout);
        }
        // the wearer's clock: the schedule's timing varies as it is walked
        let sd_fast = 2.0 * subject.step_cv;
        let (activity, transitions) = (&w.activity, &w.transitions);
        w.warp = Warp::new(warp_seed, plan.duration_s, sd_fast, SLOW_SD, &|tau| {
            noise_gain_at(activity, transitions, tau)
        });
        w.retime();
        w
    }

    /// Real-time events and bouts from the τ schedule and the warp.
    fn retime(&mut self) {
        let warp = &self.warp;
        self.events.clear();
        self.events
            .extend(self.events_tau.iter().map(|e| GaitEvent {
                t_s: warp.real(e.t_s),
                ..*e
            }));
        self.bouts.clear();
        self.bouts.extend(self.bouts_tau.iter().map(|b| BoutTiming {
            t_shift_s: warp.real(b.t_shift_s),
            t_first_toe_off_s: warp.real(b.t_first_toe_off_s),
            t_last_heel_strike_s: warp.real(b.t_last_heel_strike_s),
            t_still_s: warp.real(b.t_still_s),
            ..*b
        }));
    }

    /// Changes the wearer's rate from real time `t0` to `t1` (closed loop): `add` to the rate,
    /// `noise_gain` times the step-to-step variability. Nothing before `t0` changes.
    pub(crate) fn modulate(&mut self, t0: f64, t1: f64, add: f64, noise_gain: f64) {
        let (activity, transitions) = (&self.activity, &self.transitions);
        self.warp.add_mod(
            RateMod {
                t0,
                t1,
                add,
                noise_gain,
            },
            &|tau| noise_gain_at(activity, transitions, tau),
        );
        self.retime();
    }

    /// A jolt of the shank of `foot` at real time `t` (pitch rate, rad/s, decaying).
    pub(crate) fn kick(&mut self, t: f64, foot: usize, amp: f64) {
        self.kicks.push((t, foot.min(1), amp));
    }

    /// Adds one bout (from its plan in the protocol, starting at `t0`) to every channel;
    /// returns when the wearer stands still again. The random draws come in a fixed order:
    /// the schedule, the turn, each foot's steps, the lean, the weight share, the load.
    fn add_bout(
        &mut self,
        sp: &SubjectParams,
        rng: &mut ChaCha8Rng,
        index: usize,
        t0: f64,
        bout: &Bout,
    ) -> f64 {
        let b = BoutPlan::draw(sp, rng, index, t0, bout);
        self.add_events(rng, &b);
        for f in 0..2 {
            self.add_foot(sp, rng, &b, f);
        }
        self.add_lean(sp, rng, &b);
        self.add_weight_share(rng, &b);
        self.add_load_and_activity(sp, rng, &b);
        b.t_end
    }

    /// The bout's gait events, its start and stop transitions, a turn, its timing.
    fn add_events(&mut self, rng: &mut ChaCha8Rng, b: &BoutPlan) {
        let (n, bi, t0, lead, t_end) = (b.n, b.index, b.t0, b.lead, b.t_end);
        let (to, hs) = (&b.to, &b.hs);
        let leg = |k: usize| b.leg(k);
        for k in 0..n {
            let f = leg(k);
            self.events_tau.push(GaitEvent {
                t_s: to[k],
                foot: f,
                kind: EventKind::ToeOff,
                bout: bi,
                step: k as u32,
            });
            self.events_tau.push(GaitEvent {
                t_s: hs[k],
                foot: f,
                kind: EventKind::HeelStrike,
                bout: bi,
                step: k as u32,
            });
        }
        self.events_tau.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
        self.transitions.push((t0, to[1.min(n - 1)]));
        self.transitions.push((hs[n.saturating_sub(2)], t_end));
        // a turn in the middle of a longer bout
        if n >= 4 && rng.random_bool(TURN_P) {
            let angle = rng.random_range(45f64..180.0).to_radians()
                * if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            self.heading.push(to[1], self.heading_now, 0.0);
            self.heading_now += angle;
            self.heading.push(hs[n - 2], self.heading_now, 0.0);
        }
        self.bouts_tau.push(BoutTiming {
            t_shift_s: t0,
            t_first_toe_off_s: to[0],
            t_last_heel_strike_s: hs[n - 1],
            t_still_s: t_end,
            steps: n as u32,
            start_leg: lead,
        });
    }

    /// One foot's shank angle, roll-over progress, blend and ankle path over the bout.
    fn add_foot(&mut self, sp: &SubjectParams, rng: &mut ChaCha8Rng, b: &BoutPlan, f: usize) {
        let (n, t0, lead, tau, lean_fwd, amp_v, len, stance_nom, t_end) = (
            b.n,
            b.t0,
            b.lead,
            b.tau,
            b.lean_fwd,
            b.amp_v,
            b.len,
            b.stance_nom,
            b.t_end,
        );
        let (to, hs, sw, ahead, behind, th_to, th_hs) =
            (&b.to, &b.hs, &b.sw, &b.ahead, &b.behind, &b.th_to, &b.th_hs);
        let leg = |k: usize| b.leg(k);
        let th0 = self.stand_tilt[f];
        let side = if f == 0 { 1.0 } else { -1.0 };
        let th = &mut self.theta[f];
        let ro = &mut self.rollover[f];
        th.push(t0, th0, 0.0);
        let (mut t_prev, mut th_prev, mut from_hs);
        if f == lead {
            let ta = t0 + 0.5 * tau;
            let tha = th0 + 0.6 * lean_fwd;
            th.push(ta, tha, 1.2 * lean_fwd / tau);
            (t_prev, th_prev, from_hs) = (ta, tha, false);
            ro.push(t0, 0.55, 0.0);
            ro.push(to[0], 1.0, 0.0);
        } else {
            let tha = th0 + lean_fwd;
            let m = 0.5 * (th_to[1] - tha) / (to[1] - to[0]);
            th.push(to[0], tha, m);
            (t_prev, th_prev, from_hs) = (to[0], tha, true);
            ro.push(t0, 0.2, 0.0);
            let sl = 0.7 / (to[1] - to[0]);
            ro.push(to[0], 0.3, sl);
            ro.push(to[1], 1.0, sl);
        }
        let ks: Vec<usize> = (0..n).filter(|&k| leg(k) == f).collect();
        for (j, &k) in ks.iter().enumerate() {
            // stance up to this toe-off
            let s_dur = to[k] - t_prev;
            let delta = th_to[k] - th_prev;
            if from_hs {
                th.push(
                    t_prev + 0.55 * s_dur,
                    th_prev + 0.45 * delta,
                    0.8 * delta / s_dur,
                );
            }
            let m_to = (1.8 * delta / s_dur).clamp(0.3, 3.0);
            th.push(to[k], th_to[k], m_to);
            // swing
            let t_sw = sw[k];
            let amp = amp_v * (0.5 + 0.5 * ((ahead[k] + behind[k]) / (2.0 * len)).min(1.2));
            let th_pk = th_to[k] + 0.5 * m_to * 0.15 * t_sw;
            let eps = 0.035 * amp;
            let th_lo = th_hs[k] - eps;
            th.push(to[k] + 0.15 * t_sw, th_pk, 0.0);
            th.push(
                to[k] + 0.5 * t_sw,
                0.5 * (th_pk + th_lo),
                -1.5 * (th_pk - th_lo) / (0.7 * t_sw),
            );
            th.push(to[k] + 0.85 * t_sw, th_lo, 0.0);
            th.push(hs[k], th_hs[k], 1.5 * eps / (0.15 * t_sw));
            (t_prev, th_prev, from_hs) = (hs[k], th_hs[k], true);
            // roll-over progress restarts at heel strike
            let next = ks.get(j + 1).copied();
            let s_after = next.map(|k2| to[k2] - hs[k]).unwrap_or(stance_nom);
            ro.push(hs[k], 1.0, 0.0);
            ro.push(hs[k], 0.0, 1.0 / s_after);
            match next {
                Some(k2) => ro.push(to[k2], 1.0, 1.0 / s_after),
                None if k == n - 1 => {
                    let rc = 0.3;
                    ro.push(hs[k] + 2.0 * rc * stance_nom, rc, 0.0);
                }
                None => ro.push(hs[n - 1], 0.6, 0.2 / stance_nom),
            }
            // ankle path
            let rel_b = (behind[k] / len).clamp(0.0, 1.2);
            let t_ho = if k == 0 {
                to[0] - 0.55 * tau
            } else if k == 1 {
                to[1] - 0.35 * stance_nom
            } else {
                to[k] - 0.35 * (to[k] - hs[k - 2])
            };
            let t_hr = to[k] - t_ho;
            let vx_to = 0.3 * (0.4 + 0.6 * rel_b);
            let vz_to = 0.35 * (0.3 + 0.7 * rel_b);
            let dx = (ahead[k] + behind[k]).max(0.05);
            let rel_d = (dx / (2.0 * len)).min(1.3);
            self.moves[f].push(FootMove {
                t_ho,
                t_to: to[k],
                t_hs: hs[k],
                x_r: (0.02 + 0.02 * rel_b).max(0.45 * vx_to * t_hr),
                h_r: (0.025 + 0.055 * rel_b).max(0.45 * vz_to * t_hr),
                vx_to,
                vz_to,
                dx,
                vx_hs: 0.08 * dx / t_sw,
                vz_hs: -0.15,
                lift: 0.03 + 0.04 * rel_d,
                impact: sp.impact_ms2
                    * amp_v
                    * (0.3 + 0.7 * rel_d.min(1.2))
                    * rng.random_range(0.7..1.3),
                roll: side * rng.random_range(1.5f64..4.0).to_radians() * rel_d,
                yaw: side * rng.random_range(2.0f64..6.0).to_radians() * rel_d,
            });
        }
        // back to quiet standing
        let k_last = *ks.last().unwrap();
        if k_last != n - 1 {
            let th_pen = 0.3 * th_prev + 0.7 * (th0 + 5f64.to_radians() * amp_v);
            th.push(
                hs[n - 1],
                th_pen,
                0.3 * (th_pen - th_prev) / (hs[n - 1] - t_prev),
            );
        }
        th.push(t_end, th0, 0.0);
        let b = &mut self.blend[f];
        b.push(t0, 0.0, 0.0);
        b.push(to[0], 1.0, 0.0);
        b.push(hs[n - 1], 1.0, 0.0);
        b.push(t_end, 0.0, 0.0);
    }

    /// The lateral lean over the bout (the shared channels).
    fn add_lean(&mut self, sp: &SubjectParams, rng: &mut ChaCha8Rng, b: &BoutPlan) {
        let (n, t0, lead, trail, v, tau, t_end) = (b.n, b.t0, b.lead, b.trail, b.v, b.tau, b.t_end);
        let (to, hs, sw) = (&b.to, &b.hs, &b.sw);
        let leg = |k: usize| b.leg(k);
        let lat = |f: usize| if f == 0 { 1.0 } else { -1.0 };
        let a_lat = sp.lateral_lean_deg.to_radians() * (0.9 + 0.1 * v);
        self.lean.push(t0, 0.0, 0.0);
        self.lean.push(
            t0 + 0.35 * tau,
            lat(lead) * 0.25 * a_lat * rng.random_range(0.5..1.5),
            0.0,
        );
        self.lean.push(
            to[0],
            lat(trail) * 0.4 * a_lat,
            lat(trail) * a_lat * 1.2 / sw[0],
        );
        for k in 0..n {
            let o = 1 - leg(k);
            let a = if k == 0 {
                0.8
            } else if k == n - 1 {
                0.7
            } else {
                1.0
            };
            self.lean.push(
                0.5 * (to[k] + hs[k]),
                lat(o) * a_lat * a * (1.0 + 0.08 * gauss(rng)),
                0.0,
            );
        }
        self.lean.push(t_end, 0.0, 0.0);
    }

    /// The left foot's share of the weight, and the next pause's stance.
    fn add_weight_share(&mut self, rng: &mut ChaCha8Rng, b: &BoutPlan) {
        let (n, t0, lead, trail, tau, pre_shift, ds_nom, t_end) = (
            b.n,
            b.t0,
            b.lead,
            b.trail,
            b.tau,
            b.pre_shift,
            b.ds_nom,
            b.t_end,
        );
        let (to, hs, ds) = (&b.to, &b.hs, &b.ds);
        let leg = |k: usize| b.leg(k);
        let lat = |f: usize| if f == 0 { 1.0 } else { -1.0 };
        // s_L when foot `f` carries everything
        let all_on = |f: usize| if f == 0 { 1.0 } else { 0.0 };
        let s0 = self.pause_share;
        // the next pause stands with another weight share and heel-toe shift
        let s_next = (self.stand_share_left + 0.05 * gauss(rng)).clamp(0.35, 0.65);
        self.pause_share = s_next;
        self.pause_ap.push(t0, self.pause_ap.value(t0), 0.0);
        self.pause_ap
            .push(t_end, (0.04 * gauss(rng)).clamp(-0.1, 0.1), 0.0);
        const P: f64 = 2.0;
        let sh = &mut self.share_left;
        sh.push(t0, s0, 0.0);
        sh.push(t0 + 0.35 * tau, s0 + lat(lead) * pre_shift, 0.0);
        sh.push(to[0], all_on(trail), 0.0);
        for k in 0..n {
            let f = leg(k);
            let before = all_on(1 - f);
            sh.push(hs[k], before, 0.0);
            if k + 1 < n {
                sh.push(hs[k], before, P * (all_on(f) - before) / ds[k]);
                sh.push(to[k + 1], all_on(f), 0.0);
            } else {
                let dur = 1.3 * ds_nom;
                let target = if f == 0 { 0.45 } else { 0.55 };
                sh.push(hs[k], before, P * (target - before) / dur);
                sh.push(hs[k] + dur, target, 0.0);
                sh.push(t_end.max(hs[k] + dur + 0.05), s_next, 0.0);
            }
        }
    }

    /// The dynamic load amplitude, the gait cycles and the activity over the bout.
    fn add_load_and_activity(&mut self, sp: &SubjectParams, rng: &mut ChaCha8Rng, b: &BoutPlan) {
        let (n, t0, v, ds_nom, t_end) = (b.n, b.t0, b.v, b.ds_nom, b.t_end);
        let (to, hs, ds) = (&b.to, &b.hs, &b.ds);
        let a_s = sp.load_dyn * v.powf(1.2);
        self.dyn_amp.push(to[0], 0.0, 0.0);
        for (k, &t_hs) in hs.iter().enumerate().take(n - 1) {
            let a = if k == 0 { 0.5 } else { 1.0 + 0.05 * gauss(rng) };
            self.dyn_amp.push(t_hs, a_s * a, 0.0);
        }
        self.dyn_amp.push(hs[n - 1], 0.3 * a_s, 0.0);
        self.dyn_amp.push(hs[n - 1] + 0.5 * ds_nom, 0.0, 0.0);
        let mut c_prev = to[0] - 0.25 * ds_nom;
        for k in 0..n {
            let c = hs[k] + 0.5 * if k + 1 < n { ds[k] } else { ds_nom };
            self.cycles.push((c_prev, c));
            c_prev = c;
        }

        self.activity.push(t0, 0.0, 0.0);
        self.activity.push(to[0], 1.0, 0.0);
        self.activity.push(hs[n - 1], 1.0, 0.0);
        self.activity.push(t_end, 0.0, 0.0);
    }

    /// Length of the trial, s.
    pub fn duration_s(&self) -> f64 {
        self.duration_s
    }

    /// Body weight, N.
    pub fn body_weight_n(&self) -> f64 {
        self.weight_n
    }

    /// Toe-offs and heel strikes in time order.
    pub fn events(&self) -> &[GaitEvent] {
        &self.events
    }

    /// The bouts as walked.
    pub fn bouts(&self) -> &[BoutTiming] {
        &self.bouts
    }

    fn cycle(&self, t: f64) -> f64 {
        let i = self.cycles.partition_point(|c| c.0 <= t);
        if i == 0 {
            return 1.0;
        }
        let (a, b) = self.cycles[i - 1];
        if t >= b {
            1.0
        } else {
            (std::f64::consts::TAU * (t - a) / (b - a)).cos()
        }
    }

    /// Heel, mid, toe fractions at roll-over progress `r`; `toe` scales the toe's share (push-off
    /// strength).
    fn rollover_fractions(&self, foot: usize, r: f64, toe: f64) -> [f64; 3] {
        let he = self.heel_end[foot];
        let ts = self.toe_start[foot];
        let wh = if r < he { (1.0 - r / he).powi(2) } else { 0.0 };
        let wm = self.mid_weight[foot] * (std::f64::consts::PI * r).sin().powi(2);
        let wt = toe
            * if r > ts {
                ((r - ts) / (1.0 - ts)).powf(1.5)
            } else {
                0.0
            };
        let sum = (wh + wm + wt).max(1e-9);
        [wh / sum, wm / sum, wt / sum]
    }

    /// Noiseless insole reading of `foot` (0 = left, 1 = right) at trial time `t_s`: heel, mid,
    /// toe, N.
    pub fn force(&self, foot: usize, t_s: f64) -> [f32; 3] {
        let f = foot.min(1);
        let (tau, _, _) = self.warp.at(t_s);
        let act = self.activity.value(tau).clamp(0.0, 1.0);
        let still = 1.0 - act;
        let (ml, _) = self.fsway_ml.eval(t_s);
        let (ap, _) = self.fsway_ap.eval(t_s);
        let sl = (self.share_left.value(tau) + still * K_ML * ml).clamp(0.0, 1.0);
        let share = if f == 0 { sl } else { 1.0 - sl };
        if share <= 0.0 {
            return [0.0; 3];
        }
        let push = self.push.at(t_s) * act;
        let total = self.weight_n
            * (1.0 + self.dyn_amp.value(tau) * self.cycle(tau) * (1.0 + 0.25 * push).max(0.2));
        let r = self.rollover[f].value(tau).clamp(0.0, 1.0);
        let b = self.blend[f].value(tau).clamp(0.0, 1.0);
        let walk = self.rollover_fractions(f, r, (1.0 + 0.1 * push).max(0.5));
        let mut stand = self.stand_cells[f];
        let d = ((K_AP * ap + self.pause_ap.value(tau)) * still).clamp(-stand[2], stand[0]);
        stand[0] -= d;
        stand[2] += d;
        let mut out = [0f32; 3];
        for c in 0..3 {
            out[c] = (share * total * ((1.0 - b) * stand[c] + b * walk[c])).max(0.0) as f32;
        }
        out
    }

    /// The ankle path of foot `f` at nominal time `tau`, on real time (rate `r`, its derivative
    /// `rd`).
    fn motion(&self, f: usize, tau: f64, r: f64, rd: f64) -> Motion {
        let moves = &self.moves[f];
        let j = moves.partition_point(|m| m.t_ho <= tau);
        if j == 0 {
            return Motion::default();
        }
        let m = &moves[j - 1];
        let mut out = Motion::default();
        let real = |(_, v, a): (f64, f64, f64)| a * r * r + v * rd;
        if tau < m.t_to {
            let dur = m.t_to - m.t_ho;
            let s = (tau - m.t_ho) / dur;
            out.ax = real(quintic(0.0, 0.0, m.x_r, m.vx_to, dur, s));
            out.az = real(quintic(0.0, 0.0, m.h_r, m.vz_to, dur, s));
        } else if tau < m.t_hs {
            let dur = m.t_hs - m.t_to;
            let s = (tau - m.t_to) / dur;
            out.ax = real(quintic(m.x_r, m.vx_to, m.dx, m.vx_hs, dur, s));
            let (_, b1, b2) = bump(s);
            let (_, vz, az) = quintic(m.h_r, m.vz_to, 0.0, m.vz_hs, dur, s);
            out.az = real((0.0, vz + m.lift * b1 / dur, az + m.lift * b2 / (dur * dur)));
            let (b, b1, _) = bump(s);
            out.roll = m.roll * b;
            out.roll_d = m.roll * b1 / dur * r;
            let shape = 2.0 * s - 0.6;
            out.yaw = m.yaw * b * shape;
            out.yaw_d = m.yaw * (b1 * shape + 2.0 * b) / dur * r;
        } else {
            // the impact rings at its own frequency, whatever the walking speed
            let dt = (tau - m.t_hs) / r.max(0.1);
            if dt < 8.0 * IMPACT_TAU_S {
                let e = (-dt / IMPACT_TAU_S).exp();
                let ph = std::f64::consts::TAU * IMPACT_HZ * dt;
                let a = m.impact * e * ph.sin();
                out.az = a;
                out.ax = -0.6 * a;
                out.gyro_impact = 0.02 * m.impact * e * (ph + 0.8).sin();
            }
        }
        out
    }

    /// Pitch rate of the jolts of mistimed assists on the shank of `f` at real time `t`.
    fn kicks_at(&self, f: usize, t: f64) -> (f64, f64) {
        let (mut w, mut wd) = (0.0, 0.0);
        for &(tk, fk, amp) in &self.kicks {
            let dt = t - tk;
            if fk == f && (0.0..0.6).contains(&dt) {
                // a damped oscillation: the leg is pushed, the wearer catches it
                let e = (-dt / 0.08).exp();
                let ph = std::f64::consts::TAU * 3.0 * dt;
                w += amp * e * ph.sin();
                wd += amp * e * (std::f64::consts::TAU * 3.0 * ph.cos() - ph.sin() / 0.08);
            }
        }
        (w, wd)
    }

    /// Noiseless reading of shank IMU `sensor` (0 = left, 1 = right) at trial time `t_s`:
    /// acceleration including gravity (m/s², ≈ +9.81 on z when standing) and angular velocity
    /// (rad/s), in the sensor's axes (x forward, y left, z up, turned by the mounting rotation).
    pub fn imu(&self, sensor: usize, t_s: f64) -> ([f32; 3], [f32; 3]) {
        let f = sensor.min(1);
        let t = t_s;
        let (tau, rate, rd) = self.warp.at(t);
        // a curve of τ on real time
        let ev = |c: &Curve| {
            let (v, d1, d2) = c.eval(tau);
            (v, d1 * rate, d2 * rate * rate + d1 * rd)
        };
        let (g, gd, _) = ev(&self.activity);
        let still = 1.0 - g.clamp(0.0, 1.0);
        let (ap, apd) = self.sway_ap.eval(t);
        let (ml, mld) = self.sway_ml.eval(t);
        let mo = self.motion(f, tau, rate, rd);
        let (kw, kwd) = self.kicks_at(f, t);
        let (mut th, mut thd, mut thdd) = ev(&self.theta[f]);
        th += still * ap;
        thd += still * apd - gd * ap + mo.gyro_impact + kw;
        thdd += kwd;
        let (lam, lamd, _) = ev(&self.lean);
        let phi = -(lam + still * ml) + mo.roll;
        let phid = -(lamd + still * mld - gd * ml) + mo.roll_d;
        let (_, hd, _) = ev(&self.heading);
        let psi = mo.yaw;
        let psid = mo.yaw_d + hd;
        let d = self.sensor_height[f];
        let (st, ct) = th.sin_cos();
        let fw = [
            mo.ax + d * (thdd * ct - thd * thd * st),
            0.0,
            mo.az + d * (-thdd * st - thd * thd * ct) + G,
        ];
        let rx = rot_x(phi);
        let ry = rot_y(th);
        let r = mul(&mul(&rot_z(psi), &ry), &rx);
        let acc = tmul(&self.mount[f], tmul(&r, fw));
        let w_y = tmul(&ry, [0.0, 0.0, psid]);
        let w_b = tmul(&rx, [w_y[0], w_y[1] + thd, w_y[2]]);
        let gyr = tmul(&self.mount[f], [w_b[0] + phid, w_b[1], w_b[2]]);
        (acc.map(|v| v as f32), gyr.map(|v| v as f32))
    }
}
