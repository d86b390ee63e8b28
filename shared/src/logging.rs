//! `tracing` setup shared by every binary: `RUST_LOG` decides, `info` by default, to stderr.

/// Installs the subscriber. Per-frame events are logged at `trace` only. Every binary calls this
/// first, so it also restricts the umask ([`crate::access::restrict_umask`]): nothing the
/// process creates is accessible by other users.
pub fn init() {
    crate::access::restrict_umask();
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .try_init();
}
