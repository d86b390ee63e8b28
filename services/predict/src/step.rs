//! The prediction step, in the copper-rs shape: built once from its configuration, then driven
//! frame by frame, live or offline.
//!
//! * [`PredictionStep`]: the per-frame prediction — push the frame's inputs into the window,
//!   run the network, scatter the outputs into the force slots, update the gait tracker. It
//!   exists once: the live predictor ([`FrameStep`]), `exo-eval`'s trials, `exo-train`'s test
//!   metrics and `exo-bench` all call it.
//! * [`FrameStep`]: what `exo-predict` does with every [`Frame`] and [`Control`] it receives:
//!   the prediction step, a restart of the window when the frame sequence breaks, the warm-up
//!   on the service's history, and the active/shadow role through handovers
//!   ([`FrameStep::on_control`], [`FrameStep::on_frame`]). `main.rs` only opens the ports.
//!
//! Neither allocates after construction.

use exo_shared::payload::{
    Control, FEET, FRAME_PERIOD_NS, Frame, IMU_CHANNELS, MAX_CELLS, MAX_IMUS, Prediction, cell,
    flags, role, side,
};
use exo_shared::runner::Clock;

use crate::gait::{GaitConfig, GaitConfigError, GaitTracker};
use crate::lstm::{PredictError, Predictor};
use crate::model::Model;
use crate::mounting::{Mounting, MountingCheck, MountingConfig, MountingConfigError};

/// One frame's prediction.
#[derive(Debug, Clone, Copy)]
pub struct Predicted<'a> {
    /// The network's outputs in model order, N.
    pub outputs: &'a [f32],
    /// The same as `force[foot][slot]` (slots the model does not predict are 0).
    pub force: [[f32; MAX_CELLS]; FEET],
    /// The walking phase per foot from the predicted force.
    pub phase: [u32; FEET],
    /// The gait events ([`exo_shared::payload::event`] bits) of this frame.
    pub events: u32,
    /// Whether the IMUs sit the way the model expects ([`crate::mounting`]); anything but
    /// [`Mounting::Ok`] means: no assist on this prediction.
    pub mounting: Mounting,
    /// The swing has confirmed every IMU it can ([`MountingCheck::confirmed`]).
    pub confirmed: bool,
}

/// The per-frame prediction of one model: window, network, gait tracker. See the module docs.
#[derive(Debug, Clone)]
pub struct PredictionStep {
    model: Model,
    predictor: Predictor,
    gait: GaitTracker,
    mounting: MountingCheck,
    force_mask: u32,
    input: Vec<f32>,
    output: Vec<f32>,
}

/// Settings a step cannot run with.
#[derive(Debug, thiserror::Error)]
pub enum StepConfigError {
    #[error(transparent)]
    Gait(#[from] GaitConfigError),
    #[error(transparent)]
    Mounting(#[from] MountingConfigError),
}

impl PredictionStep {
    /// The step of `model` with the gait settings `gait` and the default mounting check.
    pub fn new(model: Model, gait: &GaitConfig) -> Result<Self, GaitConfigError> {
        Self::build(model, gait, MountingConfig::default())
    }

    /// The step of `model` with the gait settings `gait` and the mounting check `mounting`.
    pub fn with_mounting(
        model: Model,
        gait: &GaitConfig,
        mounting: &MountingConfig,
    ) -> Result<Self, StepConfigError> {
        mounting.validate()?;
        Ok(Self::build(model, gait, *mounting)?)
    }

    fn build(
        model: Model,
        gait: &GaitConfig,
        mounting: MountingConfig,
    ) -> Result<Self, GaitConfigError> {
        Ok(Self {
            predictor: Predictor::new(&model),
            gait: GaitTracker::new(gait)?,
            mounting: MountingCheck::of_model(&model, mounting),
            force_mask: model.force_mask(),
            input: vec![0.0; model.n_inputs()],
            output: vec![0.0; model.n_outputs()],
            model,
        })
    }

    /// The model.
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// Whether the window is full (the next frame gives a prediction).
    pub fn ready(&self) -> bool {
        self.predictor.ready()
    }

    /// The mounting check's verdict after the last frame.
    pub fn mounting(&self) -> Mounting {
        self.mounting.verdict()
    }

    /// Whether the mounting check is on (the model has an IMU calibration and the settings do
    /// not turn it off).
    pub fn mounting_checked(&self) -> bool {
        self.mounting.active()
    }

    /// Forgets the window and the gait state (a hole in the frames, a new trial). The
    /// mounting check goes on: the sensors are the same (had one been re-strapped in the hole,
    /// its mean follows within a second, as for a sensor that slips while walking).
    pub fn reset(&mut self) {
        self.predictor.reset();
        self.gait.reset();
    }

    /// Takes one frame of input channels in model order. Once the window is full, predicts,
    /// scatters and updates the gait tracker; before that returns `None`. A refused frame (wrong
    /// length, not finite) leaves window and gait state as they were.
    pub fn step(&mut self, input: &[f32]) -> Result<Option<Predicted<'_>>, PredictError> {
        self.predictor.push_frame(input)?;
        self.mounting.update(input);
        self.after_push()
    }

    /// [`PredictionStep::step`] on a frame's IMU block (the model's sites in order).
    pub fn step_imu(
        &mut self,
        imu: &[[f32; IMU_CHANNELS]; MAX_IMUS],
    ) -> Result<Option<Predicted<'_>>, PredictError> {
        self.model.gather_input(imu, &mut self.input);
        self.predictor.push_frame(&self.input)?;
        self.mounting.update(&self.input);
        self.after_push()
    }

