//! Moticon OpenGo text exports (the tab-separated `.txt` the OpenGo software writes from a
//! `.go` recording) into a dataset trial.
//!
//! An export starts with `# Key: value` lines (`Start time`, `Duration`, `Sensor insoles`,
//! `Size`, `Recording type`, `Name`, `Notes`, `Tag`, newer ones `Start timestamp`), then one
//! `# time<TAB>left pressure 1[N/cm²]<TAB>…` line naming the columns, then one row per sample.
//! Each insole is a separate wireless device; the export merges both onto one time axis, so a
//! row can lack one side (its fields empty), and the first and last rows usually have one side
//! only.
//!
//! What a trial gets (decided here, `docs/dataset-format.md` says it to users):
//!
//! * **IMU sites `foot_left`, `foot_right`**: the insole's own IMU (acceleration in g including
//!   gravity → m/s², angular velocity in °/s → rad/s), axes as exported. The model's per-trial
//!   alignment (`exo_predict::align`) rotates them into the segment frame, as for shank IMUs.
//! * **Cells `heel`, `mid`, `toe`** per foot: the insole's `total force` (N, the device's own
//!   calibrated sum) split in proportion to the summed pressure of cells 1–4 (heel), 5–8
//!   (midfoot) and 9–16 (forefoot and toes). The export carries no cell areas, so the split
//!   treats the cells as equal in area; the three always add up to the total force. The
//!   numbering is the insole's: on the bundled recordings (`tests/fixtures/moticon/`) cells 1–4
//!   load first after heel strike and 9–16 last before toe-off (a test checks this).
//! * **100 Hz**: rows must be 0.01 s apart (OpenGo's rate); a side missing on up to
//!   [`MAX_GAP_FRAMES`] consecutive frames (a lost radio packet, a skipped row) is filled by
//!   linear interpolation between its neighbours and counted; a longer gap is an error that
//!   names its lines. Rows before both insoles report and after one stops are dropped.
//! * Other columns (centre of pressure, COP velocity, event labels) are ignored; the `steps`
//!   channel (11/21 heel strike, 15/25 toe-off, left/right) is kept as [`StepEvent`]s.

use std::path::{Path, PathBuf};

use exo_shared::dataset::Trial;
use exo_shared::payload::{FEET, MAX_CELLS, cell, side};

/// Standard gravity, m/s² per g.
pub const G: f32 = 9.806_65;
/// Longest run of frames a missing side is interpolated over (0.1 s).
pub const MAX_GAP_FRAMES: usize = 10;
/// Pressure cells of an OpenGo insole.
pub const CELLS: usize = 16;
/// The IMU site names of an imported trial, left then right.
pub const SITES: [&str; FEET] = ["foot_left", "foot_right"];
/// Region of each pressure cell (1-based index − 1): heel, mid or toe slot.
pub const REGION: [usize; CELLS] = [
    cell::HEEL,
    cell::HEEL,
    cell::HEEL,
    cell::HEEL,
    cell::MID,
    cell::MID,
    cell::MID,
    cell::MID,
    cell::TOE,
    cell::TOE,
    cell::TOE,
    cell::TOE,
    cell::TOE,
    cell::TOE,
    cell::TOE,
    cell::TOE,
];

/// An export that could not be imported.
#[derive(Debug, thiserror::Error)]
pub enum MoticonError {
    // `error`, not `source`: the message already carries it, so a report that prints the
    // chain of causes does not say it twice
    #[error("{path}: {error}")]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{path}: line {line}: {detail}")]
    Line {
        path: PathBuf,
        line: usize,
        detail: String,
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
    #[error("{path}: {detail}")]
    Invalid { path: PathBuf, detail: String },
}

/// The `# Key: value` lines of an export (those it has).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Header {
    pub start_time: Option<String>,
    pub duration: Option<String>,
    /// `Sensor insoles`, e.g. `Left SN5968, Right SN9171`.
    pub insoles: Option<String>,
    pub size: Option<String>,
    pub recording_type: Option<String>,
    pub name: Option<String>,
    pub notes: Option<String>,
    pub tag: Option<String>,
}

