//! The TSND151 byte protocol: frames, codes, commands, replies and the accel+gyro event.
//!
//! A frame is `0x9A`, a one-byte code, the code's parameters and a BCC byte, the XOR of every
//! byte from the header through the last parameter. There is no length field: every code has a
//! fixed parameter length, looked up in [`param_len`]. Commands (host → sensor) have codes below
//! `0x80`, replies and events (sensor → host) `0x80` and above; a command without an argument
//! still carries one `0x00` parameter. Multi-byte integers are little-endian.
//!
//! [`Decoder`] cuts a byte stream into frames without allocating. It resynchronises after
//! garbage, an unknown code or a bad BCC by dropping one byte and searching for the next header,
//! so a corrupted frame never hides the valid one after it; every dropped byte and frame is
//! counted in [`DecoderStats`]. Only frames whose BCC matches reach the caller.
//!
//! The facts (codes, lengths, scaling) come from the open-source drivers collected in
//! `/work/shared/reference/devices.md` §1; the official specification was not available.

use std::fmt;

/// First byte of every frame.
pub const HEADER: u8 = 0x9A;
/// Longest frame of the protocol (memory-read replies); the decoder's buffer holds two.
pub const MAX_FRAME: usize = 267;
/// Standard gravity used to convert 0.1 mg into m/s².
pub const STANDARD_GRAVITY: f64 = 9.806_65;
/// Acceleration unit of the 0x80 event: 0.1 mg.
pub const ACC_LSB_G: f64 = 1e-4;
/// Angular-rate unit of the 0x80 event: 0.01 °/s.
pub const GYR_LSB_DPS: f64 = 1e-2;
/// Range of a signed 24-bit value.
pub const I24_MIN: i32 = -(1 << 23);
pub const I24_MAX: i32 = (1 << 23) - 1;
/// The 0x80 tick counts milliseconds from midnight and wraps after one day.
pub const TICKS_PER_DAY: u64 = 86_400_000;

/// Command codes (host → sensor).
pub mod cmd {
    pub const DEVICE_INFO: u8 = 0x10;
    pub const SET_CLOCK: u8 = 0x11;
    pub const GET_CLOCK: u8 = 0x12;
    pub const START: u8 = 0x13;
    pub const STOP: u8 = 0x15;
    pub const SET_AGS_METHOD: u8 = 0x16;
    pub const GET_AGS_METHOD: u8 = 0x17;
    pub const SET_MAG_METHOD: u8 = 0x18;
    pub const GET_MAG_METHOD: u8 = 0x19;
    pub const SET_PRES_METHOD: u8 = 0x1A;
    pub const GET_PRES_METHOD: u8 = 0x1B;
    pub const SET_BATT_METHOD: u8 = 0x1C;
    pub const GET_BATT_METHOD: u8 = 0x1D;
    pub const SET_ACC_RANGE: u8 = 0x22;
    pub const GET_ACC_RANGE: u8 = 0x23;
    pub const SET_GYRO_RANGE: u8 = 0x25;
    pub const GET_GYRO_RANGE: u8 = 0x26;
    pub const GET_BATTERY: u8 = 0x3B;
    pub const GET_STATE: u8 = 0x3C;
    pub const SET_AUTO_OFF: u8 = 0x50;
    pub const GET_AUTO_OFF: u8 = 0x51;
    pub const SET_QUAT_METHOD: u8 = 0x55;
    pub const GET_QUAT_METHOD: u8 = 0x56;
}

/// Reply and event codes (sensor → host).
pub mod rsp {
    /// Accel + gyro data event.
    pub const AGS: u8 = 0x80;
    pub const MAG: u8 = 0x81;
    pub const PRESSURE: u8 = 0x82;
    pub const BATTERY_EVENT: u8 = 0x83;
    pub const EXT: u8 = 0x84;
    pub const EDGE: u8 = 0x85;
    pub const I2C: u8 = 0x86;
    pub const ERROR: u8 = 0x87;
    /// Measurement started.
    pub const STARTED: u8 = 0x88;
    /// Measurement ended (one byte: reason).
    pub const ENDED: u8 = 0x89;
    pub const QUATERNION: u8 = 0x8A;
    /// Generic reply: 0 = OK, 1 = failed.
    pub const ACK: u8 = 0x8F;
    pub const DEVICE_INFO: u8 = 0x90;
    pub const CLOCK: u8 = 0x92;
    pub const START: u8 = 0x93;
    pub const AGS_METHOD: u8 = 0x97;
    pub const ACC_RANGE: u8 = 0xA3;
    pub const GYRO_RANGE: u8 = 0xA6;
    pub const BATTERY: u8 = 0xBB;
    pub const STATE: u8 = 0xBC;
}

/// Values of the [`rsp::STATE`] reply.
pub mod state {
    pub const USB_COMMAND: u8 = 0;
    pub const USB_MEASURING: u8 = 1;
    pub const BT_COMMAND: u8 = 2;
    pub const BT_MEASURING: u8 = 3;
    pub const NAMES: [&str; 4] = ["USB command", "USB measuring", "BT command", "BT measuring"];

    /// Settings are accepted only in command mode.
    pub fn is_command_mode(s: u8) -> bool {
        s == USB_COMMAND || s == BT_COMMAND
    }
}

/// Reasons of the [`rsp::ENDED`] event.
pub mod end_reason {
    pub fn describe(r: u8) -> &'static str {
        match r {
            0 => "stop command or end time",
            1 => "option button",
            2 => "memory full",
            3 => "low battery",
            100 | 101 => "start error",
            _ => "unknown reason",
        }
    }
}

/// Which side of the link a frame comes from: the codes (and so the lengths) differ.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    /// Commands, host → sensor.
    ToDevice,
    /// Replies and events, sensor → host.
    ToHost,
}

/// Parameter length of a code, or `None` when the code is unknown in that direction.
pub fn param_len(dir: Direction, code: u8) -> Option<usize> {
    match dir {
        Direction::ToDevice => command_param_len(code),
        Direction::ToHost => reply_param_len(code),
    }
}

