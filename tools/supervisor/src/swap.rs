//! Live predictor swap: the supervisor's side of the bus and the comparison of a shadow
//! predictor with the active one.
//!
//! A swap goes `starting` → `shadow` → `handover` → `done`:
//!
//! 1. **starting** – a second process of the predictor service starts with the new model and
//!    `--role shadow`; it fills its window from the frames the bus keeps. A model that does not
//!    fit (IMU sites, toe cells, a horizon shorter than `--min-horizon`) makes it exit before it
//!    is ready: the swap is *refused* with the predictor's own message and the running predictor
//!    stays.
//! 2. **shadow** – both publish a prediction per frame; [`Agreement`] compares the predictions
//!    both made for the same future frame (frame + horizon: models with different horizons are
//!    compared at the same instant): force MAE over the cells both predict, phase agreement,
//!    swing onsets within 3 frames, until `shadow_frames` were compared. A candidate that disagrees beyond
//!    `gate_mae_n` is refused unless forced.
//! 3. **handover** – the supervisor publishes the control state "from frame F the predictor with
//!    pid P is active", F = the last frame seen + `handover_margin_frames`. At F the candidate
//!    marks its predictions active and every other predictor marks its own shadow, so each frame
//!    has exactly one active prediction (`exo-predict`'s `Handover`).
//! 4. **done** – once the candidate's active predictions past F are seen, the old process is
//!    stopped and the candidate takes its place in the service (a later crash restarts it with
//!    the new model).
//!
//! A candidate that dies during the handover makes the supervisor hand back to the old
//! predictor at once (the next frame + margin); no frame is then left without an active
//! prediction for longer than the margin.

use std::collections::VecDeque;
use std::path::PathBuf;

use exo_shared::bus::{Bus, BusError, Pub, Sub};
use exo_shared::payload::{
    ActuatorEvent, Control, FEET, Frame, MAX_CELLS, Prediction, event, flags, role,
};
use exo_shared::{clock, topics};

use crate::control::{Agreement, SwapReport};

/// Frames within which two swing onsets count as the same.
pub const ONSET_MATCH_FRAMES: u64 = 3;
/// Predictions kept per side for matching frames.
const KEEP: usize = 64;

/// The model a predictor runs: a file, or the bundled one (`None`).
pub type ModelChoice = Option<PathBuf>;

/// How a model is named in reports.
pub fn model_name(m: &ModelChoice) -> String {
    match m {
        Some(p) => p.display().to_string(),
        None => "bundled".into(),
    }
}

/// The model an argument list selects (`--model X` / `--model=X`, the last one wins).
pub fn model_of(args: &[String]) -> ModelChoice {
    let mut model = None;
    let mut it = args.iter();
    while let Some(a) = it.next() {
        if a == "--model" {
            model = it.next().map(PathBuf::from);
        } else if let Some(v) = a.strip_prefix("--model=") {
            model = Some(PathBuf::from(v));
        }
    }
    model
}

/// `args` with `--model` and `--role` removed, then the given model and role appended.
pub fn args_with(args: &[String], model: &ModelChoice, role: Option<&str>) -> Vec<String> {
    let mut out = Vec::with_capacity(args.len() + 4);
    let mut it = args.iter();
    while let Some(a) = it.next() {
        if a == "--model" || a == "--role" {
            it.next();
        } else if !(a.starts_with("--model=") || a.starts_with("--role=")) {
            out.push(a.clone());
        }
    }
    if let Some(m) = model {
        out.push("--model".into());
        out.push(m.display().to_string());
    }
    if let Some(r) = role {
        out.push("--role".into());
        out.push(r.into());
    }
    out
}