/// A step event of the export's own `steps` channel, at a frame of the imported trial.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepEvent {
    /// `side::LEFT` or `side::RIGHT`.
    pub foot: u32,
    pub frame: usize,
    /// `true`: toe-off; `false`: heel strike.
    pub toe_off: bool,
}

/// One imported export.
#[derive(Debug, Clone)]
pub struct Recording {
    pub header: Header,
    /// Sites [`SITES`], cells heel/mid/toe per foot, `t` from 0 at the first kept frame.
    pub trial: Trial,
    /// Frames filled by interpolation, per foot.
    pub filled: [usize; FEET],
    /// Rows dropped before both insoles report and after one stops.
    pub trimmed_rows: usize,
    /// The export's own step events (empty without a `steps` channel).
    pub steps: Vec<StepEvent>,
    /// First and last line of the export this trial was made from.
    pub lines: (usize, usize),
}

impl Recording {
    /// One line for `dataset.toml`'s notes: where the trial came from and what was filled.
    pub fn note(&self, source: &str) -> String {
        let h = &self.header;
        let mut parts = vec![format!("file={source}")];
        for (k, v) in [
            ("start", &h.start_time),
            ("insoles", &h.insoles),
            ("size", &h.size),
            ("type", &h.recording_type),
            ("tag", &h.tag),
        ] {
            if let Some(v) = v.as_deref().filter(|v| !v.is_empty()) {
                parts.push(format!("{k}={v}"));
            }
        }
        parts.push(format!("frames={}", self.trial.len()));
        parts.push(format!(
            "interpolated left={} right={}",
            self.filled[0], self.filled[1]
        ));
        parts.push(format!("trimmed rows={}", self.trimmed_rows));
        parts.push(format!("lines {}-{}", self.lines.0, self.lines.1));
        if !self.steps.is_empty() {
            let toe_offs = self.steps.iter().filter(|s| s.toe_off).count();
            parts.push(format!(
                "moticon steps: {} heel strikes, {toe_offs} toe-offs",
                self.steps.len() - toe_offs
            ));
        }
        parts.join("; ")
    }
}

/// What a column of the export is to the importer.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Col {
    Time,
    Pressure(usize, usize),
    /// foot, axis, scale to SI
    Acc(usize, usize, f32),
    Gyr(usize, usize, f32),
    Total(usize),
    Steps(usize),
}

/// One insole's values on one row.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct SideSample {
    acc: [f32; 3],
    gyr: [f32; 3],
    total: f32,
    pressure: [f32; CELLS],
}

impl SideSample {
    fn lerp(a: &Self, b: &Self, w: f32) -> Self {
        let l = |x: f32, y: f32| x + (y - x) * w;
        let mut o = Self {
            total: l(a.total, b.total),
            ..Self::default()
        };
        for i in 0..3 {
            o.acc[i] = l(a.acc[i], b.acc[i]);
            o.gyr[i] = l(a.gyr[i], b.gyr[i]);
        }
        for i in 0..CELLS {
            o.pressure[i] = l(a.pressure[i], b.pressure[i]);
        }
        o
    }

    /// The total force split over heel, mid and toe by the regions' summed pressure.
    fn cells(&self) -> [f32; 3] {
        let mut sum = [0.0f64; 3];
        for (k, p) in self.pressure.iter().enumerate() {
            sum[REGION[k]] += f64::from(p.max(0.0));
        }
        let all: f64 = sum.iter().sum();
        if all <= 0.0 {
            return [0.0; 3];
        }
        let total = f64::from(self.total);
        sum.map(|s| (total * s / all) as f32)
    }
}

/// Splits `left pressure 1[N/cm²]` into (`left pressure 1`, `N/cm²`).
fn name_unit(name: &str) -> (&str, &str) {
    match name.find('[') {
        Some(i) => (name[..i].trim(), name[i + 1..].trim_end_matches(']')),
        None => (name.trim(), ""),
    }
}

