//! End to end on a small synthetic dataset: train (paper, pooled and leave-subjects-out
//! splits), write the model file, load it back, and check that it learned something (its test
//! MAE is well below that of always predicting the training mean) and that a seed reproduces
//! the same model bit for bit.

mod common;

use exo_predict::gait::GaitConfig;
use exo_predict::model::ModelFile;
use exo_shared::dataset::read_dataset;
use exo_train::config::TrainConfig;
use exo_train::data::Split;
use exo_train::train_and_save;
use exo_train::trials::Data;

fn cfg() -> TrainConfig {
    TrainConfig {
        n: 10,
        s: 10,
        hidden: 16,
        fc: vec![8],
        epochs: 12,
        batch: 64,
        lr: 1e-2,
        stride: 2,
        patience: 4,
        ..TrainConfig::default()
    }
}

/// MAE of predicting each cell's mean over the test frames (a baseline any model must beat).
fn mean_baseline(data: &Data, test: &[String]) -> f64 {
    let no = data.n_outputs();
    let rows: Vec<&[f32]> = data
        .trials
        .iter()
        .filter(|t| test.contains(&t.label()))
        .flat_map(|t| t.y.chunks_exact(no))
        .collect();
    let mean: Vec<f64> = (0..no)
        .map(|k| rows.iter().map(|r| r[k] as f64).sum::<f64>() / rows.len() as f64)
        .collect();
    rows.iter()
        .map(|r| {
            r.iter()
                .zip(&mean)
                .map(|(v, m)| (*v as f64 - m).abs())
                .sum::<f64>()
        })
        .sum::<f64>()
        / (rows.len() * no) as f64
}

#[test]
fn trains_writes_and_reloads_a_useful_model() {
    let dir = common::tmp_dir("small");
    common::write_dataset(&dir.join("data"), 2, 4, 12.0);
    let ds = read_dataset(&dir.join("data")).unwrap();
    let data = Data::from_dataset(&ds).unwrap();
    assert_eq!(data.n_inputs(), 12);
    assert_eq!(data.n_outputs(), 6);

    let out = dir.join("pooled.safetensors");
    let mut epochs = 0;
    let o = train_and_save(
        &data,
        &Split::Pooled,
        &cfg(),
        &GaitConfig::default(),
        &out,
        |_, _| epochs += 1,
    )
    .unwrap();
    assert!((1..=12).contains(&epochs));
    let model = ModelFile::load(&out).unwrap();
    assert_eq!(model.model_id(), o.model_id);
    assert_eq!((model.window(), model.horizon()), (10, 10));
    assert_eq!(model.sites(), ["shank_left", "shank_right"]);
    let meta = model.meta();
    assert_eq!(meta.metrics["test_trials"].as_array().unwrap().len(), 4); // t03 + t04 per subject
    assert!(
        meta.metrics["mae_per_cell_n"]["left_toe"]
            .as_f64()
            .is_some()
    );
    assert!(meta.training["config"]["hidden"].as_u64() == Some(16));
    assert!(meta.fingerprint().is_some());

    let baseline = mean_baseline(&data, &o.metrics.trials);
    assert!(
        o.metrics.mae_n < 0.6 * baseline,
        "test MAE {:.1} N is not clearly below the mean predictor's {baseline:.1} N",
        o.metrics.mae_n
    );
    // the swing onsets are found at all in the test trials
    assert!(
        o.metrics.swing_onset_walking.matched > 0,
        "{:?}",
        o.metrics.swing_onset_walking
    );

    // same seed, same data: the same file
    let out2 = dir.join("pooled2.safetensors");
    let o2 = train_and_save(
        &data,
        &Split::Pooled,
        &cfg(),
        &GaitConfig::default(),
        &out2,
        |_, _| {},
    )
    .unwrap();
    assert_eq!(
        o2.model_id, o.model_id,
        "training is not reproducible for a seed"
    );
    // another seed: another model
    let other = TrainConfig { seed: 9, ..cfg() };
    let o3 = train_and_save(
        &data,
        &Split::Pooled,
        &other,
        &GaitConfig::default(),
        &dir.join("p3.safetensors"),
        |_, _| {},
    )
    .unwrap();
    assert_ne!(o3.model_id, o.model_id);
}

#[test]
fn paper_and_loso_splits() {
    let dir = common::tmp_dir("splits");
    common::write_dataset(&dir.join("data"), 3, 3, 8.0);
    let data = Data::from_dataset(&read_dataset(&dir.join("data")).unwrap()).unwrap();
    let quick = TrainConfig { epochs: 2, ..cfg() };

    let o = train_and_save(
        &data,
        &Split::Paper("s02".into()),
        &quick,
        &GaitConfig::default(),
        &dir.join("s02.st"),
        |_, _| {},
    )
    .unwrap();
    assert_eq!(o.metrics.trials, ["s02/t02", "s02/t03"]);
    let m = ModelFile::load(dir.join("s02.st")).unwrap();
    let train: Vec<&str> = m.meta().training["train_trials"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    assert_eq!(train, ["s02/t01"]);

    let o = train_and_save(
        &data,
        &Split::Loso(vec!["s03".into()]),
        &quick,
        &GaitConfig::default(),
        &dir.join("loso.st"),
        |_, _| {},
    )
    .unwrap();
    assert_eq!(o.metrics.trials, ["s03/t01", "s03/t02", "s03/t03"]);
    assert_eq!(o.metrics.mae_per_subject_n.len(), 1);

    let e = train_and_save(
        &data,
        &Split::Loso(vec!["s09".into()]),
        &quick,
        &GaitConfig::default(),
        &dir.join("x.st"),
        |_, _| {},
    )
    .err()
    .unwrap();
    assert!(format!("{e:#}").contains("s09"), "{e:#}");
}
