//! Walking phase and assist events from plantar force (the paper's §2.2), per foot.
//!
//! The same [`GaitTracker`] runs on measured force (the reference timing) and on predicted force
//! (the timing the exoskeleton acts on), one force vector per 100 Hz frame.
//!
//! Per foot, with `L` the total load over the foot's valid cells (negative predictions count as
//! 0) and `toe` its toe cell:
//! * **swing onset** (the assist timing, [`event::swing_onset`]): the foot is in stance and
//!   `toe <= toe_threshold` (default 50 N, the paper's `f_t <= 50 N`) **and** `L <= swing_load`
//!   (the heel and mid cells are unloaded too, so the low toe of an early stance does not count);
//! * **heel strike** ([`event::HEEL_STRIKE_LEFT`] / `_RIGHT`): the foot is in swing and `L`
//!   rises above `swing_load + hysteresis`, so noise around the threshold does not chatter;
//! * a stance and a swing each last at least `min_dwell_frames` before the foot strikes or
//!   lifts again, and a stance sub-phase lasts as long before the next sub-phase (a short
//!   sub-phase never delays the swing onset);
//! * inside a stance: [`phase::HEEL_STRIKE`] while the heel carries at least `heel_fraction` of
//!   the load, [`phase::TOE_OFF`] once the toe carries at least `toe_off_fraction` (back to
//!   support only below `toe_off_fraction - share_hysteresis`, for rocking on the toes while
//!   standing), [`phase::SUPPORT`] otherwise (also quiet standing).
//!
//! The first frame of a foot decides between swing and support without an event, so standing
//! never fires, and the first toe-off when walking starts fires exactly once. A foot whose toe
//! cell is not valid in a frame is [`phase::UNKNOWN`] and restarts from scratch.
//!
//! Thresholds are in N, or fractions of body weight with [`GaitConfig::body_weight_relative`].
//! [`GaitTracker::update`] allocates nothing.

use exo_shared::payload::{FEET, MAX_CELLS, cell, event, phase};
use serde::{Deserialize, Serialize};

/// Standard gravity, for body-weight-relative thresholds.
pub const G: f32 = 9.80665;

/// Gait detection settings (a `[gait]` table of a TOML file). Defaults follow the paper.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GaitConfig {
    /// Swing onset when the toe force falls to this, N (the paper: 50 N).
    pub toe_threshold_n: f32,
    /// ... and the whole foot's load is at most this, N.
    pub swing_load_n: f32,
    /// Leaving swing needs the load above `swing_load_n + hysteresis_n`, N.
    pub hysteresis_n: f32,
    /// Frames a phase must last before the next change (3 = 30 ms at 100 Hz).
    pub min_dwell_frames: u32,
    /// Heel strike lasts while the heel carries at least this share of the load.
    pub heel_fraction: f32,
    /// Toe-off once the toe carries at least this share of the load.
    pub toe_off_fraction: f32,
    /// Toe-off falls back to support only below `toe_off_fraction - share_hysteresis`.
    pub share_hysteresis: f32,
    /// Body mass, kg; required by [`GaitConfig::body_weight_relative`].
    pub body_mass_kg: Option<f32>,
    /// When set, these replace the three N thresholds by fractions of body weight.
    pub body_weight_relative: Option<RelativeThresholds>,
}

/// Thresholds as fractions of body weight (`body_mass_kg * g`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RelativeThresholds {
    /// e.g. 0.07 (50 N for a 73 kg wearer).
    pub toe_threshold: f32,
    pub swing_load: f32,
    pub hysteresis: f32,
}

impl Default for GaitConfig {
    fn default() -> Self {
        Self {
            toe_threshold_n: 50.0,
            swing_load_n: 80.0,
            hysteresis_n: 40.0,
            min_dwell_frames: 3,
            heel_fraction: 0.5,
            toe_off_fraction: 0.6,
            share_hysteresis: 0.15,
            body_mass_kg: None,
            body_weight_relative: None,
        }
    }
}

