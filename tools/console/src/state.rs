//! What the page shows, kept by the console's own threads and turned into one JSON snapshot per
//! push.
//!
//! The bus thread feeds samples in ([`Display::on_frame`] and friends) and, once a second, the
//! latency summary of [`exo_observe::Chain`]; the status thread stores the supervisor's answer.
//! Each page connection keeps a [`Cursor`]: a [`Display::snapshot`] carries the trace points
//! added since that cursor, so a push holds only what is new. Points live in bounded rings; a
//! connection that falls further behind than a ring holds loses the oldest points (counted in
//! `dropped_points`) — the display drops frames, nothing upstream waits.

use std::collections::VecDeque;

use exo_observe::chain::Counts;
use exo_observe::stats::Summary;
use exo_observe::{Chain, Hop};
use exo_shared::payload::{
    ActuatorEvent, AssistCommand, Control, FEET, FRAME_PERIOD_NS, Frame, MAX_CELLS, Prediction,
    actuator_event, flags, phase, role, side, stop_cause,
};
use exo_supervisor::control::StatusReport;
use serde::Serialize;

/// Cells drawn per foot: heel, mid, toe.
pub const CELLS: usize = 3;
/// Actuator events kept for the page's event log.
const EVENT_LOG: usize = 64;
/// Seconds of t_d history.
const TD_HISTORY: usize = 600;
/// A predictor not heard from for this long is no longer listed.
const PREDICTOR_GONE_NS: u64 = 2_000_000_000;

/// A bounded ring whose entries carry a sequence number, for per-connection cursors.
#[derive(Debug, Clone)]
pub struct Ring<T> {
    items: VecDeque<(u64, T)>,
    capacity: usize,
    next: u64,
}

impl<T: Clone> Ring<T> {
    pub fn new(capacity: usize) -> Self {
        Self {
            items: VecDeque::with_capacity(capacity),
            capacity: capacity.max(1),
            next: 1,
        }
    }

    pub fn push(&mut self, v: T) {
        if self.items.len() == self.capacity {
            self.items.pop_front();
        }
        self.items.push_back((self.next, v));
        self.next += 1;
    }

    /// Appends to `out` the entries after `cursor` (the last sequence number the reader got;
    /// `None`: a new reader, which gets everything kept) and moves the cursor past them;
    /// returns how many entries the reader missed because the ring had already dropped them.
    pub fn since(&self, cursor: &mut Option<u64>, out: &mut Vec<T>) -> u64 {
        let oldest = self.items.front().map_or(self.next, |(s, _)| *s);
        let (missed, skip) = match *cursor {
            None => (0, 0),
            Some(c) => (
                oldest.saturating_sub(c + 1),
                (c + 1).saturating_sub(oldest) as usize,
            ),
        };
        out.extend(self.items.iter().skip(skip).map(|(_, v)| v.clone()));
        *cursor = Some(self.next - 1);
        missed
    }

    pub fn len(&self) -> usize {
        self.items.len()
    }

    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }
}

/// One frame's measured force: `[t_ms, [left heel, mid, toe], [right …]]`, `null` where the
/// frame has no measurement.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MeasuredPoint(pub f64, pub Cells, pub Cells);

/// Heel, mid, toe of one foot, N.
pub type Cells = [Option<f32>; CELLS];

/// One prediction, drawn at its target time: `[t_target_ms, role, [left …], [right …]]` where
/// role is `"active"` or `"shadow"`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PredictedPoint(pub f64, pub &'static str, pub Cells, pub Cells);

/// An assist instant: the planned one of a command, or the motor start the board reported.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AssistMark {
    pub t_ms: f64,
    pub side: &'static str,
    /// `"command"` (planned `t_assist`) or `"started"` (board: motor started).
    pub kind: &'static str,
    pub late: bool,
}

/// One line of the actuator's event log.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EventLine {
    pub t_ms: f64,
    pub kind: &'static str,
    pub side: &'static str,
    pub detail: String,
}

/// t_d against the horizon, once a second.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TdPoint {
    pub t_ms: f64,
    /// p99 of t_d so far (measured per assist, or estimated from the hops before the first).
    pub td_p99_ms: Option<f64>,
    /// The horizon s × 10 ms of the active predictor.
    pub horizon_ms: Option<f64>,
}

