//! What the chaos run saw on the bus and on the board, and the figures it reports.
//!
//! Fed by read-only observers (frames, predictions, commands, actuator events), by the board
//! emulator's motor log (the motor starts as the board made them: what the wearer gets) and by
//! the chaos loop (kills, e-stops). Every figure is computed from what the actuator says it did
//! (its `ACTED` event per frame, its commands) and what the board did, checked against the
//! frames the resampler published.
//!
//! **Staleness** is judged on the board's motor log, not with the actuator's own arithmetic:
//! each motor start (torque 0 → on, per side) is attributed to the latest command the actuator
//! wrote for that side before it (within [`ATTRIBUTION_WINDOW_NS`]); the assist is **stale** when
//!
//! ```text
//! t_motor_start − t_frame  >  horizon × FRAME_PERIOD + allowance
//! ```
//!
//! with `t_frame` the measurement (grid) time of the frame the acted-on prediction came from,
//! `horizon` that prediction's horizon in frames (the future it covers) and `allowance` the
//! lateness the actuator is allowed to send with (its `late_tolerance_ms`, 40 ms) plus one frame
//! period for the serial link and the board's loop (`--stale-allowance-ms`, default 50). A motor
//! start with no command, from a held-value frame, from a frame nobody published or from a
//! prediction that was not the acted-on one is stale too.

use std::collections::{BTreeMap, HashMap};

use exo_predict::gait::{GaitConfig, GaitTracker};
use exo_shared::payload::{
    ActuatorEvent, AssistCommand, FEET, FRAME_PERIOD_NS, Frame, MAX_CELLS, Prediction,
    actuator_event, event, flags, role,
};
use serde::Serialize;

/// `ACTED` status bits (see `exo_actuate::scheduler::acted`).
const ACTED_FRESH: u32 = 1 << 0;
const ACTED_ASSISTING: u32 = 1 << 1;

/// Frames either side of a handover frame that belong to the swap.
pub const SWAP_WINDOW_FRAMES: u64 = 100;

/// A motor start belongs to the latest command of its side written at most this long before it
/// (the board starts the motor `t_dr` ≈ 80 ms after the command arrived).
pub const ATTRIBUTION_WINDOW_NS: u64 = 500_000_000;

/// A measured swing onset counts as assisted when a motor of its side started within this of it.
pub const ONSET_MATCH_NS: u64 = 200_000_000;

#[derive(Debug, Default, Clone, Copy)]
struct FrameRec {
    t_frame_ns: u64,
    /// The first publication was of held IMU values (a restarted resampler publishes again the
    /// frames its raw history covers; the predictor skips those it had, so the first is the
    /// one predicted from).
    gap: bool,
    /// Times the frame was published.
    published: u32,
    /// A later publication differed from the first in `gap`.
    gap_changed: bool,
    /// ACTED events for this frame.
    acted: u32,
    /// An ACTED event for this frame was fresh and assisting.
    acted_ok: bool,
    /// Predictor of the (first) acted-on prediction.
    acted_by: u64,
    /// Predictions with the active role.
    active_predictions: u32,
    /// An active prediction of this frame predicted a swing onset (an assist would be due).
    onset_predicted: bool,
    /// Measured force (replayed insoles) and its validity bits.
    force: [[f32; MAX_CELLS]; FEET],
    force_valid: u32,
}

/// A disruption of the chaos loop: a kill -9 of a stage or of the supervisor, or an e-stop.
#[derive(Debug, Clone, Serialize)]
pub struct Kill {
    /// The service killed, `supervisor`, or `estop` for an operator's e-stop.
    pub service: String,
    pub pid: u32,
    pub t_ns: u64,
    /// Frames measured from this time on count for the recovery (the kill; for a supervisor
    /// kill or an e-stop, the operator's clear). `None` while still latched.
    pub armed_ns: Option<u64>,
    /// First time after `armed_ns` that the actuator acted, fresh and assisting, on a frame
    /// measured after `armed_ns`.
    pub recovered_ns: Option<u64>,
    /// That frame.
    pub recovered_frame: Option<u64>,
    /// The supervisor started the service again and it became ready.
    pub back: bool,
}

impl Kill {
    fn is_kill(&self) -> bool {
        self.service != "estop"
    }
}

/// A time span with the e-stop latched (no motor may start in it).
#[derive(Debug, Clone, Serialize)]
pub struct Latch {
    /// From: the e-stop confirmed ("motors zeroed"), or the restarted supervisor's spawn.
    pub from_ns: u64,
    /// To: the clear request sent (`None`: still latched).
    pub to_ns: Option<u64>,
    pub why: String,
}

impl Latch {
    fn contains(&self, t: u64) -> bool {
        t >= self.from_ns && self.to_ns.is_none_or(|e| t <= e)
    }
}

/// An assist that should not have been sent.
#[derive(Debug, Clone, Serialize)]
pub struct BadAssist {
    pub frame_index: u64,
    pub predictor_id: String,
    pub reason: String,
}

/// A run of lost frames.
#[derive(Debug, Clone, Serialize)]
pub struct LostRange {
    pub first: u64,
    pub last: u64,
    /// Seconds after the first acted-on frame.
    pub at_s: f64,
    /// What happened last before it: "kill <service> <ms> ms before", "handover … frames before".
    pub after: String,
}