/// A [`GaitConfig`] that cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GaitConfigError {
    #[error("gait.{field} = {value}: {expected}")]
    Value {
        field: &'static str,
        value: f32,
        expected: &'static str,
    },
    #[error("gait.body_weight_relative needs gait.body_mass_kg (the wearer's mass, kg)")]
    MissingBodyMass,
}

/// The thresholds in N after resolving body-weight-relative settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Thresholds {
    pub toe_n: f32,
    pub swing_load_n: f32,
    pub stance_load_n: f32,
}

impl GaitConfig {
    /// Checks the settings and returns the thresholds in N.
    pub fn thresholds(&self) -> Result<Thresholds, GaitConfigError> {
        let check = |field, value: f32, ok: bool, expected| {
            if value.is_finite() && ok {
                Ok(())
            } else {
                Err(GaitConfigError::Value {
                    field,
                    value,
                    expected,
                })
            }
        };
        let (toe, load, hyst) = match &self.body_weight_relative {
            None => (self.toe_threshold_n, self.swing_load_n, self.hysteresis_n),
            Some(r) => {
                let m = self.body_mass_kg.ok_or(GaitConfigError::MissingBodyMass)?;
                check(
                    "body_mass_kg",
                    m,
                    m > 0.0 && m < 500.0,
                    "expected a mass in kg, 0 < m < 500",
                )?;
                let bw = m * G;
                check(
                    "body_weight_relative.toe_threshold",
                    r.toe_threshold,
                    r.toe_threshold > 0.0,
                    "expected > 0",
                )?;
                check(
                    "body_weight_relative.swing_load",
                    r.swing_load,
                    r.swing_load > 0.0,
                    "expected > 0",
                )?;
                check(
                    "body_weight_relative.hysteresis",
                    r.hysteresis,
                    r.hysteresis >= 0.0,
                    "expected >= 0",
                )?;
                (r.toe_threshold * bw, r.swing_load * bw, r.hysteresis * bw)
            }
        };
        check("toe_threshold_n", toe, toe > 0.0, "expected > 0")?;
        check(
            "swing_load_n",
            load,
            load >= toe,
            "expected >= toe_threshold_n",
        )?;
        check("hysteresis_n", hyst, hyst >= 0.0, "expected >= 0")?;
        check(
            "hysteresis_n",
            hyst,
            (load + hyst).is_finite(),
            "expected swing_load_n + hysteresis_n (the stance threshold) to be finite",
        )?;
        let f = self.min_dwell_frames as f32;
        check(
            "min_dwell_frames",
            f,
            self.min_dwell_frames >= 1,
            "expected >= 1",
        )?;
        check(
            "heel_fraction",
            self.heel_fraction,
            self.heel_fraction > 0.0 && self.heel_fraction <= 1.0,
            "expected in (0, 1]",
        )?;
        check(
            "toe_off_fraction",
            self.toe_off_fraction,
            self.toe_off_fraction > 0.0 && self.toe_off_fraction <= 1.0,
            "expected in (0, 1]",
        )?;
        check(
            "share_hysteresis",
            self.share_hysteresis,
            self.share_hysteresis >= 0.0 && self.share_hysteresis < self.toe_off_fraction,
            "expected in [0, toe_off_fraction)",
        )?;
        Ok(Thresholds {
            toe_n: toe,
            swing_load_n: load,
            stance_load_n: load + hyst,
        })
    }
}

#[derive(Debug, Clone, Copy)]
struct Foot {
    phase: u32,
    /// Frames spent in `phase` (saturating).
    dwell: u32,
    /// Frames since the stance (or the swing) began, whatever its sub-phases (saturating).
    since_contact_change: u32,
}

impl Foot {
    const START: Foot = Foot {
        phase: phase::UNKNOWN,
        dwell: 0,
        since_contact_change: 0,
    };
}