/// Running comparison of a shadow predictor with the active one.
#[derive(Debug, Default)]
pub struct AgreementMeter {
    active: VecDeque<Prediction>,
    candidate: VecDeque<Prediction>,
    frames: u64,
    abs_sum: f64,
    cells: u64,
    max_frame: f64,
    phase_same: u64,
    phase_total: u64,
    onsets_active: Vec<Vec<u64>>,
    onsets_candidate: Vec<Vec<u64>>,
    /// Whether the active predictor's latest prediction was trusted by a mounting check the
    /// swing had confirmed ([`flags::CONFIRMED`]), and whether the candidate's latest was held
    /// ([`flags::UNTRUSTED`]).
    active_confirmed: Option<bool>,
    candidate_untrusted: Option<bool>,
}

impl AgreementMeter {
    pub fn new() -> Self {
        Self {
            onsets_active: vec![Vec::new(); FEET],
            onsets_candidate: vec![Vec::new(); FEET],
            ..Self::default()
        }
    }

    /// Frames compared so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// The candidate's latest prediction is held by its mounting check while the active one's
    /// is trusted on proof (the swing confirmed its IMUs): handing over now would stop
    /// assists the old model rightly gives (a candidate that joined mid-walk confirms each IMU
    /// on the swing first). An active predictor trusted only by the start-of-session grace is
    /// not waited for: the swap may be what corrects a sensor it has not judged yet.
    pub fn candidate_held(&self) -> bool {
        self.candidate_untrusted == Some(true) && self.active_confirmed == Some(true)
    }

    /// A prediction of the active predictor.
    pub fn active(&mut self, p: &Prediction) {
        self.active_confirmed =
            Some(p.flags & flags::CONFIRMED != 0 && p.flags & flags::UNTRUSTED == 0);
        Self::onsets(&mut self.onsets_active, p);
        if let Some(i) = self.candidate.iter().position(|c| target(c) == target(p)) {
            let c = self.candidate.remove(i).expect("index in range");
            self.compare(p, &c);
        } else {
            push(&mut self.active, *p);
        }
    }

    /// A prediction of the candidate.
    pub fn candidate(&mut self, c: &Prediction) {
        self.candidate_untrusted = Some(c.flags & flags::UNTRUSTED != 0);
        Self::onsets(&mut self.onsets_candidate, c);
        if let Some(i) = self.active.iter().position(|a| target(a) == target(c)) {
            let a = self.active.remove(i).expect("index in range");
            self.compare(&a, c);
        } else {
            push(&mut self.candidate, *c);
        }
    }

    fn onsets(list: &mut [Vec<u64>], p: &Prediction) {
        for (foot, l) in list.iter_mut().enumerate() {
            if p.events & event::swing_onset(foot) != 0 && l.len() < 100_000 {
                l.push(target(p));
            }
        }
    }

    fn compare(&mut self, a: &Prediction, c: &Prediction) {
        let mask = a.force_mask & c.force_mask;
        let (mut sum, mut n) = (0f64, 0u64);
        for foot in 0..FEET {
            for cell in 0..MAX_CELLS {
                if mask & (1 << (foot * MAX_CELLS + cell)) != 0 {
                    sum += f64::from((a.force[foot][cell] - c.force[foot][cell]).abs());
                    n += 1;
                }
            }
            self.phase_total += 1;
            if a.phase[foot] == c.phase[foot] {
                self.phase_same += 1;
            }
        }
        self.frames += 1;
        if n > 0 {
            self.abs_sum += sum;
            self.cells += n;
            self.max_frame = self.max_frame.max(sum / n as f64);
        }
    }

    /// The figures so far, with the gate they are held against.
    pub fn report(&self, gate_mae_n: f64) -> Agreement {
        let (mut matched, mut total, mut diff_sum) = (0u64, 0u64, 0f64);
        for foot in 0..FEET {
            for &k in &self.onsets_active[foot] {
                total += 1;
                if let Some(best) = self.onsets_candidate[foot]
                    .iter()
                    .map(|&c| c.abs_diff(k))
                    .min()
                    .filter(|&d| d <= ONSET_MATCH_FRAMES)
                {
                    matched += 1;
                    diff_sum += best as f64 * 10.0;
                }
            }
        }
        Agreement {
            frames: self.frames,
            mae_n: (self.cells > 0).then(|| self.abs_sum / self.cells as f64),
            max_n: (self.cells > 0).then_some(self.max_frame),
            phase_agreement: (self.phase_total > 0)
                .then(|| self.phase_same as f64 / self.phase_total as f64),
            onsets_matched: matched,
            onsets_active: total,
            onset_diff_ms: (matched > 0).then(|| diff_sum / matched as f64),
            gate_mae_n,
        }
    }
}