/// Recovery of one stage (or of the supervisor, or after an e-stop), over its kills.
#[derive(Debug, Clone, Default, Serialize)]
pub struct StageRecovery {
    pub kills: u64,
    pub recovered: u64,
    /// Per kill: frames (100 Hz grid slots) from the last frame acted on before the kill to the
    /// recovery without a fresh, assisting acted-on prediction (latched e-stop time excluded).
    pub frames_without_acted: Vec<u64>,
    pub frames_p50: Option<u64>,
    pub frames_max: Option<u64>,
    /// Kill → recovery, ms (for a supervisor kill or an e-stop: clear → recovery).
    pub recovery_ms_p50: Option<f64>,
    pub recovery_ms_max: Option<f64>,
    /// Measured swing onsets (replayed insoles) during the outages, latched time excluded.
    pub onsets_in_outages: u64,
    /// Of those, with no motor start of their side within ±ONSET_MATCH_NS.
    pub assists_missed: u64,
}

/// Adds lost frame `k` to `ranges`: to the last run if it continues it, else as a new run (at
/// most 20; `after` says what came before it).
fn push_range(ranges: &mut Vec<LostRange>, k: u64, at_s: f64, after: impl FnOnce() -> String) {
    let n = ranges.len();
    match ranges.last_mut() {
        Some(l) if l.last + 1 == k => l.last = k,
        _ if n < 20 => ranges.push(LostRange {
            first: k,
            last: k,
            at_s,
            after: after(),
        }),
        _ => {}
    }
}

/// The median and the largest of `v` (sorted here).
fn p50_max<T: Copy + PartialOrd>(v: &mut [T]) -> (Option<T>, Option<T>) {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
    (v.get(v.len() / 2).copied(), v.last().copied())
}

/// The whole record.
#[derive(Debug, Default)]
pub struct Ledger {
    frames: BTreeMap<u64, FrameRec>,
    commands: Vec<AssistCommand>,
    /// Horizon (frames) of the active predictions, by (frame, predictor).
    horizons: HashMap<(u64, u64), u32>,
    max_horizon: u32,
    /// Motor starts from the board's motor log: (host time, side).
    motor_starts: Vec<(u64, usize)>,
    pub kills: Vec<Kill>,
    pub latches: Vec<Latch>,
    /// Handover frames of completed swaps.
    pub handovers: Vec<u64>,
    first_acted: Option<u64>,
    acted_events: u64,
}

/// The figures of a run (JSON in `--json`).
#[derive(Debug, Clone, Serialize)]
pub struct Figures {
    pub frames: u64,
    /// Frames the actuator acted on (at least once).
    pub frames_acted: u64,
    /// Frames with no acted-on prediction within ±SWAP_WINDOW_FRAMES of a handover.
    pub frames_lost_in_swaps: u64,
    /// Frames with no acted-on prediction while a killed stage was down or the e-stop was
    /// latched (expected: the actuator is then in its safe state).
    pub frames_lost_in_outages: u64,
    /// Frames with no acted-on prediction otherwise (start of the run excluded).
    pub frames_lost_other: u64,
    /// Where they were (first and last frame index of each run of lost frames, at most 20),
    /// with the time since the start of the run.
    pub lost_other_ranges: Vec<LostRange>,
    /// The first runs of frames lost across swaps, with where they were relative to the
    /// handover and whether an active prediction of them was published at all.
    pub lost_swap_ranges: Vec<LostRange>,
    /// Frames published more than once (a restarted resampler rebuilds them from the raw
    /// history), and of those, how many differed from the first publication in held values.
    pub frames_republished: u64,
    pub frames_republished_gap_changed: u64,
    /// Frames the actuator acted on more than once.
    pub duplicate_acted_frames: u64,
    /// Frames that had more than one active prediction (the actuator took the first).
    pub frames_with_two_active: u64,
    /// Assists the wearer got: motor starts in the board's motor log.
    pub assists: u64,
    /// Commands the actuator published as written to the board.
    pub commands: u64,
    /// Assists from stale data, judged on the board's motor start (see the module doc).
    pub stale_assists: Vec<BadAssist>,
    /// The allowance of the staleness rule, ms.
    pub stale_allowance_ms: f64,
    /// Of the fresh motor starts, the latest relative to the end of what its prediction covered
    /// (frame time + horizon), ms; negative when every start came before that end. How close
    /// the run came to a stale assist: stale beyond `stale_allowance_ms`.
    pub latest_start_past_horizon_ms: Option<f64>,
    /// Assists whose prediction's horizon was not seen (judged with the largest seen).
    pub assists_horizon_unseen: u64,
    /// Motor starts while the e-stop was latched.
    pub assists_during_latched_estop: u64,
    /// Commands written to the board while the e-stop was latched.
    pub commands_during_latched_estop: u64,
    /// Active predictions with a swing onset of frames measured while latched: the assists the
    /// latch held back (evidence that the check was not vacuous).
    pub predicted_onsets_while_latched: u64,
    pub latched_estop_windows: u64,
    /// Kills of stages and of the supervisor (e-stops not counted).
    pub kills: u64,
    pub kills_back: u64,
    pub estops: u64,
    pub recovery_ms_p50: Option<f64>,
    pub recovery_ms_max: Option<f64>,
    /// Kills (and e-stops) not followed by a recovery before the end.
    pub unrecovered: u64,
    pub recovery_ms_by_service: BTreeMap<String, Vec<f64>>,
    /// Per stage (and `supervisor`, `estop`): frames without an acted-on prediction per kill,
    /// assists missed against the measured swing onsets during its outages.
    pub recovery_by_stage: BTreeMap<String, StageRecovery>,
    /// Swing onsets measured on the replayed insoles (after the first acted-on frame).
    pub measured_onsets: u64,
    /// Of those outside outages and latched e-stops: how many had a motor start of their side
    /// within ±ONSET_MATCH_NS (the baseline the missed assists compare with).
    pub onsets_outside_outages: u64,
    pub onsets_outside_outages_assisted: u64,
    /// Measured onsets during outages with no assist (all stages).
    pub assists_missed_in_outages: u64,
}

