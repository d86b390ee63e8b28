//! From a dataset directory to training windows: channel layout, splits, normalisation and the
//! training-data fingerprint.
//!
//! A window ends at frame `e` (its last input frame) and covers `e - n + 1 ..= e`; its target is
//! the measured force at `e + s`. Window ends start at `n - 1` and advance by `stride`.

use std::collections::BTreeSet;
use std::fmt;
use std::hash::Hasher;

use exo_predict::align::{self, Rotation};
use exo_shared::hash::FnvHasher;
use exo_shared::payload::IMU_CHANNELS;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};

use crate::config::{TrainConfig, ValMode};
use crate::finetune::Init;
use crate::robust::{self, Augment};
use crate::trials::{Data, DataError, unit_to_newton};

/// How trials are divided into training and test.
#[derive(Debug, Clone, PartialEq)]
pub enum Split {
    /// One subject: 8 trials train, 2 test (the last patterned and the first random trial).
    Paper(String),
    /// All subjects, each split as in the paper, pooled.
    Pooled,
    /// Leave subjects out: these subjects' trials are the test set, all others train.
    Loso(Vec<String>),
    /// These trials (`subject/trial` labels) train, those test (k-fold over trials); trials in
    /// neither are not used.
    Trials {
        train: Vec<String>,
        test: Vec<String>,
    },
}

impl fmt::Display for Split {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Split::Paper(s) => write!(f, "paper ({s})"),
            Split::Pooled => write!(f, "pooled"),
            Split::Loso(s) => write!(f, "loso (test: {})", s.join(",")),
            Split::Trials { test, .. } => write!(f, "trials (test: {})", test.join(",")),
        }
    }
}

/// Indices into [`Data::trials`].
#[derive(Debug, Clone, PartialEq)]
pub struct Parts {
    pub train: Vec<usize>,
    pub val: Vec<usize>,
    pub test: Vec<usize>,
    /// When the training part is a single trial, validation is its last 10 % of windows.
    pub val_tail_of_train: bool,
}

/// Training trials, test trials and notes for the user.
type SubjectSplit = (Vec<usize>, Vec<usize>, Vec<String>);

/// The paper's per-subject test trials: the last patterned and the first random one. Without
/// random trials, the last two trials.
fn paper_test(data: &Data, subject: &str) -> Result<SubjectSplit, DataError> {
    let idx: Vec<usize> = (0..data.trials.len())
        .filter(|&i| data.trials[i].subject == subject)
        .collect();
    if idx.is_empty() {
        return Err(DataError::Split(format!(
            "subject {subject:?} not in the dataset (subjects: {})",
            data.subjects.join(", ")
        )));
    }
    if idx.len() < 3 {
        return Err(DataError::Split(format!(
            "subject {subject:?} has {} trials; the paper split needs at least 3 (2 for the test)",
            idx.len()
        )));
    }
    let mut notes = Vec::new();
    let patterned: Vec<usize> = idx
        .iter()
        .copied()
        .filter(|&i| !data.trials[i].random)
        .collect();
    let random: Vec<usize> = idx
        .iter()
        .copied()
        .filter(|&i| data.trials[i].random)
        .collect();
    let test = match (patterned.last(), random.first()) {
        (Some(&p), Some(&r)) => vec![p, r],
        _ => {
            notes.push(format!(
                "subject {subject}: no {} trials listed in dataset.toml, testing on the last two trials",
                if random.is_empty() { "random" } else { "patterned" }
            ));
            idx[idx.len() - 2..].to_vec()
        }
    };
    let train = idx.iter().copied().filter(|i| !test.contains(i)).collect();
    Ok((train, test, notes))
}

