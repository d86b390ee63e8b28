//! Sensor clock → host clock: offset and drift from timestamped clock reads.
//!
//! The driver sets the sensor's clock at start (0x11) and then reads it back (0x12) now and
//! then. Each read is one round trip: sent at host time `t1`, the sensor samples its clock at
//! some unknown instant in `[t1, t4]`, the answer is read at `t4`. Taking the midpoint, the
//! offset `device − host` of one read is known to ±`rtt/2` (plus the sensor's 1 ms resolution;
//! the reported millisecond is taken to be truncated, so half a millisecond is added).
//!
//! [`ClockEstimator`] keeps the last [`WINDOW`] reads (no allocation) and:
//! * keeps only the good ones: round trip at most the smallest in the window plus a tolerance
//!   ([`RTT_TOLERANCE_NS`] or the smallest round trip itself, whichever is larger), so a read
//!   delayed by the scheduler or the radio is ignored (minimum-RTT filtering);
//! * fits `offset(h) = a + k·(h − h_ref)` through them by least squares once they span
//!   [`MIN_DRIFT_SPAN_NS`] (the drift `k`, clamped to ±[`MAX_DRIFT`]); before that `k = 0` and
//!   `a` is the mean offset of the good reads.
//!
//! A device time `d` then maps to the host time `h` solving `d = h + a + k·(h − h_ref)`.

/// Clock reads kept.
pub const WINDOW: usize = 64;
/// Reads with a round trip longer than this are rejected outright.
pub const MAX_RTT_NS: u64 = 500_000_000;
/// A read is "good" when its round trip is at most the window's minimum plus this (or plus the
/// minimum itself when that is larger).
pub const RTT_TOLERANCE_NS: u64 = 2_000_000;
/// The drift is fitted only once the good reads span this much host time.
pub const MIN_DRIFT_SPAN_NS: u64 = 10_000_000_000;
/// Largest drift believed (a crystal is within ±100 ppm; this leaves room).
pub const MAX_DRIFT: f64 = 500e-6;
/// Half the sensor's clock resolution, added to each read (truncated milliseconds).
pub const HALF_RESOLUTION_NS: u64 = 500_000;

/// One clock read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClockRead {
    /// Host time the request was written (`t1`).
    pub t_send_ns: u64,
    /// The sensor's clock in the answer, ns (whatever epoch the device uses).
    pub device_ns: u64,
    /// Host time the answer was read (`t4`).
    pub t_recv_ns: u64,
}

impl ClockRead {
    pub fn rtt_ns(&self) -> u64 {
        self.t_recv_ns.saturating_sub(self.t_send_ns)
    }

    /// Host midpoint of the round trip.
    pub fn host_mid_ns(&self) -> u64 {
        self.t_send_ns + self.rtt_ns() / 2
    }

    /// Device minus host at the midpoint, ns.
    pub fn offset_ns(&self) -> i64 {
        (i128::from(self.device_ns + HALF_RESOLUTION_NS) - i128::from(self.host_mid_ns())) as i64
    }
}

/// The current mapping.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClockModel {
    /// Device minus host at `ref_host_ns`, ns.
    pub offset_ns: f64,
    /// Host reference time of the fit.
    pub ref_host_ns: u64,
    /// Drift: d(offset)/d(host), dimensionless (1e-6 = 1 ppm, device fast).
    pub drift: f64,
    /// Smallest round trip of the window (the mapping is within about half of it).
    pub min_rtt_ns: u64,
    /// Reads the fit used.
    pub used: usize,
}

impl ClockModel {
    /// Device minus host at host time `h`.
    pub fn offset_at(&self, h: u64) -> f64 {
        self.offset_ns + self.drift * (h as f64 - self.ref_host_ns as f64)
    }

    /// The host time at which the device clock reads `device_ns`.
    pub fn device_to_host(&self, device_ns: u64) -> u64 {
        // d = h + a + k (h − r)  ⇒  h = (d − a + k r) / (1 + k), computed relative to r to keep
        // the precision of f64 (times are ~1e18 ns).
        let r = self.ref_host_ns as f64;
        let d_rel = device_ns as f64 - r;
        let h_rel = (d_rel - self.offset_ns) / (1.0 + self.drift);
        let h = r + h_rel;
        if h <= 0.0 { 0 } else { h.round() as u64 }
    }

