//! The actuator's decision logic: which prediction causes which command, and when.
//!
//! Pure logic with the time passed in, so every rule is unit-tested with a fake clock. The
//! service feeds it predictions ([`Scheduler::on_prediction`]) and wakes it at
//! [`Scheduler::next_deadline`] ([`Scheduler::poll`]); it answers with [`Action`]s through a
//! callback: write an ASSIST now, write a STOP now, publish an event. Nothing here allocates.
//!
//! Rules (the paper: "a control command is sent `t_dr` before the motors exactly on the
//! necessary timing"):
//!
//! * only `role == ACTIVE` predictions count, and only the first one per `frame_index`: during a
//!   live swap two predictors publish the same frames. Frames may arrive out of order (at a
//!   handover the old predictor's last frame can come after the new one's first: iceoryx2 does
//!   not order samples across publishers); one not yet acted on within the last
//!   [`ACTED_WINDOW`] frames is still taken, an older one is ignored (`out_of_order`);
//! * a hot standby's prediction (`role == STANDBY`, the same model, warm) is a fallback: it is
//!   held for [`STANDBY_GRACE_NS`] (one frame period) and taken only if the active prediction
//!   of its frame has not come by then, or at once when the standby's next frame arrives first.
//!   Once one was taken the actuator follows that standby at once (no more waiting) until an
//!   active prediction arrives again (the supervisor promotes the standby to active within a
//!   few frames). Either way the frame goes through the same first-one-per-frame rule, so a
//!   frame is never acted on twice, and with both predictors gone nothing is taken (watchdog:
//!   no assist);
//! * a prediction older than `max_prediction_age_ms` on arrival (now − `t_frame_ns`) never causes
//!   an assist (`DROPPED`, [`drop_reason::STALE`]) and does not feed the watchdog;
//! * a fresh prediction marked [`flags::UNTRUSTED`] (its predictor's mounting check: an IMU
//!   does not sit the way the model expects) never causes an assist: an assisting actuator
//!   cancels its pending sends and stops ([`safe_reason::UNTRUSTED`]), a safe one starts
//!   counting `resume_after` again. It does prove the predictor alive (no watchdog);
//! * a swing onset of a foot (`events & event::swing_onset(foot)`) asks for the motor to start at
//!   `t_target_ns`; the send is planned `t_dr` earlier. If that time has passed, the command goes
//!   out at once flagged [`flags::LATE`], unless it is more than `late_tolerance_ms` late: then
//!   it is dropped ([`drop_reason::TOO_LATE`]). The control path fails toward "no assist", never
//!   toward a late one;
//! * two assists on one side closer than `min_interval_ms` → the second is dropped
//!   ([`drop_reason::RATE_LIMIT`]);
//! * no fresh prediction for `watchdog_ms` → pending sends are cancelled, STOP, safe state
//!   (`SAFE_STATE`); assisting resumes (`RESUMED`) after `resume_after` consecutive fresh
//!   predictions. The actuator also *starts* in the safe state (reason [`safe_reason::STARTUP`]);
//! * [`Scheduler::estop`] stops at once and latches the safe state until
//!   [`Scheduler::clear_estop`]; [`Scheduler::shutdown`] stops for good.

use exo_shared::payload::{
    ActuatorEvent, AssistCommand, FEET, FRAME_PERIOD_NS, Prediction, actuator_event, drop_reason,
    event, flags, role,
};

use crate::config::{ActuatorConfig, ConfigError, HARD_MAX_T_DR_MS};

const MS: u64 = 1_000_000;

/// Why the actuator entered its safe state (`status` of `SAFE_STATE` and `STOPPED` events).
pub mod safe_reason {
    /// The process just started: no assist before `resume_after` fresh predictions.
    pub const STARTUP: u32 = 1;
    /// No fresh prediction for `watchdog_ms`.
    pub const WATCHDOG: u32 = 2;
    /// Emergency stop (latched).
    pub const ESTOP: u32 = 3;
    /// The process is exiting.
    pub const SHUTDOWN: u32 = 4;
    /// The board reported a fault or a reset (assisting resumes once it is ready again).
    pub const BOARD: u32 = 5;
    /// The predictor does not trust its inputs ([`flags::UNTRUSTED`]: an IMU does not sit the
    /// way its model expects). Assisting resumes after `resume_after` trusted fresh
    /// predictions.
    pub const UNTRUSTED: u32 = 6;
    pub const NAMES: [&str; 7] = [
        "?",
        "startup",
        "watchdog",
        "e-stop",
        "shutdown",
        "board",
        "untrusted",
    ];
}

/// What keeps the actuator in its safe state besides missing fresh predictions: while any bit
/// is set, fresh predictions do not resume it ([`Scheduler::inhibit`]).
pub mod inhibit {
    /// No current control state yet (a (re)started actuator; see `Controller::on_control`).
    pub const CONTROL: u32 = 1 << 0;
    /// The board is not ready: reset and not configured again, or in a fault.
    pub const BOARD: u32 = 1 << 1;
}

/// Drop reasons of this actuator beyond those of [`drop_reason`] (same `status` field).
pub mod extra_drop_reason {
    /// The predicted onset lies implausibly far in the future (more than
    /// [`super::MAX_LEAD_MS`] after arrival): a predictor or clock bug.
    pub const INVALID_TARGET: u32 = 5;
    /// More planned sends than [`super::MAX_PENDING`].
    pub const QUEUE_FULL: u32 = 6;
}

/// Names of all drop reasons, by value.
pub const DROP_REASON_NAMES: [&str; 7] = [
    "?",
    "stale",
    "too-late",
    "rate-limit",
    "safe-state",
    "invalid-target",
    "queue-full",
];

/// `status` bits of an [`actuator_event::ACTED`] event.
pub mod acted {
    /// The prediction was fresh (young enough, no held values).
    pub const FRESH: u32 = 1 << 0;
    /// The actuator was assisting (not in its safe state) after taking it.
    pub const ASSISTING: u32 = 1 << 1;
    /// Taken from a hot standby: the active prediction of the frame was missing.
    pub const STANDBY: u32 = 1 << 2;
}

/// Planned sends held at once.
pub const MAX_PENDING: usize = 16;
/// A planned send more than this far after the prediction arrived is refused.
pub const MAX_LEAD_MS: u64 = 2_000;
/// Frames back from the newest one taken within which a frame arriving late is still taken
/// (once). 64 frames are 640 ms at 100 Hz, far beyond any `max_prediction_age_ms`: an older
/// prediction could only be stale.
pub const ACTED_WINDOW: u64 = 64;
/// How long a standby's prediction waits for the active prediction of its frame: one frame
/// period. A takeover costs at most this much delay on the first frame, never a frame.
pub const STANDBY_GRACE_NS: u64 = FRAME_PERIOD_NS;

/// What the service must do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Action {
    /// Write this ASSIST to the board now, stamp `t_written_ns`, publish it on `COMMANDS` and a
    /// `SENT` event.
    Assist(AssistCommand),
    /// Write STOP to the board now and publish a `STOPPED` event with `status = reason`
    /// ([`safe_reason`]).
    Stop { reason: u32 },
    /// Publish this event on `ACTUATOR_EVENTS`.
    Event(ActuatorEvent),
}

/// Counters of the scheduler.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Counters {
    /// Every prediction handed in.
    pub predictions: u64,
    /// Ignored: `role` neither ACTIVE nor STANDBY (a swap candidate in shadow).
    pub shadow_ignored: u64,
    /// Standby predictions handed in.
    pub standby: u64,
    /// Of those, taken because the active prediction of their frame was missing.
    pub standby_taken: u64,
    /// Times the actuator started following the standby (the active one missed a frame).
    pub failovers: u64,
    /// Ignored: a second prediction of a frame already seen (overlapping predictors).
    pub duplicates: u64,
    /// Ignored: a frame more than [`ACTED_WINDOW`] frames older than the newest one seen.
    pub out_of_order: u64,
    /// Taken although a newer frame had been taken before (within [`ACTED_WINDOW`]).
    pub late_arrivals: u64,
    /// Older than `max_prediction_age_ms` on arrival, or made from a frame with held values
    /// (`gap`).
    pub stale: u64,
    /// Of the accepted predictions, those made from a frame with held IMU values
    /// ([`flags::GAP`]).
    pub gap: u64,
    /// Of the accepted fresh predictions, those the predictor marked [`flags::UNTRUSTED`].
    pub untrusted: u64,
    /// Swing-onset events seen on accepted predictions.
    pub swing_onsets: u64,
    /// Assists planned for later.
    pub planned: u64,
    /// ASSIST actions emitted.
    pub sent: u64,
    /// Of those, sent after the planned time + slack ([`flags::LATE`]).
    pub late: u64,
    /// Assists dropped, by reason ([`drop_reason`], [`extra_drop_reason`]).
    pub dropped: [u64; 7],
    /// Safe-state entries, by [`safe_reason`].
    pub safe_entries: [u64; 7],
    /// Predictions from a frame stamped after their arrival (a clock or predictor bug).
    pub future: u64,
    /// Times the safe state was left.
    pub resumes: u64,
    /// STOP actions emitted.
    pub stops: u64,
}

