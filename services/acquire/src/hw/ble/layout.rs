//! Generic GATT payload layouts, described in TOML.
//!
//! For a device without a built-in profile, a layout file names the service and the notifying
//! characteristic and says where each value sits in a fixed-size record. A notification holds
//! one or more whole records. Example (an Arduino sketch sending a sequence number, a device
//! microsecond clock and six i16 values):
//!
//! ```toml
//! name = "nano33-imu"
//! service = "19b10000-e8f2-537e-4f6c-d104768a1214"
//! characteristic = "19b10001-e8f2-537e-4f6c-d104768a1214"
//! kind = "imu"             # or "plantar"
//! record_len = 17
//! header = [0xA1]          # optional: bytes every record starts with
//!
//! [seq]                    # optional: a counter, +1 per record (wraps at its width)
//! offset = 1
//! type = "u8"
//!
//! [time]                   # optional: the device clock
//! offset = 2
//! type = "u32le"
//! tick_ns = 1000           # ns per LSB (here µs)
//!
//! [[field]]
//! channel = "acc_x"        # imu: acc_x acc_y acc_z gyr_x gyr_y gyr_z (all six required)
//! offset = 6               # plantar: heel mid toe aux (at least one)
//! type = "i16le"
//! scale = 0.0011971        # SI units per LSB: m/s², rad/s or N
//! # invalid = 65535        # optional raw value meaning "no reading" (plantar)
//! ```
//!
//! Types: `u8 i8 u16le i16le u16be i16be u24le i24le u32le i32le u32be i32be f32le f32be`.
//! [`Layout::parse`] checks everything (offsets inside the record, channels known and unique,
//! the six IMU channels present, finite scales) and names the field at fault.

use std::collections::BTreeSet;

use serde::Deserialize;
use uuid::Uuid;

/// What the records carry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    Imu,
    Plantar,
}

/// A value type on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ValueType {
    U8,
    I8,
    U16le,
    I16le,
    U16be,
    I16be,
    U24le,
    I24le,
    U32le,
    I32le,
    U32be,
    I32be,
    F32le,
    F32be,
}

impl ValueType {
    pub fn size(self) -> usize {
        use ValueType::*;
        match self {
            U8 | I8 => 1,
            U16le | I16le | U16be | I16be => 2,
            U24le | I24le => 3,
            U32le | I32le | U32be | I32be | F32le | F32be => 4,
        }
    }

    /// Bits of an unsigned counter of this type (for wrap-around), `None` for signed/float.
    pub fn counter_bits(self) -> Option<u32> {
        use ValueType::*;
        match self {
            U8 => Some(8),
            U16le | U16be => Some(16),
            U24le => Some(24),
            U32le | U32be => Some(32),
            _ => None,
        }
    }

