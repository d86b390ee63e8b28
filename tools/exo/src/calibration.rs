//! The main job's live session calibration of its wearer: the frames the pipeline publishes
//! are the recording ([`exo_predict::session::LiveCalibration`] decides when a calibration is
//! due and whether it differs from the one in use); a new calibration is written to
//! `<out>/calibration-<k>.safetensors` and handed to the running pipeline the way an operator
//! would (`exo-ctl swap FILE --wait`: shadow, agreement gate, handover at a frame boundary), so
//! every check of a live swap applies to it. An observer's work: a control stage never waits
//! for it, and a refused or failed swap leaves the model in use running.

use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use exo_predict::model::Model;
use exo_predict::session::{Calibrated, LiveCalibration, LiveConfig, LiveOutcome, SessionError};
use exo_shared::payload::Frame;
use exo_supervisor::control::{Client, Request};

/// How long a swap may take before the main job stops waiting for it.
const SWAP_TIMEOUT: Duration = Duration::from_secs(30);
/// A calibration that turns a sensor by more than this, degrees, is swapped in past the
/// agreement gate: the running model's inputs are then known to be wrong (a sensor upside
/// down or facing backwards), so agreeing with it is no test of the candidate. The estimate's
/// own checks (quiet standing, halves that agree, a decided swing sign) still apply.
pub const FORCE_ABOVE_DEG: f64 = 60.0;

/// One calibration handed to the pipeline.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Applied {
    pub file: PathBuf,
    /// Seconds of the run when the calibration was made.
    pub at_s: f64,
    /// Seconds of frames it was made from.
    pub from_s: f64,
    pub max_change_deg: f64,
    pub load_n: Option<f32>,
    pub model_id: String,
    /// `done`, or why the swap did not happen.
    pub swap: String,
    pub swapped: bool,
    /// Swapped in past the agreement gate ([`FORCE_ABOVE_DEG`]).
    pub forced: bool,
}

/// A swap in flight: the calibration, its index in [`Calibrator::applied`], and where its
/// result (swapped in, what happened) arrives.
struct Pending {
    calibrated: Box<Calibrated>,
    index: usize,
    result: mpsc::Receiver<(bool, String)>,
}

/// The live calibration and its swaps in flight.
pub struct Calibrator {
    live: LiveCalibration,
    out: PathBuf,
    client: Client,
    pending: Option<Pending>,
    pub applied: Vec<Applied>,
    /// The model ids of the calibrations swapped in (their predictions are scored apart).
    pub ids: Vec<u64>,
    last_note: Option<String>,
    /// The last reason a try found no calibration (for the summary when none was made).
    pub last_reason: Option<String>,
}

impl Calibrator {
    /// Calibrates `model` (the one the pipeline's predictor runs) live; an error when there is
    /// nothing to calibrate (a model without alignment or load scaling).
    pub fn new(
        model: Model,
        cfg: LiveConfig,
        out: &Path,
        prefix: &str,
    ) -> Result<Self, SessionError> {
        Ok(Self {
            live: LiveCalibration::new(model, cfg)?,
            out: out.to_path_buf(),
            client: Client::for_prefix(prefix),
            pending: None,
            applied: Vec::new(),
            ids: Vec::new(),
            last_note: None,
            last_reason: None,
        })
    }

    /// One frame; `run_s` is the run's time. Prints what a try changes.
    pub fn frame(&mut self, f: &Frame, run_s: f64) {
        let Some(outcome) = self.live.frame(f) else {
            return;
        };
        let note = match outcome {
            LiveOutcome::New {
                calibrated,
                max_change_deg,
                seconds,
            } => {
                self.offer(calibrated, max_change_deg, seconds, run_s);
                return;
            }
            LiveOutcome::Unchanged { max_change_deg } => {
                tracing::debug!("calibration unchanged (largest change {max_change_deg:.1} deg)");
                self.last_reason = None;
                return;
            }
            LiveOutcome::Failed(e) => format!("no calibration yet: {e}"),
            LiveOutcome::Undecided { sites } => format!(
                "no calibration yet: which way round the sensor of {} is was not decided by the \
                 walking so far",
                sites.join(", ")
            ),
            LiveOutcome::Unsettled { reason } => format!("no calibration yet: {reason}"),
        };
        self.last_reason = Some(note.clone());
        // Say it when it changes, not at every try.
        let kind = note.split(':').take(2).collect::<String>();
        if self.last_note.as_deref() != Some(&kind) {
            println!("exo: [{run_s:4.0} s] {note}");
            self.last_note = Some(kind);
        }
    }

