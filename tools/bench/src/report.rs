//! The results of a benchmark run: aggregation over runs, the text tables, the JSON report and
//! the targets.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::Serialize;

use crate::chain::{self, ChainRun};
use crate::hop::Mech;
use crate::stats::{Runs, RunsReport, Spread, fmt_us, median, ratio, summarize};
use crate::table1::{KernelTable, Row};

/// One pattern of the hop benchmark (`rate` or `burst`): per transport over the runs.
#[derive(Debug, Clone, Default, Serialize)]
pub struct HopPattern {
    /// e.g. `one message every 10 ms`.
    pub describe: String,
    pub transports: BTreeMap<&'static str, HopResult>,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct HopResult {
    pub what: &'static str,
    #[serde(flatten)]
    pub latency: RunsReport,
    /// Messages lost over all runs.
    pub lost: usize,
}

/// Collects the hop runs of one pattern.
#[derive(Debug, Default)]
pub struct HopCollect {
    runs: BTreeMap<&'static str, (Runs, usize)>,
}

/// The timer rows of the hop table (no transport: the wake-up floor).
pub const TIMER: &str = "timer";
pub const TIMER_RT: &str = "timer-rt";

impl HopCollect {
    pub fn add(&mut self, mech: Mech, latencies: Vec<u64>, lost: usize) {
        self.add_row(mech.name(), latencies, lost);
    }

    /// Adds a run of any row ([`Mech`] names, [`TIMER`], [`TIMER_RT`]).
    pub fn add_row(&mut self, name: &'static str, latencies: Vec<u64>, lost: usize) {
        let e = self.runs.entry(name).or_default();
        e.0.push(summarize(&latencies));
        e.1 += lost;
    }

    pub fn finish(&self, describe: String) -> HopPattern {
        let what = |name: &str| -> &'static str {
            match name {
                TIMER => "clock_nanosleep wake-up, no message (normal scheduler)",
                TIMER_RT => "clock_nanosleep wake-up, no message (SCHED_FIFO)",
                n => Mech::parse(n).map_or("", Mech::describe),
            }
        };
        HopPattern {
            describe,
            transports: self
                .runs
                .iter()
                .map(|(name, (r, lost))| {
                    (
                        *name,
                        HopResult {
                            what: what(name),
                            latency: r.report(),
                            lost: *lost,
                        },
                    )
                })
                .collect(),
        }
    }
}

/// One chain configuration over its runs.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ChainResult {
    /// The knobs, as the supervisor describes them.
    pub tuning: String,
    /// CPUs the benchmark itself ran on ("" = any).
    pub bench_cpus: String,
    pub runs: usize,
    pub hops: BTreeMap<&'static str, RunsReport>,
    pub probe_hops: BTreeMap<&'static str, RunsReport>,
    /// % of one core, median over the runs, per process.
    pub cpu_percent: BTreeMap<String, Spread>,
    /// Sum over the services, median over the runs.
    pub cpu_services_percent: Spread,
    /// Totals over the runs.
    pub frames: u64,
    pub predictions: u64,
    pub commands: u64,
    pub untimed_frames: u64,
    /// (service, scheduling, CPUs) read back from /proc in the first run.
    pub applied: Vec<(String, String, String)>,
    pub warnings: Vec<String>,
    /// Median 1-minute load average at the start of the runs (about 0 on an idle machine).
    pub load1: f64,
    /// Median over the runs of the machine's unused CPU time, % of all CPUs.
    pub machine_idle_percent: f64,
    /// Median over the runs of the hypervisor's steal time, % of all CPUs.
    pub steal_percent: f64,
}