/// A latency in ms: p50 / p99 / max over `count` samples.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Latency {
    pub count: u64,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
}

impl From<Summary> for Latency {
    fn from(s: Summary) -> Self {
        let ms = |ns: u64| ns as f64 / 1e6;
        Self {
            count: s.count,
            p50_ms: ms(s.p50_ns),
            p99_ms: ms(s.p99_ns),
            max_ms: ms(s.max_ns),
        }
    }
}

/// One hop of the delay chain (the rows of `latency-probe`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HopRow {
    pub name: &'static str,
    pub short: &'static str,
    /// Since the console started.
    pub total: Latency,
    /// The last second.
    pub window: Latency,
}

/// The delay budget against the horizon.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct TdView {
    /// Horizon s of the active predictor, frames.
    pub s: Option<u32>,
    pub horizon_ms: Option<f64>,
    pub td_p99_ms: Option<f64>,
    /// True while no assist was timed end to end: t_d is `sense` p99 + `command→motor` p99.
    pub estimated: bool,
    /// `horizon − t_d p99`; negative means assists come late.
    pub margin_ms: Option<f64>,
    /// The smallest s with `--margin-ms` to spare ([`Chain::recommended_horizon`]).
    pub recommended_s: Option<u32>,
}

/// A predictor seen on the bus in the last two seconds.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PredictorSeen {
    /// Instance id of the predictor (`Prediction::predictor_id`, unique per start).
    pub predictor_id: u64,
    /// Model fingerprint, hex.
    pub model_id: String,
    pub role: &'static str,
    pub horizon: u32,
    pub predictions: u64,
    pub last_frame: u64,
    /// Whether its latest prediction was trusted (its mounting check: an IMU not as the model
    /// expects marks it untrusted, and the actuator holds the assists).
    pub trusted: bool,
    /// Its predictions marked untrusted so far.
    pub untrusted: u64,
    #[serde(skip)]
    last_seen_ns: u64,
}

/// What the actuator reported last.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ActuatorView {
    /// `unknown` (nothing heard), `assisting`, `safe`.
    pub state: &'static str,
    /// Why it is safe (`startup`, `watchdog`, `e-stop`, `shutdown`).
    pub safe_reason: Option<&'static str>,
    /// When it entered the safe state.
    pub safe_since_ms: Option<f64>,
    /// The stop the board is in (or was in last): the first `STOPPED` since the actuator last
    /// resumed, and why. The keep-alive STOPs of the safe and e-stop states repeat that stop;
    /// they replace it only when nothing else stopped the board (the start-up safe state).
    pub stopped_ms: Option<f64>,
    pub stopped_reason: Option<&'static str>,
    /// A stop other than a keep-alive was reported since the last `RESUMED`.
    #[serde(skip)]
    stop_caused: bool,
    /// The last motor start the board reported.
    pub started_ms: Option<f64>,
    /// Predictions the actuator acted on (`ACTED`).
    pub acted: u64,
}

/// The supervisor as the status thread last saw it.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct SupervisorView {
    /// `unknown` (not asked yet), `connected`, `unreachable`.
    pub state: &'static str,
    /// Why the last request failed.
    pub error: Option<String>,
    /// The last status it gave (kept while it is unreachable, marked by `state`).
    pub status: Option<StatusReport>,
    /// Console time of the last answer.
    pub answered_ms: Option<f64>,
}

/// The supervisor's control state as published on the bus (`exo/control`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct ControlView {
    pub seq: u64,
    pub estop: bool,
    pub from_frame: u64,
    pub active_pid: u32,
}

/// Counters of the page.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Counters {
    /// Messages the console saw, as `exo_observe` counts them.
    #[serde(flatten)]
    pub chain: Counts,
    /// Frames the console's observer lost (gaps in the frame index): it fell behind.
    pub frames_missed: u64,
    pub actuator_events: u64,
}

