//! Property tests of the device stream decoders: the TSND151 serial frames
//! (`hw::tsnd::protocol::Decoder`), the Nordic-UART insole frames (`hw::ble::nus::NusDecoder`)
//! and every fuzz harness (`hw::fuzzing::TARGETS`: TSND, WT901, NUS, loadsol, BLE replay and
//! layout files). Arbitrary bytes never panic; valid frames split at any point across reads
//! decode to exactly what was sent; a corrupted byte is counted (or still pending) and never
//! yields a frame that was not sent.

use exo_acquire::hw::ble::nus::{self, ForceFrame, NusDecoder};
use exo_acquire::hw::fuzzing::TARGETS;
use exo_acquire::hw::tsnd::protocol::{AgsEvent, Decoder, DecoderStats, Direction, Reply};
use proptest::prelude::*;

const I24: std::ops::RangeInclusive<i32> = -(1 << 23)..=(1 << 23) - 1;

fn ags() -> impl Strategy<Value = AgsEvent> {
    (any::<u32>(), [I24, I24, I24], [I24, I24, I24]).prop_map(|(tick_ms, acc, gyr)| AgsEvent {
        tick_ms,
        acc,
        gyr,
    })
}

/// Cut points for `len` bytes, sorted, with both ends.
fn points(len: usize, cuts: &[usize]) -> Vec<usize> {
    let mut p: Vec<usize> = cuts.iter().map(|c| c % (len + 1)).collect();
    p.push(0);
    p.push(len);
    p.sort_unstable();
    p
}

fn tsnd_decode(data: &[u8], cuts: &[usize]) -> (Vec<AgsEvent>, Vec<u8>, DecoderStats, usize) {
    let mut d = Decoder::new(Direction::ToHost);
    let mut events = Vec::new();
    let mut other = Vec::new();
    for w in points(data.len(), cuts).windows(2) {
        d.feed(&data[w[0]..w[1]], |f| match Reply::parse(f) {
            Some(Reply::Ags(e)) => events.push(e),
            _ => other.push(f.code),
        });
    }
    (events, other, d.stats(), d.buffered())
}

/// seq, device µs, foot, cell mask, force per slot.
type NusSpec = (u8, u32, u8, u8, [Option<f32>; 4]);

fn nus_stream(frames: &[NusSpec]) -> Vec<u8> {
    let mut v = Vec::new();
    for &(seq, us, foot, mask, force) in frames {
        let (b, n) = nus::encode_force(seq, us, foot, mask, force);
        v.extend_from_slice(&b[..n]);
    }
    v
}

fn nus_decode(data: &[u8], cuts: &[usize]) -> (Vec<ForceFrame>, nus::NusStats, usize) {
    let mut d = NusDecoder::new();
    let mut out = Vec::new();
    for w in points(data.len(), cuts).windows(2) {
        d.feed(&data[w[0]..w[1]], |f| out.push(f));
    }
    let buffered = d.buffered();
    (out, d.stats(), buffered)
}

fn nus_frame() -> impl Strategy<Value = NusSpec> {
    (
        any::<u8>(),
        any::<u32>(),
        prop_oneof![Just(0u8), Just(1), Just(nus::FOOT_FROM_LINK)],
        1u8..16,
        proptest::array::uniform4(proptest::option::weighted(
            0.9,
            (0u16..65535).prop_map(|r| f32::from(r) * 0.1),
        )),
    )
}

/// `frames` is a subsequence of `sent`.
fn subsequence<T: PartialEq>(frames: &[T], sent: &[T]) -> bool {
    let mut it = sent.iter();
    frames.iter().all(|f| it.any(|s| s == f))
}