impl ChainResult {
    pub fn from_runs(tuning: String, bench_cpus: String, runs: &[ChainRun]) -> Self {
        let mut hops: BTreeMap<&'static str, Runs> = BTreeMap::new();
        let mut probe: BTreeMap<&'static str, Runs> = BTreeMap::new();
        let mut cpu: BTreeMap<String, Vec<f64>> = BTreeMap::new();
        let mut total = Vec::new();
        let mut r = ChainResult {
            tuning,
            bench_cpus,
            runs: runs.len(),
            ..Default::default()
        };
        for run in runs {
            for (h, s) in &run.hops {
                hops.entry(h).or_default().push(*s);
            }
            for (h, s) in &run.probe_hops {
                probe.entry(h).or_default().push(*s);
            }
            for u in &run.cpu {
                cpu.entry(u.name.clone()).or_default().push(u.percent);
            }
            if !run.cpu.is_empty() {
                total.push(run.cpu_services_percent);
            }
            r.frames += run.frames;
            r.predictions += run.predictions;
            r.commands += run.commands;
            r.untimed_frames += run.untimed_frames;
            for w in &run.warnings {
                if !r.warnings.contains(w) {
                    r.warnings.push(w.clone());
                }
            }
        }
        if let Some(first) = runs.first() {
            r.applied = first.applied.clone();
        }
        r.load1 = median(&runs.iter().map(|x| x.load1).collect::<Vec<_>>());
        r.machine_idle_percent = median(
            &runs
                .iter()
                .map(|x| x.machine_idle_percent)
                .collect::<Vec<_>>(),
        );
        r.steal_percent = median(&runs.iter().map(|x| x.steal_percent).collect::<Vec<_>>());
        r.hops = hops.into_iter().map(|(k, v)| (k, v.report())).collect();
        r.probe_hops = probe.into_iter().map(|(k, v)| (k, v.report())).collect();
        let spread = |v: &[f64]| Spread {
            median: median(v),
            min: v.iter().copied().fold(f64::INFINITY, f64::min),
            max: v.iter().copied().fold(0.0, f64::max),
        };
        r.cpu_percent = cpu.iter().map(|(k, v)| (k.clone(), spread(v))).collect();
        if !total.is_empty() {
            r.cpu_services_percent = spread(&total);
        }
        r
    }
}

/// A target of the brief, as a result.
#[derive(Debug, Clone, Serialize)]
pub struct Target {
    pub name: String,
    pub value: Option<f64>,
    pub limit: f64,
    pub unit: &'static str,
    /// `None` when not measured.
    pub pass: Option<bool>,
    pub note: String,
}

impl Target {
    fn new(name: &str, value: Option<f64>, limit: f64, unit: &'static str, note: String) -> Self {
        Self {
            name: name.into(),
            value,
            limit,
            unit,
            pass: value.map(|v| v < limit),
            note,
        }
    }

    pub fn verdict(&self) -> &'static str {
        match self.pass {
            Some(true) => "PASS",
            Some(false) => "MISS",
            None => "not measured",
        }
    }
}

/// Everything a run of `exo-bench` found.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Report {
    pub machine: String,
    pub quick: bool,
    pub command: String,
    /// Which model the chain ran (`bundled`, a path, or the random fallback).
    pub model: String,
    pub hop_runs: usize,
    pub chain_runs: usize,
    pub hop: BTreeMap<&'static str, HopPattern>,
    /// iceoryx2 / uds and iceoryx2 / channel, per pattern and statistic.
    pub hop_ratios: BTreeMap<String, f64>,
    /// In run order of the configurations.
    pub chain_order: Vec<String>,
    pub chain: BTreeMap<String, ChainResult>,
    pub table1: Vec<Row>,
    /// Every kernel × schedule of the predictor, same run (`table1::run_kernels`).
    pub table1_kernels: Option<KernelTable>,
    pub targets: Vec<Target>,
    /// Files of the benchmark's bus prefixes still present at the end (should be empty).
    pub leftovers: Vec<String>,
    /// 1-minute load average at the start and at the end.
    pub load1_start: f64,
    pub load1_end: f64,
    /// Unused CPU time of the machine during the hop part, % of all CPUs.
    pub hop_machine_idle_percent: Option<f64>,
}

/// Below this share of unused CPU time (the benchmark itself uses a few %), a part did not run
/// on an otherwise idle machine.
pub const BUSY_IDLE_PERCENT: f64 = 85.0;

/// The chain configuration with the predictor in spin mode (`exo-bench`'s `spin:predict`).
pub const SPIN_CONFIG: &str = "spin:predict";

