//! The fixed-size sample structs exchanged over shared memory.
//!
//! Rules every type here follows:
//! * `#[repr(C)]`, `bytemuck::Pod` (no padding the compiler could invent: explicit `_pad`
//!   fields), iceoryx2 `ZeroCopySend`, no pointers;
//! * a `#[type_name("exo::<Name>.v<N>")]` that is bumped whenever the layout changes, so a process
//!   built against an old layout is refused by iceoryx2 (`IncompatibleTypes`) instead of reading
//!   garbage;
//! * a compile-time check of its size and of the offset of its last field (the `layout!` block at
//!   the end of this file). Changing a struct without bumping both fails the build.
//!
//! Times are CLOCK_MONOTONIC nanoseconds of the host (`t_*_ns`), except `device_time_ns` and
//! `t_board_ns`, which are the sensor's or the board's own clock.

use bytemuck::{Pod, Zeroable};
use iceoryx2::prelude::ZeroCopySend;

/// Capacity for IMUs per frame (the paper uses m = 2, one per shank).
pub const MAX_IMUS: usize = 4;
/// Capacity for force cells per foot (the paper uses k = 3: heel, mid, toe).
pub const MAX_CELLS: usize = 4;
/// Two feet, always.
pub const FEET: usize = 2;
/// Acceleration x, y, z (m/s²) then angular velocity x, y, z (rad/s).
pub const IMU_CHANNELS: usize = 6;
/// The frame grid of the resampler: 100 Hz.
pub const FRAME_PERIOD_NS: u64 = 10_000_000;

/// Fixed slot of each force cell in `force[foot][slot]`. A foot may have any subset of these that
/// includes [`cell::TOE`]; which slots carry data is told by a validity mask.
pub mod cell {
    pub const HEEL: usize = 0;
    pub const MID: usize = 1;
    pub const TOE: usize = 2;
    /// A fourth cell for insoles with more areas (for example a lateral forefoot cell).
    pub const AUX: usize = 3;
    /// Names used in dataset headers and reports, by slot.
    pub const NAMES: [&str; super::MAX_CELLS] = ["heel", "mid", "toe", "aux"];
}

/// Foot / side index: 0 = left, 1 = right.
pub mod side {
    pub const LEFT: u32 = 0;
    pub const RIGHT: u32 = 1;
    pub const NAMES: [&str; super::FEET] = ["left", "right"];
}

/// Bits of the `flags` field that several payloads carry.
pub mod flags {
    /// A marked sample injected by `latency-probe --active`; it flows through every stage and
    /// is timed end to end.
    pub const PROBE: u32 = 1 << 0;
    /// The data come from a replayed recording or dataset.
    pub const REPLAY: u32 = 1 << 1;
    /// The data come from the built-in simulated subject.
    pub const SIMULATED: u32 = 1 << 2;
    /// At least one IMU value of this frame was held or extrapolated across a gap.
    pub const GAP: u32 = 1 << 3;
    /// Assist command: sent after its planned send time (late, counted).
    pub const LATE: u32 = 1 << 4;
    /// Prediction: the predictor does not trust its inputs (an IMU does not sit the way the
    /// model expects: upside down, reversed, still settling after a start, or not yet
    /// confirmed by the swing after joining a running session). The actuator never assists on
    /// it.
    pub const UNTRUSTED: u32 = 1 << 5;
    /// Prediction: trusted, and not only by the start-of-session grace: the swing has shown
    /// every IMU whose swing sign the model knows the right way round (or there is nothing to
    /// confirm). A swap waits for its candidate only while the active predictor's trust is
    /// proven this way.
    pub const CONFIRMED: u32 = 1 << 6;
}

/// Where the samples of a frame came from (`Frame::source`).
pub mod source {
    pub const SIMULATED: u32 = 1;
    pub const REPLAY: u32 = 2;
    pub const HARDWARE: u32 = 3;
}