    /// Reads the value at `at` (the caller checked the bounds).
    pub fn read(self, b: &[u8], at: usize) -> f64 {
        use ValueType::*;
        let a2 = || [b[at], b[at + 1]];
        let a4 = || [b[at], b[at + 1], b[at + 2], b[at + 3]];
        match self {
            U8 => f64::from(b[at]),
            I8 => f64::from(b[at] as i8),
            U16le => f64::from(u16::from_le_bytes(a2())),
            I16le => f64::from(i16::from_le_bytes(a2())),
            U16be => f64::from(u16::from_be_bytes(a2())),
            I16be => f64::from(i16::from_be_bytes(a2())),
            U24le => f64::from(u32::from_le_bytes([b[at], b[at + 1], b[at + 2], 0])),
            I24le => {
                f64::from((u32::from_le_bytes([b[at], b[at + 1], b[at + 2], 0]) << 8) as i32 >> 8)
            }
            U32le => f64::from(u32::from_le_bytes(a4())),
            I32le => f64::from(i32::from_le_bytes(a4())),
            U32be => f64::from(u32::from_be_bytes(a4())),
            I32be => f64::from(i32::from_be_bytes(a4())),
            F32le => f64::from(f32::from_le_bytes(a4())),
            F32be => f64::from(f32::from_be_bytes(a4())),
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawLayout {
    name: Option<String>,
    service: String,
    characteristic: String,
    kind: Kind,
    record_len: usize,
    #[serde(default)]
    header: Vec<u8>,
    seq: Option<RawCounter>,
    time: Option<RawTime>,
    #[serde(default)]
    field: Vec<RawField>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCounter {
    offset: usize,
    #[serde(rename = "type")]
    ty: ValueType,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTime {
    offset: usize,
    #[serde(rename = "type")]
    ty: ValueType,
    tick_ns: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawField {
    channel: String,
    offset: usize,
    #[serde(rename = "type")]
    ty: ValueType,
    #[serde(default = "one")]
    scale: f64,
    invalid: Option<f64>,
}

fn one() -> f64 {
    1.0
}

/// IMU channel names, in `acc x y z, gyr x y z` order.
pub const IMU_CHANNELS: [&str; 6] = ["acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z"];
/// Plantar channel names, by slot.
pub const PLANTAR_CHANNELS: [&str; 4] = exo_shared::payload::cell::NAMES;

/// A counter or clock field.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Counter {
    pub offset: usize,
    pub ty: ValueType,
    pub bits: u32,
}

/// One value field, checked.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Field {
    /// Index into [`IMU_CHANNELS`] or [`PLANTAR_CHANNELS`].
    pub channel: usize,
    pub offset: usize,
    pub ty: ValueType,
    pub scale: f64,
    pub invalid: Option<f64>,
}

/// A checked layout.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    pub name: String,
    pub service: Uuid,
    pub characteristic: Uuid,
    pub kind: Kind,
    pub record_len: usize,
    pub header: Vec<u8>,
    pub seq: Option<Counter>,
    pub time: Option<(Counter, f64)>,
    pub fields: Vec<Field>,
}

/// Why a layout was refused.
#[derive(Debug, thiserror::Error)]
pub enum LayoutError {
    #[error("{source_name}: not a valid layout: {message}")]
    Toml {
        source_name: String,
        message: String,
    },
    #[error("{source_name}: `{key}`: {message}")]
    Invalid {
        source_name: String,
        key: String,
        message: String,
    },
}

/// One decoded record.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Record {
    /// IMU: acc x y z, gyr x y z. Plantar: force by slot (first four).
    pub values: [f32; 6],
    /// Plantar: slots with a reading.
    pub valid_mask: u32,
    pub seq: Option<u64>,
    /// Raw device clock ticks.
    pub time: Option<u64>,
}

impl Layout {
    /// Parses and checks a layout; `source_name` (a file name) prefixes every error.
    pub fn parse(text: &str, source_name: &str) -> Result<Layout, LayoutError> {
        let raw: RawLayout = toml::from_str(text).map_err(|e| LayoutError::Toml {
            source_name: source_name.to_string(),
            message: e.to_string(),
        })?;
        let bad = |key: &str, message: String| LayoutError::Invalid {
            source_name: source_name.to_string(),
            key: key.to_string(),
            message,
        };
        let uuid = |key: &str, s: &str| {
            Uuid::parse_str(s.trim()).map_err(|e| {
                bad(
                    key,
                    format!("expected a 128-bit UUID like 6e400003-b5a3-f393-e0a9-e50e24dcca9e, found {s:?} ({e})"),
                )
            })
        };
        let service = uuid("service", &raw.service)?;
        let characteristic = uuid("characteristic", &raw.characteristic)?;
        if raw.record_len == 0 || raw.record_len > 512 {
            return Err(bad(
                "record_len",
                format!("expected 1..=512 bytes, found {}", raw.record_len),
            ));
        }
        let rl = raw.record_len;
        if raw.header.len() > rl {
            return Err(bad(
                "header",
                format!("{} bytes do not fit a {rl}-byte record", raw.header.len()),
            ));
        }
        let fits = |key: &str, offset: usize, ty: ValueType| {
            if offset + ty.size() > rl {
                Err(bad(
                    key,
                    format!(
                        "offset {offset} + {} bytes ({ty:?}) runs past the {rl}-byte record",
                        ty.size()
                    ),
                ))
            } else {
                Ok(())
            }
        };
        let seq = match raw.seq {
            Some(c) => {
                fits("seq.offset", c.offset, c.ty)?;
                let bits = c.ty.counter_bits().ok_or_else(|| {
                    bad(
                        "seq.type",
                        format!(
                            "a counter must be unsigned (u8, u16le, …), found {:?}",
                            c.ty
                        ),
                    )
                })?;
                Some(Counter {
                    offset: c.offset,
                    ty: c.ty,
                    bits,
                })
            }
            None => None,
        };
        let time = match raw.time {
            Some(t) => {
                fits("time.offset", t.offset, t.ty)?;
                let bits = t.ty.counter_bits().ok_or_else(|| {
                    bad(
                        "time.type",
                        format!(
                            "a clock must be unsigned (u16le, u32le, …), found {:?}",
                            t.ty
                        ),
                    )
                })?;
                if !(t.tick_ns.is_finite() && t.tick_ns > 0.0) {
                    return Err(bad(
                        "time.tick_ns",
                        format!(
                            "expected a positive number of ns per tick, found {}",
                            t.tick_ns
                        ),
                    ));
                }
                Some((
                    Counter {
                        offset: t.offset,
                        ty: t.ty,
                        bits,
                    },
                    t.tick_ns,
                ))
            }
            None => None,
        };
        let names: &[&str] = match raw.kind {
            Kind::Imu => &IMU_CHANNELS,
            Kind::Plantar => &PLANTAR_CHANNELS,
        };
        let mut seen = BTreeSet::new();
        let mut fields = Vec::with_capacity(raw.field.len());
        for (i, f) in raw.field.iter().enumerate() {
            let key = format!("field[{i}]");
            let Some(ch) = names.iter().position(|n| *n == f.channel) else {
                return Err(bad(
                    &format!("{key}.channel"),
                    format!(
                        "unknown channel {:?} for kind {:?}; expected one of {}",
                        f.channel,
                        raw.kind,
                        names.join(", ")
                    ),
                ));
            };
            if !seen.insert(ch) {
                return Err(bad(
                    &format!("{key}.channel"),
                    format!("channel {:?} appears twice", f.channel),
                ));
            }
            fits(&format!("{key}.offset"), f.offset, f.ty)?;
            if !f.scale.is_finite() || f.scale == 0.0 {
                return Err(bad(
                    &format!("{key}.scale"),
                    format!("expected a finite, non-zero scale, found {}", f.scale),
                ));
            }
            fields.push(Field {
                channel: ch,
                offset: f.offset,
                ty: f.ty,
                scale: f.scale,
                invalid: f.invalid,
            });
        }
        match raw.kind {
            Kind::Imu if seen.len() != 6 => {
                let missing: Vec<&str> = (0..6)
                    .filter(|c| !seen.contains(c))
                    .map(|c| IMU_CHANNELS[c])
                    .collect();
                return Err(bad(
                    "field",
                    format!(
                        "an IMU layout needs all six channels; missing {}",
                        missing.join(", ")
                    ),
                ));
            }
            Kind::Plantar if seen.is_empty() => {
                return Err(bad(
                    "field",
                    "a plantar layout needs at least one of heel, mid, toe, aux".into(),
                ));
            }
            _ => {}
        }
        Ok(Layout {
            name: raw.name.unwrap_or_else(|| source_name.to_string()),
            service,
            characteristic,
            kind: raw.kind,
            record_len: rl,
            header: raw.header,
            seq,
            time,
            fields,
        })
    }

    /// Decodes every record of a notification. Returns (records, skipped bytes): a trailing
    /// partial record or a record without the header is skipped.
    pub fn decode(&self, payload: &[u8], mut f: impl FnMut(Record)) -> (u32, u32) {
        let (mut n, mut skipped) = (0u32, 0u32);
        let rl = self.record_len;
        let mut i = 0;
        while i < payload.len() {
            if payload.len() - i < rl {
                skipped += (payload.len() - i) as u32;
                break;
            }
            let r = &payload[i..i + rl];
            if !r.starts_with(&self.header) {
                skipped += 1;
                i += 1;
                continue;
            }
            let mut values = [0f32; 6];
            let mut valid = 0u32;
            for fl in &self.fields {
                let raw = fl.ty.read(r, fl.offset);
                if fl.invalid.is_some_and(|x| x == raw) {
                    continue;
                }
                let v = raw * fl.scale;
                if v.is_finite() {
                    values[fl.channel] = v as f32;
                    valid |= 1 << fl.channel;
                }
            }
            if self.kind == Kind::Imu && valid != 0b11_1111 {
                // A non-finite float: the record is unusable.
                skipped += rl as u32;
                i += rl;
                continue;
            }
            f(Record {
                values,
                valid_mask: valid,
                seq: self.seq.map(|c| c.ty.read(r, c.offset) as u64),
                time: self.time.map(|(c, _)| c.ty.read(r, c.offset) as u64),
            });
            n += 1;
            i += rl;
        }
        (n, skipped)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const NANO: &str = r#"
name = "nano33-imu"
service = "19b10000-e8f2-537e-4f6c-d104768a1214"
characteristic = "19b10001-e8f2-537e-4f6c-d104768a1214"
kind = "imu"
record_len = 18
header = [0xA1]
[seq]
offset = 1
type = "u8"
[time]
offset = 2
type = "u32le"
tick_ns = 1000
[[field]]
channel = "acc_x"
offset = 6
type = "i16le"
scale = 0.01
[[field]]
channel = "acc_y"
offset = 8
type = "i16le"
scale = 0.01
[[field]]
channel = "acc_z"
offset = 10
type = "i16le"
scale = 0.01
[[field]]
channel = "gyr_x"
offset = 12
type = "i16be"
scale = 0.001
[[field]]
channel = "gyr_y"
offset = 14
type = "i16le"
scale = 0.001
[[field]]
channel = "gyr_z"
offset = 16
type = "i16le"
scale = 0.001
"#;

    #[test]
    fn parses_and_decodes_records() {
        let l = Layout::parse(NANO, "nano.toml").unwrap();
        assert_eq!(l.kind, Kind::Imu);
        assert_eq!(l.time.unwrap().1, 1000.0);
        let mut rec = vec![0xA1, 9];
        rec.extend_from_slice(&123_456u32.to_le_bytes());
        rec.extend_from_slice(&981i16.to_le_bytes());
        rec.extend_from_slice(&(-5i16).to_le_bytes());
        rec.extend_from_slice(&0i16.to_le_bytes());
        rec.extend_from_slice(&1000i16.to_be_bytes());
        rec.extend_from_slice(&(-1i16).to_le_bytes());
        rec.extend_from_slice(&2i16.to_le_bytes());
        let mut two = rec.clone();
        two.extend_from_slice(&rec);
        two.push(0xA1); // partial third
        let mut got = Vec::new();
        let (n, skipped) = l.decode(&two, |r| got.push(r));
        assert_eq!((n, skipped), (2, 1));
        let r = got[0];
        assert_eq!(r.seq, Some(9));
        assert_eq!(r.time, Some(123_456));
        assert_eq!(r.values, [9.81, -0.05, 0.0, 1.0, -0.001, 0.002]);
    }

    #[test]
    fn errors_name_the_field() {
        let e = Layout::parse(&NANO.replace("offset = 16", "offset = 17"), "x.toml").unwrap_err();
        assert!(e.to_string().contains("field[5].offset"), "{e}");
        let e = Layout::parse(&NANO.replace("\"gyr_z\"", "\"gyr_x\""), "x.toml").unwrap_err();
        assert!(e.to_string().contains("appears twice"), "{e}");
        let e = Layout::parse(&NANO.replace("\"gyr_z\"", "\"heel\""), "x.toml").unwrap_err();
        assert!(e.to_string().contains("unknown channel"), "{e}");
        let e = Layout::parse(&NANO.replace("19b10001", "zz"), "x.toml").unwrap_err();
        assert!(e.to_string().contains("characteristic"), "{e}");
        let e =
            Layout::parse(&NANO.replace("type = \"u8\"", "type = \"i8\""), "x.toml").unwrap_err();
        assert!(e.to_string().contains("seq.type"), "{e}");
        let e = Layout::parse("kind = 3", "x.toml").unwrap_err();
        assert!(matches!(e, LayoutError::Toml { .. }), "{e}");
        let e = Layout::parse(
            &NANO.replace(
                "scale = 0.001\n[[field]]\nchannel = \"gyr_y\"",
                "scale = 0.001\n[[fieldx]]\nchannel = \"gyr_y\"",
            ),
            "x.toml",
        );
        assert!(e.is_err());
    }

    #[test]
    fn plantar_layout_with_invalid_marker() {
        let l = Layout::parse(
            r#"
service = "6e400001-b5a3-f393-e0a9-e50e24dcca9e"
characteristic = "6e400003-b5a3-f393-e0a9-e50e24dcca9e"
kind = "plantar"
record_len = 4
[[field]]
channel = "heel"
offset = 0
type = "u16le"
scale = 0.1
invalid = 65535
[[field]]
channel = "toe"
offset = 2
type = "u16le"
scale = 0.1
invalid = 65535
"#,
            "p.toml",
        )
        .unwrap();
        let mut got = Vec::new();
        l.decode(&[0x10, 0x00, 0xFF, 0xFF], |r| got.push(r));
        assert_eq!(got[0].valid_mask, 0b001);
        assert_eq!(got[0].values[0], 1.6);
        assert!(Layout::parse("service = \"6e400001-b5a3-f393-e0a9-e50e24dcca9e\"\ncharacteristic = \"6e400003-b5a3-f393-e0a9-e50e24dcca9e\"\nkind = \"plantar\"\nrecord_len = 4\n", "p").is_err());
    }

    #[test]
    fn value_types_read_correctly() {
        let b = [0xFF, 0xFF, 0xFF, 0x7F];
        assert_eq!(ValueType::I24le.read(&b, 0), -1.0);
        assert_eq!(ValueType::U24le.read(&b, 0), 16_777_215.0);
        assert_eq!(ValueType::I32le.read(&b, 0), f64::from(0x7FFF_FFFFi32));
        assert_eq!(ValueType::I8.read(&b, 0), -1.0);
        assert_eq!(ValueType::U16be.read(&[1, 2], 0), 258.0);
        assert_eq!(ValueType::F32le.read(&1.5f32.to_le_bytes(), 0), 1.5);
    }
}