/// The software chain's p99 of one configuration: sample → prediction (per frame) +
/// prediction → actuator + actuator send (per command), and how it was made up.
fn chain_p99(name: &str, c: &ChainResult) -> (Option<f64>, String) {
    let p99 = |h: &str| c.hops.get(h).filter(|r| r.runs > 0).map(|r| r.p99.median);
    let per_cmd = c.hops.get("chain").filter(|h| h.runs > 0);
    let direct = per_cmd.map_or(String::new(), |h| {
        format!(
            "; measured directly per assist command: p99 {} µs over {} commands",
            fmt_us(h.p99.median),
            h.samples
        )
    });
    match (
        p99("raw→prediction"),
        p99("prediction→actuator"),
        p99("actuator send"),
    ) {
        (Some(a), Some(b), Some(d)) => (
            Some(a + b + d),
            format!(
                "config {name}: p99 of sample→prediction (per frame) + prediction→actuator + actuator send (per command): {} + {} + {} µs{direct}",
                fmt_us(a),
                fmt_us(b),
                fmt_us(d)
            ),
        ),
        (Some(a), _, _) => (
            Some(a),
            format!(
                "config {name}: sample → prediction only: no assist command was sent, so the actuator part is not in it"
            ),
        ),
        _ => (None, format!("config {name}: nothing timed")),
    }
}

impl Report {
    /// Fills [`Report::hop_ratios`] from the hop results.
    pub fn compute_ratios(&mut self) {
        for (pattern, p) in &self.hop {
            let get = |m: &str| p.transports.get(m).map(|r| r.latency);
            let Some(ipc) = get("iceoryx2") else { continue };
            for other in ["uds", "channel"] {
                if let Some(o) = get(other) {
                    for (stat, a, b) in [
                        ("p50", ipc.p50.median, o.p50.median),
                        ("p99", ipc.p99.median, o.p99.median),
                    ] {
                        if a > 0.0 && b > 0.0 {
                            self.hop_ratios
                                .insert(format!("{pattern} {stat} iceoryx2/{other}"), a / b);
                        }
                    }
                }
            }
        }
    }

    /// Fills [`Report::targets`].
    pub fn compute_targets(&mut self) {
        self.targets.clear();
        let t20 = self.table1.iter().find(|r| r.n == 20);
        self.targets.push(Target::new(
            "prediction compute, n = 20, median (push_frame + predict)",
            t20.map(|r| r.per_frame_us),
            20.0,
            "µs",
            t20.map_or(String::new(), |r| {
                format!(
                    "whole window from scratch: {} µs",
                    fmt_us(r.whole_window_us)
                )
            }),
        ));
        let base = self
            .chain_order
            .first()
            .and_then(|n| self.chain.get(n).map(|c| (n.clone(), c)));
        let (chain_value, chain_note) = match &base {
            Some((name, c)) => chain_p99(name, c),
            None => (None, "chain not run".into()),
        };
        self.targets.push(Target::new(
            "software chain p99 (median over runs)",
            chain_value,
            200.0,
            "µs",
            chain_note,
        ));
        let cpu = base
            .as_ref()
            .filter(|(_, c)| !c.cpu_percent.is_empty())
            .map(|(_, c)| c.cpu_services_percent.median);
        self.targets.push(Target::new(
            "all services together, CPU at full rate",
            cpu,
            10.0,
            "% of one core",
            base.as_ref().map_or("chain not run".into(), |(n, _)| {
                format!("config {n}: resample + predict + actuate (with its emulated board thread)")
            }),
        ));
        // What the predict stage adds to its compute (wake-up, copies, publishing): frame →
        // prediction p50 minus compute p50, in event mode and in spin mode.
        let spin = self
            .chain
            .get(SPIN_CONFIG)
            .map(|c| (SPIN_CONFIG.to_string(), c));
        for (what, cfg) in [("event mode", &base), ("spin mode", &spin)] {
            let value = cfg.as_ref().and_then(|(_, c)| {
                let p50 = |h: &str| c.hops.get(h).filter(|r| r.runs > 0).map(|r| r.p50.median);
                Some(p50("frame→prediction")? - p50("compute")?)
            });
            self.targets.push(Target::new(
                &format!("predict stage beyond its compute, p50, {what}"),
                value,
                30.0,
                "µs",
                cfg.as_ref().map_or("not run".into(), |(n, _)| {
                    format!("config {n}: frame→prediction p50 − compute p50")
                }),
            ));
        }
        let (spin_value, spin_note) = match &spin {
            Some((name, c)) => {
                let (v, note) = chain_p99(name, c);
                (
                    v,
                    format!(
                        "{note}; only the predictor spins here (one CPU of its own), resample and \
                         actuate wait on events"
                    ),
                )
            }
            None => (None, format!("config {SPIN_CONFIG} not run (needs 2 CPUs)")),
        };
        self.targets.push(Target::new(
            "software chain p99, spin mode (median over runs)",
            spin_value,
            50.0,
            "µs",
            spin_note,
        ));
    }

