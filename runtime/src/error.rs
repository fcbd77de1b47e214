//! The error of this crate: one variant per concern, each naming what failed and with which value.

use ipc_types::ChannelError;

/// Why a runtime facility could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// `ipc.prefix` is not usable as an iceoryx2 file-name prefix.
    #[error("ipc.prefix = {prefix:?}: not a valid iceoryx2 prefix ({reason})")]
    Prefix {
        /// The configured prefix.
        prefix: String,
        /// iceoryx2's reason.
        reason: String,
    },
    /// The node name is not valid for iceoryx2.
    #[error("node name {name:?} is not valid for iceoryx2 ({reason})")]
    NodeName {
        /// The name.
        name: String,
        /// iceoryx2's reason.
        reason: String,
    },
    /// iceoryx2 refused to create the node.
    #[error("cannot create iceoryx2 node {name:?} with prefix {prefix:?}: {reason}")]
    NodeCreate {
        /// The node name.
        name: String,
        /// The prefix.
        prefix: String,
        /// iceoryx2's reason.
        reason: String,
    },
    /// iceoryx2 refused to create a WaitSet.
    #[error("cannot create an iceoryx2 WaitSet: {reason}")]
    WaitSet {
        /// iceoryx2's reason.
        reason: String,
    },
    /// A channel or port could not be opened.
    #[error(transparent)]
    Channel(#[from] ChannelError),
    /// A lockstep event port or the lockstep wait.
    #[error("lockstep: {0}")]
    Lockstep(String),
    /// A cycle period that cannot be scheduled.
    #[error("cycle period {period_ns} ns: must be between 1 ns and 1 h")]
    Period {
        /// The period, ns.
        period_ns: u128,
    },
    /// The SIGINT/SIGTERM handler could not be installed.
    #[error("cannot install the SIGINT/SIGTERM handler: {reason}")]
    Signals {
        /// ctrlc's reason.
        reason: String,
    },
    /// tracing could not be initialised.
    #[error("cannot initialise logging: {reason}")]
    Tracing {
        /// What went wrong.
        reason: String,
    },
    /// A message to the service manager could not be sent.
    #[error("sd_notify to NOTIFY_SOCKET={socket:?} failed: {reason}")]
    Notify {
        /// The socket, as given in NOTIFY_SOCKET.
        socket: String,
        /// The OS error.
        reason: String,
    },
    /// A helper thread could not be started.
    #[error("cannot start thread {name:?}: {reason}")]
    Thread {
        /// Thread name.
        name: String,
        /// The OS error.
        reason: String,
    },
}
