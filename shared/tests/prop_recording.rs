//! Property tests of the recording format (`exo_shared::recording`, EXOREC2 stream files):
//! what is written reads back; a file cut at any byte reads up to its last complete record and
//! never loses one; a corrupted header is a clear error naming the byte; a flipped bit in a
//! record skips that record only; nothing panics.

use std::path::PathBuf;

use exo_shared::payload::{Frame, ImuSample, PlantarSample};
use exo_shared::recording::{
    CRC_LEN, HEADER_LEN, IMU_FILE, META_FILE, PLANTAR_FILE, RecordingError, StreamWriter,
    read_session, read_stream,
};
use proptest::prelude::*;

const SIZE: usize = core::mem::size_of::<ImuSample>();
/// A record and its checksum.
const STRIDE: usize = SIZE + CRC_LEN;

/// A fresh file path per case (a directory named by the kit's unique prefix; `cleanup` removes
/// it: a proptest case cannot hold the kit's guard across the shrinking).
fn temp_file() -> PathBuf {
    let d = std::env::temp_dir().join(format!("exo-prop-rec-{}", exo_testkit::unique_prefix()));
    std::fs::create_dir_all(&d).unwrap();
    d.join("imu.bin")
}

/// Records with arbitrary contents (every bit pattern is a valid Pod value).
fn records() -> impl Strategy<Value = Vec<ImuSample>> {
    proptest::collection::vec(proptest::collection::vec(any::<u8>(), SIZE), 0..20).prop_map(|v| {
        v.iter()
            .map(|b| bytemuck::pod_read_unaligned::<ImuSample>(b))
            .collect()
    })
}

fn write(records: &[ImuSample]) -> (PathBuf, Vec<u8>) {
    let p = temp_file();
    let mut w = StreamWriter::<ImuSample>::create(&p).unwrap();
    for r in records {
        w.push(r).unwrap();
    }
    w.flush().unwrap();
    assert_eq!(w.records(), records.len() as u64);
    drop(w);
    let bytes = std::fs::read(&p).unwrap();
    (p, bytes)
}

fn same(a: &[ImuSample], b: &[ImuSample]) -> bool {
    a.len() == b.len()
        && a.iter()
            .zip(b)
            .all(|(x, y)| bytemuck::bytes_of(x) == bytemuck::bytes_of(y))
}

fn cleanup(p: &std::path::Path) {
    let _ = std::fs::remove_dir_all(p.parent().unwrap());
}