    /// The text report, section by section.
    pub fn text(&self) -> String {
        let mut o = String::new();
        self.text_header(&mut o);
        self.text_hop(&mut o);
        self.text_chain(&mut o);
        self.text_cpu(&mut o);
        self.text_table1(&mut o);
        self.text_targets(&mut o);
        o
    }

    /// The machine, the command, the load and a warning when the machine was busy.
    fn text_header(&self, o: &mut String) {
        let _ = writeln!(o, "exo-bench on {}", self.machine);
        let _ = writeln!(o, "command: {}", self.command);
        let _ = writeln!(
            o,
            "load average (1 min) at start {:.2}, at end {:.2}",
            self.load1_start, self.load1_end
        );
        let busy: Vec<String> = self
            .hop_machine_idle_percent
            .iter()
            .map(|v| ("hop", *v))
            .chain(self.chain_order.iter().filter_map(|n| {
                self.chain
                    .get(n)
                    .filter(|c| c.runs > 0)
                    .map(|c| (n.as_str(), c.machine_idle_percent))
            }))
            .filter(|(_, idle)| *idle < BUSY_IDLE_PERCENT)
            .map(|(part, idle)| format!("{part} {idle:.0} % idle"))
            .collect();
        if !busy.is_empty() {
            let _ = writeln!(
                o,
                "WARNING: the machine was not idle ({}): other processes competed for the CPUs, so the tails are theirs as much as the pipeline's",
                busy.join(", ")
            );
        }
    }

    /// One hop: per pattern and transport, the latency and the ratios.
    fn text_hop(&self, o: &mut String) {
        if self.hop.is_empty() {
            return;
        }
        let _ = writeln!(
            o,
            "\n== One hop: a 200-byte exo Frame, one-way, CLOCK_MONOTONIC; median over {} runs (per-run p99 range); machine {} idle ==",
            self.hop_runs,
            self.hop_machine_idle_percent
                .map_or("?".to_string(), |v| format!("{v:.0} %"))
        );
        let _ = writeln!(
            o,
            "{:<8} {:<10} {:>9} {:>9} {:>9} {:>20} {:>8} {:>6}",
            "pattern", "transport", "p50 µs", "p99 µs", "max µs", "p99 range µs", "samples", "lost"
        );
        for (pattern, p) in &self.hop {
            for (name, r) in &p.transports {
                let [a, b, c] = r.latency.cells();
                let range = if r.latency.runs > 0 {
                    format!(
                        "{}–{}",
                        fmt_us(r.latency.p99.min),
                        fmt_us(r.latency.p99.max)
                    )
                } else {
                    "-".into()
                };
                let _ = writeln!(
                    o,
                    "{pattern:<8} {name:<10} {a:>9} {b:>9} {c:>9} {range:>20} {:>8} {:>6}",
                    r.latency.samples, r.lost
                );
            }
        }
        for (pattern, p) in &self.hop {
            let _ = writeln!(o, "  {pattern}: {}", p.describe);
        }
        let mut described: Vec<&str> = Vec::new();
        for p in self.hop.values() {
            for (name, r) in &p.transports {
                if !described.contains(name) {
                    described.push(name);
                    let _ = writeln!(o, "  {name}: {}", r.what);
                }
            }
        }
        for (pattern, p) in &self.hop {
            let get = |m: &str| p.transports.get(m).map(|r| r.latency);
            if let (Some(i), Some(u), Some(c)) = (get("iceoryx2"), get("uds"), get("channel")) {
                let _ = writeln!(
                    o,
                    "  ratio {pattern}: iceoryx2/uds p50 {} p99 {}; iceoryx2/channel p50 {} p99 {}",
                    ratio(i.p50.median, u.p50.median),
                    ratio(i.p99.median, u.p99.median),
                    ratio(i.p50.median, c.p50.median),
                    ratio(i.p99.median, c.p99.median),
                );
            }
        }
    }