/// One push to one page.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Snapshot {
    /// Number of this snapshot on its connection.
    pub seq: u64,
    /// Console clock (ms since the console started).
    pub now_ms: f64,
    /// Time of the latest frame (ms, same clock): the right edge of the measured traces.
    pub t_ms: Option<f64>,
    /// Seconds of trace the page keeps.
    pub window_s: f64,
    pub measured: Vec<MeasuredPoint>,
    pub predicted: Vec<PredictedPoint>,
    pub assists: Vec<AssistMark>,
    pub events: Vec<EventLine>,
    pub td_history: Vec<TdPoint>,
    /// Points this connection lost because it fell behind (cumulative).
    pub dropped_points: u64,
    /// Phase per foot of the active predictor at its target time.
    pub phase: [&'static str; FEET],
    pub hops: Vec<HopRow>,
    pub td: TdView,
    pub predictors: Vec<PredictorSeen>,
    pub actuator: ActuatorView,
    pub supervisor: SupervisorView,
    pub control: Option<ControlView>,
    /// `latched`, `clear` or `unknown`, from the supervisor, the bus and the actuator.
    pub estop: &'static str,
    pub counts: Counters,
    /// Event streams (pages) the console serves now (set by the server).
    pub streams: usize,
}

/// A page connection's position in the rings.
#[derive(Debug, Clone, Default)]
pub struct Cursor {
    measured: Option<u64>,
    predicted: Option<u64>,
    assists: Option<u64>,
    events: Option<u64>,
    td: Option<u64>,
    snapshots: u64,
    dropped: u64,
}

/// Everything the page shows.
pub struct Display {
    t0_ns: u64,
    window_s: f64,
    measured: Ring<MeasuredPoint>,
    predicted: Ring<PredictedPoint>,
    assists: Ring<AssistMark>,
    events: Ring<EventLine>,
    td_history: Ring<TdPoint>,
    latest_frame_ns: Option<u64>,
    last_frame_index: Option<u64>,
    phase: [u32; FEET],
    horizon: Option<u32>,
    predictors: Vec<PredictorSeen>,
    actuator: ActuatorView,
    hops: Vec<HopRow>,
    td: TdView,
    counts: Counters,
    supervisor: SupervisorView,
    control: Option<ControlView>,
}

fn side_name(s: u32) -> &'static str {
    side::NAMES.get(s as usize).copied().unwrap_or("both")
}

fn safe_reason_name(status: u32) -> &'static str {
    exo_actuate::scheduler::safe_reason::NAMES
        .get(status as usize)
        .copied()
        .unwrap_or("?")
}

fn cells(force: &[[f32; MAX_CELLS]; FEET], mask: u32) -> [Cells; FEET] {
    let mut out = [[None; CELLS]; FEET];
    for (foot, row) in out.iter_mut().enumerate() {
        for (slot, v) in row.iter_mut().enumerate() {
            if mask & (1 << (foot * MAX_CELLS + slot)) != 0 && force[foot][slot].is_finite() {
                *v = Some(force[foot][slot]);
            }
        }
    }
    out
}

/// Every hop of `chain` as a row: since the start, and the window since the last call (which
/// starts a new one). Sorting the kept samples costs milliseconds: call it outside the lock.
pub fn hop_rows(chain: &mut Chain) -> Vec<HopRow> {
    Hop::ALL
        .iter()
        .map(|&h| HopRow {
            name: h.name(),
            short: h.short(),
            total: chain.summary(h).into(),
            window: chain.take_window(h).into(),
        })
        .collect()
}

impl Display {
    /// A display whose clock starts at `t0_ns` (CLOCK_MONOTONIC) and keeps `window_s` seconds.
    pub fn new(t0_ns: u64, window_s: f64) -> Self {
        let frames = ((window_s + 1.0) * 1e9 / FRAME_PERIOD_NS as f64).ceil() as usize;
        Self {
            t0_ns,
            window_s,
            measured: Ring::new(frames),
            // active and one shadow predictor during a swap
            predicted: Ring::new(2 * frames),
            assists: Ring::new(256),
            events: Ring::new(EVENT_LOG),
            td_history: Ring::new(TD_HISTORY),
            latest_frame_ns: None,
            last_frame_index: None,
            phase: [phase::UNKNOWN; FEET],
            horizon: None,
            predictors: Vec::new(),
            actuator: ActuatorView {
                state: "unknown",
                ..Default::default()
            },
            hops: Vec::new(),
            td: TdView::default(),
            counts: Counters::default(),
            supervisor: SupervisorView {
                state: "unknown",
                ..Default::default()
            },
            control: None,
        }
    }