fn command_param_len(code: u8) -> Option<usize> {
    Some(match code {
        cmd::SET_CLOCK => 8,
        cmd::START => 14,
        cmd::SET_AGS_METHOD | cmd::SET_MAG_METHOD | cmd::SET_PRES_METHOD => 3,
        cmd::SET_QUAT_METHOD => 3,
        cmd::SET_BATT_METHOD => 2,
        cmd::DEVICE_INFO
        | cmd::GET_CLOCK
        | cmd::STOP
        | cmd::GET_AGS_METHOD
        | cmd::GET_MAG_METHOD
        | cmd::GET_PRES_METHOD
        | cmd::GET_BATT_METHOD
        | cmd::SET_ACC_RANGE
        | cmd::GET_ACC_RANGE
        | cmd::SET_GYRO_RANGE
        | cmd::GET_GYRO_RANGE
        | cmd::GET_BATTERY
        | cmd::GET_STATE
        | cmd::SET_AUTO_OFF
        | cmd::GET_AUTO_OFF
        | cmd::GET_QUAT_METHOD => 1,
        _ => return None,
    })
}

fn reply_param_len(code: u8) -> Option<usize> {
    // Events (devices.md §1 "Other events") and the reply table of maselab's driver.
    Some(match code {
        0x80 => 22,
        0x81 => 13,
        0x82 => 9,
        0x83 => 7,
        0x84 => 9,
        0x85 => 6,
        0x86 => 13,
        0x87 => 5,
        0x88 | 0x89 => 1,
        0x8A => 30,
        0x8B => 22,
        0x8C => 12,
        0x8F => 1,
        0x90 => 30,
        0x92 => 8,
        0x93 => 13,
        0x97 | 0x99 | 0x9B => 3,
        0x9D => 2,
        0x9F => 5,
        0xA1 => 3,
        0xA3 | 0xA6 => 1,
        0xAA => 12,
        0xAB => 9,
        0xAD | 0xAF => 1,
        0xB1 => 4,
        0xB3 | 0xB6 => 1,
        0xB7 => 24,
        0xB8 => 60,
        0xB9 => 1,
        0xBA => 5,
        0xBB => 3,
        0xBC => 1,
        0xBD | 0xBE => 12,
        0xD1 | 0xD3 => 1,
        0xD6 => 3,
        0xD8 => 78,
        0xDA => 7,
        0xDC => 28,
        0xDD => 1,
        _ => return None,
    })
}

/// Events the sensor streams back to back while measuring (0x80..=0x8C).
fn is_stream_event(dir: Direction, code: u8) -> bool {
    dir == Direction::ToHost && (rsp::AGS..=0x8C).contains(&code)
}

/// XOR of `bytes` (the BCC when given header through last parameter).
pub fn bcc(bytes: &[u8]) -> u8 {
    bytes.iter().fold(0, |a, &b| a ^ b)
}

/// One encoded frame in a fixed buffer (no allocation).
#[derive(Clone, Copy)]
pub struct FrameBuf {
    bytes: [u8; MAX_FRAME],
    len: usize,
}

impl FrameBuf {
    /// Frames `code` and `params` (header and BCC added). `params` longer than a frame allows
    /// are cut; every code of this module is far below that.
    pub fn new(code: u8, params: &[u8]) -> Self {
        let mut bytes = [0u8; MAX_FRAME];
        let n = params.len().min(MAX_FRAME - 3);
        bytes[0] = HEADER;
        bytes[1] = code;
        bytes[2..2 + n].copy_from_slice(&params[..n]);
        bytes[2 + n] = bcc(&bytes[..2 + n]);
        Self { bytes, len: n + 3 }
    }

    pub fn as_bytes(&self) -> &[u8] {
        &self.bytes[..self.len]
    }

    /// The code byte.
    pub fn code(&self) -> u8 {
        self.bytes[1]
    }
}

impl fmt::Debug for FrameBuf {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "FrameBuf(")?;
        for b in self.as_bytes() {
            write!(f, "{b:02x}")?;
        }
        write!(f, ")")
    }
}

/// A frame with a valid BCC, borrowed from the decoder's buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RawFrame<'a> {
    pub code: u8,
    pub params: &'a [u8],
}

/// What the decoder dropped, by cause.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct DecoderStats {
    /// Frames with a valid BCC handed to the caller.
    pub frames: u64,
    /// Bytes skipped while looking for a header.
    pub garbage_bytes: u64,
    /// Header candidates followed by a code not in the table.
    pub unknown_codes: u64,
    /// Complete frames whose BCC did not match (dropped).
    pub bad_bcc: u64,
    /// Stream events whose BCC matched but whose last byte was a header not followed by
    /// another header: a frame cut short that swallowed the next frame's header (dropped).
    pub suspect: u64,
}

impl DecoderStats {
    /// Everything that went wrong, for a one-line summary.
    pub fn errors(&self) -> u64 {
        self.unknown_codes + self.bad_bcc + self.suspect
    }
}

/// Streaming frame decoder for one direction of the link (no allocation).
#[derive(Clone)]
pub struct Decoder {
    dir: Direction,
    buf: [u8; 2 * MAX_FRAME],
    len: usize,
    stats: DecoderStats,
}

impl fmt::Debug for Decoder {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Decoder")
            .field("dir", &self.dir)
            .field("buffered", &self.len)
            .field("stats", &self.stats)
            .finish()
    }
}

impl Decoder {
    /// A decoder for frames travelling in `dir`.
    pub fn new(dir: Direction) -> Self {
        Self {
            dir,
            buf: [0; 2 * MAX_FRAME],
            len: 0,
            stats: DecoderStats::default(),
        }
    }

    /// Decoder of the host side (replies and events).
    pub fn host() -> Self {
        Self::new(Direction::ToHost)
    }