    fn after_push(&mut self) -> Result<Option<Predicted<'_>>, PredictError> {
        if !self.predictor.ready() {
            return Ok(None);
        }
        self.predictor.predict(&mut self.output)?;
        let mut force = [[0f32; MAX_CELLS]; FEET];
        self.model.scatter_output(&self.output, &mut force);
        let (phase, events) = self.gait.update(&force, self.force_mask);
        Ok(Some(Predicted {
            outputs: &self.output,
            force,
            phase,
            events,
            mounting: self.mounting.verdict(),
            confirmed: self.mounting.confirmed(),
        }))
    }
}

/// A model that cannot serve the pipeline it was started in.
#[derive(Debug, thiserror::Error)]
#[error("{origin} does not fit: {problem}")]
pub struct FitError {
    /// The model file, or "the bundled model".
    pub origin: String,
    pub problem: String,
}

/// Refuses a model that cannot serve a pipeline of `imus` IMUs whose delay needs a horizon of at
/// least `min_horizon` frames, naming what does not fit.
pub fn check_fit(model: &Model, origin: &str, imus: u32, min_horizon: u32) -> Result<(), FitError> {
    let fail = |problem: String| FitError {
        origin: origin.to_string(),
        problem,
    };
    if model.sites().len() > imus as usize {
        return Err(fail(format!(
            "the model needs {} IMU sites ({:?}) but the frames carry {imus} (--imus)",
            model.sites().len(),
            model.sites(),
        )));
    }
    let rate = model.meta().frame_rate_hz;
    let grid = 1e9 / FRAME_PERIOD_NS as f64;
    if (rate - grid).abs() > 1e-6 * grid {
        return Err(fail(format!(
            "it was trained on frames at {rate} Hz but the pipeline's frames are at {grid} Hz \
             (its window and horizon would mean other times)"
        )));
    }
    let mask = model.force_mask();
    for (foot, name) in side::NAMES.iter().enumerate().take(FEET) {
        let toe = 1u32 << (foot * MAX_CELLS + cell::TOE);
        if mask & toe == 0 {
            return Err(fail(format!(
                "it does not predict the {name} toe force, which the assist timing needs (toe \
                 force falls to the threshold: swing starts)"
            )));
        }
    }
    if (model.horizon() as u32) < min_horizon {
        return Err(fail(format!(
            "its horizon is s = {} frames ({} ms) but this pipeline needs at least {min_horizon} \
             frames (--min-horizon: the measured delay t_d)",
            model.horizon(),
            model.horizon() * 10,
        )));
    }
    Ok(())
}

/// The role this predictor's predictions carry, frame by frame, through handovers.
///
/// The supervisor announces a handover some frames ahead: "from frame F, the predictor with
/// pid P is active". P becomes active at F, every other predictor a shadow at F, so each frame
/// has exactly one active prediction. A hot standby ([`role::STANDBY`]) that is not named stays
/// a standby: a swap's handover to a candidate does not end its watch (the supervisor replaces
/// it on the new model once the swap is done), and the promotion of a standby after a crash
/// names that standby only. Announcements older than this process are about its predecessors
/// and are ignored (the control state is kept for late joiners).
#[derive(Debug, Clone)]
pub struct Handover {
    current: u32,
    pending: Option<(u64, u32)>,
    last_seq: Option<u64>,
}

