//! The TSND151 driver: configures one sensor over its serial link and turns its 0x80 events
//! into [`ImuSample`]s on the host clock.
//!
//! Life of a connection ([`Tsnd151`]):
//! 1. [`Tsnd151::configure`]: read the device info, stop a measurement left running, set the
//!    sensor clock from the host's UTC time (0x11), take [`TsndConfig::sync_rounds`] clock
//!    reads (0x12) for the [`ClockEstimator`], set the accel+gyro method and both ranges, and
//!    read every setting back;
//! 2. [`Tsnd151::start`]: start now, run until stopped (0x13);
//! 3. [`Tsnd151::run`]: read, decode, publish; every [`TsndConfig::sync_interval`] one more
//!    clock read keeps the offset and drift current;
//! 4. [`Tsnd151::stop`] (0x15) when asked to stop.
//!
//! What reaches the sink is checked: a frame passes the BCC ([`super::protocol::Decoder`]),
//! its tick must move forward and lie within [`TICK_WINDOW_PAST_MS`] before /
//! [`TICK_WINDOW_FUTURE_MS`] after the sensor time the clock model predicts for its receipt,
//! and its values must be inside the configured ranges. Anything else is dropped and counted
//! in [`DriverStats`]; a run of implausible ticks also triggers an early clock read, which
//! heals a model gone stale.
//!
//! Sample fields: `seq` counts send intervals from the first sample (a jump is a lost
//! packet), `device_time_ns` is the sensor clock (ms since 2000-01-01 UTC, in ns),
//! `t_meas_ns` that time mapped onto CLOCK_MONOTONIC, `t_recv_ns` the host time the bytes were
//! read. With averaging the tick is taken as the measurement time (the spec is not available to
//! say whether it marks the first or the last averaged sample).
//!
//! [`run_sensor`] wraps all of this in a thread body with reconnection: when the port fails
//! (an RFCOMM link dropping gives EIO), it is reopened with backoff and the sensor configured
//! and started again.

use std::io::{self, Read, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use exo_shared::clock;
use exo_shared::payload::ImuSample;
use serialport::SerialPort;

use super::clock::{ClockEstimator, ClockRead};
use super::protocol::{
    AccRange, AgsEvent, AgsMethod, Command, Decoder, DecoderStats, DeviceClock, DeviceInfo,
    GyroRange, RawFrame, Reply, Schedule, TICKS_PER_DAY, end_reason, state,
};

const MS: u64 = 1_000_000;

/// A data tick may be this much older than the sensor time predicted for its receipt (radio
/// buffering) ...
pub const TICK_WINDOW_PAST_MS: u64 = 10_000;
/// ... and at most this much newer (clock-model error).
pub const TICK_WINDOW_FUTURE_MS: u64 = 1_000;
/// Implausible ticks in a row that trigger an early clock read.
pub const RESYNC_AFTER_IMPLAUSIBLE: u32 = 50;
/// Values may exceed the configured full scale by this fraction (calibration offsets).
pub const RANGE_MARGIN: f64 = 0.02;
/// How long one `read` waits; bounds how quickly a stop request is seen.
pub const READ_TIMEOUT: Duration = Duration::from_millis(10);

/// Settings of one sensor.
#[derive(Debug, Clone, PartialEq)]
pub struct TsndConfig {
    /// IMU site index published in `ImuSample::sensor` (0 = left shank, 1 = right shank).
    pub sensor: u32,
    /// Sampling period and averaging; the send rate is `1000 / (period × average)` Hz.
    pub method: AgsMethod,
    pub acc_range: AccRange,
    pub gyro_range: GyroRange,
    /// Clock reads before the measurement starts.
    pub sync_rounds: usize,
    /// A clock read every this long while measuring (`None`: never).
    pub sync_interval: Option<Duration>,
    /// How long to wait for a reply.
    pub reply_timeout: Duration,
    /// Attempts per command.
    pub attempts: u32,
    /// [`exo_shared::flags`] bits added to every sample (the emulated source marks its data
    /// simulated).
    pub flags: u32,
}

impl Default for TsndConfig {
    fn default() -> Self {
        Self {
            sensor: 0,
            method: AgsMethod {
                period_ms: 1,
                average: 1,
                log_average: 0,
            },
            acc_range: AccRange::G16,
            gyro_range: GyroRange::Dps2000,
            sync_rounds: 8,
            sync_interval: Some(Duration::from_secs(2)),
            reply_timeout: Duration::from_millis(500),
            attempts: 3,
            flags: 0,
        }
    }
}

/// Why the driver failed.
#[derive(Debug, thiserror::Error)]
pub enum TsndError {
    #[error("cannot open the serial port {port} at {baud} baud: {source}")]
    Open {
        port: String,
        baud: u32,
        #[source]
        source: serialport::Error,
    },
    #[error("{port}: writing command 0x{code:02X} failed: {source}")]
    Write {
        port: String,
        code: u8,
        #[source]
        source: io::Error,
    },
    #[error("{port}: reading failed: {source}")]
    Read {
        port: String,
        #[source]
        source: io::Error,
    },
    #[error(
        "{port}: no reply 0x{expected:02X} to command 0x{code:02X} within {timeout_ms} ms ({attempts} attempt(s)); is the sensor on, paired and in Bluetooth command mode?"
    )]
    Timeout {
        port: String,
        code: u8,
        expected: u8,
        timeout_ms: u64,
        attempts: u32,
    },
    #[error("{port}: the sensor refused command 0x{code:02X} ({what})")]
    Refused {
        port: String,
        code: u8,
        what: &'static str,
    },
    #[error("{port}: {what}: the sensor reports {found}, expected {expected}")]
    Mismatch {
        port: String,
        what: &'static str,
        expected: String,
        found: String,
    },
    #[error(
        "{port}: the sensor is still measuring (state {state}: {name}) after a stop command",
        name = state::NAMES.get(usize::from(*state)).copied().unwrap_or("unknown")
    )]
    StillMeasuring { port: String, state: u8 },
    #[error("{port}: invalid setting: {what}")]
    Setting { port: String, what: String },
}

