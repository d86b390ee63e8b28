//! Imports recordings made with other systems into the dataset format
//! (`exo_shared::dataset`, `docs/dataset-format.md`), so `exo-train` and `exo-eval` run on them
//! as they are. One module per source format: [`moticon`] (Moticon OpenGo text exports).

pub mod moticon;

use std::path::{Path, PathBuf};

use exo_shared::dataset::{DatasetError, read_meta, write_meta, write_trial};

/// An import that could not be done.
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    #[error(transparent)]
    Moticon(#[from] moticon::MoticonError),
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error("{path}: {detail}")]
    Refused { path: PathBuf, detail: String },
}

/// What [`import_moticon`] wrote for one export.
#[derive(Debug, Clone)]
pub struct Imported {
    pub source: PathBuf,
    pub written: PathBuf,
    pub recording: moticon::Recording,
}

/// Checks a subject or trial name: a plain file name the dataset reader takes as it is.
fn check_name(what: &str, name: &str, path: &Path) -> Result<(), ImportError> {
    let ok = !name.is_empty()
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
        && !name.starts_with('-');
    if ok {
        Ok(())
    } else {
        Err(ImportError::Refused {
            path: path.to_path_buf(),
            detail: format!(
                "{what} name {name:?}: expected letters, digits, `_` or `-` (give another with --trial-names)"
            ),
        })
    }
}

/// Imports Moticon OpenGo text exports as trials of `subject` under `out`
/// (`<out>/<subject>/<trial>.csv`, the trial named by `names` or else the file's stem) and
/// records each one's origin in `<out>/dataset.toml` (subject notes `moticon_<trial>`; other
/// subjects and notes are kept). Every file is read and checked before anything is written, and
/// an existing trial file is never replaced unless `overwrite`.
pub fn import_moticon(
    files: &[PathBuf],
    out: &Path,
    subject: &str,
    names: &[String],
    overwrite: bool,
) -> Result<Vec<Imported>, ImportError> {
    check_name("subject", subject, out)?;
    if !names.is_empty() && names.len() != files.len() {
        return Err(ImportError::Refused {
            path: out.to_path_buf(),
            detail: format!(
                "{} trial names for {} files: give one per file, in order",
                names.len(),
                files.len()
            ),
        });
    }
    let mut done: Vec<Imported> = Vec::new();
    for (i, file) in files.iter().enumerate() {
        let recording = moticon::read(file)?;
        let name = names
            .get(i)
            .cloned()
            .unwrap_or_else(|| recording.trial.name.clone());
        check_name("trial", &name, file)?;
        let written = out.join(subject).join(format!("{name}.csv"));
        if done.iter().any(|d| d.written == written) {
            return Err(ImportError::Refused {
                path: file.clone(),
                detail: format!("a second trial named {name:?}: give distinct --trial-names"),
            });
        }
        if written.exists() && !overwrite {
            return Err(ImportError::Refused {
                path: written,
                detail: "exists: not replaced (--overwrite replaces it)".into(),
            });
        }
        let mut recording = recording;
        recording.trial.name = name;
        done.push(Imported {
            source: file.clone(),
            written,
            recording,
        });
    }
    let mut meta = read_meta(out)?;
    if meta.description.is_empty() {
        meta.description =
            "Moticon OpenGo text exports (exo-import moticon): IMU sites foot_left, \
                            foot_right (the insoles' own IMUs); heel, mid, toe = the total force \
                            split by the pressure of cells 1-4, 5-8, 9-16"
                .into();
    }
    if meta.force_unit != "N" {
        return Err(ImportError::Refused {
            path: out.join("dataset.toml"),
            detail: format!(
                "force_unit {:?}: Moticon forces are in N; import into another dataset",
                meta.force_unit
            ),
        });
    }
    let entry = meta.subjects.entry(subject.to_string()).or_default();
    for d in &done {
        let source = d
            .source
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        entry.notes.insert(
            format!("moticon_{}", d.recording.trial.name),
            d.recording.note(&source),
        );
    }
    for d in &done {
        write_trial(&d.written, &d.recording.trial)?;
    }
    write_meta(out, &meta)?;
    Ok(done)
}
