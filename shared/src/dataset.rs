//! The dataset format: `<dataset>/<subject>/<trial>.csv` at 100 Hz, with an optional
//! `<dataset>/dataset.toml`. `docs/dataset-format.md` is the user-facing description; this module
//! is the one implementation every tool uses.
//!
//! CSV columns, in a header row:
//! * `t`: seconds, strictly increasing, 100 Hz;
//! * per IMU site, in model input order: `<site>_acc_x`, `_acc_y`, `_acc_z` (m/s²) and
//!   `<site>_gyr_x`, `_gyr_y`, `_gyr_z` (rad/s);
//! * force columns `<foot>_<cell>` (N, or any unit the `dataset.toml` names) with foot in
//!   {left, right} and cell in {heel, mid, toe, aux}: any subset per foot that includes `toe`;
//! * optionally `assist_switch` (0/1, the wearer's hand switch).
//!
//! Errors name the file, the line and the column, and say what was expected.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::{BufRead, BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::payload::{FEET, IMU_CHANNELS, MAX_CELLS, MAX_IMUS, cell, side};

/// The channel suffixes of one IMU site, in order.
pub const IMU_SUFFIXES: [&str; IMU_CHANNELS] =
    ["acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z"];
/// The name of the hand-switch column.
pub const SWITCH_COLUMN: &str = "assist_switch";
/// Frame rate of the format.
pub const FRAME_RATE_HZ: f64 = 100.0;

/// A dataset file that could not be read.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: line 1, column {column} ({name:?}): {expected}")]
    Header {
        path: PathBuf,
        column: usize,
        name: String,
        expected: String,
    },
    #[error("{path}: line {line}, column {column} ({name}): found {found:?}, expected {expected}")]
    Value {
        path: PathBuf,
        line: usize,
        column: usize,
        name: String,
        found: String,
        expected: String,
    },
    #[error("{path}: line {line}: {found} fields, expected {expected} (one per header column)")]
    Fields {
        path: PathBuf,
        line: usize,
        found: usize,
        expected: usize,
    },
    #[error("{path}: {detail}")]
    Invalid { path: PathBuf, detail: String },
}

/// Per-subject metadata from `dataset.toml`.
#[derive(Debug, Clone, Default, serde::Deserialize, serde::Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SubjectMeta {
    /// Body mass, kg (thresholds relative to body weight use it).
    pub body_mass_kg: Option<f64>,
    /// Trials walked with random steps and pauses (the rest are patterned).
    #[serde(default)]
    pub random_trials: Vec<String>,
    /// Free-form notes (the simulator stores its parameters here).
    #[serde(default)]
    pub notes: BTreeMap<String, String>,
}

/// `dataset.toml`.
#[derive(Debug, Clone, serde::Deserialize, serde::Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DatasetMeta {
    #[serde(default)]
    pub description: String,
    /// Unit of the force columns ("N" unless told otherwise).
    #[serde(default = "default_force_unit")]
    pub force_unit: String,
    #[serde(default)]
    pub subjects: BTreeMap<String, SubjectMeta>,
}

fn default_force_unit() -> String {
    "N".to_string()
}

impl Default for DatasetMeta {
    fn default() -> Self {
        Self {
            description: String::new(),
            force_unit: default_force_unit(),
            subjects: BTreeMap::new(),
        }
    }
}

/// One trial: 100 Hz rows of IMU channels and (optionally) measured forces.
#[derive(Debug, Clone, PartialEq)]
pub struct Trial {
    /// File stem, e.g. `t01`.
    pub name: String,
    /// IMU site names in header (= model input) order, e.g. `shank_left`.
    pub sites: Vec<String>,
    /// Bit `foot * MAX_CELLS + slot` for each force column present.
    pub force_mask: u32,
    /// Time of each row, s.
    pub t: Vec<f64>,
    /// Per row: per site the 6 channels (sites beyond `sites.len()` are zero).
    pub imu: Vec<[[f32; IMU_CHANNELS]; MAX_IMUS]>,
    /// Per row: force per foot and slot (zero where the mask has no bit).
    pub force: Vec<[[f32; MAX_CELLS]; FEET]>,
    /// The hand-switch column, when present.
    pub assist_switch: Option<Vec<u8>>,
}

