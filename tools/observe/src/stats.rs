//! Duration samples with percentiles, kept in HdrHistograms (`hdrhistogram`, what latency
//! tooling uses): bounded memory whatever the run's length, 3 significant digits (a percentile
//! is within 0.1 % of the sample's value), the exact maximum and sum (hence the mean) kept
//! beside it.

use hdrhistogram::Histogram;

/// Significant digits of the histograms: values within 0.1 % share a bucket.
const SIGFIG: u8 = 3;

fn histogram() -> Histogram<u64> {
    // Auto-resizing: grows to the largest value recorded (a clock jump included).
    Histogram::new(SIGFIG).expect("3 significant digits are within hdrhistogram's 0..=5")
}

/// Records `ns` (growing the histogram; at its 2^63 limit the largest trackable value).
fn record(h: &mut Histogram<u64>, ns: u64) {
    if h.record(ns).is_err() {
        h.saturating_record(ns);
    }
}

/// Durations in ns: everything so far, plus a window of the samples since the last
/// [`Samples::take_window`] for per-second lines.
#[derive(Debug, Clone)]
pub struct Samples {
    all: Histogram<u64>,
    window: Histogram<u64>,
    max: u64,
    window_max: u64,
    /// Exact sums of the samples (the histogram's mean is its buckets' midpoints').
    sum: u128,
    window_sum: u128,
}

impl Default for Samples {
    fn default() -> Self {
        Self {
            all: histogram(),
            window: histogram(),
            max: 0,
            window_max: 0,
            sum: 0,
            window_sum: 0,
        }
    }
}

/// p50 / p99 / max of a set, ns.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Summary {
    pub count: u64,
    pub p50_ns: u64,
    pub p99_ns: u64,
    pub max_ns: u64,
    pub mean_ns: f64,
}

impl Summary {
    /// Percentiles of `h` (to its precision); `max` and `sum` are the exact largest sample and
    /// the exact sum.
    fn of(h: &Histogram<u64>, max: u64, sum: u128) -> Self {
        if h.is_empty() {
            return Self::default();
        }
        Self {
            count: h.len(),
            p50_ns: h.value_at_quantile(0.50).min(max),
            p99_ns: h.value_at_quantile(0.99).min(max),
            max_ns: max,
            mean_ns: sum as f64 / h.len() as f64,
        }
    }

    /// `p50/p99/max` in ms with `digits` decimals.
    pub fn ms(&self, digits: usize) -> String {
        if self.count == 0 {
            return "-".into();
        }
        let f = |ns: u64| ns as f64 / 1e6;
        format!(
            "{:.d$}/{:.d$}/{:.d$}",
            f(self.p50_ns),
            f(self.p99_ns),
            f(self.max_ns),
            d = digits
        )
    }
}

impl Samples {
    /// Adds one duration.
    pub fn push(&mut self, ns: u64) {
        record(&mut self.all, ns);
        record(&mut self.window, ns);
        self.max = self.max.max(ns);
        self.window_max = self.window_max.max(ns);
        self.sum += u128::from(ns);
        self.window_sum += u128::from(ns);
    }

    /// Adds a signed duration if it is not negative (clock mismatches are not latencies).
    pub fn push_signed(&mut self, ns: i64) {
        if ns >= 0 {
            self.push(ns as u64)
        }
    }

    pub fn count(&self) -> u64 {
        self.all.len()
    }

    /// Summary of everything so far.
    pub fn summary(&self) -> Summary {
        Summary::of(&self.all, self.max, self.sum)
    }

    /// Summary of the samples since the last call, and a new window.
    pub fn take_window(&mut self) -> Summary {
        let s = Summary::of(&self.window, self.window_max, self.window_sum);
        self.window.reset();
        self.window_max = 0;
        self.window_sum = 0;
        s
    }

    /// Everything so far, as a histogram (for plots).
    pub fn histogram(&self) -> &Histogram<u64> {
        &self.all
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Within hdrhistogram's precision of `want`.
    fn near(got: u64, want: u64) -> bool {
        got.abs_diff(want) * 1000 <= want
    }

    /// Regression: the mean came from the histogram (bucket midpoints): 30 and 40 µs gave a
    /// mean of 35.012 µs. The exact sum is kept beside it.
    #[test]
    fn the_mean_was_the_histograms_bucket_midpoints_not_the_samples() {
        let mut s = Samples::default();
        s.push(30_000);
        s.push(40_000);
        assert_eq!(s.summary().mean_ns, 35_000.0);
        assert_eq!(s.take_window().mean_ns, 35_000.0);
        s.push(1);
        assert_eq!(s.take_window().mean_ns, 1.0, "the window's sum starts over");
    }

    #[test]
    fn percentiles() {
        let mut s = Samples::default();
        for i in 1..=100 {
            s.push(i * 1000);
        }
        let m = s.summary();
        assert_eq!(m.count, 100);
        assert_eq!(m.mean_ns, 50_500.0);
        assert!(near(m.p50_ns, 50_000), "{}", m.p50_ns);
        assert!(near(m.p99_ns, 99_000), "{}", m.p99_ns);
        assert_eq!(m.max_ns, 100_000);
        let w = s.take_window();
        assert_eq!((w.count, w.max_ns), (100, 100_000));
        assert_eq!(s.take_window().count, 0);
        s.push(7);
        let w = s.take_window();
        assert_eq!((w.count, w.p50_ns, w.max_ns), (1, 7, 7));
        assert_eq!(s.summary().count, 101);
    }

    #[test]
    fn a_long_run_keeps_its_distribution_in_bounded_memory() {
        let mut s = Samples::default();
        for i in 0..1_000_000u64 {
            s.push(1_000_000 + (i % 1000) * 10_000);
        }
        let m = s.summary();
        assert_eq!(m.count, 1_000_000);
        assert!(near(m.p50_ns, 5_990_000), "{}", m.p50_ns);
        assert_eq!(m.max_ns, 10_990_000);
        // The histogram's buckets, not a million samples.
        assert!(s.histogram().distinct_values() < 20_000);
        // A clock jump of an hour is recorded, not a panic.
        s.push(3_600_000_000_000);
        assert_eq!(s.summary().max_ns, 3_600_000_000_000);
    }
}