    /// ms since the console started, on the console's clock.
    pub fn ms(&self, t_ns: u64) -> f64 {
        (t_ns as i128 - self.t0_ns as i128) as f64 / 1e6
    }

    pub fn on_frame(&mut self, f: &Frame) {
        if let Some(last) = self.last_frame_index
            && f.index > last + 1
            && f.index - last < 1_000_000
        {
            self.counts.frames_missed += f.index - last - 1;
        }
        self.last_frame_index = Some(f.index);
        self.latest_frame_ns = Some(self.latest_frame_ns.unwrap_or(0).max(f.t_frame_ns));
        let [l, r] = cells(&f.force, f.force_valid);
        self.measured
            .push(MeasuredPoint(self.ms(f.t_frame_ns), l, r));
    }

    /// `now_ns`: the console's clock, to age out predictors that stopped.
    pub fn on_prediction(&mut self, p: &Prediction, now_ns: u64) {
        let r = if p.role == role::SHADOW {
            "shadow"
        } else {
            "active"
        };
        if p.role == role::ACTIVE {
            self.phase = p.phase;
            self.horizon = Some(p.horizon);
        }
        let [left, right] = cells(&p.force, p.force_mask);
        self.predicted
            .push(PredictedPoint(self.ms(p.t_target_ns), r, left, right));
        self.predictors
            .retain(|s| now_ns.saturating_sub(s.last_seen_ns) < PREDICTOR_GONE_NS);
        let model_id = format!("{:016x}", p.model_id);
        let trusted = p.flags & flags::UNTRUSTED == 0;
        if let Some(s) = self
            .predictors
            .iter_mut()
            .find(|s| s.predictor_id == p.predictor_id)
        {
            s.role = r;
            s.horizon = p.horizon;
            s.predictions += 1;
            s.last_frame = p.frame_index;
            s.last_seen_ns = now_ns;
            s.model_id = model_id;
            s.trusted = trusted;
            s.untrusted += u64::from(!trusted);
        } else if self.predictors.len() < 8 {
            self.predictors.push(PredictorSeen {
                predictor_id: p.predictor_id,
                model_id,
                role: r,
                horizon: p.horizon,
                predictions: 1,
                last_frame: p.frame_index,
                trusted,
                untrusted: u64::from(!trusted),
                last_seen_ns: now_ns,
            });
        }
    }

    pub fn on_command(&mut self, c: &AssistCommand) {
        self.assists.push(AssistMark {
            t_ms: self.ms(c.t_assist_ns),
            side: side_name(c.side),
            kind: "command",
            late: c.flags & flags::LATE != 0,
        });
    }

    pub fn on_event(&mut self, e: &ActuatorEvent) {
        self.counts.actuator_events += 1;
        let t_ms = self.ms(e.t_host_ns);
        let kind = actuator_event::NAMES
            .get(e.kind as usize)
            .copied()
            .unwrap_or("?");
        let mut detail = String::new();
        match e.kind {
            actuator_event::ACTED => {
                self.actuator.acted += 1;
                return; // 100 Hz: counted, not logged
            }
            actuator_event::STARTED => {
                let t = if e.t_board_host_ns != 0 {
                    self.ms(e.t_board_host_ns)
                } else {
                    t_ms
                };
                self.actuator.started_ms = Some(t);
                self.assists.push(AssistMark {
                    t_ms: t,
                    side: side_name(e.side),
                    kind: "started",
                    late: false,
                });
            }
            actuator_event::SAFE_STATE => {
                let reason = safe_reason_name(e.status);
                self.actuator.state = "safe";
                self.actuator.safe_reason = Some(reason);
                self.actuator.safe_since_ms = Some(t_ms);
                detail = reason.to_string();
            }
            actuator_event::RESUMED => {
                self.actuator.state = "assisting";
                self.actuator.safe_reason = None;
                self.actuator.safe_since_ms = None;
                self.actuator.stop_caused = false;
            }
            actuator_event::STOPPED => {
                // STOPPED carries a stop_cause, not a safe_reason.
                let reason = exo_actuate::controller::stop_cause_name(e.status);
                let keepalive = e.status == stop_cause::KEEPALIVE;
                if !keepalive || !self.actuator.stop_caused {
                    self.actuator.stopped_ms = Some(t_ms);
                    self.actuator.stopped_reason = Some(reason);
                    self.actuator.stop_caused = !keepalive;
                }
                detail = reason.to_string();
            }
            actuator_event::DROPPED | actuator_event::NACK => {
                detail = format!("status {}", e.status);
            }
            _ => {}
        }
        if self.actuator.state == "unknown" && e.kind != actuator_event::SAFE_STATE {
            // Events flow, so the actuator is up; a safe state would have said so.
            self.actuator.state = "assisting";
        }
        self.events.push(EventLine {
            t_ms,
            kind,
            side: side_name(e.side),
            detail,
        });
    }

