//! The paper's Table 1 on this machine: computation time of one prediction against the number
//! of input frames n, next to the Raspberry Pi 3B column of the paper.
//!
//! The network is the paper's (2 IMUs = 12 inputs, LSTM 32, FC 16, 6 outputs) with random
//! weights (`exo_predict::model::testing::random_model`): the cost depends on the shape only.
//! [`exo_predict::lstm::Predictor`] splits the work (see its docs), so three costs are timed:
//!
//! * `per frame`: one [`exo_predict::step::PredictionStep::step`], the very step `exo-predict`
//!   runs for every frame (`push_frame` + `predict`: the input projection of the new frame, n
//!   recurrent steps, the FC layers; then the scatter into force slots, the gait update and
//!   the mounting check: the model carries an IMU calibration, as the bundled one does);
//! * `predict`: the n recurrent steps + FC alone;
//! * `whole window`: `reset` + n × `push_frame` + `predict`, the full forward pass over an
//!   n-frame window from scratch, which is what the paper's PyTorch model computed each time.
//!
//! Each cost is timed in batches (one CLOCK_MONOTONIC pair per batch, so the clock's own cost
//! is amortised) and the median of the batches is reported, per call.
//!
//! [`run_kernels`] then times every kernel of this CPU ([`Kernel::available`]: the scalar
//! reference, SSE2, AVX2 + FMA / NEON) on both schedules ([`Schedule`]) in the same run, the
//! batches of all of them interleaved so that a change of machine load hits all alike, and
//! reports the ratios against the scalar kernel, the FLOPs per prediction and the Raspberry
//! Pi 3B's expected time from a cost model of the NEON kernel ([`pi3b_expected_us`]).

use std::hint::black_box;

use exo_predict::gait::GaitConfig;
use exo_predict::kernels::Kernel;
use exo_predict::lstm::{Predictor, Schedule};
use exo_predict::model::testing::random_model;
use exo_predict::step::PredictionStep;
use exo_shared::clock;
use serde::Serialize;

use crate::error::BenchError;
use crate::stats::median;

/// The n of the paper's Table 1.
pub const NS: [usize; 5] = [1, 10, 20, 30, 40];
/// The paper's computation time t_dc on the Raspberry Pi 3B, ms, for [`NS`].
pub const PAPER_PI3B_MS: [f64; 5] = [10.0, 18.0, 24.0, 35.0, 42.0];

/// One row.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Row {
    pub n: usize,
    /// Median per call, µs.
    pub per_frame_us: f64,
    /// The same step on the same network without an IMU calibration, so without the mounting
    /// check (batches interleaved with `per_frame_us`'s), µs.
    pub per_frame_unchecked_us: f64,
    pub predict_us: f64,
    pub whole_window_us: f64,
    /// The paper's value, ms.
    pub paper_pi3b_ms: f64,
}

/// How much to time.
#[derive(Debug, Clone, Copy)]
pub struct Plan {
    /// Batches per cost (the median is taken over them).
    pub batches: usize,
    /// Calls per batch.
    pub calls: usize,
}

fn time_batches(plan: &Plan, mut f: impl FnMut()) -> f64 {
    // Warm the caches and the branch predictors first.
    for _ in 0..plan.calls {
        f();
    }
    let per_call: Vec<f64> = (0..plan.batches)
        .map(|_| {
            let t0 = clock::now_ns();
            for _ in 0..plan.calls {
                f();
            }
            (clock::now_ns() - t0) as f64 / plan.calls as f64 / 1e3
        })
        .collect();
    median(&per_call)
}

/// Times two costs in alternating batches (a change of machine load hits both alike): the
/// medians per call, µs.
fn time_pair(plan: &Plan, mut f: impl FnMut(), mut g: impl FnMut()) -> (f64, f64) {
    for _ in 0..plan.calls {
        f();
        g();
    }
    let batch = |h: &mut dyn FnMut()| {
        let t0 = clock::now_ns();
        for _ in 0..plan.calls {
            h();
        }
        (clock::now_ns() - t0) as f64 / plan.calls as f64 / 1e3
    };
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for _ in 0..plan.batches {
        a.push(batch(&mut f));
        b.push(batch(&mut g));
    }
    (median(&a), median(&b))
}

