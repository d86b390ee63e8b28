//! A software model of the motor board on a pseudo-terminal.
//!
//! [`Emulator::spawn`] creates a pty pair; the emulator thread ([`exo_shared::pty`]) owns the
//! master side and
//! implements the board end of `docs/board-protocol.md`, and the host opens the returned slave
//! path with the ordinary serial driver, exactly like `/dev/ttyUSB0`. The emulator:
//!
//! * ACKs every frame with a valid CRC, with its own clock: host CLOCK_MONOTONIC minus a fixed
//!   offset, in wrapping µs, so the host really has to estimate the offset from TIME round trips;
//! * starts the motor of an ASSIST `t_dr` after the frame arrived (STARTED), stops it after the
//!   duration (DONE), honours STOP at once, and refuses what is out of range (RANGE), overlapping
//!   (BUSY) or malformed (UNKNOWN_TYPE, BAD_LEN);
//! * enforces its watchdog: no valid frame for `watchdog_ms` → torque zero, state STOPPED with
//!   fault bit WATCHDOG until the next valid frame;
//! * sends STATUS at 10 Hz;
//! * injects faults for tests ([`Faults`]: drop or corrupt received bytes, prepend garbage to
//!   sent frames; [`EmulatorHandle::inject_tx`] for arbitrary bytes);
//! * keeps a motor log (host time, board time, side, torque) that tests read with
//!   [`EmulatorHandle::motor_log`].
//!
//! A pty has no baud timing; the link delay is part of the configured response time `t_dr`.
//! The handle stops the thread (torque zero) when dropped.

use std::collections::VecDeque;
use std::io::Write;
use std::sync::Arc;
use std::time::Duration;

use serialport::{SerialPort, TTYPort};

use exo_shared::clock;
use exo_shared::pty::{self, PtyError};

use crate::protocol::{
    self, Ack, Assist, BoardConfig, Decoder, DecoderStats, Message, MotorEvent, RawFrame, Status,
    assist_flags, board_state, fault_bits, msg_type, side_mask, status,
};

/// Fault injection (0 = off for every field).
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Faults {
    /// Drop every Nth byte received from the host.
    pub rx_drop_every: u32,
    /// Flip bit 4 of every Nth byte received from the host.
    pub rx_flip_every: u32,
    /// Send garbage (including a false sync word) before every Nth frame to the host.
    pub tx_garbage_every: u32,
}

/// Settings of the emulated board.
#[derive(Debug, Clone)]
pub struct EmulatorConfig {
    /// Response time: ASSIST arrival → motor start.
    pub t_dr: Duration,
    /// Board clock = host CLOCK_MONOTONIC − this (ns). `None`: the spawn time minus 1 s, so the
    /// board clock starts near 1 s.
    pub board_clock_offset_ns: Option<u64>,
    /// Watchdog until a CONFIG sets another.
    pub watchdog_ms: u16,
    /// Limits until a CONFIG sets others.
    pub max_intensity_permille: u16,
    pub max_duration_ms: u16,
    /// The largest `max_duration_ms` a CONFIG may set.
    pub hard_max_duration_ms: u16,
    /// STATUS period.
    pub status_interval: Duration,
    pub battery_mv: u16,
    pub faults: Faults,
}

impl Default for EmulatorConfig {
    fn default() -> Self {
        Self {
            t_dr: Duration::from_millis(80),
            board_clock_offset_ns: None,
            watchdog_ms: 250,
            max_intensity_permille: 1000,
            max_duration_ms: 400,
            hard_max_duration_ms: 1000,
            status_interval: Duration::from_millis(100),
            battery_mv: 24_000,
            faults: Faults::default(),
        }
    }
}

/// One change of a motor's torque.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MotorSample {
    /// Host CLOCK_MONOTONIC of the change.
    pub t_host_ns: u64,
    /// Board clock of the change, µs (not wrapped).
    pub t_board_us: u64,
    /// 0 = left, 1 = right.
    pub side: usize,
    /// Torque, per-mille of the maximum (0 = off).
    pub torque_permille: u16,
    /// SEQ of the ASSIST that caused it (0 for stops).
    pub seq: u8,
}

