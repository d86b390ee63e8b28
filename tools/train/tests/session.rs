//! `exo-calibrate`'s step (`exo_predict::session::calibrate`): a wearer's recording makes the
//! model independent of how the sensors were strapped on (a trial turned upside down and
//! rotated predicts what the original predicts), the load comes from the recording's force or
//! is given, and what cannot be calibrated is refused by site. On real walking (the Moticon
//! fixtures, foot IMUs): the swing's asymmetry fixes the axis sign there, as on people.

mod common;

use exo_predict::gait::GaitConfig;
use exo_predict::lstm::reference_forward;
use exo_predict::model::Model;
use exo_predict::session::{LoadFrom, SessionError, calibrate};
use exo_shared::dataset::{Trial, read_dataset};
use exo_train::config::TrainConfig;
use exo_train::data::Split;
use exo_train::train_and_save;
use exo_train::trials::Data;

fn rotate(t: &Trial, q: [[f32; 3]; 3]) -> Trial {
    let mut r = t.clone();
    for row in &mut r.imu {
        for site in row.iter_mut().take(t.sites.len()) {
            for off in [0, 3] {
                let v = [site[off], site[off + 1], site[off + 2]];
                for i in 0..3 {
                    site[off + i] = (0..3).map(|j| q[i][j] * v[j]).sum();
                }
            }
        }
    }
    r
}

fn window(t: &Trial, end: usize, n: usize) -> Vec<Vec<f32>> {
    (end + 1 - n..=end)
        .map(|k| {
            t.imu[k][..t.sites.len()]
                .iter()
                .flatten()
                .copied()
                .collect()
        })
        .collect()
}

#[test]
fn a_wearers_recording_undoes_how_the_sensors_were_strapped_on() {
    let dir = common::tmp_dir("session");
    let fixtures =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/moticon");
    let files: Vec<_> = [
        "230927_102114.txt",
        "230927_102137.txt",
        "230927_102231.txt",
    ]
    .iter()
    .map(|f| fixtures.join(f))
    .collect();
    let names: Vec<String> = ["t01", "t02", "t03"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    exo_import::import_moticon(&files, &dir.join("data"), "p01", &names, false).unwrap();
    let ds = read_dataset(&dir.join("data")).unwrap();
    let data = Data::from_dataset(&ds).unwrap();
    let cfg = TrainConfig {
        n: 10,
        s: 10,
        hidden: 8,
        fc: vec![8],
        epochs: 2,
        stride: 4,
        ..TrainConfig::default()
    };
    let path = dir.join("m.safetensors");
    let split = Split::Trials {
        train: vec!["p01/t01".into(), "p01/t02".into()],
        test: vec!["p01/t03".into()],
    };
    train_and_save(
        &data,
        &split,
        &cfg,
        &GaitConfig::default(),
        &path,
        |_, _| {},
    )
    .unwrap();
    let model = Model::load(&path).unwrap();
    assert!(model.file_meta().align.is_some());

    let t = ds.subjects[0].trials[2].clone();
    // upside down (180° about the sensor's y, the swing axis of these recordings), then 20°
    // about its z (strapped at another angle)
    let (c, s) = (20f32.to_radians().cos(), 20f32.to_radians().sin());
    let flip = rotate(&t, [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]);
    let turned = rotate(&flip, [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]);

    let a = calibrate(&model, &t, LoadFrom::Recording, "t").unwrap();
    let b = calibrate(&model, &turned, LoadFrom::Recording, "turned").unwrap();
    assert_eq!(a.rotations.len(), 2);
    // the foot's swing here is too symmetric for its sign: reported, and a turn about the
    // vertical (facing backwards) would not be undone; the turns above keep the sign rule
    assert_eq!(a.sign_unresolved, ["foot_left", "foot_right"]);
    assert_eq!(a.load, b.load, "the load does not depend on the IMU");
    let (mut worst, mut uncal) = (0f32, 0f32);
    for end in (40..t.len()).step_by(37) {
        let pa = reference_forward(&a.model, &window(&t, end, 10));
        let pb = reference_forward(&b.model, &window(&turned, end, 10));
        // the original wearer's calibration on the turned sensors: what no recalibration gives
        let pc = reference_forward(&a.model, &window(&turned, end, 10));
        for k in 0..pa.len() {
            worst = worst.max((pa[k] - pb[k]).abs());
            uncal = uncal.max((pa[k] - pc[k]).abs());
        }
    }
    assert!(worst < 0.05, "calibrated outputs differ by {worst} N");
    assert!(
        uncal > 1.0,
        "the turned sensors changed nothing ({uncal} N): the test shows nothing"
    );

    // the load: from the force, given, or the model's
    let meta_load = |m: &Model| m.file_meta().load.as_ref().unwrap().wearer_n;
    assert_eq!(Some(meta_load(&a.model)), a.load);
    let g = calibrate(&model, &t, LoadFrom::Given(612.5), "t").unwrap();
    assert_eq!(g.load, Some(612.5));
    let k = calibrate(&model, &t, LoadFrom::Model, "t").unwrap();
    assert_eq!(
        k.load,
        model.file_meta().load.as_ref().map(|l| l.reference_n)
    );

    // an IMU-only recording needs the load given or kept
    let mut imu_only = t.clone();
    imu_only.force_mask = 0;
    match calibrate(&model, &imu_only, LoadFrom::Recording, "imu") {
        Err(SessionError::NoForce { cell }) => assert_eq!(cell, "left_heel"),
        other => panic!("{:?}", other.map(|c| c.load)),
    }
    assert!(calibrate(&model, &imu_only, LoadFrom::Given(700.0), "imu").is_ok());

    // standing only: no swing axis; a missing site: named
    let mut standing = t.clone();
    for row in &mut standing.imu {
        for site in row.iter_mut() {
            site[3..].fill(0.0);
        }
    }
    let e = calibrate(&model, &standing, LoadFrom::Recording, "s")
        .unwrap_err()
        .to_string();
    assert!(e.contains("site foot_left") && e.contains("walking"), "{e}");
    let mut renamed = t.clone();
    renamed.sites[1] = "shank_right".into();
    let e = calibrate(&model, &renamed, LoadFrom::Recording, "r")
        .unwrap_err()
        .to_string();
    assert!(e.contains("\"foot_right\""), "{e}");
}
