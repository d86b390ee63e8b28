//! Removing the iceoryx2 resources that dead processes left on the bus.
//!
//! A process killed by a signal cannot remove its node; its ports keep their slots in every
//! service it used until another process declares the node dead and cleans up. The supervisor
//! does that (after the crashed child was reaped) before it starts the replacement, so the new
//! process finds free publisher/subscriber slots, and once more after a stop.

use iceoryx2::node::{NodeCleanupFailure, NodeView};
use iceoryx2::prelude::*;

use crate::error::SupervisorError;

/// What one sweep over the nodes of a bus prefix found and did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct NodeSweep {
    /// Nodes whose process is alive.
    pub alive: u32,
    /// Dead nodes whose resources are now gone (by us or by someone else).
    pub removed: u32,
    /// Dead nodes that could not be cleaned (logged at warn).
    pub failed: u32,
    /// Nodes whose state could not be determined (permissions, inconsistent files).
    pub unknown: u32,
}

/// Cleans the stale resources of every dead iceoryx2 node on bus `prefix`.
///
/// Only failures to list the nodes are errors; a dead node that cannot be cleaned is counted in
/// [`NodeSweep::failed`] and logged, since the pipeline can often run on regardless.
pub fn clean_dead_nodes(prefix: &str) -> Result<NodeSweep, SupervisorError> {
    iceoryx2::prelude::set_log_level_from_env_or(LogLevel::Warn);
    let config = exo_shared::bus::config_for(prefix)?;
    let mut sweep = NodeSweep::default();
    Node::<ipc::Service>::list(&config, |state| {
        match state {
            NodeState::Alive(_) => sweep.alive += 1,
            NodeState::Dead(view) => {
                let id = view.id().to_string();
                let who = view.details().as_ref().map_or_else(
                    || "?".to_string(),
                    |d| format!("'{}' pid {}", d.name(), d.process_id()),
                );
                match view.try_remove_stale_resources() {
                    Ok(()) | Err(NodeCleanupFailure::ResourcesAlreadyCleanedUp) => {
                        tracing::info!(node = %id, "removed the resources of dead iceoryx2 node {who}");
                        sweep.removed += 1;
                    }
                    Err(e) => {
                        tracing::warn!(node = %id, "cannot clean dead iceoryx2 node {who}: {e}");
                        sweep.failed += 1;
                    }
                }
            }
            NodeState::Inaccessible(id) | NodeState::Undefined(id) => {
                tracing::debug!(node = %id, "iceoryx2 node in unknown state");
                sweep.unknown += 1;
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| SupervisorError::NodeList {
        prefix: prefix.to_string(),
        detail: e.to_string(),
    })?;
    Ok(sweep)
}

/// Removes the node counter segment iceoryx2 keeps per bus prefix (`/dev/shm/<prefix>…global_mgmt`,
/// see `exo_shared::access`) when no node of the bus is left, alive or dead: what a clean run
/// leaves behind otherwise, one file per prefix. Call it last, after dropping every node of this
/// process. Returns the segments removed; with any node left it removes nothing.
pub fn remove_idle_bus(prefix: &str) -> Result<Vec<std::path::PathBuf>, SupervisorError> {
    let config = exo_shared::bus::config_for(prefix)?;
    let mut nodes = 0usize;
    Node::<ipc::Service>::list(&config, |_| {
        nodes += 1;
        CallbackProgression::Continue
    })
    .map_err(|e| SupervisorError::NodeList {
        prefix: prefix.to_string(),
        detail: e.to_string(),
    })?;
    let mut removed = Vec::new();
    if nodes > 0 {
        return Ok(removed);
    }
    let Ok(dir) = std::fs::read_dir(exo_shared::access::SHM_DIR) else {
        return Ok(removed);
    };
    for entry in dir.flatten() {
        if exo_shared::access::is_global_segment(&entry.file_name().to_string_lossy(), prefix)
            && std::fs::remove_file(entry.path()).is_ok()
        {
            removed.push(entry.path());
        }
    }
    Ok(removed)
}
