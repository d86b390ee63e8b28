//! What the tests of `exo-train` share: the kit's synthetic dataset
//! ([`exo_testkit::dataset`]) with one walk per trial, scratch directories.

#![allow(dead_code)]

use std::path::Path;

use exo_testkit::dataset::{Synth, Walk};

/// A scratch directory of the test kit ([`exo_testkit::temp_dir`]): removed when the test
/// passes, kept when it fails.
pub fn tmp_dir(name: &str) -> exo_testkit::TempDir {
    exo_testkit::temp_dir(&format!("train-{name}"))
}

/// Writes `subjects` × `trials` trials of `secs` seconds of one walk each
/// ([`Walk::Continuous`]); the last trial of each subject is listed as random.
pub fn write_dataset(root: &Path, subjects: usize, trials: usize, secs: f32) {
    Synth {
        subjects,
        trials,
        secs,
        walk: Walk::Continuous,
        ..Synth::default()
    }
    .write(root)
}