    /// The device clock at host time `host_ns`.
    pub fn host_to_device(&self, host_ns: u64) -> u64 {
        let d = host_ns as f64 + self.offset_at(host_ns);
        if d <= 0.0 { 0 } else { d.round() as u64 }
    }
}

/// Offset and drift estimator over a window of clock reads.
#[derive(Debug, Clone)]
pub struct ClockEstimator {
    reads: [Option<ClockRead>; WINDOW],
    next: usize,
    accepted: u64,
    rejected: u64,
    model: Option<ClockModel>,
}

impl Default for ClockEstimator {
    fn default() -> Self {
        Self::new()
    }
}

impl ClockEstimator {
    pub fn new() -> Self {
        Self {
            reads: [None; WINDOW],
            next: 0,
            accepted: 0,
            rejected: 0,
            model: None,
        }
    }

    /// Forgets every read (after the sensor clock was set again).
    pub fn reset(&mut self) {
        *self = Self {
            accepted: self.accepted,
            rejected: self.rejected,
            ..Self::new()
        };
    }

    /// Adds a read and refits; returns false (ignoring it) for an impossible read (answer
    /// before request) or one slower than [`MAX_RTT_NS`].
    pub fn add(&mut self, r: ClockRead) -> bool {
        if r.t_recv_ns < r.t_send_ns || r.rtt_ns() > MAX_RTT_NS {
            self.rejected += 1;
            return false;
        }
        self.reads[self.next] = Some(r);
        self.next = (self.next + 1) % WINDOW;
        self.accepted += 1;
        self.model = self.fit();
        true
    }

    /// Reads accepted and rejected so far.
    pub fn counts(&self) -> (u64, u64) {
        (self.accepted, self.rejected)
    }

    /// The current model, `None` before the first read.
    pub fn model(&self) -> Option<ClockModel> {
        self.model
    }

    pub fn device_to_host(&self, device_ns: u64) -> Option<u64> {
        self.model.map(|m| m.device_to_host(device_ns))
    }

    pub fn host_to_device(&self, host_ns: u64) -> Option<u64> {
        self.model.map(|m| m.host_to_device(host_ns))
    }