/// Counters of one sensor connection.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct DriverStats {
    pub decoder: DecoderStats,
    pub bytes: u64,
    /// Samples handed to the sink.
    pub samples: u64,
    /// Sequence numbers skipped (packets lost on the link).
    pub lost_samples: u64,
    /// Data frames with a tick that did not move forward (duplicates, reordering).
    pub stale_ticks: u64,
    /// Data frames with a tick far from the predicted sensor time, or values out of range.
    pub implausible: u64,
    /// Clock reads used / timed out.
    pub sync_reads: u64,
    pub sync_timeouts: u64,
    /// Frames of codes the driver does not use (other sensors, replies arriving late).
    pub ignored_frames: u64,
    /// Reconnections after the port failed.
    pub reconnects: u64,
    pub read_errors: u64,
}

impl DriverStats {
    /// Frames dropped for any reason (corrupted or implausible).
    pub fn dropped_frames(&self) -> u64 {
        self.decoder.errors() + self.stale_ticks + self.implausible
    }

    fn absorb(&mut self, o: &DriverStats) {
        let d = &mut self.decoder;
        d.frames += o.decoder.frames;
        d.garbage_bytes += o.decoder.garbage_bytes;
        d.unknown_codes += o.decoder.unknown_codes;
        d.bad_bcc += o.decoder.bad_bcc;
        d.suspect += o.decoder.suspect;
        self.bytes += o.bytes;
        self.samples += o.samples;
        self.lost_samples += o.lost_samples;
        self.stale_ticks += o.stale_ticks;
        self.implausible += o.implausible;
        self.sync_reads += o.sync_reads;
        self.sync_timeouts += o.sync_timeouts;
        self.ignored_frames += o.ignored_frames;
        self.reconnects += o.reconnects;
        self.read_errors += o.read_errors;
    }
}

/// Why [`Tsnd151::run`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunEnd {
    /// The stop flag was set.
    Stopped,
    /// The sensor ended the measurement (0x89) with this reason.
    Ended(u8),
}

/// Host UTC time as milliseconds since 2000-01-01 (what the sensor clock is set to).
pub fn utc_ms_since_2000() -> u64 {
    const UNIX_2000_MS: u64 = 946_684_800_000;
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(UNIX_2000_MS);
    now.saturating_sub(UNIX_2000_MS)
}

/// Unwraps the day-relative tick into milliseconds since 2000 (the clock's epoch).
#[derive(Debug, Default, Clone, Copy)]
struct TickUnwrap {
    last_full: Option<u64>,
}

