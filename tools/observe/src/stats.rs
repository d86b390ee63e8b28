//! Duration samples with percentiles.

/// Durations in ns. Keeps every sample up to a capacity (then every other one is thinned
/// out, keeping the distribution), plus a window of the samples since the last
/// [`Samples::take_window`] for per-second lines.
#[derive(Debug, Clone)]
pub struct Samples {
    all: Vec<u64>,
    window: Vec<u64>,
    capacity: usize,
    stride: usize,
    seen: u64,
    max: u64,
}

impl Default for Samples {
    fn default() -> Self {
        Self::with_capacity(200_000)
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
    /// Percentiles of `v` (sorted in place).
    pub fn of(v: &mut [u64], count: u64, max: u64) -> Self {
        if v.is_empty() {
            return Self::default();
        }
        v.sort_unstable();
        let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
        Self {
            count,
            p50_ns: q(0.50),
            p99_ns: q(0.99),
            max_ns: max.max(*v.last().unwrap()),
            mean_ns: v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64,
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
    pub fn with_capacity(capacity: usize) -> Self {
        Self {
            all: Vec::with_capacity(capacity.min(1 << 16)),
            window: Vec::with_capacity(1024),
            capacity: capacity.max(16),
            stride: 1,
            seen: 0,
            max: 0,
        }
    }

    /// Adds one duration.
    pub fn push(&mut self, ns: u64) {
        self.seen += 1;
        self.max = self.max.max(ns);
        if self.window.len() < 100_000 {
            self.window.push(ns);
        }
        if self.seen.is_multiple_of(self.stride as u64) {
            if self.all.len() == self.capacity {
                // thin out: keep every other sample, take half as many from now on
                let mut i = 0;
                self.all.retain(|_| {
                    i += 1;
                    i % 2 == 0
                });
                self.stride *= 2;
            }
            self.all.push(ns);
        }
    }

    /// Adds a signed duration if it is not negative (clock mismatches are not latencies).
    pub fn push_signed(&mut self, ns: i64) {
        if ns >= 0 {
            self.push(ns as u64)
        }
    }

    pub fn count(&self) -> u64 {
        self.seen
    }

    /// Summary of everything so far.
    pub fn summary(&self) -> Summary {
        let mut v = self.all.clone();
        Summary::of(&mut v, self.seen, self.max)
    }

    /// Summary of the samples since the last call, and a new window.
    pub fn take_window(&mut self) -> Summary {
        let n = self.window.len() as u64;
        let s = Summary::of(&mut self.window, n, 0);
        self.window.clear();
        s
    }

    /// All kept samples (for histograms).
    pub fn values(&self) -> &[u64] {
        &self.all
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles() {
        let mut s = Samples::default();
        for i in 1..=100 {
            s.push(i * 1000);
        }
        let m = s.summary();
        assert_eq!(m.count, 100);
        assert_eq!(m.p50_ns, 51_000);
        assert_eq!(m.p99_ns, 99_000);
        assert_eq!(m.max_ns, 100_000);
        assert_eq!(s.take_window().count, 100);
        assert_eq!(s.take_window().count, 0);
    }

    #[test]
    fn thinning_keeps_the_distribution() {
        let mut s = Samples::with_capacity(100);
        for i in 0..10_000u64 {
            s.push(i % 100);
        }
        let m = s.summary();
        assert_eq!(m.count, 10_000);
        assert!(s.values().len() <= 100);
        assert!((40..=60).contains(&m.p50_ns), "{}", m.p50_ns);
        assert_eq!(m.max_ns, 99);
    }
}
