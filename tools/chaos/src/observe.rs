//! The run's four read-only observers (frames, predictions, commands, actuator events), drained
//! into the [`Ledger`] on their own thread.
//!
//! The chaos loop makes blocking requests to the supervisor (status, e-stop, swaps: up to the
//! client's 1.5 s timeout each) and restarts it; with the observers drained in that loop, a
//! stall longer than a buffer (the frames' 128 = 1.28 s, the predictions' 128 ≈ 0.4 s with
//! three predictors) lost samples under load, and the ledger then judged an assist by a frame
//! or a prediction it had not seen. On their own thread the observers only wait for the
//! ledger's lock, which the loop holds for one call at a time.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, mpsc};
use std::thread::JoinHandle;
use std::time::Duration;

use anyhow::{Context, Result, anyhow};
use exo_shared::bus::{Bus, BusError};
use exo_shared::payload::{ActuatorEvent, AssistCommand, Frame, Prediction};
use exo_shared::topics;

use crate::ledger::Ledger;

/// The ledger, shared by the chaos loop and the observer thread.
#[derive(Clone, Default)]
pub struct SharedLedger(Arc<Mutex<Ledger>>);

impl SharedLedger {
    /// The ledger for one call; a panic of the other thread does not hide what it recorded.
    pub fn lock(&self) -> MutexGuard<'_, Ledger> {
        self.0.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// The observer thread.
pub struct Observers {
    stop: Arc<AtomicBool>,
    thread: JoinHandle<Result<(), BusError>>,
}

impl Observers {
    /// Opens the observers on bus `prefix` (returns once they are open, so nothing published
    /// after this is missed) and drains them into `ledger` until [`finish`](Self::finish).
    pub fn start(prefix: &str, ledger: SharedLedger) -> Result<Self> {
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = mpsc::channel::<Result<(), String>>();
        let prefix = prefix.to_string();
        let stop_t = Arc::clone(&stop);
        let thread = std::thread::Builder::new()
            .name("observe".into())
            .spawn(move || {
                let open = || -> Result<_, BusError> {
                    let bus = Bus::open_with_prefix("exo-chaos", &prefix)?;
                    let frames = bus.observer(&topics::FRAMES, 128)?;
                    let predictions = bus.observer(&topics::PREDICTIONS, 128)?;
                    let commands = bus.observer(&topics::COMMANDS, 64)?;
                    let events = bus.observer(&topics::ACTUATOR_EVENTS, 256)?;
                    Ok((bus, frames, predictions, commands, events))
                };
                let (bus, frames, predictions, commands, events) = match open() {
                    Ok(p) => {
                        let _ = ready_tx.send(Ok(()));
                        p
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e.to_string()));
                        return Err(e);
                    }
                };
                let drain = || -> Result<(), BusError> {
                    let mut l = ledger.lock();
                    frames.drain(|f: &Frame| l.frame(f))?;
                    predictions.drain(|p: &Prediction| l.prediction(p))?;
                    events.drain(|e: &ActuatorEvent| l.event(e))?;
                    commands.drain(|c: &AssistCommand| l.command(c))?;
                    Ok(())
                };
                while !stop_t.load(Ordering::Relaxed) {
                    frames.wait(Duration::from_millis(20))?;
                    drain()?;
                }
                // What was in flight when the run ended.
                drain()?;
                // The node last; then nothing of ours is left on the bus.
                drop((frames, predictions, commands, events, bus));
                Ok(())
            })
            .context("starting the observer thread")?;
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(Self { stop, thread }),
            Ok(Err(e)) => Err(anyhow!("opening the observers: {e}")),
            Err(_) => Err(anyhow!(
                "the observer thread ended before opening its ports"
            )),
        }
    }

    /// Drains what is still in flight, closes the observers and their node.
    pub fn finish(self) -> Result<()> {
        self.stop.store(true, Ordering::Relaxed);
        match self.thread.join() {
            Ok(r) => r.context("observing the bus"),
            Err(_) => Err(anyhow!("the observer thread panicked")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bytemuck::Zeroable;

    #[test]
    fn frames_published_while_the_chaos_loop_blocked_on_the_supervisor_were_lost_by_its_observers()
    {
        // Regression: the loop drained the observers itself, so a blocking supervisor request
        // longer than a buffer lost frames, and an assist from one was judged "no such frame
        // was published". Here the test thread blocks (publishing) for far longer than the
        // frames observer's 128 samples take, and drains nothing itself.
        let prefix = format!("c{:06x}obs_", std::process::id() & 0xff_ffff);
        let ledger = SharedLedger::default();
        let obs = Observers::start(&prefix, ledger.clone()).unwrap();
        let bus = Bus::open_with_prefix("chaos-test", &prefix).unwrap();
        let publ = bus.publisher(&topics::FRAMES).unwrap();
        for i in 1..=400u64 {
            let mut f = Frame::zeroed();
            f.index = i;
            f.t_frame_ns = i * 10_000_000;
            publ.send_stamped(f, |f, t| f.t_pub_ns = t).unwrap();
            std::thread::sleep(Duration::from_micros(500));
        }
        std::thread::sleep(Duration::from_millis(50));
        obs.finish().unwrap();
        drop((publ, bus));
        let _ = exo_supervisor::nodes::remove_idle_bus(&prefix);
        assert_eq!(ledger.lock().frames_seen(), 400);
    }
}
