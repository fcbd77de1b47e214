//! The iceoryx2 node of a process: configured prefix, dead-node clean-up, no signal handling.
//!
//! - The iceoryx2 configuration starts from iceoryx2's built-in defaults (no file lookup: the
//!   husky TOML is the one source of settings) with `global.prefix = ipc.prefix`, so processes
//!   (and tests) with different prefixes never see each other's services.
//! - Nodes whose process died without cleaning up (SIGKILL, crash, power loss of a container)
//!   leave their resources behind; a new process removes them before it creates its own node,
//!   and says how many it removed. iceoryx2's own silent clean-up on node creation is switched
//!   off so that the count is ours to report.
//! - `SignalHandlingMode::Disabled`, on the node and on every WaitSet ([`create_waitset`]): in
//!   its default mode iceoryx2 checks for SIGINT/SIGTERM inside `Node::wait` and
//!   `WaitSet::wait_and_process*`, and the first check installs iceoryx2's own handlers for them
//!   (and ten other signals), which replace ours: SIGTERM would then only set a flag inside
//!   iceoryx2 and the process would run on. We handle both through
//!   [`crate::install_shutdown_handler`]; `tests/process.rs` shows both behaviours.

use std::fmt;

use iceoryx2::config::Config as IoxConfig;
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use ipc_types::Ipc;

use crate::RuntimeError;

/// What the dead-node scan at start found and did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CleanupReport {
    /// Nodes of live processes.
    pub alive: u64,
    /// Dead nodes whose resources were removed.
    pub removed: u64,
    /// Dead nodes that could not be removed (permissions, another cleaner at work, version).
    pub failed: u64,
    /// Nodes this process may not inspect (another user's).
    pub inaccessible: u64,
    /// Nodes in an inconsistent state (iceoryx2 reports these; they are left alone).
    pub undefined: u64,
}

impl fmt::Display for CleanupReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} dead node(s) removed, {} failed; {} alive, {} inaccessible, {} undefined",
            self.removed, self.failed, self.alive, self.inaccessible, self.undefined
        )
    }
}

/// The iceoryx2 configuration for `config`: iceoryx2 defaults, `global.prefix = ipc.prefix`.
pub fn iceoryx_config(config: &husky_config::Config) -> Result<IoxConfig, RuntimeError> {
    let prefix = &config.ipc.prefix;
    let mut iox = IoxConfig::default();
    iox.global.prefix = FileName::new(prefix.as_bytes()).map_err(|e| RuntimeError::Prefix {
        prefix: prefix.clone(),
        reason: format!("{e:?}"),
    })?;
    // We scan and report dead nodes ourselves in `create_node`.
    iox.global.node.cleanup_dead_nodes_on_creation = false;
    Ok(iox)
}

/// Lists every node under `iox`'s prefix and removes the resources of the dead ones.
/// A failure to list is logged and gives an empty report: it must not stop a process starting.
pub fn cleanup_dead_nodes(iox: &IoxConfig) -> CleanupReport {
    let mut report = CleanupReport::default();
    let listed = Node::<Ipc>::list(iox, |state| {
        match state {
            NodeState::Alive(_) => report.alive += 1,
            NodeState::Dead(dead) => {
                let (name, pid) = match dead.details() {
                    Some(d) => (d.name().to_string(), d.process_id().value().to_string()),
                    None => ("?".to_string(), "?".to_string()),
                };
                match dead.try_remove_stale_resources() {
                    Ok(()) => {
                        report.removed += 1;
                        tracing::info!(node = %name, pid = %pid, "removed the resources of a dead iceoryx2 node");
                    }
                    Err(e) => {
                        report.failed += 1;
                        tracing::warn!(node = %name, pid = %pid, "cannot remove the resources of a dead iceoryx2 node: {e:?}");
                    }
                }
            }
            NodeState::Inaccessible(_) => report.inaccessible += 1,
            NodeState::Undefined(_) => report.undefined += 1,
        }
        CallbackProgression::Continue
    });
    if let Err(e) = listed {
        tracing::warn!("cannot list iceoryx2 nodes to clean up dead ones: {e:?}");
    }
    report
}

/// A WaitSet (lockstep wake-ups) that leaves signal handling to [`crate::install_shutdown_handler`].
pub fn create_waitset() -> Result<WaitSet<Ipc>, RuntimeError> {
    WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| RuntimeError::WaitSet {
            reason: format!("{e:?}"),
        })
}

/// Creates the process's node (after removing dead nodes) under `config.ipc.prefix`.
pub fn create_node(
    config: &husky_config::Config,
    node_name: &str,
) -> Result<Node<Ipc>, RuntimeError> {
    create_node_reporting(config, node_name).map(|(node, _)| node)
}

/// [`create_node`], also returning what the dead-node clean-up did.
pub fn create_node_reporting(
    config: &husky_config::Config,
    node_name: &str,
) -> Result<(Node<Ipc>, CleanupReport), RuntimeError> {
    let iox = iceoryx_config(config)?;
    let name = NodeName::new(node_name).map_err(|e| RuntimeError::NodeName {
        name: node_name.to_string(),
        reason: format!("{e:?}"),
    })?;
    let report = cleanup_dead_nodes(&iox);
    if report.removed > 0 || report.failed > 0 {
        tracing::warn!(prefix = %config.ipc.prefix, "iceoryx2 dead-node clean-up: {report}");
    } else {
        tracing::info!(prefix = %config.ipc.prefix, "iceoryx2 dead-node clean-up: {report}");
    }
    let node = NodeBuilder::new()
        .name(&name)
        .config(&iox)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| RuntimeError::NodeCreate {
            name: node_name.to_string(),
            prefix: config.ipc.prefix.clone(),
            reason: format!("{e:?}"),
        })?;
    // iceoryx2 leaves its per-prefix management segment world-writable (crate::shm docs).
    if let Err(e) = crate::shm::restrict_management_segment(&config.ipc.prefix) {
        tracing::warn!(prefix = %config.ipc.prefix, "cannot make the iceoryx2 management segment owner-only: {e}");
    }
    Ok((node, report))
}