impl Counters {
    pub fn dropped_total(&self) -> u64 {
        self.dropped.iter().sum()
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    Active,
    /// Waiting for `resume_after` consecutive fresh predictions.
    Safe {
        reason: u32,
        fresh: u32,
    },
    /// E-stop or shutdown: nothing resumes on its own.
    Latched {
        reason: u32,
    },
}

/// The state of the actuator, for logs and tests.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum State {
    Active,
    Safe { reason: u32 },
    Latched { reason: u32 },
}

/// The decision logic (see the module docs).
#[derive(Debug, Clone)]
pub struct Scheduler {
    cfg: ActuatorConfig,
    t_dr_ns: u64,
    late_tolerance_ns: u64,
    late_slack_ns: u64,
    max_age_ns: u64,
    min_interval_ns: u64,
    watchdog_ns: u64,
    mode: Mode,
    /// The newest frame taken, and which of the [`ACTED_WINDOW`] frames up to it were taken
    /// (bit `i` = frame `newest - i`).
    last_frame: Option<u64>,
    acted_bits: u64,
    /// A standby's prediction waiting for the active one of its frame, with its deadline.
    held: Option<(Prediction, u64)>,
    /// The standby (predictor id) followed at once since the active predictor missed a frame,
    /// until an active prediction arrives again.
    failover: Option<u64>,
    last_fresh_ns: u64,
    last_assist_ns: [Option<u64>; FEET],
    /// Planned sends with the time of the frame they come from (for the age check at firing).
    pending: [Option<(AssistCommand, u64)>; MAX_PENDING],
    next_seq: u64,
    /// [`inhibit`] bits.
    inhibit: u32,
    counters: Counters,
}

impl Scheduler {
    /// A scheduler in the safe state (call [`start`](Self::start) once the board is up).
    pub fn new(cfg: &ActuatorConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        Ok(Self {
            cfg: cfg.clone(),
            t_dr_ns: u64::from(cfg.t_dr_ms) * MS,
            late_tolerance_ns: u64::from(cfg.late_tolerance_ms) * MS,
            late_slack_ns: u64::from(cfg.late_slack_ms) * MS,
            max_age_ns: u64::from(cfg.max_prediction_age_ms) * MS,
            min_interval_ns: u64::from(cfg.min_interval_ms) * MS,
            watchdog_ns: u64::from(cfg.watchdog_ms) * MS,
            mode: Mode::Safe {
                reason: safe_reason::STARTUP,
                fresh: 0,
            },
            last_frame: None,
            acted_bits: 0,
            held: None,
            failover: None,
            last_fresh_ns: 0,
            last_assist_ns: [None; FEET],
            pending: [None; MAX_PENDING],
            next_seq: 1,
            inhibit: 0,
            counters: Counters::default(),
        })
    }

    /// The configuration in use.
    pub fn config(&self) -> &ActuatorConfig {
        &self.cfg
    }

    /// Counters so far.
    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    /// The current state.
    pub fn state(&self) -> State {
        match self.mode {
            Mode::Active => State::Active,
            Mode::Safe { reason, .. } => State::Safe { reason },
            Mode::Latched { reason } => State::Latched { reason },
        }
    }

    /// The response time the sends are planned with.
    pub fn t_dr_ns(&self) -> u64 {
        self.t_dr_ns
    }

    /// Takes a measured response time (write → motor start) when `adapt_t_dr` is on; ignored
    /// otherwise. Clamped to [`HARD_MAX_T_DR_MS`] and to `min_interval_ms − duration_ms` (so
    /// that assists of one side still reach the board after the previous one ended). Already
    /// planned sends keep their time.
    pub fn set_measured_t_dr_ns(&mut self, t_dr_ns: u64) {
        if self.cfg.adapt_t_dr {
            let gap = u64::from(self.cfg.min_interval_ms - self.cfg.duration_ms) * MS;
            self.t_dr_ns = t_dr_ns.min(u64::from(HARD_MAX_T_DR_MS) * MS).min(gap);
        }
    }

    /// Planned sends waiting.
    pub fn pending(&self) -> usize {
        self.pending.iter().flatten().count()
    }

    /// Zero torque at startup: emits STOP and the `SAFE_STATE` event of reason STARTUP.
    pub fn start(&mut self, now_ns: u64, emit: &mut impl FnMut(Action)) {
        self.counters.stops += 1;
        emit(Action::Stop {
            reason: safe_reason::STARTUP,
        });
        self.counters.safe_entries[safe_reason::STARTUP as usize] += 1;
        emit(Action::Event(host_event(
            now_ns,
            actuator_event::SAFE_STATE,
            u32::MAX,
            safe_reason::STARTUP,
            0,
        )));
    }

    /// Handles one prediction that arrived at `now_ns`.
    pub fn on_prediction(&mut self, now_ns: u64, p: &Prediction, emit: &mut impl FnMut(Action)) {
        self.counters.predictions += 1;
        match p.role {
            role::ACTIVE => {
                if self
                    .held
                    .is_some_and(|(h, _)| h.frame_index == p.frame_index)
                {
                    self.held = None;
                }
                // The active predictor is heard from: prefer it again (a standby prediction
                // waits for it one frame period).
                self.failover = None;
                self.take(now_ns, p, false, emit);
            }
            role::STANDBY => self.on_standby(now_ns, p, emit),
            _ => self.counters.shadow_ignored += 1,
        }
    }

    /// Whether frame `frame` was taken already (or is too old to be taken).
    fn already_taken(&self, frame: u64) -> bool {
        match self.last_frame {
            Some(last) if frame <= last => {
                let back = last - frame;
                back >= ACTED_WINDOW || self.acted_bits & (1 << back) != 0
            }
            _ => false,
        }
    }

    /// A hot standby's prediction: the fallback for a frame the active predictor missed.
    fn on_standby(&mut self, now_ns: u64, p: &Prediction, emit: &mut impl FnMut(Action)) {
        self.counters.standby += 1;
        if self.already_taken(p.frame_index) {
            return;
        }
        if let Some((h, due)) = self.held.take() {
            if h.frame_index >= p.frame_index {
                // Out of order, or a second standby's copy of the held frame: keep the first.
                self.held = Some((h, due));
                return;
            }
            // The standby's next frame came before the active prediction of the held one: the
            // active predictor is a whole frame behind, fail over now.
            self.fail_over(now_ns, &h, emit);
        }
        if self.failover == Some(p.predictor_id) {
            self.take(now_ns, p, true, emit);
        } else {
            self.held = Some((*p, now_ns.saturating_add(STANDBY_GRACE_NS)));
        }
    }

    /// Takes the held standby prediction `h` (its frame had no active prediction in time) and
    /// follows its standby from now on.
    fn fail_over(&mut self, now_ns: u64, h: &Prediction, emit: &mut impl FnMut(Action)) {
        if self.already_taken(h.frame_index) {
            return;
        }
        if self.failover != Some(h.predictor_id) {
            self.failover = Some(h.predictor_id);
            self.counters.failovers += 1;
        }
        self.take(now_ns, h, true, emit);
    }