impl TickUnwrap {
    /// The full time of `tick`: relative to the last one when there is one (wrapping at
    /// midnight), else on the day that puts it nearest `predicted_ms`.
    fn full(&self, tick: u32, predicted_ms: u64) -> u64 {
        let tick = u64::from(tick) % TICKS_PER_DAY;
        match self.last_full {
            Some(last) => {
                let last_tick = last % TICKS_PER_DAY;
                let mut d = (tick + TICKS_PER_DAY - last_tick) % TICKS_PER_DAY;
                if d >= TICKS_PER_DAY / 2 {
                    d = d.wrapping_sub(TICKS_PER_DAY);
                }
                last.wrapping_add(d)
            }
            None => {
                let day = (predicted_ms + TICKS_PER_DAY / 2).saturating_sub(tick) / TICKS_PER_DAY;
                day * TICKS_PER_DAY + tick
            }
        }
    }
}

/// Everything but the port and the decoder (so the decoder's callback can borrow it).
struct Core {
    port_name: String,
    cfg: TsndConfig,
    clock: ClockEstimator,
    stats: DriverStats,
    unwrap: TickUnwrap,
    first_full_ms: Option<u64>,
    last_seq: Option<u64>,
    implausible_run: u32,
    /// Host time an in-measurement clock read was sent.
    pending_sync: Option<u64>,
    next_sync_ns: u64,
    ended: Option<u8>,
    acc_limit: i32,
    gyr_limit: i32,
}

/// One TSND151 on a serial port.
pub struct Tsnd151 {
    port: Box<dyn SerialPort>,
    decoder: Decoder,
    core: Core,
    info: Option<DeviceInfo>,
}

impl std::fmt::Debug for Tsnd151 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tsnd151")
            .field("port", &self.core.port_name)
            .field("sensor", &self.core.cfg.sensor)
            .field("stats", &self.core.stats)
            .finish()
    }
}

fn limit(max_raw: i32) -> i32 {
    (f64::from(max_raw) * (1.0 + RANGE_MARGIN)) as i32
}

impl Tsnd151 {
    /// Opens `path` (e.g. `/dev/rfcomm0`, `/dev/ttyACM0` or an emulator's pty).
    pub fn open(path: &str, baud: u32, cfg: TsndConfig) -> Result<Self, TsndError> {
        let port = serialport::new(path, baud)
            .timeout(READ_TIMEOUT)
            .open()
            .map_err(|source| TsndError::Open {
                port: path.to_string(),
                baud,
                source,
            })?;
        Ok(Self::from_port(port, path, cfg))
    }

    /// Wraps an open port.
    pub fn from_port(mut port: Box<dyn SerialPort>, name: &str, cfg: TsndConfig) -> Self {
        let _ = port.set_timeout(READ_TIMEOUT);
        let core = Core {
            port_name: name.to_string(),
            acc_limit: limit(cfg.acc_range.max_raw()),
            gyr_limit: limit(cfg.gyro_range.max_raw()),
            cfg,
            clock: ClockEstimator::new(),
            stats: DriverStats::default(),
            unwrap: TickUnwrap::default(),
            first_full_ms: None,
            last_seq: None,
            implausible_run: 0,
            pending_sync: None,
            next_sync_ns: 0,
            ended: None,
        };
        Self {
            port,
            decoder: Decoder::host(),
            core,
            info: None,
        }
    }

    pub fn port_name(&self) -> &str {
        &self.core.port_name
    }

    pub fn config(&self) -> &TsndConfig {
        &self.core.cfg
    }

    /// The device info read by [`Tsnd151::configure`].
    pub fn info(&self) -> Option<&DeviceInfo> {
        self.info.as_ref()
    }

    pub fn stats(&self) -> DriverStats {
        let mut s = self.core.stats;
        s.decoder = self.decoder.stats();
        s
    }

    pub fn clock(&self) -> &ClockEstimator {
        &self.core.clock
    }

    fn write(&mut self, c: &Command) -> Result<u64, TsndError> {
        let f = c.encode();
        self.port
            .write_all(f.as_bytes())
            .and_then(|_| self.port.flush())
            .map_err(|source| TsndError::Write {
                port: self.core.port_name.clone(),
                code: c.code(),
                source,
            })?;
        Ok(clock::now_ns())
    }