fn classify(name: &str) -> Result<Option<Col>, String> {
    let (base, unit) = name_unit(name);
    if base == "time" {
        return Ok(Some(Col::Time));
    }
    let mut words = base.split_whitespace();
    let foot = match words.next() {
        Some("left") => 0,
        Some("right") => 1,
        _ => return Ok(None),
    };
    let rest: Vec<&str> = words.collect();
    let axis = |s: &str| match s {
        "X" => Some(0),
        "Y" => Some(1),
        "Z" => Some(2),
        _ => None,
    };
    let col = match rest.as_slice() {
        ["pressure", k] => {
            let k: usize = k
                .parse()
                .ok()
                .filter(|k| (1..=CELLS).contains(k))
                .ok_or_else(|| format!("a pressure cell number 1 to {CELLS}"))?;
            if unit != "N/cm²" && unit != "N/cm2" {
                return Err("pressure in [N/cm²]".into());
            }
            Col::Pressure(foot, k - 1)
        }
        ["acceleration", a] if axis(a).is_some() => {
            let scale = match unit {
                "g" => G,
                "m/s²" | "m/s2" => 1.0,
                _ => return Err("acceleration in [g] or [m/s²]".into()),
            };
            Col::Acc(foot, axis(a).unwrap_or(0), scale)
        }
        ["angular", a] if axis(a).is_some() => {
            let scale = match unit {
                "dps" | "°/s" => std::f32::consts::PI / 180.0,
                "rad/s" => 1.0,
                _ => return Err("angular velocity in [dps] or [rad/s]".into()),
            };
            Col::Gyr(foot, axis(a).unwrap_or(0), scale)
        }
        ["total", "force"] => {
            if unit != "N" {
                return Err("total force in [N]".into());
            }
            Col::Total(foot)
        }
        ["steps"] => Col::Steps(foot),
        _ => return Ok(None),
    };
    Ok(Some(col))
}

/// Bytes to text: UTF-8, or Latin-1 for an export saved by a Windows tool.
fn text(bytes: &[u8]) -> String {
    match std::str::from_utf8(bytes) {
        Ok(s) => s.to_string(),
        Err(_) => bytes.iter().map(|&b| b as char).collect(),
    }
}

/// Reads one export and converts it piece by piece ([`parse_split`]).
pub fn read_split(path: &Path) -> Result<Pieces, MoticonError> {
    let bytes = std::fs::read(path).map_err(|error| MoticonError::Io {
        path: path.to_path_buf(),
        error,
    })?;
    parse_split(path, &bytes)
}

/// Reads and converts one export.
pub fn read(path: &Path) -> Result<Recording, MoticonError> {
    let bytes = std::fs::read(path).map_err(|error| MoticonError::Io {
        path: path.to_path_buf(),
        error,
    })?;
    parse(path, &bytes)
}

/// A row as read: time, each side's values if all of them were there, a step code per side.
struct Row {
    line: usize,
    t: f64,
    sides: [Option<SideSample>; FEET],
    steps: [Option<u8>; FEET],
}

/// Converts the bytes of an export; `path` names it in errors. A gap of one insole longer than
/// [`MAX_GAP_FRAMES`] is an error ([`parse_split`] splits there instead).
pub fn parse(path: &Path, bytes: &[u8]) -> Result<Recording, MoticonError> {
    let (header, rows) = read_rows(path, bytes)?;
    assemble(path, header, rows)
}

/// Shortest piece [`parse_split`] keeps, frames (1 s).
pub const MIN_PIECE_FRAMES: usize = 100;

/// One export as the pieces between its long gaps: what [`parse_split`] returns.
#[derive(Debug, Clone)]
pub struct Pieces {
    /// In time order, each with its own `t` from 0.
    pub recordings: Vec<Recording>,
    /// Pieces shorter than [`MIN_PIECE_FRAMES`] left out, by their first and last line.
    pub dropped: Vec<(usize, usize)>,
}

