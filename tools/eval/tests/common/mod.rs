//! What the end-to-end tests of `exo-eval` share: the kit's synthetic dataset
//! ([`exo_testkit::dataset`]) with two bouts per trial, scratch directories, the binary.

#![allow(dead_code)]

use std::path::Path;
use std::process::{Command, Output};

pub use exo_testkit::dataset::Synth;

/// A scratch directory of the test kit ([`exo_testkit::temp_dir`]): removed when the test
/// passes, kept when it fails.
pub fn tmp_dir(name: &str) -> exo_testkit::TempDir {
    exo_testkit::temp_dir(&format!("eval-{name}"))
}

/// Writes `subjects` × `trials` trials of `secs` s (at least 9) of two bouts each
/// ([`exo_testkit::dataset::Walk::Bouts`]); the last trial of each subject is listed as random.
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

/// Writes the dataset `c` describes.
pub fn write_dataset_with(root: &Path, c: &Synth) {
    c.write(root)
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

/// A JSON file the run wrote.
pub fn json(p: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap()
}

/// A JSON array of strings.
pub fn strings(v: &serde_json::Value) -> Vec<String> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_str().unwrap().to_string())
        .collect()
}

/// The smallest training that runs the path: tests check the path, not the accuracy.
pub const TINY: &[&str] = &[
    "--epochs", "1", "--stride", "10", "--hidden", "8", "--jobs", "2",
];

/// Runs `exo-eval kfold` with [`TINY`] trainings (and `--keep-models` when given) and returns
/// its `kfold-<over>.json`.
pub fn kfold(
    data: &Path,
    out: &Path,
    over: &str,
    folds: &str,
    keep: Option<&Path>,
) -> serde_json::Value {
    let mut args = vec![
        "kfold",
        "--data",
        data.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--over",
        over,
        "--folds",
        folds,
    ];
    args.extend_from_slice(TINY);
    if let Some(k) = keep {
        args.extend_from_slice(&["--keep-models", k.to_str().unwrap()]);
    }
    let o = exo_eval(&args);
    ok(&o);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains(&format!("folds over {over}: MAE")),
        "{stdout}"
    );
    json(&out.join(format!("kfold-{over}.json")))
}