/// Times one n.
pub fn measure(n: usize, plan: &Plan) -> Result<Row, BenchError> {
    // calibrated like the bundled model, so the per-frame step includes the mounting check;
    // `raw`, the same network without it, is the same run's baseline of that check
    let raw = random_model(n, 20, 2, 32, &[16], 11 + n as u64);
    let model = raw
        .with_calibration(vec![exo_predict::align::IDENTITY; 2], None, "bench")
        .map_err(|e| BenchError::Failed {
            what: format!("Table 1, n = {n}"),
            detail: e.to_string(),
        })?;
    let mut p = Predictor::new(&model);
    let frames: Vec<Vec<f32>> = (0..64)
        .map(|k| {
            (0..model.n_inputs())
                .map(|i| ((k * 13 + i) as f32 * 0.37).sin() * 5.0)
                .collect()
        })
        .collect();
    let mut out = vec![0f32; model.n_outputs()];
    let err = |e: exo_predict::lstm::PredictError| BenchError::Failed {
        what: format!("Table 1, n = {n}"),
        detail: e.to_string(),
    };
    for f in frames.iter().take(n) {
        p.push_frame(f).map_err(err)?;
    }
    // Check once that the calls succeed; the timed loops then ignore the (same) results.
    p.predict(&mut out).map_err(err)?;
    let mut step = PredictionStep::new(model.clone(), &GaitConfig::default()).map_err(|e| {
        BenchError::Failed {
            what: format!("Table 1, n = {n}"),
            detail: e.to_string(),
        }
    })?;
    let mut unchecked =
        PredictionStep::new(raw, &GaitConfig::default()).map_err(|e| BenchError::Failed {
            what: format!("Table 1, n = {n}"),
            detail: e.to_string(),
        })?;
    for f in frames.iter().take(n) {
        step.step(f).map_err(err)?;
        unchecked.step(f).map_err(err)?;
    }
    let (mut k, mut j) = (0usize, 0usize);
    let (per_frame_us, per_frame_unchecked_us) = time_pair(
        plan,
        || {
            k = (k + 1) % frames.len();
            let _ = black_box(step.step(black_box(&frames[k])));
        },
        || {
            j = (j + 1) % frames.len();
            let _ = black_box(unchecked.step(black_box(&frames[j])));
        },
    );
    let predict_us = time_batches(plan, || {
        let _ = p.predict(black_box(&mut out));
        black_box(&out);
    });
    let whole_window_us = time_batches(plan, || {
        p.reset();
        for f in frames.iter().take(n) {
            let _ = p.push_frame(black_box(f));
        }
        let _ = p.predict(black_box(&mut out));
        black_box(&out);
    });
    let i = NS.iter().position(|&m| m == n);
    Ok(Row {
        n,
        per_frame_us,
        per_frame_unchecked_us,
        predict_us,
        whole_window_us,
        paper_pi3b_ms: i.map_or(f64::NAN, |i| PAPER_PI3B_MS[i]),
    })
}

/// Times every n of the table.
pub fn run(plan: &Plan) -> Result<Vec<Row>, BenchError> {
    NS.iter().map(|&n| measure(n, plan)).collect()
}

/// The paper's network: 12 inputs, LSTM 32, FC 16, 6 outputs.
const INPUTS: usize = 12;
const HIDDEN: usize = 32;
const FC: [(usize, usize); 2] = [(32, 16), (16, 6)];

/// One kernel and schedule at one n.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct KernelRow {
    pub n: usize,
    pub kernel: Kernel,
    pub schedule: Schedule,
    /// Medians per call, µs (as in [`Row`]).
    pub per_frame_us: f64,
    pub predict_us: f64,
    pub whole_window_us: f64,
    /// Scalar-sequential per frame / this per frame (same run).
    pub speedup_vs_scalar: f64,
}