/// One IMU sample at the sensor's native rate (1000 Hz for the simulated TSND151).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable, ZeroCopySend)]
#[type_name("exo::ImuSample.v1")]
pub struct ImuSample {
    /// Per-sensor sequence number, +1 per sample; a jump is a dropout.
    pub seq: u64,
    /// The sensor's own clock, ns.
    pub device_time_ns: u64,
    /// Estimated host time of the measurement (device clock mapped to the host clock).
    pub t_meas_ns: u64,
    /// Host time the bytes were received.
    pub t_recv_ns: u64,
    /// Host time `acquire` published the sample (last write before send).
    pub t_pub_ns: u64,
    /// IMU site index: the position of this sensor in the model's input order.
    pub sensor: u32,
    /// [`flags`] bits.
    pub flags: u32,
    /// Acceleration including gravity, m/s².
    pub acc: [f32; 3],
    /// Angular velocity, rad/s.
    pub gyr: [f32; 3],
}

/// One insole sample at its native rate (200 Hz).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable, ZeroCopySend)]
#[type_name("exo::PlantarSample.v1")]
pub struct PlantarSample {
    pub seq: u64,
    pub device_time_ns: u64,
    pub t_meas_ns: u64,
    pub t_recv_ns: u64,
    pub t_pub_ns: u64,
    /// [`side`] index.
    pub foot: u32,
    /// Bit `slot` set when `force[slot]` holds a valid reading (see [`cell`]).
    pub valid_mask: u32,
    pub flags: u32,
    pub _pad: u32,
    /// Normal force per cell, N.
    pub force: [f32; MAX_CELLS],
}

/// One 100 Hz frame: all IMUs and (when insoles are worn) the measured forces at one grid time.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable, ZeroCopySend)]
#[type_name("exo::Frame.v1")]
pub struct Frame {
    /// Grid index: `t_frame_ns / FRAME_PERIOD_NS`.
    pub index: u64,
    /// Grid time the values are interpolated at (host clock, measurement time).
    pub t_frame_ns: u64,
    /// Receipt time of the raw sample that completed this frame.
    pub t_in_ns: u64,
    /// Host time `resample` published the frame.
    pub t_pub_ns: u64,
    /// Sequence number of the raw sample that completed this frame.
    pub trigger_seq: u64,
    /// Measurement time of the raw sample that completed this frame.
    pub t_trigger_meas_ns: u64,
    /// Sensor index of that sample (IMU site; insoles are `0x100 + foot`).
    pub trigger_sensor: u32,
    /// Number of IMUs `m` in use (`imu[..n_imus]`).
    pub n_imus: u32,
    /// Bit i: IMU i was bracketed by real samples (clear: held across a gap).
    pub imu_valid: u32,
    /// Bit `foot * MAX_CELLS + slot`: measured force present.
    pub force_valid: u32,
    /// [`flags`] bits.
    pub flags: u32,
    /// [`source`] value.
    pub source: u32,
    /// Per IMU: acc x y z (m/s²), gyr x y z (rad/s).
    pub imu: [[f32; IMU_CHANNELS]; MAX_IMUS],
    /// Measured force per foot and cell slot, N (valid where `force_valid` says so).
    pub force: [[f32; MAX_CELLS]; FEET],
}

impl Frame {
    /// Whether the measured force of `foot`, `slot` is present.
    pub fn has_force(&self, foot: usize, slot: usize) -> bool {
        self.force_valid & (1 << (foot * MAX_CELLS + slot)) != 0
    }
}

/// Gait phase of one foot (`Prediction::phase`).
pub mod phase {
    /// Not yet known (warming up).
    pub const UNKNOWN: u32 = 0;
    /// Heel strike: load rising, heel dominant.
    pub const HEEL_STRIKE: u32 = 1;
    /// Support / stance: load spread over the cells (also quiet standing).
    pub const SUPPORT: u32 = 2;
    /// Toe-off: toe dominant, push-off.
    pub const TOE_OFF: u32 = 3;
    /// Swing: foot unloaded.
    pub const SWING: u32 = 4;
    pub const NAMES: [&str; 5] = ["unknown", "heel-strike", "support", "toe-off", "swing"];
}