impl Handover {
    /// Starts in `initial` ([`role::ACTIVE`] or [`role::SHADOW`]).
    pub fn new(initial: u32) -> Self {
        Self {
            current: initial,
            pending: None,
            last_seq: None,
        }
    }

    /// Takes a control message seen by the process `my_pid` that started at `started_ns`.
    pub fn on_control(&mut self, c: &Control, started_ns: u64, my_pid: u32) {
        if c.from_frame == 0 || c.t_ns < started_ns || self.last_seq == Some(c.seq) {
            return;
        }
        self.last_seq = Some(c.seq);
        let new = if c.active_pid == my_pid {
            role::ACTIVE
        } else if self.current == role::STANDBY
            && self.pending.is_none_or(|(_, r)| r == role::STANDBY)
        {
            role::STANDBY
        } else {
            role::SHADOW
        };
        tracing::info!(
            from_frame = c.from_frame,
            active_pid = c.active_pid,
            "handover announced: {} from frame {}",
            match new {
                role::ACTIVE => "active",
                role::STANDBY => "standby",
                _ => "shadow",
            },
            c.from_frame
        );
        self.pending = Some((c.from_frame, new));
    }

    /// The role of frame `frame` (frames come in increasing order).
    pub fn role_for(&mut self, frame: u64) -> u32 {
        if let Some((from, new)) = self.pending
            && frame >= from
        {
            self.current = new;
            self.pending = None;
        }
        self.current
    }
}

/// A frame older than this on arrival is from the service's history (warm-up).
pub const WARMUP_AGE_NS: u64 = 3 * FRAME_PERIOD_NS;

/// Who this predictor is, for [`FrameStep`].
#[derive(Debug, Clone, Copy)]
pub struct Identity {
    /// Stamped on every prediction.
    pub predictor_id: u64,
    /// The process id the supervisor names in handovers.
    pub pid: u32,
    /// When the process started: earlier handovers are about its predecessors.
    pub started_ns: u64,
    /// [`role::ACTIVE`] or [`role::SHADOW`] until a handover says otherwise.
    pub initial_role: u32,
}

/// Counters of a [`FrameStep`].
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct FrameStats {
    /// Predictions handed out for publishing.
    pub predictions: u64,
    /// Window restarts after a hole in the frame sequence.
    pub resets: u64,
    /// History frames that filled the window without being published.
    pub warmup: u64,
    /// Frames at or before the last one taken (a restarted resampler's rebuilt frames): skipped.
    pub repeated: u64,
    /// Published predictions marked [`flags::UNTRUSTED`] by the mounting check.
    pub untrusted: u64,
}

/// A frame the predictor could not use: the process stops (the supervisor restarts it).
#[derive(Debug, thiserror::Error)]
#[error("frame {index}: {error}")]
pub struct FrameError {
    pub index: u64,
    #[source]
    pub error: PredictError,
}

/// The live predictor's step: see the module docs.
#[derive(Debug, Clone)]
pub struct FrameStep {
    step: PredictionStep,
    id: Identity,
    handover: Handover,
    horizon: u32,
    force_mask: u32,
    model_id: u64,
    last_index: Option<u64>,
    warming: bool,
    /// Frames received from before this process's start (the bus's history).
    history: u64,
    mounting: Mounting,
    /// The swing had confirmed every IMU it can at the last prediction.
    confirmed: bool,
    stats: FrameStats,
}

impl FrameStep {
    /// The step of `model` with gait settings `gait` and the default mounting check for the
    /// predictor `id`.
    pub fn new(model: Model, gait: &GaitConfig, id: Identity) -> Result<Self, StepConfigError> {
        Self::with_mounting(model, gait, &MountingConfig::default(), id)
    }

    /// The step of `model` with gait settings `gait` and mounting check `mounting` for the
    /// predictor `id`.
    pub fn with_mounting(
        model: Model,
        gait: &GaitConfig,
        mounting: &MountingConfig,
        id: Identity,
    ) -> Result<Self, StepConfigError> {
        Ok(Self {
            horizon: model.horizon() as u32,
            force_mask: model.force_mask(),
            model_id: model.model_id(),
            step: PredictionStep::with_mounting(model, gait, mounting)?,
            handover: Handover::new(id.initial_role),
            id,
            last_index: None,
            warming: true,
            history: 0,
            mounting: Mounting::Settling,
            confirmed: false,
            stats: FrameStats::default(),
        })
    }

    /// The model.
    pub fn model(&self) -> &Model {
        self.step.model()
    }