    fn fit(&self) -> Option<ClockModel> {
        let min_rtt = self.reads.iter().flatten().map(|r| r.rtt_ns()).min()?;
        let limit = min_rtt + RTT_TOLERANCE_NS.max(min_rtt);
        let good = || {
            self.reads
                .iter()
                .flatten()
                .filter(move |r| r.rtt_ns() <= limit)
        };
        let (mut n, mut lo, mut hi) = (0usize, u64::MAX, 0u64);
        for r in good() {
            n += 1;
            lo = lo.min(r.host_mid_ns());
            hi = hi.max(r.host_mid_ns());
        }
        // Least squares relative to the newest good read's time.
        let ref_host = hi;
        let (mut sx, mut sy, mut sxx, mut sxy) = (0f64, 0f64, 0f64, 0f64);
        for r in good() {
            let x = r.host_mid_ns() as f64 - ref_host as f64;
            let y = r.offset_ns() as f64;
            sx += x;
            sy += y;
            sxx += x * x;
            sxy += x * y;
        }
        let nf = n as f64;
        let mean_y = sy / nf;
        let (offset, drift) = if hi - lo >= MIN_DRIFT_SPAN_NS && n >= 4 {
            let mean_x = sx / nf;
            let var = sxx - nf * mean_x * mean_x;
            let k = if var > 0.0 {
                ((sxy - nf * mean_x * mean_y) / var).clamp(-MAX_DRIFT, MAX_DRIFT)
            } else {
                0.0
            };
            (mean_y - k * mean_x, k)
        } else {
            (mean_y, 0.0)
        };
        Some(ClockModel {
            offset_ns: offset,
            ref_host_ns: ref_host,
            drift,
            min_rtt_ns: min_rtt,
            used: n,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;
    const S: u64 = 1_000_000_000;

    /// A device clock `device = offset + host·(1 + drift)`, read in whole milliseconds at a
    /// point `up` after the request, answer back `down` later.
    fn read(host: u64, offset: i64, drift: f64, up: u64, down: u64) -> ClockRead {
        let at = host + up;
        let device = (at as f64 * (1.0 + drift)) as i64 + offset;
        ClockRead {
            t_send_ns: host,
            device_ns: (device as u64 / MS) * MS,
            t_recv_ns: at + down,
        }
    }

    #[test]
    fn one_read_gives_the_offset_within_the_resolution() {
        let mut c = ClockEstimator::new();
        assert!(c.model().is_none());
        let offset = 7_000 * S as i64 + 123_456;
        assert!(c.add(read(100 * S, offset, 0.0, MS, MS)));
        let m = c.model().unwrap();
        assert!((m.offset_ns - offset as f64).abs() <= 0.5e6 + 1.0, "{m:?}");
        assert_eq!(m.drift, 0.0);
        let d = 100 * S + offset as u64;
        let h = c.device_to_host(d).unwrap();
        assert!(h.abs_diff(100 * S) <= MS / 2 + 1, "{h}");
    }

    #[test]
    fn slow_reads_are_ignored() {
        let mut c = ClockEstimator::new();
        let offset = -3 * S as i64;
        let mut t = 50 * S;
        // One read with a slow way back (biased by 20 ms), the rest symmetric.
        c.add(read(t, offset, 0.0, MS, 40 * MS));
        for _ in 0..5 {
            t += 100 * MS;
            c.add(read(t, offset, 0.0, MS, MS));
        }
        let m = c.model().unwrap();
        assert_eq!(m.used, 5);
        assert_eq!(m.min_rtt_ns, 2 * MS);
        assert!((m.offset_ns - offset as f64).abs() <= 0.5e6 + 1.0, "{m:?}");
    }

    #[test]
    fn drift_is_fitted_and_tracked() {
        let mut c = ClockEstimator::new();
        let drift = 40e-6; // device 40 ppm fast
        let offset = 12 * S as i64;
        let mut t = 1_000 * S;
        let mut jitter = 0u64;
        for i in 0..40 {
            jitter = (jitter * 7 + 3) % 5; // 0..4 × 0.3 ms of extra delay
            let up = MS + jitter * 300_000;
            c.add(read(t, offset, drift, up, up));
            t += 2 * S;
            if i == 3 {
                assert_eq!(c.model().unwrap().drift, 0.0, "span still too short");
            }
        }
        let m = c.model().unwrap();
        assert!((m.drift - drift).abs() < 2e-6, "drift {:.3e}", m.drift);
        // Map a device time 30 s past the last read: the error stays well below a millisecond.
        let h_true = t + 30 * S;
        let d = (h_true as f64 * (1.0 + drift)) as u64 + offset as u64;
        let h = m.device_to_host(d);
        assert!(
            h.abs_diff(h_true) < 600_000,
            "{} ns off",
            h.abs_diff(h_true)
        );
        assert!(m.host_to_device(h).abs_diff(d) < 2);
    }

    #[test]
    fn impossible_reads_are_rejected_and_drift_is_clamped() {
        let mut c = ClockEstimator::new();
        assert!(!c.add(ClockRead {
            t_send_ns: 10,
            device_ns: 0,
            t_recv_ns: 5
        }));
        assert!(!c.add(ClockRead {
            t_send_ns: 0,
            device_ns: 0,
            t_recv_ns: MAX_RTT_NS + 1
        }));
        assert_eq!(c.counts(), (0, 2));
        // A clock 1 % fast is impossible for a crystal: clamp.
        for i in 0..10u64 {
            c.add(read(i * 5 * S, 0, 0.01, MS, MS));
        }
        assert_eq!(c.model().unwrap().drift, MAX_DRIFT);
        c.reset();
        assert!(c.model().is_none());
        assert_eq!(c.counts(), (10, 2));
    }
}