/// Splits trials into train / validation / test. Validation takes whole training trials (chosen
/// with `seed`) until they hold at least `val_fraction` of the training windows.
pub fn split(
    data: &Data,
    split: &Split,
    windows_of: impl Fn(usize) -> usize,
    val_fraction: f64,
    seed: u64,
) -> Result<(Parts, Vec<String>), DataError> {
    let mut notes = Vec::new();
    let (train, test) = match split {
        Split::Paper(s) => {
            let (tr, te, n) = paper_test(data, s)?;
            notes.extend(n);
            (tr, te)
        }
        Split::Pooled => {
            let mut tr = Vec::new();
            let mut te = Vec::new();
            for s in &data.subjects {
                let (a, b, n) = paper_test(data, s)?;
                tr.extend(a);
                te.extend(b);
                notes.extend(n);
            }
            (tr, te)
        }
        Split::Loso(test_subjects) => {
            let known: BTreeSet<&String> = data.subjects.iter().collect();
            for s in test_subjects {
                if !known.contains(s) {
                    return Err(DataError::Split(format!(
                        "--test-subjects: {s:?} is not in the dataset (subjects: {})",
                        data.subjects.join(", ")
                    )));
                }
            }
            let (te, tr): (Vec<usize>, Vec<usize>) = (0..data.trials.len())
                .partition(|&i| test_subjects.contains(&data.trials[i].subject));
            (tr, te)
        }
        Split::Trials {
            train: tr_labels,
            test: te_labels,
        } => {
            let find = |label: &String| {
                data.trials
                    .iter()
                    .position(|t| t.label() == *label)
                    .ok_or_else(|| {
                        DataError::Split(format!(
                            "split {split}: trial {label:?} is not in the dataset"
                        ))
                    })
            };
            let tr = tr_labels.iter().map(find).collect::<Result<Vec<_>, _>>()?;
            let te = te_labels.iter().map(find).collect::<Result<Vec<_>, _>>()?;
            if let Some(i) = tr.iter().find(|i| te.contains(i)) {
                return Err(DataError::Split(format!(
                    "split {split}: trial {} is both a training and a test trial",
                    data.trials[*i].label()
                )));
            }
            (tr, te)
        }
    };
    let total: usize = train.iter().map(|&i| windows_of(i)).sum();
    if total == 0 {
        return Err(DataError::Split(format!(
            "split {split}: the training trials hold no window (trials shorter than n + s?)"
        )));
    }
    if test.iter().map(|&i| windows_of(i)).sum::<usize>() == 0 {
        return Err(DataError::Split(format!(
            "split {split}: the test trials hold no window"
        )));
    }
    let mut parts = Parts {
        train: Vec::new(),
        val: Vec::new(),
        test,
        val_tail_of_train: false,
    };
    if train.len() == 1 {
        parts.train = train;
        parts.val_tail_of_train = true;
        notes.push("a single training trial: validating on its last windows".into());
        return Ok((parts, notes));
    }
    let mut order = train.clone();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x005e_ed0f_7a11);
    order.shuffle(&mut rng);
    let want = (total as f64 * val_fraction).ceil() as usize;
    let mut got = 0;
    for &i in &order {
        if got >= want || parts.val.len() + 1 == train.len() {
            break;
        }
        parts.val.push(i);
        got += windows_of(i);
    }
    parts.train = train
        .into_iter()
        .filter(|i| !parts.val.contains(i))
        .collect();
    parts.val.sort_unstable();
    Ok((parts, notes))
}

/// Per-channel mean and standard deviation over the frames of some trials. A channel whose
/// spread is tiny gets std 1 (it is constant: normalising it would only amplify noise).
pub fn mean_std(trials: &[&[f32]], width: usize) -> (Vec<f32>, Vec<f32>) {
    let mut sum = vec![0f64; width];
    let mut sq = vec![0f64; width];
    let mut count = 0usize;
    for t in trials {
        for row in t.chunks_exact(width) {
            for (k, &v) in row.iter().enumerate() {
                sum[k] += v as f64;
                sq[k] += v as f64 * v as f64;
            }
            count += 1;
        }
    }
    let c = count.max(1) as f64;
    let mean: Vec<f64> = sum.iter().map(|s| s / c).collect();
    let std = sq
        .iter()
        .zip(&mean)
        .map(|(q, m)| {
            let var = (q / c - m * m).max(0.0);
            let s = var.sqrt();
            if s < 1e-6 { 1.0 } else { s as f32 }
        })
        .collect();
    (mean.iter().map(|&m| m as f32).collect(), std)
}