/// Like [`parse`], but a recording with gaps longer than [`MAX_GAP_FRAMES`] (a lost radio link)
/// is split there into pieces instead of refused; pieces shorter than [`MIN_PIECE_FRAMES`] are
/// left out and listed. Rows are split between two rows with both insoles that are more than
/// the longest interpolated gap apart.
pub fn parse_split(path: &Path, bytes: &[u8]) -> Result<Pieces, MoticonError> {
    let (header, rows) = read_rows(path, bytes)?;
    let good: Vec<usize> = (0..rows.len())
        .filter(|&i| rows[i].sides.iter().all(Option::is_some))
        .collect();
    let limit = (MAX_GAP_FRAMES + 1) as f64 * 0.01 + 0.003;
    let mut cuts = Vec::new(); // (first row, last row) of each piece
    let mut start = good.first().copied();
    for w in good.windows(2) {
        if rows[w[1]].t - rows[w[0]].t > limit {
            if let Some(s) = start {
                cuts.push((s, w[0]));
            }
            start = Some(w[1]);
        }
    }
    if let (Some(s), Some(&e)) = (start, good.last()) {
        cuts.push((s, e));
    }
    if cuts.is_empty() {
        // no row with both insoles: the error of an unsplit parse
        return assemble(path, header, rows).map(|r| Pieces {
            recordings: vec![r],
            dropped: Vec::new(),
        });
    }
    let mut rows: Vec<Option<Row>> = rows.into_iter().map(Some).collect();
    let mut out = Pieces {
        recordings: Vec::new(),
        dropped: Vec::new(),
    };
    let pieces = cuts.len();
    for (s, e) in cuts {
        let lines = (
            rows[s].as_ref().map_or(0, |r| r.line),
            rows[e].as_ref().map_or(0, |r| r.line),
        );
        let part: Vec<Row> = rows[s..=e].iter_mut().filter_map(Option::take).collect();
        let span = part.last().map_or(0.0, |r| r.t) - part.first().map_or(0.0, |r| r.t);
        if pieces > 1 && span < (MIN_PIECE_FRAMES - 1) as f64 * 0.01 {
            out.dropped.push(lines);
            continue;
        }
        out.recordings.push(assemble(path, header.clone(), part)?);
    }
    Ok(out)
}

/// The header and the rows of an export, checked.
fn read_rows(path: &Path, bytes: &[u8]) -> Result<(Header, Vec<Row>), MoticonError> {
    let p = || path.to_path_buf();
    let mut header = Header::default();
    let mut columns: Option<Vec<(String, Option<Col>)>> = None;
    let mut rows: Vec<Row> = Vec::new();
    for (i, raw) in bytes.split(|&b| b == b'\n').enumerate() {
        let line_no = i + 1;
        let line = text(raw);
        let line = line.trim_end_matches('\r');
        if let Some(c) = line.strip_prefix('#') {
            if !rows.is_empty() {
                return Err(MoticonError::Line {
                    path: p(),
                    line: line_no,
                    detail: "a `#` header line after the data rows".into(),
                });
            }
            let c = c.trim_start_matches(' ');
            if c.contains('\t') {
                let mut cols = Vec::new();
                for (k, name) in c.split('\t').enumerate() {
                    let col = classify(name).map_err(|expected| MoticonError::Value {
                        path: p(),
                        line: line_no,
                        column: k + 1,
                        name: name.to_string(),
                        found: name_unit(name).1.to_string(),
                        expected,
                    })?;
                    if col.is_some() && cols.iter().any(|(n, _)| n == name) {
                        return Err(MoticonError::Line {
                            path: p(),
                            line: line_no,
                            detail: format!("column {} ({name}) appears twice", k + 1),
                        });
                    }
                    cols.push((name.to_string(), col));
                }
                check_columns(path, line_no, &cols)?;
                columns = Some(cols);
            } else if let Some((key, value)) = c.split_once(':') {
                let v = Some(value.trim().to_string());
                match key.trim() {
                    "Start time" => header.start_time = v,
                    "Duration" => header.duration = v,
                    "Sensor insoles" => header.insoles = v,
                    "Size" => header.size = v,
                    "Recording type" => header.recording_type = v,
                    "Name" => header.name = v,
                    "Notes" => header.notes = v,
                    "Tag" => header.tag = v,
                    _ => {}
                }
            }
            continue;
        }
        if line.trim().is_empty() {
            continue;
        }
        let Some(cols) = &columns else {
            return Err(MoticonError::Line {
                path: p(),
                line: line_no,
                detail: "a data row before the `# time<TAB>…` line naming the columns: not an \
                         OpenGo text export"
                    .into(),
            });
        };
        rows.push(parse_row(path, line_no, line, cols)?);
    }
    if columns.is_none() {
        return Err(MoticonError::Invalid {
            path: p(),
            detail: "no `# time<TAB>…` line naming the columns: not an OpenGo text export".into(),
        });
    }
    Ok((header, rows))
}

