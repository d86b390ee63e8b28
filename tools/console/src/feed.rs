//! The bus thread: read-only observers of the pipeline's topics, drained into the display.
//!
//! Observers have their own buffers with safe overflow: when the console falls behind it loses
//! samples (counted as `frames_missed`), the pipeline never waits for it. The thread sleeps on
//! the frames' listener with a timeout, drains every observer, and once a second turns its
//! [`Chain`] (the code `latency-probe` uses) into the latency rows — outside the display lock.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use exo_observe::Chain;
use exo_shared::bus::{Bus, BusError};
use exo_shared::{clock, topics};

use crate::server::Shared;
use crate::state::hop_rows;

/// Wait on the frames' listener at most this long (then the other observers are drained too).
pub const WAIT: Duration = Duration::from_millis(50);

/// The console's connection to the bus.
pub struct Feed {
    _bus: Bus,
    frames: exo_shared::bus::Sub<exo_shared::payload::Frame>,
    predictions: exo_shared::bus::Sub<exo_shared::payload::Prediction>,
    commands: exo_shared::bus::Sub<exo_shared::payload::AssistCommand>,
    events: exo_shared::bus::Sub<exo_shared::payload::ActuatorEvent>,
    control: exo_shared::bus::Sub<exo_shared::payload::Control>,
    chain: Chain,
}

impl Feed {
    /// Joins bus `prefix` as node `exo-console` with an observer per topic.
    pub fn open(prefix: &str) -> Result<Self, BusError> {
        let bus = Bus::open_with_prefix("exo-console", prefix)?;
        Ok(Self {
            frames: bus.observer(&topics::FRAMES, 128)?,
            predictions: bus.observer(&topics::PREDICTIONS, 128)?,
            commands: bus.observer(&topics::COMMANDS, 64)?,
            events: bus.observer(&topics::ACTUATOR_EVENTS, 256)?,
            // The latest control state at once (the service keeps one for late joiners).
            control: bus.subscriber_with_history(&topics::CONTROL, 1)?,
            _bus: bus,
            chain: Chain::new(),
        })
    }

    /// Drains every observer into the display and the chain.
    pub fn drain(&mut self, shared: &Shared) -> Result<(), BusError> {
        let now = clock::now_ns();
        let chain = &mut self.chain;
        let mut d = shared.display();
        self.frames.drain(|f| {
            chain.frame(f);
            d.on_frame(f);
        })?;
        self.predictions.drain(|p| {
            chain.prediction(p);
            d.on_prediction(p, now);
        })?;
        self.commands.drain(|c| {
            chain.command(c);
            d.on_command(c);
        })?;
        self.events.drain(|e| {
            chain.actuator_event(e);
            d.on_event(e);
        })?;
        self.control.drain(|c| d.on_control(c))?;
        Ok(())
    }

    /// Runs until `shared.stop`: wait, drain, and once a second the latency rows.
    pub fn run(mut self, shared: Arc<Shared>, margin_ns: u64) -> Result<(), BusError> {
        let mut next_latency = clock::now_ns() + 1_000_000_000;
        while !shared.stop.load(Ordering::Relaxed) {
            self.frames.wait(WAIT)?;
            self.drain(&shared)?;
            let now = clock::now_ns();
            if now >= next_latency {
                next_latency = now + 1_000_000_000;
                let rows = hop_rows(&mut self.chain);
                let rec = self.chain.recommended_horizon(margin_ns);
                let counts = self.chain.counts;
                shared.display().set_latency(rows, rec, counts, now);
            }
        }
        Ok(())
    }
}