    pub fn on_control(&mut self, c: &Control) {
        self.control = Some(ControlView {
            seq: c.seq,
            estop: c.estop != 0,
            from_frame: c.from_frame,
            active_pid: c.active_pid,
        });
    }

    /// The latency rows ([`hop_rows`]) and t_d, once a second. `recommended_s` is
    /// [`Chain::recommended_horizon`]; `counts` the chain's message counts.
    pub fn set_latency(
        &mut self,
        hops: Vec<HopRow>,
        recommended_s: Option<u32>,
        counts: Counts,
        now_ns: u64,
    ) {
        self.counts.chain = counts;
        self.hops = hops;
        let row = |h: Hop| {
            self.hops
                .get(h as usize)
                .map(|r| r.total)
                .unwrap_or_default()
        };
        let total = row(Hop::Total);
        let (sense, dr) = (row(Hop::Sense), row(Hop::CommandToMotor));
        let (td, estimated) = if total.count > 0 {
            (Some(total.p99_ms), false)
        } else if sense.count > 0 {
            (Some(sense.p99_ms + dr.p99_ms), true)
        } else {
            (None, true)
        };
        let horizon_ms = self
            .horizon
            .map(|s| s as f64 * FRAME_PERIOD_NS as f64 / 1e6);
        self.td = TdView {
            s: self.horizon,
            horizon_ms,
            td_p99_ms: td,
            estimated,
            margin_ms: horizon_ms.zip(td).map(|(h, t)| h - t),
            recommended_s,
        };
        self.td_history.push(TdPoint {
            t_ms: self.ms(now_ns),
            td_p99_ms: td,
            horizon_ms,
        });
    }

    /// The status thread's result: a status, or why the supervisor could not be asked.
    pub fn set_supervisor(&mut self, result: Result<StatusReport, String>, now_ns: u64) {
        match result {
            Ok(s) => {
                self.supervisor.state = "connected";
                self.supervisor.error = None;
                self.supervisor.status = Some(s);
                self.supervisor.answered_ms = Some(self.ms(now_ns));
            }
            Err(e) => {
                self.supervisor.state = "unreachable";
                self.supervisor.error = Some(e);
            }
        }
    }