    /// The software chain: the configurations, then per hop p50 / p99 / max per configuration.
    fn text_chain(&self, o: &mut String) {
        if self.chain.is_empty() {
            return;
        }
        let _ = writeln!(
            o,
            "\n== Software chain at full rate (2 × 1000 Hz IMU + 2 × 200 Hz insoles), model: {}; p50 / p99 / max µs, median over {} runs ==",
            self.model, self.chain_runs
        );
        for name in &self.chain_order {
            let c = &self.chain[name];
            let applied: Vec<String> = c
                .applied
                .iter()
                .map(|(s, sched, cpus)| format!("{s} {sched} cpus {cpus}"))
                .collect();
            let _ = writeln!(
                o,
                "  {name} (machine {:.0} % idle, {:.1} % steal, load {:.2}): tuning {}{}; read back: {}",
                c.machine_idle_percent,
                c.steal_percent,
                c.load1,
                c.tuning,
                if c.bench_cpus.is_empty() {
                    String::new()
                } else {
                    format!(", benchmark on CPUs {}", c.bench_cpus)
                },
                applied.join(", ")
            );
            for w in &c.warnings {
                let _ = writeln!(o, "    warning: {w}");
            }
        }
        let _ = write!(o, "{:<22}", "hop");
        for name in &self.chain_order {
            let _ = write!(o, " {:>24}", name);
        }
        let _ = writeln!(o);
        let hop_names: Vec<&str> = chain::HOPS.to_vec();
        let probe_names: Vec<&'static str> = self
            .chain
            .values()
            .flat_map(|c| c.probe_hops.keys().copied())
            .fold(Vec::new(), |mut v, k| {
                if !v.contains(&k) {
                    v.push(k);
                }
                v
            });
        for (title, names, probe) in [
            ("", hop_names, false),
            (
                "the source side, and the hops as latency-probe reports them (simulated radio, emulated board):",
                probe_names,
                true,
            ),
        ] {
            if !title.is_empty() {
                let _ = writeln!(o, "  {title}");
            }
            for h in names {
                let _ = write!(o, "{h:<22}");
                for name in &self.chain_order {
                    let c = &self.chain[name];
                    let r = if probe {
                        c.probe_hops.get(h)
                    } else {
                        c.hops.get(h)
                    };
                    let cell = r.map_or("-".to_string(), |r| {
                        let [a, b, m] = r.cells();
                        format!("{a} / {b} / {m}")
                    });
                    let _ = write!(o, " {cell:>24}");
                }
                let _ = writeln!(o);
            }
        }
        for h in chain::HOPS {
            let _ = writeln!(o, "  {h}: {}", chain::hop_meaning(h));
        }
        let _ = write!(o, "{:<22}", "counts");
        for name in &self.chain_order {
            let c = &self.chain[name];
            let _ = write!(
                o,
                " {:>24}",
                format!("{} fr {} pr {} cmd", c.frames, c.predictions, c.commands)
            );
        }
        let _ = writeln!(o);
    }

    /// The CPU time of each process per configuration.
    fn text_cpu(&self, o: &mut String) {
        if self.chain.is_empty() {
            return;
        }
        let _ = writeln!(
            o,
            "\n== CPU time at full rate, % of one core (utime+stime from /proc/<pid>/stat), median over runs =="
        );
        let mut procs: Vec<String> = Vec::new();
        for c in self.chain.values() {
            for k in c.cpu_percent.keys() {
                if !procs.contains(k) {
                    procs.push(k.clone());
                }
            }
        }
        procs.sort_by_key(|p| {
            chain::SERVICES
                .iter()
                .position(|s| s == p)
                .unwrap_or(usize::MAX)
        });
        let _ = write!(o, "{:<32}", "process");
        for name in &self.chain_order {
            let _ = write!(o, " {name:>12}");
        }
        let _ = writeln!(o);
        for p in procs.iter().chain(["services total".to_string()].iter()) {
            let _ = write!(o, "{p:<32}");
            for name in &self.chain_order {
                let c = &self.chain[name];
                let v = if p == "services total" {
                    Some(c.cpu_services_percent)
                } else {
                    c.cpu_percent.get(p).copied()
                };
                let cell = v.map_or("-".into(), |s| format!("{:.2}", s.median));
                let _ = write!(o, " {cell:>12}");
            }
            let _ = writeln!(o);
        }
    }