/// FNV-1a over the given trials' identities and values (what the model was fitted on).
pub fn fingerprint(data: &Data, trials: &[usize]) -> u64 {
    let mut h = FnvHasher::default();
    for name in data.inputs.iter().chain(&data.outputs) {
        h.write(name.as_bytes());
        h.write(&[0]);
    }
    for &i in trials {
        let t = &data.trials[i];
        h.write(t.subject.as_bytes());
        h.write(&[0]);
        h.write(t.trial.as_bytes());
        h.write(&[0]);
        h.write(&(t.len as u64).to_le_bytes());
        for v in t.x.iter().chain(&t.y) {
            h.write(&v.to_bits().to_le_bytes());
        }
    }
    h.finish()
}

/// Window ends of a trial: `n - 1, n - 1 + stride, …` while `end + s < len`.
pub fn window_ends(len: usize, n: usize, s: usize, stride: usize) -> impl Iterator<Item = usize> {
    let last = len.checked_sub(s + 1); // largest end with end + s < len
    let start = n - 1;
    let stop = match last {
        Some(l) if l >= start => l + 1,
        _ => start,
    };
    (start..stop).step_by(stride.max(1))
}

/// A window: trial index and the index of its last input frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Window {
    pub trial: u32,
    pub end: u32,
}

/// Training copies of the trials (IMUs rotated into the segment frame, targets scaled to the
/// reference load and normalised, loss weights), and the windows of each part.
pub struct Prepared {
    pub n: usize,
    pub s: usize,
    pub inputs: usize,
    pub outputs: usize,
    /// Per trial: inputs [len][I] after the trial's calibration (not normalised: augmentation
    /// rotates them first).
    pub xa: Vec<Vec<f32>>,
    /// Per trial: normalised targets [len][K].
    pub yn: Vec<Vec<f32>>,
    /// Per trial: loss weight per frame.
    pub w: Vec<Vec<f32>>,
    pub in_mean: Vec<f32>,
    pub in_std: Vec<f32>,
    pub out_mean: Vec<f32>,
    pub out_std: Vec<f32>,
    pub train: Vec<Window>,
    pub val: Vec<Window>,
    /// Per trial used: its calibration (identity without `align`).
    pub rotations: Vec<Vec<Rotation>>,
    /// Per trial used, per site: whether the swing decided the axis sign (false without
    /// `align`).
    pub swing_known: Vec<Vec<bool>>,
    /// Per trial used: its quiet-standing load, dataset unit.
    pub loads: Vec<Option<f32>>,
    /// The load targets are scaled to (mean over the training trials), with `load_norm`.
    pub reference_load: Option<f32>,
    pub notes: Vec<String>,
}

/// Frames of a validation block (2 s).
pub const VAL_BLOCK: usize = 200;

