//! Errors of the benchmark library.

use exo_shared::bus::BusError;

/// A measurement that could not be carried out.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error("{what}: {error}")]
    Io { what: String, error: std::io::Error },
    #[error(transparent)]
    Proc(#[from] crate::sys::ProcError),
    #[error(transparent)]
    Supervisor(#[from] exo_supervisor::SupervisorError),
    #[error(transparent)]
    Pipeline(#[from] exo_supervisor::PipelineError),
    #[error("the {mech} peer process {detail}")]
    Peer { mech: &'static str, detail: String },
    #[error("{what}: {detail}")]
    Failed { what: String, detail: String },
    #[error("interrupted (SIGINT/SIGTERM)")]
    Interrupted,
}

impl BenchError {
    /// An I/O error with what was being done.
    pub fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> BenchError {
        let what = what.into();
        move |error| BenchError::Io { what, error }
    }
}