    /// Decoder of the sensor side (commands), used by the emulator.
    pub fn device() -> Self {
        Self::new(Direction::ToDevice)
    }

    pub fn stats(&self) -> DecoderStats {
        self.stats
    }

    /// Bytes waiting for the rest of their frame.
    pub fn buffered(&self) -> usize {
        self.len
    }

    /// Forgets buffered bytes (after a port reopen); the counters stay.
    pub fn reset(&mut self) {
        self.len = 0;
    }

    /// Feeds received bytes; `f` gets every complete frame with a valid BCC, in order.
    pub fn feed(&mut self, mut data: &[u8], mut f: impl FnMut(RawFrame<'_>)) {
        while !data.is_empty() {
            let room = self.buf.len() - self.len;
            let n = room.min(data.len());
            self.buf[self.len..self.len + n].copy_from_slice(&data[..n]);
            self.len += n;
            data = &data[n..];
            self.process(&mut f);
        }
    }

    fn process(&mut self, f: &mut impl FnMut(RawFrame<'_>)) {
        let mut start = 0;
        loop {
            // Find the next header.
            match self.buf[start..self.len].iter().position(|&b| b == HEADER) {
                Some(p) => {
                    self.stats.garbage_bytes += p as u64;
                    start += p;
                }
                None => {
                    self.stats.garbage_bytes += (self.len - start) as u64;
                    start = self.len;
                    break;
                }
            }
            if self.len - start < 2 {
                break;
            }
            let code = self.buf[start + 1];
            let Some(plen) = param_len(self.dir, code) else {
                self.stats.unknown_codes += 1;
                start += 1;
                continue;
            };
            let total = plen + 3;
            if self.len - start < total {
                break;
            }
            let frame = &self.buf[start..start + total];
            if bcc(&frame[..total - 1]) != frame[total - 1] {
                self.stats.bad_bcc += 1;
                start += 1;
                continue;
            }
            // XOR misses a frame cut short by one byte whose "BCC" is the next frame's header
            // 1 time in 256. A stream event ending in 0x9A must therefore be followed by a
            // header: wait for the next byte, and drop the frame if it is something else.
            if frame[total - 1] == HEADER && is_stream_event(self.dir, code) {
                if start + total >= self.len {
                    break;
                }
                if self.buf[start + total] != HEADER {
                    self.stats.suspect += 1;
                    start += 1;
                    continue;
                }
            }
            self.stats.frames += 1;
            f(RawFrame {
                code,
                params: &frame[2..total - 1],
            });
            start += total;
        }
        self.buf.copy_within(start..self.len, 0);
        self.len -= start;
    }
}

fn u16_le(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}

fn u32_le(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

/// Sign-extends the little-endian 24-bit value at `at`.
pub fn i24_le(b: &[u8], at: usize) -> i32 {
    let v = i32::from(b[at]) | (i32::from(b[at + 1]) << 8) | (i32::from(b[at + 2]) << 16);
    (v << 8) >> 8
}

/// Writes the low 24 bits of `v` (clamped to the i24 range) little-endian at `at`.
pub fn put_i24_le(b: &mut [u8], at: usize, v: i32) {
    let v = v.clamp(I24_MIN, I24_MAX);
    b[at] = v as u8;
    b[at + 1] = (v >> 8) as u8;
    b[at + 2] = (v >> 16) as u8;
}

/// Date and time of the sensor's clock (what 0x11 sets and 0x92 reports).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DeviceClock {
    /// Years since 2000.
    pub year: u8,
    pub month: u8,
    pub day: u8,
    pub hour: u8,
    pub minute: u8,
    pub second: u8,
    pub millis: u16,
}

/// Days from 1970-01-01 to the civil date (proleptic Gregorian).
fn days_from_civil(y: i64, m: u32, d: u32) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let mp = (m + 9) % 12;
    let doy = (153 * mp as i64 + 2) / 5 + d as i64 - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

/// The civil date of a day count since 1970-01-01.
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let y = yoe + era * 400;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (if m <= 2 { y + 1 } else { y }, m, d)
}

/// Milliseconds from 2000-01-01 00:00:00.000 to 1970-01-01 (negative).
const EPOCH_2000_DAYS: i64 = 10_957;

impl DeviceClock {
    pub const WIRE_LEN: usize = 8;

    /// The clock at `ms` milliseconds after 2000-01-01 00:00:00.000 (saturating at year 2255).
    pub fn from_ms_since_2000(ms: u64) -> Self {
        let days = (ms / TICKS_PER_DAY) as i64;
        let in_day = ms % TICKS_PER_DAY;
        let (y, m, d) = civil_from_days(days + EPOCH_2000_DAYS);
        Self {
            year: (y - 2000).clamp(0, 255) as u8,
            month: m as u8,
            day: d as u8,
            hour: (in_day / 3_600_000) as u8,
            minute: (in_day / 60_000 % 60) as u8,
            second: (in_day / 1_000 % 60) as u8,
            millis: (in_day % 1_000) as u16,
        }
    }

    /// Milliseconds since 2000-01-01 00:00:00.000, or `None` when a field is out of range.
    pub fn ms_since_2000(&self) -> Option<u64> {
        let valid = (1..=12).contains(&self.month)
            && (1..=31).contains(&self.day)
            && self.hour < 24
            && self.minute < 60
            && self.second < 60
            && self.millis < 1000;
        if !valid {
            return None;
        }
        let days = days_from_civil(
            2000 + i64::from(self.year),
            u32::from(self.month),
            u32::from(self.day),
        ) - EPOCH_2000_DAYS;
        // Day 31 of a short month rolls into the next month, like `mktime`; still monotonic.
        let ms = days as u64 * TICKS_PER_DAY
            + u64::from(self.hour) * 3_600_000
            + u64::from(self.minute) * 60_000
            + u64::from(self.second) * 1_000
            + u64::from(self.millis);
        Some(ms)
    }