impl Trial {
    /// An empty trial with these columns.
    pub fn new(name: &str, sites: Vec<String>, force_mask: u32, with_switch: bool) -> Self {
        Self {
            name: name.to_string(),
            sites,
            force_mask,
            t: Vec::new(),
            imu: Vec::new(),
            force: Vec::new(),
            assist_switch: with_switch.then(Vec::new),
        }
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.t.len()
    }

    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }

    /// Whether the force of `foot`, `slot` is a column.
    pub fn has_force(&self, foot: usize, slot: usize) -> bool {
        self.force_mask & (1 << (foot * MAX_CELLS + slot)) != 0
    }

    /// The header row of this trial's CSV.
    pub fn header(&self) -> Vec<String> {
        let mut h = vec!["t".to_string()];
        for site in &self.sites {
            for s in IMU_SUFFIXES {
                h.push(format!("{site}_{s}"));
            }
        }
        for foot in 0..FEET {
            for slot in 0..MAX_CELLS {
                if self.has_force(foot, slot) {
                    h.push(format!("{}_{}", side::NAMES[foot], cell::NAMES[slot]));
                }
            }
        }
        if self.assist_switch.is_some() {
            h.push(SWITCH_COLUMN.to_string());
        }
        h
    }
}

/// One subject: its metadata and trials (sorted by name).
#[derive(Debug, Clone, PartialEq)]
pub struct Subject {
    pub id: String,
    pub meta: SubjectMeta,
    pub trials: Vec<Trial>,
}

/// A whole dataset directory.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    pub root: PathBuf,
    pub meta: DatasetMeta,
    /// Sorted by id.
    pub subjects: Vec<Subject>,
}

enum Col {
    Time,
    Imu(usize, usize),
    Force(usize, usize),
    Switch,
}

fn parse_header(
    path: &Path,
    line: &str,
) -> Result<(Vec<String>, u32, bool, Vec<Col>), DatasetError> {
    let names: Vec<&str> = line
        .trim_end_matches(['\r', '\n'])
        .split(',')
        .map(str::trim)
        .collect();
    let herr = |column: usize, name: &str, expected: String| DatasetError::Header {
        path: path.to_path_buf(),
        column,
        name: name.to_string(),
        expected,
    };
    if names.first() != Some(&"t") {
        return Err(herr(
            1,
            names.first().unwrap_or(&""),
            "the first column to be \"t\" (seconds)".into(),
        ));
    }
    let mut sites: Vec<String> = Vec::new();
    let mut mask = 0u32;
    let mut switch = false;
    let mut cols = vec![Col::Time];
    let mut i = 1;
    while i < names.len() {
        let name = names[i];
        if let Some(site) = name.strip_suffix("_acc_x") {
            // a whole IMU block of 6 columns in order
            if sites.len() == MAX_IMUS {
                return Err(herr(i + 1, name, format!("at most {MAX_IMUS} IMU sites")));
            }
            if sites.iter().any(|s| s == site) {
                return Err(herr(i + 1, name, format!("IMU site {site:?} only once")));
            }
            for (k, suffix) in IMU_SUFFIXES.iter().enumerate() {
                let want = format!("{site}_{suffix}");
                match names.get(i + k) {
                    Some(n) if *n == want => cols.push(Col::Imu(sites.len(), k)),
                    other => {
                        return Err(herr(
                            i + k + 1,
                            other.unwrap_or(&"<end of header>"),
                            format!(
                                "{want:?} (IMU channels come as acc_x, acc_y, acc_z, gyr_x, gyr_y, gyr_z)"
                            ),
                        ));
                    }
                }
            }
            sites.push(site.to_string());
            i += IMU_CHANNELS;
            continue;
        }
        if name == SWITCH_COLUMN {
            if switch {
                return Err(herr(i + 1, name, "assist_switch only once".into()));
            }
            switch = true;
            cols.push(Col::Switch);
            i += 1;
            continue;
        }
        let force = name.split_once('_').and_then(|(f, c)| {
            let foot = side::NAMES.iter().position(|n| *n == f)?;
            let slot = cell::NAMES.iter().position(|n| *n == c)?;
            Some((foot, slot))
        });
        match force {
            Some((foot, slot)) => {
                let bit = 1 << (foot * MAX_CELLS + slot);
                if mask & bit != 0 {
                    return Err(herr(i + 1, name, "each force column only once".into()));
                }
                mask |= bit;
                cols.push(Col::Force(foot, slot));
            }
            None => {
                return Err(herr(i + 1, name, "an IMU block <site>_acc_x.._gyr_z, a force column <left|right>_<heel|mid|toe|aux>, or assist_switch".into()));
            }
        }
        i += 1;
    }
    if sites.is_empty() {
        return Err(herr(
            names.len(),
            names.last().unwrap_or(&""),
            "at least one IMU site (<site>_acc_x ... <site>_gyr_z)".into(),
        ));
    }
    for foot in 0..FEET {
        let foot_bits = ((1u32 << MAX_CELLS) - 1) << (foot * MAX_CELLS);
        if mask & foot_bits != 0 && mask & (1 << (foot * MAX_CELLS + cell::TOE)) == 0 {
            return Err(herr(
                names.len(),
                side::NAMES[foot],
                format!(
                    "a {}_toe column: a foot's cells must include the toe",
                    side::NAMES[foot]
                ),
            ));
        }
    }
    Ok((sites, mask, switch, cols))
}