proptest! {

    #[test]
    fn arbitrary_bytes_pass_every_harness(data in proptest::collection::vec(any::<u8>(), 0..400)) {
        for (name, harness) in TARGETS {
            let r = std::panic::catch_unwind(|| harness(&data));
            prop_assert!(r.is_ok(), "target {} failed on {:02x?}", name, data);
        }
    }

    #[test]
    fn tsnd_frames_split_anywhere_decode_to_what_was_sent(
        events in proptest::collection::vec(ags(), 1..30),
        cuts in proptest::collection::vec(any::<usize>(), 0..30),
    ) {
        let data: Vec<u8> = events.iter().flat_map(|e| Reply::Ags(*e).encode().as_bytes().to_vec()).collect();
        let (got, other, stats, buffered) = tsnd_decode(&data, &cuts);
        // By design, an event whose BCC is the header byte 0x9A is held until the next byte
        // shows a header (XOR cannot tell it from a frame cut short): the last one may still
        // be pending, and it comes out with the next frame.
        let last = Reply::Ags(*events.last().unwrap()).encode();
        let held = last.as_bytes().last() == Some(&0x9A);
        if held {
            prop_assert_eq!(&got[..], &events[..events.len() - 1]);
            prop_assert_eq!(buffered, last.as_bytes().len());
            let mut more = data.clone();
            more.extend_from_slice(Reply::Ags(AgsEvent { tick_ms: 1, acc: [0; 3], gyr: [0; 3] }).encode().as_bytes());
            let (again, ..) = tsnd_decode(&more, &cuts);
            prop_assert_eq!(&again[..events.len()], &events[..]);
        } else {
            prop_assert_eq!(&got, &events);
            prop_assert_eq!(buffered, 0);
        }
        prop_assert!(other.is_empty());
        prop_assert_eq!(stats.garbage_bytes + stats.unknown_codes + stats.bad_bcc + stats.suspect, 0);
    }

    #[test]
    fn a_corrupted_tsnd_byte_is_counted_and_never_yields_a_value_not_sent(
        events in proptest::collection::vec(ags(), 1..20),
        at in any::<usize>(),
        flip in 1u8..=255,
        cuts in proptest::collection::vec(any::<usize>(), 0..10),
    ) {
        let mut data: Vec<u8> = events.iter().flat_map(|e| Reply::Ags(*e).encode().as_bytes().to_vec()).collect();
        let at = at % data.len();
        data[at] ^= flip;
        let (got, _other, stats, buffered) = tsnd_decode(&data, &cuts);
        prop_assert!(subsequence(&got, &events), "a value that was not sent: flip 0x{:02x} at byte {}", flip, at);
        prop_assert!(got.len() < events.len(), "the corrupted frame was accepted");
        prop_assert!(
            stats.garbage_bytes + stats.unknown_codes + stats.bad_bcc + stats.suspect > 0 || buffered > 0,
            "the corruption went unnoticed: {:?}", stats
        );
    }

    #[test]
    fn nus_frames_split_anywhere_decode_to_what_was_sent(
        frames in proptest::collection::vec(nus_frame(), 1..20),
        cuts in proptest::collection::vec(any::<usize>(), 0..20),
    ) {
        let data = nus_stream(&frames);
        let whole = nus_decode(&data, &[]);
        let (got, stats, buffered) = nus_decode(&data, &cuts);
        prop_assert_eq!(&got, &whole.0);
        prop_assert_eq!(got.len(), frames.len());
        for (f, &(seq, us, foot, mask, force)) in got.iter().zip(&frames) {
            prop_assert_eq!(f.seq, seq);
            prop_assert_eq!(f.device_us, us);
            prop_assert_eq!(f.foot, (foot != nus::FOOT_FROM_LINK).then_some(u32::from(foot)));
            prop_assert_eq!(f.cell_mask, mask);
            for (k, reading) in force.iter().enumerate() {
                let present = mask & (1 << k) != 0;
                match *reading {
                    Some(v) if present => {
                        prop_assert!(f.valid_mask & (1 << k) != 0);
                        prop_assert!((f.force[k] - v).abs() <= 0.05 + v * 1e-6, "{} vs {}", f.force[k], v);
                    }
                    _ => prop_assert!(f.valid_mask & (1 << k) == 0),
                }
            }
        }
        prop_assert_eq!(stats.frames, frames.len() as u64);
        prop_assert_eq!(stats.garbage_bytes + stats.bad_len + stats.bad_crc + stats.bad_payload, 0);
        prop_assert_eq!(buffered, 0);
    }

    #[test]
    fn a_corrupted_nus_byte_is_counted_and_never_yields_a_frame_not_sent(
        frames in proptest::collection::vec(nus_frame(), 1..12),
        at in any::<usize>(),
        flip in 1u8..=255,
        cuts in proptest::collection::vec(any::<usize>(), 0..10),
    ) {
        let clean = nus_decode(&nus_stream(&frames), &[]).0;
        let mut data = nus_stream(&frames);
        let at = at % data.len();
        data[at] ^= flip;
        let (got, stats, buffered) = nus_decode(&data, &cuts);
        prop_assert!(subsequence(&got, &clean), "a frame that was not sent: flip 0x{:02x} at byte {}", flip, at);
        prop_assert!(got.len() < clean.len(), "the corrupted frame was accepted");
        prop_assert!(
            stats.garbage_bytes + stats.bad_len + stats.bad_crc + stats.bad_payload + stats.unknown_type > 0 || buffered > 0,
            "the corruption went unnoticed: {:?}", stats
        );
    }
}