    /// Whether the mounting check is on.
    pub fn mounting_checked(&self) -> bool {
        self.step.mounting_checked()
    }

    /// The counters so far.
    pub fn stats(&self) -> FrameStats {
        self.stats
    }

    /// Takes a control message (a handover announced ahead of its frame). Call for every
    /// message before the frames that follow it.
    pub fn on_control(&mut self, c: &Control) {
        self.handover.on_control(c, self.id.started_ns, self.id.pid);
    }

    /// Takes one frame, received at `clock`'s now. Returns `true` with `out` filled when the
    /// prediction is to be published; `false` while the window fills or for a history frame
    /// (warm-up: its time has passed, it only fills window and gait state).
    pub fn on_frame(
        &mut self,
        clock: &impl Clock,
        f: &Frame,
        out: &mut Prediction,
    ) -> Result<bool, FrameError> {
        let t_in = clock.now_ns();
        // A frame at or before the last one: a restarted resampler rebuilding the frames of
        // its raw history (it cannot know which ones its predecessor published). Frames are
        // on the absolute grid and made the same way from the same samples: skip them.
        if self.last_index.is_some_and(|k| f.index <= k) {
            self.stats.repeated += 1;
            return Ok(false);
        }
        // A hole in the frame sequence (frames lost, a resampler restarted without raw
        // history): the window is no longer contiguous, start over.
        if self.last_index.is_some_and(|k| f.index != k + 1) {
            self.step.reset();
            self.stats.resets += 1;
            tracing::debug!(index = f.index, "frame sequence broken, window restarted");
        }
        self.last_index = Some(f.index);
        // Many frames from before this process: it joined a running session (a restart, a
        // swap, a new standby). What its predecessor's mounting check had learnt of the
        // strides before them died with it, so the swing must confirm each sensor again.
        let from_history = self.warming && t_in.saturating_sub(f.t_frame_ns) > WARMUP_AGE_NS;
        if from_history {
            self.history += 1;
            let join = self.step.mounting.config().joined_frames;
            if join > 0 && self.history == u64::from(join) && self.step.mounting.active() {
                self.step.mounting.join_running_session();
                tracing::info!(
                    history = self.history,
                    "joined a running session: assists held until the swing confirms each IMU \
                     sits as the model expects"
                );
            }
        }
        let p = match self.step.step_imu(&f.imu) {
            Ok(Some(p)) => p,
            Ok(None) => return Ok(false),
            Err(error) => {
                return Err(FrameError {
                    index: f.index,
                    error,
                });
            }
        };
        if self.warming {
            if from_history {
                self.stats.warmup += 1;
                return Ok(false);
            }
            self.warming = false;
            tracing::info!(
                warmup = self.stats.warmup,
                index = f.index,
                "window filled; predicting"
            );
        }
        out.force = p.force;
        out.phase = p.phase;
        out.events = p.events;
        out.frame_index = f.index;
        out.t_frame_ns = f.t_frame_ns;
        out.t_target_ns = f.t_frame_ns + self.horizon as u64 * FRAME_PERIOD_NS;
        out.predictor_id = self.id.predictor_id;
        out.model_id = self.model_id;
        out.t_in_ns = t_in;
        out.horizon = self.horizon;
        out.role = self.handover.role_for(f.index);
        out.flags = f.flags & (flags::PROBE | flags::REPLAY | flags::SIMULATED | flags::GAP);
        let mounting = p.mounting;
        if !mounting.trusted() {
            out.flags |= flags::UNTRUSTED;
            self.stats.untrusted += 1;
        } else if p.confirmed {
            out.flags |= flags::CONFIRMED;
        }
        if p.confirmed != self.confirmed {
            self.confirmed = p.confirmed;
            if p.confirmed {
                tracing::info!(
                    index = f.index,
                    "IMU mounting confirmed by the swing (every IMU whose swing sign the model \
                     knows)"
                );
            }
        }
        out.force_mask = self.force_mask;
        out.compute_ns = clock.now_ns() - t_in;
        self.stats.predictions += 1;
        // a change of the verdict's kind (not of its angle) is logged: rare, not per frame
        if std::mem::discriminant(&mounting) != std::mem::discriminant(&self.mounting) {
            self.log_mounting(mounting, f.index, out.role);
        }
        self.mounting = mounting;
        Ok(true)
    }