    /// Table 1: the computation time per prediction, and the kernels.
    fn text_table1(&self, o: &mut String) {
        if self.table1.is_empty() {
            return;
        }
        let _ = writeln!(
            o,
            "\n== Table 1 on this machine: computation time per prediction (LSTM 32 + FC 16, 12 inputs, 6 outputs) =="
        );
        let _ = writeln!(
            o,
            "{:>4} {:>14} {:>14} {:>12} {:>18} {:>18} {:>16}",
            "n",
            "per frame µs",
            "w/o check µs",
            "predict µs",
            "whole window µs",
            "paper Pi 3B ms",
            "paper / whole"
        );
        for r in &self.table1 {
            let _ = writeln!(
                o,
                "{:>4} {:>14} {:>14} {:>12} {:>18} {:>18.0} {:>16}",
                r.n,
                fmt_us(r.per_frame_us),
                fmt_us(r.per_frame_unchecked_us),
                fmt_us(r.predict_us),
                fmt_us(r.whole_window_us),
                r.paper_pi3b_ms,
                format!("{:.0}×", r.paper_pi3b_ms * 1e3 / r.whole_window_us)
            );
        }
        let _ = writeln!(
            o,
            "  per frame = push_frame + predict (what exo-predict runs per frame, with the mounting check: the model has an IMU calibration); w/o check = the same step on the same network without one, batches interleaved; whole window = reset + n push_frame + predict (a full forward pass, as in the paper)"
        );
        if let Some(k) = &self.table1_kernels {
            o.push_str(&k.render());
        }
    }