    /// `latched` when the supervisor, its control message or the actuator says so; `clear`
    /// when the supervisor answers without it or the actuator assists; else `unknown`.
    pub fn estop_state(&self) -> &'static str {
        let sup = (self.supervisor.state == "connected")
            .then(|| self.supervisor.status.as_ref().map(|s| s.estop))
            .flatten();
        let bus = self.control.map(|c| c.estop);
        let act = self.actuator.safe_reason == Some("e-stop");
        if sup == Some(true) || bus == Some(true) || act {
            "latched"
        } else if sup == Some(false) || self.actuator.state == "assisting" {
            "clear"
        } else {
            "unknown"
        }
    }

    /// What is new for `cursor`, and everything else the page shows.
    pub fn snapshot(&self, cursor: &mut Cursor, now_ns: u64) -> Snapshot {
        cursor.snapshots += 1;
        let mut measured = Vec::new();
        let mut predicted = Vec::new();
        let mut assists = Vec::new();
        let mut events = Vec::new();
        let mut td_history = Vec::new();
        cursor.dropped += self.measured.since(&mut cursor.measured, &mut measured);
        cursor.dropped += self.predicted.since(&mut cursor.predicted, &mut predicted);
        cursor.dropped += self.assists.since(&mut cursor.assists, &mut assists);
        self.events.since(&mut cursor.events, &mut events);
        self.td_history.since(&mut cursor.td, &mut td_history);
        Snapshot {
            seq: cursor.snapshots,
            now_ms: self.ms(now_ns),
            t_ms: self.latest_frame_ns.map(|t| self.ms(t)),
            window_s: self.window_s,
            measured,
            predicted,
            assists,
            events,
            td_history,
            dropped_points: cursor.dropped,
            phase: self
                .phase
                .map(|p| phase::NAMES.get(p as usize).copied().unwrap_or("?")),
            hops: self.hops.clone(),
            td: self.td.clone(),
            predictors: self.predictors.clone(),
            actuator: self.actuator.clone(),
            supervisor: self.supervisor.clone(),
            control: self.control,
            estop: self.estop_state(),
            counts: self.counts,
            streams: 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bytemuck::Zeroable;
    use exo_actuate::scheduler::safe_reason;
    use exo_shared::payload::cell;

    const MS: u64 = 1_000_000;
    const T0: u64 = 1_000 * MS;

    fn frame(index: u64) -> Frame {
        let mut f = Frame::zeroed();
        f.index = index;
        f.t_frame_ns = T0 + index * 10 * MS;
        f.force[0][cell::TOE] = 300.0;
        f.force[1][cell::HEEL] = 12.5;
        f.force_valid = (1 << cell::TOE) | (1 << (MAX_CELLS + cell::HEEL));
        f
    }

    fn prediction(index: u64, r: u32) -> Prediction {
        let mut p = Prediction::zeroed();
        p.frame_index = index;
        p.t_frame_ns = T0 + index * 10 * MS;
        p.t_target_ns = p.t_frame_ns + 200 * MS;
        p.horizon = 20;
        p.role = r;
        p.predictor_id = 40 + r as u64;
        p.model_id = 0xabc;
        p.phase = [phase::SWING, phase::SUPPORT];
        p.force[0][cell::HEEL] = 7.0;
        p.force_mask = 0b111 | (0b111 << MAX_CELLS);
        p
    }

    #[test]
    fn a_ring_hands_each_reader_what_is_new_and_counts_what_it_missed() {
        let mut r = Ring::new(4);
        for i in 0..3 {
            r.push(i);
        }
        let (mut a, mut out) = (None, Vec::new());
        assert_eq!(r.since(&mut a, &mut out), 0);
        assert_eq!(out, [0, 1, 2]);
        out.clear();
        assert_eq!(r.since(&mut a, &mut out), 0);
        assert!(out.is_empty(), "nothing new");
        r.push(3);
        r.push(4);
        out.clear();
        assert_eq!(r.since(&mut a, &mut out), 0);
        assert_eq!(out, [3, 4]);
        // This reader falls 6 entries behind a ring of 4: it loses 2.
        for i in 5..11 {
            r.push(i);
        }
        out.clear();
        assert_eq!(r.since(&mut a, &mut out), 2);
        assert_eq!(out, [7, 8, 9, 10]);
        // A new reader gets what is kept, and has missed nothing.
        let (mut b, mut out) = (None, Vec::new());
        assert_eq!(r.since(&mut b, &mut out), 0);
        assert_eq!(out, [7, 8, 9, 10]);
        assert_eq!(r.len(), 4);
    }

    #[test]
    fn snapshot_json_has_the_traces_phase_assists_and_states() {
        let mut d = Display::new(T0, 5.0);
        d.on_frame(&frame(1));
        d.on_frame(&frame(2));
        d.on_frame(&frame(5)); // the observer lost 3 and 4
        d.on_prediction(&prediction(2, role::ACTIVE), T0);
        d.on_prediction(&prediction(2, role::SHADOW), T0);
        let mut c = AssistCommand::zeroed();
        c.t_assist_ns = T0 + 250 * MS;
        c.side = side::RIGHT;
        c.flags = flags::LATE;
        d.on_command(&c);
        let mut e = ActuatorEvent::zeroed();
        e.kind = actuator_event::STARTED;
        e.side = side::RIGHT;
        e.t_host_ns = T0 + 260 * MS;
        e.t_board_host_ns = T0 + 255 * MS;
        d.on_event(&e);
        let mut chain = Chain::new();
        chain.frame(&frame(1));
        let rows = hop_rows(&mut chain);
        d.set_latency(
            rows,
            chain.recommended_horizon(10 * MS),
            chain.counts,
            T0 + 1000 * MS,
        );

        let mut cur = Cursor::default();
        let s = d.snapshot(&mut cur, T0 + 1000 * MS);
        let v: serde_json::Value = serde_json::to_value(&s).unwrap();
        assert_eq!(v["seq"], 1);
        assert_eq!(v["now_ms"], 1000.0);
        assert_eq!(v["t_ms"], 50.0);
        assert_eq!(v["measured"].as_array().unwrap().len(), 3);
        assert_eq!(
            v["measured"][0],
            serde_json::json!([10.0, [null, null, 300.0], [12.5, null, null]])
        );
        assert_eq!(v["predicted"][0][0], 220.0);
        assert_eq!(v["predicted"][0][1], "active");
        assert_eq!(v["predicted"][1][1], "shadow");
        assert_eq!(v["predicted"][0][2], serde_json::json!([7.0, 0.0, 0.0]));
        assert_eq!(v["phase"], serde_json::json!(["swing", "support"]));
        assert_eq!(
            v["assists"],
            serde_json::json!([
                {"t_ms": 250.0, "side": "right", "kind": "command", "late": true},
                {"t_ms": 255.0, "side": "right", "kind": "started", "late": false},
            ])
        );
        assert_eq!(v["events"][0]["kind"], "started");
        assert_eq!(v["counts"]["frames_missed"], 2);
        assert_eq!(v["counts"]["frames"], 1, "the chain's own counts");
        assert_eq!(v["hops"].as_array().unwrap().len(), Hop::ALL.len());
        assert_eq!(v["hops"][0]["short"], "dm");
        assert_eq!(v["td"]["s"], 20);
        assert_eq!(v["td"]["horizon_ms"], 200.0);
        assert_eq!(v["td_history"].as_array().unwrap().len(), 1);
        assert_eq!(v["predictors"].as_array().unwrap().len(), 2);
        assert_eq!(v["predictors"][0]["model_id"], "0000000000000abc");
        assert_eq!(v["supervisor"]["state"], "unknown");
        assert_eq!(v["actuator"]["state"], "assisting");
        assert_eq!(v["estop"], "clear", "the actuator assists");

        // The next push carries only what is new.
        d.on_frame(&frame(6));
        let v = serde_json::to_value(d.snapshot(&mut cur, T0 + 1040 * MS)).unwrap();
        assert_eq!(v["seq"], 2);
        assert_eq!(v["measured"].as_array().unwrap().len(), 1);
        assert!(v["predicted"].as_array().unwrap().is_empty());
        assert!(v["assists"].as_array().unwrap().is_empty());
        assert!(v["td_history"].as_array().unwrap().is_empty());
        assert_eq!(v["dropped_points"], 0);
        // Still one line of JSON (one SSE data line).
        assert!(
            !serde_json::to_string(&d.snapshot(&mut cur, T0))
                .unwrap()
                .contains('\n')
        );
    }

    #[test]
    fn a_predictor_whose_mounting_check_holds_its_predictions_is_shown() {
        let mut d = Display::new(T0, 5.0);
        for k in 1..=3 {
            let mut p = prediction(k, role::ACTIVE);
            p.flags |= flags::UNTRUSTED;
            d.on_prediction(&p, T0);
        }
        let view = |d: &mut Display| {
            let s = d.snapshot(&mut Cursor::default(), T0 + 100 * MS);
            serde_json::to_value(&s).unwrap()["predictors"][0].clone()
        };
        let v = view(&mut d);
        assert_eq!(
            (v["trusted"].as_bool(), v["untrusted"].as_u64()),
            (Some(false), Some(3))
        );
        d.on_prediction(&prediction(4, role::ACTIVE), T0);
        let v = view(&mut d);
        assert_eq!(
            (v["trusted"].as_bool(), v["untrusted"].as_u64()),
            (Some(true), Some(3))
        );
    }

    #[test]
    fn a_slow_page_drops_display_points_not_the_feed() {
        let mut d = Display::new(T0, 1.0); // rings of 200 frames
        let mut cur = Cursor::default();
        d.snapshot(&mut cur, T0);
        for i in 0..500 {
            d.on_frame(&frame(i));
        }
        let s = d.snapshot(&mut cur, T0);
        assert_eq!(s.measured.len(), 200);
        assert_eq!(s.dropped_points, 300);
        assert_eq!(s.measured.last().unwrap().0, d.ms(frame(499).t_frame_ns));
    }

    #[test]
    fn estop_state_follows_the_actuator_the_bus_and_the_supervisor() {
        let mut d = Display::new(T0, 5.0);
        assert_eq!(d.estop_state(), "unknown");
        d.set_supervisor(
            Err("cannot reach the supervisor's control socket /x".into()),
            T0,
        );
        let v = serde_json::to_value(d.snapshot(&mut Cursor::default(), T0)).unwrap();
        assert_eq!(v["supervisor"]["state"], "unreachable");
        assert!(
            v["supervisor"]["error"]
                .as_str()
                .unwrap()
                .contains("cannot reach")
        );
        assert_eq!(v["estop"], "unknown");

        let mut e = ActuatorEvent::zeroed();
        e.kind = actuator_event::SAFE_STATE;
        e.status = safe_reason::ESTOP;
        d.on_event(&e);
        e.kind = actuator_event::STOPPED;
        e.status = exo_shared::payload::stop_cause::ESTOP;
        d.on_event(&e);
        let v = serde_json::to_value(d.snapshot(&mut Cursor::default(), T0)).unwrap();
        assert_eq!(v["estop"], "latched");
        assert_eq!(v["actuator"]["state"], "safe");
        assert_eq!(v["actuator"]["safe_reason"], "e-stop");
        assert_eq!(v["actuator"]["stopped_reason"], "e-stop");
        e.kind = actuator_event::RESUMED;
        d.on_event(&e);
        assert_eq!(d.estop_state(), "clear");
        let mut c = Control::zeroed();
        c.estop = 1;
        d.on_control(&c);
        assert_eq!(
            d.estop_state(),
            "latched",
            "the supervisor's control message"
        );
    }

    #[test]
    fn a_keepalive_stop_hid_the_estop_as_the_reason_the_board_is_stopped() {
        // Regression: the e-stop state's keep-alive STOP (every 100 ms) replaced the cause the
        // console showed, so within 100 ms of an e-stop the page said "keep-alive".
        let mut d = Display::new(T0, 5.0);
        let stopped = |d: &mut Display, cause: u32| {
            let mut e = ActuatorEvent::zeroed();
            e.kind = actuator_event::STOPPED;
            e.status = cause;
            d.on_event(&e);
        };
        let reason = |d: &mut Display| {
            let v = serde_json::to_value(d.snapshot(&mut Cursor::default(), T0)).unwrap();
            v["actuator"]["stopped_reason"].clone()
        };
        // the start-up safe state: only keep-alives, and that is what stopped the board
        stopped(&mut d, stop_cause::KEEPALIVE);
        assert_eq!(reason(&mut d), "keep-alive");
        stopped(&mut d, stop_cause::ESTOP);
        stopped(&mut d, stop_cause::KEEPALIVE);
        stopped(&mut d, stop_cause::KEEPALIVE);
        assert_eq!(reason(&mut d), "e-stop");
        // a new cause while stopped is shown
        stopped(&mut d, stop_cause::BOARD);
        assert_eq!(reason(&mut d), "board");
        // after a resume, the next stop is a new one
        let mut e = ActuatorEvent::zeroed();
        e.kind = actuator_event::RESUMED;
        d.on_event(&e);
        stopped(&mut d, stop_cause::WATCHDOG);
        stopped(&mut d, stop_cause::KEEPALIVE);
        assert_eq!(reason(&mut d), "watchdog");
    }
}