    /// The 8 wire bytes: year−2000, month, day, hour, minute, second, ms (u16 LE).
    pub fn to_wire(&self) -> [u8; 8] {
        let ms = self.millis.to_le_bytes();
        [
            self.year,
            self.month,
            self.day,
            self.hour,
            self.minute,
            self.second,
            ms[0],
            ms[1],
        ]
    }

    pub fn from_wire(b: &[u8]) -> Self {
        Self {
            year: b[0],
            month: b[1],
            day: b[2],
            hour: b[3],
            minute: b[4],
            second: b[5],
            millis: u16_le(b, 6),
        }
    }
}

/// Accel + gyro sampling method (0x16 / 0x97).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AgsMethod {
    /// Sampling period, ms (0 = off, 1–255).
    pub period_ms: u8,
    /// Samples averaged per sent packet (0 = don't send).
    pub average: u8,
    /// Samples averaged per logged record (0 = don't log).
    pub log_average: u8,
}

impl AgsMethod {
    /// Interval between two sent packets, ms (0 when nothing is sent).
    pub fn send_interval_ms(&self) -> u32 {
        u32::from(self.period_ms) * u32::from(self.average)
    }
}

/// Accelerometer full scale (0x22 / 0xA3).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AccRange {
    G2 = 0,
    G4 = 1,
    G8 = 2,
    G16 = 3,
}

impl AccRange {
    pub fn from_code(c: u8) -> Option<Self> {
        Some(match c {
            0 => Self::G2,
            1 => Self::G4,
            2 => Self::G8,
            3 => Self::G16,
            _ => return None,
        })
    }

    pub fn code(self) -> u8 {
        self as u8
    }

    /// Full scale, g.
    pub fn g(self) -> u32 {
        2 << self as u32
    }

    /// Largest raw value (0.1 mg) in this range.
    pub fn max_raw(self) -> i32 {
        self.g() as i32 * 10_000
    }
}

/// Gyroscope full scale (0x25 / 0xA6).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GyroRange {
    Dps250 = 0,
    Dps500 = 1,
    Dps1000 = 2,
    Dps2000 = 3,
}

impl GyroRange {
    pub fn from_code(c: u8) -> Option<Self> {
        Some(match c {
            0 => Self::Dps250,
            1 => Self::Dps500,
            2 => Self::Dps1000,
            3 => Self::Dps2000,
            _ => return None,
        })
    }

    pub fn code(self) -> u8 {
        self as u8
    }

    /// Full scale, °/s.
    pub fn dps(self) -> u32 {
        250 << self as u32
    }

    /// Largest raw value (0.01 °/s) in this range.
    pub fn max_raw(self) -> i32 {
        self.dps() as i32 * 100
    }
}

/// Start / end block of the 0x13 command: `[mode, yy, mo, dd, hh, mi, ss]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Schedule {
    pub start: [u8; 7],
    pub end: [u8; 7],
}

impl Schedule {
    /// Relative start (0,0,1,1,0,0,0) = now; relative end of zero = until stopped.
    pub const NOW_UNTIL_STOPPED: Schedule = Schedule {
        start: [0, 0, 1, 1, 0, 0, 0],
        end: [0; 7],
    };
}

/// The 0x90 reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DeviceInfo {
    /// "APxxxxxxxx".
    pub serial: [u8; 10],
    pub bt_address: [u8; 6],
    pub firmware: [u8; 4],
    /// NUL-padded model name.
    pub model: [u8; 10],
}

fn ascii(b: &[u8]) -> String {
    b.iter()
        .take_while(|&&c| c != 0)
        .map(|&c| {
            if c.is_ascii_graphic() || c == b' ' {
                c as char
            } else {
                '?'
            }
        })
        .collect()
}

impl DeviceInfo {
    pub const WIRE_LEN: usize = 30;

    pub fn serial_str(&self) -> String {
        ascii(&self.serial)
    }

    pub fn model_str(&self) -> String {
        ascii(&self.model)
    }

    /// Bluetooth address as `AA:BB:…`, most significant byte first as the wire carries it.
    pub fn address_str(&self) -> String {
        let a = self.bt_address;
        format!(
            "{:02X}:{:02X}:{:02X}:{:02X}:{:02X}:{:02X}",
            a[0], a[1], a[2], a[3], a[4], a[5]
        )
    }

    pub fn firmware_str(&self) -> String {
        let f = self.firmware;
        format!("{}.{}.{}.{}", f[0], f[1], f[2], f[3])
    }

    pub fn to_wire(&self) -> [u8; 30] {
        let mut b = [0u8; 30];
        b[..10].copy_from_slice(&self.serial);
        b[10..16].copy_from_slice(&self.bt_address);
        b[16..20].copy_from_slice(&self.firmware);
        b[20..30].copy_from_slice(&self.model);
        b
    }

    pub fn from_wire(b: &[u8]) -> Self {
        let mut s = Self {
            serial: [0; 10],
            bt_address: [0; 6],
            firmware: [0; 4],
            model: [0; 10],
        };
        s.serial.copy_from_slice(&b[..10]);
        s.bt_address.copy_from_slice(&b[10..16]);
        s.firmware.copy_from_slice(&b[16..20]);
        s.model.copy_from_slice(&b[20..30]);
        s
    }
}

/// The 0x80 accel + gyro event in wire units.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AgsEvent {
    /// Milliseconds since 00:00:00.000 of the measurement day (wraps at midnight).
    pub tick_ms: u32,
    /// Acceleration x, y, z, 0.1 mg.
    pub acc: [i32; 3],
    /// Angular rate x, y, z, 0.01 °/s.
    pub gyr: [i32; 3],
}

impl AgsEvent {
    pub const WIRE_LEN: usize = 22;

    pub fn from_wire(b: &[u8]) -> Self {
        Self {
            tick_ms: u32_le(b, 0),
            acc: [i24_le(b, 4), i24_le(b, 7), i24_le(b, 10)],
            gyr: [i24_le(b, 13), i24_le(b, 16), i24_le(b, 19)],
        }
    }