/// Counters of the emulator.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct EmulatorStats {
    /// Frames with a valid CRC.
    pub frames_rx: u64,
    pub decoder: DecoderStats,
    pub acks_ok: u64,
    pub acks_refused: u64,
    pub assists_accepted: u64,
    pub started: u64,
    pub done: u64,
    pub stops: u64,
    pub configs: u64,
    pub watchdog_trips: u64,
    /// Resets through [`EmulatorHandle::reset`].
    pub resets: u64,
    pub status_sent: u64,
    pub rx_bytes_dropped: u64,
    pub rx_bytes_flipped: u64,
    pub tx_garbage_bytes: u64,
    pub tx_errors: u64,
}

/// The board's state as the host would see it in STATUS, plus the torques.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct BoardSnapshot {
    pub state: u8,
    pub faults: u8,
    pub torque_permille: [u16; 2],
    pub watchdog_ms: u16,
    pub max_intensity_permille: u16,
    pub max_duration_ms: u16,
}

/// Why the emulator could not start.
#[derive(Debug, thiserror::Error)]
pub enum EmulatorError {
    #[error(transparent)]
    Pty(#[from] PtyError),
}

/// Motor-log entries kept (the oldest are dropped beyond this).
pub const MOTOR_LOG_CAP: usize = 65_536;

#[derive(Default)]
struct Inner {
    log: VecDeque<MotorSample>,
    /// Host times STOP frames arrived.
    stop_log: VecDeque<u64>,
    stats: EmulatorStats,
    faults: Faults,
    inject: Vec<u8>,
    latched_faults: u8,
    /// A reset requested through the handle, not yet carried out by the board thread.
    reset: bool,
    snapshot: BoardSnapshot,
}

/// What the emulator thread and its handle share.
type Shared = pty::State<Inner>;

/// Entry point: see [`Emulator::spawn`].
pub struct Emulator;

impl Emulator {
    /// Starts an emulated board. Returns its handle and the pty slave path the host opens.
    pub fn spawn(config: EmulatorConfig) -> Result<(EmulatorHandle, String), EmulatorError> {
        let (master, slave, path) = pty::pair()?;
        let offset_ns = config
            .board_clock_offset_ns
            .unwrap_or_else(|| clock::now_ns().saturating_sub(1_000_000_000));
        let shared = Arc::new(pty::State::new(Inner {
            faults: config.faults,
            ..Inner::default()
        }));
        let board = Board::new(config, offset_ns, master, slave, shared.clone());
        let thread = pty::Thread::spawn("board-emulator", board)?;
        Ok((
            EmulatorHandle {
                shared,
                thread,
                slave_path: path.clone(),
                offset_ns,
            },
            path,
        ))
    }
}

/// Controls a running emulator; stops it (torque zero) when dropped.
pub struct EmulatorHandle {
    shared: Arc<Shared>,
    thread: pty::Thread,
    slave_path: String,
    offset_ns: u64,
}

impl EmulatorHandle {
    /// The pty slave the host opens.
    pub fn slave_path(&self) -> &str {
        &self.slave_path
    }

    /// Board clock = host clock − this (ns).
    pub fn board_clock_offset_ns(&self) -> u64 {
        self.offset_ns
    }

    /// The torque changes so far (the last [`MOTOR_LOG_CAP`]), oldest first.
    pub fn motor_log(&self) -> Vec<MotorSample> {
        self.shared.lock().log.iter().copied().collect()
    }

    /// Host times (CLOCK_MONOTONIC ns) at which valid STOP frames arrived (the last
    /// [`MOTOR_LOG_CAP`]), oldest first: the STOPs of the motor log, including those that found
    /// the torque already zero.
    pub fn stop_log(&self) -> Vec<u64> {
        self.shared.lock().stop_log.iter().copied().collect()
    }

    pub fn stats(&self) -> EmulatorStats {
        self.shared.lock().stats
    }

    pub fn snapshot(&self) -> BoardSnapshot {
        self.shared.lock().snapshot
    }

