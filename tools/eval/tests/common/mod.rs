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
