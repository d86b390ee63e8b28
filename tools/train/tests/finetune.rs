//! Training on from a model (`exo-train --init`): with no epoch it is the model itself (weights
//! and scaling kept, only the wearer's calibration new); with epochs it starts where the model
//! is and never ends worse on the validation blocks than it started; a model of another shape or
//! other measures is refused by what differs.

mod common;

use exo_predict::gait::GaitConfig;
use exo_predict::model::Model;
use exo_shared::dataset::read_dataset;
use exo_train::config::TrainConfig;
use exo_train::data::Split;
use exo_train::finetune::Init;
use exo_train::trials::Data;
use exo_train::{train_and_save, train_from_and_save};

fn cfg() -> TrainConfig {
    TrainConfig {
        n: 10,
        s: 10,
        hidden: 16,
        fc: vec![8],
        epochs: 8,
        batch: 64,
        lr: 1e-2,
        stride: 2,
        patience: 3,
        ..TrainConfig::default()
    }
}

fn labels(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

#[test]
fn fine_tuning_starts_from_the_pooled_model_and_keeps_its_scaling() {
    let dir = common::tmp_dir("finetune");
    common::write_dataset(&dir.join("data"), 3, 4, 12.0);
    let data = Data::from_dataset(&read_dataset(&dir.join("data")).unwrap()).unwrap();
    let gait = GaitConfig::default();
    // pooled on s01, s02; the new wearer s03: its t01 to tune, t03 + t04 to test
    let pooled_path = dir.join("pooled.safetensors");
    train_and_save(
        &data,
        &Split::Loso(labels(&["s03"])),
        &cfg(),
        &gait,
        &pooled_path,
        |_, _| {},
    )
    .unwrap();
    let pooled = Model::load(&pooled_path).unwrap();
    let init = Init::from_model(&pooled, &cfg(), &data).unwrap();
    let wearer = Split::Trials {
        train: labels(&["s03/t01"]),
        test: labels(&["s03/t03", "s03/t04"]),
    };

    // no epoch: the pooled network itself
    let zero = TrainConfig { epochs: 0, ..cfg() };
    let same_path = dir.join("same.safetensors");
    let o = train_from_and_save(
        &data,
        &wearer,
        &zero,
        Some(&init),
        &gait,
        &same_path,
        |_, _| {},
    )
    .unwrap();
    assert_eq!((o.epochs_run, o.best_epoch), (0, 0));
    let same = Model::load(&same_path).unwrap();
    assert_eq!(same.file_lstm(), pooled.file_lstm());
    assert_eq!(same.fc(), pooled.fc());
    let (a, b) = (same.file_meta(), pooled.file_meta());
    assert_eq!(a.input_norm, b.input_norm);
    assert_eq!(a.output_scale, b.output_scale);
    assert_eq!(
        a.load.as_ref().map(|l| l.reference_n),
        b.load.as_ref().map(|l| l.reference_n)
    );
    assert_eq!(
        a.training["init"].as_str(),
        Some(format!("{:016x}", pooled.model_id()).as_str())
    );

    // epochs: starts at the pooled model's validation loss and ends no worse
    let mut first_val = None;
    let tuned_path = dir.join("tuned.safetensors");
    let t = train_from_and_save(
        &data,
        &wearer,
        &cfg(),
        Some(&init),
        &gait,
        &tuned_path,
        |e, _| {
            first_val.get_or_insert(e.val_mse);
        },
    )
    .unwrap();
    assert!(t.epochs_run >= 1);
    assert!(t.best_val_mse.is_finite());
    let tuned = Model::load(&tuned_path).unwrap();
    if t.best_epoch == 0 {
        assert_eq!(
            tuned.file_lstm(),
            pooled.file_lstm(),
            "epoch 0 was best: kept"
        );
    } else {
        assert_ne!(tuned.file_lstm(), pooled.file_lstm(), "trained on: changed");
    }
    // the scaling stays the pooled model's either way
    assert_eq!(tuned.file_meta().input_norm, pooled.file_meta().input_norm);
    assert_eq!(
        tuned.file_meta().output_scale,
        pooled.file_meta().output_scale
    );

    // the wearer's validation loss of the tuned model is at most the pooled one's
    let pooled_val = {
        let o = train_from_and_save(
            &data,
            &wearer,
            &zero,
            Some(&init),
            &gait,
            &same_path,
            |_, _| {},
        )
        .unwrap();
        o.best_val_mse
    };
    assert!(
        t.best_val_mse <= pooled_val,
        "tuned validation MSE {} above the pooled model's {pooled_val}",
        t.best_val_mse
    );
    assert!(first_val.is_some());
}

#[test]
fn a_model_of_another_shape_or_measures_is_refused_by_what_differs() {
    let dir = common::tmp_dir("finetune-refused");
    common::write_dataset(&dir.join("data"), 2, 3, 10.0);
    let data = Data::from_dataset(&read_dataset(&dir.join("data")).unwrap()).unwrap();
    let p = dir.join("m.safetensors");
    let small = TrainConfig { epochs: 1, ..cfg() };
    train_and_save(
        &data,
        &Split::Pooled,
        &small,
        &GaitConfig::default(),
        &p,
        |_, _| {},
    )
    .unwrap();
    let m = Model::load(&p).unwrap();
    let err = |c: TrainConfig| format!("{:#}", Init::from_model(&m, &c, &data).unwrap_err());
    let e = err(TrainConfig {
        hidden: 32,
        ..small.clone()
    });
    assert!(e.contains("LSTM 16") && e.contains("LSTM 32"), "{e}");
    let e = err(TrainConfig {
        s: 20,
        ..small.clone()
    });
    assert!(e.contains("s = 10") && e.contains("s = 20"), "{e}");
    let e = err(TrainConfig {
        align: false,
        ..small.clone()
    });
    assert!(e.contains("with IMU alignment"), "{e}");
    let e = err(TrainConfig {
        load_norm: false,
        ..small.clone()
    });
    assert!(e.contains("load-relative"), "{e}");
    assert!(Init::from_model(&m, &small, &data).is_ok());
}
