//! A small synthetic walking dataset for the tests: two shank IMUs and three cells per foot at
//! 100 Hz, standing at the start and end of each trial and walking (1 Hz cadence, left foot
//! first) in between. The shank's angular velocity leads the plantar force, so the future force
//! is predictable from past IMU frames, as in the paper.

#![allow(dead_code)]

use std::collections::BTreeMap;
use std::f32::consts::PI;
use std::path::Path;

use exo_shared::dataset::{DatasetMeta, SubjectMeta, Trial, write_meta, write_trial};
use exo_shared::payload::{FEET, MAX_CELLS, MAX_IMUS};

/// A scratch directory of the test kit ([`exo_testkit::temp_dir`]): removed when the test
/// passes, kept when it fails.
pub fn tmp_dir(name: &str) -> exo_testkit::TempDir {
    exo_testkit::temp_dir(&format!("train-{name}"))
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

/// Writes `subjects` × `trials` trials of `secs` seconds; the last trial of each subject is
/// listed as random.
pub fn write_dataset(root: &Path, subjects: usize, trials: usize, secs: f32) {
    let mut meta = DatasetMeta::default();
    let mask = 0b0111 | (0b0111 << MAX_CELLS);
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
        let cadence = 0.9 + 0.1 * s as f32;
        for k in 0..trials {
            let name = format!("t{:02}", k + 1);
            let mut t = Trial::new(
                &name,
                vec!["shank_left".into(), "shank_right".into()],
                mask,
                false,
            );
            let frames = (secs * 100.0) as usize;
            let (walk_from, walk_to) = (1.0 + 0.2 * k as f32, secs - 1.5);
            for i in 0..frames {
                let time = i as f32 / 100.0;
                let walking = time >= walk_from && time < walk_to;
                let phase = if walking {
                    (time - walk_from) * cadence
                } else {
                    0.0
                };
                let mut imu = [[0f32; 6]; MAX_IMUS];
                let mut force = [[0f32; MAX_CELLS]; FEET];
                for foot in 0..FEET {
                    // left foot starts with its swing (phase 0.6), the right stays in stance
                    let u = (phase + 0.6 + 0.5 * foot as f32).fract();
                    let f = if walking {
                        foot_force(u, bw)
                    } else {
                        [bw * 0.2, bw * 0.15, bw * 0.15]
                    };
                    force[foot][..3].copy_from_slice(&f);
                    // shank angular velocity leads the foot's loading by a quarter cycle
                    let w = if walking {
                        3.0 * (2.0 * PI * (u + 0.25)).sin()
                    } else {
                        0.0
                    };
                    imu[foot] = [
                        0.5 * w + rnd() * 0.2,
                        9.81 + 0.8 * w.abs() + rnd() * 0.2,
                        rnd() * 0.2,
                        rnd() * 0.05,
                        rnd() * 0.05,
                        w + rnd() * 0.05,
                    ];
                }
                t.t.push(time as f64);
                t.imu.push(imu);
                t.force.push(force);
            }
            write_trial(&root.join(&id).join(format!("{name}.csv")), &t).unwrap();
        }
        meta.subjects.insert(
            id,
            SubjectMeta {
                body_mass_kg: Some((bw / 9.81) as f64),
                random_trials: vec![format!("t{trials:02}")],
                notes: BTreeMap::new(),
            },
        );
    }
    write_meta(root, &meta).unwrap();
}