impl Ledger {
    /// Frames recorded (each index once).
    #[cfg(test)]
    pub fn frames_seen(&self) -> usize {
        self.frames.len()
    }

    pub fn frame(&mut self, f: &Frame) {
        let r = self.frames.entry(f.index).or_default();
        let gap = f.flags & flags::GAP != 0;
        r.published += 1;
        if r.published > 1 {
            r.gap_changed |= gap != r.gap;
            return;
        }
        r.t_frame_ns = f.t_frame_ns;
        r.gap = gap;
        r.force = f.force;
        r.force_valid = f.force_valid;
    }

    pub fn prediction(&mut self, p: &Prediction) {
        // A hot standby's prediction may be acted on (when the active one is missing), so its
        // horizon is kept for judging the assist too; only active ones count as "two active
        // predictions of a frame".
        if p.role == role::ACTIVE || p.role == role::STANDBY {
            let r = self.frames.entry(p.frame_index).or_default();
            if p.role == role::ACTIVE {
                r.active_predictions += 1;
                r.onset_predicted |=
                    p.events & (event::swing_onset(0) | event::swing_onset(1)) != 0;
            }
            self.horizons
                .insert((p.frame_index, p.predictor_id), p.horizon);
            self.max_horizon = self.max_horizon.max(p.horizon);
        }
    }

    pub fn command(&mut self, c: &AssistCommand) {
        self.commands.push(*c);
    }

    /// The board's motor log so far: `(host time, side, torque)` per change, oldest first
    /// (replaces what an earlier call gave).
    pub fn motor_log(&mut self, log: impl IntoIterator<Item = (u64, usize, u16)>) {
        let mut on = [false; FEET];
        self.motor_starts.clear();
        for (t, side, torque) in log {
            let Some(o) = on.get_mut(side) else { continue };
            if torque > 0 && !*o {
                self.motor_starts.push((t, side));
            }
            *o = torque > 0;
        }
    }

    pub fn event(&mut self, e: &ActuatorEvent) {
        if e.kind != actuator_event::ACTED {
            return;
        }
        self.acted_events += 1;
        self.first_acted.get_or_insert(e.frame_index);
        let r = self.frames.entry(e.frame_index).or_default();
        r.acted += 1;
        if r.acted == 1 {
            r.acted_by = e.predictor_id;
        }
        let t_frame = if r.t_frame_ns != 0 {
            r.t_frame_ns
        } else {
            e.frame_index * FRAME_PERIOD_NS
        };
        if e.status & (ACTED_FRESH | ACTED_ASSISTING) == ACTED_FRESH | ACTED_ASSISTING {
            r.acted_ok = true;
            for k in self.kills.iter_mut().filter(|k| k.recovered_ns.is_none()) {
                if k.armed_ns.is_some_and(|a| t_frame >= a) {
                    k.recovered_ns = Some(e.t_host_ns);
                    k.recovered_frame = Some(e.frame_index);
                }
            }
        }
    }

    /// A kill -9 of `service` (pid `pid`) at `t_ns`; recovery counts from the kill on.
    pub fn kill(&mut self, service: &str, pid: u32, t_ns: u64) {
        self.kills.push(Kill {
            service: service.into(),
            pid,
            t_ns,
            armed_ns: Some(t_ns),
            recovered_ns: None,
            recovered_frame: None,
            back: false,
        });
    }

    /// A disruption that ends latched (`supervisor` kill, `estop`): no recovery until
    /// [`Ledger::arm`].
    pub fn latched_disruption(&mut self, what: &str, pid: u32, t_ns: u64) {
        self.kill(what, pid, t_ns);
        if let Some(k) = self.kills.last_mut() {
            k.armed_ns = None;
        }
    }

    /// The operator cleared the e-stop at `t_ns`: the last latched disruption recovers on
    /// frames measured from then on.
    pub fn arm(&mut self, t_ns: u64) {
        if let Some(k) = self.kills.iter_mut().rev().find(|k| k.armed_ns.is_none()) {
            k.armed_ns = Some(t_ns);
        }
    }

    /// The e-stop is latched from `t_ns` (confirmed, or a supervisor started latched).
    pub fn latch_open(&mut self, t_ns: u64, why: &str) {
        self.latches.push(Latch {
            from_ns: t_ns,
            to_ns: None,
            why: why.into(),
        });
    }

    /// The clear request was sent at `t_ns`.
    pub fn latch_close(&mut self, t_ns: u64) {
        if let Some(l) = self.latches.last_mut().filter(|l| l.to_ns.is_none()) {
            l.to_ns = Some(t_ns);
        }
    }

    fn latched(&self, t: u64) -> bool {
        self.latches.iter().any(|l| l.contains(t))
    }

    /// The supervisor reports `service` ready again.
    pub fn back(&mut self, service: &str) {
        for k in self
            .kills
            .iter_mut()
            .filter(|k| k.service == service && !k.back)
        {
            k.back = true;
        }
    }

    pub fn handover(&mut self, from_frame: u64) {
        self.handovers.push(from_frame);
    }

    fn before(&self, k: u64, t: u64) -> String {
        let kill = self.kills.iter().rev().find(|kl| kl.t_ns <= t);
        let hand = self.handovers.iter().rev().find(|&&h| h <= k);
        let mut parts = Vec::new();
        if let Some(kl) = kill {
            parts.push(format!(
                "{} {} {:.0} ms before (recovered {})",
                if kl.is_kill() { "kill" } else { "e-stop" },
                kl.service,
                (t - kl.t_ns) as f64 / 1e6,
                kl.recovered_ns.map_or("never".into(), |r| format!(
                    "{:.0} ms after it",
                    (r - kl.t_ns) as f64 / 1e6
                ))
            ));
        }
        if let Some(h) = hand {
            parts.push(format!("handover {} frames before", k - h));
        }
        parts.join(", ")
    }