fn check_columns(
    path: &Path,
    line: usize,
    cols: &[(String, Option<Col>)],
) -> Result<(), MoticonError> {
    let has = |f: &dyn Fn(&Col) -> bool| cols.iter().any(|(_, c)| c.as_ref().is_some_and(f));
    let missing = |what: String| MoticonError::Line {
        path: path.to_path_buf(),
        line,
        detail: format!(
            "no column {what}: export with both insoles' pressure, total force, acceleration and angular velocity"
        ),
    };
    if !matches!(cols.first(), Some((_, Some(Col::Time)))) {
        return Err(MoticonError::Line {
            path: path.to_path_buf(),
            line,
            detail: "the first column must be `time`".into(),
        });
    }
    for (foot, name) in side::NAMES.iter().enumerate() {
        for k in 0..CELLS {
            if !has(&|c| *c == Col::Pressure(foot, k)) {
                return Err(missing(format!("`{name} pressure {}[N/cm²]`", k + 1)));
            }
        }
        for (a, axis) in ["X", "Y", "Z"].iter().enumerate() {
            if !has(&|c| matches!(c, Col::Acc(f, x, _) if *f == foot && *x == a)) {
                return Err(missing(format!("`{name} acceleration {axis}[g]`")));
            }
            if !has(&|c| matches!(c, Col::Gyr(f, x, _) if *f == foot && *x == a)) {
                return Err(missing(format!("`{name} angular {axis}[dps]`")));
            }
        }
        if !has(&|c| *c == Col::Total(foot)) {
            return Err(missing(format!("`{name} total force[N]`")));
        }
    }
    Ok(())
}

fn parse_row(
    path: &Path,
    line: usize,
    text: &str,
    cols: &[(String, Option<Col>)],
) -> Result<Row, MoticonError> {
    let fields: Vec<&str> = text.split('\t').collect();
    let mut row = Row {
        line,
        t: 0.0,
        sides: [None; FEET],
        steps: [None; FEET],
    };
    let mut got = [SideSample::default(); FEET];
    // Needed fields present per side: 16 pressures + 3 + 3 + total = 23.
    let mut present = [0usize; FEET];
    let mut empty = [false; FEET];
    for (k, (name, col)) in cols.iter().enumerate() {
        let Some(col) = col else { continue };
        let field = fields.get(k).map(|f| f.trim()).unwrap_or("");
        let bad = |expected: &str| MoticonError::Value {
            path: path.to_path_buf(),
            line,
            column: k + 1,
            name: name.clone(),
            found: field.to_string(),
            expected: expected.to_string(),
        };
        if field.is_empty() {
            match col {
                Col::Time => return Err(bad("a time in s")),
                Col::Steps(_) => {}
                Col::Pressure(f, _) | Col::Acc(f, _, _) | Col::Gyr(f, _, _) | Col::Total(f) => {
                    empty[*f] = true
                }
            }
            continue;
        }
        let v: f64 = field
            .parse()
            .ok()
            .filter(|v: &f64| v.is_finite() && v.abs() < 1e30)
            .ok_or_else(|| bad("a finite number"))?;
        match *col {
            Col::Time => row.t = v,
            Col::Pressure(f, c) => {
                got[f].pressure[c] = v as f32;
                present[f] += 1;
            }
            Col::Acc(f, a, s) => {
                got[f].acc[a] = v as f32 * s;
                present[f] += 1;
            }
            Col::Gyr(f, a, s) => {
                got[f].gyr[a] = v as f32 * s;
                present[f] += 1;
            }
            Col::Total(f) => {
                got[f].total = v as f32;
                present[f] += 1;
            }
            Col::Steps(f) => {
                if (0.0..256.0).contains(&v) && v.fract() == 0.0 {
                    row.steps[f] = Some(v as u8);
                } else {
                    return Err(bad("a step code (11, 15, 21 or 25)"));
                }
            }
        }
    }
    for f in 0..FEET {
        if !empty[f] && present[f] > 0 {
            row.sides[f] = Some(got[f]);
        }
    }
    Ok(row)
}