/// Role of a predictor instance (`Prediction::role`).
pub mod role {
    /// Its predictions are acted on.
    pub const ACTIVE: u32 = 0;
    /// Published for comparison only (live swap warm-up).
    pub const SHADOW: u32 = 1;
    /// Hot standby: the same model as the active predictor, warm. The actuator acts on a
    /// standby prediction only for a frame whose active prediction is missing one frame period
    /// after the standby's arrived (and never on two predictions of one frame).
    pub const STANDBY: u32 = 2;
}

/// Bits of `Prediction::events`.
pub mod event {
    /// Left foot enters swing at `t_target_ns` (assist timing).
    pub const SWING_ONSET_LEFT: u32 = 1 << 0;
    /// Right foot enters swing at `t_target_ns`.
    pub const SWING_ONSET_RIGHT: u32 = 1 << 1;
    /// Left heel strike at `t_target_ns`.
    pub const HEEL_STRIKE_LEFT: u32 = 1 << 2;
    /// Right heel strike at `t_target_ns`.
    pub const HEEL_STRIKE_RIGHT: u32 = 1 << 3;

    pub fn swing_onset(foot: usize) -> u32 {
        1 << foot
    }
}

/// The predicted plantar force `s` frames after a frame, with the phase derived from it.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable, ZeroCopySend)]
#[type_name("exo::Prediction.v2")]
pub struct Prediction {
    /// Index of the last input frame.
    pub frame_index: u64,
    /// Time of the last input frame.
    pub t_frame_ns: u64,
    /// Time the prediction is for: `t_frame_ns + horizon * FRAME_PERIOD_NS`.
    pub t_target_ns: u64,
    /// Instance id of the predictor process that made it (unique per start).
    pub predictor_id: u64,
    /// Fingerprint of the model file.
    pub model_id: u64,
    /// Host time the input frame was received.
    pub t_in_ns: u64,
    /// Host time the prediction was published.
    pub t_pub_ns: u64,
    /// Time spent computing the network, ns (`t_dc` without the transport).
    pub compute_ns: u64,
    /// Prediction horizon `s`, in frames.
    pub horizon: u32,
    /// [`role`] value.
    pub role: u32,
    /// [`flags`] bits copied from the frame.
    pub flags: u32,
    /// Bit `foot * MAX_CELLS + slot`: this cell is an output of the model.
    pub force_mask: u32,
    /// [`phase`] per foot at `t_target_ns`.
    pub phase: [u32; FEET],
    /// [`event`] bits: transitions that happen at `t_target_ns`.
    pub events: u32,
    pub _pad: u32,
    /// Predicted force per foot and cell slot, N.
    pub force: [[f32; MAX_CELLS]; FEET],
}

/// A command the actuator sent to the board.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable, ZeroCopySend)]
#[type_name("exo::AssistCommand.v1")]
pub struct AssistCommand {
    /// Command sequence number of this actuator instance.
    pub seq: u64,
    /// Frame whose prediction caused the command.
    pub frame_index: u64,
    /// Predictor instance that made that prediction.
    pub predictor_id: u64,
    /// When the motor should start (the predicted swing onset).
    pub t_assist_ns: u64,
    /// Planned send time: `t_assist_ns - t_dr`.
    pub t_send_planned_ns: u64,
    /// Host time the prediction was received by the actuator.
    pub t_in_ns: u64,
    /// Host time the command bytes were written to the board.
    pub t_written_ns: u64,
    /// Assist duration, ms.
    pub duration_ms: u32,
    /// [`side`] index.
    pub side: u32,
    /// Assist intensity, 0..=1 of the configured maximum torque.
    pub intensity: f32,
    /// [`flags`] bits ([`flags::LATE`]).
    pub flags: u32,
}

