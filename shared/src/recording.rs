//! The raw recording format: what `exo-record` writes and `exo-acquire --source recording`
//! replays.
//!
//! A session is a directory with one file per stream (`imu.bin`, `plantar.bin`, `frames.bin`)
//! and a `session.toml`. Each stream file is a 64-byte header followed by the payload structs
//! exactly as they travelled on the bus (`#[repr(C)]`, little-endian on every supported target):
//!
//! | bytes | field |
//! |---|---|
//! | 0..8 | magic `EXOREC2\0` (`EXOREC1\0`: the first version, without checksums) |
//! | 8..12 | record size, u32 LE |
//! | 12..16 | `EXOREC2`: CRC-32 (IEEE) of the 64 header bytes with these 4 zeroed, u32 LE; `EXOREC1`: 0 |
//! | 16..64 | payload type name (`exo::ImuSample.v1`), NUL-padded |
//!
//! In an `EXOREC2` file each record is followed by the CRC-32 of its bytes, u32 LE; `EXOREC1`
//! files (bare records, no header checksum) still read. A record whose checksum does not match
//! (a bad SD card, a flipped bit) is skipped and reported with its byte offset; the records
//! around it are kept. A damaged header is refused, naming its byte: a damaged `EXOREC2` magic
//! that reads `EXOREC1` is caught by its non-zero bytes 12..16.
//!
//! The writer appends and flushes on a cadence; a session cut by a crash or power loss is
//! readable up to the last flush: a partial record at the end is ignored (and reported).

use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use bytemuck::Pod;
use iceoryx2::prelude::ZeroCopySend;

use crate::payload::{Frame, ImuSample, PlantarSample, type_name_of};

/// File magic of the files written (records with checksums).
pub const MAGIC: &[u8; 8] = b"EXOREC2\0";
/// File magic of the first version (bare records), still read.
pub const MAGIC_V1: &[u8; 8] = b"EXOREC1\0";
/// Header length.
pub const HEADER_LEN: usize = 64;
/// Bytes of a record's checksum.
pub const CRC_LEN: usize = 4;

/// A recording that could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    // Not `source`: the reason is in the message already, and a source would print it twice
    // in an error chain (`{:#}`).
    #[error("{path}: {error}")]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{path}: byte {offset}: {detail}")]
    Format {
        path: PathBuf,
        offset: usize,
        detail: String,
    },
}

impl RecordingError {
    /// For `map_err`: an I/O error on `path`.
    pub fn io(path: &Path) -> impl FnOnce(std::io::Error) -> Self + '_ {
        move |error| Self::Io {
            path: path.to_path_buf(),
            error,
        }
    }
}

/// Appends records of one payload type to a stream file.
pub struct StreamWriter<T: Pod + ZeroCopySend> {
    path: PathBuf,
    w: BufWriter<std::fs::File>,
    records: u64,
    _t: core::marker::PhantomData<T>,
}

impl<T: Pod + ZeroCopySend> StreamWriter<T> {
    /// Creates `path` with a header naming `T`'s versioned type name.
    pub fn create(path: &Path) -> Result<Self, RecordingError> {
        let type_name = type_name_of::<T>();
        let io = |source| RecordingError::Io {
            path: path.to_path_buf(),
            error: source,
        };
        let f = std::fs::File::create(path).map_err(io)?;
        let mut w = BufWriter::with_capacity(1 << 16, f);
        let mut h = [0u8; HEADER_LEN];
        h[..8].copy_from_slice(MAGIC);
        h[8..12].copy_from_slice(&(core::mem::size_of::<T>() as u32).to_le_bytes());
        let name = type_name.as_bytes();
        let n = name.len().min(HEADER_LEN - 16);
        h[16..16 + n].copy_from_slice(&name[..n]);
        let crc = header_crc(&h);
        h[12..16].copy_from_slice(&crc.to_le_bytes());
        w.write_all(&h).map_err(io)?;
        Ok(Self {
            path: path.to_path_buf(),
            w,
            records: 0,
            _t: core::marker::PhantomData,
        })
    }

