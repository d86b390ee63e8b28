//! The host end of the serial link to the board: a writer for the control thread and a reader
//! that runs on its own thread.
//!
//! * [`BoardWriter`] encodes and writes frames (ASSIST, STOP, TIME, CONFIG) and stamps the host
//!   time each write returned. It runs on the control thread, which owns the timing.
//! * [`BoardReader`] decodes the board's frames and turns them into [`ActuatorEvent`]s (ACKED,
//!   NACK, STARTED, DONE) with the board time mapped onto the host clock by a [`ClockSync`] fed
//!   from the ACKs of TIME and ASSIST frames. It is pure (bytes in, events out) and is driven by
//!   [`spawn_reader`] on a thread of its own.
//! * [`LinkShared`] is all the two threads share, lock-free: a table from the 8-bit frame SEQ to
//!   the command it carried (so the reader can name the command an ACK or STARTED belongs to),
//!   the ACK status per SEQ (startup and shutdown wait for one), the latest board status and the
//!   measured response time.

use std::io::{self, Read, Write};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU32, AtomicU64, Ordering};
use std::time::Duration;

use exo_shared::clock;
#[cfg(test)]
use exo_shared::payload::stop_cause;
use exo_shared::payload::{ActuatorEvent, AssistCommand, actuator_event};

use crate::clock_sync::{BoardClock, ClockSync, Sample, host_us_low32, unwrap_host_us};
use crate::protocol::{
    self, Assist, BoardConfig, Decoder, DecoderStats, Message, RawFrame, board_state, fault_bits,
    msg_type, side_mask, status,
};

const NO_ACK: u32 = u32::MAX;
/// Board frame numbers ([`BoardStatus::rx_no`]) are kept to 31 bits (packed with the status);
/// at the board's ~20 frames/s they wrap after more than three years.
const RX_NO_MASK: u64 = (1 << 31) - 1;
const NO_SIDE: u32 = u32::MAX;

/// What the writer stored about one SEQ.
struct Slot {
    ty: AtomicU32,
    cmd_seq: AtomicU64,
    frame_index: AtomicU64,
    side: AtomicU32,
    t_written_ns: AtomicU64,
    ack: AtomicU32,
    /// The `stop_cause` of a STOP frame.
    cause: AtomicU32,
    /// [`LinkShared::rx_frames`] when the ACK of this SEQ was read.
    ack_rx_no: AtomicU64,
}

impl Slot {
    fn new() -> Self {
        Self {
            ty: AtomicU32::new(0),
            cmd_seq: AtomicU64::new(0),
            frame_index: AtomicU64::new(0),
            side: AtomicU32::new(NO_SIDE),
            t_written_ns: AtomicU64::new(0),
            ack: AtomicU32::new(NO_ACK),
            cause: AtomicU32::new(0),
            ack_rx_no: AtomicU64::new(0),
        }
    }
}

/// The latest STATUS of the board.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BoardStatus {
    pub state: u8,
    pub faults: u8,
    pub battery_mv: u16,
    /// Number of the board frame (in the order the reader read them) this STATUS came in:
    /// compare with [`LinkShared::ack_rx_no`] to know which of the two the board sent later.
    pub rx_no: u64,
}

/// State shared by the writer, the reader thread and the control loop (all atomics).
pub struct LinkShared {
    slots: Box<[Slot]>,
    stop: AtomicBool,
    measured_t_dr_ns: AtomicU64,
    status: AtomicU64,
    status_count: AtomicU64,
    rx_frames: AtomicU64,
    last_rx_ns: AtomicU64,
    offset_ns: AtomicI64,
    rtt_ns: AtomicU64,
}

impl Default for LinkShared {
    fn default() -> Self {
        Self::new()
    }
}

impl LinkShared {
    pub fn new() -> Self {
        Self {
            slots: (0..256).map(|_| Slot::new()).collect(),
            stop: AtomicBool::new(false),
            measured_t_dr_ns: AtomicU64::new(0),
            status: AtomicU64::new(0),
            status_count: AtomicU64::new(0),
            rx_frames: AtomicU64::new(0),
            last_rx_ns: AtomicU64::new(0),
            offset_ns: AtomicI64::new(0),
            rtt_ns: AtomicU64::new(0),
        }
    }

    fn slot(&self, seq: u8) -> &Slot {
        &self.slots[usize::from(seq)]
    }