fn assemble(path: &Path, header: Header, rows: Vec<Row>) -> Result<Recording, MoticonError> {
    let invalid = |detail: String| MoticonError::Invalid {
        path: path.to_path_buf(),
        detail,
    };
    let both = |r: &Row| r.sides.iter().all(Option::is_some);
    let first = rows.iter().position(both);
    let last = rows.iter().rposition(both);
    let (Some(first), Some(last)) = (first, last) else {
        return Err(invalid(format!(
            "no row with both insoles' data ({} data rows): a recording of both feet is needed",
            rows.len()
        )));
    };
    let trimmed_rows = first + (rows.len() - 1 - last);
    let kept = &rows[first..=last];
    // The rate: the median step between rows.
    let mut dts: Vec<f64> = kept.windows(2).map(|w| w[1].t - w[0].t).collect();
    if dts.is_empty() {
        return Err(invalid("only one row with both insoles' data".into()));
    }
    dts.sort_by(f64::total_cmp);
    let dt = dts[dts.len() / 2];
    if (dt - 0.01).abs() > 0.001 {
        return Err(invalid(format!(
            "rows are {dt:.4} s apart (median): expected 0.01 s (100 Hz, OpenGo's rate); \
             record or export at 100 Hz"
        )));
    }
    let t0 = kept[0].t;
    let frame_of = |r: &Row| -> Result<usize, MoticonError> {
        let k = ((r.t - t0) / 0.01).round();
        if (r.t - t0 - k * 0.01).abs() > 0.003 || k < 0.0 {
            return Err(MoticonError::Line {
                path: path.to_path_buf(),
                line: r.line,
                detail: format!(
                    "time {} s is off the 100 Hz grid that starts at {t0} s",
                    r.t
                ),
            });
        }
        Ok(k as usize)
    };
    // Frames of the rows, strictly increasing (so the last is the largest).
    let mut ks = Vec::with_capacity(kept.len());
    for r in kept {
        let k = frame_of(r)?;
        if ks.last().is_some_and(|&p| k <= p) {
            return Err(MoticonError::Line {
                path: path.to_path_buf(),
                line: r.line,
                detail: format!("time {} s does not increase", r.t),
            });
        }
        ks.push(k);
    }
    let frames = ks[ks.len() - 1] + 1;
    if frames > 100 * 3600 * 24 {
        return Err(invalid(format!("{frames} frames: longer than a day")));
    }
    let mut per_side: [Vec<Option<SideSample>>; FEET] = [vec![None; frames], vec![None; frames]];
    let mut line_of = vec![0usize; frames];
    let mut steps = Vec::new();
    for (r, &k) in kept.iter().zip(&ks) {
        line_of[k] = r.line;
        for (f, side) in per_side.iter_mut().enumerate() {
            side[k] = r.sides[f];
            match r.steps[f] {
                Some(11) | Some(21) => steps.push(StepEvent {
                    foot: f as u32,
                    frame: k,
                    toe_off: false,
                }),
                Some(15) | Some(25) => steps.push(StepEvent {
                    foot: f as u32,
                    frame: k,
                    toe_off: true,
                }),
                _ => {}
            }
        }
    }
    let mut filled = [0usize; FEET];
    for f in 0..FEET {
        let s = &mut per_side[f];
        let mut k = 0;
        while k < frames {
            if s[k].is_some() {
                k += 1;
                continue;
            }
            // s[0] and s[frames - 1] are present (both sides on the first and last kept row).
            let a = k - 1;
            let mut b = k;
            while s[b].is_none() {
                b += 1;
            }
            let gap = b - a - 1;
            if gap > MAX_GAP_FRAMES {
                return Err(MoticonError::Invalid {
                    path: path.to_path_buf(),
                    detail: format!(
                        "lines {} to {}: the {} insole has no data for {:.2} s (at most {:.2} s \
                         is interpolated): split the recording there (exo-import moticon \
                         --split-at-gaps does)",
                        line_of[a],
                        line_of[b],
                        side::NAMES[f],
                        gap as f64 * 0.01,
                        MAX_GAP_FRAMES as f64 * 0.01
                    ),
                });
            }
            let (sa, sb) = (s[a].unwrap_or_default(), s[b].unwrap_or_default());
            for (j, slot) in s.iter_mut().enumerate().take(b).skip(a + 1) {
                *slot = Some(SideSample::lerp(&sa, &sb, (j - a) as f32 / (b - a) as f32));
            }
            filled[f] += gap;
            k = b;
        }
    }
    let mask = (0..FEET).fold(0u32, |m, f| {
        m | [cell::HEEL, cell::MID, cell::TOE]
            .iter()
            .fold(0, |m, c| m | 1 << (f * MAX_CELLS + c))
    });
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let mut trial = Trial::new(
        &name,
        SITES.iter().map(|s| s.to_string()).collect(),
        mask,
        false,
    );
    for k in 0..frames {
        trial.t.push(k as f64 * 0.01);
        let mut imu = [[0.0f32; 6]; exo_shared::payload::MAX_IMUS];
        let mut force = [[0.0f32; MAX_CELLS]; FEET];
        for (f, side) in per_side.iter().enumerate() {
            let v = side[k].unwrap_or_default();
            imu[f][..3].copy_from_slice(&v.acc);
            imu[f][3..].copy_from_slice(&v.gyr);
            let c = v.cells();
            force[f][cell::HEEL] = c[0];
            force[f][cell::MID] = c[1];
            force[f][cell::TOE] = c[2];
        }
        trial.imu.push(imu);
        trial.force.push(force);
    }
    let lines = (kept[0].line, kept[kept.len() - 1].line);
    Ok(Recording {
        header,
        trial,
        filled,
        trimmed_rows,
        steps,
        lines,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn columns_are_classified_with_their_units() {
        assert_eq!(
            classify("left pressure 3[N/cm²]"),
            Ok(Some(Col::Pressure(0, 2)))
        );
        assert_eq!(
            classify("right angular Z[dps]"),
            Ok(Some(Col::Gyr(1, 2, std::f32::consts::PI / 180.0)))
        );
        assert_eq!(classify("right total force[N]"), Ok(Some(Col::Total(1))));
        assert_eq!(classify("left steps[]"), Ok(Some(Col::Steps(0))));
        assert_eq!(classify("left center of pressure X[-0.5...+0.5]"), Ok(None));
        assert_eq!(classify("Right Events label[]"), Ok(None));
        assert!(classify("left pressure 17[N/cm²]").is_err());
        assert!(classify("left acceleration X[mg]").is_err());
        assert!(classify("left total force[kg]").is_err());
    }

    #[test]
    fn the_split_keeps_the_total_and_follows_the_regions() {
        let mut s = SideSample {
            total: 600.0,
            ..SideSample::default()
        };
        s.pressure[0] = 10.0; // heel
        s.pressure[5] = 5.0; // mid
        s.pressure[12] = 15.0; // toe
        let c = s.cells();
        assert!((c.iter().sum::<f32>() - 600.0).abs() < 1e-3, "{c:?}");
        assert!(
            (c[0] - 200.0).abs() < 1e-3 && (c[1] - 100.0).abs() < 1e-3,
            "{c:?}"
        );
        s.pressure = [0.0; CELLS];
        assert_eq!(s.cells(), [0.0; 3]);
    }
}