    /// Replaces the fault injection settings.
    pub fn set_faults(&self, faults: Faults) {
        self.shared.lock().faults = faults;
    }

    /// Sends these bytes to the host as they are (garbage, truncated frames…).
    pub fn inject_tx(&self, bytes: &[u8]) {
        self.shared.lock().inject.extend_from_slice(bytes);
    }

    /// Sets latched fault bits ([`fault_bits::LATCHED`]): the board then refuses assists
    /// (status FAULT) and zeroes torque. Zero clears them.
    pub fn set_latched_faults(&self, bits: u8) {
        self.shared.lock().latched_faults = bits & fault_bits::LATCHED;
    }

    /// Resets the board as a power glitch would: torque zero at once, pending assists gone,
    /// the firmware defaults back (watchdog, limits) and STATUS reporting
    /// [`fault_bits::UNCONFIGURED`] until the next accepted CONFIG. (The board clock keeps
    /// running: a real reset would restart it, which the host's clock sync does not model.)
    pub fn reset(&self) {
        self.shared.lock().reset = true;
    }

    /// Stops the emulator (torque zero) and waits for its thread.
    pub fn stop(mut self) {
        self.thread.stop();
    }

    /// Whether the thread is still running.
    pub fn is_running(&self) -> bool {
        self.thread.is_running()
    }
}

#[derive(Debug, Clone, Copy)]
struct SideAssist {
    seq: u8,
    intensity: u16,
    duration_ns: u64,
    start_ns: u64,
    /// Set once the motor runs.
    end_ns: Option<u64>,
}

impl pty::Device for Board {
    fn port(&mut self) -> &mut TTYPort {
        &mut self.master
    }

    /// Timers (assist starts and ends, the watchdog, STATUS), injected bytes, then what
    /// changed goes to the handle.
    fn tick(&mut self, now: u64) -> u64 {
        self.advance(now);
        self.flush_injected();
        self.publish();
        self.next_deadline()
    }

    fn on_bytes(&mut self, bytes: &[u8], t_ns: u64) {
        self.receive(bytes, t_ns);
    }

    /// Torque to zero when the emulator stops.
    fn finish(&mut self) {
        self.zero_all(clock::now_ns(), false);
        self.publish();
    }
}

struct Board {
    cfg: EmulatorConfig,
    offset_ns: u64,
    master: TTYPort,
    /// Held open so the master never sees EIO while the host has the slave closed.
    _slave: TTYPort,
    shared: Arc<Shared>,
    decoder: Decoder,
    tx_seq: u8,
    tx_frames: u64,
    rx_bytes: u64,
    watchdog_ms: u16,
    max_intensity: u16,
    max_duration: u16,
    sides: [Option<SideAssist>; 2],
    torque: [u16; 2],
    last_valid_ns: Option<u64>,
    watchdog_tripped: bool,
    stopped: bool,
    /// An accepted CONFIG since power-up or the last reset.
    configured: bool,
    next_status_ns: u64,
    stats: EmulatorStats,
}

const MS: u64 = 1_000_000;

impl Board {
    fn new(
        cfg: EmulatorConfig,
        offset_ns: u64,
        master: TTYPort,
        slave: TTYPort,
        shared: Arc<Shared>,
    ) -> Self {
        Self {
            watchdog_ms: cfg.watchdog_ms,
            max_intensity: cfg.max_intensity_permille,
            max_duration: cfg.max_duration_ms,
            cfg,
            offset_ns,
            master,
            _slave: slave,
            shared,
            decoder: Decoder::new(),
            tx_seq: 0,
            tx_frames: 0,
            rx_bytes: 0,
            sides: [None; 2],
            torque: [0; 2],
            last_valid_ns: None,
            watchdog_tripped: false,
            stopped: false,
            configured: false,
            next_status_ns: clock::now_ns(),
            stats: EmulatorStats::default(),
        }
    }

    fn board_us(&self, t_host_ns: u64) -> u64 {
        t_host_ns.saturating_sub(self.offset_ns) / 1_000
    }