    /// Appends one record (buffered).
    pub fn push(&mut self, v: &T) -> Result<(), RecordingError> {
        self.records += 1;
        let bytes = bytemuck::bytes_of(v);
        let crc = crc32fast::hash(bytes);
        self.w
            .write_all(bytes)
            .and_then(|()| self.w.write_all(&crc.to_le_bytes()))
            .map_err(|source| RecordingError::Io {
                path: self.path.clone(),
                error: source,
            })
    }

    /// Writes the buffer to the file and asks the OS to put it on disk.
    pub fn flush(&mut self) -> Result<(), RecordingError> {
        let io = |source| RecordingError::Io {
            path: self.path.clone(),
            error: source,
        };
        self.w.flush().map_err(io)?;
        self.w.get_ref().sync_data().map_err(io)
    }

    pub fn records(&self) -> u64 {
        self.records
    }
}

/// What [`read_stream`] found besides the records.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct StreamInfo {
    pub type_name: String,
    /// Whether the records carry checksums (an `EXOREC2` file).
    pub checksummed: bool,
    /// Bytes of a partial last record (a cut recording), ignored.
    pub trailing_bytes: usize,
    /// Records skipped because their checksum did not match.
    pub corrupt_records: usize,
    /// Byte offset (in the file) of the first of them.
    pub first_corrupt_offset: Option<usize>,
}

/// Reads every complete record of a stream file whose header must name `T`'s type name and
/// size (a recording of another layout version is refused).
pub fn read_stream<T: Pod + ZeroCopySend>(
    path: &Path,
) -> Result<(Vec<T>, StreamInfo), RecordingError> {
    let type_name = type_name_of::<T>();
    let mut bytes = Vec::new();
    std::fs::File::open(path)
        .and_then(|mut f| f.read_to_end(&mut bytes))
        .map_err(|source| RecordingError::Io {
            path: path.to_path_buf(),
            error: source,
        })?;
    let ferr = |offset: usize, detail: String| RecordingError::Format {
        path: path.to_path_buf(),
        offset,
        detail,
    };
    if bytes.len() < HEADER_LEN {
        return Err(ferr(
            bytes.len(),
            format!("file ends inside the {HEADER_LEN}-byte header"),
        ));
    }
    let checksummed = match &bytes[..8] {
        m if m == MAGIC => true,
        m if m == MAGIC_V1 => false,
        m => {
            return Err(ferr(
                0,
                format!(
                    "magic b\"{}\", expected b\"{}\" (or b\"{}\")",
                    m.escape_ascii(),
                    MAGIC.escape_ascii(),
                    MAGIC_V1.escape_ascii()
                ),
            ));
        }
    };
    let size = u32::from_le_bytes(bytes[8..12].try_into().unwrap()) as usize;
    if size != core::mem::size_of::<T>() {
        return Err(ferr(
            8,
            format!(
                "record size {size}, expected {} for {type_name}",
                core::mem::size_of::<T>()
            ),
        ));
    }
    let name_raw = &bytes[16..HEADER_LEN];
    let end = name_raw
        .iter()
        .position(|b| *b == 0)
        .unwrap_or(name_raw.len());
    let name = String::from_utf8_lossy(&name_raw[..end]).into_owned();
    if name != type_name {
        return Err(ferr(
            16,
            format!("payload type {name:?}, expected {type_name:?}"),
        ));
    }
    let stored = u32::from_le_bytes(bytes[12..16].try_into().unwrap());
    if checksummed {
        let want = header_crc(&bytes[..HEADER_LEN]);
        if stored != want {
            return Err(ferr(
                12,
                format!("header checksum {stored:#010x}, expected {want:#010x}: a damaged header"),
            ));
        }
    } else if stored != 0 {
        return Err(ferr(
            12,
            format!(
                "bytes 12..16 are {stored:#010x} in an EXOREC1 header (always 0 there): a damaged \
                 EXOREC2 header?"
            ),
        ));
    }
    let body = &bytes[HEADER_LEN..];
    let stride = size + if checksummed { CRC_LEN } else { 0 };
    let n = body.len() / stride;
    let mut records = Vec::with_capacity(n);
    let mut info = StreamInfo {
        type_name: name,
        checksummed,
        trailing_bytes: body.len() % stride,
        corrupt_records: 0,
        first_corrupt_offset: None,
    };
    for i in 0..n {
        let rec = &body[i * stride..i * stride + size];
        if checksummed {
            let stored = u32::from_le_bytes(
                body[i * stride + size..(i + 1) * stride]
                    .try_into()
                    .unwrap(),
            );
            if crc32fast::hash(rec) != stored {
                info.corrupt_records += 1;
                info.first_corrupt_offset
                    .get_or_insert(HEADER_LEN + i * stride);
                continue;
            }
        }
        records.push(bytemuck::pod_read_unaligned::<T>(rec));
    }
    Ok((records, info))
}