/// The kernels' table: every kernel × schedule × n, with the cost figures.
#[derive(Debug, Clone, Default, Serialize)]
pub struct KernelTable {
    pub rows: Vec<KernelRow>,
    /// FLOPs of one prediction per frame (multiply-add = 2), per n: input projection +
    /// (n − 1) recurrent products + FC; the cell non-linearities are counted apart.
    pub flops: Vec<(usize, u64)>,
    /// exp evaluations per prediction (5 per hidden unit per step), per n.
    pub exps: Vec<(usize, u64)>,
    /// The Pi 3B's expected µs per frame from the cost model, per n (sequential schedule).
    pub pi3b_expected_us: Vec<(usize, f64)>,
    /// What `Predictor::new` picks here.
    pub default_kernel: Option<Kernel>,
    pub default_schedule: Option<Schedule>,
    /// PyTorch's time for the same network in the same run (`--pytorch`).
    pub pytorch: Option<PytorchBaseline>,
}

/// What `tools/bench/pytorch_baseline.py` measured: PyTorch's nn.LSTM + nn.Linear at batch 1
/// on the bundled model, and its outputs against the kernels' PyTorch fixture.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct PytorchBaseline {
    pub torch: String,
    pub n: usize,
    pub median_us_1_thread: f64,
    pub median_us_all_threads: f64,
    pub threads: usize,
    /// Largest |PyTorch − fixture| over the fixture's windows, N (`None`: another model).
    pub max_abs_diff_from_fixture_n: Option<f64>,
}

/// PyTorch must stay this many times slower than the fastest kernel at n = 20.
pub const TARGET_PYTORCH_RATIO: f64 = 50.0;

/// The baseline script, in the source tree this binary was built from.
pub const PYTORCH_SCRIPT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/pytorch_baseline.py");

/// Runs `python3 tools/bench/pytorch_baseline.py --json --n 20` (needs torch and numpy).
pub fn pytorch_baseline() -> Result<PytorchBaseline, BenchError> {
    let what = format!("--pytorch: python3 {PYTORCH_SCRIPT}");
    let out = std::process::Command::new("python3")
        .args([PYTORCH_SCRIPT, "--json", "--n", "20"])
        .output()
        .map_err(BenchError::io(what.clone()))?;
    if !out.status.success() {
        return Err(BenchError::Failed {
            what,
            detail: format!(
                "{} (it needs Python 3 with torch and numpy: pip install torch numpy): {}",
                out.status,
                String::from_utf8_lossy(&out.stderr).trim()
            ),
        });
    }
    let text = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(text.trim()).map_err(|e| BenchError::Failed {
        what,
        detail: format!("its output {:?} is not the expected JSON: {e}", text.trim()),
    })
}

/// FLOPs of one per-frame prediction (push_frame + predict) of the paper's network at n.
pub fn flops_per_prediction(n: usize) -> u64 {
    let g = 4 * HIDDEN;
    let proj = 2 * INPUTS * g;
    let rec = 2 * (n.max(1) - 1) * HIDDEN * g;
    let fc: usize = FC.iter().map(|(i, o)| 2 * i * o).sum();
    (proj + rec + fc) as u64
}

/// Clock of the Pi 3B's Cortex-A53, Hz.
pub const PI3B_HZ: f64 = 1.2e9;