    fn next_deadline(&self) -> u64 {
        let mut d = self.next_status_ns;
        for a in self.sides.iter().flatten() {
            d = d.min(a.end_ns.unwrap_or(a.start_ns));
        }
        if let Some(last) = self.last_valid_ns
            && !self.watchdog_tripped
        {
            d = d.min(last + u64::from(self.watchdog_ms) * MS);
        }
        d
    }

    fn latched(&self) -> u8 {
        self.shared.lock().latched_faults
    }

    fn faults(&self) -> u8 {
        let wd = if self.watchdog_tripped {
            fault_bits::WATCHDOG
        } else {
            0
        };
        let unconfigured = if self.configured {
            0
        } else {
            fault_bits::UNCONFIGURED
        };
        wd | unconfigured | self.latched()
    }

    /// Carries out a reset requested through the handle (§5 rule 5 of the protocol).
    fn reset_if_requested(&mut self, now: u64) {
        if !std::mem::take(&mut self.shared.lock().reset) {
            return;
        }
        // Power is gone: the torque drops without a DONE; pending assists are forgotten.
        self.sides = [None; 2];
        for side in 0..2 {
            self.set_torque(now, side, 0, 0);
        }
        self.watchdog_ms = self.cfg.watchdog_ms;
        self.max_intensity = self.cfg.max_intensity_permille;
        self.max_duration = self.cfg.max_duration_ms;
        self.last_valid_ns = None;
        self.watchdog_tripped = false;
        self.stopped = false;
        self.configured = false;
        self.decoder = Decoder::new();
        self.stats.resets += 1;
        tracing::debug!("emulated board reset");
    }

    fn state(&self) -> u8 {
        if self.latched() != 0 {
            board_state::FAULT
        } else if self.torque.iter().any(|&t| t > 0) {
            board_state::ASSISTING
        } else if self.stopped {
            board_state::STOPPED
        } else {
            board_state::IDLE
        }
    }

    fn publish(&self) {
        let faults = self.faults();
        let state = self.state();
        let mut inner = self.shared.lock();
        inner.stats = EmulatorStats {
            decoder: self.decoder.stats(),
            ..self.stats
        };
        inner.snapshot = BoardSnapshot {
            state,
            faults,
            torque_permille: self.torque,
            watchdog_ms: self.watchdog_ms,
            max_intensity_permille: self.max_intensity,
            max_duration_ms: self.max_duration,
        };
    }

    fn set_torque(&mut self, now: u64, side: usize, torque: u16, seq: u8) {
        if self.torque[side] == torque {
            return;
        }
        self.torque[side] = torque;
        let sample = MotorSample {
            t_host_ns: now,
            t_board_us: self.board_us(now),
            side,
            torque_permille: torque,
            seq,
        };
        let mut inner = self.shared.lock();
        if inner.log.len() == MOTOR_LOG_CAP {
            inner.log.pop_front();
        }
        inner.log.push_back(sample);
        drop(inner);
        tracing::trace!(side, torque, seq, "emulated motor");
    }

    fn advance(&mut self, now: u64) {
        self.reset_if_requested(now);
        if self.latched() != 0 && self.sides.iter().any(Option::is_some) {
            self.zero_all(now, false);
        }
        for side in 0..2 {
            let Some(mut a) = self.sides[side] else {
                continue;
            };
            match a.end_ns {
                None if now >= a.start_ns => {
                    a.end_ns = Some(now + a.duration_ns);
                    self.sides[side] = Some(a);
                    self.set_torque(now, side, a.intensity, a.seq);
                    self.stats.started += 1;
                    let t = self.board_us(now) as u32;
                    self.send(&Message::Started(MotorEvent {
                        seq: a.seq,
                        side_mask: 1 << side,
                        t_board_us: t,
                    }));
                }
                Some(end) if now >= end => self.end_side(now, side),
                _ => {}
            }
        }
        if let Some(last) = self.last_valid_ns
            && !self.watchdog_tripped
            && now >= last + u64::from(self.watchdog_ms) * MS
        {
            self.watchdog_tripped = true;
            self.stats.watchdog_trips += 1;
            tracing::debug!(
                watchdog_ms = self.watchdog_ms,
                "emulated board watchdog tripped"
            );
            self.zero_all(now, true);
        }
        if now >= self.next_status_ns {
            let st = Status {
                state: self.state(),
                faults: self.faults(),
                t_board_us: self.board_us(now) as u32,
                battery_mv: self.cfg.battery_mv,
            };
            self.send(&Message::Status(st));
            self.stats.status_sent += 1;
            let interval = self.cfg.status_interval.as_nanos().max(1) as u64;
            self.next_status_ns += interval;
            if self.next_status_ns <= now {
                self.next_status_ns = now + interval;
            }
        }
    }