    /// Takes prediction `p` unless its frame was taken already: the rules of the module docs.
    /// `standby`: it comes from a hot standby. Returns whether it was taken.
    fn take(
        &mut self,
        now_ns: u64,
        p: &Prediction,
        standby: bool,
        emit: &mut impl FnMut(Action),
    ) -> bool {
        match self.last_frame {
            Some(last) if p.frame_index <= last => {
                let back = last - p.frame_index;
                if back >= ACTED_WINDOW {
                    self.counters.out_of_order += 1;
                    return false;
                }
                if self.acted_bits & (1 << back) != 0 {
                    self.counters.duplicates += 1;
                    return false;
                }
                self.acted_bits |= 1 << back;
                self.counters.late_arrivals += 1;
            }
            Some(last) => {
                let ahead = p.frame_index - last;
                self.acted_bits = if ahead >= ACTED_WINDOW {
                    1
                } else {
                    (self.acted_bits << ahead) | 1
                };
                self.last_frame = Some(p.frame_index);
            }
            None => {
                self.acted_bits = 1;
                self.last_frame = Some(p.frame_index);
            }
        }
        if standby {
            self.counters.standby_taken += 1;
        }
        self.check_watchdog(now_ns, emit);

        // A frame the resampler had to fill with held IMU values (a sensor went silent) is
        // stale data, however young the frame: it neither causes an assist nor feeds the
        // watchdog.
        let gap = p.flags & flags::GAP != 0;
        if gap {
            self.counters.gap += 1;
        }
        // A frame stamped after its own arrival is a clock or predictor bug, not fresh data.
        let future = p.t_frame_ns > now_ns;
        if future {
            self.counters.future += 1;
        }
        let fresh = !gap && !future && now_ns - p.t_frame_ns <= self.max_age_ns;
        // A fresh prediction whose inputs the predictor does not trust (an IMU strapped on
        // wrong) proves the predictor alive but must not assist: STOP, safe state until
        // trusted predictions come again.
        let untrusted = fresh && p.flags & flags::UNTRUSTED != 0;
        if untrusted {
            self.counters.untrusted += 1;
            self.last_fresh_ns = now_ns;
            match self.mode {
                Mode::Active => self.enter_safe(now_ns, safe_reason::UNTRUSTED, false, emit),
                Mode::Safe { reason, .. } => self.mode = Mode::Safe { reason, fresh: 0 },
                Mode::Latched { .. } => {}
            }
        } else if fresh {
            self.last_fresh_ns = now_ns;
            if let Mode::Safe { reason, fresh } = self.mode {
                // While inhibited, fresh predictions do not count towards resuming.
                let fresh = if self.inhibit != 0 { 0 } else { fresh + 1 };
                if self.inhibit == 0 && fresh >= self.cfg.resume_after {
                    self.mode = Mode::Active;
                    self.counters.resumes += 1;
                    emit(Action::Event(host_event(
                        now_ns,
                        actuator_event::RESUMED,
                        u32::MAX,
                        reason,
                        p.frame_index,
                    )));
                } else {
                    self.mode = Mode::Safe { reason, fresh };
                }
            }
        } else {
            self.counters.stale += 1;
            if let Mode::Safe { reason, .. } = self.mode {
                self.mode = Mode::Safe { reason, fresh: 0 };
            }
        }
        let mut acted = host_event(
            now_ns,
            actuator_event::ACTED,
            u32::MAX,
            (acted::FRESH * u32::from(fresh))
                | (acted::ASSISTING * u32::from(self.mode == Mode::Active))
                | (acted::STANDBY * u32::from(standby)),
            p.frame_index,
        );
        acted.predictor_id = p.predictor_id;
        emit(Action::Event(acted));

        for foot in 0..FEET {
            if p.events & event::swing_onset(foot) == 0 {
                continue;
            }
            self.counters.swing_onsets += 1;
            let side = foot as u32;
            if !fresh {
                self.drop(now_ns, drop_reason::STALE, side, p.frame_index, emit);
            } else if untrusted || self.mode != Mode::Active {
                self.drop(now_ns, drop_reason::SAFE_STATE, side, p.frame_index, emit);
            } else {
                self.plan(now_ns, p, foot, emit);
            }
        }
        true
    }

    fn plan(&mut self, now_ns: u64, p: &Prediction, foot: usize, emit: &mut impl FnMut(Action)) {
        let side = foot as u32;
        let t_assist = p.t_target_ns;
        let t_send = t_assist.saturating_sub(self.t_dr_ns);
        // The network predicts `horizon` frames ahead and no further: a target beyond that is
        // not a prediction of this model.
        let horizon_end = p
            .t_frame_ns
            .saturating_add(u64::from(p.horizon) * FRAME_PERIOD_NS);
        if t_send > now_ns + MAX_LEAD_MS * MS || t_assist > horizon_end {
            self.drop(
                now_ns,
                extra_drop_reason::INVALID_TARGET,
                side,
                p.frame_index,
                emit,
            );
            return;
        }
        if let Some(last) = self.last_assist_ns[foot]
            && t_assist.abs_diff(last) < self.min_interval_ns
        {
            self.drop(now_ns, drop_reason::RATE_LIMIT, side, p.frame_index, emit);
            return;
        }
        let cmd = AssistCommand {
            seq: 0,
            frame_index: p.frame_index,
            predictor_id: p.predictor_id,
            t_assist_ns: t_assist,
            t_send_planned_ns: t_send,
            t_in_ns: now_ns,
            t_written_ns: 0,
            duration_ms: self.cfg.duration_ms,
            side,
            intensity: self.cfg.intensity,
            flags: p.flags & !flags::LATE,
        };
        if t_send > now_ns {
            let Some(slot) = self.pending.iter_mut().find(|s| s.is_none()) else {
                self.drop(
                    now_ns,
                    extra_drop_reason::QUEUE_FULL,
                    side,
                    p.frame_index,
                    emit,
                );
                return;
            };
            *slot = Some((cmd, p.t_frame_ns));
            self.counters.planned += 1;
            self.last_assist_ns[foot] = Some(t_assist);
        } else if self.fire(now_ns, cmd, p.t_frame_ns, emit) {
            self.last_assist_ns[foot] = Some(t_assist);
        }
    }

    /// Sends `cmd` (made from the frame of time `t_frame_ns`) now if its data is still young
    /// enough and it is not too late; returns whether it was sent.
    fn fire(
        &mut self,
        now_ns: u64,
        mut cmd: AssistCommand,
        t_frame_ns: u64,
        emit: &mut impl FnMut(Action),
    ) -> bool {
        // The age check again, at the moment of sending: the frame may be as old as the limit
        // allowed on arrival plus the wait that was planned, never more (a stall between
        // planning and sending, or a frame stamped in the future, is refused here whatever the
        // lateness tolerance).
        let planned_wait = cmd.t_send_planned_ns.saturating_sub(cmd.t_in_ns);
        if t_frame_ns > now_ns || now_ns - t_frame_ns > self.max_age_ns + planned_wait {
            self.counters.stale += 1;
            self.drop(now_ns, drop_reason::STALE, cmd.side, cmd.frame_index, emit);
            return false;
        }
        let lateness = now_ns.saturating_sub(cmd.t_send_planned_ns);
        if lateness > self.late_tolerance_ns {
            self.drop(
                now_ns,
                drop_reason::TOO_LATE,
                cmd.side,
                cmd.frame_index,
                emit,
            );
            return false;
        }
        if lateness > self.late_slack_ns {
            cmd.flags |= flags::LATE;
            self.counters.late += 1;
        }
        cmd.seq = self.next_seq;
        self.next_seq += 1;
        self.counters.sent += 1;
        emit(Action::Assist(cmd));
        true
    }

    fn drop(
        &mut self,
        now_ns: u64,
        reason: u32,
        side: u32,
        frame_index: u64,
        emit: &mut impl FnMut(Action),
    ) {
        if let Some(c) = self.counters.dropped.get_mut(reason as usize) {
            *c += 1;
        }
        emit(Action::Event(host_event(
            now_ns,
            actuator_event::DROPPED,
            side,
            reason,
            frame_index,
        )));
    }

    /// Fires the sends that are due and checks the watchdog. Call at or after
    /// [`next_deadline`](Self::next_deadline), and after each batch of predictions.
    pub fn poll(&mut self, now_ns: u64, emit: &mut impl FnMut(Action)) {
        if let Some((h, due)) = self.held
            && now_ns >= due
        {
            self.held = None;
            self.fail_over(now_ns, &h, emit);
        }
        self.check_watchdog(now_ns, emit);
        loop {
            let due = self
                .pending
                .iter()
                .enumerate()
                .filter_map(|(i, s)| s.map(|(c, _)| (i, c.t_send_planned_ns)))
                .filter(|&(_, t)| t <= now_ns)
                .min_by_key(|&(_, t)| t);
            let Some((i, _)) = due else { break };
            if let Some((cmd, t_frame_ns)) = self.pending[i].take() {
                self.fire(now_ns, cmd, t_frame_ns, emit);
            }
        }
    }