/// Reads one trial CSV.
pub fn read_trial(path: &Path) -> Result<Trial, DatasetError> {
    let io = |source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    };
    let file = std::fs::File::open(path).map_err(io)?;
    let mut lines = std::io::BufReader::new(file).lines();
    let header = match lines.next() {
        Some(l) => l.map_err(io)?,
        None => {
            return Err(DatasetError::Invalid {
                path: path.to_path_buf(),
                detail: "empty file, expected a header row starting with \"t\"".into(),
            });
        }
    };
    let (sites, mask, switch, cols) = parse_header(path, &header)?;
    let names: Vec<String> = header
        .trim_end()
        .split(',')
        .map(|s| s.trim().to_string())
        .collect();
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let mut trial = Trial::new(&name, sites, mask, switch);
    for (n, line) in lines.enumerate() {
        let line_no = n + 2;
        // a read error (invalid UTF-8) names its line
        let line = line.map_err(|e| DatasetError::Invalid {
            path: path.to_path_buf(),
            detail: format!("line {line_no}: {e}"),
        })?;
        if line.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split(',').collect();
        if fields.len() != cols.len() {
            return Err(DatasetError::Fields {
                path: path.to_path_buf(),
                line: line_no,
                found: fields.len(),
                expected: cols.len(),
            });
        }
        let mut imu = [[0f32; IMU_CHANNELS]; MAX_IMUS];
        let mut force = [[0f32; MAX_CELLS]; FEET];
        let mut t = 0f64;
        let mut sw = 0u8;
        for (c, (col, text)) in cols.iter().zip(&fields).enumerate() {
            let text = text.trim();
            let verr = |expected: &str| DatasetError::Value {
                path: path.to_path_buf(),
                line: line_no,
                column: c + 1,
                name: names[c].clone(),
                found: text.to_string(),
                expected: expected.to_string(),
            };
            let v: f64 = text.parse().map_err(|_| verr("a number"))?;
            if !v.is_finite() {
                return Err(verr("a finite number"));
            }
            match *col {
                Col::Time => {
                    if let Some(&prev) = trial.t.last()
                        && v <= prev
                    {
                        return Err(verr(&format!("a time after the previous row's {prev}")));
                    }
                    t = v;
                }
                // channels are f32: a value beyond its range would become infinite
                Col::Imu(..) | Col::Force(..) if !(v as f32).is_finite() => {
                    return Err(verr("a finite number within the f32 range (|x| < 3.4e38)"));
                }
                Col::Imu(s, k) => imu[s][k] = v as f32,
                Col::Force(f, s) => force[f][s] = v as f32,
                Col::Switch => {
                    sw = match text {
                        "0" => 0,
                        "1" => 1,
                        _ => return Err(verr("0 or 1")),
                    }
                }
            }
        }
        trial.t.push(t);
        trial.imu.push(imu);
        trial.force.push(force);
        if let Some(s) = trial.assist_switch.as_mut() {
            s.push(sw);
        }
    }
    if trial.is_empty() {
        return Err(DatasetError::Invalid {
            path: path.to_path_buf(),
            detail: "no data rows after the header".into(),
        });
    }
    Ok(trial)
}

/// Writes one trial CSV (creating parent directories).
pub fn write_trial(path: &Path, trial: &Trial) -> Result<(), DatasetError> {
    let mut w = TrialWriter::create(path, trial)?;
    w.append(trial)?;
    w.finish()
}

/// Writes one trial file in pieces, so a long trial need not be in memory whole: the header of
/// the columns of a trial, then the rows of trials with those columns, as [`write_trial`] does.
pub struct TrialWriter {
    path: PathBuf,
    w: BufWriter<std::fs::File>,
    header: Vec<String>,
    line: String,
}