impl Prepared {
    /// Prepares the trials of `parts`. With `init` (a fine-tuning), the normalisation and the
    /// reference load are the starting model's instead of fitted to the training trials.
    pub fn new(data: &Data, parts: &Parts, cfg: &TrainConfig, init: Option<&Init>) -> Prepared {
        let (n, s, stride) = (cfg.n, cfg.s, cfg.stride);
        let (ni, no) = (data.n_inputs(), data.n_outputs());
        let unit = unit_to_newton(&data.force_unit).unwrap_or(1.0);
        let used: BTreeSet<usize> = parts.train.iter().chain(&parts.val).copied().collect();
        let mut notes = Vec::new();
        let mut rotations = vec![Vec::new(); data.trials.len()];
        let mut swing_known = vec![Vec::new(); data.trials.len()];
        let mut loads = vec![None; data.trials.len()];
        let mut xa = vec![Vec::new(); data.trials.len()];
        for &i in &used {
            let t = &data.trials[i];
            let (rots, known) = if cfg.align {
                let c = robust::calibrate(data, t);
                notes.extend(c.note);
                (c.rotations, c.swing_known)
            } else {
                (
                    vec![align::IDENTITY; data.sites.len()],
                    vec![false; data.sites.len()],
                )
            };
            let mut x = t.x.clone();
            if cfg.align {
                for row in x.chunks_exact_mut(ni) {
                    align::rotate_row(&rots, row);
                }
            }
            xa[i] = x;
            rotations[i] = rots;
            swing_known[i] = known;
            loads[i] = robust::standing_load(data, t);
        }
        let reference_load = if let Some(init) = init {
            init.reference_load
        } else if cfg.load_norm {
            let l: Vec<f32> = parts.train.iter().filter_map(|&i| loads[i]).collect();
            (!l.is_empty()).then(|| l.iter().sum::<f32>() / l.len() as f32)
        } else {
            None
        };
        let scale_of = |i: usize| -> f32 {
            match (reference_load, loads[i]) {
                (Some(r), Some(l)) => r / l,
                _ => 1.0,
            }
        };
        // windows
        let mut train = Vec::new();
        let mut val = Vec::new();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x0b10_c4ed);
        for &i in &parts.train {
            let len = data.trials[i].len;
            let ends: Vec<usize> = window_ends(len, n, s, stride).collect();
            let w = |e: usize| Window {
                trial: i as u32,
                end: e as u32,
            };
            if parts.val_tail_of_train && cfg.val_mode == ValMode::Trials {
                let cut = ends.len() - (ends.len() / 10).max(1).min(ends.len().saturating_sub(1));
                for (k, &e) in ends.iter().enumerate() {
                    if k < cut {
                        train.push(w(e))
                    } else {
                        val.push(w(e))
                    }
                }
                continue;
            }
            if cfg.val_mode == ValMode::Trials || cfg.val_fraction <= 0.0 {
                train.extend(ends.iter().map(|&e| w(e)));
                continue;
            }
            let blocks = len.div_ceil(VAL_BLOCK);
            let is_val: Vec<bool> = (0..blocks)
                .map(|_| rng.random::<f64>() < cfg.val_fraction)
                .collect();
            for &e in &ends {
                let (lo, hi) = (e + 1 - n, e + s);
                if is_val[e / VAL_BLOCK] {
                    val.push(w(e));
                } else if !(lo / VAL_BLOCK..=hi / VAL_BLOCK).any(|b| is_val[b]) {
                    train.push(w(e));
                }
            }
        }
        for &i in &parts.val {
            for e in window_ends(data.trials[i].len, n, s, stride) {
                val.push(Window {
                    trial: i as u32,
                    end: e as u32,
                });
            }
        }
        let fit: Vec<&[f32]> = parts.train.iter().map(|&i| xa[i].as_slice()).collect();
        let (in_mean, in_std) = match init {
            Some(init) => (init.in_mean.clone(), init.in_std.clone()),
            None => mean_std(&fit, ni),
        };
        let ys: Vec<(usize, Vec<f32>)> = used
            .iter()
            .map(|&i| {
                let k = scale_of(i);
                (i, data.trials[i].y.iter().map(|v| v * k).collect())
            })
            .collect();
        let fit: Vec<&[f32]> = ys
            .iter()
            .filter(|(i, _)| parts.train.contains(i))
            .map(|(_, y)| y.as_slice())
            .collect();
        let (out_mean, out_std) = match init {
            Some(init) => (init.out_mean.clone(), init.out_std.clone()),
            None => mean_std(&fit, no),
        };
        let mut yn = vec![Vec::new(); data.trials.len()];
        let mut wts = vec![Vec::new(); data.trials.len()];
        for (i, y) in ys {
            yn[i] = y
                .chunks_exact(no)
                .flat_map(|row| {
                    row.iter()
                        .zip(out_mean.iter().zip(&out_std))
                        .map(|(v, (m, sd))| (v - m) / sd)
                })
                .collect();
            let t = &data.trials[i];
            let offs = robust::toe_offs(data, t, unit);
            wts[i] = robust::frame_weights(t.len, &offs, cfg.toe_off_weight, cfg.toe_off_sigma);
        }
        Prepared {
            n,
            s,
            inputs: ni,
            outputs: no,
            xa,
            yn,
            w: wts,
            in_mean,
            in_std,
            out_mean,
            out_std,
            train,
            val,
            rotations,
            swing_known,
            loads,
            reference_load,
            notes,
        }
    }

    /// Fills a batch: normalised inputs [B][n][I] and targets [B][K] for these windows, with
    /// `augment` drawn per window when given (training batches).
    pub fn fill(
        &self,
        windows: &[Window],
        x: &mut Vec<f32>,
        y: &mut Vec<f32>,
        mut augment: Option<(&Augment, &mut rand_chacha::ChaCha8Rng)>,
    ) {
        x.clear();
        y.clear();
        let (n, ni, no) = (self.n, self.inputs, self.outputs);
        let mut row = vec![0f32; ni];
        for w in windows {
            let (t, e) = (w.trial as usize, w.end as usize);
            let len = self.xa[t].len() / ni;
            let mut draw = None;
            let mut shift = 0i64;
            if let Some((a, rng)) = augment.as_mut()
                && !a.is_none()
            {
                draw = Some(a.draw(*rng, ni / IMU_CHANNELS));
                if a.shift > 0 {
                    shift = rng.random_range(-(a.shift as i64)..=a.shift as i64);
                }
            }
            for f in (e + 1 - n)..=e {
                let src = (f as i64 + shift).clamp(0, len as i64 - 1) as usize;
                row.copy_from_slice(&self.xa[t][src * ni..(src + 1) * ni]);
                if let Some(d) = &draw {
                    for ((r, g), site) in d.iter().zip(row.chunks_exact_mut(IMU_CHANNELS)) {
                        align::rotate_site(r, site);
                        for (v, k) in site.iter_mut().zip(g) {
                            *v *= k;
                        }
                    }
                }
                x.extend(
                    row.iter()
                        .zip(self.in_mean.iter().zip(&self.in_std))
                        .map(|(v, (m, sd))| (v - m) / sd),
                );
            }
            let ty = e + self.s;
            y.extend_from_slice(&self.yn[t][ty * no..(ty + 1) * no]);
        }
    }

    /// Loss weights of the windows' targets.
    pub fn weights(&self, windows: &[Window], w: &mut Vec<f32>) {
        w.clear();
        w.extend(
            windows
                .iter()
                .map(|win| self.w[win.trial as usize][win.end as usize + self.s]),
        );
    }
}