    /// Ends the assist of `side`: torque zero and DONE if it ran, silently if still pending.
    fn end_side(&mut self, now: u64, side: usize) {
        let Some(a) = self.sides[side].take() else {
            return;
        };
        if a.end_ns.is_some() {
            self.set_torque(now, side, 0, a.seq);
            self.stats.done += 1;
            let t = self.board_us(now) as u32;
            self.send(&Message::Done(MotorEvent {
                seq: a.seq,
                side_mask: 1 << side,
                t_board_us: t,
            }));
        }
    }

    fn zero_all(&mut self, now: u64, mark_stopped: bool) {
        for side in 0..2 {
            self.end_side(now, side);
            self.set_torque(now, side, 0, 0);
        }
        if mark_stopped {
            self.stopped = true;
        }
    }

    fn receive(&mut self, bytes: &[u8], now: u64) {
        let faults = self.shared.lock().faults;
        let mut clean = [0u8; 256];
        let mut n = 0;
        for &b in bytes {
            self.rx_bytes += 1;
            if faults.rx_drop_every > 0
                && self
                    .rx_bytes
                    .is_multiple_of(u64::from(faults.rx_drop_every))
            {
                self.stats.rx_bytes_dropped += 1;
                continue;
            }
            let b = if faults.rx_flip_every > 0
                && self
                    .rx_bytes
                    .is_multiple_of(u64::from(faults.rx_flip_every))
            {
                self.stats.rx_bytes_flipped += 1;
                b ^ 0x10
            } else {
                b
            };
            clean[n] = b;
            n += 1;
        }
        let mut rest = &clean[..n];
        loop {
            let k = self.decoder.push(rest);
            rest = &rest[k..];
            while let Some(f) = self.decoder.next_frame() {
                self.on_frame(&f, now);
            }
            if rest.is_empty() {
                break;
            }
        }
    }

    fn ack(&mut self, f: &RawFrame, st: u8, t_rx_us: u32, t_host_us: u32) {
        if st == status::OK {
            self.stats.acks_ok += 1;
        } else {
            self.stats.acks_refused += 1;
            tracing::debug!(
                ty = msg_type::name(f.ty),
                seq = f.seq,
                status = status::name(st),
                "emulated board refuses a frame"
            );
        }
        self.send(&Message::Ack(Ack {
            acked_seq: f.seq,
            acked_type: f.ty,
            status: st,
            t_board_rx_us: t_rx_us,
            t_host_us,
        }));
    }

    fn on_frame(&mut self, f: &RawFrame, now: u64) {
        self.stats.frames_rx += 1;
        self.last_valid_ns = Some(now);
        self.watchdog_tripped = false;
        let t_rx = self.board_us(now) as u32;
        let msg = match f.message() {
            Ok(m) => m,
            Err(e) => {
                self.ack(f, e.ack_status(), t_rx, 0);
                return;
            }
        };
        match msg {
            Message::Assist(a) => {
                let st = self.assist(&a, f.seq, now);
                self.ack(f, st, t_rx, a.t_host_us);
            }
            Message::Stop => {
                self.stats.stops += 1;
                {
                    let mut inner = self.shared.lock();
                    if inner.stop_log.len() == MOTOR_LOG_CAP {
                        inner.stop_log.pop_front();
                    }
                    inner.stop_log.push_back(now);
                }
                self.zero_all(now, true);
                self.ack(f, status::OK, t_rx, 0);
            }
            Message::Time { t_host_us } => self.ack(f, status::OK, t_rx, t_host_us),
            Message::Config(c) => {
                let st = self.config(&c);
                self.ack(f, st, t_rx, 0);
            }
            // Board → host types are not commands.
            _ => self.ack(f, status::UNKNOWN_TYPE, t_rx, 0),
        }
    }

