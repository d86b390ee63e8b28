//! SIGINT / SIGTERM handling with signal-hook.
//!
//! iceoryx2 nodes and WaitSets run with `SignalHandlingMode::Disabled`, so the signals reach the
//! handlers installed here and nothing else. A blocking WaitSet wait on the main thread returns
//! `Interrupt` when a signal arrives; loops also attach an interval and check [`Shutdown::requested`].

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// Set once SIGINT or SIGTERM arrived.
#[derive(Clone)]
pub struct Shutdown(Arc<AtomicBool>);

impl Shutdown {
    /// Installs the handlers. Call once, early in `main`.
    pub fn install() -> std::io::Result<Self> {
        let flag = Arc::new(AtomicBool::new(false));
        signal_hook::flag::register(signal_hook::consts::SIGINT, flag.clone())?;
        signal_hook::flag::register(signal_hook::consts::SIGTERM, flag.clone())?;
        Ok(Self(flag))
    }

    /// A flag that no signal sets (tests, offline runs).
    pub fn never() -> Self {
        Self(Arc::new(AtomicBool::new(false)))
    }

    /// Whether a stop was requested.
    pub fn requested(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }

    /// Requests a stop from inside the process (e.g. `--duration` elapsed).
    pub fn request(&self) {
        self.0.store(true, Ordering::Relaxed)
    }
}