impl TrialWriter {
    /// Creates `path` (and its directory) and writes the header of `columns`' columns.
    pub fn create(path: &Path, columns: &Trial) -> Result<Self, DatasetError> {
        let io = |source| DatasetError::Io {
            path: path.to_path_buf(),
            source,
        };
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let mut w = BufWriter::new(std::fs::File::create(path).map_err(io)?);
        let header = columns.header();
        writeln!(w, "{}", header.join(",")).map_err(io)?;
        Ok(Self {
            path: path.to_path_buf(),
            w,
            header,
            line: String::with_capacity(256),
        })
    }

    /// Appends the rows of `trial`, whose columns must be the header's.
    pub fn append(&mut self, trial: &Trial) -> Result<(), DatasetError> {
        if trial.header() != self.header {
            return Err(DatasetError::Invalid {
                path: self.path.clone(),
                detail: format!(
                    "rows with the columns {} appended under the header {}",
                    trial.header().join(","),
                    self.header.join(",")
                ),
            });
        }
        let line = &mut self.line;
        for r in 0..trial.len() {
            line.clear();
            let _ = write!(line, "{:.3}", trial.t[r]);
            for s in 0..trial.sites.len() {
                for k in 0..IMU_CHANNELS {
                    let _ = write!(line, ",{:.5}", trial.imu[r][s][k]);
                }
            }
            for foot in 0..FEET {
                for slot in 0..MAX_CELLS {
                    if trial.has_force(foot, slot) {
                        let _ = write!(line, ",{:.2}", trial.force[r][foot][slot]);
                    }
                }
            }
            if let Some(sw) = &trial.assist_switch {
                let _ = write!(line, ",{}", sw[r]);
            }
            writeln!(self.w, "{line}").map_err(|source| DatasetError::Io {
                path: self.path.clone(),
                source,
            })?;
        }
        Ok(())
    }

    /// Writes what is buffered.
    pub fn finish(mut self) -> Result<(), DatasetError> {
        self.w.flush().map_err(|source| DatasetError::Io {
            path: self.path.clone(),
            source,
        })
    }
}