/// Per-foot phase tracker. See the module docs.
#[derive(Debug, Clone)]
pub struct GaitTracker {
    th: Thresholds,
    min_dwell: u32,
    heel_fraction: f32,
    toe_off_fraction: f32,
    toe_back_fraction: f32,
    feet: [Foot; FEET],
}

/// Heel-strike event bit of a foot.
pub fn heel_strike_event(foot: usize) -> u32 {
    event::HEEL_STRIKE_LEFT << foot
}

impl GaitTracker {
    pub fn new(cfg: &GaitConfig) -> Result<GaitTracker, GaitConfigError> {
        let th = cfg.thresholds()?;
        Ok(GaitTracker {
            th,
            min_dwell: cfg.min_dwell_frames,
            heel_fraction: cfg.heel_fraction,
            toe_off_fraction: cfg.toe_off_fraction,
            toe_back_fraction: cfg.toe_off_fraction - cfg.share_hysteresis,
            feet: [Foot::START; FEET],
        })
    }

    /// The thresholds in use, N.
    pub fn thresholds(&self) -> Thresholds {
        self.th
    }

    /// Current phase per foot.
    pub fn phases(&self) -> [u32; FEET] {
        [self.feet[0].phase, self.feet[1].phase]
    }

    /// Forgets both feet (after a gap in the stream).
    pub fn reset(&mut self) {
        self.feet = [Foot::START; FEET];
    }

    /// Feeds one frame of force (`force[foot][slot]`, N) with its validity mask (bit
    /// `foot * MAX_CELLS + slot`). Returns the phase per foot and the [`event`] bits of the
    /// transitions in this frame.
    pub fn update(
        &mut self,
        force: &[[f32; MAX_CELLS]; FEET],
        valid_mask: u32,
    ) -> ([u32; FEET], u32) {
        let mut events = 0;
        for (foot, f) in force.iter().enumerate() {
            let bits = (valid_mask >> (foot * MAX_CELLS)) & ((1 << MAX_CELLS) - 1);
            events |= self.update_foot(foot, f, bits);
        }
        (self.phases(), events)
    }