/// The Pi 3B's expected µs per frame for the NEON kernel (sequential schedule), counted from
/// the kernel's instruction stream, one core:
/// * one 128-bit `FMLA` issued per cycle (4 multiply-adds = 8 FLOP/cycle, 9.6 GFLOP/s at
///   1.2 GHz), and a 128-bit vector load does not dual-issue with it and costs 2 cycles (the
///   Cortex-A53 issue rules in ncnn's developer guide, "arm-a53-a55-dual-issue");
/// * the product kernel loads one weight vector per `FMLA` (one row at a time) plus the
///   accumulators once per 4-lane column group;
/// * each 4-lane group of cells costs 5 non-linearities × 26 instructions (exp 23, the rest
///   3, see `kernels/simd.rs`) + 5 for `c` and `h` + 7 loads/stores, 1 cycle each (optimistic
///   for the 5 divisions, which the A53 does not pipeline).
///
/// A model, not a measurement: run `exo-bench --only table1` on the board.
pub fn pi3b_expected_us(n: usize) -> f64 {
    let lanes = 4usize;
    let g = 4 * HIDDEN;
    let cols = g.div_ceil(lanes);
    let steps = n.max(1) - 1;
    // recurrent products: FMLA and their weight loads, accumulators loaded and stored
    let rec_fmla = steps * HIDDEN * cols;
    let rec_loads = rec_fmla + steps * cols * 2;
    // input projection and FC layers (same kernel, one row)
    let mut fmla = rec_fmla + INPUTS * cols;
    let mut loads = rec_loads + INPUTS * cols + 2 * cols;
    for (i, o) in FC {
        let c = o.div_ceil(lanes);
        fmla += i * c;
        loads += i * c + 2 * c;
    }
    let cell_groups = n * HIDDEN.div_ceil(lanes);
    let cell_instr = cell_groups * (5 * 26 + 5 + 7);
    let cycles = fmla + 2 * loads + cell_instr;
    cycles as f64 / PI3B_HZ * 1e6
}

/// Times every available kernel on both schedules for every n of the table.
pub fn run_kernels(plan: &Plan) -> Result<KernelTable, BenchError> {
    let mut t = KernelTable::default();
    for &n in &NS {
        t.rows.extend(measure_kernels(n, plan)?);
        t.flops.push((n, flops_per_prediction(n)));
        t.exps.push((n, (5 * n * HIDDEN) as u64));
        t.pi3b_expected_us.push((n, pi3b_expected_us(n)));
    }
    let model = random_model(NS[0], 20, 2, HIDDEN, &[16], 11);
    let p = Predictor::new(&model);
    t.default_kernel = Some(p.kernel());
    t.default_schedule = Some(p.schedule());
    Ok(t)
}

/// All kernels × schedules at one n, batches interleaved.
pub fn measure_kernels(n: usize, plan: &Plan) -> Result<Vec<KernelRow>, BenchError> {
    let model = random_model(n, 20, 2, HIDDEN, &[16], 11 + n as u64);
    let frames: Vec<Vec<f32>> = (0..64)
        .map(|k| {
            (0..model.n_inputs())
                .map(|i| ((k * 13 + i) as f32 * 0.37).sin() * 5.0)
                .collect()
        })
        .collect();
    let err = |what: String| {
        move |e: String| BenchError::Failed {
            what: what.clone(),
            detail: e,
        }
    };
    let mut configs = Vec::new();
    for k in Kernel::available() {
        for s in Schedule::ALL {
            let what = format!("Table 1, n = {n}, kernel {k}, {s}");
            let mut p = Predictor::with_kernel(&model, k, s)
                .map_err(|e| err(what.clone())(e.to_string()))?;
            for f in frames.iter().take(n) {
                p.push_frame(f)
                    .map_err(|e| err(what.clone())(e.to_string()))?;
            }
            let mut out = vec![0f32; model.n_outputs()];
            p.predict(&mut out)
                .map_err(|e| err(what.clone())(e.to_string()))?;
            configs.push((k, s, p, out, 0usize));
        }
    }
    // [config][cost][batch]
    let mut times = vec![[Vec::new(), Vec::new(), Vec::new()]; configs.len()];
    for batch in 0..=plan.batches {
        for (ci, (_, _, p, out, k)) in configs.iter_mut().enumerate() {
            let t0 = clock::now_ns();
            for _ in 0..plan.calls {
                *k = (*k + 1) % frames.len();
                let _ = p.push_frame(black_box(&frames[*k]));
                let _ = p.predict(black_box(&mut out[..]));
                black_box(&out);
            }
            let t1 = clock::now_ns();
            for _ in 0..plan.calls {
                let _ = p.predict(black_box(&mut out[..]));
                black_box(&out);
            }
            let t2 = clock::now_ns();
            for _ in 0..plan.calls {
                p.reset();
                for f in frames.iter().take(n) {
                    let _ = p.push_frame(black_box(f));
                }
                let _ = p.predict(black_box(&mut out[..]));
                black_box(&out);
            }
            let t3 = clock::now_ns();
            // the first round warms the caches and branch predictors and is not kept
            if batch > 0 {
                let per = |a: u64, b: u64| (b - a) as f64 / plan.calls as f64 / 1e3;
                times[ci][0].push(per(t0, t1));
                times[ci][1].push(per(t1, t2));
                times[ci][2].push(per(t2, t3));
            }
        }
    }
    let mut rows: Vec<KernelRow> = configs
        .iter()
        .zip(&times)
        .map(|((k, s, ..), t)| KernelRow {
            n,
            kernel: *k,
            schedule: *s,
            per_frame_us: median(&t[0]),
            predict_us: median(&t[1]),
            whole_window_us: median(&t[2]),
            speedup_vs_scalar: f64::NAN,
        })
        .collect();
    let base = rows
        .iter()
        .find(|r| r.kernel == Kernel::Scalar && r.schedule == Schedule::Sequential)
        .map(|r| r.per_frame_us);
    for r in &mut rows {
        r.speedup_vs_scalar = base.map_or(f64::NAN, |b| b / r.per_frame_us);
    }
    Ok(rows)
}