    /// Whether the last kill has recovered (or there was none).
    pub fn recovered(&self) -> bool {
        self.kills
            .last()
            .is_none_or(|k| k.recovered_ns.is_some() && (k.back || !k.is_kill()))
    }

    /// Judges one motor start (host time `t`, `side`): `None` when it is a fresh assist.
    /// `Err` with the reason when the motor start of `side` at `t` is stale; else how long
    /// after the end of what its prediction covers it came, ns (negative: before the end).
    fn judge_start(&self, t: u64, side: usize, allowance_ns: u64) -> Result<i64, BadAssist> {
        let bad = |frame_index: u64, predictor_id: u64, reason: String| BadAssist {
            frame_index,
            predictor_id: format!("{predictor_id:016x}"),
            reason,
        };
        let Some(c) = self
            .commands
            .iter()
            .filter(|c| {
                c.side as usize == side
                    && c.t_written_ns <= t
                    && t - c.t_written_ns <= ATTRIBUTION_WINDOW_NS
            })
            .max_by_key(|c| c.t_written_ns)
        else {
            return Err(bad(
                0,
                0,
                format!(
                    "motor start (side {side}) with no command written in the {} ms before it",
                    ATTRIBUTION_WINDOW_NS / 1_000_000
                ),
            ));
        };
        let r = match self.frames.get(&c.frame_index) {
            Some(r) if r.t_frame_ns != 0 => r,
            _ => {
                return Err(bad(
                    c.frame_index,
                    c.predictor_id,
                    "no such frame was published".into(),
                ));
            }
        };
        if r.gap {
            return Err(bad(
                c.frame_index,
                c.predictor_id,
                format!(
                    "made from a frame with held IMU values{}",
                    if r.gap_changed {
                        " (as first published; published again without them)"
                    } else {
                        ""
                    }
                ),
            ));
        }
        if r.acted > 0 && r.acted_by != c.predictor_id {
            return Err(bad(
                c.frame_index,
                c.predictor_id,
                format!(
                    "from predictor {:016x}, but the acted-on prediction was {:016x}'s",
                    c.predictor_id, r.acted_by
                ),
            ));
        }
        let horizon = self
            .horizons
            .get(&(c.frame_index, c.predictor_id))
            .copied()
            .unwrap_or(self.max_horizon);
        let covered = u64::from(horizon) * FRAME_PERIOD_NS;
        if t < r.t_frame_ns || t - r.t_frame_ns > covered + allowance_ns {
            return Err(bad(
                c.frame_index,
                c.predictor_id,
                format!(
                    "the motor started {:.1} ms after the frame was measured; the prediction \
                     covers {:.0} ms (+ {:.0} ms allowance)",
                    (t as f64 - r.t_frame_ns as f64) / 1e6,
                    covered as f64 / 1e6,
                    allowance_ns as f64 / 1e6
                ),
            ));
        }
        Ok(t as i64 - (r.t_frame_ns + covered) as i64)
    }

    /// Swing onsets of the measured force (the replayed insoles), in frame order: (foot, time).
    fn measured_onsets(&self) -> Vec<(usize, u64)> {
        let mut gait = match GaitTracker::new(&GaitConfig::default()) {
            Ok(g) => g,
            Err(_) => return Vec::new(),
        };
        let mut out = Vec::new();
        let mut prev: Option<u64> = None;
        for (&k, r) in &self.frames {
            if r.t_frame_ns == 0 {
                continue;
            }
            if prev.is_some_and(|p| p + 1 != k) {
                gait.reset();
            }
            prev = Some(k);
            if r.force_valid == 0 {
                continue;
            }
            let (_, ev) = gait.update(&r.force, r.force_valid);
            for foot in 0..FEET {
                if ev & event::swing_onset(foot) != 0 {
                    out.push((foot, r.t_frame_ns));
                }
            }
        }
        out
    }

    fn assisted(&self, foot: usize, t: u64) -> bool {
        self.motor_starts
            .iter()
            .any(|&(ts, side)| side == foot && ts.abs_diff(t) <= ONSET_MATCH_NS)
    }