    /// The status the board answered frame `seq` with, `None` while unanswered.
    pub fn ack_status(&self, seq: u8) -> Option<u8> {
        let v = self.slot(seq).ack.load(Ordering::Acquire);
        (v != NO_ACK).then_some(v as u8)
    }

    /// The number of the board frame that carried the ACK of `seq` (see
    /// [`BoardStatus::rx_no`]), 0 while unanswered.
    pub fn ack_rx_no(&self, seq: u8) -> u64 {
        self.slot(seq).ack_rx_no.load(Ordering::Acquire)
    }

    /// Waits (sleeping 1 ms at a time; for startup and shutdown, not the control loop) until
    /// frame `seq` is answered or `timeout` passes.
    pub fn wait_ack(&self, seq: u8, timeout: Duration) -> Option<u8> {
        let deadline = clock::now_ns() + timeout.as_nanos() as u64;
        loop {
            if let Some(s) = self.ack_status(seq) {
                return Some(s);
            }
            if clock::now_ns() >= deadline {
                return None;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    /// Response time (host write → motor start on the host clock), smoothed; `None` before
    /// the first STARTED with a known clock offset.
    pub fn measured_t_dr_ns(&self) -> Option<u64> {
        let v = self.measured_t_dr_ns.load(Ordering::Relaxed);
        (v != 0).then_some(v)
    }

    /// The latest STATUS, `None` before the first.
    pub fn board_status(&self) -> Option<BoardStatus> {
        let v = self.status.load(Ordering::Acquire);
        (v & (1 << 63) != 0).then_some(BoardStatus {
            state: v as u8,
            faults: (v >> 8) as u8,
            battery_mv: (v >> 16) as u16,
            rx_no: (v >> 32) & RX_NO_MASK,
        })
    }

    /// STATUS frames read so far (changes with every new one).
    pub fn status_count(&self) -> u64 {
        self.status_count.load(Ordering::Acquire)
    }

    /// Host time of the latest frame read from the board (0 before the first).
    pub fn last_rx_ns(&self) -> u64 {
        self.last_rx_ns.load(Ordering::Relaxed)
    }

    /// The clock offset estimate (board − host, ns) and its round trip, `None` before the first.
    pub fn clock_offset(&self) -> Option<(i64, u64)> {
        let rtt = self.rtt_ns.load(Ordering::Relaxed);
        (rtt != 0).then(|| (self.offset_ns.load(Ordering::Relaxed), rtt))
    }

    /// Asks the reader thread to end.
    pub fn request_stop(&self) {
        self.stop.store(true, Ordering::Relaxed);
    }

    fn stop_requested(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }
}

/// A link operation that failed.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error("writing {ty} frame (SEQ {seq}) to the board failed: {source}")]
    Write {
        ty: &'static str,
        seq: u8,
        #[source]
        source: io::Error,
    },
    #[error("assist command {cmd_seq} has side {side}, expected 0 (left) or 1 (right)")]
    BadSide { cmd_seq: u64, side: u32 },
    #[error("cannot clone the serial port for the reader thread: {0}")]
    Clone(#[source] serialport::Error),
    #[error("cannot start the board reader thread: {0}")]
    Spawn(#[source] io::Error),
    #[error("board reader thread setup failed: {0}")]
    ReaderSetup(String),
}

/// A frame that was written.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Written {
    /// Its SEQ byte.
    pub seq: u8,
    /// Host time `write_all` returned.
    pub t_written_ns: u64,
}

/// Counters of the writer.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct WriterStats {
    pub frames: u64,
    pub bytes: u64,
    pub errors: u64,
}

/// Writes frames to the board (control thread).
pub struct BoardWriter<W: Write> {
    port: W,
    shared: Arc<LinkShared>,
    seq: u8,
    stats: WriterStats,
}

impl<W: Write> BoardWriter<W> {
    pub fn new(port: W, shared: Arc<LinkShared>) -> Self {
        Self {
            port,
            shared,
            seq: 0,
            stats: WriterStats::default(),
        }
    }

    pub fn stats(&self) -> WriterStats {
        self.stats
    }

    /// Writes the ASSIST of `cmd` (one side, no replace: the actuator's rate limit keeps assists
    /// on one side apart).
    pub fn assist(&mut self, cmd: &AssistCommand) -> Result<Written, LinkError> {
        let mask = side_mask::of_side(cmd.side).ok_or(LinkError::BadSide {
            cmd_seq: cmd.seq,
            side: cmd.side,
        })?;
        let msg = Message::Assist(Assist {
            side_mask: mask,
            intensity_permille: (cmd.intensity.clamp(0.0, 1.0) * 1000.0).round() as u16,
            duration_ms: cmd.duration_ms.min(u32::from(u16::MAX)) as u16,
            flags: 0,
            t_host_us: host_us_low32(clock::now_ns()),
        });
        self.write(&msg, cmd.seq, cmd.frame_index, cmd.side)
    }

    /// Writes STOP (zero torque now) for `cause` (a `stop_cause` value, reported with the
    /// board's ACK as a `STOP_ACKED` event).
    pub fn stop(&mut self, cause: u32) -> Result<Written, LinkError> {
        self.shared
            .slot(self.seq)
            .cause
            .store(cause, Ordering::Relaxed);
        self.write(&Message::Stop, 0, 0, NO_SIDE)
    }

    /// Writes a TIME round-trip request (also the board's keep-alive).
    pub fn time(&mut self) -> Result<Written, LinkError> {
        let msg = Message::Time {
            t_host_us: host_us_low32(clock::now_ns()),
        };
        self.write(&msg, 0, 0, NO_SIDE)
    }

    /// Writes CONFIG.
    pub fn config(&mut self, cfg: BoardConfig) -> Result<Written, LinkError> {
        self.write(&Message::Config(cfg), 0, 0, NO_SIDE)
    }

    fn write(
        &mut self,
        msg: &Message,
        cmd_seq: u64,
        frame_index: u64,
        side: u32,
    ) -> Result<Written, LinkError> {
        let seq = self.seq;
        self.seq = self.seq.wrapping_add(1);
        let frame = protocol::encode(seq, msg);
        let slot = self.shared.slot(seq);
        slot.cmd_seq.store(cmd_seq, Ordering::Relaxed);
        slot.frame_index.store(frame_index, Ordering::Relaxed);
        slot.side.store(side, Ordering::Relaxed);
        // Stamped (and stored) before the write, not after it returns: the board may answer,
        // and the reader thread read and time its answer, before write_all + flush return (a
        // pty's flush waits for the other end; a loaded machine deschedules us in between), and
        // an ACK must never seem to arrive before its frame was written.
        let t_written_ns = clock::now_ns();
        slot.t_written_ns.store(t_written_ns, Ordering::Relaxed);
        slot.ack.store(NO_ACK, Ordering::Relaxed);
        slot.ack_rx_no.store(0, Ordering::Relaxed);
        slot.ty.store(u32::from(msg.msg_type()), Ordering::Release);
        let res = self
            .port
            .write_all(frame.as_bytes())
            .and_then(|()| self.port.flush());
        if let Err(source) = res {
            slot.t_written_ns.store(0, Ordering::Release);
            self.stats.errors += 1;
            return Err(LinkError::Write {
                ty: msg_type::name(msg.msg_type()),
                seq,
                source,
            });
        }
        self.stats.frames += 1;
        self.stats.bytes += frame.len() as u64;
        Ok(Written { seq, t_written_ns })
    }
}

/// Counters of the reader.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct ReaderStats {
    pub bytes: u64,
    pub acks: u64,
    pub nacks: u64,
    pub started: u64,
    pub done: u64,
    pub status: u64,
    /// Frames with a good CRC that are not board → host messages or have a wrong length.
    pub unexpected: u64,
    pub clock_samples: u64,
    pub decoder: DecoderStats,
    pub read_errors: u64,
}

/// Smoothing of the measured response time (weight of a new sample).
const T_DR_ALPHA: f64 = 0.25;

/// Decodes the board's byte stream into events (pure; see [`spawn_reader`] for the thread).
pub struct BoardReader {
    shared: Arc<LinkShared>,
    decoder: Decoder,
    clock: ClockSync,
    board_clock: BoardClock,
    /// Board receive time (µs) per host SEQ, from the ACKs.
    rx_board_us: [u64; 256],
    t_dr_smoothed: Option<f64>,
    last_status: Option<(u8, u8)>,
    stats: ReaderStats,
}

impl BoardReader {
    pub fn new(shared: Arc<LinkShared>) -> Self {
        Self {
            shared,
            decoder: Decoder::new(),
            clock: ClockSync::new(),
            board_clock: BoardClock::default(),
            rx_board_us: [0; 256],
            t_dr_smoothed: None,
            last_status: None,
            stats: ReaderStats::default(),
        }
    }

