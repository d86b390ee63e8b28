//! Host/board clock offset from TIME round trips (NTP-style, minimum round trip wins).
//!
//! The host sends `TIME` (or `ASSIST`) with the low 32 bits of its monotonic clock in µs
//! (`t1`); the board answers with an `ACK` carrying its own clock when the frame arrived (`t2`)
//! and the echoed `t1`; the host reads the ACK at `t4`. The board answers at once, so its send
//! time is taken as `t2`, and
//!
//! ```text
//! rtt    = t4 − t1
//! offset = t2 − (t1 + t4) / 2          (board − host)
//! ```
//!
//! The error of one sample is at most `rtt / 2`, so [`ClockSync`] keeps a window of recent
//! samples and uses the one with the smallest round trip: a late read (scheduler, USB latency)
//! only makes a sample worse, never better. The window bounds how long a good but old sample can
//! hide a drifting board clock.
//!
//! Both clocks travel as wrapping `u32` µs; [`unwrap_host_us`] and [`BoardClock`] turn them back
//! into full 64-bit times using the nearest value to a reference.

/// Samples kept for the minimum-RTT choice (at 10 Hz: the last 1.6 s).
pub const WINDOW: usize = 16;

/// Round trips longer than this are discarded (a stuck reader, not a measurement).
pub const MAX_RTT_NS: u64 = 200_000_000;

/// Low 32 bits of a host time in µs, as sent in `t_host_us`.
pub fn host_us_low32(t_host_ns: u64) -> u32 {
    (t_host_ns / 1_000) as u32
}

/// The full host time (ns, µs resolution) whose low 32 µs bits are `low`, nearest to
/// `reference_ns` (valid within ±35 minutes of it).
pub fn unwrap_host_us(low: u32, reference_ns: u64) -> u64 {
    let ref_us = reference_ns / 1_000;
    let delta = (ref_us as u32).wrapping_sub(low) as i32 as i64;
    let us = (ref_us as i64 - delta).max(0);
    us as u64 * 1_000
}

/// Unwraps the board's 32-bit µs clock into a 64-bit µs count.
#[derive(Debug, Default, Clone, Copy)]
pub struct BoardClock {
    last: Option<u64>,
}

impl BoardClock {
    /// The 64-bit board time (µs) of a 32-bit stamp, taking the value nearest to the latest one
    /// seen (stamps may arrive slightly out of order: an ACK's receive time precedes a STATUS
    /// sent just before it).
    pub fn unwrap(&mut self, t_board_us: u32) -> u64 {
        let full = match self.last {
            None => u64::from(t_board_us),
            Some(last) => {
                let delta = t_board_us.wrapping_sub(last as u32) as i32 as i64;
                (last as i64 + delta).max(0) as u64
            }
        };
        self.last = Some(self.last.map_or(full, |l| l.max(full)));
        full
    }
}

/// One round trip.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sample {
    /// Host time the request was sent (`t1`).
    pub t_send_ns: u64,
    /// Board time the request arrived (`t2`, unwrapped).
    pub t_board_ns: u64,
    /// Host time the answer was read (`t4`).
    pub t_recv_ns: u64,
}

impl Sample {
    pub fn rtt_ns(&self) -> u64 {
        self.t_recv_ns.saturating_sub(self.t_send_ns)
    }

    /// Board minus host clock.
    pub fn offset_ns(&self) -> i64 {
        let mid = (i128::from(self.t_send_ns) + i128::from(self.t_recv_ns)) / 2;
        (i128::from(self.t_board_ns) - mid) as i64
    }
}

/// The current estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Offset {
    /// Board clock minus host clock, ns.
    pub board_minus_host_ns: i64,
    /// Round trip of the sample it comes from: the estimate is within ±rtt/2.
    pub rtt_ns: u64,
}

/// Minimum-RTT offset estimator over a window of recent round trips (no allocation).
#[derive(Debug, Clone)]
pub struct ClockSync {
    samples: [Option<Sample>; WINDOW],
    next: usize,
    accepted: u64,
    rejected: u64,
}

impl Default for ClockSync {
    fn default() -> Self {
        Self::new()
    }
}

impl ClockSync {
    pub fn new() -> Self {
        Self {
            samples: [None; WINDOW],
            next: 0,
            accepted: 0,
            rejected: 0,
        }
    }

    /// Adds a round trip; returns false (and ignores it) if it is impossible (answer before
    /// request) or longer than [`MAX_RTT_NS`].
    pub fn add(&mut self, s: Sample) -> bool {
        if s.t_recv_ns < s.t_send_ns || s.rtt_ns() > MAX_RTT_NS {
            self.rejected += 1;
            return false;
        }
        self.samples[self.next] = Some(s);
        self.next = (self.next + 1) % WINDOW;
        self.accepted += 1;
        true
    }

    /// Samples accepted / rejected so far.
    pub fn counts(&self) -> (u64, u64) {
        (self.accepted, self.rejected)
    }