    #[cold]
    fn log_mounting(&self, now: Mounting, index: u64, role: u32) {
        // the active predictor and its hot standby both log: say which one this is
        let role = match role {
            role::ACTIVE => "active",
            role::STANDBY => "standby",
            _ => "shadow",
        };
        let site = (0..MAX_IMUS)
            .find(|&k| self.step.mounting.site(k).is_some_and(|m| !m.trusted()))
            .and_then(|k| self.step.model().sites().get(k));
        match now {
            Mounting::Ok if self.step.mounting.active() => {
                tracing::info!(
                    index,
                    role,
                    "IMU mounting as the model expects: assists allowed"
                )
            }
            Mounting::Ok => {}
            Mounting::Settling => {
                tracing::info!(index, role, "IMU mounting check settling: assists held")
            }
            Mounting::Unconfirmed => tracing::info!(
                index,
                role,
                site = site.map(String::as_str).unwrap_or("?"),
                "IMU mounting not yet confirmed by the swing (joined a running session, \
                 started while walking, or require_swing): assists held until the next steps \
                 show it"
            ),
            bad => tracing::warn!(
                index,
                role,
                site = site.map(String::as_str).unwrap_or("?"),
                "IMU {bad}: assists held until it sits as the model expects (strap it right, \
                 or calibrate the model to this wearer)"
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::testing::random_model;
    use bytemuck::Zeroable;
    use exo_shared::runner::ManualClock;

    fn handover(seq: u64, t_ns: u64, from_frame: u64, active_pid: u32) -> Control {
        Control {
            seq,
            t_ns,
            from_frame,
            active_pid,
            ..Control::zeroed()
        }
    }

    #[test]
    fn the_named_predictor_becomes_active_and_the_other_shadow_at_the_same_frame() {
        let (mut old, mut new) = (Handover::new(role::ACTIVE), Handover::new(role::SHADOW));
        let c = handover(1, 100, 50, 2);
        old.on_control(&c, 10, 1);
        new.on_control(&c, 20, 2);
        for k in 40..60 {
            let (a, b) = (old.role_for(k), new.role_for(k));
            // Exactly one active prediction per frame.
            assert_ne!(a, b, "frame {k}");
            assert_eq!(b == role::ACTIVE, k >= 50, "frame {k}");
        }
    }

    #[test]
    fn a_handover_published_before_the_process_started_is_ignored() {
        // A predictor restarted after a crash reads the kept control state: the handover in it
        // was for its predecessors and must not demote it.
        let mut h = Handover::new(role::ACTIVE);
        h.on_control(&handover(1, 100, 50, 99), 200, 7);
        assert_eq!(h.role_for(60), role::ACTIVE);
        // The same message again (history and live) counts once; an e-stop-only state
        // (from_frame 0) is no handover.
        h.on_control(&handover(2, 300, 0, 0), 200, 7);
        assert_eq!(h.role_for(61), role::ACTIVE);
    }

    #[test]
    fn a_later_handover_replaces_one_not_yet_reached() {
        let mut h = Handover::new(role::SHADOW);
        h.on_control(&handover(1, 100, 50, 7), 10, 7);
        // Handed back before frame 50 arrived (the swap was abandoned).
        h.on_control(&handover(2, 110, 55, 3), 10, 7);
        assert_eq!(h.role_for(52), role::SHADOW);
        assert_eq!(h.role_for(56), role::SHADOW);
    }

    #[test]
    fn a_standby_not_named_in_a_handover_stays_standby_and_becomes_active_when_named() {
        // A swap hands over to a candidate (pid 5): the standby (pid 3) keeps its watch.
        let mut h = Handover::new(role::STANDBY);
        h.on_control(&handover(1, 100, 50, 5), 10, 3);
        assert_eq!(h.role_for(60), role::STANDBY);
        // The supervisor promotes it after the active predictor died.
        h.on_control(&handover(2, 200, 70, 3), 10, 3);
        assert_eq!(h.role_for(69), role::STANDBY);
        assert_eq!(h.role_for(70), role::ACTIVE);
        // Once active, a later handover to another process makes it a shadow, as any active.
        h.on_control(&handover(3, 300, 90, 8), 10, 3);
        assert_eq!(h.role_for(90), role::SHADOW);
    }

    const N: usize = 4;
    const S: usize = 3;

    fn model() -> Model {
        random_model(N, S, 2, 8, &[4], 5)
    }

    fn id() -> Identity {
        Identity {
            predictor_id: 0xabc,
            pid: 7,
            started_ns: 0,
            initial_role: role::ACTIVE,
        }
    }

    fn frame(index: u64) -> Frame {
        let mut f = Frame::zeroed();
        f.index = index;
        f.t_frame_ns = index * FRAME_PERIOD_NS;
        for (i, site) in f.imu.iter_mut().enumerate() {
            for (c, v) in site.iter_mut().enumerate() {
                *v = ((index as usize * 7 + i * 6 + c) % 11) as f32 * 0.3 - 1.5;
            }
        }
        f.flags = flags::SIMULATED | flags::PROBE;
        f
    }

    /// Feeds frames `range` on time (received 1 ms after their grid time).
    fn feed(
        s: &mut FrameStep,
        clock: &ManualClock,
        range: std::ops::Range<u64>,
    ) -> Vec<Prediction> {
        let mut got = Vec::new();
        for k in range {
            let f = frame(k);
            clock.set(f.t_frame_ns + 1_000_000);
            let mut p = Prediction::zeroed();
            if s.on_frame(clock, &f, &mut p).unwrap() {
                got.push(p);
            }
        }
        got
    }

    #[test]
    fn a_sensor_upside_down_marks_the_predictions_untrusted_once_the_check_settled() {
        // a model calibrated to sensors in the segment frame; the walk of `align`'s tests on
        // both sites, the second one upside down
        let cal = model()
            .with_calibration(vec![crate::align::IDENTITY; 2], None, "test")
            .unwrap();
        let walk = crate::align::testing::walk(600);
        let turn = crate::align::axis_angle([0.0, 1.0, 0.0], std::f64::consts::PI);
        for (upside_down, want_held_after) in [(false, false), (true, true)] {
            let clock = ManualClock::new(0);
            let mut s = FrameStep::new(cal.clone(), &GaitConfig::default(), id()).unwrap();
            // frames `range`, frame k carrying walk[k - shift]: (k, untrusted) per prediction
            let feed_walk = |s: &mut FrameStep, range: std::ops::Range<usize>, shift| {
                let mut got = Vec::new();
                for k in range {
                    let mut f = Frame::zeroed();
                    f.index = k as u64;
                    f.t_frame_ns = k as u64 * FRAME_PERIOD_NS;
                    f.imu[0] = walk[k - shift];
                    f.imu[1] = walk[k - shift];
                    if upside_down {
                        crate::align::rotate_site(&turn, &mut f.imu[1]);
                    }
                    clock.set(f.t_frame_ns + 1_000_000);
                    let mut p = Prediction::zeroed();
                    if s.on_frame(&clock, &f, &mut p).unwrap() {
                        got.push((k, p.flags & flags::UNTRUSTED != 0));
                    }
                }
                got
            };
            let flagged = feed_walk(&mut s, 0..walk.len(), 0);
            // settling: the first second is held either way
            assert!(flagged.iter().filter(|(k, _)| *k < 99).all(|(_, u)| *u));
            assert!(
                flagged
                    .iter()
                    .filter(|(k, _)| *k >= 99)
                    .all(|(_, u)| *u == want_held_after),
                "upside down: {upside_down}"
            );
            let held = flagged.iter().filter(|(_, u)| *u).count() as u64;
            assert_eq!(s.stats().untrusted, held);
            // a hole in the frames restarts the window, not the check: no second settling
            let after = feed_walk(&mut s, 700..720, 200);
            assert_eq!(s.stats().resets, 1);
            assert!(!after.is_empty() && after.iter().all(|(_, u)| *u == want_held_after));
        }
    }

    /// `walk` (segment frame) fed to a [`FrameStep`] as a live predictor joining at frame
    /// `joined`: earlier frames come as the bus's history, later ones fresh. The right site
    /// is back to front when `backwards`. Returns `untrusted` per published prediction, and
    /// whether every trusted one was [`flags::CONFIRMED`].
    fn joined_at(
        walk: &[[f32; 6]],
        joined: usize,
        backwards: bool,
        mounting: &MountingConfig,
    ) -> (Vec<bool>, FrameStats, bool) {
        let cal = model()
            .with_calibration(vec![crate::align::IDENTITY; 2], None, "test")
            .unwrap();
        let back = crate::align::axis_angle([0.0, 0.0, 1.0], std::f64::consts::PI);
        let clock = ManualClock::new(0);
        let mut s = FrameStep::with_mounting(cal, &GaitConfig::default(), mounting, id()).unwrap();
        let mut published = Vec::new();
        let mut all_confirmed = true;
        for (k, w) in walk.iter().enumerate() {
            let mut f = Frame::zeroed();
            f.index = k as u64;
            f.t_frame_ns = k as u64 * FRAME_PERIOD_NS;
            f.imu[0] = *w;
            f.imu[1] = *w;
            if backwards {
                crate::align::rotate_site(&back, &mut f.imu[1]);
            }
            clock.set(k.max(joined) as u64 * FRAME_PERIOD_NS + 1_000_000);
            let mut p = Prediction::zeroed();
            if s.on_frame(&clock, &f, &mut p).unwrap() {
                let held = p.flags & flags::UNTRUSTED != 0;
                all_confirmed &= held || p.flags & flags::CONFIRMED != 0;
                published.push(held);
            }
        }
        (published, s.stats(), all_confirmed)
    }

    #[test]
    fn a_predictor_started_mid_walk_judges_the_swing_on_the_kept_frames_before_its_first_prediction()
     {
        // a restart or swap in the middle of a walk: the bus hands the new predictor the last
        // FRAME_HISTORY frames (all of them walking), then fresh ones follow
        let history = exo_shared::topics::FRAME_HISTORY;
        let walk = crate::align::testing::walk(300 + history + 200)[300..].to_vec();
        for backwards in [false, true] {
            let (published, stats, confirmed) =
                joined_at(&walk, history, backwards, &Default::default());
            // a joined predictor trusts only what the swing confirmed
            assert!(confirmed);
            // the kept frames only warmed the step (but the last few, young enough to count
            // as fresh); the fresh ones were all published
            assert!(stats.warmup as usize + 5 >= history - N, "{stats:?}");
            assert!(published.len() >= 200, "{}", published.len());
            // right way round: confirmed on the kept strides, trusted from the first
            // prediction; back to front: found on them, not one prediction trusted
            assert!(
                published.iter().all(|u| *u == backwards),
                "backwards {backwards}: {} of {} held",
                published.iter().filter(|u| **u).count(),
                published.len()
            );
        }
    }

    #[test]
    fn a_restarted_predictor_trusted_a_back_to_front_sensor_its_history_had_not_walked_enough_to_judge()
     {
        // the kept frames: 3.3 s of standing, then 0.7 s of walking (too little to judge the
        // swing); the walk goes on in the fresh frames
        let crude = crate::align::testing::walk(1000);
        let walk: Vec<_> = std::iter::repeat_n(crude[0], 130).chain(crude).collect();
        let history = 400;
        let (held, _, _) = joined_at(&walk, history, true, &Default::default());
        assert!(held.len() > 500);
        assert!(
            held.iter().all(|u| *u),
            "{} of {} trusted",
            held.iter().filter(|u| !**u).count(),
            held.len()
        );
        // the bug: without the rule, the restart trusted it until its own strides told
        let off = MountingConfig {
            joined_frames: 0,
            ..Default::default()
        };
        let (held, _, confirmed) = joined_at(&walk, history, true, &off);
        assert!(!confirmed, "trusted by grace, never confirmed");
        assert!(
            held.iter().any(|u| !*u),
            "the rule-off run never trusted it"
        );
        // right way round: held only until the swing confirms it, within the next strides
        let (held, _, _) = joined_at(&walk, history, false, &Default::default());
        let first = held.iter().position(|u| !*u).expect("never confirmed");
        assert!(first < 150, "confirmed after {first} predictions");
        assert!(held[first..].iter().all(|u| !*u));
        // the session's own start (no history) keeps its grace: trusted once settled
        let (held, _, confirmed) = joined_at(&walk, 0, false, &Default::default());
        assert!(held[100..300].iter().all(|u| !*u));
        assert!(
            !confirmed,
            "the standing before the first stride is grace, not proof"
        );
    }

    #[test]
    fn frame_step_predicts_once_the_window_is_full_and_matches_the_prediction_step() {
        let clock = ManualClock::new(0);
        let mut s = FrameStep::new(model(), &GaitConfig::default(), id()).unwrap();
        let got = feed(&mut s, &clock, 100..120);
        assert_eq!(got.len(), 20 - (N - 1));
        // The same frames through the bare prediction step: the same force, phase, events.
        let mut plain = PredictionStep::new(model(), &GaitConfig::default()).unwrap();
        let mut want = Vec::new();
        for k in 100..120 {
            if let Some(p) = plain.step_imu(&frame(k).imu).unwrap() {
                want.push((p.force, p.phase, p.events));
            }
        }
        for (p, w) in got.iter().zip(&want) {
            assert_eq!((p.force, p.phase, p.events), *w, "frame {}", p.frame_index);
        }
        let p = got[0];
        assert_eq!(p.frame_index, 100 + N as u64 - 1);
        assert_eq!(p.t_target_ns, p.t_frame_ns + S as u64 * FRAME_PERIOD_NS);
        assert_eq!(p.predictor_id, 0xabc);
        assert_eq!(p.role, role::ACTIVE);
        assert_eq!(p.flags, flags::SIMULATED | flags::PROBE);
        assert_eq!(p.force_mask, s.model().force_mask());
        assert_eq!(s.stats().predictions, got.len() as u64);
    }

    #[test]
    fn frame_step_restarts_the_window_after_a_hole_in_the_frames() {
        let clock = ManualClock::new(0);
        let mut s = FrameStep::new(model(), &GaitConfig::default(), id()).unwrap();
        assert_eq!(feed(&mut s, &clock, 0..10).len(), 10 - (N - 1));
        // Frames 10..15 lost: the next N - 1 frames only refill the window.
        let after = feed(&mut s, &clock, 15..25);
        assert_eq!(after.len(), 10 - (N - 1));
        assert_eq!(after[0].frame_index, 15 + N as u64 - 1);
        assert_eq!(s.stats().resets, 1);
    }

    #[test]
    fn frames_a_restarted_resampler_rebuilds_are_skipped_and_the_window_stays_warm() {
        let clock = ManualClock::new(0);
        let mut s = FrameStep::new(model(), &GaitConfig::default(), id()).unwrap();
        assert_eq!(feed(&mut s, &clock, 0..10).len(), 10 - (N - 1));
        // The resampler crashed after frame 9; its restart rebuilds 5..14 from the raw history.
        let after = feed(&mut s, &clock, 5..15);
        assert_eq!(
            after.iter().map(|p| p.frame_index).collect::<Vec<_>>(),
            (10..15).collect::<Vec<_>>()
        );
        assert_eq!(s.stats().repeated, 5);
        assert_eq!(s.stats().resets, 0);
    }

    #[test]
    fn frame_step_does_not_publish_history_frames() {
        let clock = ManualClock::new(0);
        let mut s = FrameStep::new(model(), &GaitConfig::default(), id()).unwrap();
        // Ten frames of history arrive at once, long after their time.
        clock.set(100 * FRAME_PERIOD_NS);
        let mut p = Prediction::zeroed();
        for k in 0..10 {
            assert!(!s.on_frame(&clock, &frame(k), &mut p).unwrap());
        }
        assert_eq!(s.stats().warmup, 10 - (N as u64 - 1));
        // The first live frame is predicted at once (the window is full).
        let f = frame(10);
        clock.set(f.t_frame_ns + 500_000);
        assert!(s.on_frame(&clock, &f, &mut p).unwrap());
        assert_eq!(p.frame_index, 10);
        assert_eq!(p.t_in_ns, f.t_frame_ns + 500_000);
    }

    #[test]
    fn frame_step_takes_the_announced_role_at_the_announced_frame() {
        let clock = ManualClock::new(0);
        let mut s = FrameStep::new(model(), &GaitConfig::default(), id()).unwrap();
        s.on_control(&handover(1, 5, 20, 99));
        let got = feed(&mut s, &clock, 10..30);
        for p in got {
            let want = if p.frame_index >= 20 {
                role::SHADOW
            } else {
                role::ACTIVE
            };
            assert_eq!(p.role, want, "frame {}", p.frame_index);
        }
    }

    #[test]
    fn frame_step_refuses_a_non_finite_frame_naming_it() {
        let clock = ManualClock::new(0);
        let mut s = FrameStep::new(model(), &GaitConfig::default(), id()).unwrap();
        let mut f = frame(3);
        f.imu[1][2] = f32::NAN;
        let e = s
            .on_frame(&clock, &f, &mut Prediction::zeroed())
            .unwrap_err();
        assert_eq!(e.index, 3);
        assert!(e.to_string().starts_with("frame 3: "), "{e}");
    }

    #[test]
    fn a_model_without_a_toe_output_does_not_fit() {
        let m = model();
        assert!(check_fit(&m, "m", 2, 0).is_ok());
        let e = check_fit(&m, "m", 1, 0).unwrap_err();
        assert!(e.to_string().contains("2 IMU sites"), "{e}");
        let e = check_fit(&m, "m", 2, S as u32 + 1).unwrap_err();
        assert!(e.to_string().contains("horizon is s = 3"), "{e}");
    }
}