    pub fn to_wire(&self) -> [u8; 22] {
        let mut b = [0u8; 22];
        b[..4].copy_from_slice(&self.tick_ms.to_le_bytes());
        for i in 0..3 {
            put_i24_le(&mut b, 4 + 3 * i, self.acc[i]);
            put_i24_le(&mut b, 13 + 3 * i, self.gyr[i]);
        }
        b
    }

    /// Acceleration, m/s².
    pub fn acc_ms2(&self) -> [f32; 3] {
        self.acc.map(acc_raw_to_ms2)
    }

    /// Angular velocity, rad/s.
    pub fn gyr_rads(&self) -> [f32; 3] {
        self.gyr.map(gyr_raw_to_rads)
    }
}

/// 0.1 mg → m/s².
pub fn acc_raw_to_ms2(raw: i32) -> f32 {
    (f64::from(raw) * ACC_LSB_G * STANDARD_GRAVITY) as f32
}

/// 0.01 °/s → rad/s.
pub fn gyr_raw_to_rads(raw: i32) -> f32 {
    (f64::from(raw) * GYR_LSB_DPS).to_radians() as f32
}

/// m/s² → 0.1 mg, rounded and clamped to the i24 range (the emulator's encoder).
pub fn acc_ms2_to_raw(v: f64) -> i32 {
    let r = (v / STANDARD_GRAVITY / ACC_LSB_G).round();
    if r.is_nan() {
        0
    } else {
        r.clamp(f64::from(I24_MIN), f64::from(I24_MAX)) as i32
    }
}

/// rad/s → 0.01 °/s, rounded and clamped to the i24 range.
pub fn gyr_rads_to_raw(v: f64) -> i32 {
    let r = (v.to_degrees() / GYR_LSB_DPS).round();
    if r.is_nan() {
        0
    } else {
        r.clamp(f64::from(I24_MIN), f64::from(I24_MAX)) as i32
    }
}

/// A decoded sensor → host frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reply {
    Ags(AgsEvent),
    /// 0x8F: true when the sensor accepted the command.
    Ack(bool),
    DeviceInfo(DeviceInfo),
    Clock(DeviceClock),
    /// 0x93: the schedule the sensor accepted (reserved flag, start yy..ss, end yy..ss).
    StartAccepted([u8; 13]),
    AgsMethod(AgsMethod),
    /// Raw range codes (may be out of the known set on a newer firmware).
    AccRange(u8),
    GyroRange(u8),
    /// 0xBB: the three bytes; byte 2 is the remaining charge in % on the TSND121.
    Battery([u8; 3]),
    State(u8),
    Started,
    Ended(u8),
    /// Any other code with a known length.
    Other(u8),
}

impl Reply {
    /// Interprets a frame; `None` when its code is not a known reply (the decoder only passes
    /// codes of its direction, so this happens only for frames of the other direction).
    pub fn parse(f: RawFrame<'_>) -> Option<Reply> {
        let p = f.params;
        if reply_param_len(f.code) != Some(p.len()) {
            return None;
        }
        Some(match f.code {
            rsp::AGS => Reply::Ags(AgsEvent::from_wire(p)),
            rsp::ACK => Reply::Ack(p[0] == 0),
            rsp::DEVICE_INFO => Reply::DeviceInfo(DeviceInfo::from_wire(p)),
            rsp::CLOCK => Reply::Clock(DeviceClock::from_wire(p)),
            rsp::START => {
                let mut b = [0u8; 13];
                b.copy_from_slice(p);
                Reply::StartAccepted(b)
            }
            rsp::AGS_METHOD => Reply::AgsMethod(AgsMethod {
                period_ms: p[0],
                average: p[1],
                log_average: p[2],
            }),
            rsp::ACC_RANGE => Reply::AccRange(p[0]),
            rsp::GYRO_RANGE => Reply::GyroRange(p[0]),
            rsp::BATTERY => Reply::Battery([p[0], p[1], p[2]]),
            rsp::STATE => Reply::State(p[0]),
            rsp::STARTED => Reply::Started,
            rsp::ENDED => Reply::Ended(p[0]),
            c => Reply::Other(c),
        })
    }

    /// The reply code this variant travels under.
    pub fn code(&self) -> u8 {
        match self {
            Reply::Ags(_) => rsp::AGS,
            Reply::Ack(_) => rsp::ACK,
            Reply::DeviceInfo(_) => rsp::DEVICE_INFO,
            Reply::Clock(_) => rsp::CLOCK,
            Reply::StartAccepted(_) => rsp::START,
            Reply::AgsMethod(_) => rsp::AGS_METHOD,
            Reply::AccRange(_) => rsp::ACC_RANGE,
            Reply::GyroRange(_) => rsp::GYRO_RANGE,
            Reply::Battery(_) => rsp::BATTERY,
            Reply::State(_) => rsp::STATE,
            Reply::Started => rsp::STARTED,
            Reply::Ended(_) => rsp::ENDED,
            Reply::Other(c) => *c,
        }
    }

    /// Encodes the reply (the emulator's side). `Other` encodes zeroed parameters.
    pub fn encode(&self) -> FrameBuf {
        match self {
            Reply::Ags(e) => FrameBuf::new(rsp::AGS, &e.to_wire()),
            Reply::Ack(ok) => FrameBuf::new(rsp::ACK, &[u8::from(!ok)]),
            Reply::DeviceInfo(d) => FrameBuf::new(rsp::DEVICE_INFO, &d.to_wire()),
            Reply::Clock(c) => FrameBuf::new(rsp::CLOCK, &c.to_wire()),
            Reply::StartAccepted(b) => FrameBuf::new(rsp::START, b),
            Reply::AgsMethod(m) => {
                FrameBuf::new(rsp::AGS_METHOD, &[m.period_ms, m.average, m.log_average])
            }
            Reply::AccRange(r) => FrameBuf::new(rsp::ACC_RANGE, &[*r]),
            Reply::GyroRange(r) => FrameBuf::new(rsp::GYRO_RANGE, &[*r]),
            Reply::Battery(b) => FrameBuf::new(rsp::BATTERY, b),
            Reply::State(s) => FrameBuf::new(rsp::STATE, &[*s]),
            Reply::Started => FrameBuf::new(rsp::STARTED, &[0]),
            Reply::Ended(r) => FrameBuf::new(rsp::ENDED, &[*r]),
            Reply::Other(c) => {
                let n = reply_param_len(*c).unwrap_or(0);
                FrameBuf::new(*c, &[0u8; MAX_FRAME][..n])
            }
        }
    }
}

