//! What the chaos run saw on the bus, and the figures it reports.
//!
//! Fed by read-only observers (frames, predictions, commands, actuator events) and by the chaos
//! loop (kills, swaps). Every figure is computed from what the actuator itself says it did (its
//! `ACTED` event per frame, its commands), checked against the frames the resampler published.

use std::collections::BTreeMap;

use exo_shared::payload::{
    ActuatorEvent, AssistCommand, FRAME_PERIOD_NS, Frame, Prediction, actuator_event, flags, role,
};
use serde::Serialize;

/// `ACTED` status bits (see `exo_actuate::scheduler::acted`).
const ACTED_FRESH: u32 = 1 << 0;
const ACTED_ASSISTING: u32 = 1 << 1;

/// Frames either side of a handover frame that belong to the swap.
pub const SWAP_WINDOW_FRAMES: u64 = 100;

#[derive(Debug, Default, Clone, Copy)]
struct FrameRec {
    t_frame_ns: u64,
    gap: bool,
    /// ACTED events for this frame.
    acted: u32,
    /// Predictor of the (first) acted-on prediction.
    acted_by: u64,
    /// Predictions with the active role.
    active_predictions: u32,
}

/// A kill -9 of the chaos loop.
#[derive(Debug, Clone, Serialize)]
pub struct Kill {
    pub service: String,
    pub pid: u32,
    pub t_ns: u64,
    /// First time after the kill that the actuator acted, fresh and assisting, on a frame made
    /// after the kill.
    pub recovered_ns: Option<u64>,
    /// The supervisor started the service again and it became ready.
    pub back: bool,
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

/// The whole record.
#[derive(Debug, Default)]
pub struct Ledger {
    frames: BTreeMap<u64, FrameRec>,
    commands: Vec<AssistCommand>,
    pub kills: Vec<Kill>,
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
    /// Frames with no acted-on prediction while a killed stage was down (expected: the
    /// actuator is then in its safe state).
    pub frames_lost_in_outages: u64,
    /// Frames with no acted-on prediction otherwise (start of the run excluded).
    pub frames_lost_other: u64,
    /// Where they were (first and last frame index of each run of lost frames, at most 20),
    /// with the time since the start of the run.
    pub lost_other_ranges: Vec<LostRange>,
    /// The first runs of frames lost across swaps, with where they were relative to the
    /// handover and whether an active prediction of them was published at all.
    pub lost_swap_ranges: Vec<LostRange>,
    /// Frames the actuator acted on more than once.
    pub duplicate_acted_frames: u64,
    /// Frames that had more than one active prediction (the actuator took the first).
    pub frames_with_two_active: u64,
    pub assists: u64,
    /// Assists from stale data (old, held-value frame, or not the acted-on prediction).
    pub stale_assists: Vec<BadAssist>,
    pub kills: u64,
    pub kills_back: u64,
    pub recovery_ms_p50: Option<f64>,
    pub recovery_ms_max: Option<f64>,
    /// Kills not followed by a recovery before the end.
    pub unrecovered: u64,
    pub recovery_ms_by_service: BTreeMap<String, Vec<f64>>,
}

impl Ledger {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn frame(&mut self, f: &Frame) {
        let r = self.frames.entry(f.index).or_default();
        r.t_frame_ns = f.t_frame_ns;
        r.gap = f.flags & flags::GAP != 0;
    }

    pub fn prediction(&mut self, p: &Prediction) {
        if p.role == role::ACTIVE {
            self.frames
                .entry(p.frame_index)
                .or_default()
                .active_predictions += 1;
        }
    }

    pub fn command(&mut self, c: &AssistCommand) {
        self.commands.push(*c);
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
            for k in self.kills.iter_mut().filter(|k| k.recovered_ns.is_none()) {
                if t_frame >= k.t_ns {
                    k.recovered_ns = Some(e.t_host_ns);
                }
            }
        }
    }

    pub fn kill(&mut self, service: &str, pid: u32, t_ns: u64) {
        self.kills.push(Kill {
            service: service.into(),
            pid,
            t_ns,
            recovered_ns: None,
            back: false,
        });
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
                "kill {} {:.0} ms before (recovered {})",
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
            .is_none_or(|k| k.recovered_ns.is_some() && k.back)
    }