    /// Sends `c` and waits for its reply (retrying on timeout); returns the reply and the host
    /// times it was sent and received. Data frames arriving meanwhile are ignored (a
    /// measurement still running from before).
    pub fn request(&mut self, c: Command) -> Result<(Reply, u64, u64), TsndError> {
        let expected = c.reply_code();
        let mut buf = [0u8; 512];
        for _ in 0..self.core.cfg.attempts.max(1) {
            let t_send = self.write(&c)?;
            let deadline = t_send + self.core.cfg.reply_timeout.as_nanos() as u64;
            while clock::now_ns() < deadline {
                let n = match self.port.read(&mut buf) {
                    Ok(n) => n,
                    Err(e) if is_timeout(&e) => continue,
                    Err(source) => {
                        return Err(TsndError::Read {
                            port: self.core.port_name.clone(),
                            source,
                        });
                    }
                };
                let t_recv = clock::now_ns();
                self.core.stats.bytes += n as u64;
                let mut got = None;
                let ignored = &mut self.core.stats.ignored_frames;
                self.decoder.feed(&buf[..n], |f| match Reply::parse(f) {
                    Some(r) if r.code() == expected && got.is_none() => got = Some(r),
                    _ => *ignored += 1,
                });
                if let Some(r) = got {
                    if r == Reply::Ack(false) {
                        return Err(TsndError::Refused {
                            port: self.core.port_name.clone(),
                            code: c.code(),
                            what: "settings are accepted only in command mode, with values in range",
                        });
                    }
                    return Ok((r, t_send, t_recv));
                }
            }
        }
        Err(TsndError::Timeout {
            port: self.core.port_name.clone(),
            code: c.code(),
            expected,
            timeout_ms: self.core.cfg.reply_timeout.as_millis() as u64,
            attempts: self.core.cfg.attempts.max(1),
        })
    }

    fn expect_ack(&mut self, c: Command) -> Result<(), TsndError> {
        self.request(c).map(|_| ())
    }

    /// One clock read into the estimator; returns its round trip.
    pub fn sync_once(&mut self) -> Result<u64, TsndError> {
        let (r, t_send, t_recv) = self.request(Command::GetClock)?;
        let Reply::Clock(c) = r else {
            unreachable!("request returns the expected reply")
        };
        let Some(ms) = c.ms_since_2000() else {
            return Err(TsndError::Mismatch {
                port: self.core.port_name.clone(),
                what: "clock read",
                expected: "a valid date and time".into(),
                found: format!("{c:?}"),
            });
        };
        self.core.clock.add(ClockRead {
            t_send_ns: t_send,
            device_ns: ms * MS,
            t_recv_ns: t_recv,
        });
        self.core.stats.sync_reads += 1;
        Ok(t_recv - t_send)
    }

