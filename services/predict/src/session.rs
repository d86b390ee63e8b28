//! A wearer's session calibration of a model (`exo-calibrate`): from a short recording of the
//! wearer standing still and then walking a few steps, the IMU mounting of each site (the
//! sensor → segment rotation, [`crate::align::estimate`]) and, when the recording has
//! insole force or the load is given, the wearer's quiet-standing load. The result is the model
//! with both folded in ([`Model::with_calibration`], [`Model::with_wearer_load`]), which the live
//! predictor runs at no cost per frame and which `exo-ctl swap` hands to a running pipeline.
//!
//! One home for the estimate: the trainer (each training trial's rotation and load), the
//! evaluation (each test trial's session calibration), `exo-calibrate` and the main job's live
//! calibration ([`SessionWindow`]) all call [`estimate_rows`] and [`quiet_standing_load`]. The
//! one difference: a site that cannot be calibrated (no quiet standing, too few steps) is an
//! error in [`calibrate`], where the trainer keeps the raw axes and notes it. A live model with
//! a wrong rotation would time the assist wrongly; no calibrated model is the safe outcome, and
//! the wearer records again.

use exo_shared::dataset::Trial;
use exo_shared::payload::{Frame, IMU_CHANNELS};

use crate::align::{self, AlignConfig, Rotation};
use crate::model::Model;

/// |gyr| below this on every site counts as standing still, rad/s.
pub const STILL_GYR: f32 = 0.3;

/// The calibration estimate of each of `sites` IMU sites from input rows `x`
/// (`[frames][6 * sites]`).
pub fn estimate_rows(x: &[f32], sites: usize) -> Vec<Result<align::Estimate, align::AlignError>> {
    let ni = sites * IMU_CHANNELS;
    (0..sites)
        .map(|k| {
            let frames = x
                .chunks_exact(ni)
                .map(|row| &row[k * IMU_CHANNELS..(k + 1) * IMU_CHANNELS]);
            align::estimate(frames, &AlignConfig::default())
        })
        .collect()
}

/// The quiet-standing load from input rows `x` (`[frames][ni]`) and the force total of each
/// frame: the median over the still frames (every site's `|gyr| <` [`STILL_GYR`]) of the total.
/// With fewer than 50 still frames, the median over the frames carrying at least half the peak
/// total. `None` when there is no load.
pub fn quiet_standing_load(x: &[f32], ni: usize, total: &[f32]) -> Option<f32> {
    let still: Vec<f32> = x
        .chunks_exact(ni)
        .zip(total)
        .filter(|(row, _)| {
            row.chunks_exact(IMU_CHANNELS)
                .all(|s| (s[3] * s[3] + s[4] * s[4] + s[5] * s[5]).sqrt() < STILL_GYR)
        })
        .map(|(_, &v)| v)
        .collect();
    let peak = total.iter().copied().fold(0.0f32, f32::max);
    let pick = if still.len() >= 50 {
        still
    } else {
        total.iter().copied().filter(|&v| v >= 0.5 * peak).collect()
    };
    let m = median(pick)?;
    (m.is_finite() && m > 0.0).then_some(m)
}

fn median(mut v: Vec<f32>) -> Option<f32> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f32::total_cmp);
    Some(v[v.len() / 2])
}

/// Where the wearer's quiet-standing load comes from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LoadFrom {
    /// The recording's force columns (the model's cells); an error without them.
    Recording,
    /// Given, in the model's force unit.
    Given(f32),
    /// Keep the model's (its training trials' mean).
    Model,
}

/// A calibration that could not be made.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error("the recording has no IMU site {site:?} (it has {have:?}): the model needs {need:?}")]
    MissingSite {
        site: String,
        have: Vec<String>,
        need: Vec<String>,
    },
    #[error(
        "site {site}: {detail}: record the wearer standing still for a second, then walking at least 10 steps"
    )]
    Site { site: String, detail: String },
    #[error(
        "the recording has no force column {cell} of the model's outputs: give the wearer's quiet-standing load (--standing-load) or keep the model's (--keep-load)"
    )]
    NoForce { cell: String },
    #[error("no quiet-standing load in the recording's force (no still frames with load)")]
    NoLoad,
    #[error(
        "the model was trained without IMU alignment and without load-relative targets: nothing to calibrate (train it with exo-train's defaults)"
    )]
    Nothing,
    #[error("{0}")]
    Model(#[from] crate::model::ModelError),
}