/// A host → sensor command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    DeviceInfo,
    SetClock(DeviceClock),
    GetClock,
    Start(Schedule),
    Stop,
    SetAgsMethod(AgsMethod),
    GetAgsMethod,
    SetAccRange(u8),
    GetAccRange,
    SetGyroRange(u8),
    GetGyroRange,
    GetBattery,
    GetState,
    /// Any other command with a known length (the emulator refuses it).
    Other(u8),
}

impl Command {
    pub fn code(&self) -> u8 {
        match self {
            Command::DeviceInfo => cmd::DEVICE_INFO,
            Command::SetClock(_) => cmd::SET_CLOCK,
            Command::GetClock => cmd::GET_CLOCK,
            Command::Start(_) => cmd::START,
            Command::Stop => cmd::STOP,
            Command::SetAgsMethod(_) => cmd::SET_AGS_METHOD,
            Command::GetAgsMethod => cmd::GET_AGS_METHOD,
            Command::SetAccRange(_) => cmd::SET_ACC_RANGE,
            Command::GetAccRange => cmd::GET_ACC_RANGE,
            Command::SetGyroRange(_) => cmd::SET_GYRO_RANGE,
            Command::GetGyroRange => cmd::GET_GYRO_RANGE,
            Command::GetBattery => cmd::GET_BATTERY,
            Command::GetState => cmd::GET_STATE,
            Command::Other(c) => *c,
        }
    }

    /// The reply code the sensor answers this command with.
    pub fn reply_code(&self) -> u8 {
        match self {
            Command::DeviceInfo => rsp::DEVICE_INFO,
            Command::GetClock => rsp::CLOCK,
            Command::Start(_) => rsp::START,
            Command::GetAgsMethod => rsp::AGS_METHOD,
            Command::GetAccRange => rsp::ACC_RANGE,
            Command::GetGyroRange => rsp::GYRO_RANGE,
            Command::GetBattery => rsp::BATTERY,
            Command::GetState => rsp::STATE,
            _ => rsp::ACK,
        }
    }

    pub fn encode(&self) -> FrameBuf {
        let code = self.code();
        match self {
            Command::SetClock(c) => FrameBuf::new(code, &c.to_wire()),
            Command::Start(s) => {
                let mut p = [0u8; 14];
                p[..7].copy_from_slice(&s.start);
                p[7..].copy_from_slice(&s.end);
                FrameBuf::new(code, &p)
            }
            Command::SetAgsMethod(m) => {
                FrameBuf::new(code, &[m.period_ms, m.average, m.log_average])
            }
            Command::SetAccRange(r) | Command::SetGyroRange(r) => FrameBuf::new(code, &[*r]),
            Command::Other(c) => {
                let n = command_param_len(*c).unwrap_or(1);
                FrameBuf::new(code, &[0u8; MAX_FRAME][..n])
            }
            _ => FrameBuf::new(code, &[0]),
        }
    }