    /// Brings the sensor into a known configuration (see the module docs).
    pub fn configure(&mut self) -> Result<(), TsndError> {
        let cfg = self.core.cfg.clone();
        if cfg.method.period_ms == 0 || cfg.method.average == 0 {
            return Err(TsndError::Setting {
                port: self.core.port_name.clone(),
                what: format!(
                    "sampling period {} ms and averaging {} must both be at least 1",
                    cfg.method.period_ms, cfg.method.average
                ),
            });
        }
        let (r, _, _) = self.request(Command::DeviceInfo)?;
        if let Reply::DeviceInfo(info) = r {
            tracing::info!(
                port = %self.core.port_name,
                serial = %info.serial_str(),
                model = %info.model_str(),
                address = %info.address_str(),
                firmware = %info.firmware_str(),
                "TSND sensor found"
            );
            self.info = Some(info);
        }
        // A measurement left running (a crashed earlier run) must be stopped first.
        let st = self.state()?;
        if !state::is_command_mode(st) {
            tracing::warn!(port = %self.core.port_name, state = st, "sensor was measuring; stopping it");
            let _ = self.request(Command::Stop);
            std::thread::sleep(Duration::from_millis(50));
            let _ = self.port.clear(serialport::ClearBuffer::Input);
            self.decoder.reset();
            let st = self.state()?;
            if !state::is_command_mode(st) {
                return Err(TsndError::StillMeasuring {
                    port: self.core.port_name.clone(),
                    state: st,
                });
            }
        }
        self.expect_ack(Command::SetClock(DeviceClock::from_ms_since_2000(
            utc_ms_since_2000(),
        )))?;
        self.core.clock.reset();
        let mut best = u64::MAX;
        for _ in 0..cfg.sync_rounds.max(1) {
            best = best.min(self.sync_once()?);
        }
        self.expect_ack(Command::SetAgsMethod(cfg.method))?;
        self.expect_ack(Command::SetAccRange(cfg.acc_range.code()))?;
        self.expect_ack(Command::SetGyroRange(cfg.gyro_range.code()))?;
        // Read everything back: a sensor that acknowledged but kept other values is an error.
        let (r, _, _) = self.request(Command::GetAgsMethod)?;
        let Reply::AgsMethod(m) = r else {
            unreachable!()
        };
        if m.period_ms != cfg.method.period_ms || m.average != cfg.method.average {
            return Err(self.mismatch("accel+gyro method", &cfg.method, &m));
        }
        let (r, _, _) = self.request(Command::GetAccRange)?;
        if r != Reply::AccRange(cfg.acc_range.code()) {
            return Err(self.mismatch("accel range", &cfg.acc_range, &r));
        }
        let (r, _, _) = self.request(Command::GetGyroRange)?;
        if r != Reply::GyroRange(cfg.gyro_range.code()) {
            return Err(self.mismatch("gyro range", &cfg.gyro_range, &r));
        }
        let model = self.core.clock.model();
        tracing::info!(
            port = %self.core.port_name,
            best_rtt_us = best / 1_000,
            offset_ms = model.map(|m| m.offset_ns / 1e6),
            rate_hz = 1000.0 / f64::from(cfg.method.send_interval_ms()),
            acc_g = cfg.acc_range.g(),
            gyro_dps = cfg.gyro_range.dps(),
            "TSND sensor configured"
        );
        Ok(())
    }

    fn mismatch(
        &self,
        what: &'static str,
        expected: &dyn std::fmt::Debug,
        found: &dyn std::fmt::Debug,
    ) -> TsndError {
        TsndError::Mismatch {
            port: self.core.port_name.clone(),
            what,
            expected: format!("{expected:?}"),
            found: format!("{found:?}"),
        }
    }

    /// The operating state (0x3C).
    pub fn state(&mut self) -> Result<u8, TsndError> {
        match self.request(Command::GetState)?.0 {
            Reply::State(s) => Ok(s),
            _ => unreachable!(),
        }
    }

    /// Starts measuring now, until stopped.
    pub fn start(&mut self) -> Result<(), TsndError> {
        self.request(Command::Start(Schedule::NOW_UNTIL_STOPPED))?;
        let c = &mut self.core;
        c.unwrap = TickUnwrap::default();
        c.first_full_ms = None;
        c.last_seq = None;
        c.ended = None;
        c.pending_sync = None;
        c.next_sync_ns = c
            .cfg
            .sync_interval
            .map_or(u64::MAX, |i| clock::now_ns() + i.as_nanos() as u64);
        Ok(())
    }

    /// Stops the measurement (best effort: the reply may be lost among data frames, so the
    /// state is not checked here).
    pub fn stop(&mut self) -> Result<(), TsndError> {
        let r = self.write(&Command::Stop).map(|_| ());
        std::thread::sleep(Duration::from_millis(20));
        r
    }

    /// Reads and publishes until `stop` is set or the sensor ends the measurement. `sink`
    /// receives every accepted sample (with `t_pub_ns` zero).
    pub fn run(
        &mut self,
        stop: &AtomicBool,
        mut sink: impl FnMut(ImuSample),
    ) -> Result<RunEnd, TsndError> {
        let mut buf = [0u8; 1024];
        while !stop.load(Ordering::Relaxed) {
            let now = clock::now_ns();
            self.maybe_sync(now)?;
            let n = match self.port.read(&mut buf) {
                Ok(0) => {
                    std::thread::sleep(Duration::from_millis(1));
                    continue;
                }
                Ok(n) => n,
                Err(e) if is_timeout(&e) => continue,
                Err(source) => {
                    self.core.stats.read_errors += 1;
                    return Err(TsndError::Read {
                        port: self.core.port_name.clone(),
                        source,
                    });
                }
            };
            let t_recv = clock::now_ns();
            tracing::trace!(port = %self.core.port_name, bytes = n, "tsnd bytes");
            let core = &mut self.core;
            core.stats.bytes += n as u64;
            self.decoder
                .feed(&buf[..n], |f| core.on_frame(f, t_recv, &mut sink));
            if let Some(reason) = self.core.ended {
                tracing::warn!(
                    port = %self.core.port_name,
                    reason,
                    "the sensor ended the measurement: {}",
                    end_reason::describe(reason)
                );
                return Ok(RunEnd::Ended(reason));
            }
        }
        Ok(RunEnd::Stopped)
    }