    fn assist(&mut self, a: &Assist, seq: u8, now: u64) -> u8 {
        if a.side_mask == 0 || a.side_mask & !side_mask::BOTH != 0 {
            return status::RANGE;
        }
        if a.intensity_permille > self.max_intensity
            || a.duration_ms == 0
            || a.duration_ms > self.max_duration
        {
            return status::RANGE;
        }
        if self.latched() != 0 {
            return status::FAULT;
        }
        let replace = a.flags & assist_flags::REPLACE_RUNNING != 0;
        let sides = (0..2).filter(|s| a.side_mask & (1 << s) != 0);
        if !replace && sides.clone().any(|s| self.sides[s].is_some()) {
            return status::BUSY;
        }
        for side in sides {
            self.end_side(now, side);
            self.sides[side] = Some(SideAssist {
                seq,
                intensity: a.intensity_permille,
                duration_ns: u64::from(a.duration_ms) * MS,
                start_ns: now + self.cfg.t_dr.as_nanos() as u64,
                end_ns: None,
            });
        }
        self.stopped = false;
        self.stats.assists_accepted += 1;
        tracing::debug!(
            seq,
            side_mask = a.side_mask,
            intensity = a.intensity_permille,
            duration_ms = a.duration_ms,
            "emulated board accepts an assist"
        );
        status::OK
    }

    fn config(&mut self, c: &BoardConfig) -> u8 {
        if !(10..=5_000).contains(&c.watchdog_ms)
            || c.max_intensity_permille > 1000
            || c.max_duration_ms == 0
            || c.max_duration_ms > self.cfg.hard_max_duration_ms
        {
            return status::RANGE;
        }
        self.watchdog_ms = c.watchdog_ms;
        self.max_intensity = c.max_intensity_permille;
        self.max_duration = c.max_duration_ms;
        self.configured = true;
        self.stats.configs += 1;
        status::OK
    }

    fn send(&mut self, msg: &Message) {
        // What the host learns from this frame is visible through the handle before it arrives.
        self.publish();
        let seq = self.tx_seq;
        self.tx_seq = self.tx_seq.wrapping_add(1);
        self.tx_frames += 1;
        let every = self.shared.lock().faults.tx_garbage_every;
        if every > 0 && self.tx_frames.is_multiple_of(u64::from(every)) {
            const GARBAGE: [u8; 6] = [0x00, 0xA5, 0x5A, 0xFF, 0x13, 0xA5];
            self.stats.tx_garbage_bytes += GARBAGE.len() as u64;
            self.write_raw(&GARBAGE);
        }
        let frame = protocol::encode(seq, msg);
        self.write_raw(frame.as_bytes());
    }

    fn write_raw(&mut self, bytes: &[u8]) {
        let _ = self.master.set_timeout(Duration::from_millis(20));
        if let Err(e) = self.master.write_all(bytes) {
            self.stats.tx_errors += 1;
            tracing::trace!("emulator write: {e}");
        }
    }

    fn flush_injected(&mut self) {
        let bytes = std::mem::take(&mut self.shared.lock().inject);
        if !bytes.is_empty() {
            self.write_raw(&bytes);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spawn_gives_an_openable_path_and_stops_on_drop() {
        let (h, path) = Emulator::spawn(EmulatorConfig::default()).unwrap();
        assert!(path.starts_with("/dev/"), "{path}");
        assert_eq!(h.slave_path(), path);
        let port = serialport::new(&path, 115_200)
            .timeout(Duration::from_millis(50))
            .open()
            .unwrap();
        assert!(h.is_running());
        drop(port);
        drop(h);
    }
}
