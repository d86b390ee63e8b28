//! Recording sessions of a running pipeline and exporting them to the dataset format.
//!
//! [`Recorder`] writes the raw IMU and insole streams (with device and host times) and the
//! frames to a session directory (format: `exo_shared::recording`), flushing on a cadence so a
//! session cut by a crash is readable up to the last flush. [`export`] turns a session into a
//! dataset trial by resampling the raw streams again with the same code as the live `resample`
//! service ([`exo_resample::resample_offline`]). `exo-acquire --source recording` replays a
//! session into a live pipeline.

use std::path::{Path, PathBuf};

use exo_resample::{Config, merge_by_receipt, resample_offline};
use exo_shared::dataset::{self, Trial};
use exo_shared::payload::*;
use exo_shared::recording::{self, RecordingError, Session, SessionMeta, StreamWriter};

/// Writes one session.
pub struct Recorder {
    pub imu: StreamWriter<ImuSample>,
    pub plantar: StreamWriter<PlantarSample>,
    pub frames: StreamWriter<Frame>,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> RecordingError + '_ {
    RecordingError::io(path)
}

impl Recorder {
    /// Creates the session directory `dir` (it must not hold a session already).
    pub fn create(dir: &Path, meta: &SessionMeta) -> Result<Self, RecordingError> {
        if dir.join(recording::META_FILE).exists() {
            return Err(RecordingError::Format {
                path: dir.to_path_buf(),
                offset: 0,
                detail: "a session is already recorded here; choose another --out".into(),
            });
        }
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let meta_path = dir.join(recording::META_FILE);
        let text = toml::to_string_pretty(meta).map_err(|e| RecordingError::Format {
            path: meta_path.clone(),
            offset: 0,
            detail: e.to_string(),
        })?;
        std::fs::write(&meta_path, text).map_err(io(&meta_path))?;
        Ok(Self {
            imu: StreamWriter::create(&dir.join(recording::IMU_FILE))?,
            plantar: StreamWriter::create(&dir.join(recording::PLANTAR_FILE))?,
            frames: StreamWriter::create(&dir.join(recording::FRAMES_FILE))?,
        })
    }

    /// Puts everything written so far on disk.
    pub fn flush(&mut self) -> Result<(), RecordingError> {
        self.imu.flush()?;
        self.plantar.flush()?;
        self.frames.flush()
    }
}

/// What [`export`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportReport {
    pub rows: usize,
    /// Rows at the start and end without insole data, left out.
    pub trimmed: usize,
    /// Rows inside the trial whose force was held across an insole gap.
    pub held_force_rows: usize,
    pub force_mask: u32,
    pub path: PathBuf,
}

/// Resamples a session's raw streams into `<out>/<subject>/<trial>.csv`; with `trial_seconds`
/// the rows are cut into consecutive trials of that length, `<trial>_01.csv`, `<trial>_02.csv`, …
/// (a last piece shorter than a second is left out).
pub fn export(
    s: &Session,
    out: &Path,
    subject: &str,
    trial: &str,
    trial_seconds: Option<f64>,
) -> Result<Vec<ExportReport>, dataset::DatasetError> {
    let n_imus = s.meta.sites.len().clamp(1, MAX_IMUS);
    let frames = resample_offline(
        Config {
            n_imus,
            ..Config::default()
        },
        merge_by_receipt(&s.imu, &s.plantar),
    );
    let invalid = |detail: String| dataset::DatasetError::Invalid {
        path: out.join(subject),
        detail,
    };
    if frames.is_empty() {
        return Err(invalid(format!(
            "the session {} has no frames",
            s.dir.display()
        )));
    }
    // Force columns: the cells present in most frames.
    let mut counts = [0usize; 32];
    for f in &frames {
        for (b, c) in counts.iter_mut().enumerate() {
            if f.force_valid & (1 << b) != 0 {
                *c += 1;
            }
        }
    }
    let mut mask = 0u32;
    for (b, c) in counts.iter().enumerate() {
        if *c * 2 > frames.len() {
            mask |= 1 << b;
        }
    }
    let complete = |f: &Frame| f.force_valid & mask == mask;
    let first = frames.iter().position(complete).unwrap_or(0);
    let last = frames
        .iter()
        .rposition(complete)
        .unwrap_or(frames.len() - 1);
    let rows = &frames[first..=last];
    let per = trial_seconds.map_or(rows.len(), |sec| ((sec * 100.0).round() as usize).max(100));
    let mut reports = Vec::new();
    for (i, chunk) in rows.chunks(per).enumerate() {
        if chunk.len() < 100 && i > 0 {
            break;
        }
        let name = if trial_seconds.is_some() {
            format!("{trial}_{:02}", i + 1)
        } else {
            trial.to_string()
        };
        let path = out.join(subject).join(format!("{name}.csv"));
        let mut t = Trial::new(&name, s.meta.sites[..n_imus].to_vec(), mask, false);
        let t0 = chunk[0].t_frame_ns;
        let mut held = 0;
        let mut last_force = chunk[0].force;
        for f in chunk {
            t.t.push((f.t_frame_ns - t0) as f64 * 1e-9);
            t.imu.push(f.imu);
            if complete(f) {
                last_force = f.force;
            } else {
                held += 1;
            }
            t.force.push(last_force);
        }
        dataset::write_trial(&path, &t)?;
        reports.push(ExportReport {
            rows: t.len(),
            trimmed: if i == 0 { frames.len() - rows.len() } else { 0 },
            held_force_rows: held,
            force_mask: mask,
            path,
        });
    }
    Ok(reports)
}