    fn maybe_sync(&mut self, now: u64) -> Result<(), TsndError> {
        let c = &mut self.core;
        if let Some(sent) = c.pending_sync
            && now.saturating_sub(sent) > c.cfg.reply_timeout.as_nanos() as u64
        {
            c.pending_sync = None;
            c.stats.sync_timeouts += 1;
        }
        let due = now >= c.next_sync_ns || c.implausible_run >= RESYNC_AFTER_IMPLAUSIBLE;
        if c.pending_sync.is_none() && due {
            c.implausible_run = 0;
            c.next_sync_ns = c
                .cfg
                .sync_interval
                .map_or(u64::MAX, |i| now + i.as_nanos() as u64);
            let t = self.write(&Command::GetClock)?;
            self.core.pending_sync = Some(t);
        }
        Ok(())
    }
}

impl Core {
    fn on_frame(&mut self, f: RawFrame<'_>, t_recv: u64, sink: &mut impl FnMut(ImuSample)) {
        match Reply::parse(f) {
            Some(Reply::Ags(e)) => self.on_ags(&e, t_recv, sink),
            Some(Reply::Clock(c)) => {
                if let (Some(sent), Some(ms)) = (self.pending_sync.take(), c.ms_since_2000()) {
                    self.clock.add(ClockRead {
                        t_send_ns: sent,
                        device_ns: ms * MS,
                        t_recv_ns: t_recv,
                    });
                    self.stats.sync_reads += 1;
                } else {
                    self.stats.ignored_frames += 1;
                }
            }
            Some(Reply::Ended(reason)) => self.ended = Some(reason),
            _ => self.stats.ignored_frames += 1,
        }
    }

    fn on_ags(&mut self, e: &AgsEvent, t_recv: u64, sink: &mut impl FnMut(ImuSample)) {
        let in_range = e.acc.iter().all(|v| v.abs() <= self.acc_limit)
            && e.gyr.iter().all(|v| v.abs() <= self.gyr_limit);
        let predicted_ms = self.clock.host_to_device(t_recv).map_or(0, |d| d / MS);
        let full = self.unwrap.full(e.tick_ms, predicted_ms);
        let plausible_time = self.clock.model().is_none()
            || (full + TICK_WINDOW_PAST_MS >= predicted_ms
                && full <= predicted_ms + TICK_WINDOW_FUTURE_MS);
        if !in_range || !plausible_time {
            self.stats.implausible += 1;
            self.implausible_run += 1;
            return;
        }
        if self.unwrap.last_full.is_some_and(|last| full <= last) {
            self.stats.stale_ticks += 1;
            return;
        }
        self.implausible_run = 0;
        self.unwrap.last_full = Some(full);
        let first = *self.first_full_ms.get_or_insert(full);
        let interval = u64::from(self.cfg.method.send_interval_ms().max(1));
        let mut seq = (full - first + interval / 2) / interval;
        if let Some(last) = self.last_seq {
            if seq <= last {
                seq = last + 1;
            }
            self.stats.lost_samples += seq - last - 1;
        }
        self.last_seq = Some(seq);
        let device_ns = full * MS;
        let t_meas = self.clock.device_to_host(device_ns).unwrap_or(t_recv);
        self.stats.samples += 1;
        sink(ImuSample {
            seq,
            device_time_ns: device_ns,
            t_meas_ns: t_meas,
            t_recv_ns: t_recv,
            t_pub_ns: 0,
            sensor: self.cfg.sensor,
            flags: self.cfg.flags,
            acc: e.acc_ms2(),
            gyr: e.gyr_rads(),
        });
    }
}

fn is_timeout(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::TimedOut | io::ErrorKind::WouldBlock | io::ErrorKind::Interrupted
    )
}

/// Reconnection backoff: first retry after this, doubling up to [`MAX_BACKOFF`].
pub const FIRST_BACKOFF: Duration = Duration::from_millis(500);
pub const MAX_BACKOFF: Duration = Duration::from_secs(10);

