//! Latency summaries of one run and the median over repeated runs.
//!
//! Every measurement of the benchmark is repeated (this machine has two noisy cores); a
//! [`Runs`] keeps the per-run [`Summary`]s of one quantity and reports, for p50, p99 and max
//! separately, the median over the runs together with the smallest and largest run value.

use exo_observe::stats::{Samples, Summary};
use serde::Serialize;

/// p50 / p99 / max of a set of durations, ns (through the observers' HdrHistogram: within
/// 0.1 %, the maximum exact).
pub fn summarize(values: &[u64]) -> Summary {
    let mut s = Samples::default();
    for &v in values {
        s.push(v);
    }
    s.summary()
}

/// Median of `v` (the mean of the two middle values for an even count); 0 for none.
pub fn median(v: &[f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let m = s.len() / 2;
    if s.len() % 2 == 1 {
        s[m]
    } else {
        0.5 * (s[m - 1] + s[m])
    }
}

/// One statistic over the runs: the median and the range (µs for latencies, % for CPU).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Spread {
    pub median: f64,
    pub min: f64,
    pub max: f64,
}

impl Spread {
    /// Of a non-empty set.
    fn of(v: &[f64]) -> Self {
        Self {
            median: median(v),
            min: v.iter().copied().fold(f64::INFINITY, f64::min),
            max: v.iter().copied().fold(0.0, f64::max),
        }
    }
}

/// The per-run summaries of one quantity.
#[derive(Debug, Clone, Default)]
pub struct Runs {
    pub runs: Vec<Summary>,
}

/// What [`Runs::report`] gives: medians over the runs of each run's p50, p99 and max, µs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct RunsReport {
    /// Runs with at least one sample.
    pub runs: usize,
    /// Samples over all runs.
    pub samples: u64,
    pub p50: Spread,
    pub p99: Spread,
    pub max: Spread,
}

impl Runs {
    pub fn push(&mut self, s: Summary) {
        self.runs.push(s);
    }

    pub fn report(&self) -> RunsReport {
        let used: Vec<&Summary> = self.runs.iter().filter(|s| s.count > 0).collect();
        let us = |f: fn(&Summary) -> u64| -> Vec<f64> {
            used.iter().map(|s| f(s) as f64 / 1e3).collect()
        };
        if used.is_empty() {
            return RunsReport::default();
        }
        RunsReport {
            runs: used.len(),
            samples: used.iter().map(|s| s.count).sum(),
            p50: Spread::of(&us(|s| s.p50_ns)),
            p99: Spread::of(&us(|s| s.p99_ns)),
            max: Spread::of(&us(|s| s.max_ns)),
        }
    }
}

impl RunsReport {
    /// `p50 / p99 / max` medians in µs, e.g. `18.2 / 61.0 / 240.3`; `-` without samples.
    pub fn cells(&self) -> [String; 3] {
        if self.runs == 0 {
            return ["-".into(), "-".into(), "-".into()];
        }
        [
            fmt_us(self.p50.median),
            fmt_us(self.p99.median),
            fmt_us(self.max.median),
        ]
    }
}

/// A duration in µs with a precision that suits its size.
pub fn fmt_us(us: f64) -> String {
    if us >= 1000.0 {
        format!("{us:.0}")
    } else if us >= 10.0 {
        format!("{us:.1}")
    } else {
        format!("{us:.2}")
    }
}

/// `a / b` as `3.2×`, or `-` when either is missing.
pub fn ratio(a: f64, b: f64) -> String {
    if a > 0.0 && b > 0.0 {
        format!("{:.2}×", a / b)
    } else {
        "-".into()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary(p50: u64, p99: u64, max: u64) -> Summary {
        Summary {
            count: 10,
            p50_ns: p50,
            p99_ns: p99,
            max_ns: max,
            mean_ns: 0.0,
        }
    }

    #[test]
    fn medians_of_runs() {
        assert_eq!(median(&[]), 0.0);
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        let mut r = Runs::default();
        r.push(summary(10_000, 50_000, 900_000));
        r.push(summary(12_000, 40_000, 100_000));
        r.push(summary(11_000, 45_000, 200_000));
        r.push(Summary::default()); // an empty run does not count
        let rep = r.report();
        assert_eq!(rep.runs, 3);
        assert_eq!(rep.samples, 30);
        assert_eq!(rep.p50.median, 11.0);
        assert_eq!(rep.p99.median, 45.0);
        assert_eq!(rep.max.median, 200.0);
        assert_eq!(rep.max.min, 100.0);
        assert_eq!(rep.max.max, 900.0);
        assert_eq!(rep.cells(), ["11.0", "45.0", "200.0"]);
        assert_eq!(Runs::default().report().cells(), ["-", "-", "-"]);
    }

    #[test]
    fn summarize_and_format() {
        let v: Vec<u64> = (1..=100).map(|i| i * 1000).collect();
        let s = summarize(&v);
        let near = |got: u64, want: u64| got.abs_diff(want) * 1000 <= want;
        assert!(near(s.p50_ns, 50_000) && near(s.p99_ns, 99_000), "{s:?}");
        assert_eq!(s.max_ns, 100_000);
        assert_eq!(summarize(&[]).count, 0);
        assert_eq!(fmt_us(1234.5), "1234");
        assert_eq!(fmt_us(12.345), "12.3");
        assert_eq!(fmt_us(1.2345), "1.23");
        assert_eq!(ratio(30.0, 10.0), "3.00×");
        assert_eq!(ratio(0.0, 10.0), "-");
    }
}