proptest! {

    #[test]
    fn written_records_read_back(recs in records()) {
        let (p, bytes) = write(&recs);
        prop_assert_eq!(bytes.len(), HEADER_LEN + recs.len() * STRIDE);
        let (back, info) = read_stream::<ImuSample>(&p).unwrap();
        cleanup(&p);
        prop_assert!(same(&back, &recs));
        prop_assert_eq!(info.trailing_bytes, 0);
        prop_assert_eq!(info.type_name, exo_shared::payload::type_name_of::<ImuSample>());
    }

    #[test]
    fn a_cut_file_keeps_every_complete_record(recs in records(), cut in any::<usize>()) {
        let (p, bytes) = write(&recs);
        let cut = cut % (bytes.len() + 1);
        std::fs::write(&p, &bytes[..cut]).unwrap();
        let r = read_stream::<ImuSample>(&p);
        cleanup(&p);
        if cut < HEADER_LEN {
            let e = r.expect_err("a cut header is refused");
            let msg = e.to_string();
            prop_assert!(matches!(e, RecordingError::Format { offset, .. } if offset == cut), "{}", msg);
            prop_assert!(msg.contains("imu.bin") && msg.contains("header"), "{}", msg);
        } else {
            let (back, info) = r.unwrap();
            let complete = (cut - HEADER_LEN) / STRIDE;
            prop_assert!(same(&back, &recs[..complete]), "lost or changed records");
            prop_assert_eq!(info.trailing_bytes, (cut - HEADER_LEN) % STRIDE);
            prop_assert_eq!(info.corrupt_records, 0);
        }
    }

    #[test]
    fn a_corrupted_header_is_refused_with_its_byte(
        recs in records(),
        at in 0usize..HEADER_LEN,
        flip in 1u8..=255,
    ) {
        let (p, mut bytes) = write(&recs);
        bytes[at] ^= flip;
        std::fs::write(&p, &bytes).unwrap();
        let r = read_stream::<ImuSample>(&p);
        cleanup(&p);
        let name_len = exo_shared::payload::type_name_of::<ImuSample>().len();
        // Every header byte is read: the fields, and the rest through the header checksum.
        let e = r.expect_err("a corrupted header byte was accepted");
        let msg = e.to_string();
        let RecordingError::Format { offset, .. } = e else {
            return Err(TestCaseError::fail(format!("not a format error: {msg}")));
        };
        // The error points at the field holding the byte; a magic damaged into EXOREC1's
        // fails at the checksum field (non-zero there), a byte past the name's NUL at the
        // header checksum.
        let became_v1 = at < 8 && bytes[..8] == *exo_shared::recording::MAGIC_V1;
        let field = match at {
            _ if became_v1 => 12,
            0..8 => 0,
            8..12 => 8,
            12..16 => 12,
            a if a <= 16 + name_len => 16,
            _ => 12,
        };
        prop_assert_eq!(offset, field, "{}", msg);
        prop_assert!(msg.contains(&format!("byte {field}")) && msg.contains("imu.bin"), "{}", msg);
    }

    #[test]
    fn a_flipped_bit_in_a_record_skips_that_record_only(
        recs in records().prop_filter("some records", |r| !r.is_empty()),
        at in any::<usize>(),
        bit in 0u8..8,
    ) {
        let (p, mut bytes) = write(&recs);
        let at = HEADER_LEN + at % (recs.len() * STRIDE);
        bytes[at] ^= 1 << bit;
        std::fs::write(&p, &bytes).unwrap();
        let (back, info) = read_stream::<ImuSample>(&p).unwrap();
        cleanup(&p);
        let hit = (at - HEADER_LEN) / STRIDE;
        let mut expect = recs.clone();
        expect.remove(hit);
        prop_assert!(same(&back, &expect), "record {} should be the only one skipped", hit);
        prop_assert_eq!(info.corrupt_records, 1);
        prop_assert_eq!(info.first_corrupt_offset, Some(HEADER_LEN + hit * STRIDE));
    }

    #[test]
    fn arbitrary_bytes_never_panic(data in proptest::collection::vec(any::<u8>(), 0..400), prefix_header in any::<bool>()) {
        let p = temp_file();
        let mut bytes = Vec::new();
        if prefix_header {
            // a valid header followed by garbage: the garbage is records or trailing bytes.
            // Regression: the header's own scratch file was never removed (about 130
            // directories left in the temporary directory per run of this file)
            let (header, b) = write(&[]);
            cleanup(&header);
            prop_assert!(!header.parent().unwrap().exists());
            bytes = b;
        }
        bytes.extend(&data);
        std::fs::write(&p, &bytes).unwrap();
        let imu = read_stream::<ImuSample>(&p);
        let plantar = read_stream::<PlantarSample>(&p);
        let frames = read_stream::<Frame>(&p);
        cleanup(&p);
        if prefix_header {
            let (v, info) = imu.unwrap();
            prop_assert_eq!(
                (v.len() + info.corrupt_records) * STRIDE + info.trailing_bytes,
                data.len()
            );
            // another payload type is refused at the type name
            prop_assert!(plantar.unwrap_err().to_string().contains("byte"));
            prop_assert!(frames.is_err());
        }
    }

    #[test]
    fn a_mutated_session_toml_loads_or_names_its_byte(
        cut in any::<usize>(),
        at in any::<usize>(),
        insert in "[\\[\\]=\"a-z0-9 ,\n-]{0,6}",
    ) {
        let good = "prefix = \"exo_\"\nstarted_ns = 123456789\nsites = [\"shank_left\", \"shank_right\"]\ndescription = \"walk\"\n";
        let mut text = good.to_string();
        let at = at % (text.len() + 1);
        text.insert_str(at, &insert);
        text.truncate(cut % (text.len() + 1));
        let p = temp_file();
        let dir = p.parent().unwrap().to_path_buf();
        drop(StreamWriter::<ImuSample>::create(&dir.join(IMU_FILE)).unwrap());
        drop(StreamWriter::<PlantarSample>::create(&dir.join(PLANTAR_FILE)).unwrap());
        std::fs::write(dir.join(META_FILE), &text).unwrap();
        let r = read_session(&dir);
        cleanup(&p);
        match r {
            Ok(s) => {
                prop_assert!(s.imu.is_empty() && s.plantar.is_empty() && s.frames.is_empty());
                prop_assert!(!s.meta.prefix.is_empty() || text.contains("prefix = \"\""));
            }
            Err(e) => {
                let msg = e.to_string();
                prop_assert!(msg.contains("session.toml: byte "), "{}", msg);
                let RecordingError::Format { offset, .. } = e else {
                    return Err(TestCaseError::fail(msg));
                };
                prop_assert!(offset <= text.len(), "byte {} of {}", offset, text.len());
            }
        }
    }
}