    pub fn stats(&self) -> ReaderStats {
        ReaderStats {
            decoder: self.decoder.stats(),
            ..self.stats
        }
    }

    /// The clock-offset estimator.
    pub fn clock(&self) -> &ClockSync {
        &self.clock
    }

    /// Handles bytes read at host time `t_read_ns`; events go to `emit`.
    pub fn feed(&mut self, bytes: &[u8], t_read_ns: u64, emit: &mut impl FnMut(&ActuatorEvent)) {
        self.stats.bytes += bytes.len() as u64;
        let mut rest = bytes;
        loop {
            let n = self.decoder.push(rest);
            rest = &rest[n..];
            while let Some(frame) = self.decoder.next_frame() {
                self.handle(&frame, t_read_ns, emit);
            }
            if rest.is_empty() {
                break;
            }
        }
    }

    fn board_ns(&mut self, t_board_us: u32) -> u64 {
        self.board_clock.unwrap(t_board_us).saturating_mul(1_000)
    }

    fn mapped(&self, t_board_ns: u64) -> u64 {
        self.clock.board_to_host_ns(t_board_ns).unwrap_or(0)
    }

    fn handle(&mut self, frame: &RawFrame, t_read_ns: u64, emit: &mut impl FnMut(&ActuatorEvent)) {
        self.shared.last_rx_ns.store(t_read_ns, Ordering::Relaxed);
        self.shared.rx_frames.fetch_add(1, Ordering::AcqRel);
        let msg = match frame.message() {
            Ok(m) => m,
            Err(e) => {
                self.stats.unexpected += 1;
                tracing::debug!("board frame not understood: {e}");
                return;
            }
        };
        match msg {
            Message::Ack(a) => self.on_ack(a, t_read_ns, emit),
            Message::Started(e) | Message::Done(e) => {
                let started = matches!(msg, Message::Started(_));
                let t_board_ns = self.board_ns(e.t_board_us);
                let t_host = self.mapped(t_board_ns);
                let slot = self.shared.slot(e.seq);
                let known = slot.ty.load(Ordering::Acquire) == u32::from(msg_type::ASSIST);
                let (cmd_seq, frame_index) = if known {
                    (
                        slot.cmd_seq.load(Ordering::Relaxed),
                        slot.frame_index.load(Ordering::Relaxed),
                    )
                } else {
                    (0, 0)
                };
                let mut status = 0;
                if started {
                    self.stats.started += 1;
                    // Board-side response: motor start minus frame arrival, µs.
                    let rx = self.rx_board_us[usize::from(e.seq)];
                    let start_us = t_board_ns / 1_000;
                    if known && rx != 0 && start_us >= rx {
                        status = (start_us - rx).min(u64::from(u32::MAX)) as u32;
                    }
                    let written = slot.t_written_ns.load(Ordering::Acquire);
                    if known && t_host != 0 && written != 0 && t_host > written {
                        self.update_t_dr(t_host - written);
                    }
                } else {
                    self.stats.done += 1;
                }
                let ev = ActuatorEvent {
                    cmd_seq,
                    frame_index,
                    t_host_ns: t_read_ns,
                    t_board_ns,
                    t_board_host_ns: t_host,
                    kind: if started {
                        actuator_event::STARTED
                    } else {
                        actuator_event::DONE
                    },
                    side: side_mask::to_side(e.side_mask),
                    status,
                    _pad: 0,
                    predictor_id: 0,
                };
                tracing::debug!(
                    cmd_seq,
                    side = ev.side,
                    board_response_us = status,
                    "board: {}",
                    if started {
                        "motor started"
                    } else {
                        "motor done"
                    }
                );
                emit(&ev);
            }
            Message::Status(s) => {
                self.stats.status += 1;
                self.board_ns(s.t_board_us);
                let word = (1u64 << 63)
                    | u64::from(s.state)
                    | (u64::from(s.faults) << 8)
                    | (u64::from(s.battery_mv) << 16);
                // The frame's number travels in the same word, so the two are read together.
                let rx_no = self.shared.rx_frames.load(Ordering::Acquire) & RX_NO_MASK;
                self.shared
                    .status
                    .store(word | (rx_no << 32), Ordering::Release);
                self.shared.status_count.fetch_add(1, Ordering::Release);
                if self.last_status != Some((s.state, s.faults)) {
                    if s.faults & !fault_bits::UNCONFIGURED != 0 {
                        tracing::warn!(
                            state = board_state::name(s.state),
                            faults = format_args!("0x{:02X}", s.faults),
                            watchdog = s.faults & fault_bits::WATCHDOG != 0,
                            battery_mv = s.battery_mv,
                            "board reports a fault"
                        );
                    } else {
                        tracing::debug!(
                            state = board_state::name(s.state),
                            battery_mv = s.battery_mv,
                            "board state"
                        );
                    }
                    self.last_status = Some((s.state, s.faults));
                }
            }
            other => {
                self.stats.unexpected += 1;
                tracing::debug!(
                    ty = msg_type::name(other.msg_type()),
                    "host-bound frame type from the board"
                );
            }
        }
    }