    /// Interprets a frame of the sensor side; `None` when the code is not a command.
    pub fn parse(f: RawFrame<'_>) -> Option<Command> {
        let p = f.params;
        if command_param_len(f.code) != Some(p.len()) {
            return None;
        }
        Some(match f.code {
            cmd::DEVICE_INFO => Command::DeviceInfo,
            cmd::SET_CLOCK => Command::SetClock(DeviceClock::from_wire(p)),
            cmd::GET_CLOCK => Command::GetClock,
            cmd::START => {
                let mut s = Schedule {
                    start: [0; 7],
                    end: [0; 7],
                };
                s.start.copy_from_slice(&p[..7]);
                s.end.copy_from_slice(&p[7..]);
                Command::Start(s)
            }
            cmd::STOP => Command::Stop,
            cmd::SET_AGS_METHOD => Command::SetAgsMethod(AgsMethod {
                period_ms: p[0],
                average: p[1],
                log_average: p[2],
            }),
            cmd::GET_AGS_METHOD => Command::GetAgsMethod,
            cmd::SET_ACC_RANGE => Command::SetAccRange(p[0]),
            cmd::GET_ACC_RANGE => Command::GetAccRange,
            cmd::SET_GYRO_RANGE => Command::SetGyroRange(p[0]),
            cmd::GET_GYRO_RANGE => Command::GetGyroRange,
            cmd::GET_BATTERY => Command::GetBattery,
            cmd::GET_STATE => Command::GetState,
            c => Command::Other(c),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decode_all(dir: Direction, bytes: &[u8]) -> (Vec<(u8, Vec<u8>)>, DecoderStats) {
        let mut d = Decoder::new(dir);
        let mut out = Vec::new();
        d.feed(bytes, |f| out.push((f.code, f.params.to_vec())));
        (out, d.stats())
    }

    #[test]
    fn bcc_is_xor_from_header_through_params() {
        let f = FrameBuf::new(0x12, &[0x00]);
        assert_eq!(f.as_bytes(), &[0x9A, 0x12, 0x00, 0x9A ^ 0x12]);
        let f = Command::Stop.encode();
        assert_eq!(f.as_bytes(), &[0x9A, 0x15, 0x00, 0x8F]);
    }

    #[test]
    fn i24_round_trips_and_sign_extends() {
        let mut b = [0u8; 3];
        for v in [
            0, 1, -1, 160_000, -160_000, 200_000, -200_000, I24_MAX, I24_MIN,
        ] {
            put_i24_le(&mut b, 0, v);
            assert_eq!(i24_le(&b, 0), v, "{v}");
        }
        assert_eq!(i24_le(&[0xFF, 0xFF, 0xFF], 0), -1);
        assert_eq!(i24_le(&[0x00, 0x00, 0x80], 0), I24_MIN);
        put_i24_le(&mut b, 0, 1 << 24);
        assert_eq!(i24_le(&b, 0), I24_MAX, "clamped");
    }

    #[test]
    fn ags_event_decodes_the_documented_layout() {
        // tick 0x01020304 ms, acc x = +1 g (10000), y = −16 g, z = 123; gyro 2000 dps, −1, 0.
        let mut p = vec![0x04, 0x03, 0x02, 0x01];
        for v in [10_000i32, -160_000, 123, 200_000, -1, 0] {
            let mut b = [0u8; 3];
            put_i24_le(&mut b, 0, v);
            p.extend_from_slice(&b);
        }
        let frame = FrameBuf::new(rsp::AGS, &p);
        let (frames, stats) = decode_all(Direction::ToHost, frame.as_bytes());
        assert_eq!(stats.frames, 1);
        let reply = Reply::parse(RawFrame {
            code: frames[0].0,
            params: &frames[0].1,
        })
        .unwrap();
        let Reply::Ags(e) = reply else {
            panic!("{reply:?}")
        };
        assert_eq!(e.tick_ms, 0x0102_0304);
        assert_eq!(e.acc, [10_000, -160_000, 123]);
        assert_eq!(e.gyr, [200_000, -1, 0]);
        let a = e.acc_ms2();
        assert!((a[0] - 9.80665).abs() < 1e-5);
        assert!((a[1] + 16.0 * 9.80665).abs() < 1e-4);
        let g = e.gyr_rads();
        assert!((g[0] - 2000f32.to_radians()).abs() < 1e-4);
        assert_eq!(e.to_wire().to_vec(), p);
    }

    #[test]
    fn quantisation_is_within_half_an_lsb() {
        for v in [0.0, 9.81, -3.3, 150.0, -156.9] {
            let back = f64::from(acc_raw_to_ms2(acc_ms2_to_raw(v)));
            assert!(
                (back - v).abs() <= 0.5 * ACC_LSB_G * STANDARD_GRAVITY + 1e-5,
                "{v}"
            );
        }
        for v in [0.0, 1.0, -7.5, 30.0] {
            let back = f64::from(gyr_raw_to_rads(gyr_rads_to_raw(v)));
            assert!(
                (back - v).abs() <= 0.5 * GYR_LSB_DPS.to_radians() + 1e-6,
                "{v}"
            );
        }
        assert_eq!(acc_ms2_to_raw(f64::NAN), 0);
        assert_eq!(acc_ms2_to_raw(1e12), I24_MAX);
    }

    #[test]
    fn decoder_resyncs_after_garbage_bad_bcc_and_unknown_codes() {
        let good1 = Reply::Ack(true).encode();
        let good2 = Reply::State(state::BT_COMMAND).encode();
        let mut bad = Reply::Clock(DeviceClock::default())
            .encode()
            .as_bytes()
            .to_vec();
        *bad.last_mut().unwrap() ^= 0x55;
        let mut stream = vec![0x00, 0x11, 0x9A, 0x7F]; // garbage, a header with an unknown code
        stream.extend_from_slice(good1.as_bytes());
        stream.extend_from_slice(&bad);
        stream.extend_from_slice(good2.as_bytes());
        let (frames, stats) = decode_all(Direction::ToHost, &stream);
        assert_eq!(
            frames,
            vec![(rsp::ACK, vec![0]), (rsp::STATE, vec![state::BT_COMMAND])]
        );
        assert_eq!(stats.frames, 2);
        assert_eq!(stats.bad_bcc, 1);
        assert_eq!(stats.unknown_codes, 1);
        assert!(stats.garbage_bytes >= 3);
    }

    #[test]
    fn a_frame_cut_short_does_not_hide_the_next_one() {
        // Drop one byte from the middle of a data frame: its "BCC" is then the next frame's
        // header, the check fails and the next frame is still found.
        let e = AgsEvent {
            tick_ms: 5,
            acc: [1, 2, 3],
            gyr: [4, 5, 6],
        };
        let mut a = Reply::Ags(e).encode().as_bytes().to_vec();
        a.remove(10);
        let b = Reply::Ags(AgsEvent { tick_ms: 6, ..e }).encode();
        a.extend_from_slice(b.as_bytes());
        let (frames, stats) = decode_all(Direction::ToHost, &a);
        assert_eq!(frames.len(), 1);
        assert_eq!(frames[0].1[0], 6);
        assert_eq!(stats.bad_bcc, 1);
    }

    #[test]
    fn a_cut_frame_whose_xor_matches_is_caught_by_the_lookahead() {
        // A frame's bytes XOR to zero, so a frame missing one byte XORs to that byte: cut the
        // byte 0x9A (acc z, low byte) and the XOR matches the next frame's header.
        let next = Reply::Ags(AgsEvent {
            tick_ms: 99,
            acc: [0; 3],
            gyr: [0; 3],
        })
        .encode();
        let mut cut = Reply::Ags(AgsEvent {
            tick_ms: 5,
            acc: [7, -8, 0x9A],
            gyr: [1, 2, 3],
        })
        .encode()
        .as_bytes()
        .to_vec();
        assert_eq!(cut.remove(12), HEADER);
        assert_eq!(bcc(&cut), HEADER);
        let mut stream = cut.clone();
        stream.extend_from_slice(next.as_bytes());
        let (frames, stats) = decode_all(Direction::ToHost, &stream);
        assert_eq!(frames.len(), 1);
        assert_eq!(frames[0].1[0], 99);
        assert_eq!(stats.suspect, 1);
        assert_eq!(stats.bad_bcc, 0);
        // A valid event ending in 0x9A waits for the next byte before it is delivered.
        let valid = (0u32..)
            .map(|t| {
                Reply::Ags(AgsEvent {
                    tick_ms: t,
                    acc: [1; 3],
                    gyr: [2; 3],
                })
                .encode()
            })
            .find(|f| *f.as_bytes().last().unwrap() == HEADER)
            .unwrap();
        let mut d = Decoder::host();
        let mut n = 0;
        d.feed(valid.as_bytes(), |_| n += 1);
        assert_eq!(n, 0, "held back");
        d.feed(next.as_bytes(), |_| n += 1);
        assert_eq!(n, 2);
        // Replies are not held back (the sensor sends one and waits).
        let mut d = Decoder::host();
        let mut got = 0;
        let clock = (0u16..)
            .map(|ms| {
                Reply::Clock(DeviceClock {
                    millis: ms,
                    ..DeviceClock::default()
                })
                .encode()
            })
            .find(|f| *f.as_bytes().last().unwrap() == HEADER)
            .unwrap();
        d.feed(clock.as_bytes(), |_| got += 1);
        assert_eq!(got, 1);
    }

    #[test]
    fn decoder_handles_byte_by_byte_input() {
        let frames: Vec<FrameBuf> = (0..50)
            .map(|i| {
                Reply::Ags(AgsEvent {
                    tick_ms: i,
                    acc: [i as i32; 3],
                    gyr: [-(i as i32); 3],
                })
                .encode()
            })
            .collect();
        let mut d = Decoder::host();
        let mut n = 0;
        for f in &frames {
            for &b in f.as_bytes() {
                d.feed(&[b], |fr| {
                    assert_eq!(fr.code, rsp::AGS);
                    n += 1;
                });
            }
        }
        assert_eq!(n, 50);
        assert_eq!(d.buffered(), 0);
        assert_eq!(d.stats().garbage_bytes, 0);
    }

    #[test]
    fn commands_round_trip_through_the_device_decoder() {
        let cmds = [
            Command::DeviceInfo,
            Command::SetClock(DeviceClock {
                year: 26,
                month: 3,
                day: 14,
                hour: 15,
                minute: 9,
                second: 26,
                millis: 535,
            }),
            Command::GetClock,
            Command::Start(Schedule::NOW_UNTIL_STOPPED),
            Command::Stop,
            Command::SetAgsMethod(AgsMethod {
                period_ms: 1,
                average: 1,
                log_average: 0,
            }),
            Command::GetAgsMethod,
            Command::SetAccRange(3),
            Command::GetAccRange,
            Command::SetGyroRange(3),
            Command::GetGyroRange,
            Command::GetBattery,
            Command::GetState,
        ];
        let mut stream = Vec::new();
        for c in &cmds {
            stream.extend_from_slice(c.encode().as_bytes());
        }
        let mut d = Decoder::device();
        let mut got = Vec::new();
        d.feed(&stream, |f| got.push(Command::parse(f).unwrap()));
        assert_eq!(got, cmds);
    }

    #[test]
    fn replies_round_trip() {
        let replies = [
            Reply::Ack(true),
            Reply::Ack(false),
            Reply::DeviceInfo(DeviceInfo {
                serial: *b"AP09181234",
                bt_address: [0, 1, 2, 3, 4, 5],
                firmware: [1, 2, 3, 4],
                model: *b"TSND151\0\0\0",
            }),
            Reply::Clock(DeviceClock::from_ms_since_2000(123_456_789_012)),
            Reply::StartAccepted([1; 13]),
            Reply::AgsMethod(AgsMethod {
                period_ms: 2,
                average: 5,
                log_average: 0,
            }),
            Reply::AccRange(3),
            Reply::GyroRange(2),
            Reply::Battery([1, 2, 80]),
            Reply::State(3),
            Reply::Started,
            Reply::Ended(0),
        ];
        for r in replies {
            let f = r.encode();
            let mut d = Decoder::host();
            let mut got = None;
            d.feed(f.as_bytes(), |fr| got = Reply::parse(fr));
            assert_eq!(got, Some(r), "{f:?}");
        }
        let info = DeviceInfo {
            serial: *b"AP09181234",
            bt_address: [0xAA, 1, 2, 3, 4, 0xFF],
            firmware: [1, 2, 3, 4],
            model: *b"TSND151\0\0\0",
        };
        assert_eq!(info.serial_str(), "AP09181234");
        assert_eq!(info.model_str(), "TSND151");
        assert_eq!(info.address_str(), "AA:01:02:03:04:FF");
    }

    #[test]
    fn device_clock_converts_to_and_from_ms() {
        let c = DeviceClock {
            year: 24,
            month: 2,
            day: 29,
            hour: 23,
            minute: 59,
            second: 59,
            millis: 999,
        };
        let ms = c.ms_since_2000().unwrap();
        assert_eq!(DeviceClock::from_ms_since_2000(ms), c);
        let next = DeviceClock::from_ms_since_2000(ms + 1);
        assert_eq!((next.month, next.day, next.hour, next.millis), (3, 1, 0, 0));
        assert_eq!(
            DeviceClock {
                year: 0,
                month: 1,
                day: 1,
                ..DeviceClock::default()
            }
            .ms_since_2000(),
            Some(0)
        );
        assert_eq!(DeviceClock::default().ms_since_2000(), None, "month 0");
        let bad = DeviceClock { millis: 1000, ..c };
        assert_eq!(bad.ms_since_2000(), None);
    }

    #[test]
    fn ranges_have_the_documented_scales() {
        assert_eq!(AccRange::G16.max_raw(), 160_000);
        assert_eq!(AccRange::G2.g(), 2);
        assert_eq!(GyroRange::Dps2000.max_raw(), 200_000);
        assert_eq!(GyroRange::Dps250.dps(), 250);
        assert_eq!(AccRange::from_code(4), None);
        assert_eq!(GyroRange::from_code(2), Some(GyroRange::Dps1000));
    }
}