/// The frame a prediction is for: its frame + its horizon. Predictors with different
/// horizons are compared on the same future instant, not on the same input frame.
fn target(p: &Prediction) -> u64 {
    p.frame_index + u64::from(p.horizon)
}

fn push(q: &mut VecDeque<Prediction>, p: Prediction) {
    if q.len() == KEEP {
        q.pop_front();
    }
    q.push_back(p);
}

/// The supervisor's node on the bus: it publishes the control state and watches frames,
/// predictions and the actuator's events (as an observer: it never slows them).
pub struct ControlPlane {
    control: Pub<Control>,
    frames: Sub<Frame>,
    predictions: Sub<Prediction>,
    events: Sub<ActuatorEvent>,
    state: Control,
    last_frame: Option<u64>,
    // Declared last: the ports above drop before their node.
    _bus: Bus,
}

impl ControlPlane {
    /// Joins bus `prefix` and publishes the first control state, with the e-stop `estop` (the
    /// latch restored from disk): before any service starts.
    pub fn open(prefix: &str, estop: bool) -> Result<Self, BusError> {
        let bus = Bus::open_with_prefix("supervisor", prefix)?;
        let control = bus.publisher(&topics::CONTROL)?;
        let frames = bus.observer(&topics::FRAMES, 16)?;
        let predictions = bus.observer(&topics::PREDICTIONS, 128)?;
        let events = bus.observer(&topics::ACTUATOR_EVENTS, 256)?;
        let state = Control {
            seq: 0,
            t_ns: clock::now_ns(),
            from_frame: 0,
            active_pid: 0,
            estop: u32::from(estop),
        };
        let mut plane = Self {
            control,
            frames,
            predictions,
            events,
            state,
            last_frame: None,
            _bus: bus,
        };
        plane.publish(false)?;
        Ok(plane)
    }

    /// Publishes the current state, stamped now. The handover fields go out only while a swap
    /// needs them (`keep_handover`): an old announcement re-sent with a fresh stamp would make a
    /// predictor started since then take itself for a shadow.
    fn publish(&mut self, keep_handover: bool) -> Result<(), BusError> {
        self.state.seq += 1;
        self.state.t_ns = clock::now_ns();
        if !keep_handover {
            self.state.from_frame = 0;
            self.state.active_pid = 0;
        }
        self.control.send(self.state)
    }

    /// The control state last published.
    pub fn state(&self) -> &Control {
        &self.state
    }

    /// The last frame index seen.
    pub fn last_frame(&self) -> Option<u64> {
        self.last_frame
    }

    /// Latches or clears the e-stop.
    pub fn set_estop(&mut self, on: bool, keep_handover: bool) -> Result<(), BusError> {
        self.state.estop = u32::from(on);
        self.publish(keep_handover)
    }

    /// Publishes the same state again with a fresh stamp: after a service was (re)started, so
    /// that it gets a control state newer than its own start (a restarted actuator stays in its
    /// safe state until it has one).
    pub fn republish(&mut self, keep_handover: bool) -> Result<(), BusError> {
        self.publish(keep_handover)
    }

    /// Announces "from `from_frame`, predictor `pid` is active".
    pub fn announce_handover(&mut self, from_frame: u64, pid: u32) -> Result<(), BusError> {
        self.state.from_frame = from_frame;
        self.state.active_pid = pid;
        self.publish(true)
    }