/// The CRC-32 of a 64-byte header with its checksum field (bytes 12..16) taken as zero.
fn header_crc(h: &[u8]) -> u32 {
    let mut c = crc32fast::Hasher::new();
    c.update(&h[..12]);
    c.update(&[0; 4]);
    c.update(&h[16..HEADER_LEN]);
    c.finalize()
}

/// `session.toml`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionMeta {
    /// Bus prefix recorded from.
    pub prefix: String,
    /// CLOCK_MONOTONIC at the start of the recording.
    pub started_ns: u64,
    /// IMU site names in sensor-id order (the dataset header order on export).
    pub sites: Vec<String>,
    /// Free-form description.
    #[serde(default)]
    pub description: String,
}

/// File names of a session.
pub const IMU_FILE: &str = "imu.bin";
pub const PLANTAR_FILE: &str = "plantar.bin";
pub const FRAMES_FILE: &str = "frames.bin";
pub const META_FILE: &str = "session.toml";

/// A session read back.
pub struct Session {
    pub dir: PathBuf,
    pub meta: SessionMeta,
    pub imu: Vec<ImuSample>,
    pub plantar: Vec<PlantarSample>,
    pub frames: Vec<Frame>,
    /// What was found in each stream file read (file name, e.g. [`IMU_FILE`]; `frames.bin`
    /// only if the session has one).
    pub streams: Vec<(&'static str, StreamInfo)>,
}

impl Session {
    /// Bytes of partial records at the end of the files (a cut recording).
    pub fn trailing_bytes(&self) -> usize {
        self.streams.iter().map(|(_, i)| i.trailing_bytes).sum()
    }

    /// Records skipped for a wrong checksum, in all files.
    pub fn corrupt_records(&self) -> usize {
        self.streams.iter().map(|(_, i)| i.corrupt_records).sum()
    }

