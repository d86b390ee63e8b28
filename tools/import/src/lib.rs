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
    import_moticon_split(files, out, subject, names, overwrite, false)
}

/// [`import_moticon`]; with `split_at_gaps`, an export with gaps of one insole longer than
/// 0.1 s becomes one trial per piece between them (`<trial>_1`, `<trial>_2`, … when there are
/// several; pieces under 1 s are left out and named in the notes) instead of being refused.
pub fn import_moticon_split(
    files: &[PathBuf],
    out: &Path,
    subject: &str,
    names: &[String],
    overwrite: bool,
    split_at_gaps: bool,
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
    let mut dropped_notes: Vec<(String, String)> = Vec::new();
    for (i, file) in files.iter().enumerate() {
        let pieces = if split_at_gaps {
            moticon::read_split(file)?
        } else {
            moticon::Pieces {
                recordings: vec![moticon::read(file)?],
                dropped: Vec::new(),
            }
        };
        let several = pieces.recordings.len() > 1;
        let base = names
            .get(i)
            .cloned()
            .unwrap_or_else(|| pieces.recordings[0].trial.name.clone());
        check_name("trial", &base, file)?;
        if !pieces.dropped.is_empty() {
            let lines: Vec<String> = pieces
                .dropped
                .iter()
                .map(|(a, b)| format!("lines {a}-{b}"))
                .collect();
            dropped_notes.push((
                format!("moticon_{base}_left_out"),
                format!("pieces under 1 s between gaps: {}", lines.join(", ")),
            ));
        }
        for (k, mut recording) in pieces.recordings.into_iter().enumerate() {
            let name = if several {
                format!("{base}_{}", k + 1)
            } else {
                base.clone()
            };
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
            recording.trial.name = name;
            done.push(Imported {
                source: file.clone(),
                written,
                recording,
            });
        }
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
    entry.notes.extend(dropped_notes);
    for d in &done {
        write_trial(&d.written, &d.recording.trial)?;
    }
    write_meta(out, &meta)?;
    Ok(done)
}