    fn offer(&mut self, c: Box<Calibrated>, max_change_deg: f64, seconds: f64, run_s: f64) {
        let k = self.applied.len() + 1;
        let file = self.out.join(format!("calibration-{k}.safetensors"));
        let mut applied = Applied {
            file: file.clone(),
            at_s: run_s,
            from_s: seconds,
            max_change_deg,
            load_n: c.load,
            model_id: format!("{:016x}", c.model.model_id()),
            swap: String::new(),
            swapped: false,
            forced: max_change_deg > FORCE_ABOVE_DEG,
        };
        if let Err(e) = c.model.save(&file) {
            println!("exo: calibration {k}: {e}; the model in use stays");
            applied.swap = format!("not written: {e}");
            self.applied.push(applied);
            self.live.declined();
            return;
        }
        let force = applied.forced;
        println!(
            "exo: [{run_s:4.0} s] calibration {k} of the wearer from the last {seconds:.0} s of frames: \
             mounting changed by up to {max_change_deg:.1} deg{}; swapping in {}{}",
            c.load
                .map_or(String::new(), |l| format!(", quiet-standing load {l:.0} N")),
            file.display(),
            if force {
                " past the agreement gate (the running model's inputs are turned by more than 60 deg)"
            } else {
                ""
            }
        );
        let (tx, rx) = mpsc::channel();
        let client = self.client.clone();
        std::thread::spawn(move || {
            let _ = tx.send(swap(&client, &file, force));
        });
        self.applied.push(applied);
        self.pending = Some(Pending {
            calibrated: c,
            index: k - 1,
            result: rx,
        });
    }

    /// Takes the result of a swap in flight, if it came.
    pub fn poll(&mut self) {
        let Some(p) = &self.pending else {
            return;
        };
        let result = match p.result.try_recv() {
            Ok(r) => r,
            Err(mpsc::TryRecvError::Empty) => return,
            Err(mpsc::TryRecvError::Disconnected) => (false, "the swap thread ended".into()),
        };
        let Pending {
            calibrated: c,
            index: i,
            ..
        } = self.pending.take().expect("checked above");
        let (ok, message) = result;
        let a = &mut self.applied[i];
        a.swapped = ok;
        a.swap = message.clone();
        if ok {
            self.live.accepted(&c);
            self.ids.push(c.model.model_id());
            println!("exo: calibration {} is running: {message}", i + 1);
        } else {
            self.live.declined();
            println!(
                "exo: calibration {} was not swapped in ({message}); the model in use stays",
                i + 1
            );
        }
    }
}

/// `exo-ctl swap FILE --wait`: the request, then the swap's state until it ends.
fn swap(client: &Client, file: &Path, force: bool) -> (bool, String) {
    let r = match client.request(&Request::Swap {
        model: file.to_path_buf(),
        force,
        shadow_frames: None,
    }) {
        Ok(r) => r,
        Err(e) => return (false, e.to_string()),
    };
    if !r.ok {
        return (false, r.message);
    }
    let deadline = Instant::now() + SWAP_TIMEOUT;
    let name = file.display().to_string();
    while Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(200));
        let Ok(r) = client.request(&Request::Status) else {
            continue;
        };
        let swap = r
            .status
            .and_then(|s| s.predictor)
            .and_then(|p| p.swap)
            .filter(|s| s.model == name);
        if let Some(s) = swap {
            let mae = s.agreement.mae_n.map_or(String::new(), |m| {
                format!(", shadow MAE {m:.1} N against the model it replaced")
            });
            match s.phase.as_str() {
                "done" => return (true, format!("{}{mae}", s.message)),
                "refused" | "failed" | "aborted" => {
                    return (false, format!("{}: {}{mae}", s.phase, s.message));
                }
                _ => {}
            }
        }
    }
    (
        false,
        format!("no answer within {} s", SWAP_TIMEOUT.as_secs()),
    )
}
