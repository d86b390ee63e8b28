//! The raw recording format: what `exo-record` writes and `exo-acquire --source recording`
//! replays.
//!
//! A session is a directory with one file per stream (`imu.bin`, `plantar.bin`, `frames.bin`)
//! and a `session.toml`. Each stream file is a 64-byte header followed by the payload structs
//! exactly as they travelled on the bus (`#[repr(C)]`, little-endian on every supported target):
//!
//! | bytes | field |
//! |---|---|
//! | 0..8 | magic `EXOREC1\0` |
//! | 8..12 | record size, u32 LE |
//! | 12..16 | reserved (0) |
//! | 16..64 | payload type name (`exo::ImuSample.v1`), NUL-padded |
//!
//! The writer appends and flushes on a cadence; a session cut by a crash or power loss is
//! readable up to the last flush: a partial record at the end is ignored (and reported).

use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use bytemuck::Pod;
use iceoryx2::prelude::ZeroCopySend;

use crate::payload::{Frame, ImuSample, PlantarSample, type_name_of};

/// File magic.
pub const MAGIC: &[u8; 8] = b"EXOREC1\0";
/// Header length.
pub const HEADER_LEN: usize = 64;

/// A recording that could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: byte {offset}: {detail}")]
    Format {
        path: PathBuf,
        offset: usize,
        detail: String,
    },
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
            source,
        };
        let f = std::fs::File::create(path).map_err(io)?;
        let mut w = BufWriter::with_capacity(1 << 16, f);
        let mut h = [0u8; HEADER_LEN];
        h[..8].copy_from_slice(MAGIC);
        h[8..12].copy_from_slice(&(core::mem::size_of::<T>() as u32).to_le_bytes());
        let name = type_name.as_bytes();
        let n = name.len().min(HEADER_LEN - 16);
        h[16..16 + n].copy_from_slice(&name[..n]);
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
        self.w
            .write_all(bytemuck::bytes_of(v))
            .map_err(|source| RecordingError::Io {
                path: self.path.clone(),
                source,
            })
    }

    /// Writes the buffer to the file and asks the OS to put it on disk.
    pub fn flush(&mut self) -> Result<(), RecordingError> {
        let io = |source| RecordingError::Io {
            path: self.path.clone(),
            source,
        };
        self.w.flush().map_err(io)?;
        self.w.get_ref().sync_data().map_err(io)
    }

    pub fn records(&self) -> u64 {
        self.records
    }
}

/// What [`read_stream`] found besides the records.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StreamInfo {
    pub type_name: String,
    /// Bytes of a partial last record (a cut recording), ignored.
    pub trailing_bytes: usize,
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
            source,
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
    if &bytes[..8] != MAGIC {
        return Err(ferr(
            0,
            format!("magic {:?}, expected {:?}", &bytes[..8], MAGIC),
        ));
    }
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
    let body = &bytes[HEADER_LEN..];
    let n = body.len() / size;
    let records = (0..n)
        .map(|i| bytemuck::pod_read_unaligned::<T>(&body[i * size..(i + 1) * size]))
        .collect();
    Ok((
        records,
        StreamInfo {
            type_name: name,
            trailing_bytes: body.len() % size,
        },
    ))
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
    /// Bytes of partial records at the end of the files (a cut recording).
    pub trailing_bytes: usize,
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
    let frames_path = dir.join(FRAMES_FILE);
    let (frames, c) = if frames_path.exists() {
        read_stream::<Frame>(&frames_path)?
    } else {
        (
            Vec::new(),
            StreamInfo {
                type_name: String::new(),
                trailing_bytes: 0,
            },
        )
    };
    Ok(Session {
        dir: dir.to_path_buf(),
        meta,
        imu,
        plantar,
        frames,
        trailing_bytes: a.trailing_bytes + b.trailing_bytes + c.trailing_bytes,
    })
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> RecordingError + '_ {
    move |source| RecordingError::Io {
        path: path.to_path_buf(),
        source,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bytemuck::Zeroable;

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
        assert_eq!(info.trailing_bytes, 72 - 30);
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