/// Reads `dataset.toml` if present.
pub fn read_meta(root: &Path) -> Result<DatasetMeta, DatasetError> {
    let path = root.join("dataset.toml");
    match std::fs::read_to_string(&path) {
        Ok(text) => toml::from_str(&text).map_err(|e| DatasetError::Invalid {
            path,
            detail: e.to_string(),
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(DatasetMeta::default()),
        Err(source) => Err(DatasetError::Io { path, source }),
    }
}

/// Writes `dataset.toml`.
pub fn write_meta(root: &Path, meta: &DatasetMeta) -> Result<(), DatasetError> {
    let path = root.join("dataset.toml");
    let text = toml::to_string_pretty(meta).map_err(|e| DatasetError::Invalid {
        path: path.clone(),
        detail: e.to_string(),
    })?;
    std::fs::create_dir_all(root).map_err(|source| DatasetError::Io {
        path: root.to_path_buf(),
        source,
    })?;
    std::fs::write(&path, text).map_err(|source| DatasetError::Io { path, source })
}

/// Reads a whole dataset: every `<subject>/<trial>.csv` below `root`. All trials must have the
/// same IMU sites in the same order.
pub fn read_dataset(root: &Path) -> Result<Dataset, DatasetError> {
    let meta = read_meta(root)?;
    let io = |path: &Path, source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut subjects = Vec::new();
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(root)
        .map_err(|e| io(root, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .collect();
    dirs.sort();
    let mut first_sites: Option<(PathBuf, Vec<String>)> = None;
    for dir in dirs {
        let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
            .map_err(|e| io(&dir, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "csv"))
            .collect();
        if files.is_empty() {
            continue;
        }
        files.sort();
        let id = dir.file_name().unwrap().to_string_lossy().into_owned();
        let mut trials = Vec::new();
        for f in files {
            let trial = read_trial(&f)?;
            match &first_sites {
                None => first_sites = Some((f.clone(), trial.sites.clone())),
                Some((p0, s0)) if *s0 != trial.sites => {
                    return Err(DatasetError::Invalid {
                        path: f,
                        detail: format!(
                            "IMU sites {:?} differ from {:?} in {}: every trial must use the same sites in the same order",
                            trial.sites,
                            s0,
                            p0.display()
                        ),
                    });
                }
                _ => {}
            }
            trials.push(trial);
        }
        let meta = meta.subjects.get(&id).cloned().unwrap_or_default();
        subjects.push(Subject { id, meta, trials });
    }
    if subjects.is_empty() {
        return Err(DatasetError::Invalid {
            path: root.to_path_buf(),
            detail: "no <subject>/<trial>.csv files found".into(),
        });
    }
    Ok(Dataset {
        root: root.to_path_buf(),
        meta,
        subjects,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A scratch directory, removed when the test ends (these tests once left one per run).
    struct Tmp(PathBuf);

    impl Drop for Tmp {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    impl std::ops::Deref for Tmp {
        type Target = Path;
        fn deref(&self) -> &Path {
            &self.0
        }
    }

    fn tmp(name: &str) -> Tmp {
        let d = std::env::temp_dir().join(format!("exo-dataset-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        Tmp(d)
    }

    fn sample_trial() -> Trial {
        let mask = (1 << cell::HEEL) | (1 << cell::TOE) | (1 << (MAX_CELLS + cell::TOE));
        let mut t = Trial::new(
            "t01",
            vec!["shank_left".into(), "shank_right".into()],
            mask,
            true,
        );
        for i in 0..5 {
            t.t.push(i as f64 * 0.01);
            let mut imu = [[0f32; 6]; MAX_IMUS];
            imu[0][2] = 9.81;
            imu[1][3] = i as f32 * 0.5;
            t.imu.push(imu);
            let mut f = [[0f32; MAX_CELLS]; FEET];
            f[0][cell::TOE] = 100.0 + i as f32;
            f[1][cell::TOE] = 50.0;
            t.force.push(f);
            t.assist_switch.as_mut().unwrap().push((i % 2) as u8);
        }
        t
    }

    #[test]
    fn trial_roundtrip() {
        let d = tmp("roundtrip");
        let t = sample_trial();
        let p = d.join("s01/t01.csv");
        write_trial(&p, &t).unwrap();
        let back = read_trial(&p).unwrap();
        assert_eq!(back.header(), t.header());
        assert_eq!(back.len(), 5);
        assert_eq!(back.force[3][0][cell::TOE], 103.0);
        assert_eq!(back.assist_switch, t.assist_switch);
        let ds = read_dataset(&d).unwrap();
        assert_eq!(ds.subjects.len(), 1);
        assert_eq!(ds.subjects[0].id, "s01");
    }

    #[test]
    fn bad_value_names_line_and_column() {
        let d = tmp("badvalue");
        let p = d.join("x.csv");
        let t = sample_trial();
        write_trial(&p, &t).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        let mut lines: Vec<String> = text.lines().map(String::from).collect();
        lines[3] = lines[3].replacen(",9.81000,", ",nine,", 1);
        std::fs::write(&p, lines.join("\n")).unwrap();
        let e = read_trial(&p).unwrap_err().to_string();
        assert!(e.contains("line 4, column 4 (shank_left_acc_z)"), "{e}");
        assert!(e.contains("\"nine\""), "{e}");
    }

    #[test]
    fn foot_without_toe_is_refused() {
        let d = tmp("notoe");
        let p = d.join("x.csv");
        let hdr = "t,a_acc_x,a_acc_y,a_acc_z,a_gyr_x,a_gyr_y,a_gyr_z,left_heel\n0,0,0,0,0,0,0,1\n";
        std::fs::write(&p, hdr).unwrap();
        let e = read_trial(&p).unwrap_err().to_string();
        assert!(e.contains("left_toe"), "{e}");
    }

    #[test]
    fn broken_imu_block_is_refused() {
        let d = tmp("imublock");
        let p = d.join("x.csv");
        std::fs::write(&p, "t,a_acc_x,a_acc_y,a_gyr_x\n").unwrap();
        let e = read_trial(&p).unwrap_err().to_string();
        assert!(e.contains("column 4") && e.contains("a_acc_z"), "{e}");
    }

    #[test]
    fn time_must_increase() {
        let d = tmp("time");
        let p = d.join("x.csv");
        std::fs::write(&p, "t,a_acc_x,a_acc_y,a_acc_z,a_gyr_x,a_gyr_y,a_gyr_z\n0.01,0,0,0,0,0,0\n0.01,0,0,0,0,0,0\n").unwrap();
        let e = read_trial(&p).unwrap_err().to_string();
        assert!(e.contains("line 3, column 1 (t)"), "{e}");
    }
}