/// What a calibration found.
#[derive(Debug, Clone)]
pub struct Calibrated {
    pub model: Model,
    /// Per model site (empty for a model without alignment).
    pub rotations: Vec<Rotation>,
    /// Sites whose swing axis sign came from the fixed rule of the sensor's axes, not from the
    /// swing's asymmetry: a sensor of such a site strapped facing the other way (turned 180°
    /// about the vertical) is not told apart.
    pub sign_unresolved: Vec<String>,
    /// The wearer's quiet-standing load used, model unit (`None`: the model has no load scaling).
    pub load: Option<f32>,
}

/// Calibrates `model` for the wearer of `trial` (a recording in the dataset format, e.g.
/// `exo-record export` of a session); `label` names the recording in the model's metadata.
pub fn calibrate(
    model: &Model,
    trial: &Trial,
    load: LoadFrom,
    label: &str,
) -> Result<Calibrated, SessionError> {
    if model.file_meta().align.is_none() && model.file_meta().load.is_none() {
        return Err(SessionError::Nothing);
    }
    let sites = model.sites().to_vec();
    let mut index = Vec::with_capacity(sites.len());
    for s in &sites {
        let k =
            trial
                .sites
                .iter()
                .position(|t| t == s)
                .ok_or_else(|| SessionError::MissingSite {
                    site: s.clone(),
                    have: trial.sites.clone(),
                    need: sites.clone(),
                })?;
        index.push(k);
    }
    let ni = sites.len() * IMU_CHANNELS;
    let mut x = Vec::with_capacity(trial.len() * ni);
    for row in &trial.imu {
        for &k in &index {
            x.extend_from_slice(&row[k]);
        }
    }
    let mut m = model.clone();
    let mut rotations = Vec::new();
    let mut sign_unresolved = Vec::new();
    if model.file_meta().align.is_some() {
        for (e, site) in estimate_rows(&x, sites.len()).into_iter().zip(&sites) {
            let e = e.map_err(|e| SessionError::Site {
                site: site.clone(),
                detail: e.to_string(),
            })?;
            if !e.sign_resolved {
                sign_unresolved.push(site.clone());
            }
            rotations.push(e.rotation);
        }
        let known = sites.iter().map(|s| !sign_unresolved.contains(s)).collect();
        m = m.with_calibration(
            rotations.clone(),
            Some(known),
            &format!("session calibration from {label}"),
        )?;
    }
    let mut used = None;
    if model.file_meta().load.is_some() {
        let wearer = match load {
            LoadFrom::Model => None,
            LoadFrom::Given(l) => Some(l),
            LoadFrom::Recording => {
                let mut total = vec![0.0f32; trial.len()];
                for (cell, &(foot, slot)) in model.meta().outputs.iter().zip(model.output_cells()) {
                    if !trial.has_force(foot, slot) {
                        return Err(SessionError::NoForce { cell: cell.clone() });
                    }
                    for (t, f) in total.iter_mut().zip(&trial.force) {
                        *t += f[foot][slot];
                    }
                }
                Some(quiet_standing_load(&x, ni, &total).ok_or(SessionError::NoLoad)?)
            }
        };
        if let Some(l) = wearer {
            let source = match load {
                LoadFrom::Given(_) => "given".to_string(),
                _ => format!("quiet standing of {label}"),
            };
            m = m.with_wearer_load(l, &source)?;
        }
        used = m.file_meta().load.as_ref().map(|l| l.wearer_n);
    }
    Ok(Calibrated {
        model: m,
        rotations,
        sign_unresolved,
        load: used,
    })
}

/// The last frames of a live session as a dataset trial, for [`calibrate`]: the frames a
/// pipeline publishes are the wearer's recording. Keeps between `cap` and `1.5 cap` rows
/// (the oldest rows beyond `cap` are dropped together, so a push costs O(1) amortised); a force
/// cell counts as recorded when every kept row has it.
#[derive(Debug, Clone)]
pub struct SessionWindow {
    trial: Trial,
    cap: usize,
    /// Per kept row: its frame's `force_valid`.
    valid: Vec<u32>,
    t0_ns: Option<u64>,
}

