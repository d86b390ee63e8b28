//! `exo-sim`: writes a synthetic dataset of simulated subjects walking the paper's protocol, and
//! plots one trial as an SVG figure.
//!
//! ```text
//! exo-sim --out DIR [--subjects 9] [--trials 10] [--seed 1] [--duration-s 30] [--switch]
//! exo-sim --plot-trial DIR/s01/t01.csv --out docs/figures/sim-trial.svg [--from-s A] [--to-s B]
//! ```
//!
//! The dataset is `<DIR>/<subject>/<trial>.csv` (100 Hz rows, see `exo_shared::dataset`) plus
//! `<DIR>/dataset.toml` with each subject's body mass, which trials are random and the simulator's
//! parameters as notes. Everything is a pure function of `--seed`: the same command writes the
//! same bytes. The walks are those the live `acquire --source sim` stream produces for the same
//! seed, with the same sensor noise, so a model trained here runs on the live pipeline.
//!
//! `--switch` adds the `assist_switch` column of the paper's second experiment: the simulated
//! wearer presses a hand switch ahead of each of their toe-offs
//! (`exo_acquire::sim::add_switch_column`; the press model and its values are in
//! `docs/dataset-format.md`). Every other column stays byte for byte what it is without it.

mod svg;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Parser;
use exo_acquire::sim::{
    CellFault, NOISE, Strap, SubjectParams, SwitchParams, TrialKind, TrialSensors,
    add_switch_column, protocol, trial_to_dataset,
};
use exo_shared::dataset::{DatasetMeta, SubjectMeta, write_meta, write_trial};

#[derive(Parser, Debug)]
#[command(
    name = "exo-sim",
    version,
    about = "Writes a synthetic dataset of simulated subjects walking the paper's protocol, or plots one trial"
)]
struct Args {
    /// Dataset directory to write; with --plot-trial, the SVG file to write.
    #[arg(long)]
    out: PathBuf,
    /// Number of subjects (s01, s02, …).
    #[arg(long, default_value_t = 9)]
    subjects: usize,
    /// Trials per subject (t01, …); the last 20 % are random walks, the rest patterned.
    #[arg(long, default_value_t = 10)]
    trials: usize,
    /// Seed of everything random.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Length of each trial, s.
    #[arg(long, default_value_t = 30.0)]
    duration_s: f64,
    /// Add the `assist_switch` column: the wearer's hand switch, pressed ahead of each toe-off
    /// (the paper's second experiment).
    #[arg(long)]
    switch: bool,
    /// Plot this trial CSV (forces above, IMU signals below) to the SVG file --out instead.
    #[arg(long, value_name = "CSV")]
    plot_trial: Option<PathBuf>,
    /// With --plot-trial: first second to show.
    #[arg(long)]
    from_s: Option<f64>,
    /// With --plot-trial: last second to show.
    #[arg(long)]
    to_s: Option<f64>,
}

fn main() -> Result<()> {
    exo_shared::logging::init();
    let args = Args::parse();
    if let Some(csv) = &args.plot_trial {
        return plot(csv, &args);
    }
    generate(&args)
}

fn plot(csv: &Path, args: &Args) -> Result<()> {
    let trial = exo_shared::dataset::read_trial(csv)
        .with_context(|| format!("reading the trial to plot, {}", csv.display()))?;
    let title = format!(
        "{} — {}",
        csv.parent()
            .and_then(|p| p.file_name())
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default(),
        trial.name
    );
    let text = svg::plot_trial(&trial, &title, args.from_s, args.to_s)
        .with_context(|| format!("plotting {}", csv.display()))?;
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    std::fs::write(&args.out, text).with_context(|| format!("writing {}", args.out.display()))?;
    tracing::info!("wrote {}", args.out.display());
    Ok(())
}

