//! Training and evaluation progress on the terminal, through `indicatif`.
//!
//! On a terminal a bar shows the epochs of a training run (or the folds and sweep points of an
//! evaluation) with the latest losses; where stderr is not a terminal (CI, a log file, a pipe)
//! the bar draws nothing and each epoch is one plain line, as it always was, so logs stay
//! readable and greppable.

use std::time::Duration;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::train::Epoch;

/// One bar: the epochs of a training run, or the jobs of an evaluation.
#[derive(Clone)]
pub struct Progress {
    bar: ProgressBar,
    label: String,
    /// Plain lines where the bar is hidden (epochs only: a job's own log line says it is done).
    lines: bool,
}

impl Progress {
    /// The epochs of the training run `label` (a split), at most `epochs` of them, on stderr.
    pub fn epochs(label: &str, epochs: usize) -> Progress {
        Self::epochs_to(label, epochs, ProgressDrawTarget::stderr())
    }

    /// [`Progress::epochs`] drawn to `target`.
    pub fn epochs_to(label: &str, epochs: usize, target: ProgressDrawTarget) -> Progress {
        Self::new(
            label,
            epochs,
            target,
            "{prefix} [{bar:30}] epoch {pos}/{len} {msg} ({elapsed})",
            true,
        )
    }

    /// `total` jobs (folds, sweep points) of an evaluation, on stderr.
    pub fn jobs(label: &str, total: usize) -> Progress {
        Self::jobs_to(label, total, ProgressDrawTarget::stderr())
    }

    /// [`Progress::jobs`] drawn to `target`.
    pub fn jobs_to(label: &str, total: usize, target: ProgressDrawTarget) -> Progress {
        let p = Self::new(
            label,
            total,
            target,
            "{prefix} [{bar:30}] {pos}/{len} done {msg} ({elapsed}, about {eta} to go)",
            false,
        );
        // the first job may take minutes: keep the clock moving
        p.bar.enable_steady_tick(Duration::from_millis(500));
        p
    }

    fn new(
        label: &str,
        total: usize,
        target: ProgressDrawTarget,
        template: &str,
        lines: bool,
    ) -> Progress {
        let bar = ProgressBar::with_draw_target(Some(total as u64), target);
        // the templates are constants of this file: a bad one is caught by the tests below
        if let Ok(style) = ProgressStyle::with_template(template) {
            bar.set_style(style.progress_chars("=> "));
        }
        bar.set_prefix(format!("[{label}]"));
        Progress {
            bar,
            label: label.to_string(),
            lines,
        }
    }

    /// Whether the bar draws (false where stderr is not a terminal).
    pub fn visible(&self) -> bool {
        !self.bar.is_hidden()
    }

    /// An epoch finished (`best`: its validation loss is the best so far).
    pub fn epoch(&self, e: &Epoch, best: bool) {
        let mark = if best { " *" } else { "" };
        self.bar.set_position(e.epoch as u64);
        self.bar.set_message(format!(
            "train mse {:.4}  val mse {:.4}{mark}",
            e.train_mse, e.val_mse
        ));
        if self.lines && self.bar.is_hidden() {
            eprintln!(
                "[{}] epoch {:>3}/{}  train mse {:.4}  val mse {:.4}{mark}  ({:.1} s)",
                self.label,
                e.epoch,
                self.bar.length().unwrap_or(0),
                e.train_mse,
                e.val_mse,
                e.secs
            );
        }
    }

    /// A job finished; `what` is shown beside the bar.
    pub fn job_done(&self, what: &str) {
        self.bar.inc(1);
        self.bar.set_message(what.to_string());
    }

    /// Runs `f` (a log line, say) with the bar cleared, then draws it again.
    pub fn suspend<R>(&self, f: impl FnOnce() -> R) -> R {
        self.bar.suspend(f)
    }

    /// Leaves the bar on the terminal as it stands (an early-stopped run shows the epoch it
    /// stopped at, not its maximum).
    pub fn finish(&self) {
        self.bar.abandon();
    }
}

#[cfg(test)]
mod tests {
    use indicatif::{InMemoryTerm, TermLike};

    use super::*;

    fn epoch(n: usize) -> Epoch {
        Epoch {
            epoch: n,
            train_mse: 0.5 / n as f64,
            val_mse: 0.75 / n as f64,
            secs: 1.0,
        }
    }

    #[test]
    fn the_epoch_bar_shows_the_epoch_and_the_latest_losses() {
        let term = InMemoryTerm::new(4, 120);
        let p = Progress::epochs_to(
            "s01",
            40,
            ProgressDrawTarget::term_like(Box::new(term.clone())),
        );
        assert!(p.visible());
        p.epoch(&epoch(1), true);
        p.epoch(&epoch(3), false);
        p.finish();
        let shown = term.contents();
        assert!(shown.contains("[s01]"), "{shown}");
        assert!(shown.contains("epoch 3/40"), "{shown}");
        assert!(shown.contains("val mse 0.2500"), "{shown}");
        assert!(
            !shown.contains(" *"),
            "the best mark is the latest epoch's: {shown}"
        );
        assert_eq!(term.width(), 120);
    }

    #[test]
    fn the_job_bar_counts_finished_folds() {
        let term = InMemoryTerm::new(4, 120);
        let p = Progress::jobs_to(
            "k-fold over trials",
            5,
            ProgressDrawTarget::term_like(Box::new(term.clone())),
        );
        p.job_done("s01/t03");
        p.job_done("s01/t07");
        p.finish();
        let shown = term.contents();
        assert!(shown.contains("[k-fold over trials]"), "{shown}");
        assert!(shown.contains("2/5 done s01/t07"), "{shown}");
    }

    #[test]
    fn a_hidden_bar_draws_nothing() {
        let p = Progress::epochs_to("s01", 3, ProgressDrawTarget::hidden());
        assert!(!p.visible());
        p.epoch(&epoch(1), true);
        p.finish();
    }
}