/// Thread body for one sensor: open, configure, start, run; reopen with backoff when the link
/// fails; stop the sensor when `stop` is set. Returns the counters of all connections, or the
/// first error when the very first connection fails (a wrong path or a sensor that never
/// answers is reported at once instead of retried forever).
pub fn run_sensor(
    path: &str,
    baud: u32,
    cfg: TsndConfig,
    stop: &AtomicBool,
    sink: impl FnMut(ImuSample),
) -> Result<DriverStats, TsndError> {
    run_sensor_notify(path, baud, cfg, stop, sink, |_| {})
}

/// [`run_sensor`], calling `started` once: with `Ok(())` when the first measurement started,
/// or with the error that ends the function before that.
pub fn run_sensor_notify(
    path: &str,
    baud: u32,
    cfg: TsndConfig,
    stop: &AtomicBool,
    mut sink: impl FnMut(ImuSample),
    started: impl FnOnce(Result<(), &TsndError>),
) -> Result<DriverStats, TsndError> {
    let mut started = Some(started);
    let mut total = DriverStats::default();
    let mut backoff = FIRST_BACKOFF;
    let mut connected_once = false;
    while !stop.load(Ordering::Relaxed) {
        let attempt = (|| {
            let mut dev = Tsnd151::open(path, baud, cfg.clone())?;
            dev.configure()?;
            dev.start()?;
            Ok::<_, TsndError>(dev)
        })();
        let mut dev = match attempt {
            Ok(d) => d,
            Err(e) if !connected_once => {
                if let Some(f) = started.take() {
                    f(Err(&e));
                }
                return Err(e);
            }
            Err(e) => {
                tracing::warn!("{e}; retrying in {} ms", backoff.as_millis());
                sleep_unless(stop, backoff);
                backoff = (backoff * 2).min(MAX_BACKOFF);
                continue;
            }
        };
        if connected_once {
            total.reconnects += 1;
            tracing::info!(port = path, "sensor reconnected");
        }
        connected_once = true;
        if let Some(f) = started.take() {
            f(Ok(()));
        }
        backoff = FIRST_BACKOFF;
        tracing::info!(port = path, sensor = cfg.sensor, "measuring");
        let end = dev.run(stop, &mut sink);
        match end {
            Ok(RunEnd::Stopped) => {
                let _ = dev.stop();
                total.absorb(&dev.stats());
                break;
            }
            Ok(RunEnd::Ended(_)) => {
                // Low battery, memory full, the button: start again if the sensor lets us.
                total.absorb(&dev.stats());
            }
            Err(e) => {
                tracing::warn!("{e}; reconnecting");
                total.absorb(&dev.stats());
            }
        }
        drop(dev);
        sleep_unless(stop, backoff);
    }
    Ok(total)
}

fn sleep_unless(stop: &AtomicBool, d: Duration) {
    let end = clock::now_ns() + d.as_nanos() as u64;
    while !stop.load(Ordering::Relaxed) && clock::now_ns() < end {
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tick_unwrap_crosses_midnight_and_picks_the_nearest_day() {
        let day = TICKS_PER_DAY;
        let mut u = TickUnwrap::default();
        // First tick: 23:59:59.990, predicted a little after midnight of day 9000 → day 8999.
        let predicted = 9000 * day + 5;
        let f = u.full((day - 10) as u32, predicted);
        assert_eq!(f, 9000 * day - 10);
        u.last_full = Some(f);
        // After midnight the tick restarts at 0.
        assert_eq!(u.full(3, 0), 9000 * day + 3);
        // A slightly older tick maps just before, not a day later.
        assert_eq!(u.full((day - 20) as u32, 0), 9000 * day - 20);
        let u = TickUnwrap::default();
        assert_eq!(u.full(1_000, 42 * day + 1_500), 42 * day + 1_000);
    }

    #[test]
    fn utc_clock_is_after_2020() {
        let ms = utc_ms_since_2000();
        let c = DeviceClock::from_ms_since_2000(ms);
        assert!(c.year >= 20, "{c:?}");
        assert_eq!(c.ms_since_2000(), Some(ms));
    }

    #[test]
    fn range_limits_include_the_margin() {
        assert_eq!(limit(160_000), 163_200);
    }
}