impl SessionWindow {
    /// A window of the IMU sites `sites` (frame IMU order) over the last `cap` frames.
    pub fn new(sites: Vec<String>, cap: usize) -> Self {
        let cap = cap.max(1);
        let mut trial = Trial::new("live", sites, 0, false);
        let room = cap + cap / 2 + 1;
        trial.t.reserve(room);
        trial.imu.reserve(room);
        trial.force.reserve(room);
        Self {
            trial,
            cap,
            valid: Vec::with_capacity(room),
            t0_ns: None,
        }
    }

    /// Appends one frame.
    pub fn push(&mut self, f: &Frame) {
        if self.trial.len() >= self.cap + self.cap / 2 {
            let drop = self.trial.len() - self.cap;
            self.trial.t.drain(..drop);
            self.trial.imu.drain(..drop);
            self.trial.force.drain(..drop);
            self.valid.drain(..drop);
        }
        let t0 = *self.t0_ns.get_or_insert(f.t_frame_ns);
        self.trial
            .t
            .push(f.t_frame_ns.saturating_sub(t0) as f64 * 1e-9);
        self.trial.imu.push(f.imu);
        self.trial.force.push(f.force);
        self.valid.push(f.force_valid);
        self.trial.force_mask = self.valid.iter().fold(u32::MAX, |m, v| m & v);
    }

    /// Keeps only the last `cap` frames (what a calibration should see: the window, not up to
    /// half as much again).
    pub fn trim(&mut self) {
        if self.trial.len() > self.cap {
            let drop = self.trial.len() - self.cap;
            self.trial.t.drain(..drop);
            self.trial.imu.drain(..drop);
            self.trial.force.drain(..drop);
            self.valid.drain(..drop);
            self.trial.force_mask = self.valid.iter().fold(u32::MAX, |m, v| m & v);
        }
    }

    /// Frames kept.
    pub fn len(&self) -> usize {
        self.trial.len()
    }

    /// Whether no frame was kept yet.
    pub fn is_empty(&self) -> bool {
        self.trial.len() == 0
    }

    /// Seconds of frames kept.
    pub fn seconds(&self) -> f64 {
        self.trial.len() as f64 / exo_shared::dataset::FRAME_RATE_HZ
    }

    /// The kept frames as a trial (`t` from the first frame ever pushed, s).
    pub fn trial(&self) -> &Trial {
        &self.trial
    }
}

/// When the main job calibrates its wearer from the live frames ([`LiveCalibration`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LiveConfig {
    /// First try after this many seconds of frames (standing, then the first steps).
    pub after_s: f64,
    /// Then try again every this many seconds.
    pub every_s: f64,
    /// Frames of the last this many seconds are the recording.
    pub window_s: f64,
    /// A new calibration is offered when a site's rotation differs from the one in use by more
    /// than this, degrees (a sensor strapped on again, or slipped) …
    pub min_change_deg: f64,
    /// … or the wearer's load by more than this share.
    pub min_load_change: f32,
}

impl Default for LiveConfig {
    fn default() -> Self {
        Self {
            after_s: 10.0,
            every_s: 5.0,
            window_s: 20.0,
            min_change_deg: 5.0,
            min_load_change: 0.05,
        }
    }
}

/// What one try of [`LiveCalibration::frame`] found.
#[derive(Debug)]
pub enum LiveOutcome {
    /// No calibration from the window (too little standing or walking): the model in use stays.
    Failed(SessionError),
    /// The swing's asymmetry did not decide which way round these sites' sensors are (a sensor
    /// facing backwards would not be told apart): with no one to confirm it live, the model in
    /// use stays, and a later window with more walking decides.
    Undecided { sites: Vec<String> },
    /// The window does not show one mounting clearly: it has no quiet standing to take gravity
    /// from, or its two halves disagree on a site's rotation by more than
    /// [`LiveConfig::min_change_deg`] (the sensor moved within the window: strapped on again,
    /// slipping, so the window's mean would be neither mounting). The model in use stays.
    Unsettled { reason: String },
    /// The window's calibration is within the thresholds of the one in use.
    Unchanged { max_change_deg: f64 },
    /// A calibration that differs from the one in use: hand it to the pipeline
    /// ([`LiveCalibration::accepted`] once it runs).
    New {
        calibrated: Box<Calibrated>,
        /// Largest change of a site's rotation from the one in use, degrees.
        max_change_deg: f64,
        /// The window's seconds of frames.
        seconds: f64,
    },
}

