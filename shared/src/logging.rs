//! `tracing` setup shared by every binary: `RUST_LOG` decides, `info` by default, to stderr.

/// Installs the subscriber. Per-frame events are logged at `trace` only.
pub fn init() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .try_init();
}