    /// The next time [`poll`](Self::poll) has work: a planned send, a held standby prediction
    /// or the watchdog.
    pub fn next_deadline(&self) -> Option<u64> {
        let send = self
            .pending
            .iter()
            .flatten()
            .map(|(c, _)| c.t_send_planned_ns)
            .chain(self.held.map(|(_, due)| due))
            .min();
        let watchdog = (self.mode == Mode::Active).then(|| self.last_fresh_ns + self.watchdog_ns);
        match (send, watchdog) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }

    fn check_watchdog(&mut self, now_ns: u64, emit: &mut impl FnMut(Action)) {
        if self.mode == Mode::Active && now_ns >= self.last_fresh_ns + self.watchdog_ns {
            self.enter_safe(now_ns, safe_reason::WATCHDOG, false, emit);
        }
    }

    fn enter_safe(
        &mut self,
        now_ns: u64,
        reason: u32,
        latched: bool,
        emit: &mut impl FnMut(Action),
    ) {
        for i in 0..MAX_PENDING {
            if let Some((cmd, _)) = self.pending[i].take() {
                // The cancelled assist no longer blocks the next one on that side.
                self.last_assist_ns[cmd.side as usize] = None;
                self.drop(
                    now_ns,
                    drop_reason::SAFE_STATE,
                    cmd.side,
                    cmd.frame_index,
                    emit,
                );
            }
        }
        self.counters.stops += 1;
        emit(Action::Stop { reason });
        self.counters.safe_entries[reason as usize] += 1;
        emit(Action::Event(host_event(
            now_ns,
            actuator_event::SAFE_STATE,
            u32::MAX,
            reason,
            0,
        )));
        self.mode = if latched {
            Mode::Latched { reason }
        } else {
            Mode::Safe { reason, fresh: 0 }
        };
    }

    /// Emergency stop: cancels everything, STOP now, latched until
    /// [`clear_estop`](Self::clear_estop). Allowed in any state (a second e-stop STOPs again).
    pub fn estop(&mut self, now_ns: u64, emit: &mut impl FnMut(Action)) {
        if let Mode::Latched {
            reason: safe_reason::SHUTDOWN,
        } = self.mode
        {
            return;
        }
        self.enter_safe(now_ns, safe_reason::ESTOP, true, emit);
    }

    /// Releases an e-stop into the ordinary safe state: assisting resumes after `resume_after`
    /// fresh predictions. Returns false (and does nothing) when not e-stopped.
    pub fn clear_estop(&mut self) -> bool {
        if self.mode
            == (Mode::Latched {
                reason: safe_reason::ESTOP,
            })
        {
            self.mode = Mode::Safe {
                reason: safe_reason::ESTOP,
                fresh: 0,
            };
            true
        } else {
            false
        }
    }

    /// Sets an [`inhibit`] bit: while any is set nothing resumes assisting. If the actuator
    /// is assisting it enters the safe state (`reason`, STOP) at once.
    pub fn inhibit(&mut self, now_ns: u64, bit: u32, reason: u32, emit: &mut impl FnMut(Action)) {
        self.inhibit |= bit;
        if self.mode == Mode::Active {
            self.enter_safe(now_ns, reason, false, emit);
        }
    }

    /// Clears an [`inhibit`] bit; assisting resumes after `resume_after` further fresh
    /// predictions once none is left.
    pub fn release(&mut self, bit: u32) {
        self.inhibit &= !bit;
    }

    /// The [`inhibit`] bits set.
    pub fn inhibited(&self) -> u32 {
        self.inhibit
    }

    /// Whether the actuator may assist now (not in a safe or latched state).
    pub fn is_active(&self) -> bool {
        self.mode == Mode::Active
    }

    /// Final STOP before exit; nothing is sent afterwards.
    pub fn shutdown(&mut self, now_ns: u64, emit: &mut impl FnMut(Action)) {
        self.enter_safe(now_ns, safe_reason::SHUTDOWN, true, emit);
    }
}