    fn update_foot(&mut self, foot: usize, f: &[f32; MAX_CELLS], bits: u32) -> u32 {
        let st = &mut self.feet[foot];
        if bits & (1 << cell::TOE) == 0 || f.iter().any(|v| !v.is_finite()) {
            *st = Foot::START;
            return 0;
        }
        let mut load = 0.0;
        for (slot, &v) in f.iter().enumerate() {
            if bits & (1 << slot) != 0 {
                load += v.max(0.0);
            }
        }
        let toe = f[cell::TOE].max(0.0);
        let heel = if bits & (1 << cell::HEEL) != 0 {
            f[cell::HEEL].max(0.0)
        } else {
            0.0
        };
        let (heel_share, toe_share) = if load > 0.0 {
            (heel / load, toe / load)
        } else {
            (0.0, 0.0)
        };
        let unloaded = toe <= self.th.toe_n && load <= self.th.swing_load_n;
        st.dwell = st.dwell.saturating_add(1);
        st.since_contact_change = st.since_contact_change.saturating_add(1);
        // sub-phases need their own dwell; leaving the stance only the stance's, so a short
        // toe-off sub-phase does not delay the swing onset
        let can_change = st.dwell >= self.min_dwell;
        let can_lift = st.since_contact_change >= self.min_dwell;

        let mut ev = 0;
        let next = match st.phase {
            phase::UNKNOWN => {
                if load <= self.th.swing_load_n {
                    phase::SWING
                } else {
                    phase::SUPPORT
                }
            }
            phase::SWING => {
                if can_lift && load > self.th.stance_load_n {
                    ev |= heel_strike_event(foot);
                    phase::HEEL_STRIKE
                } else {
                    phase::SWING
                }
            }
            _ if unloaded && can_lift => {
                ev |= event::swing_onset(foot);
                phase::SWING
            }
            p if !can_change || unloaded => p,
            phase::HEEL_STRIKE if heel_share >= self.heel_fraction => phase::HEEL_STRIKE,
            _ if toe_share >= self.toe_off_fraction => phase::TOE_OFF,
            phase::TOE_OFF if toe_share > self.toe_back_fraction => phase::TOE_OFF,
            _ => phase::SUPPORT,
        };
        if next != st.phase {
            if (next == phase::SWING) != (st.phase == phase::SWING) {
                st.since_contact_change = 1;
            }
            st.phase = next;
            st.dwell = 1;
        }
        ev
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use exo_shared::payload::event::*;

    const ALL: u32 = 0b0111 | (0b0111 << MAX_CELLS);

    /// One foot's (heel, mid, toe) over a step: swing, heel strike, support, push-off, swing.
    /// Frames at 100 Hz; `t` in [0, 1) over a 1 s gait cycle; stance 0..0.6.
    fn step_force(t: f32, bw: f32) -> [f32; MAX_CELLS] {
        use std::f32::consts::PI;
        if t >= 0.6 {
            return [0.0; MAX_CELLS];
        }
        let u = t / 0.6; // stance progress
        let total = bw * (PI * u).sin().powf(0.5) * (1.0 + 0.2 * (2.0 * PI * u).cos().abs());
        let heel = (1.0 - u / 0.5).clamp(0.0, 1.0);
        let toe = ((u - 0.3) / 0.5).clamp(0.0, 1.0);
        let mid = (1.0 - heel - toe).max(0.0) + 0.1;
        let s = heel + mid + toe;
        [total * heel / s, total * mid / s, total * toe / s, 0.0]
    }

    struct Run {
        phases: Vec<[u32; 2]>,
        events: Vec<(usize, u32)>,
    }

    fn run(cfg: &GaitConfig, frames: &[[[f32; MAX_CELLS]; FEET]]) -> Run {
        let mut tr = GaitTracker::new(cfg).unwrap();
        let mut r = Run {
            phases: Vec::new(),
            events: Vec::new(),
        };
        for (i, f) in frames.iter().enumerate() {
            let (p, e) = tr.update(f, ALL);
            r.phases.push(p);
            if e != 0 {
                r.events.push((i, e));
            }
        }
        r
    }

    fn walking(cycles: usize, bw: f32) -> Vec<[[f32; MAX_CELLS]; FEET]> {
        (0..cycles * 100)
            .map(|i| {
                let t = (i % 100) as f32 / 100.0;
                let tr = ((i + 50) % 100) as f32 / 100.0; // right foot half a cycle later
                [step_force(t, bw), step_force(tr, bw)]
            })
            .collect()
    }

    #[test]
    fn clean_cycle_gives_all_phases_and_one_event_per_step() {
        let frames = walking(4, 700.0);
        let r = run(&GaitConfig::default(), &frames);
        let left_onsets: Vec<usize> = r
            .events
            .iter()
            .filter(|e| e.1 & SWING_ONSET_LEFT != 0)
            .map(|e| e.0)
            .collect();
        let left_hs: Vec<usize> = r
            .events
            .iter()
            .filter(|e| e.1 & HEEL_STRIKE_LEFT != 0)
            .map(|e| e.0)
            .collect();
        let right_onsets = r
            .events
            .iter()
            .filter(|e| e.1 & SWING_ONSET_RIGHT != 0)
            .count();
        assert_eq!(left_onsets.len(), 4, "{:?}", r.events);
        assert_eq!(right_onsets, 4, "{:?}", r.events);
        // the onset is where the toe force crosses 50 N (within a frame)
        for &i in &left_onsets {
            assert!(frames[i][0][cell::TOE] <= 50.0);
            assert!(frames[i - 1][0][cell::TOE] > 50.0, "frame {i}");
        }
        // heel strikes: the stance starts at load 0 (t = 0 too: the first frame is swing), so
        // within a few frames after each cycle start
        assert_eq!(left_hs.len(), 4, "{left_hs:?}");
        for &i in &left_hs {
            assert!(i % 100 <= 3, "{left_hs:?}");
        }
        // the order within a cycle (heel strike to heel strike): HS -> SUPPORT -> TOE_OFF -> SWING
        let left: Vec<u32> = r.phases.iter().map(|p| p[0]).collect();
        let mut seq: Vec<u32> = left[left_hs[1]..left_hs[2]].to_vec();
        seq.dedup();
        assert_eq!(
            seq,
            [
                phase::HEEL_STRIKE,
                phase::SUPPORT,
                phase::TOE_OFF,
                phase::SWING
            ],
            "{seq:?}"
        );
    }

    #[test]
    fn noise_around_the_threshold_does_not_chatter() {
        // noisy predicted force: the toe wobbles ±25 N around 50 N for 30 frames at the end of
        // stance, and swing carries noise up to 60 N
        let mut frames = walking(3, 700.0);
        let mut lcg = crate::model::testing::Lcg(42);
        for f in frames.iter_mut() {
            for foot in f.iter_mut() {
                for v in foot.iter_mut().take(3) {
                    *v += lcg.uniform(20.0);
                }
            }
        }
        let r = run(&GaitConfig::default(), &frames);
        let onsets = r
            .events
            .iter()
            .filter(|e| e.1 & SWING_ONSET_LEFT != 0)
            .count();
        let hs = r
            .events
            .iter()
            .filter(|e| e.1 & HEEL_STRIKE_LEFT != 0)
            .count();
        assert_eq!(onsets, 3, "{:?}", r.events);
        assert_eq!(hs, 3, "{:?}", r.events);

        // a flat toe signal dithering across the threshold in swing-like load never re-enters
        // stance, and one in stance-like load fires at most once
        let mut tr = GaitTracker::new(&GaitConfig::default()).unwrap();
        let mut fired = 0;
        for i in 0..200 {
            let toe = if i < 20 {
                400.0
            } else {
                50.0 + if i % 2 == 0 { 15.0 } else { -15.0 }
            };
            let (_, e) = tr.update(&[[0.0, 0.0, toe, 0.0], [300.0, 300.0, 100.0, 0.0]], ALL);
            fired += (e & SWING_ONSET_LEFT != 0) as u32;
            assert_eq!(e & HEEL_STRIKE_LEFT, 0, "frame {i}");
        }
        assert_eq!(fired, 1);
    }

    #[test]
    fn a_short_toe_off_does_not_delay_the_swing_onset() {
        let mut tr = GaitTracker::new(&GaitConfig::default()).unwrap();
        for _ in 0..20 {
            tr.update(&[[300.0, 200.0, 100.0, 0.0], [300.0; MAX_CELLS]], ALL);
        }
        // one frame of push-off, then the toe is at 40 N: the onset is in that very frame
        let (p, e) = tr.update(&[[10.0, 20.0, 300.0, 0.0], [300.0; MAX_CELLS]], ALL);
        assert_eq!((p[0], e), (phase::TOE_OFF, 0));
        let (p, e) = tr.update(&[[0.0, 5.0, 40.0, 0.0], [300.0; MAX_CELLS]], ALL);
        assert_eq!((p[0], e), (phase::SWING, SWING_ONSET_LEFT));
    }

    #[test]
    fn standing_does_not_fire() {
        let mut lcg = crate::model::testing::Lcg(1);
        let frames: Vec<_> = (0..1000)
            .map(|_| {
                let sway = lcg.uniform(30.0);
                [
                    [150.0 + sway, 100.0, 100.0 - sway, 0.0],
                    [150.0 - sway, 100.0, 100.0 + sway, 0.0],
                ]
            })
            .collect();
        let r = run(&GaitConfig::default(), &frames);
        assert!(r.events.is_empty(), "{:?}", r.events);
        assert!(r.phases.iter().all(|p| *p == [phase::SUPPORT; 2]));
    }

    #[test]
    fn start_of_walking_fires_once_on_the_first_toe_off() {
        // 1 s standing (both feet loaded), then the left foot pushes off and swings
        let mut frames: Vec<[[f32; MAX_CELLS]; FEET]> =
            vec![[[120.0, 120.0, 110.0, 0.0]; FEET]; 100];
        for i in 0..40 {
            let u = i as f32 / 40.0; // left shifts load onto the toe and unloads
            let left = [
                120.0 * (1.0 - u).max(0.0) * 0.3,
                60.0 * (1.0 - u),
                400.0 * (1.0 - u),
                0.0,
            ];
            frames.push([left, [200.0, 200.0, 200.0, 0.0]]);
        }
        for _ in 0..30 {
            frames.push([[0.0; MAX_CELLS], [200.0, 200.0, 250.0, 0.0]]);
        }
        let r = run(&GaitConfig::default(), &frames);
        assert_eq!(r.events.len(), 1, "{:?}", r.events);
        let (i, e) = r.events[0];
        assert_eq!(e, SWING_ONSET_LEFT);
        assert!((100..140).contains(&i));
        assert!(frames[i][0][cell::TOE] <= 50.0 && frames[i - 1][0][cell::TOE] > 50.0);
        assert_eq!(r.phases.last().unwrap(), &[phase::SWING, phase::SUPPORT]);
    }

    #[test]
    fn starting_in_the_air_and_invalid_force() {
        let mut tr = GaitTracker::new(&GaitConfig::default()).unwrap();
        let (p, e) = tr.update(&[[0.0; MAX_CELLS]; FEET], ALL);
        assert_eq!((p, e), ([phase::SWING; 2], 0));
        // right toe missing from the mask: unknown, no events
        let (p, e) = tr.update(
            &[[0.0; MAX_CELLS], [500.0; MAX_CELLS]],
            0b0111 | (0b0011 << MAX_CELLS),
        );
        assert_eq!((p, e), ([phase::SWING, phase::UNKNOWN], 0));
        // a foot with only a toe cell works
        let mut tr = GaitTracker::new(&GaitConfig::default()).unwrap();
        let mask = 1 << cell::TOE;
        let mut onsets = 0;
        for i in 0..300 {
            let toe = if (i / 50) % 2 == 0 { 400.0 } else { 0.0 };
            let (_, e) = tr.update(&[[0.0, 0.0, toe, 0.0], [0.0; MAX_CELLS]], mask);
            onsets += (e & SWING_ONSET_LEFT != 0) as u32;
        }
        assert_eq!(onsets, 3);
    }

    #[test]
    fn config_from_toml_and_body_weight() {
        let cfg: GaitConfig =
            toml::from_str("toe_threshold_n = 40.0\nmin_dwell_frames = 2\n").unwrap();
        assert_eq!(cfg.toe_threshold_n, 40.0);
        assert_eq!(cfg.swing_load_n, 80.0);
        let cfg: GaitConfig = toml::from_str(
            "body_mass_kg = 70.0\n[body_weight_relative]\ntoe_threshold = 0.07\nswing_load = 0.12\nhysteresis = 0.05\n",
        )
        .unwrap();
        let th = cfg.thresholds().unwrap();
        assert!((th.toe_n - 0.07 * 70.0 * G).abs() < 1e-3);
        assert!((th.stance_load_n - 0.17 * 70.0 * G).abs() < 1e-3);
        let mut no_mass = cfg.clone();
        no_mass.body_mass_kg = None;
        assert_eq!(no_mass.thresholds(), Err(GaitConfigError::MissingBodyMass));
        let bad = GaitConfig {
            swing_load_n: 10.0,
            ..GaitConfig::default()
        };
        let e = GaitTracker::new(&bad).unwrap_err().to_string();
        assert!(e.contains("swing_load_n"), "{e}");
        assert!(toml::from_str::<GaitConfig>("toe_treshold_n = 1.0").is_err());
    }
}
