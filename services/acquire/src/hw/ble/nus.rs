//! The insole frame for DIY firmware on the Nordic UART Service (NUS).
//!
//! NUS is a plain byte pipe (the device notifies on TX `6E400003-…`), so the bytes need their
//! own framing. This one follows the board protocol of the project (`docs/board-protocol.md`)
//! and is documented in `docs/hardware.md`:
//!
//! ```text
//! offset  size  field
//! 0       2     sync 0xA5 0x5A
//! 2       1     LEN: payload bytes (0..=64)
//! 3       1     TYPE (0x01 = FORCE)
//! 4       1     SEQ: +1 per frame, wrapping
//! 5       LEN   payload
//! 5+LEN   2     CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) over LEN..payload, little-endian
//!
//! FORCE payload (LEN = 6 + 2·cells):
//! 0       4     device time, µs, u32 LE (wraps after 71.6 min)
//! 4       1     foot: 0 = left, 1 = right, 0xFF = the side the connection was configured for
//! 5       1     cell mask: bit 0 heel, 1 mid, 2 toe, 3 aux (the project's slots)
//! 6       2·n   one u16 LE per set bit, in slot order: force in 0.1 N; 0xFFFF = no reading
//! ```
//!
//! A three-cell frame is 19 bytes and fits one notification at the default ATT MTU (20-byte
//! payload); frames may also be split across or packed into notifications, since
//! [`NusDecoder`] works on the byte stream. It resynchronises like the TSND decoder: on a bad
//! length or CRC it drops one byte and searches for the next sync word.

/// Sync word.
pub const SYNC: [u8; 2] = [0xA5, 0x5A];
/// Largest payload.
pub const MAX_PAYLOAD: usize = 64;
/// Sync, LEN, TYPE, SEQ and CRC.
pub const OVERHEAD: usize = 7;
pub const MAX_FRAME: usize = MAX_PAYLOAD + OVERHEAD;

/// Frame types.
pub mod frame_type {
    pub const FORCE: u8 = 0x01;
}

/// Foot value meaning "the connection's side".
pub const FOOT_FROM_LINK: u8 = 0xFF;
/// Force value meaning "no reading".
pub const NO_READING: u16 = 0xFFFF;
/// Force unit: 0.1 N.
pub const FORCE_LSB_N: f32 = 0.1;

/// CRC-16/CCITT-FALSE.
pub fn crc16(bytes: &[u8]) -> u16 {
    let mut crc: u16 = 0xFFFF;
    for &b in bytes {
        crc ^= u16::from(b) << 8;
        for _ in 0..8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x1021
            } else {
                crc << 1
            };
        }
    }
    crc
}

/// One FORCE frame, decoded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ForceFrame {
    pub seq: u8,
    pub device_us: u32,
    /// 0 / 1, or `None` for [`FOOT_FROM_LINK`].
    pub foot: Option<u32>,
    /// Slots present in the frame.
    pub cell_mask: u8,
    /// Force per slot, N (0 where absent or no reading).
    pub force: [f32; 4],
    /// Slots with a reading (`cell_mask` minus the 0xFFFF ones).
    pub valid_mask: u32,
}

/// Counters of the decoder.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct NusStats {
    pub frames: u64,
    pub garbage_bytes: u64,
    pub bad_len: u64,
    pub bad_crc: u64,
    /// Valid frames of a type other than FORCE (ignored).
    pub unknown_type: u64,
    /// FORCE frames whose payload does not match its cell mask, or with a foot other than
    /// 0, 1, 0xFF.
    pub bad_payload: u64,
}

/// Encodes a FORCE frame (the firmware's side; tests and the replay writer use it). `force`
/// is indexed by slot; a slot not in `cell_mask` is skipped, a `None` reading is sent as
/// 0xFFFF.
pub fn encode_force(
    seq: u8,
    device_us: u32,
    foot: u8,
    cell_mask: u8,
    force: [Option<f32>; 4],
) -> ([u8; MAX_FRAME], usize) {
    let mut f = [0u8; MAX_FRAME];
    let mask = cell_mask & 0x0F;
    let n = mask.count_ones() as usize;
    let len = 6 + 2 * n;
    f[..2].copy_from_slice(&SYNC);
    f[2] = len as u8;
    f[3] = frame_type::FORCE;
    f[4] = seq;
    f[5..9].copy_from_slice(&device_us.to_le_bytes());
    f[9] = foot;
    f[10] = mask;
    let mut at = 11;
    for (slot, v) in force.iter().enumerate() {
        if mask & (1 << slot) == 0 {
            continue;
        }
        let raw = match v {
            Some(n) => (n / FORCE_LSB_N)
                .round()
                .clamp(0.0, f32::from(NO_READING - 1)) as u16,
            None => NO_READING,
        };
        f[at..at + 2].copy_from_slice(&raw.to_le_bytes());
        at += 2;
    }
    let crc = crc16(&f[2..at]);
    f[at..at + 2].copy_from_slice(&crc.to_le_bytes());
    (f, at + 2)
}

