//! WitMotion WT901BLE / BWT901BLE5.0 notifications.
//!
//! The sensor notifies on `0000ffe4-0000-1000-8000-00805f9a34fb` (service `…ffe5…`; note the
//! `9a34fb` ending, not the Bluetooth base `9b34fb`). A data packet is 20 bytes: `55 61`, then
//! nine i16 little-endian values: acceleration x y z (raw / 32768 × 16 g), angular rate x y z
//! (raw / 32768 × 2000 °/s) and roll, pitch, yaw (raw / 32768 × 180°). There is no timestamp and
//! no checksum. Register replies come as `55 71` packets of the same size and are skipped.
//! A notification may carry several packets back to back; bytes that do not start a packet are
//! skipped one at a time and counted.

use uuid::Uuid;

use crate::hw::tsnd::protocol::STANDARD_GRAVITY;

pub const SERVICE: Uuid = Uuid::from_u128(0x0000ffe5_0000_1000_8000_00805f9a34fb);
pub const NOTIFY: Uuid = Uuid::from_u128(0x0000ffe4_0000_1000_8000_00805f9a34fb);
pub const WRITE: Uuid = Uuid::from_u128(0x0000ffe9_0000_1000_8000_00805f9a34fb);

pub const PACKET_LEN: usize = 20;
pub const FLAG: u8 = 0x55;
pub const DATA: u8 = 0x61;
pub const REGISTER: u8 = 0x71;

/// One data packet in SI units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Wt901Sample {
    /// m/s².
    pub acc: [f32; 3],
    /// rad/s.
    pub gyr: [f32; 3],
    /// Roll, pitch, yaw, degrees.
    pub angle: [f32; 3],
}

/// What [`decode`] found in one notification.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Wt901Counts {
    pub samples: u32,
    pub register_replies: u32,
    /// Bytes that did not start a packet (or an incomplete packet at the end).
    pub skipped_bytes: u32,
}

fn i16_at(p: &[u8], at: usize) -> i16 {
    i16::from_le_bytes([p[at], p[at + 1]])
}

/// Raw acceleration → m/s².
pub fn acc_ms2(raw: i16) -> f32 {
    (f64::from(raw) / 32768.0 * 16.0 * STANDARD_GRAVITY) as f32
}

/// Raw angular rate → rad/s.
pub fn gyr_rads(raw: i16) -> f32 {
    (f64::from(raw) / 32768.0 * 2000.0).to_radians() as f32
}

/// Raw angle → degrees.
pub fn angle_deg(raw: i16) -> f32 {
    (f64::from(raw) / 32768.0 * 180.0) as f32
}

/// Decodes a notification; `f` gets each data packet in order.
pub fn decode(payload: &[u8], mut f: impl FnMut(Wt901Sample)) -> Wt901Counts {
    let mut c = Wt901Counts::default();
    let mut i = 0;
    while i < payload.len() {
        if payload.len() - i < PACKET_LEN {
            c.skipped_bytes += (payload.len() - i) as u32;
            break;
        }
        let p = &payload[i..i + PACKET_LEN];
        match (p[0], p[1]) {
            (FLAG, DATA) => {
                let v: [i16; 9] = std::array::from_fn(|k| i16_at(p, 2 + 2 * k));
                f(Wt901Sample {
                    acc: [acc_ms2(v[0]), acc_ms2(v[1]), acc_ms2(v[2])],
                    gyr: [gyr_rads(v[3]), gyr_rads(v[4]), gyr_rads(v[5])],
                    angle: [angle_deg(v[6]), angle_deg(v[7]), angle_deg(v[8])],
                });
                c.samples += 1;
                i += PACKET_LEN;
            }
            (FLAG, REGISTER) => {
                c.register_replies += 1;
                i += PACKET_LEN;
            }
            _ => {
                c.skipped_bytes += 1;
                i += 1;
            }
        }
    }
    c
}

/// Encodes a data packet from raw values (tests, replay files).
pub fn encode(raw: [i16; 9]) -> [u8; PACKET_LEN] {
    let mut p = [0u8; PACKET_LEN];
    p[0] = FLAG;
    p[1] = DATA;
    for (k, v) in raw.iter().enumerate() {
        p[2 + 2 * k..4 + 2 * k].copy_from_slice(&v.to_le_bytes());
    }
    p
}

/// The raw value whose decoding is nearest `v` m/s² (saturating).
pub fn acc_raw(v: f64) -> i16 {
    (v / STANDARD_GRAVITY / 16.0 * 32768.0)
        .round()
        .clamp(-32768.0, 32767.0) as i16
}

/// The raw value whose decoding is nearest `v` rad/s (saturating).
pub fn gyr_raw(v: f64) -> i16 {
    (v.to_degrees() / 2000.0 * 32768.0)
        .round()
        .clamp(-32768.0, 32767.0) as i16
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uuids_use_the_witmotion_base() {
        assert_eq!(SERVICE.to_string(), "0000ffe5-0000-1000-8000-00805f9a34fb");
        assert_eq!(NOTIFY.to_string(), "0000ffe4-0000-1000-8000-00805f9a34fb");
        assert_ne!(
            NOTIFY,
            Uuid::parse_str("0000ffe4-0000-1000-8000-00805f9b34fb").unwrap()
        );
    }

    #[test]
    fn decodes_the_documented_packet() {
        // ax = 2048 → 1 g, az = −32768 → −16 g, wx = 16384 → 1000 °/s, yaw = 16384 → 90°.
        let p = encode([2048, 0, -32768, 16384, -1, 0, 0, 0, 16384]);
        assert_eq!(&p[..4], &[0x55, 0x61, 0x00, 0x08]);
        let mut got = Vec::new();
        let c = decode(&p, |s| got.push(s));
        assert_eq!(c.samples, 1);
        let s = got[0];
        assert!((s.acc[0] - 9.80665).abs() < 1e-5);
        assert!((s.acc[2] + 16.0 * 9.80665).abs() < 1e-4);
        assert!((s.gyr[0] - 1000f32.to_radians()).abs() < 1e-5);
        assert!((s.angle[2] - 90.0).abs() < 1e-5);
        assert_eq!(acc_raw(f64::from(s.acc[0])), 2048);
        assert_eq!(gyr_raw(f64::from(s.gyr[0])), 16384);
    }

    #[test]
    fn several_packets_registers_and_junk() {
        let mut n = vec![0x00, 0x55];
        n.extend_from_slice(&encode([1; 9]));
        let mut reg = [0u8; 20];
        reg[0] = 0x55;
        reg[1] = 0x71;
        n.extend_from_slice(&reg);
        n.extend_from_slice(&encode([2; 9]));
        n.extend_from_slice(&[0x55, 0x61, 0x00]); // cut short
        let mut acc0 = Vec::new();
        let c = decode(&n, |s| acc0.push(s.acc[0]));
        assert_eq!(c.samples, 2);
        assert_eq!(c.register_replies, 1);
        assert_eq!(c.skipped_bytes, 2 + 3);
        assert_eq!(acc0, vec![acc_ms2(1), acc_ms2(2)]);
        assert_eq!(decode(&[], |_| panic!()).samples, 0);
    }
}