    /// The figures, ignoring the last `tail_ns` of frames (still in flight at the end) and
    /// judging staleness with `allowance_ns` (see the module doc).
    pub fn figures(&self, allowance_ns: u64, tail_ns: u64) -> Figures {
        let last_t = self
            .frames
            .values()
            .map(|r| r.t_frame_ns)
            .max()
            .unwrap_or(0);
        let horizon = last_t.saturating_sub(tail_ns);
        let start = self.first_acted.unwrap_or(u64::MAX);
        let (mut frames, mut acted, mut lost_swap, mut lost_outage, mut lost_other) =
            (0u64, 0u64, 0u64, 0u64, 0u64);
        let (mut dup, mut two) = (0u64, 0u64);
        let mut ranges: Vec<LostRange> = Vec::new();
        let mut swap_ranges: Vec<LostRange> = Vec::new();
        // An outage starts after the last frame acted on before the kill: what a dying stage
        // had not passed on yet (it may have been starved for a while before the signal) is
        // lost with it.
        let outage_from: Vec<u64> = self
            .kills
            .iter()
            .map(|kl| {
                self.frames
                    .iter()
                    .filter(|(_, r)| r.acted > 0 && r.t_frame_ns != 0 && r.t_frame_ns < kl.t_ns)
                    .map(|(&k, _)| k)
                    .next_back()
                    .unwrap_or(kl.t_ns / FRAME_PERIOD_NS)
            })
            .collect();
        let t_start = self.frames.get(&start).map_or(0, |r| r.t_frame_ns);
        for (&k, r) in &self.frames {
            if r.t_frame_ns == 0 || r.t_frame_ns > horizon || k < start {
                continue;
            }
            frames += 1;
            if r.acted > 1 {
                dup += 1;
            }
            if r.active_predictions > 1 {
                two += 1;
            }
            if r.acted > 0 {
                acted += 1;
                continue;
            }
            let in_swap = self
                .handovers
                .iter()
                .any(|&h| k + SWAP_WINDOW_FRAMES >= h && k <= h + SWAP_WINDOW_FRAMES);
            let in_outage = self.latched(r.t_frame_ns)
                || self.kills.iter().zip(&outage_from).any(|(kl, &from)| {
                    k > from && kl.recovered_ns.is_none_or(|t| r.t_frame_ns <= t)
                });
            // A swap's window first: a loss there is never excused by a kill (the chaos loop
            // keeps kills out of swap windows).
            let at_s = r.t_frame_ns.saturating_sub(t_start) as f64 / 1e9;
            if in_swap {
                lost_swap += 1;
                push_range(&mut swap_ranges, k, at_s, || {
                    let h = self
                        .handovers
                        .iter()
                        .min_by_key(|&&h| h.abs_diff(k))
                        .copied()
                        .unwrap_or(k);
                    format!(
                        "handover at frame {h}: {} frames {}; {} active prediction(s) of it \
                         seen{}",
                        h.abs_diff(k),
                        if k < h { "before" } else { "after" },
                        r.active_predictions,
                        if r.gap { "; a held-value frame" } else { "" }
                    )
                });
            } else if in_outage {
                lost_outage += 1;
            } else {
                lost_other += 1;
                push_range(&mut ranges, k, at_s, || self.before(k, r.t_frame_ns));
            }
        }

        // What the wearer got: the board's motor starts, judged one by one.
        let t_first = self.frames.get(&start).map_or(u64::MAX, |r| r.t_frame_ns);
        let mut stale = Vec::new();
        let mut unseen = 0u64;
        let mut during_latch = 0u64;
        let mut latest_past: Option<i64> = None;
        for &(t, side) in &self.motor_starts {
            if self.latched(t) {
                during_latch += 1;
                continue;
            }
            match self.judge_start(t, side, allowance_ns) {
                Err(b) => {
                    stale.push(b);
                    continue;
                }
                Ok(past) => latest_past = Some(latest_past.map_or(past, |l: i64| l.max(past))),
            }
            if self.commands.iter().any(|c| {
                c.side as usize == side
                    && c.t_written_ns <= t
                    && t - c.t_written_ns <= ATTRIBUTION_WINDOW_NS
                    && !self.horizons.contains_key(&(c.frame_index, c.predictor_id))
            }) {
                unseen += 1;
            }
        }
        let onsets_latched = self
            .frames
            .values()
            .filter(|r| r.onset_predicted && self.latched(r.t_frame_ns))
            .count() as u64;
        let cmd_latched = self
            .commands
            .iter()
            .filter(|c| self.latched(c.t_written_ns))
            .count() as u64;

        // Recovery per stage: frames without a fresh, assisting acted-on prediction, and the
        // measured swing onsets that got no assist while it was down.
        let onsets: Vec<(usize, u64)> = self
            .measured_onsets()
            .into_iter()
            .filter(|&(_, t)| t >= t_first && t <= horizon)
            .collect();
        let mut by_stage: BTreeMap<String, StageRecovery> = BTreeMap::new();
        let mut rec: Vec<f64> = Vec::new();
        let mut by: BTreeMap<String, Vec<f64>> = BTreeMap::new();
        let mut in_any_outage = vec![false; onsets.len()];
        let mut missed_total = 0u64;
        for (kl, &from) in self.kills.iter().zip(&outage_from) {
            let s = by_stage.entry(kl.service.clone()).or_default();
            s.kills += 1;
            let (Some(t_rec), Some(f_rec)) = (kl.recovered_ns, kl.recovered_frame) else {
                continue;
            };
            s.recovered += 1;
            let lost = (from + 1..f_rec)
                .filter(|k| {
                    !self.frames.get(k).is_some_and(|r| r.acted_ok)
                        && !self.latched(k * FRAME_PERIOD_NS)
                })
                .count() as u64;
            s.frames_without_acted.push(lost);
            let t_out = self
                .frames
                .get(&from)
                .map_or(kl.t_ns, |r| r.t_frame_ns.min(kl.t_ns));
            let t_end = f_rec * FRAME_PERIOD_NS;
            for (i, &(foot, t)) in onsets.iter().enumerate() {
                if t > t_out && t < t_end && !self.latched(t) {
                    in_any_outage[i] = true;
                    s.onsets_in_outages += 1;
                    if !self.assisted(foot, t) {
                        s.assists_missed += 1;
                        missed_total += 1;
                    }
                }
            }
            let ms = t_rec.saturating_sub(kl.armed_ns.unwrap_or(kl.t_ns)) as f64 / 1e6;
            if kl.is_kill() {
                rec.push(ms);
            }
            by.entry(kl.service.clone()).or_default().push(ms);
        }
        for (name, s) in by_stage.iter_mut() {
            (s.frames_p50, s.frames_max) = p50_max(&mut s.frames_without_acted);
            if let Some(v) = by.get_mut(name) {
                (s.recovery_ms_p50, s.recovery_ms_max) = p50_max(v);
            }
        }
        let (mut outside, mut outside_ok) = (0u64, 0u64);
        for (i, &(foot, t)) in onsets.iter().enumerate() {
            if in_any_outage[i] || self.latched(t) {
                continue;
            }
            outside += 1;
            if self.assisted(foot, t) {
                outside_ok += 1;
            }
        }
        let (p50, max) = p50_max(&mut rec);
        Figures {
            frames,
            frames_acted: acted,
            frames_lost_in_swaps: lost_swap,
            frames_lost_in_outages: lost_outage,
            frames_lost_other: lost_other,
            lost_other_ranges: ranges,
            lost_swap_ranges: swap_ranges,
            duplicate_acted_frames: dup,
            frames_with_two_active: two,
            assists: self.motor_starts.len() as u64,
            commands: self.commands.len() as u64,
            stale_assists: stale,
            stale_allowance_ms: allowance_ns as f64 / 1e6,
            latest_start_past_horizon_ms: latest_past.map(|ns| ns as f64 / 1e6),
            frames_republished: self.frames.values().filter(|r| r.published > 1).count() as u64,
            frames_republished_gap_changed: self.frames.values().filter(|r| r.gap_changed).count()
                as u64,
            assists_horizon_unseen: unseen,
            assists_during_latched_estop: during_latch,
            commands_during_latched_estop: cmd_latched,
            predicted_onsets_while_latched: onsets_latched,
            latched_estop_windows: self.latches.len() as u64,
            kills: self.kills.iter().filter(|k| k.is_kill()).count() as u64,
            kills_back: self.kills.iter().filter(|k| k.is_kill() && k.back).count() as u64,
            estops: self.kills.iter().filter(|k| !k.is_kill()).count() as u64,
            recovery_ms_p50: p50,
            recovery_ms_max: max,
            unrecovered: self
                .kills
                .iter()
                .filter(|k| k.recovered_ns.is_none())
                .count() as u64,
            recovery_ms_by_service: by,
            recovery_by_stage: by_stage,
            measured_onsets: onsets.len() as u64,
            onsets_outside_outages: outside,
            onsets_outside_outages_assisted: outside_ok,
            assists_missed_in_outages: missed_total,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bytemuck::Zeroable;

    const MS: u64 = 1_000_000;
    /// The run's default allowance: the actuator's late tolerance + one frame.
    const ALLOW: u64 = 50 * MS;

    fn frame(k: u64, gap: bool) -> Frame {
        let mut f = Frame::zeroed();
        f.index = k;
        f.t_frame_ns = k * 10 * MS;
        if gap {
            f.flags = flags::GAP;
        }
        f
    }

    fn acted(k: u64, pid: u64, status: u32) -> ActuatorEvent {
        let mut e = ActuatorEvent::zeroed();
        e.kind = actuator_event::ACTED;
        e.frame_index = k;
        e.predictor_id = pid;
        e.status = status;
        e.t_host_ns = k * 10 * MS + MS;
        e
    }

    fn prediction(k: u64, pid: u64, horizon: u32) -> Prediction {
        let mut p = Prediction::zeroed();
        p.frame_index = k;
        p.t_frame_ns = k * 10 * MS;
        p.predictor_id = pid;
        p.horizon = horizon;
        p.role = role::ACTIVE;
        p
    }

    /// A command for frame `k` of predictor `pid` on `side`, received `age_ms` after the frame
    /// was measured and written to the board `written_ms` after it.
    fn cmd(k: u64, pid: u64, side: u32, age_ms: u64, written_ms: u64) -> AssistCommand {
        let mut c = AssistCommand::zeroed();
        c.frame_index = k;
        c.predictor_id = pid;
        c.side = side;
        c.t_in_ns = k * 10 * MS + age_ms * MS;
        c.t_written_ns = k * 10 * MS + written_ms * MS;
        c.t_assist_ns = k * 10 * MS + 150 * MS;
        c
    }

    /// A motor log with one 100 ms assist per (start time, side).
    fn motor(l: &mut Ledger, starts: &[(u64, usize)]) {
        let mut log = Vec::new();
        for &(t, side) in starts {
            log.push((t, side, 600));
            log.push((t + 100 * MS, side, 0));
        }
        log.sort();
        l.motor_log(log);
    }

    const OK: u32 = ACTED_FRESH | ACTED_ASSISTING;

    /// Frames `from..to` measured, predicted (horizon 15) and acted on by predictor `pid`.
    fn walk(l: &mut Ledger, from: u64, to: u64, pid: u64) {
        for k in from..to {
            l.frame(&frame(k, false));
            l.prediction(&prediction(k, pid, 15));
            l.event(&acted(k, pid, OK));
        }
    }

    #[test]
    fn a_frame_without_an_acted_prediction_near_a_handover_is_lost_in_the_swap() {
        let mut l = Ledger::default();
        for k in 1000..1400 {
            l.frame(&frame(k, false));
            if k != 1205 {
                l.event(&acted(k, if k < 1200 { 1 } else { 2 }, OK));
            }
        }
        l.handover(1200);
        let f = l.figures(ALLOW, 0);
        assert_eq!(f.frames, 400);
        assert_eq!(f.frames_lost_in_swaps, 1);
        assert_eq!(f.frames_lost_other, 0);
        assert_eq!(f.duplicate_acted_frames, 0);
        assert_eq!(f.lost_swap_ranges.len(), 1);
        let r = &f.lost_swap_ranges[0];
        assert_eq!((r.first, r.last), (1205, 1205));
        assert!(
            r.after
                .starts_with("handover at frame 1200: 5 frames after; 0 active"),
            "{}",
            r.after
        );
    }

    #[test]
    fn frames_while_a_killed_stage_is_down_are_outage_and_recovery_is_timed() {
        let mut l = Ledger::default();
        for k in 1000..1100 {
            l.frame(&frame(k, false));
        }
        for k in 1000..1050 {
            l.event(&acted(k, 1, OK));
        }
        l.kill("predict", 7, 1050 * 10 * MS);
        // Fresh but still in the safe state: not yet recovered.
        l.event(&acted(1070, 2, ACTED_FRESH));
        assert!(!l.recovered());
        for k in 1071..1100 {
            l.event(&acted(k, 2, OK));
        }
        l.back("predict");
        assert!(l.recovered());
        let f = l.figures(ALLOW, 0);
        assert_eq!(f.frames_lost_in_outages, 20, "{f:?}");
        assert_eq!(f.frames_lost_other, 0);
        assert_eq!(f.kills_back, 1);
        // Recovered at frame 1071's event: 21 frames + 1 ms after the kill.
        assert_eq!(f.recovery_ms_max, Some(211.0));
        // Frames 1050..=1070 had no fresh, assisting acted-on prediction (1070 was acted on in
        // the safe state).
        let s = &f.recovery_by_stage["predict"];
        assert_eq!(s.frames_without_acted, [21]);
        assert_eq!((s.frames_p50, s.frames_max), (Some(21), Some(21)));
    }

    #[test]
    fn frames_a_resampler_never_published_count_in_the_stage_recovery() {
        let mut l = Ledger::default();
        walk(&mut l, 1000, 1050, 1);
        l.kill("resample", 7, 1050 * 10 * MS + 5 * MS);
        // Nothing published for 30 frames, then the flow is back.
        walk(&mut l, 1080, 1100, 1);
        l.back("resample");
        let f = l.figures(ALLOW, 0);
        let s = &f.recovery_by_stage["resample"];
        assert_eq!(s.frames_without_acted, [30], "{s:?}");
        assert_eq!(s.recovered, 1);
    }

    #[test]
    fn frames_a_starved_stage_never_passed_on_before_its_kill_are_outage() {
        // Regression: the outage started at the kill, so the frames a stalled actuator had not
        // acted on in the 200 ms before its kill -9 counted as "other" losses.
        let mut l = Ledger::default();
        for k in 1000..1100 {
            l.frame(&frame(k, false));
        }
        for k in 1000..1030 {
            l.event(&acted(k, 1, OK));
        }
        l.kill("actuate", 7, 1050 * 10 * MS);
        for k in 1060..1100 {
            l.event(&acted(k, 1, OK));
        }
        let f = l.figures(ALLOW, 0);
        assert_eq!(f.frames_lost_in_outages, 30, "{f:?}");
        assert_eq!(f.frames_lost_other, 0, "{f:?}");
    }

    #[test]
    fn stale_assist_is_judged_on_the_board_motor_start_not_the_actuators_arrival_age() {
        // Regression: staleness was the actuator's own arithmetic (arrival − frame time ≤
        // 150 ms), so a command that arrived young but reached the motor late passed.
        let mut l = Ledger::default();
        walk(&mut l, 1000, 1100, 1);
        // Arrived 20 ms after the frame, written 70 ms after it, motor on 80 ms later: the
        // motor starts at the predicted instant, 150 ms after the measurement. Fresh.
        l.command(&cmd(1010, 1, 0, 20, 70));
        // Also arrived 20 ms after its frame, but the write stalled: written 220 ms after the
        // frame, the motor started 300 ms after it — beyond the 150 ms the prediction covers.
        l.command(&cmd(1050, 1, 1, 20, 220));
        // Sent late within the actuator's tolerance: motor on 190 ms after the frame, within
        // the allowance.
        l.command(&cmd(1080, 1, 0, 60, 110));
        motor(
            &mut l,
            &[
                (10_250 * MS, 0),
                (10_500 * MS + 300 * MS, 1),
                (10_800 * MS + 190 * MS, 0),
            ],
        );
        let f = l.figures(ALLOW, 0);
        assert_eq!(f.assists, 3);
        let frames: Vec<u64> = f.stale_assists.iter().map(|b| b.frame_index).collect();
        assert_eq!(frames, [1050], "{:?}", f.stale_assists);
        assert!(
            f.stale_assists[0].reason.contains("300.0 ms"),
            "{:?}",
            f.stale_assists
        );
    }

    #[test]
    fn the_horizon_of_the_prediction_bounds_a_fresh_assist() {
        // A 10-frame prediction covers 100 ms: a motor start 160 ms after its frame is stale
        // although it would be fresh for a 15-frame one.
        let mut l = Ledger::default();
        for k in 1000..1100 {
            l.frame(&frame(k, false));
            l.prediction(&prediction(k, 2, 10));
            l.event(&acted(k, 2, OK));
        }
        l.command(&cmd(1010, 2, 0, 5, 80));
        motor(&mut l, &[(10_100 * MS + 160 * MS, 0)]);
        let f = l.figures(ALLOW, 0);
        assert_eq!(f.stale_assists.len(), 1, "{:?}", f.stale_assists);
    }

    #[test]
    fn held_value_foreign_unpublished_and_commandless_motor_starts_are_stale() {
        let mut l = Ledger::default();
        l.frame(&frame(1003, true)); // held values (as first published)
        walk(&mut l, 1000, 1010, 1);
        l.command(&cmd(1003, 1, 0, 5, 60)); // held values
        l.command(&cmd(1005, 9, 1, 5, 60)); // not the acted-on prediction
        l.command(&cmd(5000, 1, 0, 5, 60)); // no such frame
        motor(
            &mut l,
            &[
                (10_030 * MS + 140 * MS, 0),
                (10_050 * MS + 140 * MS, 1),
                (50_000 * MS + 140 * MS, 0),
                // 2 s after anything was written on that side
                (60_000 * MS, 1),
            ],
        );
        let f = l.figures(ALLOW, 0);
        let frames: Vec<u64> = f.stale_assists.iter().map(|b| b.frame_index).collect();
        assert_eq!(frames, [1003, 1005, 5000, 0], "{:?}", f.stale_assists);
        assert!(f.stale_assists[3].reason.contains("no command"));
    }

    #[test]
    fn a_frame_a_restarted_resampler_published_again_with_held_values_made_the_assist_from_its_first_publication_stale()
     {
        // Regression: the ledger kept the last publication of a frame. A restarted resampler
        // rebuilds the frames its raw history covers and publishes them again (the predictor
        // skips those it had), and a rebuilt frame can differ in held values from the one the
        // prediction was made from.
        let mut l = Ledger::default();
        walk(&mut l, 1000, 1010, 1);
        l.command(&cmd(1003, 1, 0, 5, 60));
        l.frame(&frame(1003, true));
        motor(&mut l, &[(10_030 * MS + 140 * MS, 0)]);
        let f = l.figures(ALLOW, 0);
        assert!(f.stale_assists.is_empty(), "{:?}", f.stale_assists);
        assert_eq!(
            (f.frames_republished, f.frames_republished_gap_changed),
            (1, 1)
        );
    }

    #[test]
    fn a_motor_start_while_the_estop_is_latched_is_counted() {
        let mut l = Ledger::default();
        walk(&mut l, 1000, 1100, 1);
        l.latched_disruption("estop", 0, 11_000 * MS);
        l.latch_open(11_000 * MS, "operator e-stop");
        walk(&mut l, 1100, 1200, 1);
        l.command(&cmd(1110, 1, 0, 5, 60)); // written while latched
        l.latch_close(12_000 * MS);
        l.arm(12_000 * MS);
        walk(&mut l, 1200, 1300, 1);
        motor(&mut l, &[(11_100 * MS + 140 * MS, 0), (12_500 * MS, 1)]);
        l.command(&cmd(1236, 1, 1, 5, 60));
        let f = l.figures(ALLOW, 0);
        assert_eq!(f.assists_during_latched_estop, 1, "{f:?}");
        assert_eq!(f.commands_during_latched_estop, 1, "{f:?}");
        assert!(f.stale_assists.is_empty(), "{:?}", f.stale_assists);
        // Recovered on the first frame measured after the clear; e-stops are not kills.
        assert_eq!(f.kills, 0);
        assert_eq!(f.estops, 1);
        assert_eq!(f.unrecovered, 0);
        assert_eq!(f.recovery_by_stage["estop"].frames_without_acted, [0]);
    }

    #[test]
    fn measured_onsets_in_an_outage_without_a_motor_start_are_missed_assists() {
        let mut l = Ledger::default();
        // Left foot: loaded 1 s, unloaded 0.5 s, four steps (onsets at 1100, 1250, 1400, 1550).
        for k in 1000..1700u64 {
            let mut f = frame(k, false);
            let loaded = (k - 1000) % 150 < 100;
            f.force_valid = 0b1111;
            f.force[0] = if loaded {
                [300.0, 200.0, 300.0, 0.0]
            } else {
                [0.0; MAX_CELLS]
            };
            l.frame(&f);
            l.prediction(&prediction(k, 1, 15));
            if !(1300..1500).contains(&k) {
                l.event(&acted(k, 1, OK));
            }
            if k == 1300 {
                l.kill("predict", 3, 13_000 * MS + MS);
            }
        }
        l.back("predict");
        let onsets = l.measured_onsets();
        assert_eq!(onsets.len(), 4, "{onsets:?}");
        // Assisted: the onsets before and after the outage, not the one in it.
        let t = |i: usize| onsets[i].1;
        motor(
            &mut l,
            &[(t(0) + 20 * MS, 0), (t(1), 0), (t(3) - 30 * MS, 0)],
        );
        let f = l.figures(ALLOW, 0);
        let s = &f.recovery_by_stage["predict"];
        assert_eq!((s.onsets_in_outages, s.assists_missed), (1, 1), "{s:?}");
        assert_eq!(f.assists_missed_in_outages, 1);
        assert_eq!(
            (f.onsets_outside_outages, f.onsets_outside_outages_assisted),
            (3, 3)
        );
    }

    #[test]
    fn an_assist_taken_from_the_hot_standby_was_judged_with_a_horizon_never_seen() {
        // Regression: the ledger only recorded active predictions, so an assist from a frame
        // the actuator took from the hot standby (the active predictor dead) was judged with
        // the largest horizon seen, not its own, and counted as "horizon unseen".
        let mut l = Ledger::default();
        walk(&mut l, 1000, 1050, 1);
        for k in 1000..1100 {
            let mut p = prediction(k, 2, 15);
            p.role = role::STANDBY;
            l.prediction(&p);
        }
        for k in 1050..1100 {
            l.frame(&frame(k, false));
            l.event(&acted(k, 2, OK));
        }
        l.command(&cmd(1060, 2, 0, 5, 60));
        motor(&mut l, &[(10_600 * MS + 140 * MS, 0)]);
        let f = l.figures(ALLOW, 0);
        assert_eq!(f.assists, 1);
        assert!(f.stale_assists.is_empty(), "{:?}", f.stale_assists);
        assert_eq!(f.assists_horizon_unseen, 0, "{f:?}");
        // a standby's prediction beside the active one is not a second active prediction
        assert_eq!(f.frames_with_two_active, 0, "{f:?}");
    }

    #[test]
    fn an_actuator_acting_twice_on_a_frame_is_a_duplicate() {
        let mut l = Ledger::default();
        l.frame(&frame(1000, false));
        l.event(&acted(1000, 1, OK));
        l.event(&acted(1000, 2, OK));
        assert_eq!(l.figures(ALLOW, 0).duplicate_acted_frames, 1);
    }
}