/// The main job's session calibration from the live stream: the frames the pipeline publishes
/// are the wearer's recording. Every [`LiveConfig::every_s`] the last [`LiveConfig::window_s`]
/// of frames are calibrated ([`calibrate`]); a result that differs from the calibration in use
/// is offered as [`LiveOutcome::New`], and becomes the one in use when the caller says it was
/// swapped in ([`LiveCalibration::accepted`]). An observer's step: it never touches a control
/// stage, which only ever runs a model that `exo-ctl swap`'s checks accepted.
#[derive(Debug)]
pub struct LiveCalibration {
    model: Model,
    cfg: LiveConfig,
    window: SessionWindow,
    /// The rotations and load in use (at first the model's own).
    rotations: Vec<Rotation>,
    load: Option<f32>,
    frames: u64,
    next_try: u64,
    busy: bool,
    tries: u32,
}

impl LiveCalibration {
    /// Calibrates `model` (its IMU sites in frame order) live. A model without alignment or
    /// load scaling has nothing to calibrate ([`SessionError::Nothing`]).
    pub fn new(model: Model, cfg: LiveConfig) -> Result<Self, SessionError> {
        if model.file_meta().align.is_none() && model.file_meta().load.is_none() {
            return Err(SessionError::Nothing);
        }
        let rate = exo_shared::dataset::FRAME_RATE_HZ;
        let rotations = model
            .file_meta()
            .align
            .as_ref()
            .map(|a| a.rotations.clone())
            .unwrap_or_default();
        let load = model.file_meta().load.as_ref().map(|l| l.wearer_n);
        Ok(Self {
            window: SessionWindow::new(model.sites().to_vec(), (cfg.window_s * rate) as usize),
            model,
            cfg,
            rotations,
            load,
            frames: 0,
            next_try: (cfg.after_s * rate).round() as u64,
            busy: false,
            tries: 0,
        })
    }

    /// The model calibrated (as given).
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// Tries so far.
    pub fn tries(&self) -> u32 {
        self.tries
    }

    /// Takes one frame; at a try, what it found.
    pub fn frame(&mut self, f: &Frame) -> Option<LiveOutcome> {
        self.window.push(f);
        self.frames += 1;
        if self.busy || self.frames < self.next_try {
            return None;
        }
        self.next_try = self.frames
            + (self.cfg.every_s * exo_shared::dataset::FRAME_RATE_HZ)
                .round()
                .max(1.0) as u64;
        self.tries += 1;
        self.window.trim();
        let label = format!(
            "the live frames of {:.1}..{:.1} s",
            self.window.trial().t.first().copied().unwrap_or(0.0),
            self.window.trial().t.last().copied().unwrap_or(0.0)
        );
        let c = match calibrate(
            &self.model,
            self.window.trial(),
            LoadFrom::Recording,
            &label,
        ) {
            // IMU-only frames: the rotation, with the model's load
            Err(SessionError::NoForce { .. } | SessionError::NoLoad) => {
                calibrate(&self.model, self.window.trial(), LoadFrom::Model, &label)
            }
            other => other,
        };
        let c = match c {
            Ok(c) => c,
            Err(e) => return Some(LiveOutcome::Failed(e)),
        };
        if !c.sign_unresolved.is_empty() {
            return Some(LiveOutcome::Undecided {
                sites: c.sign_unresolved,
            });
        }
        if let Some(reason) = self.unsettled() {
            return Some(LiveOutcome::Unsettled { reason });
        }
        let max_change_deg = c
            .rotations
            .iter()
            .zip(&self.rotations)
            .map(|(a, b)| align::angle_between(a, b).to_degrees())
            .fold(0.0, f64::max);
        let load_changed = match (c.load, self.load) {
            (Some(new), Some(old)) => (new - old).abs() > self.cfg.min_load_change * old,
            _ => false,
        };
        if max_change_deg <= self.cfg.min_change_deg && !load_changed {
            return Some(LiveOutcome::Unchanged { max_change_deg });
        }
        self.busy = true;
        Some(LiveOutcome::New {
            calibrated: Box::new(c),
            max_change_deg,
            seconds: self.window.seconds(),
        })
    }