#[cfg(test)]
mod tests {
    use exo_predict::model::ModelMeta;

    use super::*;
    use crate::trials::TrialData;

    #[test]
    fn window_ends_respect_n_s_and_stride() {
        let v: Vec<usize> = window_ends(50, 20, 20, 5).collect();
        assert_eq!(v, [19, 24, 29]); // 29 + 20 = 49 < 50
        assert_eq!(window_ends(39, 20, 20, 5).count(), 0);
        assert_eq!(window_ends(40, 20, 20, 5).collect::<Vec<_>>(), [19]);
        assert_eq!(window_ends(3, 1, 0, 1).collect::<Vec<_>>(), [0, 1, 2]);
    }

    #[test]
    fn mean_std_and_constant_channels() {
        let a = [1.0f32, 5.0, 3.0, 5.0];
        let (m, s) = mean_std(&[&a], 2);
        assert_eq!(m, [2.0, 5.0]);
        assert_eq!(s, [1.0, 1.0]);
        let b = [0.0f32, 10.0];
        let (m, s) = mean_std(&[&b], 1);
        assert_eq!((m[0], s[0]), (5.0, 5.0));
    }

    fn fake(subjects: &[&str], trials: usize, random: &[usize]) -> Data {
        let mut ts = Vec::new();
        for s in subjects {
            for k in 0..trials {
                ts.push(TrialData {
                    subject: s.to_string(),
                    trial: format!("t{:02}", k + 1),
                    random: random.contains(&k),
                    len: 100,
                    x: vec![0.0; 600],
                    y: vec![0.0; 100],
                });
            }
        }
        Data {
            sites: vec!["a".into()],
            force_mask: 1 << 2,
            inputs: ModelMeta::input_names(&["a".into()]),
            outputs: vec!["left_toe".into()],
            force_unit: "N".into(),
            trials: ts,
            subjects: subjects.iter().map(|s| s.to_string()).collect(),
        }
    }

