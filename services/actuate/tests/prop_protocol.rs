//! Property tests of the board protocol decoder (`exo_actuate::protocol`): whatever bytes the
//! serial line delivers, in whatever pieces, the decoder never panics; valid frames split at any
//! point decode to exactly the messages sent; a corrupted byte is counted (or still pending) and
//! never yields a frame that was not sent.
//!
//! Case counts follow `PROPTEST_CASES` (256 by default, as in every `prop_*.rs` test); the seed
//! of a failure is kept in `<test>.proptest-regressions` beside the file and replayed first.

use exo_actuate::protocol::{
    self, Ack, Assist, BoardConfig, DECODER_BUF, Decoder, DecoderStats, Message, MotorEvent, Status,
};
use proptest::prelude::*;

fn message() -> impl Strategy<Value = Message> {
    prop_oneof![
        (
            any::<u8>(),
            any::<u16>(),
            any::<u16>(),
            any::<u8>(),
            any::<u32>()
        )
            .prop_map(
                |(side_mask, intensity_permille, duration_ms, flags, t_host_us)| {
                    Message::Assist(Assist {
                        side_mask,
                        intensity_permille,
                        duration_ms,
                        flags,
                        t_host_us,
                    })
                }
            ),
        Just(Message::Stop),
        any::<u32>().prop_map(|t_host_us| Message::Time { t_host_us }),
        (any::<u16>(), any::<u16>(), any::<u16>()).prop_map(|(a, b, c)| {
            Message::Config(BoardConfig {
                watchdog_ms: a,
                max_intensity_permille: b,
                max_duration_ms: c,
            })
        }),
        (
            any::<u8>(),
            any::<u8>(),
            any::<u8>(),
            any::<u32>(),
            any::<u32>()
        )
            .prop_map(
                |(acked_seq, acked_type, status, t_board_rx_us, t_host_us)| {
                    Message::Ack(Ack {
                        acked_seq,
                        acked_type,
                        status,
                        t_board_rx_us,
                        t_host_us,
                    })
                }
            ),
        (any::<u8>(), any::<u8>(), any::<u32>(), any::<bool>()).prop_map(
            |(seq, side_mask, t_board_us, started)| {
                let e = MotorEvent {
                    seq,
                    side_mask,
                    t_board_us,
                };
                if started {
                    Message::Started(e)
                } else {
                    Message::Done(e)
                }
            }
        ),
        (any::<u8>(), any::<u8>(), any::<u32>(), any::<u16>()).prop_map(
            |(state, faults, t_board_us, battery_mv)| {
                Message::Status(Status {
                    state,
                    faults,
                    t_board_us,
                    battery_mv,
                })
            }
        ),
    ]
}

/// The frames of `messages` back to back, sequence numbers 0, 1, 2, …
fn stream(messages: &[Message]) -> Vec<u8> {
    let mut v = Vec::new();
    for (i, m) in messages.iter().enumerate() {
        v.extend_from_slice(protocol::encode(i as u8, m).as_bytes());
    }
    v
}

/// A decoded frame: its sequence number and message, or its raw type when it has none.
type Decoded = (u8, Result<Message, u8>);

/// Feeds `data` cut at `cuts` (positions, any order, may repeat); returns the frames, the stats
/// and what is still buffered.
fn decode(data: &[u8], cuts: &[usize]) -> (Vec<Decoded>, DecoderStats, usize) {
    let mut points: Vec<usize> = cuts.iter().map(|&c| c.min(data.len())).collect();
    points.push(0);
    points.push(data.len());
    points.sort_unstable();
    let mut d = Decoder::new();
    let mut out = Vec::new();
    for w in points.windows(2) {
        d.feed(&data[w[0]..w[1]], |f| {
            out.push((f.seq, f.message().map_err(|_| f.ty)));
        });
        assert!(d.buffered() <= DECODER_BUF);
    }
    (out, d.stats(), d.buffered())
}

proptest! {

    #[test]
    fn arbitrary_bytes_never_panic_and_chunking_does_not_matter(
        data in proptest::collection::vec(any::<u8>(), 0..600),
        cuts in proptest::collection::vec(any::<usize>(), 0..12),
    ) {
        let cuts: Vec<usize> = cuts.iter().map(|c| c % (data.len() + 1)).collect();
        let whole = decode(&data, &[]);
        let pieces = decode(&data, &cuts);
        prop_assert_eq!(&whole, &pieces);
        let (frames, stats, buffered) = whole;
        prop_assert_eq!(stats.frames, frames.len() as u64);
        // every byte is accounted for: in a frame, dropped, or still buffered
        prop_assert!(stats.dropped_bytes as usize + buffered <= data.len());
    }

    #[test]
    fn valid_frames_split_anywhere_decode_to_what_was_sent(
        messages in proptest::collection::vec(message(), 1..20),
        cuts in proptest::collection::vec(any::<usize>(), 0..20),
        garbage in proptest::collection::vec(any::<u8>().prop_filter("not a sync byte", |b| *b != 0xA5), 0..8),
    ) {
        // garbage before the first frame (no sync byte in it) is skipped and counted
        let mut data = garbage.clone();
        data.extend(stream(&messages));
        let cuts: Vec<usize> = cuts.iter().map(|c| c % (data.len() + 1)).collect();
        let (frames, stats, buffered) = decode(&data, &cuts);
        let want: Vec<Decoded> =
            messages.iter().enumerate().map(|(i, m)| (i as u8, Ok(*m))).collect();
        prop_assert_eq!(frames, want);
        prop_assert_eq!(stats.bad_frames(), 0);
        prop_assert_eq!(stats.dropped_bytes, garbage.len() as u64);
        prop_assert_eq!(buffered, 0);
    }

    #[test]
    fn a_corrupted_byte_is_counted_and_never_yields_a_frame_not_sent(
        messages in proptest::collection::vec(message(), 1..12),
        at in any::<usize>(),
        flip in 1u8..=255,
        cuts in proptest::collection::vec(any::<usize>(), 0..8),
    ) {
        let mut data = stream(&messages);
        let at = at % data.len();
        data[at] ^= flip;
        let cuts: Vec<usize> = cuts.iter().map(|c| c % (data.len() + 1)).collect();
        let (frames, stats, buffered) = decode(&data, &cuts);
        let sent: Vec<Decoded> =
            messages.iter().enumerate().map(|(i, m)| (i as u8, Ok(*m))).collect();
        // what comes out is a subsequence of what was sent: the damaged frame is lost, the
        // others survive in order, nothing new appears
        let mut it = sent.iter();
        for f in &frames {
            prop_assert!(it.any(|s| s == f), "frame {:?} was never sent (flip 0x{:02X} at byte {})", f, flip, at);
        }
        prop_assert!(frames.len() < sent.len(), "the corrupted frame was accepted");
        // the damage shows: dropped bytes or bad frames, or the damaged frame is still pending
        prop_assert!(stats.dropped_bytes > 0 || stats.bad_frames() > 0 || buffered > 0);
    }
}