/// What the actuator and the board report (`ActuatorEvent::kind`).
pub mod actuator_event {
    /// Command written to the board.
    pub const SENT: u32 = 1;
    /// Board acknowledged the command.
    pub const ACKED: u32 = 2;
    /// Board reports the motor started.
    pub const STARTED: u32 = 3;
    /// Board reports the assist ended.
    pub const DONE: u32 = 4;
    /// Motors commanded to zero (shutdown, e-stop or watchdog).
    pub const STOPPED: u32 = 5;
    /// Predictions stopped: safe state entered (no assist until fresh predictions).
    pub const SAFE_STATE: u32 = 6;
    /// Fresh predictions after a safe state: assisting again.
    pub const RESUMED: u32 = 7;
    /// An assist was not sent (`status` tells why, see [`drop_reason`]).
    pub const DROPPED: u32 = 8;
    /// Board refused a command (`status` is the board's status code).
    pub const NACK: u32 = 9;
    /// A probe-marked prediction reached the actuator, which wrote a (harmless) TIME frame to
    /// the board at `t_host_ns`: the end of the chain for `latency-probe --active`.
    pub const PROBE_ECHO: u32 = 10;
    /// The actuator acted on this prediction (`frame_index`, `predictor_id`): the one prediction
    /// per frame the scheduler takes (active role, fresh, first for the frame). Published for
    /// observers (chaos, console) at 100 Hz.
    pub const ACTED: u32 = 11;
    /// The board acknowledged a STOP: the motors are zeroed. Published once per STOP the board
    /// ACKs (`status`: the [`stop_cause`] of the STOP). An operator's e-stop is "motors zeroed"
    /// only after this event.
    pub const STOP_ACKED: u32 = 12;
    /// The board reported a fault (`status`: the board's fault code): the actuator entered its
    /// safe state.
    pub const BOARD_FAULT: u32 = 13;
    /// The board reported a reset (its STATUS shows it): CONFIG is sent again before any assist.
    pub const BOARD_RESET: u32 = 14;
    pub const NAMES: [&str; 15] = [
        "?",
        "sent",
        "acked",
        "started",
        "done",
        "stopped",
        "safe-state",
        "resumed",
        "dropped",
        "nack",
        "probe-echo",
        "acted",
        "stop-acked",
        "board-fault",
        "board-reset",
    ];
}

/// Why a STOP was sent (`ActuatorEvent::status` of [`actuator_event::STOPPED`] and
/// [`actuator_event::STOP_ACKED`]).
pub mod stop_cause {
    /// Shutdown of the actuator (SIGTERM, error, panic, the supervisor's death).
    pub const SHUTDOWN: u32 = 1;
    /// The operator's e-stop (control state or local signal).
    pub const ESTOP: u32 = 2;
    /// The watchdog: predictions stopped or went stale.
    pub const WATCHDOG: u32 = 3;
    /// A board fault or reset.
    pub const BOARD: u32 = 4;
    /// The keep-alive of the safe and e-stop states.
    pub const KEEPALIVE: u32 = 5;
}

/// Why an assist was dropped (`ActuatorEvent::status` with `kind == DROPPED`).
pub mod drop_reason {
    /// The prediction was older than the configured limit when it arrived.
    pub const STALE: u32 = 1;
    /// The planned send time had passed by more than the late tolerance.
    pub const TOO_LATE: u32 = 2;
    /// Closer to the previous assist on that side than the minimum interval.
    pub const RATE_LIMIT: u32 = 3;
    /// The actuator is in its safe state or e-stopped.
    pub const SAFE_STATE: u32 = 4;
}

/// An event of the actuator or of the board.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable, ZeroCopySend)]
#[type_name("exo::ActuatorEvent.v2")]
pub struct ActuatorEvent {
    /// Command the event belongs to (0 when none).
    pub cmd_seq: u64,
    /// Frame of the command (0 when none).
    pub frame_index: u64,
    /// Host time the event happened or its report was read.
    pub t_host_ns: u64,
    /// Board clock at the event (0 when the host made the event).
    pub t_board_ns: u64,
    /// Board time mapped onto the host clock (0 when unknown).
    pub t_board_host_ns: u64,
    /// [`actuator_event`] kind.
    pub kind: u32,
    /// [`side`] index (or `u32::MAX` for both / none).
    pub side: u32,
    /// Kind-specific status ([`drop_reason`] for drops, board status for NACK).
    pub status: u32,
    pub _pad: u32,
    /// Predictor whose prediction the event stems from (0 when none). v2.
    pub predictor_id: u64,
}