/// Interprets a FORCE payload.
pub fn parse_force(seq: u8, p: &[u8]) -> Option<ForceFrame> {
    if p.len() < 6 {
        return None;
    }
    let mask = p[5];
    if mask & 0xF0 != 0 || p.len() != 6 + 2 * mask.count_ones() as usize {
        return None;
    }
    let foot = match p[4] {
        0 => Some(0),
        1 => Some(1),
        FOOT_FROM_LINK => None,
        _ => return None,
    };
    let mut force = [0f32; 4];
    let mut valid = 0u32;
    let mut at = 6;
    for (slot, f) in force.iter_mut().enumerate() {
        if mask & (1 << slot) == 0 {
            continue;
        }
        let raw = u16::from_le_bytes([p[at], p[at + 1]]);
        at += 2;
        if raw != NO_READING {
            *f = f32::from(raw) * FORCE_LSB_N;
            valid |= 1 << slot;
        }
    }
    Some(ForceFrame {
        seq,
        device_us: u32::from_le_bytes([p[0], p[1], p[2], p[3]]),
        foot,
        cell_mask: mask,
        force,
        valid_mask: valid,
    })
}

/// Streaming decoder of the NUS byte stream (no allocation).
#[derive(Debug, Clone)]
pub struct NusDecoder {
    buf: [u8; 2 * MAX_FRAME],
    len: usize,
    stats: NusStats,
}

impl Default for NusDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl NusDecoder {
    pub fn new() -> Self {
        Self {
            buf: [0; 2 * MAX_FRAME],
            len: 0,
            stats: NusStats::default(),
        }
    }

    pub fn stats(&self) -> NusStats {
        self.stats
    }

    /// Bytes of a partial frame waiting for the rest.
    pub fn buffered(&self) -> usize {
        self.len
    }

    /// Forgets a partial frame (after a reconnection).
    pub fn reset(&mut self) {
        self.len = 0;
    }

    /// Feeds notification bytes; `f` gets every valid FORCE frame.
    pub fn feed(&mut self, mut data: &[u8], mut f: impl FnMut(ForceFrame)) {
        while !data.is_empty() {
            let n = (self.buf.len() - self.len).min(data.len());
            self.buf[self.len..self.len + n].copy_from_slice(&data[..n]);
            self.len += n;
            data = &data[n..];
            self.process(&mut f);
        }
    }