    /// A swap ended: later messages carry no handover (one already published stays in effect
    /// for the predictors that read it).
    pub fn forget_handover(&mut self) {
        self.state.from_frame = 0;
        self.state.active_pid = 0;
    }

    /// Hands the kept control state to processes that joined since, reads the frames, passes
    /// every prediction to `f` and every actuator event but `ACTED` to `e`.
    pub fn pump(
        &mut self,
        mut f: impl FnMut(&Prediction),
        mut e: impl FnMut(&ActuatorEvent),
    ) -> Result<(), BusError> {
        self.control.update_connections()?;
        let mut last = self.last_frame;
        self.frames.drain(|fr| {
            last = Some(last.map_or(fr.index, |l: u64| l.max(fr.index)));
        })?;
        self.last_frame = last;
        self.predictions.drain(|p| f(p))?;
        self.events.drain(|ev| {
            if ev.kind != exo_shared::payload::actuator_event::ACTED {
                e(ev)
            }
        })?;
        Ok(())
    }
}

/// Where a swap is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SwapPhase {
    Starting,
    Shadow,
    Handover { from_frame: u64 },
}

impl SwapPhase {
    pub fn name(self) -> &'static str {
        match self {
            Self::Starting => "starting",
            Self::Shadow => "shadow",
            Self::Handover { .. } => "handover",
        }
    }
}

/// Whether prediction `p` came from process `pid` (exo-predict puts its pid in the top half of
/// its predictor id).
pub fn from_pid(p: &Prediction, pid: u32) -> bool {
    (p.predictor_id >> 32) as u32 == pid
}

/// The report of a finished swap.
pub fn finished(
    phase: &str,
    model: &ModelChoice,
    pid: Option<u32>,
    from_frame: Option<u64>,
    agreement: Agreement,
    message: String,
    rollback: bool,
) -> SwapReport {
    SwapReport {
        phase: phase.into(),
        model: model_name(model),
        candidate_pid: pid,
        from_frame,
        agreement,
        message,
        rollback,
    }
}

/// Whether the old predictor has published its last active frame (`from_frame - 1`) or later:
/// any prediction at or after it from another process than the candidate `pid`. Until then the
/// old process must not be stopped, or a frame it had not passed on yet is lost.
pub fn old_caught_up(p: &Prediction, pid: u32, from_frame: u64) -> bool {
    !from_pid(p, pid) && p.frame_index + 1 >= from_frame
}

/// Whether the candidate's predictions have taken over: role active at or after `from_frame`.
pub fn took_over(p: &Prediction, pid: u32, from_frame: u64) -> bool {
    from_pid(p, pid) && p.role == role::ACTIVE && p.frame_index >= from_frame
}

#[cfg(test)]
mod tests {
    use super::*;
    use bytemuck::Zeroable;

    fn pred(frame: u64, toe: f32, events: u32) -> Prediction {
        let mut p = Prediction::zeroed();
        p.frame_index = frame;
        p.force_mask = 0b0111_0111;
        p.force[0][2] = toe;
        p.force[1][2] = toe;
        p.events = events;
        p
    }

    #[test]
    fn the_old_predictor_is_not_stopped_before_its_last_active_frame() {
        // Regression (chaos run, seed 3): the old process was stopped as soon as the
        // candidate's first active frame was seen; when the old one lagged, the frame before
        // the handover was never published.
        let (old, new, from) = (100u32, 200u32, 50u64);
        let mut p = pred(from - 2, 0.0, 0);
        p.predictor_id = u64::from(old) << 32;
        p.role = role::ACTIVE;
        assert!(!old_caught_up(&p, new, from));
        p.frame_index = from - 1;
        assert!(old_caught_up(&p, new, from));
        p.frame_index = from + 3;
        p.role = role::SHADOW;
        assert!(old_caught_up(&p, new, from));
        // The candidate's own predictions never count as the old one's.
        p.predictor_id = u64::from(new) << 32;
        assert!(!old_caught_up(&p, new, from));
        p.role = role::ACTIVE;
        assert!(took_over(&p, new, from));
    }