    #[test]
    fn paper_split_tests_last_patterned_and_first_random() {
        let d = fake(&["s01", "s02"], 10, &[8, 9]);
        let (p, notes) = split(&d, &Split::Paper("s02".into()), |_| 10, 0.1, 1).unwrap();
        assert!(notes.is_empty());
        assert_eq!(p.test, [17, 18]); // s02/t08 (last patterned), s02/t09 (first random)
        assert_eq!(p.train.len() + p.val.len(), 8);
        assert_eq!(p.val.len(), 1);
        assert!(
            p.train
                .iter()
                .chain(&p.val)
                .all(|&i| (10..20).contains(&i) && !p.test.contains(&i))
        );

        let (p, _) = split(&d, &Split::Pooled, |_| 10, 0.1, 1).unwrap();
        assert_eq!(p.test, [7, 8, 17, 18]);
        assert_eq!(p.train.len() + p.val.len(), 16);
        assert_eq!(p.val.len(), 2);

        let (p, _) = split(&d, &Split::Loso(vec!["s01".into()]), |_| 10, 0.1, 1).unwrap();
        assert_eq!(p.test, (0..10).collect::<Vec<_>>());
        assert_eq!(p.train.len() + p.val.len(), 10);

        assert!(split(&d, &Split::Loso(vec!["s07".into()]), |_| 10, 0.1, 1).is_err());

        let t = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let trials = Split::Trials {
            train: t(&["s01/t01", "s01/t02", "s01/t04"]),
            test: t(&["s01/t03"]),
        };
        let (p, _) = split(&d, &trials, |_| 10, 0.0, 1).unwrap();
        assert_eq!(p.test, [2]);
        assert_eq!(p.train, [0, 1, 3]);
        let both = Split::Trials {
            train: t(&["s01/t01", "s01/t03"]),
            test: t(&["s01/t03"]),
        };
        let e = split(&d, &both, |_| 10, 0.0, 1).unwrap_err().to_string();
        assert!(e.contains("both a training and a test trial"), "{e}");
        let unknown = Split::Trials {
            train: t(&["s01/t01"]),
            test: t(&["s09/t01"]),
        };
        let e = split(&d, &unknown, |_| 10, 0.0, 1).unwrap_err().to_string();
        assert!(e.contains("\"s09/t01\" is not in the dataset"), "{e}");
        assert!(split(&d, &Split::Paper("nobody".into()), |_| 10, 0.1, 1).is_err());
        // seeds choose different validation trials, deterministically
        let a = split(&d, &Split::Pooled, |_| 10, 0.1, 1).unwrap().0;
        let b = split(&d, &Split::Pooled, |_| 10, 0.1, 1).unwrap().0;
        assert_eq!(a, b);
    }

    #[test]
    fn no_random_trials_falls_back_to_the_last_two() {
        let d = fake(&["s01"], 4, &[]);
        let (p, notes) = split(&d, &Split::Paper("s01".into()), |_| 10, 0.1, 1).unwrap();
        assert_eq!(p.test, [2, 3]);
        assert_eq!(notes.len(), 1);
        assert!(p.val_tail_of_train || !p.val.is_empty());
    }
}