/// The supervisor's control state, published on [`crate::topics::CONTROL`] (history 1: a
/// process that starts later reads the latest state at once). Each message replaces the
/// previous one.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable, ZeroCopySend)]
#[type_name("exo::Control.v1")]
pub struct Control {
    /// Increments with every message of one supervisor.
    pub seq: u64,
    /// When the supervisor published it (CLOCK_MONOTONIC ns). A predictor ignores handovers
    /// published before it started (they concern its predecessors).
    pub t_ns: u64,
    /// Handover: the first frame index for which the predictor `active_pid` is the active one
    /// and every other predictor is a shadow (0: no handover in this message).
    pub from_frame: u64,
    /// Handover: process id of the predictor that becomes active at `from_frame`.
    pub active_pid: u32,
    /// 1: emergency stop latched — motors zero, no assist until it is cleared.
    pub estop: u32,
}

/// The versioned type name a payload travels under (its `#[type_name]`).
pub fn type_name_of<T: ZeroCopySend>() -> &'static str {
    // SAFETY: reading the name has no precondition; the trait marks it unsafe only because
    // implementing it wrongly would break layout guarantees.
    unsafe { <T as ZeroCopySend>::type_name() }
}

/// A request of `latency-probe --active`: mark the next raw sample `acquire` publishes with
/// [`flags::PROBE`], so it can be timed through every stage to the board.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable, ZeroCopySend)]
#[type_name("exo::ProbeRequest.v1")]
pub struct ProbeRequest {
    pub id: u64,
    /// Host time the probe sent the request.
    pub t_request_ns: u64,
}

/// The versioned type name: size and the offset of the last field. A layout change must
/// update these and bump the `type_name` version.
macro_rules! layout {
    ($t:ty, size $size:expr, $field:ident at $off:expr) => {
        const _: () = assert!(core::mem::size_of::<$t>() == $size);
        const _: () = assert!(core::mem::offset_of!($t, $field) == $off);
        const _: () = assert!(core::mem::align_of::<$t>() == 8);
    };
}
layout!(ImuSample, size 72, gyr at 60);
layout!(PlantarSample, size 72, force at 56);
layout!(Frame, size 200, force at 168);
layout!(Prediction, size 128, force at 96);
layout!(AssistCommand, size 72, flags at 68);
layout!(ActuatorEvent, size 64, predictor_id at 56);
layout!(Control, size 32, estop at 28);
layout!(ProbeRequest, size 16, t_request_ns at 8);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zeroed_payloads_are_valid() {
        let f: Frame = Zeroable::zeroed();
        assert_eq!(f.index, 0);
        assert!(!f.has_force(0, cell::TOE));
        let mut f = f;
        f.force_valid = 1 << (MAX_CELLS + cell::TOE);
        assert!(f.has_force(1, cell::TOE));
        assert!(!f.has_force(0, cell::TOE));
    }

    #[test]
    fn type_names_are_versioned() {
        assert_eq!(type_name_of::<ImuSample>(), "exo::ImuSample.v1");
        assert_eq!(type_name_of::<Frame>(), "exo::Frame.v1");
    }

    #[test]
    fn payloads_roundtrip_through_bytes() {
        let mut p: Prediction = Zeroable::zeroed();
        p.frame_index = 42;
        p.force[1][cell::TOE] = 123.5;
        let bytes = bytemuck::bytes_of(&p).to_vec();
        let q: Prediction = bytemuck::pod_read_unaligned(&bytes);
        assert_eq!(p, q);
    }
}