    #[test]
    fn args_swap_the_model_and_role_and_keep_the_rest() {
        let args: Vec<String> = [
            "--imus",
            "2",
            "--model",
            "a.st",
            "--role=active",
            "--gait",
            "g",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        assert_eq!(model_of(&args), Some(PathBuf::from("a.st")));
        let c = args_with(&args, &Some("/m/b.st".into()), Some("shadow"));
        assert_eq!(
            c,
            [
                "--imus", "2", "--gait", "g", "--model", "/m/b.st", "--role", "shadow"
            ]
        );
        assert_eq!(model_of(&c), Some(PathBuf::from("/m/b.st")));
        let bundled = args_with(&c, &None, None);
        assert_eq!(bundled, ["--imus", "2", "--gait", "g"]);
        assert_eq!(model_of(&bundled), None);
    }

    #[test]
    fn agreement_matches_frames_in_either_order_and_measures_the_difference() {
        let mut m = AgreementMeter::new();
        for k in 0..10 {
            // Active first on even frames, candidate first on odd ones.
            let (a, c) = (pred(k, 100.0, 0), pred(k, 104.0, 0));
            if k % 2 == 0 {
                m.active(&a);
                m.candidate(&c);
            } else {
                m.candidate(&c);
                m.active(&a);
            }
        }
        let r = m.report(50.0);
        assert_eq!(r.frames, 10);
        // 2 of 6 cells differ by 4 N on each frame.
        assert!((r.mae_n.unwrap() - 8.0 / 6.0).abs() < 1e-9, "{r:?}");
        assert_eq!(r.phase_agreement, Some(1.0));
    }

    #[test]
    fn predictors_with_different_horizons_are_compared_on_the_same_target_frame() {
        let mut m = AgreementMeter::new();
        for k in 0..20 {
            let mut a = pred(k, 10.0 * k as f32, 0);
            a.horizon = 20;
            m.active(&a);
            // The candidate sees 5 frames less far ahead: its frame k+5 is for the same instant.
            let mut c = pred(k + 5, 10.0 * k as f32, 0);
            c.horizon = 15;
            m.candidate(&c);
        }
        let r = m.report(50.0);
        assert_eq!(r.frames, 20);
        assert_eq!(r.mae_n, Some(0.0));
    }

    #[test]
    fn the_handover_waits_for_a_candidate_whose_mounting_check_holds_while_the_active_assists() {
        let mut m = AgreementMeter::new();
        assert!(!m.candidate_held(), "nothing seen yet");
        let mut held = pred(10, 100.0, 0);
        held.flags |= flags::UNTRUSTED;
        let mut proven = pred(10, 100.0, 0);
        proven.flags |= flags::CONFIRMED;
        m.active(&proven);
        m.candidate(&held);
        assert!(m.candidate_held());
        // the active one is held too (a mis-strapped sensor the swap is to fix), or trusted
        // only by the grace of a session's start (the swap may be what corrects a sensor it
        // has not judged yet): no wait
        m.active(&held);
        assert!(!m.candidate_held());
        m.active(&pred(10, 100.0, 0));
        assert!(!m.candidate_held());
        // the candidate trusts the IMUs: no wait
        m.active(&proven);
        m.candidate(&pred(11, 100.0, 0));
        assert!(!m.candidate_held());
    }

    #[test]
    fn onsets_within_three_frames_match() {
        let mut m = AgreementMeter::new();
        m.active(&pred(100, 0.0, event::swing_onset(0)));
        m.candidate(&pred(102, 0.0, event::swing_onset(0)));
        m.active(&pred(200, 0.0, event::swing_onset(1)));
        m.candidate(&pred(210, 0.0, event::swing_onset(1)));
        let r = m.report(50.0);
        assert_eq!((r.onsets_matched, r.onsets_active), (1, 2));
        assert_eq!(r.onset_diff_ms, Some(20.0));
    }
}