    fn on_ack(&mut self, a: protocol::Ack, t_read_ns: u64, emit: &mut impl FnMut(&ActuatorEvent)) {
        self.stats.acks += 1;
        let t_board_ns = self.board_ns(a.t_board_rx_us);
        self.rx_board_us[usize::from(a.acked_seq)] = t_board_ns / 1_000;
        if a.status == status::OK
            && (a.acked_type == msg_type::TIME || a.acked_type == msg_type::ASSIST)
            && self.clock.add(Sample {
                t_send_ns: unwrap_host_us(a.t_host_us, t_read_ns),
                t_board_ns,
                t_recv_ns: t_read_ns,
            })
        {
            self.stats.clock_samples += 1;
            if let Some(o) = self.clock.offset() {
                self.shared
                    .offset_ns
                    .store(o.board_minus_host_ns, Ordering::Relaxed);
                self.shared.rtt_ns.store(o.rtt_ns.max(1), Ordering::Relaxed);
            }
        }
        let slot = self.shared.slot(a.acked_seq);
        let ty = slot.ty.load(Ordering::Acquire);
        let matches = ty == u32::from(a.acked_type);
        slot.ack_rx_no.store(
            self.shared.rx_frames.load(Ordering::Acquire) & RX_NO_MASK,
            Ordering::Release,
        );
        slot.ack.store(u32::from(a.status), Ordering::Release);
        let is_command =
            matches && (a.acked_type == msg_type::ASSIST || a.acked_type == msg_type::STOP);
        if !is_command && a.status == status::OK {
            return;
        }
        let (cmd_seq, frame_index, side) = if matches {
            (
                slot.cmd_seq.load(Ordering::Relaxed),
                slot.frame_index.load(Ordering::Relaxed),
                slot.side.load(Ordering::Relaxed),
            )
        } else {
            (0, 0, NO_SIDE)
        };
        let ok = a.status == status::OK;
        if !ok {
            self.stats.nacks += 1;
            tracing::warn!(
                seq = a.acked_seq,
                ty = msg_type::name(a.acked_type),
                status = status::name(a.status),
                cmd_seq,
                "board refused a frame"
            );
        }
        let ev = ActuatorEvent {
            cmd_seq,
            frame_index,
            t_host_ns: t_read_ns,
            t_board_ns,
            t_board_host_ns: self.mapped(t_board_ns),
            kind: if ok {
                actuator_event::ACKED
            } else {
                actuator_event::NACK
            },
            side,
            status: u32::from(a.status),
            _pad: 0,
            predictor_id: 0,
        };
        emit(&ev);
        if ok && matches && a.acked_type == msg_type::STOP {
            // The motors are zeroed: published from here, the moment the ACK is read.
            emit(&ActuatorEvent {
                kind: actuator_event::STOP_ACKED,
                status: slot.cause.load(Ordering::Relaxed),
                ..ev
            });
        }
    }

