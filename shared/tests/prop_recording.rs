//! Property tests of the recording format (`exo_shared::recording`, EXOREC1 stream files):
//! what is written reads back; a file cut at any byte reads up to its last complete record and
//! never loses one; a corrupted header is a clear error naming the byte; nothing panics.

use std::path::PathBuf;

use exo_shared::payload::{Frame, ImuSample, PlantarSample};
use exo_shared::recording::{
    HEADER_LEN, IMU_FILE, META_FILE, PLANTAR_FILE, RecordingError, StreamWriter, read_session,
    read_stream,
};
use proptest::prelude::*;

fn config() -> ProptestConfig {
    ProptestConfig {
        cases: std::env::var("PROPTEST_CASES")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(256),
        ..ProptestConfig::default()
    }
}

const SIZE: usize = core::mem::size_of::<ImuSample>();

fn temp_file() -> PathBuf {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    let d = std::env::temp_dir().join(format!(
        "exo-prop-rec-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::SeqCst)
    ));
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
    #![proptest_config(config())]

    #[test]
    fn written_records_read_back(recs in records()) {
        let (p, bytes) = write(&recs);
        prop_assert_eq!(bytes.len(), HEADER_LEN + recs.len() * SIZE);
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
            let complete = (cut - HEADER_LEN) / SIZE;
            prop_assert!(same(&back, &recs[..complete]), "lost or changed records");
            prop_assert_eq!(info.trailing_bytes, (cut - HEADER_LEN) % SIZE);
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
        // bytes 12..16 are reserved and the name's NUL padding after its terminator is not
        // read: changing them changes nothing
        let ignored = (12..16).contains(&at) || at > 16 + name_len;
        match r {
            Ok((back, _)) => {
                prop_assert!(ignored, "a corrupted header byte {} was accepted", at);
                prop_assert!(same(&back, &recs));
            }
            Err(e) => {
                prop_assert!(!ignored, "byte {} is not read, yet: {}", at, e);
                let msg = e.to_string();
                let RecordingError::Format { offset, .. } = e else {
                    return Err(TestCaseError::fail(format!("not a format error: {msg}")));
                };
                // the error points at the field holding the byte
                let field = if at < 8 { 0 } else if at < 12 { 8 } else { 16 };
                prop_assert_eq!(offset, field, "{}", msg);
                prop_assert!(msg.contains(&format!("byte {field}")) && msg.contains("imu.bin"), "{}", msg);
            }
        }
    }

    #[test]
    fn arbitrary_bytes_never_panic(data in proptest::collection::vec(any::<u8>(), 0..400), prefix_header in any::<bool>()) {
        let p = temp_file();
        let mut bytes = Vec::new();
        if prefix_header {
            // a valid header followed by garbage: the garbage is records or trailing bytes
            bytes = write(&[]).1;
        }
        bytes.extend(&data);
        std::fs::write(&p, &bytes).unwrap();
        let imu = read_stream::<ImuSample>(&p);
        let plantar = read_stream::<PlantarSample>(&p);
        let frames = read_stream::<Frame>(&p);
        cleanup(&p);
        if prefix_header {
            let (v, info) = imu.unwrap();
            prop_assert_eq!(v.len() * SIZE + info.trailing_bytes, data.len());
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