/// An event made by the host (no board time).
pub fn host_event(
    t_host_ns: u64,
    kind: u32,
    side: u32,
    status: u32,
    frame_index: u64,
) -> ActuatorEvent {
    ActuatorEvent {
        cmd_seq: 0,
        frame_index,
        t_host_ns,
        t_board_ns: 0,
        t_board_host_ns: 0,
        kind,
        side,
        status,
        _pad: 0,
        predictor_id: 0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bytemuck::Zeroable;
    use exo_shared::payload::{FRAME_PERIOD_NS, event};

    const T0: u64 = 1_000_000 * MS; // fake clock origin

    fn cfg() -> ActuatorConfig {
        ActuatorConfig::default()
    }

    /// A prediction for frame `index` (t_frame = T0 + index × 10 ms), horizon 20 frames.
    fn pred(index: u64, events: u32) -> Prediction {
        let mut p = Prediction::zeroed();
        p.frame_index = index;
        p.t_frame_ns = T0 + index * FRAME_PERIOD_NS;
        p.horizon = 20;
        p.t_target_ns = p.t_frame_ns + 20 * FRAME_PERIOD_NS;
        p.predictor_id = 7;
        p.role = role::ACTIVE;
        p.events = events;
        p
    }

    /// Arrival 30 ms after the frame (the paper's compute time is 24 ms).
    fn arrival(p: &Prediction) -> u64 {
        p.t_frame_ns + 30 * MS
    }

    #[derive(Default)]
    struct Sink(Vec<Action>);

    impl Sink {
        fn f(&mut self) -> impl FnMut(Action) + '_ {
            |a| self.0.push(a)
        }
        fn take(&mut self) -> Vec<Action> {
            std::mem::take(&mut self.0)
        }
    }

    fn assists(actions: &[Action]) -> Vec<AssistCommand> {
        actions
            .iter()
            .filter_map(|a| match a {
                Action::Assist(c) => Some(*c),
                _ => None,
            })
            .collect()
    }

    fn events(actions: &[Action], kind: u32) -> Vec<ActuatorEvent> {
        actions
            .iter()
            .filter_map(|a| match a {
                Action::Event(e) if e.kind == kind => Some(*e),
                _ => None,
            })
            .collect()
    }

    fn stops(actions: &[Action]) -> Vec<u32> {
        actions
            .iter()
            .filter_map(|a| match a {
                Action::Stop { reason } => Some(*reason),
                _ => None,
            })
            .collect()
    }

    /// A started scheduler that has seen `resume_after` fresh predictions (frames 0..3) and is
    /// active.
    fn active(cfg: &ActuatorConfig) -> (Scheduler, Sink, u64) {
        let mut s = Scheduler::new(cfg).unwrap();
        let mut sink = Sink::default();
        s.start(T0, &mut sink.f());
        let mut last = 0;
        for i in 0..u64::from(cfg.resume_after) {
            let p = pred(i, 0);
            s.on_prediction(arrival(&p), &p, &mut sink.f());
            last = i;
        }
        assert_eq!(s.state(), State::Active);
        sink.take();
        (s, sink, last + 1)
    }

    #[test]
    fn a_prediction_from_held_imu_values_never_causes_an_assist() {
        // Regression: a frame the resampler filled with held IMU values (GAP, a sensor went
        // silent) used to count as fresh when it was young.
        let (mut s, mut sink, k) = active(&cfg());
        let mut p = pred(k, event::SWING_ONSET_LEFT);
        p.flags |= flags::GAP;
        s.on_prediction(arrival(&p), &p, &mut sink.f());
        s.poll(p.t_target_ns, &mut sink.f());
        let a = sink.take();
        assert!(assists(&a).is_empty(), "{a:?}");
        let d = events(&a, actuator_event::DROPPED);
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].status, drop_reason::STALE);
        assert_eq!(s.counters().gap, 1);
        // It is not fresh either: it does not keep the watchdog quiet.
        let acted = events(&a, actuator_event::ACTED);
        assert_eq!(acted.len(), 1);
        assert_eq!(acted[0].status & acted::FRESH, 0);
    }

    #[test]
    fn an_untrusted_prediction_stops_the_assisting_and_never_causes_an_assist() {
        // its predictor's mounting check: an IMU strapped on wrong
        let (mut s, mut sink, k) = active(&cfg());
        // a trusted onset plans an assist for later …
        let p = pred(k, event::SWING_ONSET_LEFT);
        s.on_prediction(arrival(&p), &p, &mut sink.f());
        assert!(assists(&sink.take()).is_empty());
        // … the next prediction is untrusted (with an onset of its own): the plan is cancelled
        let mut q = pred(k + 1, event::SWING_ONSET_RIGHT);
        q.flags |= flags::UNTRUSTED;
        s.on_prediction(arrival(&q), &q, &mut sink.f());
        s.poll(q.t_target_ns, &mut sink.f());
        let a = sink.take();
        assert!(assists(&a).is_empty(), "{a:?}");
        assert_eq!(stops(&a), vec![safe_reason::UNTRUSTED]);
        let d = events(&a, actuator_event::DROPPED);
        assert_eq!(d.len(), 2, "{d:?}");
        assert!(d.iter().all(|e| e.status == drop_reason::SAFE_STATE));
        assert_eq!(s.counters().untrusted, 1);
        assert_eq!(
            s.counters().safe_entries[safe_reason::UNTRUSTED as usize],
            1
        );
        // resuming needs `resume_after` trusted predictions in a row: an untrusted one among
        // them starts the count again
        let resume = u64::from(cfg().resume_after);
        let mut i = k + 2;
        for _ in 0..resume - 1 {
            let p = pred(i, 0);
            s.on_prediction(arrival(&p), &p, &mut sink.f());
            i += 1;
        }
        let mut u = pred(i, 0);
        u.flags |= flags::UNTRUSTED;
        s.on_prediction(arrival(&u), &u, &mut sink.f());
        i += 1;
        assert_ne!(s.state(), State::Active);
        for _ in 0..resume {
            assert_ne!(s.state(), State::Active);
            let p = pred(i, 0);
            s.on_prediction(arrival(&p), &p, &mut sink.f());
            i += 1;
        }
        assert_eq!(s.state(), State::Active);
        // the untrusted predictions kept the watchdog quiet: no second safe-state entry
        assert_eq!(s.counters().safe_entries[safe_reason::WATCHDOG as usize], 0);
    }

    #[test]
    fn every_taken_prediction_is_reported_once_with_its_predictor() {
        let (mut s, mut sink, k) = active(&cfg());
        let p = pred(k, 0);
        s.on_prediction(arrival(&p), &p, &mut sink.f());
        // The same frame from another predictor (a swap's overlap) and a shadow: not taken.
        let mut q = pred(k, 0);
        q.predictor_id = 8;
        s.on_prediction(arrival(&q), &q, &mut sink.f());
        let mut r = pred(k + 1, 0);
        r.role = role::SHADOW;
        s.on_prediction(arrival(&r), &r, &mut sink.f());
        let acted = events(&sink.take(), actuator_event::ACTED);
        assert_eq!(acted.len(), 1);
        assert_eq!(acted[0].frame_index, k);
        assert_eq!(acted[0].predictor_id, 7);
        assert_eq!(acted[0].status, acted::FRESH | acted::ASSISTING);
    }

    #[test]
    fn starts_safe_with_a_stop_and_resumes_after_fresh_predictions() {
        let mut s = Scheduler::new(&cfg()).unwrap();
        let mut sink = Sink::default();
        s.start(T0, &mut sink.f());
        let a = sink.take();
        assert_eq!(stops(&a), vec![safe_reason::STARTUP]);
        assert_eq!(events(&a, actuator_event::SAFE_STATE).len(), 1);
        // Swing onset before resuming: dropped as SAFE_STATE.
        let p = pred(0, event::SWING_ONSET_LEFT);
        s.on_prediction(arrival(&p), &p, &mut sink.f());
        let a = sink.take();
        assert!(assists(&a).is_empty());
        let d = events(&a, actuator_event::DROPPED);
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].status, drop_reason::SAFE_STATE);
        for i in 1..3 {
            let p = pred(i, 0);
            s.on_prediction(arrival(&p), &p, &mut sink.f());
        }
        let a = sink.take();
        assert_eq!(events(&a, actuator_event::RESUMED).len(), 1);
        assert_eq!(s.state(), State::Active);
    }

    #[test]
    fn assist_is_planned_t_dr_before_the_swing_onset() {
        let c = cfg();
        let (mut s, mut sink, i) = active(&c);
        let p = pred(i, event::SWING_ONSET_RIGHT);
        let now = arrival(&p);
        s.on_prediction(now, &p, &mut sink.f());
        assert!(assists(&sink.take()).is_empty(), "too early to send");
        let planned = p.t_target_ns - 80 * MS;
        assert_eq!(s.next_deadline(), Some(planned));
        s.poll(planned - 1, &mut sink.f());
        assert!(assists(&sink.take()).is_empty());
        s.poll(planned, &mut sink.f());
        let a = assists(&sink.take());
        assert_eq!(a.len(), 1);
        let cmd = a[0];
        assert_eq!(cmd.side, 1);
        assert_eq!(cmd.t_assist_ns, p.t_target_ns);
        assert_eq!(cmd.t_send_planned_ns, planned);
        assert_eq!(cmd.t_in_ns, now);
        assert_eq!(cmd.frame_index, p.frame_index);
        assert_eq!(cmd.predictor_id, 7);
        assert_eq!(cmd.duration_ms, 100);
        assert_eq!(cmd.intensity, 0.6);
        assert_eq!(cmd.flags & flags::LATE, 0);
        assert_eq!(cmd.seq, 1);
        assert_eq!(s.counters().sent, 1);
        assert_eq!(s.pending(), 0);
    }

    #[test]
    fn the_old_predictors_last_frame_arriving_after_the_new_ones_first_is_acted_on() {
        // Regression (chaos run, seed 3): at a handover the new predictor's first active frame
        // F can be received before the old one's last active frame F-1 (samples of two
        // publishers are not ordered). F-1 was dropped as out of order: a frame with no
        // acted-on prediction, and its swing onset lost.
        let (mut s, mut sink, i) = active(&cfg());
        let mut new = pred(i + 1, 0);
        new.predictor_id = 8;
        let old = pred(i, event::SWING_ONSET_LEFT);
        s.on_prediction(arrival(&old), &new, &mut sink.f());
        s.on_prediction(arrival(&old) + MS, &old, &mut sink.f());
        let a = sink.take();
        let acted: Vec<_> = events(&a, actuator_event::ACTED)
            .iter()
            .map(|e| (e.frame_index, e.predictor_id, e.status))
            .collect();
        let both = acted::FRESH | acted::ASSISTING;
        assert_eq!(acted, vec![(i + 1, 8, both), (i, 7, both)]);
        assert_eq!(s.counters().late_arrivals, 1);
        assert_eq!(s.pending(), 1, "the late frame's onset is planned");
        // Taken once: a second copy is a duplicate, and frames beyond the window are ignored.
        s.on_prediction(arrival(&old) + 2 * MS, &old, &mut sink.f());
        assert_eq!(s.counters().duplicates, 1);
        let far = pred(i + 1 + ACTED_WINDOW, 0);
        s.on_prediction(arrival(&far), &far, &mut sink.f());
        let too_old = pred(i + 1, 0);
        s.on_prediction(arrival(&far), &too_old, &mut sink.f());
        assert_eq!(s.counters().out_of_order, 1);
        // A frame skipped in between is still taken while inside the window.
        let skipped = pred(i + 2, 0);
        s.on_prediction(arrival(&far), &skipped, &mut sink.f());
        assert_eq!(s.counters().late_arrivals, 2);
    }

    #[test]
    fn duplicate_frame_from_a_second_predictor_is_ignored() {
        let (mut s, mut sink, i) = active(&cfg());
        let p = pred(i, event::SWING_ONSET_LEFT);
        let mut q = p;
        q.predictor_id = 8; // the swapped-in predictor, same frame
        s.on_prediction(arrival(&p), &p, &mut sink.f());
        s.on_prediction(arrival(&p) + MS, &q, &mut sink.f());
        // An older frame already taken from the first predictor is a duplicate too.
        let old = pred(i - 1, event::SWING_ONSET_LEFT);
        s.on_prediction(arrival(&p) + 2 * MS, &old, &mut sink.f());
        assert_eq!(s.pending(), 1);
        assert_eq!(s.counters().duplicates, 2);
        assert_eq!(s.counters().out_of_order, 0);
        assert!(events(&sink.take(), actuator_event::DROPPED).is_empty());
        s.poll(p.t_target_ns - 80 * MS, &mut sink.f());
        let a = assists(&sink.take());
        assert_eq!(a.len(), 1);
        assert_eq!(a[0].predictor_id, 7);
    }

    /// The standby's copy of `p` (predictor 9).
    fn standby(p: &Prediction) -> Prediction {
        let mut q = *p;
        q.role = role::STANDBY;
        q.predictor_id = 9;
        q
    }

    /// (frame, predictor, standby bit) of the ACTED events.
    fn acted_by(actions: &[Action]) -> Vec<(u64, u64, bool)> {
        events(actions, actuator_event::ACTED)
            .iter()
            .map(|e| {
                (
                    e.frame_index,
                    e.predictor_id,
                    e.status & acted::STANDBY != 0,
                )
            })
            .collect()
    }

    #[test]
    fn a_standby_prediction_is_ignored_while_the_active_one_comes_within_a_frame_period() {
        let (mut s, mut sink, i) = active(&cfg());
        for k in i..i + 10 {
            let p = pred(k, event::SWING_ONSET_LEFT * u32::from(k == i + 5));
            let t = arrival(&p);
            // Either order: the standby first (held), the active 3 ms later; or the active
            // first and the standby after it.
            if k % 2 == 0 {
                s.on_prediction(t, &standby(&p), &mut sink.f());
                assert_eq!(s.next_deadline(), Some(t + STANDBY_GRACE_NS));
                s.on_prediction(t + 3 * MS, &p, &mut sink.f());
            } else {
                s.on_prediction(t, &p, &mut sink.f());
                s.on_prediction(t + 3 * MS, &standby(&p), &mut sink.f());
            }
            s.poll(t + 2 * STANDBY_GRACE_NS, &mut sink.f());
        }
        let a = sink.take();
        let want: Vec<_> = (i..i + 10).map(|k| (k, 7, false)).collect();
        assert_eq!(acted_by(&a), want);
        assert_eq!(s.counters().standby, 10);
        assert_eq!(s.counters().standby_taken, 0);
        assert_eq!(s.counters().failovers, 0);
        // One swing onset, one planned assist, from the active predictor.
        assert_eq!(s.pending(), 1);
    }

    #[test]
    fn the_standby_takes_over_one_frame_period_after_the_active_one_missed_a_frame() {
        let (mut s, mut sink, i) = active(&cfg());
        for k in i..i + 3 {
            let p = pred(k, 0);
            s.on_prediction(arrival(&p), &p, &mut sink.f());
            s.on_prediction(arrival(&p) + MS, &standby(&p), &mut sink.f());
        }
        sink.take();
        // The active predictor dies: frame i+3 comes from the standby only. Held for one frame
        // period, then taken (flagged STANDBY).
        let p = pred(i + 3, 0);
        let t = arrival(&p);
        s.on_prediction(t, &standby(&p), &mut sink.f());
        assert!(acted_by(&sink.take()).is_empty(), "taken before the grace");
        assert_eq!(s.next_deadline(), Some(t + STANDBY_GRACE_NS));
        s.poll(t + STANDBY_GRACE_NS - 1, &mut sink.f());
        assert!(acted_by(&sink.take()).is_empty());
        s.poll(t + STANDBY_GRACE_NS, &mut sink.f());
        assert_eq!(acted_by(&sink.take()), vec![(i + 3, 9, true)]);
        assert_eq!(s.counters().failovers, 1);
        // From now on the standby is followed at once, a swing onset included.
        let q = pred(i + 4, event::SWING_ONSET_RIGHT);
        s.on_prediction(arrival(&q), &standby(&q), &mut sink.f());
        assert_eq!(acted_by(&sink.take()), vec![(i + 4, 9, true)]);
        assert_eq!(s.pending(), 1);
        assert_eq!(s.state(), State::Active);
        // The dead predictor's last prediction, arriving late, is a duplicate: never two.
        let late = pred(i + 4, event::SWING_ONSET_RIGHT);
        s.on_prediction(arrival(&q) + 2 * MS, &late, &mut sink.f());
        assert!(acted_by(&sink.take()).is_empty());
        assert_eq!(s.counters().duplicates, 1);
        assert_eq!(s.pending(), 1);
        // The supervisor promotes the standby: its predictions are active now, taken as any.
        let mut r = standby(&pred(i + 5, 0));
        r.role = role::ACTIVE;
        s.on_prediction(arrival(&r), &r, &mut sink.f());
        assert_eq!(acted_by(&sink.take()), vec![(i + 5, 9, false)]);
        assert_eq!(s.counters().standby_taken, 2);
    }

    #[test]
    fn the_standbys_next_frame_fails_over_a_held_one_at_once() {
        let (mut s, mut sink, i) = active(&cfg());
        let (p, q) = (pred(i, 0), pred(i + 1, 0));
        s.on_prediction(arrival(&p), &standby(&p), &mut sink.f());
        // The standby's next frame arrives before the held one's grace is over (it was late):
        // the active predictor is a whole frame behind, both are taken now, in order.
        s.on_prediction(arrival(&p) + 5 * MS, &standby(&q), &mut sink.f());
        assert_eq!(acted_by(&sink.take()), vec![(i, 9, true), (i + 1, 9, true)]);
        s.poll(arrival(&p) + 3 * STANDBY_GRACE_NS, &mut sink.f());
        assert!(acted_by(&sink.take()).is_empty());
    }

    #[test]
    fn with_the_active_and_the_standby_gone_nothing_is_taken_and_the_watchdog_stops() {
        let c = cfg();
        let (mut s, mut sink, i) = active(&c);
        let p = pred(i, 0);
        s.on_prediction(arrival(&p), &p, &mut sink.f());
        sink.take();
        s.poll(arrival(&p) + u64::from(c.watchdog_ms) * MS, &mut sink.f());
        let a = sink.take();
        assert!(acted_by(&a).is_empty());
        assert_eq!(stops(&a), vec![safe_reason::WATCHDOG]);
        assert_eq!(s.counters().standby_taken, 0);
    }

    #[test]
    fn shadow_predictions_are_ignored() {
        let (mut s, mut sink, i) = active(&cfg());
        let mut p = pred(i, event::SWING_ONSET_LEFT);
        p.role = role::SHADOW;
        s.on_prediction(arrival(&p), &p, &mut sink.f());
        assert_eq!(s.pending(), 0);
        assert_eq!(s.counters().shadow_ignored, 1);
        // The active prediction of the same frame still counts.
        p.role = role::ACTIVE;
        s.on_prediction(arrival(&p), &p, &mut sink.f());
        assert_eq!(s.pending(), 1);
    }

    #[test]
    fn stale_prediction_is_dropped() {
        let mut c = cfg();
        c.watchdog_ms = 1000; // this test holds predictions back
        let (mut s, mut sink, i) = active(&c);
        let p = pred(i, event::SWING_ONSET_LEFT);
        s.on_prediction(p.t_frame_ns + 151 * MS, &p, &mut sink.f());
        let a = sink.take();
        assert!(assists(&a).is_empty());
        let d = events(&a, actuator_event::DROPPED);
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].status, drop_reason::STALE);
        assert_eq!(d[0].frame_index, p.frame_index);
        assert_eq!(d[0].side, 0);
        assert_eq!(s.counters().stale, 1);
        assert_eq!(s.counters().dropped[drop_reason::STALE as usize], 1);
        assert_eq!(s.pending(), 0);
        // Exactly at the limit is still fresh.
        let p = pred(i + 1, event::SWING_ONSET_RIGHT);
        s.on_prediction(p.t_frame_ns + 150 * MS, &p, &mut sink.f());
        let a = sink.take();
        assert!(events(&a, actuator_event::DROPPED).is_empty());
        assert_eq!(
            assists(&a).len(),
            1,
            "t_send = t_frame + 120 ms has passed: sent late"
        );
    }

    #[test]
    fn late_but_tolerated_is_sent_at_once_with_late_flag() {
        let mut c = cfg();
        c.watchdog_ms = 1000;
        let (mut s, mut sink, i) = active(&c);
        let p = pred(i, event::SWING_ONSET_LEFT);
        let planned = p.t_target_ns - 80 * MS;
        let now = planned + 20 * MS; // arrives 140 ms after its frame: fresh, but late
        s.on_prediction(now, &p, &mut sink.f());
        let a = assists(&sink.take());
        assert_eq!(a.len(), 1);
        assert_ne!(a[0].flags & flags::LATE, 0);
        assert_eq!(a[0].t_send_planned_ns, planned);
        assert_eq!(s.counters().late, 1);
        assert_eq!(s.pending(), 0);
    }

    #[test]
    fn lateness_within_slack_is_on_time() {
        let (mut s, mut sink, i) = active(&cfg());
        let p = pred(i, event::SWING_ONSET_LEFT);
        s.on_prediction(arrival(&p), &p, &mut sink.f());
        let planned = p.t_target_ns - 80 * MS;
        s.poll(planned + MS / 2, &mut sink.f());
        let a = assists(&sink.take());
        assert_eq!(a[0].flags & flags::LATE, 0);
        assert_eq!(s.counters().late, 0);
    }

    #[test]
    fn too_late_is_dropped_not_sent() {
        let mut c = cfg();
        c.max_prediction_age_ms = 400; // so that the prediction is not stale first
        c.watchdog_ms = 1000;
        let (mut s, mut sink, i) = active(&c);
        let p = pred(i, event::SWING_ONSET_LEFT);
        let planned = p.t_target_ns - 80 * MS;
        s.on_prediction(planned + 41 * MS, &p, &mut sink.f());
        let a = sink.take();
        assert!(assists(&a).is_empty());
        let d = events(&a, actuator_event::DROPPED);
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].status, drop_reason::TOO_LATE);
        // A dropped assist does not count for the rate limit: the next onset goes out.
        let p2 = pred(i + 50, event::SWING_ONSET_LEFT);
        s.on_prediction(arrival(&p2), &p2, &mut sink.f());
        assert_eq!(s.pending(), 1);
    }

    #[test]
    fn planned_send_that_fires_too_late_is_dropped() {
        let mut c = cfg();
        c.watchdog_ms = 1000;
        let (mut s, mut sink, i) = active(&c);
        let p = pred(i, event::SWING_ONSET_LEFT);
        s.on_prediction(arrival(&p), &p, &mut sink.f());
        let planned = p.t_target_ns - 80 * MS;
        // The process stalled: woken 45 ms after the planned send.
        s.poll(planned + 45 * MS, &mut sink.f());
        let a = sink.take();
        assert!(assists(&a).is_empty());
        assert_eq!(
            events(&a, actuator_event::DROPPED)[0].status,
            drop_reason::TOO_LATE
        );
    }

    /// Feeds frames `range` (arrival 30 ms after each frame), polling at each arrival;
    /// `events_at` gives the events of some frames.
    fn stream(
        s: &mut Scheduler,
        range: std::ops::Range<u64>,
        events_at: &[(u64, u32)],
        out: &mut Vec<Action>,
    ) {
        for k in range {
            let ev = events_at
                .iter()
                .find(|(f, _)| *f == k)
                .map_or(0, |(_, e)| *e);
            let p = pred(k, ev);
            let now = arrival(&p);
            s.poll(now, &mut |a| out.push(a));
            s.on_prediction(now, &p, &mut |a| out.push(a));
        }
    }

    #[test]
    fn rate_limit_per_side() {
        let (mut s, _, i) = active(&cfg());
        let mut out = Vec::new();
        // Left at frame i; 300 ms later left and right (left is rate-limited); 400 ms after
        // the first, left again (allowed).
        let both = event::SWING_ONSET_LEFT | event::SWING_ONSET_RIGHT;
        let evs = [
            (i, event::SWING_ONSET_LEFT),
            (i + 30, both),
            (i + 40, event::SWING_ONSET_LEFT),
        ];
        stream(&mut s, i..i + 80, &evs, &mut out);
        let d = events(&out, actuator_event::DROPPED);
        assert_eq!(d.len(), 1, "{d:?}");
        assert_eq!(d[0].status, drop_reason::RATE_LIMIT);
        assert_eq!(d[0].side, 0);
        assert_eq!(d[0].frame_index, i + 30);
        let sent = assists(&out);
        let got: Vec<(u32, u64, u64)> = sent
            .iter()
            .map(|c| (c.side, c.frame_index, c.seq))
            .collect();
        assert_eq!(got, vec![(0, i, 1), (1, i + 30, 2), (0, i + 40, 3)]);
        assert_eq!(s.counters().dropped[drop_reason::RATE_LIMIT as usize], 1);
    }

    #[test]
    fn watchdog_stops_enters_safe_state_and_resumes_after_fresh_predictions() {
        let (mut s, mut sink, i) = active(&cfg());
        let p = pred(i, event::SWING_ONSET_LEFT);
        let t_arr = arrival(&p);
        s.on_prediction(t_arr, &p, &mut sink.f());
        // The planned send (t_frame + 120 ms) comes before the watchdog (arrival + 100 ms =
        // t_frame + 130 ms).
        let planned = p.t_target_ns - 80 * MS;
        let wd = t_arr + 100 * MS;
        assert!(planned < wd);
        assert_eq!(s.next_deadline(), Some(planned));
        s.poll(planned, &mut sink.f());
        assert_eq!(assists(&sink.take()).len(), 1);
        assert_eq!(s.next_deadline(), Some(wd));
        // Silence: no prediction after p.
        s.poll(wd - 1, &mut sink.f());
        assert!(sink.take().is_empty());
        s.poll(wd, &mut sink.f());
        let a = sink.take();
        assert_eq!(stops(&a), vec![safe_reason::WATCHDOG]);
        let ss = events(&a, actuator_event::SAFE_STATE);
        assert_eq!(ss.len(), 1);
        assert_eq!(ss[0].status, safe_reason::WATCHDOG);
        assert_eq!(
            s.state(),
            State::Safe {
                reason: safe_reason::WATCHDOG
            }
        );
        assert_eq!(s.next_deadline(), None);
        // Polling again does not STOP again.
        s.poll(wd + 100 * MS, &mut sink.f());
        assert!(sink.take().is_empty());
        // Fresh predictions resume after three of them; a stale one resets the count.
        let base = i + 60;
        let feed = |s: &mut Scheduler, k: u64, late: u64, sink: &mut Sink| {
            let p = pred(base + k, event::SWING_ONSET_RIGHT);
            s.on_prediction(p.t_frame_ns + late, &p, &mut sink.f());
        };
        feed(&mut s, 0, 30 * MS, &mut sink);
        feed(&mut s, 1, 30 * MS, &mut sink);
        feed(&mut s, 2, 300 * MS, &mut sink); // stale
        let a = sink.take();
        assert!(events(&a, actuator_event::RESUMED).is_empty());
        let drops: Vec<u32> = events(&a, actuator_event::DROPPED)
            .iter()
            .map(|e| e.status)
            .collect();
        assert_eq!(
            drops,
            vec![
                drop_reason::SAFE_STATE,
                drop_reason::SAFE_STATE,
                drop_reason::STALE
            ]
        );
        feed(&mut s, 33, 30 * MS, &mut sink);
        feed(&mut s, 34, 30 * MS, &mut sink);
        assert!(events(&sink.take(), actuator_event::RESUMED).is_empty());
        feed(&mut s, 35, 30 * MS, &mut sink);
        let a = sink.take();
        let res = events(&a, actuator_event::RESUMED);
        assert_eq!(res.len(), 1);
        assert_eq!(res[0].status, safe_reason::WATCHDOG);
        assert_eq!(s.state(), State::Active);
        // The prediction that completed the count is acted on.
        assert_eq!(s.pending(), 1);
        assert_eq!(s.counters().safe_entries[safe_reason::WATCHDOG as usize], 1);
        assert_eq!(s.counters().resumes, 2); // startup + watchdog
    }

    #[test]
    fn watchdog_cancels_planned_sends() {
        let mut c = cfg();
        c.t_dr_ms = 0; // send at the onset itself, 170 ms after arrival
        let (mut s, mut sink, i) = active(&c);
        let p = pred(i, event::SWING_ONSET_LEFT);
        let t_arr = arrival(&p);
        s.on_prediction(t_arr, &p, &mut sink.f());
        assert_eq!(s.next_deadline(), Some(t_arr + 100 * MS), "watchdog first");
        s.poll(t_arr + 100 * MS, &mut sink.f());
        let a = sink.take();
        assert!(assists(&a).is_empty());
        assert_eq!(stops(&a), vec![safe_reason::WATCHDOG]);
        let d = events(&a, actuator_event::DROPPED);
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].status, drop_reason::SAFE_STATE);
        assert_eq!(d[0].frame_index, p.frame_index);
        assert_eq!(s.pending(), 0);
        s.poll(p.t_target_ns, &mut sink.f());
        assert!(assists(&sink.take()).is_empty());
    }

    #[test]
    fn late_prediction_after_silence_enters_safe_state_first() {
        let (mut s, mut sink, i) = active(&cfg());
        // The next prediction arrives 150 ms after the previous one without any poll between.
        let p = pred(i + 15, event::SWING_ONSET_LEFT);
        s.on_prediction(arrival(&p), &p, &mut sink.f());
        let a = sink.take();
        assert_eq!(stops(&a), vec![safe_reason::WATCHDOG]);
        assert_eq!(
            events(&a, actuator_event::DROPPED)[0].status,
            drop_reason::SAFE_STATE
        );
    }

    #[test]
    fn estop_latches_until_cleared() {
        let (mut s, mut sink, i) = active(&cfg());
        let p = pred(i, event::SWING_ONSET_LEFT);
        s.on_prediction(arrival(&p), &p, &mut sink.f());
        s.estop(arrival(&p) + MS, &mut sink.f());
        let a = sink.take();
        assert_eq!(stops(&a), vec![safe_reason::ESTOP]);
        assert_eq!(
            events(&a, actuator_event::DROPPED).len(),
            1,
            "planned one cancelled"
        );
        assert_eq!(
            s.state(),
            State::Latched {
                reason: safe_reason::ESTOP
            }
        );
        // Fresh predictions do not resume a latched e-stop.
        for k in 1..10 {
            let q = pred(i + k, 0);
            s.on_prediction(arrival(&q), &q, &mut sink.f());
        }
        assert!(events(&sink.take(), actuator_event::RESUMED).is_empty());
        assert!(s.clear_estop());
        assert!(!s.clear_estop());
        for k in 10..13 {
            let q = pred(i + k, 0);
            s.on_prediction(arrival(&q), &q, &mut sink.f());
        }
        assert_eq!(events(&sink.take(), actuator_event::RESUMED).len(), 1);
        assert_eq!(s.state(), State::Active);
    }

    #[test]
    fn shutdown_stops_and_nothing_follows() {
        let (mut s, mut sink, i) = active(&cfg());
        let p = pred(i, event::SWING_ONSET_LEFT);
        s.on_prediction(arrival(&p), &p, &mut sink.f());
        s.shutdown(arrival(&p) + MS, &mut sink.f());
        let a = sink.take();
        assert_eq!(stops(&a), vec![safe_reason::SHUTDOWN]);
        assert_eq!(s.pending(), 0);
        s.estop(arrival(&p) + 2 * MS, &mut sink.f());
        assert!(!s.clear_estop());
        for k in 1..10 {
            let q = pred(i + k, event::SWING_ONSET_RIGHT);
            s.on_prediction(arrival(&q), &q, &mut sink.f());
            s.poll(q.t_target_ns, &mut sink.f());
        }
        let a = sink.take();
        assert!(assists(&a).is_empty());
        assert!(stops(&a).is_empty());
    }

    #[test]
    fn implausible_target_is_refused() {
        let (mut s, mut sink, i) = active(&cfg());
        let mut p = pred(i, event::SWING_ONSET_LEFT);
        p.t_target_ns = p.t_frame_ns + 10_000 * MS;
        s.on_prediction(arrival(&p), &p, &mut sink.f());
        let d = events(&sink.take(), actuator_event::DROPPED);
        assert_eq!(d[0].status, extra_drop_reason::INVALID_TARGET);
        assert_eq!(s.pending(), 0);
    }

    #[test]
    fn measured_t_dr_is_used_only_when_enabled() {
        let mut s = Scheduler::new(&cfg()).unwrap();
        s.set_measured_t_dr_ns(50 * MS);
        assert_eq!(s.t_dr_ns(), 80 * MS);
        let mut c = cfg();
        c.adapt_t_dr = true;
        c.watchdog_ms = 1000;
        let (mut s, mut sink, i) = active(&c);
        s.set_measured_t_dr_ns(50 * MS);
        let p = pred(i, event::SWING_ONSET_LEFT);
        s.on_prediction(arrival(&p), &p, &mut sink.f());
        assert_eq!(s.next_deadline(), Some(p.t_target_ns - 50 * MS));
        s.set_measured_t_dr_ns(10_000 * MS);
        assert_eq!(s.t_dr_ns(), 300 * MS, "min_interval − duration");
        c.min_interval_ms = 1_000;
        let mut s = Scheduler::new(&c).unwrap();
        s.set_measured_t_dr_ns(10_000 * MS);
        assert_eq!(s.t_dr_ns(), u64::from(HARD_MAX_T_DR_MS) * MS);
    }

    #[test]
    fn probe_flags_are_carried_and_invalid_config_refused() {
        let (mut s, mut sink, i) = active(&cfg());
        let mut p = pred(i, event::SWING_ONSET_LEFT);
        p.flags = flags::PROBE | flags::LATE;
        s.on_prediction(arrival(&p), &p, &mut sink.f());
        s.poll(p.t_target_ns - 80 * MS, &mut sink.f());
        let a = assists(&sink.take());
        assert_eq!(a[0].flags, flags::PROBE);
        let mut c = cfg();
        c.intensity = 2.0;
        assert!(Scheduler::new(&c).is_err());
    }

    #[test]
    fn no_assist_from_a_frame_stamped_in_the_future() {
        // Regression: the age was `now.saturating_sub(t_frame)`, 0 for a frame from the
        // future, so such a frame counted as the freshest of all.
        let (mut s, mut sink, i) = active(&cfg());
        let p = pred(i, event::SWING_ONSET_LEFT);
        s.on_prediction(p.t_frame_ns - MS, &p, &mut sink.f());
        s.poll(p.t_target_ns, &mut sink.f());
        let a = sink.take();
        assert!(assists(&a).is_empty(), "{a:?}");
        assert_eq!(
            events(&a, actuator_event::DROPPED)[0].status,
            drop_reason::STALE
        );
        assert_eq!(s.counters().future, 1);
        let acted = events(&a, actuator_event::ACTED);
        assert_eq!(
            acted[0].status & acted::FRESH,
            0,
            "it does not feed the watchdog"
        );
    }

    #[test]
    fn no_assist_from_a_target_beyond_the_horizon() {
        let (mut s, mut sink, i) = active(&cfg());
        let mut p = pred(i, event::SWING_ONSET_LEFT);
        // 21 frames ahead from a model that predicts 20.
        p.t_target_ns = p.t_frame_ns + 21 * FRAME_PERIOD_NS;
        s.on_prediction(arrival(&p), &p, &mut sink.f());
        assert_eq!(s.pending(), 0);
        let a = sink.take();
        assert!(assists(&a).is_empty(), "{a:?}");
        assert_eq!(
            events(&a, actuator_event::DROPPED)[0].status,
            extra_drop_reason::INVALID_TARGET
        );
        // Exactly the horizon is fine.
        let p = pred(i + 1, event::SWING_ONSET_RIGHT);
        s.on_prediction(arrival(&p), &p, &mut sink.f());
        assert_eq!(s.pending(), 1);
    }

    #[test]
    fn the_age_check_is_repeated_when_the_command_fires() {
        // With the widest lateness tolerance, a stall between planning and sending must not
        // turn data older than the age limit (plus the planned wait) into torque.
        let mut c = cfg();
        c.late_tolerance_ms = 200;
        c.late_slack_ms = 2;
        c.watchdog_ms = 1000;
        let (mut s, mut sink, i) = active(&c);
        let p = pred(i, event::SWING_ONSET_LEFT);
        s.on_prediction(arrival(&p), &p, &mut sink.f());
        let planned = p.t_target_ns - 80 * MS; // t_frame + 120 ms, waited 90 ms
        // Woken 130 ms late: age 250 ms > 150 + 90, lateness 130 ms < 200.
        s.poll(planned + 130 * MS, &mut sink.f());
        let a = sink.take();
        assert!(assists(&a).is_empty(), "{a:?}");
        assert_eq!(
            events(&a, actuator_event::DROPPED)[0].status,
            drop_reason::STALE
        );
        // 110 ms late: age 230 ms ≤ 240, sent (LATE).
        let p = pred(i + 50, event::SWING_ONSET_LEFT);
        s.on_prediction(arrival(&p), &p, &mut sink.f());
        s.poll(p.t_target_ns - 80 * MS + 110 * MS, &mut sink.f());
        let a = assists(&sink.take());
        assert_eq!(a.len(), 1);
        assert_ne!(a[0].flags & flags::LATE, 0);
    }
}