    fn update_t_dr(&mut self, sample_ns: u64) {
        if sample_ns > 1_000_000_000 {
            return;
        }
        let s = sample_ns as f64;
        let v = match self.t_dr_smoothed {
            None => s,
            Some(prev) => prev + T_DR_ALPHA * (s - prev),
        };
        self.t_dr_smoothed = Some(v);
        self.shared
            .measured_t_dr_ns
            .store((v as u64).max(1), Ordering::Relaxed);
    }
}

/// The running reader thread.
pub struct ReaderThread {
    shared: Arc<LinkShared>,
    handle: Option<std::thread::JoinHandle<ReaderStats>>,
}

impl ReaderThread {
    /// Stops the thread and returns its counters (`None` if it panicked).
    pub fn stop(mut self) -> Option<ReaderStats> {
        self.shared.request_stop();
        self.handle.take().and_then(|h| h.join().ok())
    }

    /// Whether the thread is still running.
    pub fn is_running(&self) -> bool {
        self.handle.as_ref().is_some_and(|h| !h.is_finished())
    }
}

impl Drop for ReaderThread {
    fn drop(&mut self) {
        self.shared.request_stop();
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// Read timeout of the reader thread: how quickly it notices a stop request.
const READ_TIMEOUT: Duration = Duration::from_millis(20);
/// After this long without a frame from the board the reader warns (once per silence).
const SILENCE_WARN_NS: u64 = 1_000_000_000;

/// Starts the reader thread on `port` (a clone of the writer's port). `make_sink` runs on the
/// new thread, so it can create thread-bound resources (an iceoryx2 publisher is `!Send`); the
/// sink receives every event. Returns once `make_sink` has succeeded, or its error.
pub fn spawn_reader<S, E, F>(
    mut port: Box<dyn serialport::SerialPort>,
    shared: Arc<LinkShared>,
    make_sink: F,
) -> Result<ReaderThread, LinkError>
where
    S: FnMut(&ActuatorEvent),
    E: std::fmt::Display,
    F: FnOnce() -> Result<S, E> + Send + 'static,
{
    let (tx, rx) = std::sync::mpsc::sync_channel::<Result<(), String>>(1);
    let thread_shared = shared.clone();
    let handle = std::thread::Builder::new()
        .name("board-reader".into())
        .spawn(move || {
            let mut sink = match make_sink() {
                Ok(s) => {
                    let _ = tx.send(Ok(()));
                    s
                }
                Err(e) => {
                    let _ = tx.send(Err(e.to_string()));
                    return ReaderStats::default();
                }
            };
            drop(tx);
            let _ = port.set_timeout(READ_TIMEOUT);
            let mut reader = BoardReader::new(thread_shared.clone());
            let mut buf = [0u8; 256];
            let mut silent_warned = false;
            let mut started_ns = clock::now_ns();
            while !thread_shared.stop_requested() {
                match port.read(&mut buf) {
                    Ok(0) => std::thread::sleep(Duration::from_millis(1)),
                    Ok(n) => {
                        let now = clock::now_ns();
                        tracing::trace!(bytes = n, "board bytes");
                        reader.feed(&buf[..n], now, &mut sink);
                        if silent_warned {
                            tracing::info!("board link alive again");
                            silent_warned = false;
                        }
                    }
                    Err(e)
                        if matches!(
                            e.kind(),
                            io::ErrorKind::TimedOut | io::ErrorKind::Interrupted
                        ) => {}
                    Err(e) => {
                        reader.stats.read_errors += 1;
                        if reader.stats.read_errors == 1
                            || reader.stats.read_errors.is_multiple_of(100)
                        {
                            tracing::error!(
                                errors = reader.stats.read_errors,
                                "reading from the board failed: {e}"
                            );
                        }
                        std::thread::sleep(Duration::from_millis(10));
                    }
                }
                let last = thread_shared.last_rx_ns().max(started_ns);
                if !silent_warned && clock::now_ns().saturating_sub(last) > SILENCE_WARN_NS {
                    tracing::warn!("no frame from the board for more than 1 s");
                    silent_warned = true;
                    started_ns = 0;
                }
            }
            let stats = reader.stats();
            if let Some(o) = reader.clock().offset() {
                tracing::debug!(
                    offset_ns = o.board_minus_host_ns,
                    rtt_us = o.rtt_ns / 1_000,
                    "final board clock offset"
                );
            }
            stats
        })
        .map_err(LinkError::Spawn)?;
    match rx.recv() {
        Ok(Ok(())) => Ok(ReaderThread {
            shared,
            handle: Some(handle),
        }),
        Ok(Err(e)) => {
            let _ = handle.join();
            Err(LinkError::ReaderSetup(e))
        }
        Err(_) => {
            let _ = handle.join();
            Err(LinkError::ReaderSetup(
                "the thread ended during setup".into(),
            ))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::{Ack, MotorEvent, Status, encode};
    use bytemuck::Zeroable;

    fn cmd(seq: u64, side: u32) -> AssistCommand {
        let mut c = AssistCommand::zeroed();
        c.seq = seq;
        c.frame_index = 1000 + seq;
        c.side = side;
        c.duration_ms = 100;
        c.intensity = 0.6;
        c
    }

    #[test]
    fn writer_encodes_and_tags_frames() {
        let shared = Arc::new(LinkShared::new());
        let mut w = BoardWriter::new(Vec::new(), shared.clone());
        let a = w.assist(&cmd(5, 1)).unwrap();
        let s = w.stop(stop_cause::ESTOP).unwrap();
        assert_eq!((a.seq, s.seq), (0, 1));
        assert!(w.assist(&cmd(6, 2)).is_err());
        let bytes = w.port.clone();
        let mut d = Decoder::new();
        let mut msgs = Vec::new();
        d.feed(&bytes, |f| msgs.push((f.seq, f.message().unwrap())));
        assert_eq!(msgs.len(), 2);
        match msgs[0].1 {
            Message::Assist(x) => {
                assert_eq!(x.side_mask, side_mask::RIGHT);
                assert_eq!(x.intensity_permille, 600);
                assert_eq!(x.duration_ms, 100);
            }
            ref m => panic!("{m:?}"),
        }
        assert_eq!(msgs[1], (1, Message::Stop));
        assert_eq!(shared.ack_status(0), None);
        assert_eq!(w.stats().frames, 2);
    }

    struct FailingPort;
    impl Write for FailingPort {
        fn write(&mut self, _: &[u8]) -> io::Result<usize> {
            Err(io::Error::new(io::ErrorKind::BrokenPipe, "unplugged"))
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    /// A port that notes the clock while the bytes are being written (the moment the board
    /// could answer).
    struct ClockedPort(std::rc::Rc<std::cell::Cell<u64>>);

    impl Write for ClockedPort {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            std::thread::sleep(std::time::Duration::from_millis(2));
            self.0.set(clock::now_ns());
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            std::thread::sleep(std::time::Duration::from_millis(2));
            Ok(())
        }
    }

    #[test]
    fn estop_stop_acked_before_it_was_written_because_the_write_was_stamped_after_it_returned() {
        // The actuator's service test saw STOP_ACKED stamped before its STOPPED under load: the
        // frame's time was taken after write + flush returned, later than the board's answer.
        let during = std::rc::Rc::new(std::cell::Cell::new(0));
        let shared = Arc::new(LinkShared::new());
        let mut w = BoardWriter::new(ClockedPort(during.clone()), shared.clone());
        let written = w.stop(stop_cause::ESTOP).unwrap();
        assert!(
            written.t_written_ns <= during.get(),
            "stamped {} ns after the bytes went out",
            written.t_written_ns - during.get()
        );
        let slot = shared.slot(written.seq);
        assert_eq!(
            slot.t_written_ns.load(Ordering::Acquire),
            written.t_written_ns,
            "the reader thread sees the time as soon as the board can answer"
        );
    }

    #[test]
    fn write_errors_name_the_frame() {
        let mut w = BoardWriter::new(FailingPort, Arc::new(LinkShared::new()));
        let err = w.stop(stop_cause::SHUTDOWN).unwrap_err().to_string();
        assert!(err.contains("STOP") && err.contains("unplugged"), "{err}");
        assert_eq!(w.stats().errors, 1);
    }

    #[test]
    fn reader_maps_acks_and_motor_events_to_commands() {
        let shared = Arc::new(LinkShared::new());
        let mut w = BoardWriter::new(Vec::new(), shared.clone());
        let t = w.time().unwrap();
        let a = w.assist(&cmd(9, 0)).unwrap();
        let mut r = BoardReader::new(shared.clone());
        let mut evs = Vec::new();
        // Board clock = host − 3 s, 1 ms each way.
        let to_board_us = |host_ns: u64| ((host_ns - 3_000_000_000) / 1_000) as u32;
        let now = clock::now_ns();
        let t_send_us = host_us_low32(t.t_written_ns);
        let ack_time = encode(
            0,
            &Message::Ack(Ack {
                acked_seq: t.seq,
                acked_type: msg_type::TIME,
                status: status::OK,
                t_board_rx_us: to_board_us(t.t_written_ns + 1_000_000),
                t_host_us: t_send_us,
            }),
        );
        r.feed(ack_time.as_bytes(), t.t_written_ns + 2_000_000, &mut |e| {
            evs.push(*e)
        });
        assert!(evs.is_empty(), "TIME acks are not events");
        assert_eq!(shared.ack_status(t.seq), Some(status::OK));
        let (off, rtt) = shared.clock_offset().unwrap();
        // The board's counter is the truncated u32 µs clock, so board − host is −3 s only while
        // the host has been up for less than 2^32 µs (71.6 min); compare with the truncation.
        let rx = t.t_written_ns + 1_000_000;
        let expected = to_board_us(rx) as i64 * 1_000 - rx as i64;
        assert!(
            (off - expected).abs() <= 5_000,
            "offset {off}, expected {expected}"
        );
        assert!((1_999_000..=2_001_000).contains(&rtt), "rtt {rtt}");
        let rx_host = a.t_written_ns + 1_000_000;
        let ack = encode(
            1,
            &Message::Ack(Ack {
                acked_seq: a.seq,
                acked_type: msg_type::ASSIST,
                status: status::OK,
                t_board_rx_us: to_board_us(rx_host),
                t_host_us: host_us_low32(a.t_written_ns),
            }),
        );
        let started = encode(
            2,
            &Message::Started(MotorEvent {
                seq: a.seq,
                side_mask: side_mask::LEFT,
                t_board_us: to_board_us(rx_host + 80_000_000),
            }),
        );
        let mut bytes = ack.as_bytes().to_vec();
        bytes.extend_from_slice(&[0x00, 0xA5]); // a little line noise
        bytes.extend_from_slice(started.as_bytes());
        r.feed(&bytes, now.max(rx_host + 81_000_000), &mut |e| evs.push(*e));
        assert_eq!(evs.len(), 2, "{evs:?}");
        assert_eq!(evs[0].kind, actuator_event::ACKED);
        assert_eq!(evs[0].cmd_seq, 9);
        assert_eq!(evs[0].frame_index, 1009);
        assert_eq!(evs[0].side, 0);
        assert_eq!(evs[1].kind, actuator_event::STARTED);
        assert_eq!(evs[1].cmd_seq, 9);
        assert_eq!(evs[1].side, 0);
        assert!(
            evs[1].status.abs_diff(80_000) <= 1,
            "response {} µs",
            evs[1].status
        );
        let mapped = evs[1].t_board_host_ns;
        assert!(
            mapped.abs_diff(rx_host + 80_000_000) <= 5_000,
            "mapped {mapped}"
        );
        let t_dr = shared.measured_t_dr_ns().unwrap();
        assert!(t_dr.abs_diff(81_000_000) <= 5_000, "t_dr {t_dr}");
        assert_eq!(r.stats().decoder.dropped_bytes, 2);
    }

    #[test]
    fn reader_reports_nacks_and_status() {
        let shared = Arc::new(LinkShared::new());
        let mut w = BoardWriter::new(Vec::new(), shared.clone());
        let a = w.assist(&cmd(3, 1)).unwrap();
        let mut r = BoardReader::new(shared.clone());
        let mut evs = Vec::new();
        let mut bytes = encode(
            0,
            &Message::Ack(Ack {
                acked_seq: a.seq,
                acked_type: msg_type::ASSIST,
                status: status::BUSY,
                t_board_rx_us: 10,
                t_host_us: 0,
            }),
        )
        .as_bytes()
        .to_vec();
        bytes.extend_from_slice(
            encode(
                1,
                &Message::Status(Status {
                    state: board_state::STOPPED,
                    faults: fault_bits::WATCHDOG,
                    t_board_us: 20,
                    battery_mv: 24_000,
                }),
            )
            .as_bytes(),
        );
        r.feed(&bytes, clock::now_ns(), &mut |e| evs.push(*e));
        assert_eq!(evs.len(), 1);
        assert_eq!(evs[0].kind, actuator_event::NACK);
        assert_eq!(evs[0].status, u32::from(status::BUSY));
        assert_eq!(evs[0].cmd_seq, 3);
        assert_eq!(shared.ack_status(a.seq), Some(status::BUSY));
        assert_eq!(
            shared.board_status(),
            Some(BoardStatus {
                state: board_state::STOPPED,
                faults: fault_bits::WATCHDOG,
                battery_mv: 24_000,
                rx_no: 2,
            })
        );
        assert_eq!(r.stats().nacks, 1);
        assert_eq!(r.stats().status, 1);
        // A host-bound frame type coming back is counted, not acted on.
        r.feed(
            encode(2, &Message::Stop).as_bytes(),
            clock::now_ns(),
            &mut |e| evs.push(*e),
        );
        assert_eq!(r.stats().unexpected, 1);
        assert_eq!(evs.len(), 1);
    }
}