    /// The targets (PASS / MISS) and what could not be removed.
    fn text_targets(&self, o: &mut String) {
        if !self.targets.is_empty() {
            let _ = writeln!(o, "\n== Targets ==");
            for t in &self.targets {
                let v = t.value.map_or("-".into(), |v| format!("{v:.2}"));
                let _ = writeln!(
                    o,
                    "  {:<12} {}: {v} {} (target < {} {}){}",
                    t.verdict(),
                    t.name,
                    t.unit,
                    t.limit,
                    t.unit,
                    if t.note.is_empty() {
                        String::new()
                    } else {
                        format!("\n               {}", t.note)
                    }
                );
            }
        }
        if !self.leftovers.is_empty() {
            let _ = writeln!(o, "\nleft behind (could not remove): {:?}", self.leftovers);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::chain::CpuUse;
    use exo_observe::stats::Summary;

    #[test]
    fn the_spin_config_gets_its_own_targets_and_the_stage_overhead_is_beyond_compute() {
        let s = |p50: u64, p99: u64| Summary {
            count: 100,
            p50_ns: p50,
            p99_ns: p99,
            max_ns: p99,
            mean_ns: 0.0,
        };
        let run = |f2p: u64, compute: u64, raw2p: u64| {
            let mut run = ChainRun::default();
            run.hops.insert("frame→prediction", s(f2p, f2p * 2));
            run.hops.insert("compute", s(compute, compute));
            run.hops.insert("raw→prediction", s(raw2p, raw2p * 2));
            run.hops.insert("prediction→actuator", s(5_000, 10_000));
            run.hops.insert("actuator send", s(5_000, 10_000));
            run
        };
        let mut r = Report {
            chain_order: vec!["baseline".into(), SPIN_CONFIG.into()],
            ..Report::default()
        };
        for (name, rn) in [
            ("baseline", run(50_000, 10_000, 100_000)),
            (SPIN_CONFIG, run(12_000, 8_000, 15_000)),
        ] {
            r.chain.insert(
                name.into(),
                ChainResult::from_runs(String::new(), String::new(), &[rn]),
            );
        }
        r.compute_targets();
        let t = |name: &str| r.targets.iter().find(|t| t.name == name).unwrap();
        let event = t("predict stage beyond its compute, p50, event mode");
        assert_eq!((event.value, event.pass), (Some(40.0), Some(false)));
        let spin = t("predict stage beyond its compute, p50, spin mode");
        assert_eq!((spin.value, spin.pass), (Some(4.0), Some(true)));
        // 2 × 15 + 10 + 10 µs
        let chain = t("software chain p99, spin mode (median over runs)");
        assert_eq!((chain.value, chain.pass), (Some(50.0), Some(false)));
        assert!(
            chain.note.contains("only the predictor spins"),
            "{}",
            chain.note
        );
        // Without the spin config: not measured, and said why.
        r.chain.remove(SPIN_CONFIG);
        r.compute_targets();
        let t = |name: &str| r.targets.iter().find(|t| t.name == name).unwrap();
        assert_eq!(
            t("software chain p99, spin mode (median over runs)").pass,
            None
        );
    }

    #[test]
    fn targets_use_the_first_config_and_fall_back_to_frames() {
        let mut r = Report::default();
        r.table1.push(Row {
            n: 20,
            per_frame_us: 5.0,
            per_frame_unchecked_us: 4.9,
            predict_us: 4.0,
            whole_window_us: 9.0,
            paper_pi3b_ms: 24.0,
        });
        let s = |p99: u64| Summary {
            count: 100,
            p50_ns: p99 / 2,
            p99_ns: p99,
            max_ns: p99 * 2,
            mean_ns: 0.0,
        };
        let mut run = ChainRun::default();
        run.hops.insert("raw→prediction", s(150_000));
        run.cpu = vec![
            CpuUse {
                name: "predict".into(),
                percent: 3.0,
            },
            CpuUse {
                name: "bench publisher (acquire role)".into(),
                percent: 9.0,
            },
        ];
        run.cpu_services_percent = 3.0;
        r.chain_order = vec!["baseline".into(), "rt".into()];
        r.chain.insert(
            "baseline".into(),
            ChainResult::from_runs("default".into(), String::new(), &[run.clone(), run.clone()]),
        );
        let mut slow = run;
        slow.hops.insert("chain", s(900_000));
        slow.hops.insert("prediction→actuator", s(20_000));
        slow.hops.insert("actuator send", s(60_000));
        r.chain.insert(
            "rt".into(),
            ChainResult::from_runs("SCHED_FIFO 50".into(), String::new(), &[slow]),
        );
        r.compute_targets();
        assert_eq!(r.targets[0].pass, Some(true));
        // Baseline has no commands: the per-frame chain is used, and passes.
        assert_eq!(r.targets[1].value, Some(150.0));
        assert_eq!(r.targets[1].pass, Some(true));
        assert!(r.targets[1].note.contains("no assist command"));
        assert_eq!(r.targets[2].value, Some(3.0));
        // With commands: the sum of the per-hop p99s, and the direct value in the note.
        r.chain_order.swap(0, 1);
        r.compute_targets();
        assert_eq!(r.targets[1].value, Some(150.0 + 20.0 + 60.0));
        assert_eq!(r.targets[1].pass, Some(false));
        assert!(
            r.targets[1].note.contains("p99 900.0 µs over 100 commands"),
            "{}",
            r.targets[1].note
        );
        r.chain_order.swap(0, 1);
        r.compute_targets();
        assert_eq!(r.targets[2].verdict(), "PASS");
        let text = r.text();
        assert!(text.contains("PASS"), "{text}");
        assert!(text.contains("services total"), "{text}");
        let json = serde_json::to_value(&r).unwrap();
        assert_eq!(json["chain"]["baseline"]["runs"], 2);
    }

    #[test]
    fn hop_ratios() {
        let mut c = HopCollect::default();
        c.add(Mech::Iceoryx2, vec![30_000; 10], 0);
        c.add(Mech::Uds, vec![10_000; 10], 1);
        c.add(Mech::Channel, vec![5_000; 10], 0);
        let mut r = Report::default();
        r.hop.insert("rate", c.finish("test".into()));
        r.compute_ratios();
        assert_eq!(r.hop_ratios["rate p50 iceoryx2/uds"], 3.0);
        assert_eq!(r.hop_ratios["rate p99 iceoryx2/channel"], 6.0);
        assert_eq!(r.hop["rate"].transports["uds"].lost, 1);
        assert!(r.text().contains("ratio rate: iceoryx2/uds p50 3.00×"));
    }
}