fn generate(args: &Args) -> Result<()> {
    if args.subjects == 0 || args.subjects > 99 {
        bail!("--subjects {}: expected 1..=99", args.subjects);
    }
    if args.trials == 0 || args.trials > 99 {
        bail!("--trials {}: expected 1..=99", args.trials);
    }
    if !args.duration_s.is_finite() || !(5.0..=3600.0).contains(&args.duration_s) {
        bail!(
            "--duration-s {}: expected 5..=3600 seconds",
            args.duration_s
        );
    }
    let started = Instant::now();
    let subjects: Vec<SubjectParams> = (0..args.subjects)
        .map(|i| SubjectParams::generate(args.seed, i))
        .collect();
    // one worker per core, subjects dealt round robin
    let workers = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .min(subjects.len());
    let results: Vec<Result<Vec<(String, SubjectMeta)>>> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..workers)
            .map(|w| {
                let subjects = &subjects;
                scope.spawn(move || -> Result<Vec<(String, SubjectMeta)>> {
                    let mut metas = Vec::new();
                    for subject in subjects.iter().skip(w).step_by(workers) {
                        metas.push((subject.id.clone(), write_subject(args, subject)?));
                    }
                    Ok(metas)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("a worker thread panicked")))
            })
            .collect()
    });
    let mut meta = DatasetMeta {
        description: format!(
            "Simulated subjects walking the paper's protocol (exo-sim --seed {} --subjects {} --trials {} --duration-s {}): \
             two shank IMUs (100 Hz rows of 1000 Hz sensors, acc incl. gravity m/s², gyro rad/s) and three-cell insoles (N). \
             Sensor noise: acc {} m/s², gyro {} rad/s, force {} N. Per trial (sensors_<trial> notes): IMU mounting re-drawn \
             (±20° about the shank, ±8° tilt, some strapped backwards or upside down), IMU bias drift, insole cell gains ±15 %, \
             creep, hysteresis, ADC saturation, dead or stuck cells, insole clock offset ±20 ms with 2 ms jitter. \
             Gait timing varies as it is walked (docs/results/simulator.md).{}",
            args.seed,
            args.subjects,
            args.trials,
            args.duration_s,
            NOISE.acc,
            NOISE.gyr,
            NOISE.force,
            if args.switch {
                " With an assist_switch column (--switch): the wearer presses a hand switch ahead of each toe-off \
                 (per subject: mean lead switch_lead_s, spread switch_sd_s, more at the first step of a bout; see the notes)."
            } else {
                ""
            }
        ),
        ..DatasetMeta::default()
    };
    for r in results {
        for (id, m) in r? {
            meta.subjects.insert(id, m);
        }
    }
    write_meta(&args.out, &meta).context("writing dataset.toml")?;
    tracing::info!(
        "wrote {} subjects × {} trials of {} s to {} in {:.2} s",
        args.subjects,
        args.trials,
        args.duration_s,
        args.out.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// The sensors of one trial as a note (the truth a calibration can be checked against).
fn sensor_note(t: &TrialSensors) -> String {
    let strap = |s: Strap| match s {
        Strap::Normal => "normal",
        Strap::Backwards => "backwards",
        Strap::UpsideDown => "upside-down",
    };
    let mut faults = Vec::new();
    for (f, side) in ["left", "right"].iter().enumerate() {
        for (c, cell) in ["heel", "mid", "toe"].iter().enumerate() {
            match t.faults[f][c] {
                CellFault::None => {}
                CellFault::Dead => faults.push(format!("{side}_{cell} dead")),
                CellFault::Stuck { from_s, to_s } => {
                    faults.push(format!("{side}_{cell} stuck {from_s:.1}-{to_s:.1} s"))
                }
            }
        }
    }
    let g = |f: usize| {
        t.gain[f]
            .iter()
            .map(|x| format!("{x:.3}"))
            .collect::<Vec<_>>()
            .join(" ")
    };
    let m = |s: usize| {
        let d = t.mount_deg[s];
        format!("{:.1} {:.1} {:.1}", d[0], d[1], d[2])
    };
    format!(
        "imu straps {} {}; mount roll pitch yaw deg left {} right {}; insole gains left {} right {}; \
         insole clock offset ms {:.1} {:.1}; adc limit N {:.0} {:.0}; faults {}",
        strap(t.strap[0]),
        strap(t.strap[1]),
        m(0),
        m(1),
        g(0),
        g(1),
        t.insole_offset_s[0] * 1e3,
        t.insole_offset_s[1] * 1e3,
        t.adc_limit_n[0],
        t.adc_limit_n[1],
        if faults.is_empty() {
            "none".to_string()
        } else {
            faults.join(", ")
        }
    )
}

fn write_subject(args: &Args, subject: &SubjectParams) -> Result<SubjectMeta> {
    let plans = protocol(args.seed, subject, args.trials, args.duration_s);
    let mut random_trials = Vec::new();
    for plan in &plans {
        let mut trial = trial_to_dataset(subject, plan, args.seed);
        if args.switch {
            add_switch_column(&mut trial, subject, plan, args.seed);
        }
        let path = args
            .out
            .join(&subject.id)
            .join(format!("{}.csv", plan.name));
        write_trial(&path, &trial).with_context(|| format!("writing {}", path.display()))?;
        if plan.kind == TrialKind::Random {
            random_trials.push(plan.name.clone());
        }
        tracing::debug!(
            "{}: {} bouts, {} steps",
            path.display(),
            plan.bouts.len(),
            plan.steps()
        );
    }
    let mut notes = subject.notes();
    if args.switch {
        notes.extend(SwitchParams::generate(subject).notes());
    }
    for plan in &plans {
        let legs: Vec<&str> = plan
            .bouts
            .iter()
            .map(|b| if b.start_leg == 0 { "L" } else { "R" })
            .collect();
        let steps: Vec<String> = plan.bouts.iter().map(|b| b.steps.to_string()).collect();
        notes.insert(
            format!("bouts_{}", plan.name),
            format!("steps {} start {}", steps.join(","), legs.join(",")),
        );
        notes.insert(
            format!("sensors_{}", plan.name),
            sensor_note(&TrialSensors::draw(args.seed, subject, &plan.name)),
        );
    }
    Ok(SubjectMeta {
        body_mass_kg: Some((subject.body_mass_kg * 100.0).round() / 100.0),
        random_trials,
        notes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use exo_shared::dataset::read_dataset;

    fn args(out: PathBuf) -> Args {
        Args {
            out,
            subjects: 2,
            trials: 3,
            seed: 3,
            duration_s: 8.0,
            switch: false,
            plot_trial: None,
            from_s: None,
            to_s: None,
        }
    }

    #[test]
    fn writes_a_dataset_the_reader_accepts_and_plots_it() {
        let dir = exo_testkit::temp_dir("sim");
        generate(&args(dir.join("a"))).unwrap();
        let ds = read_dataset(&dir.join("a")).unwrap();
        assert_eq!(ds.subjects.len(), 2);
        assert_eq!(ds.subjects[0].id, "s01");
        assert_eq!(ds.subjects[0].trials.len(), 3);
        assert_eq!(ds.subjects[0].trials[0].len(), 800);
        let m = &ds.meta.subjects["s02"];
        assert!(
            m.body_mass_kg
                .is_some_and(|kg| (45.0..=110.0).contains(&kg))
        );
        assert_eq!(m.random_trials, ["t03"]);
        assert!(m.notes.contains_key("cadence_spm"));
        assert_eq!(ds.subjects[1].meta, *m);
        // same seed: the same bytes
        generate(&args(dir.join("b"))).unwrap();
        for f in ["s01/t01.csv", "s02/t03.csv", "dataset.toml"] {
            assert_eq!(
                std::fs::read(dir.join("a").join(f)).unwrap(),
                std::fs::read(dir.join("b").join(f)).unwrap(),
                "{f}"
            );
        }
        let svg = svg::plot_trial(&ds.subjects[0].trials[0], "s01 — t01", None, None).unwrap();
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        // six force traces, and per IMU panel three axes drawn and keyed
        assert_eq!(
            svg.matches(r##"<polyline fill="none" opacity="1" stroke="#1F5FA8""##)
                .count(),
            6
        );
        assert_eq!(svg.matches(r##"stroke="#D62728""##).count(), 4 * 2);
        let texts = exo_svg::texts(&svg);
        for t in [
            "left heel",
            "right toe",
            "m/s²",
            "rad/s",
            "time (s)",
            "x",
            "z",
        ] {
            assert!(texts.contains(&t), "{t}: {texts:?}");
        }
        assert!(svg::plot_trial(&ds.subjects[0].trials[0], "x", Some(9.0), Some(12.0)).is_err());
    }

    #[test]
    fn switch_adds_only_the_column() {
        let dir = exo_testkit::temp_dir("sim-switch");
        generate(&args(dir.join("plain"))).unwrap();
        let mut a = args(dir.join("switch"));
        a.switch = true;
        generate(&a).unwrap();
        let plain = read_dataset(&dir.join("plain")).unwrap();
        let sw = read_dataset(&dir.join("switch")).unwrap();
        assert!(plain.subjects[0].trials[0].assist_switch.is_none());
        let m = &sw.meta.subjects["s01"];
        assert!(m.notes.contains_key("switch_lead_s"), "{m:?}");
        let mut total = 0;
        for (p, s) in plain.subjects.iter().zip(&sw.subjects) {
            for (tp, ts) in p.trials.iter().zip(&s.trials) {
                let col = ts.assist_switch.as_ref().expect("the column");
                let presses = (1..col.len())
                    .filter(|&k| col[k] == 1 && col[k - 1] == 0)
                    .count();
                assert!(presses >= 1, "{}: no press", ts.name);
                total += presses;
                assert_eq!((&tp.t, &tp.imu, &tp.force), (&ts.t, &ts.imu, &ts.force));
            }
        }
        assert!(total >= 12, "{total} presses");
    }

    #[test]
    fn bad_arguments_are_refused() {
        let mut a = args(std::env::temp_dir().join("exo-sim-never"));
        a.subjects = 0;
        assert!(generate(&a).unwrap_err().to_string().contains("--subjects"));
        let mut a = args(std::env::temp_dir().join("exo-sim-never"));
        a.duration_s = f64::NAN;
        assert!(
            generate(&a)
                .unwrap_err()
                .to_string()
                .contains("--duration-s")
        );
    }
}