    /// One line per stream file with corrupt records, for a warning (empty when none).
    pub fn corrupt_summary(&self) -> Vec<String> {
        self.streams
            .iter()
            .filter_map(|(name, i)| {
                i.first_corrupt_offset.map(|first| {
                    format!(
                        "{}: {} record(s) with a wrong checksum skipped, the first at byte {first}",
                        self.dir.join(name).display(),
                        i.corrupt_records
                    )
                })
            })
            .collect()
    }
}

/// Reads a session directory.
pub fn read_session(dir: &Path) -> Result<Session, RecordingError> {
    let meta_path = dir.join(META_FILE);
    let text = std::fs::read_to_string(&meta_path).map_err(io(&meta_path))?;
    let meta: SessionMeta = toml::from_str(&text).map_err(|e| RecordingError::Format {
        path: meta_path.clone(),
        offset: e.span().map_or(0, |s| s.start),
        detail: e.message().to_string(),
    })?;
    let (imu, a) = read_stream::<ImuSample>(&dir.join(IMU_FILE))?;
    let (plantar, b) = read_stream::<PlantarSample>(&dir.join(PLANTAR_FILE))?;
    let mut streams = vec![(IMU_FILE, a), (PLANTAR_FILE, b)];
    let frames_path = dir.join(FRAMES_FILE);
    let frames = if frames_path.exists() {
        let (frames, c) = read_stream::<Frame>(&frames_path)?;
        streams.push((FRAMES_FILE, c));
        frames
    } else {
        Vec::new()
    };
    Ok(Session {
        dir: dir.to_path_buf(),
        meta,
        imu,
        plantar,
        frames,
        streams,
    })
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> RecordingError + '_ {
    RecordingError::io(path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use bytemuck::Zeroable;

    #[test]
    fn a_flipped_bit_skips_that_record_only_and_files_without_checksums_still_read() {
        let d = std::env::temp_dir().join(format!("exo-rec-crc-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let p = d.join("imu.bin");
        let mut w = StreamWriter::<ImuSample>::create(&p).unwrap();
        for i in 0..5 {
            let mut s = ImuSample::zeroed();
            s.seq = i;
            w.push(&s).unwrap();
        }
        w.flush().unwrap();
        drop(w);
        let mut bytes = std::fs::read(&p).unwrap();
        let stride = 72 + CRC_LEN;
        bytes[HEADER_LEN + 2 * stride + 10] ^= 0x04;
        std::fs::write(&p, &bytes).unwrap();
        let (v, info) = read_stream::<ImuSample>(&p).unwrap();
        assert_eq!(v.iter().map(|s| s.seq).collect::<Vec<_>>(), [0, 1, 3, 4]);
        assert_eq!(info.corrupt_records, 1);
        assert_eq!(info.first_corrupt_offset, Some(HEADER_LEN + 2 * stride));
        // The same records in the first version of the format: EXOREC1, bare records.
        let mut old = bytes[..HEADER_LEN].to_vec();
        old[..8].copy_from_slice(MAGIC_V1);
        // A damaged EXOREC2 magic that reads EXOREC1 is caught by its header checksum field.
        std::fs::write(&p, [&old[..], &bytes[HEADER_LEN..]].concat()).unwrap();
        let e = read_stream::<ImuSample>(&p).unwrap_err().to_string();
        assert!(e.contains("byte 12") && e.contains("EXOREC1"), "{e}");
        old[12..16].fill(0);
        for i in 0..5 {
            let mut s = ImuSample::zeroed();
            s.seq = i;
            old.extend_from_slice(bytemuck::bytes_of(&s));
        }
        std::fs::write(&p, &old).unwrap();
        let (v, info) = read_stream::<ImuSample>(&p).unwrap();
        assert_eq!(v.len(), 5);
        assert!(!info.checksummed);
        // Another magic is refused at byte 0.
        old[6] = b'9';
        std::fs::write(&p, &old).unwrap();
        let e = read_stream::<ImuSample>(&p).unwrap_err().to_string();
        assert!(e.contains("byte 0") && e.contains("EXOREC9"), "{e}");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_missing_file_names_its_reason_once_in_an_error_chain() {
        // Regression: the io error was both in the message and the error's source, so
        // `exo-record verify --session /nope` printed "No such file or directory" twice.
        let e = read_stream::<ImuSample>(Path::new("/nonexistent/imu.bin")).unwrap_err();
        let msg = e.to_string();
        assert!(msg.starts_with("/nonexistent/imu.bin: "), "{msg}");
        assert!(std::error::Error::source(&e).is_none(), "{msg}");
    }

    #[test]
    fn roundtrip_and_cut_file() {
        let d = std::env::temp_dir().join(format!("exo-rec-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let p = d.join("imu.bin");
        let mut w = StreamWriter::<ImuSample>::create(&p).unwrap();
        for i in 0..10 {
            let mut s = ImuSample::zeroed();
            s.seq = i;
            w.push(&s).unwrap();
        }
        w.flush().unwrap();
        drop(w);
        let (v, info) = read_stream::<ImuSample>(&p).unwrap();
        assert_eq!(v.len(), 10);
        assert_eq!(v[9].seq, 9);
        assert_eq!(info.trailing_bytes, 0);
        // a crash in the middle of a record: everything before it is still there
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() - 30]).unwrap();
        let (v, info) = read_stream::<ImuSample>(&p).unwrap();
        assert_eq!(v.len(), 9);
        assert_eq!(info.trailing_bytes, 72 + CRC_LEN - 30);
        assert!(info.checksummed);
        // another payload type
        let e = read_stream::<crate::payload::PlantarSample>(&p)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("byte 16") && e.contains("exo::ImuSample.v1"),
            "{e}"
        );
        std::fs::write(&p, b"nope").unwrap();
        let e = read_stream::<ImuSample>(&p).unwrap_err().to_string();
        assert!(e.contains("header"), "{e}");
    }
}