    /// The minimum-RTT sample of the window.
    pub fn best(&self) -> Option<Sample> {
        self.samples
            .iter()
            .flatten()
            .min_by_key(|s| s.rtt_ns())
            .copied()
    }

    /// The current offset estimate, `None` before the first round trip.
    pub fn offset(&self) -> Option<Offset> {
        self.best().map(|s| Offset {
            board_minus_host_ns: s.offset_ns(),
            rtt_ns: s.rtt_ns(),
        })
    }

    /// A board time mapped onto the host clock.
    pub fn board_to_host_ns(&self, t_board_ns: u64) -> Option<u64> {
        let o = self.offset()?;
        Some((i128::from(t_board_ns) - i128::from(o.board_minus_host_ns)).max(0) as u64)
    }

    /// A host time mapped onto the board clock.
    pub fn host_to_board_ns(&self, t_host_ns: u64) -> Option<u64> {
        let o = self.offset()?;
        Some((i128::from(t_host_ns) + i128::from(o.board_minus_host_ns)).max(0) as u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn symmetric_round_trip_gives_exact_offset() {
        let mut c = ClockSync::new();
        assert!(c.offset().is_none());
        // Board clock = host − 5 s; 2 ms each way.
        let host_send = 10_000 * MS;
        let board_rx = host_send + 2 * MS - 5_000 * MS;
        assert!(c.add(Sample {
            t_send_ns: host_send,
            t_board_ns: board_rx,
            t_recv_ns: host_send + 4 * MS,
        }));
        let o = c.offset().unwrap();
        assert_eq!(o.board_minus_host_ns, -5_000 * MS as i64);
        assert_eq!(o.rtt_ns, 4 * MS);
        assert_eq!(c.board_to_host_ns(board_rx), Some(host_send + 2 * MS));
        assert_eq!(c.host_to_board_ns(host_send + 2 * MS), Some(board_rx));
    }

    #[test]
    fn minimum_rtt_sample_wins() {
        let mut c = ClockSync::new();
        let true_offset: i64 = 3_000 * MS as i64; // board ahead of host by 3 s
        let mut t = 1_000 * MS;
        // Asymmetric delays: a slow return path biases a sample by half its extra delay.
        for (up, down) in [(1, 30), (2, 2), (1, 12), (5, 1)] {
            let board = (t + up * MS) as i64 + true_offset;
            c.add(Sample {
                t_send_ns: t,
                t_board_ns: board as u64,
                t_recv_ns: t + (up + down) * MS,
            });
            t += 100 * MS;
        }
        let o = c.offset().unwrap();
        assert_eq!(o.rtt_ns, 4 * MS);
        assert_eq!(o.board_minus_host_ns, true_offset);
    }

    #[test]
    fn window_forgets_old_samples() {
        let mut c = ClockSync::new();
        c.add(Sample {
            t_send_ns: 0,
            t_board_ns: 500,
            t_recv_ns: 1_000,
        });
        for i in 1..=WINDOW as u64 {
            c.add(Sample {
                t_send_ns: i * MS,
                t_board_ns: i * MS + 7 * MS,
                t_recv_ns: i * MS + 2 * MS,
            });
        }
        // The 1 µs round trip has left the window; the 2 ms ones remain.
        assert_eq!(c.offset().unwrap().rtt_ns, 2 * MS);
        assert_eq!(c.offset().unwrap().board_minus_host_ns, 6 * MS as i64);
    }

    #[test]
    fn impossible_samples_are_rejected() {
        let mut c = ClockSync::new();
        assert!(!c.add(Sample {
            t_send_ns: 10,
            t_board_ns: 0,
            t_recv_ns: 5,
        }));
        assert!(!c.add(Sample {
            t_send_ns: 0,
            t_board_ns: 0,
            t_recv_ns: MAX_RTT_NS + 1,
        }));
        assert_eq!(c.counts(), (0, 2));
        assert!(c.offset().is_none());
    }

    #[test]
    fn host_us_unwraps_across_the_32_bit_boundary() {
        let wrap_ns = (1u64 << 32) * 1_000;
        // Sent just before the wrap, read just after it.
        let sent = 5 * wrap_ns - 3_000;
        let now = 5 * wrap_ns + 2_000;
        assert_eq!(unwrap_host_us(host_us_low32(sent), now), sent);
        // And the ordinary case.
        assert_eq!(
            unwrap_host_us(host_us_low32(123_456_000), 124_000_000),
            123_456_000
        );
    }

    #[test]
    fn board_clock_unwraps_and_tolerates_reordering() {
        let mut b = BoardClock::default();
        assert_eq!(b.unwrap(u32::MAX - 10), u64::from(u32::MAX - 10));
        assert_eq!(b.unwrap(5), (1u64 << 32) + 5);
        // A slightly older stamp maps just before, not 71 minutes later.
        assert_eq!(b.unwrap(u32::MAX - 2), u64::from(u32::MAX - 2));
        assert_eq!(b.unwrap(10), (1u64 << 32) + 10);
    }
}