    fn process(&mut self, f: &mut impl FnMut(ForceFrame)) {
        let mut start = 0;
        loop {
            let avail = &self.buf[start..self.len];
            let Some(p) = avail.windows(2).position(|w| w == SYNC) else {
                // Keep a trailing first sync byte: its partner may come next.
                let keep = usize::from(avail.last() == Some(&SYNC[0]));
                self.stats.garbage_bytes += (avail.len() - keep) as u64;
                start = self.len - keep;
                break;
            };
            self.stats.garbage_bytes += p as u64;
            start += p;
            if self.len - start < 3 {
                break;
            }
            let len = usize::from(self.buf[start + 2]);
            if len > MAX_PAYLOAD {
                self.stats.bad_len += 1;
                start += 1;
                continue;
            }
            let total = len + OVERHEAD;
            if self.len - start < total {
                break;
            }
            let frame = &self.buf[start..start + total];
            let crc = u16::from_le_bytes([frame[total - 2], frame[total - 1]]);
            if crc16(&frame[2..total - 2]) != crc {
                self.stats.bad_crc += 1;
                start += 1;
                continue;
            }
            self.stats.frames += 1;
            let (ty, seq, payload) = (frame[3], frame[4], &frame[5..5 + len]);
            if ty != frame_type::FORCE {
                self.stats.unknown_type += 1;
            } else if let Some(ff) = parse_force(seq, payload) {
                f(ff);
            } else {
                self.stats.bad_payload += 1;
            }
            start += total;
        }
        self.buf.copy_within(start..self.len, 0);
        self.len -= start;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frames(bytes: &[u8]) -> (Vec<ForceFrame>, NusStats) {
        let mut d = NusDecoder::new();
        let mut out = Vec::new();
        d.feed(bytes, |f| out.push(f));
        (out, d.stats())
    }

    #[test]
    fn crc_matches_the_standard_check_value() {
        assert_eq!(crc16(b"123456789"), 0x29B1);
        assert_eq!(crc16(b""), 0xFFFF);
    }

    #[test]
    fn a_three_cell_frame_fits_one_default_notification_and_round_trips() {
        let (f, n) = encode_force(
            7,
            123_456_789,
            1,
            0b0111,
            [Some(512.3), Some(0.0), None, None],
        );
        assert_eq!(n, 19);
        let (got, stats) = frames(&f[..n]);
        assert_eq!(stats.frames, 1);
        let g = got[0];
        assert_eq!(g.seq, 7);
        assert_eq!(g.device_us, 123_456_789);
        assert_eq!(g.foot, Some(1));
        assert_eq!(g.cell_mask, 0b0111);
        assert_eq!(g.valid_mask, 0b0011, "toe had no reading");
        assert_eq!(g.force[0], 5123.0 * FORCE_LSB_N);
        assert_eq!(g.force[1], 0.0);
        assert_eq!(g.force[2], 0.0);
    }

    #[test]
    fn documented_byte_layout() {
        let (f, n) = encode_force(
            0x10,
            0x0403_0201,
            FOOT_FROM_LINK,
            0b0101,
            [Some(1.0), None, Some(25.6), None],
        );
        // 10 × 0.1 N = 0x000A, 256 × 0.1 N = 0x0100.
        assert_eq!(
            &f[..n - 2],
            &[
                0xA5, 0x5A, 10, 0x01, 0x10, 0x01, 0x02, 0x03, 0x04, 0xFF, 0b0101, 0x0A, 0x00, 0x00,
                0x01
            ]
        );
        let (got, _) = frames(&f[..n]);
        assert_eq!(got[0].foot, None);
        assert_eq!(got[0].valid_mask, 0b0101);
    }

    #[test]
    fn resyncs_across_split_notifications_garbage_and_corruption() {
        let mut stream = vec![0x00, 0xA5, 0x13, 0xA5]; // garbage with a false sync byte
        let mut expect = Vec::new();
        for i in 0..20u8 {
            let (mut f, n) = encode_force(
                i,
                u32::from(i) * 5000,
                0,
                0b0111,
                [Some(f32::from(i)), Some(1.0), Some(2.0), None],
            );
            if i == 5 {
                f[8] ^= 0x40; // payload corrupted: CRC fails
            } else if i == 9 {
                f[2] = 200; // impossible length
            } else {
                expect.push(i);
            }
            stream.extend_from_slice(&f[..n]);
        }
        // Deliver in 20-byte notifications, like a BLE link would.
        let mut d = NusDecoder::new();
        let mut got = Vec::new();
        for chunk in stream.chunks(20) {
            d.feed(chunk, |f| got.push(f.seq));
        }
        assert_eq!(got, expect);
        let s = d.stats();
        assert_eq!(s.bad_crc, 1);
        assert!(s.bad_len >= 1);
    }

    #[test]
    fn bad_payloads_and_unknown_types_are_counted() {
        // Cell mask says 3 cells, LEN says 1.
        let mut f = vec![0xA5, 0x5A, 8, 0x01, 0, 0, 0, 0, 0, 0, 0b0111, 1, 0];
        let crc = crc16(&f[2..]);
        f.extend_from_slice(&crc.to_le_bytes());
        let mut g = vec![0xA5, 0x5A, 1, 0x7E, 0, 42];
        let crc = crc16(&g[2..]);
        g.extend_from_slice(&crc.to_le_bytes());
        f.extend_from_slice(&g);
        let (got, s) = frames(&f);
        assert!(got.is_empty());
        assert_eq!((s.frames, s.bad_payload, s.unknown_type), (2, 1, 1));
        assert!(parse_force(0, &[0, 0, 0, 0, 2, 0]).is_none(), "foot 2");
    }
}