    /// Why the window does not show one mounting clearly, if it does not: a site without quiet
    /// standing in the window, or one whose rotation differs between the window's halves by
    /// more than [`LiveConfig::min_change_deg`] (halves compared when both have quiet standing).
    fn unsettled(&self) -> Option<String> {
        let t = self.window.trial();
        let sites = self.model.sites();
        let ni = sites.len() * IMU_CHANNELS;
        let est = |r: &[[[f32; IMU_CHANNELS]; exo_shared::payload::MAX_IMUS]]| {
            let mut x = Vec::with_capacity(r.len() * ni);
            for row in r {
                for site in &row[..sites.len()] {
                    x.extend_from_slice(site);
                }
            }
            estimate_rows(&x, sites.len())
        };
        for (e, site) in est(&t.imu).iter().zip(sites) {
            if matches!(e, Ok(e) if e.still_frames == 0) {
                return Some(format!("{site}: no quiet standing in the window"));
            }
        }
        let half = t.len() / 2;
        let (a, b) = (est(&t.imu[..half]), est(&t.imu[half..]));
        a.iter()
            .zip(&b)
            .zip(sites)
            .filter_map(|((a, b), site)| match (a, b) {
                (Ok(a), Ok(b)) if a.still_frames > 0 && b.still_frames > 0 => Some((
                    site,
                    align::angle_between(&a.rotation, &b.rotation).to_degrees(),
                )),
                _ => None,
            })
            .filter(|(_, d)| *d > self.cfg.min_change_deg)
            .max_by(|x, y| x.1.total_cmp(&y.1))
            .map(|(site, d)| {
                format!("{site}: the window's halves differ by {d:.1} deg (the sensor moved)")
            })
    }

    /// The offered calibration runs now (swapped in): later tries compare with it.
    pub fn accepted(&mut self, c: &Calibrated) {
        self.rotations = c.rotations.clone();
        self.load = c.load;
        self.busy = false;
    }

