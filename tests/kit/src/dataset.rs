//! A tiny synthetic walking dataset for the tests of the training and evaluation tools: two shank IMUs and three cells per foot at 100 Hz, standing, walking, standing.
//! The shank's angular velocity leads the plantar force by a quarter cycle, so the future force
//! is predictable from past IMU frames, as in the paper. Optionally an `assist_switch` column
//! pressed shortly before each swing.

use std::collections::BTreeMap;
use std::f32::consts::PI;
use std::path::Path;

use exo_shared::dataset::{DatasetMeta, SubjectMeta, Trial, write_meta, write_trial};
use exo_shared::payload::{FEET, MAX_CELLS, MAX_IMUS};

/// How each trial walks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Walk {
    /// Two bouts of 2.5 s at 1 Hz (left foot lifting first, both feet loaded when a bout
    /// starts) with a 1.5 s pause: starts of walking and walking onsets in every trial.
    Bouts,
    /// One walk from 1 + 0.2·k s (trial k) to 1.5 s before the end, at 0.9 + 0.1·s Hz
    /// (subject s), the left foot starting with its swing.
    Continuous,
}

/// The shape of a synthetic dataset.
#[derive(Debug, Clone)]
pub struct Synth {
    pub subjects: usize,
    pub trials: usize,
    /// Length of each trial, s (at least `standing_s` + 9 with [`Walk::Bouts`]).
    pub secs: f32,
    pub walk: Walk,
    pub switch: bool,
    /// Only the heel and toe cells of each foot (no mid cell).
    pub heel_toe_only: bool,
    /// `body_mass_kg` in dataset.toml.
    pub body_mass: bool,
    /// Extra quiet standing before the first bout, s.
    pub standing_s: f32,
}

impl Default for Synth {
    fn default() -> Self {
        Synth {
            subjects: 1,
            trials: 3,
            secs: 10.0,
            walk: Walk::Bouts,
            switch: false,
            heel_toe_only: false,
            body_mass: true,
            standing_s: 0.0,
        }
    }
}

/// Force of one foot at gait phase `u` in [0, 1) (stance 0..0.6), body weight `bw` N.
fn foot_force(u: f32, bw: f32) -> [f32; 3] {
    if u >= 0.6 {
        return [0.0; 3];
    }
    let p = u / 0.6;
    let total = bw * (PI * p).sin().sqrt();
    let heel = (1.0 - p / 0.5).clamp(0.0, 1.0);
    let toe = ((p - 0.3) / 0.5).clamp(0.0, 1.0);
    let mid = (1.0 - heel - toe).max(0.0) + 0.1;
    let s = heel + mid + toe;
    [total * heel / s, total * mid / s, total * toe / s]
}

impl Synth {
    /// The gait phase of `foot` at `time` in trial `k` of subject `s` (None: standing).
    fn phase(&self, time: f32, s: usize, k: usize, foot: usize) -> Option<f32> {
        match self.walk {
            Walk::Bouts => {
                let start = self.standing_s + 1.5 + 0.1 * k as f32;
                let bouts = [(start, start + 2.5), (start + 4.0, start + 6.5)];
                let (a, _) = bouts.iter().find(|(a, b)| time >= *a && time < *b)?;
                Some((time - a + 0.52 + 0.5 * foot as f32).fract())
            }
            Walk::Continuous => {
                let (from, to) = (1.0 + 0.2 * k as f32, self.secs - 1.5);
                if time < from || time >= to {
                    return None;
                }
                let phase = (time - from) * (0.9 + 0.1 * s as f32);
                Some((phase + 0.6 + 0.5 * foot as f32).fract())
            }
        }
    }

    /// Writes the dataset into `root`; the last trial of each subject is listed as random.
    pub fn write(&self, root: &Path) {
        if self.walk == Walk::Bouts {
            assert!(self.secs >= 9.0 + self.standing_s);
        }
        let mut meta = DatasetMeta {
            description: "synthetic test dataset (exo-testkit)".into(),
            ..DatasetMeta::default()
        };
        let mask = if self.heel_toe_only {
            0b0101 | (0b0101 << MAX_CELLS)
        } else {
            0b0111 | (0b0111 << MAX_CELLS)
        };
        let mut noise = 12345u64;
        let mut rnd = move || {
            noise = noise
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((noise >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        };
        for s in 0..self.subjects {
            let id = format!("s{:02}", s + 1);
            let bw = 600.0 + 80.0 * s as f32;
            for k in 0..self.trials {
                let name = format!("t{:02}", k + 1);
                let sites = vec!["shank_left".into(), "shank_right".into()];
                let mut t = Trial::new(&name, sites, mask, self.switch);
                for i in 0..(self.secs * 100.0) as usize {
                    let time = i as f32 / 100.0;
                    let mut imu = [[0f32; 6]; MAX_IMUS];
                    let mut force = [[0f32; MAX_CELLS]; FEET];
                    let mut pressed = false;
                    for foot in 0..FEET {
                        let u = self.phase(time, s, k, foot);
                        let f = match u {
                            Some(u) => foot_force(u, bw),
                            None => [bw * 0.2, bw * 0.15, bw * 0.15],
                        };
                        force[foot][..3].copy_from_slice(&f);
                        let w = u
                            .map(|u| 3.0 * (2.0 * PI * (u + 0.25)).sin())
                            .unwrap_or(0.0);
                        imu[foot] = [
                            0.5 * w + rnd() * 0.2,
                            9.81 + 0.8 * w.abs() + rnd() * 0.2,
                            rnd() * 0.2,
                            rnd() * 0.05,
                            rnd() * 0.05,
                            w + rnd() * 0.05,
                        ];
                        pressed |= u.is_some_and(|u| (0.52..0.58).contains(&u));
                    }
                    t.t.push(time as f64);
                    t.imu.push(imu);
                    t.force.push(force);
                    if let Some(sw) = t.assist_switch.as_mut() {
                        sw.push(pressed as u8);
                    }
                }
                write_trial(&root.join(&id).join(format!("{name}.csv")), &t).unwrap();
            }
            meta.subjects.insert(
                id,
                SubjectMeta {
                    body_mass_kg: self.body_mass.then_some((bw / 9.80665) as f64),
                    random_trials: vec![format!("t{:02}", self.trials)],
                    notes: BTreeMap::new(),
                },
            );
        }
        write_meta(root, &meta).unwrap();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_walks_stand_walk_and_stand_again() {
        for walk in [Walk::Bouts, Walk::Continuous] {
            let c = Synth {
                walk,
                ..Synth::default()
            };
            assert_eq!(c.phase(0.5, 0, 0, 0), None, "{walk:?} starts standing");
            assert!(c.phase(3.0, 0, 0, 0).is_some(), "{walk:?} walks");
            assert_eq!(c.phase(9.9, 0, 0, 0), None, "{walk:?} ends standing");
        }
        let dir = crate::temp_dir("kit-dataset");
        Synth::default().write(dir.path());
        let ds = exo_shared::dataset::read_dataset(dir.path()).unwrap();
        assert_eq!(ds.subjects[0].trials.len(), 3);
    }
}