    /// The figures, ignoring the last `tail_ns` of frames (still in flight at the end) and
    /// judging staleness against `max_age_ns` (the actuator's `max_prediction_age_ms`).
    pub fn figures(&self, max_age_ns: u64, tail_ns: u64) -> Figures {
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
                    .unwrap_or(0)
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
            let in_outage =
                self.kills.iter().zip(&outage_from).any(|(kl, &from)| {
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
        let mut stale = Vec::new();
        for c in &self.commands {
            let reason = match self.frames.get(&c.frame_index) {
                None => Some("no such frame was published".to_string()),
                Some(r) if r.t_frame_ns == 0 => Some("no such frame was published".to_string()),
                Some(r) if r.gap => Some("made from a frame with held IMU values".into()),
                Some(r) if c.t_in_ns.saturating_sub(r.t_frame_ns) > max_age_ns => Some(format!(
                    "the prediction was {:.1} ms old on arrival (limit {:.1} ms)",
                    (c.t_in_ns - r.t_frame_ns) as f64 / 1e6,
                    max_age_ns as f64 / 1e6
                )),
                Some(r) if r.acted > 0 && r.acted_by != c.predictor_id => Some(format!(
                    "from predictor {:016x}, but the acted-on prediction was {:016x}'s",
                    c.predictor_id, r.acted_by
                )),
                Some(_) => None,
            };
            if let Some(reason) = reason {
                stale.push(BadAssist {
                    frame_index: c.frame_index,
                    predictor_id: format!("{:016x}", c.predictor_id),
                    reason,
                });
            }
        }
        let mut rec: Vec<f64> = Vec::new();
        let mut by: BTreeMap<String, Vec<f64>> = BTreeMap::new();
        for k in &self.kills {
            if let Some(t) = k.recovered_ns {
                let ms = t.saturating_sub(k.t_ns) as f64 / 1e6;
                rec.push(ms);
                by.entry(k.service.clone()).or_default().push(ms);
            }
        }
        rec.sort_by(f64::total_cmp);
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
            assists: self.commands.len() as u64,
            stale_assists: stale,
            kills: self.kills.len() as u64,
            kills_back: self.kills.iter().filter(|k| k.back).count() as u64,
            recovery_ms_p50: (!rec.is_empty()).then(|| rec[rec.len() / 2]),
            recovery_ms_max: rec.last().copied(),
            unrecovered: self
                .kills
                .iter()
                .filter(|k| k.recovered_ns.is_none())
                .count() as u64,
            recovery_ms_by_service: by,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bytemuck::Zeroable;

    const MS: u64 = 1_000_000;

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

    fn cmd(k: u64, pid: u64, age_ms: u64) -> AssistCommand {
        let mut c = AssistCommand::zeroed();
        c.frame_index = k;
        c.predictor_id = pid;
        c.t_in_ns = k * 10 * MS + age_ms * MS;
        c
    }

    const OK: u32 = ACTED_FRESH | ACTED_ASSISTING;

    #[test]
    fn a_frame_without_an_acted_prediction_near_a_handover_is_lost_in_the_swap() {
        let mut l = Ledger::new();
        for k in 1000..1400 {
            l.frame(&frame(k, false));
            if k != 1205 {
                l.event(&acted(k, if k < 1200 { 1 } else { 2 }, OK));
            }
        }
        l.handover(1200);
        let f = l.figures(150 * MS, 0);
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
        let mut l = Ledger::new();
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
        let f = l.figures(150 * MS, 0);
        assert_eq!(f.frames_lost_in_outages, 20, "{f:?}");
        assert_eq!(f.frames_lost_other, 0);
        assert_eq!(f.kills_back, 1);
        // Recovered at frame 1071's event: 21 frames + 1 ms after the kill.
        assert_eq!(f.recovery_ms_max, Some(211.0));
    }

    #[test]
    fn frames_a_starved_stage_never_passed_on_before_its_kill_are_outage() {
        // Regression: the outage started at the kill, so the frames a stalled actuator had not
        // acted on in the 200 ms before its kill -9 counted as "other" losses.
        let mut l = Ledger::new();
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
        let f = l.figures(150 * MS, 0);
        assert_eq!(f.frames_lost_in_outages, 30, "{f:?}");
        assert_eq!(f.frames_lost_other, 0, "{f:?}");
    }

    #[test]
    fn stale_and_foreign_assists_are_reported() {
        let mut l = Ledger::new();
        for k in 1000..1010 {
            l.frame(&frame(k, k == 1003));
            l.event(&acted(k, 1, OK));
        }
        l.command(&cmd(1001, 1, 20)); // fine
        l.command(&cmd(1002, 1, 200)); // too old
        l.command(&cmd(1003, 1, 5)); // held values
        l.command(&cmd(1004, 9, 5)); // not the acted-on prediction
        l.command(&cmd(5000, 1, 5)); // no such frame
        let f = l.figures(150 * MS, 0);
        let frames: Vec<u64> = f.stale_assists.iter().map(|b| b.frame_index).collect();
        assert_eq!(frames, [1002, 1003, 1004, 5000], "{:?}", f.stale_assists);
    }

    #[test]
    fn an_actuator_acting_twice_on_a_frame_is_a_duplicate() {
        let mut l = Ledger::new();
        l.frame(&frame(1000, false));
        l.event(&acted(1000, 1, OK));
        l.event(&acted(1000, 2, OK));
        assert_eq!(l.figures(150 * MS, 0).duplicate_acted_frames, 1);
    }
}