    /// The offered calibration was not swapped in (refused by the swap's checks): later tries
    /// compare with the one in use, and the next comes after six times the usual interval, not
    /// to start a refused candidate predictor every few seconds.
    pub fn declined(&mut self) {
        self.busy = false;
        let every = (self.cfg.every_s * exo_shared::dataset::FRAME_RATE_HZ)
            .round()
            .max(1.0) as u64;
        self.next_try = self.frames + 6 * every;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::align::testing::walk;
    use crate::align::{IDENTITY, angle_between, axis_angle, compose, rotate_site};
    use crate::model::testing::random_model;
    use exo_shared::payload::MAX_CELLS;

    /// Frame `k` of a wearer whose two shanks walk bouts of [`walk`] (2 s of standing, then 8 s
    /// of walking, again and again), the second sensor mounted by `mount`, with 700 N on the
    /// insoles while standing.
    fn frame(k: usize, gait: &[[f32; 6]], mount: &Rotation) -> Frame {
        let g = k % gait.len();
        let mut f: Frame = bytemuck::Zeroable::zeroed();
        f.index = k as u64;
        f.t_frame_ns = 1_000_000_000 + k as u64 * 10_000_000;
        f.n_imus = 2;
        f.imu[0] = gait[g];
        f.imu[1] = gait[g];
        rotate_site(mount, &mut f.imu[1]);
        let standing = g < 200;
        f.force = if standing {
            [[100.0, 100.0, 150.0, 0.0], [100.0, 100.0, 150.0, 0.0]]
        } else {
            [[300.0, 50.0, 20.0, 0.0], [0.0, 0.0, 10.0, 0.0]]
        };
        f.force_valid = 0b0111 | (0b0111 << MAX_CELLS);
        f
    }

    fn calibrated_model() -> Model {
        random_model(20, 20, 2, 8, &[4], 7)
            .with_calibration(vec![IDENTITY; 2], None, "test")
            .unwrap()
            .with_wearer_load(700.0, "test")
            .unwrap()
    }

    #[test]
    fn median_picks_the_middle() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(vec![]), None);
    }

    #[test]
    fn the_session_window_keeps_the_last_frames_and_the_cells_every_row_has() {
        let gait = walk(1000);
        let mut w = SessionWindow::new(vec!["a".into(), "b".into()], 100);
        for k in 0..400 {
            let mut f = frame(k, &gait, &IDENTITY);
            if k == 130 {
                f.force_valid &= !1; // one frame without the left heel
            }
            w.push(&f);
            assert!(w.len() <= 150, "{} rows kept", w.len());
            if k >= 100 {
                assert!(w.len() >= 100);
            }
            if (130..150).contains(&k) {
                assert_eq!(
                    w.trial().force_mask & 1,
                    0,
                    "frame {k}: the gap is in the window"
                );
            }
        }
        assert_eq!(w.trial().force_mask, 0b0111 | (0b0111 << MAX_CELLS));
        let t = w.trial();
        assert_eq!(t.imu.len(), t.len());
        assert_eq!(t.force.len(), t.len());
        assert!(
            (t.t[t.len() - 1] - 3.99).abs() < 1e-9,
            "{}",
            t.t[t.len() - 1]
        );
        w.trim();
        assert_eq!(w.len(), 100);
        assert!((w.trial().t[0] - 3.0).abs() < 1e-9);
    }

    #[test]
    fn live_calibration_offers_the_wearers_mounting_once_and_again_when_it_changes() {
        let gait = walk(1000);
        let cfg = LiveConfig {
            after_s: 8.0,
            every_s: 4.0,
            window_s: 20.0,
            ..LiveConfig::default()
        };
        let mut live = LiveCalibration::new(calibrated_model(), cfg).unwrap();
        let mount = axis_angle([0.0, 0.0, 1.0], 30f64.to_radians());
        let mut outcomes = Vec::new();
        for k in 0..1600 {
            if let Some(o) = live.frame(&frame(k, &gait, &mount)) {
                outcomes.push((k, o));
                if let Some((_, LiveOutcome::New { calibrated, .. })) = outcomes.last() {
                    let c = calibrated.clone();
                    live.accepted(&c);
                }
            }
        }
        let (k, first) = &outcomes[0];
        assert_eq!(*k, 799, "the first try is at after_s");
        let LiveOutcome::New {
            calibrated,
            max_change_deg,
            ..
        } = first
        else {
            panic!("first try: {first:?}");
        };
        assert!(*max_change_deg > 25.0, "{max_change_deg}");
        let r = &calibrated.rotations;
        // the mounted sensor's rotation undoes the mounting: both sites see the same segment
        let d = angle_between(&compose(&r[1], &mount), &r[0]).to_degrees();
        assert!(
            d < 2.0,
            "site 2 after its calibration is {d:.2} deg from site 1"
        );
        assert!((calibrated.load.unwrap() - 700.0).abs() < 1.0);
        assert!(calibrated.model.model_id() != live.model().model_id());
        for (k, o) in &outcomes[1..] {
            assert!(
                matches!(o, LiveOutcome::Unchanged { max_change_deg } if *max_change_deg < 2.0),
                "frame {k}: {o:?}"
            );
        }
        // declined: the next try waits six intervals
        live.declined();
        let n = (1600..6000)
            .find(|&k| live.frame(&frame(k, &gait, &mount)).is_some())
            .unwrap();
        assert!(
            n >= 1600 + 6 * 400 - 1,
            "the try after a refusal came at frame {n}"
        );
        // strapped on again, 40 deg the other way: offered again once the window holds it
        let mount2 = axis_angle([0.0, 0.0, 1.0], -10f64.to_radians());
        let mut again = None;
        let start = n + 1;
        for k in start..start + 4400 {
            if let Some(o @ LiveOutcome::New { .. }) = live.frame(&frame(k, &gait, &mount2)) {
                again = Some((k, o));
                break;
            }
        }
        let (k, o) = again.expect("the new mounting was never offered");
        assert!(
            k >= start + 1000,
            "frame {k}: offered while the window held mostly the old mounting"
        );
        let LiveOutcome::New { calibrated, .. } = o else {
            unreachable!()
        };
        let r = &calibrated.rotations;
        let d = angle_between(&compose(&r[1], &mount2), &r[0]).to_degrees();
        assert!(d < 5.0, "frame {k}: {d:.2} deg");
    }

    #[test]
    fn a_model_without_alignment_or_load_has_nothing_to_calibrate_live() {
        let m = random_model(20, 20, 2, 8, &[4], 7);
        assert!(matches!(
            LiveCalibration::new(m, LiveConfig::default()),
            Err(SessionError::Nothing)
        ));
    }
}
