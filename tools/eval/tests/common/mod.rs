//! A tiny synthetic dataset for the end-to-end tests: two shank IMUs and three cells per foot at
//! 100 Hz; each trial stands, walks two bouts (1 Hz cadence, left foot lifting first) with a 1.5 s pause
//! between them, and stands again, so it has starts of walking and walking onsets. The shank's
//! angular velocity leads the force, so the future force is predictable from past IMU frames.
//! Optionally an `assist_switch` column pressed shortly before each swing.

#![allow(dead_code)]

use std::collections::BTreeMap;
use std::f32::consts::PI;
use std::path::Path;
use std::process::{Command, Output};

use exo_shared::dataset::{DatasetMeta, SubjectMeta, Trial, write_meta, write_trial};
use exo_shared::payload::{FEET, MAX_CELLS, MAX_IMUS};

/// A scratch directory of the test kit ([`exo_testkit::temp_dir`]): removed when the test
/// passes, kept when it fails.
pub fn tmp_dir(name: &str) -> exo_testkit::TempDir {
    exo_testkit::temp_dir(&format!("eval-{name}"))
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

/// Writes `subjects` × `trials` trials of `secs` s (at least 9); the last trial of each subject
/// is listed as random.
pub fn write_dataset(root: &Path, subjects: usize, trials: usize, secs: f32, switch: bool) {
    write_dataset_with(
        root,
        &Synth {
            subjects,
            trials,
            secs,
            switch,
            ..Synth::default()
        },
    )
}

/// The shape of a synthetic dataset.
#[derive(Debug, Clone)]
pub struct Synth {
    pub subjects: usize,
    pub trials: usize,
    /// Length of each trial, s (at least `standing_s` + 9).
    pub secs: f32,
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
            switch: false,
            heel_toe_only: false,
            body_mass: true,
            standing_s: 0.0,
        }
    }
}

/// Writes the dataset `c` describes (see [`write_dataset`]).
pub fn write_dataset_with(root: &Path, c: &Synth) {
    let (subjects, trials, secs, switch) = (c.subjects, c.trials, c.secs, c.switch);
    assert!(secs >= 9.0 + c.standing_s);
    let mut meta = DatasetMeta {
        description: "exo-eval test dataset".into(),
        ..DatasetMeta::default()
    };
    let mask = if c.heel_toe_only {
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
    for s in 0..subjects {
        let id = format!("s{:02}", s + 1);
        let bw = 600.0 + 80.0 * s as f32;
        for k in 0..trials {
            let name = format!("t{:02}", k + 1);
            let mut t = Trial::new(
                &name,
                vec!["shank_left".into(), "shank_right".into()],
                mask,
                switch,
            );
            let start = c.standing_s + 1.5 + 0.1 * k as f32;
            let bouts = [(start, start + 2.5), (start + 4.0, start + 6.5)];
            for i in 0..(secs * 100.0) as usize {
                let time = i as f32 / 100.0;
                let bout = bouts.iter().find(|(a, b)| time >= *a && time < *b);
                let mut imu = [[0f32; 6]; MAX_IMUS];
                let mut force = [[0f32; MAX_CELLS]; FEET];
                let mut pressed = false;
                for foot in 0..FEET {
                    // both feet loaded when a bout starts: the left near its toe-off, the right after heel strike
                    let u = bout.map(|(a, _)| (time - a + 0.52 + 0.5 * foot as f32).fract());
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
                body_mass_kg: c.body_mass.then_some((bw / 9.80665) as f64),
                random_trials: vec![format!("t{trials:02}")],
                notes: BTreeMap::new(),
            },
        );
    }
    write_meta(root, &meta).unwrap();
}

/// Runs the `exo-eval` binary of this build (logs at `warn`).
pub fn exo_eval(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_exo-eval"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("running exo-eval")
}

/// Asserts that `exo-eval` succeeded, with its stderr when it did not.
pub fn ok(out: &Output) {
    assert!(
        out.status.success(),
        "exo-eval failed: {}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
}