/// Targets of issue 15 for n = 20: at most this per frame on the VM class, at least this
/// speed-up over the scalar kernel of the same run.
pub const TARGET_US: f64 = 5.0;
pub const TARGET_SPEEDUP: f64 = 4.0;

impl KernelTable {
    /// The fastest row per frame at n, of any kernel and schedule.
    pub fn best(&self, n: usize) -> Option<&KernelRow> {
        self.rows
            .iter()
            .filter(|r| r.n == n)
            .min_by(|a, b| a.per_frame_us.total_cmp(&b.per_frame_us))
    }

    /// The table as printed by `exo-bench`.
    pub fn render(&self) -> String {
        use std::fmt::Write;
        let mut o = String::new();
        let _ = writeln!(
            o,
            "\n== Table 1 by kernel: µs per prediction, medians of interleaved batches (same run) =="
        );
        let _ = writeln!(
            o,
            "{:>4} {:>7} {:>11} {:>13} {:>11} {:>14} {:>10}",
            "n", "kernel", "schedule", "per frame µs", "predict µs", "whole window µs", "vs scalar"
        );
        for r in &self.rows {
            let _ = writeln!(
                o,
                "{:>4} {:>7} {:>11} {:>13.2} {:>11.2} {:>14.2} {:>9.2}×",
                r.n,
                r.kernel.name(),
                r.schedule.name(),
                r.per_frame_us,
                r.predict_us,
                r.whole_window_us,
                r.speedup_vs_scalar
            );
        }
        let _ = writeln!(
            o,
            "  vs scalar = scalar-sequential per frame / this per frame. FLOPs per prediction (multiply-add = 2) and the Pi 3B's expected µs per frame (NEON cost model, see table1.rs):"
        );
        for ((n, f), ((_, e), (_, pi))) in self
            .flops
            .iter()
            .zip(self.exps.iter().zip(&self.pi3b_expected_us))
        {
            let _ = writeln!(
                o,
                "  n = {n:>2}: {f:>7} FLOP + {e:>5} exp; Pi 3B expected {pi:>6.1} µs (model, not measured; the paper's Pi: {} ms)",
                NS.iter()
                    .position(|&m| m == *n)
                    .map_or("-".into(), |i| format!("{:.0}", PAPER_PI3B_MS[i]))
            );
        }
        if let (Some(k), Some(s)) = (self.default_kernel, self.default_schedule) {
            let _ = writeln!(
                o,
                "  default here (Predictor::new): kernel {k}, schedule {s}"
            );
        }
        if let Some(b) = self.best(20) {
            let verdict = |ok: bool| if ok { "PASS" } else { "MISS" };
            let _ = writeln!(
                o,
                "  {} n = 20 per frame ≤ {TARGET_US} µs: {:.2} µs ({} {})",
                verdict(b.per_frame_us <= TARGET_US),
                b.per_frame_us,
                b.kernel,
                b.schedule
            );
            let _ = writeln!(
                o,
                "  {} n = 20 ≥ {TARGET_SPEEDUP}× the scalar kernel: {:.2}×",
                verdict(b.speedup_vs_scalar >= TARGET_SPEEDUP),
                b.speedup_vs_scalar
            );
            if let Some(p) = &self.pytorch {
                let ratio = p.median_us_1_thread / b.per_frame_us;
                let _ = writeln!(
                    o,
                    "  {} PyTorch {} (batch 1, n = {}, same run) ≥ {TARGET_PYTORCH_RATIO}× slower: {:.1} µs on 1 thread ({:.1} µs on {}) = {ratio:.0}× the {} kernel",
                    verdict(ratio >= TARGET_PYTORCH_RATIO),
                    p.torch,
                    p.n,
                    p.median_us_1_thread,
                    p.median_us_all_threads,
                    p.threads,
                    b.kernel
                );
                if let Some(d) = p.max_abs_diff_from_fixture_n {
                    let _ = writeln!(
                        o,
                        "  PyTorch's outputs against the kernels' fixture (pytorch_reference.json): largest difference {d:.1e} N"
                    );
                }
            }
        }
        o
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_are_positive_and_labelled() {
        let plan = Plan {
            batches: 3,
            calls: 5,
        };
        let r = measure(10, &plan).unwrap();
        assert_eq!(r.n, 10);
        assert_eq!(r.paper_pi3b_ms, 18.0);
        assert!(r.per_frame_us > 0.0 && r.predict_us > 0.0 && r.whole_window_us > 0.0);
        assert_eq!(NS.len(), PAPER_PI3B_MS.len());
    }

    #[test]
    fn kernel_rows_cover_every_kernel_and_schedule() {
        let plan = Plan {
            batches: 2,
            calls: 3,
        };
        let rows = measure_kernels(10, &plan).unwrap();
        assert_eq!(rows.len(), Kernel::available().len() * Schedule::ALL.len());
        let base = rows
            .iter()
            .find(|r| r.kernel == Kernel::Scalar && r.schedule == Schedule::Sequential)
            .unwrap();
        assert!((base.speedup_vs_scalar - 1.0).abs() < 1e-12);
        assert!(
            rows.iter()
                .all(|r| r.per_frame_us > 0.0 && r.speedup_vs_scalar > 0.0)
        );
    }

    #[test]
    fn flop_count_and_cost_model_follow_the_shape() {
        // n = 20: 2·12·128 + 19·2·32·128 + 2·(32·16 + 16·6)
        assert_eq!(flops_per_prediction(20), 3072 + 155_648 + 1216);
        assert_eq!(flops_per_prediction(1), 3072 + 1216);
        let (a, b) = (pi3b_expected_us(10), pi3b_expected_us(20));
        assert!(b > a && a > 0.0);
        let t = KernelTable {
            flops: vec![(20, flops_per_prediction(20))],
            exps: vec![(20, 3200)],
            pi3b_expected_us: vec![(20, b)],
            ..Default::default()
        };
        assert!(t.render().contains("n = 20"));
    }

    #[test]
    fn the_pytorch_line_gives_the_ratio_to_the_fastest_kernel() {
        let row = |kernel, us| KernelRow {
            n: 20,
            kernel,
            schedule: Schedule::DEFAULT,
            per_frame_us: us,
            predict_us: us,
            whole_window_us: us,
            speedup_vs_scalar: 1.0,
        };
        let mut t = KernelTable {
            rows: vec![row(Kernel::Scalar, 8.0)],
            pytorch: Some(PytorchBaseline {
                torch: "2.9".into(),
                n: 20,
                median_us_1_thread: 300.0,
                median_us_all_threads: 350.0,
                threads: 2,
                max_abs_diff_from_fixture_n: Some(2e-5),
            }),
            ..Default::default()
        };
        let text = t.render();
        assert!(
            text.contains("MISS PyTorch 2.9") && text.contains("= 38×"),
            "{text}"
        );
        assert!(text.contains("2.0e-5 N"), "{text}");
        t.rows[0].per_frame_us = 3.0;
        assert!(t.render().contains("PASS PyTorch 2.9"), "{}", t.render());
    }
}
