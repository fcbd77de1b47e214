//! Service names and quality of service of every channel, opened the same way by every process.
//!
//! iceoryx2 refuses to open a service whose settings are incompatible with the ones it was
//! created with, so every process goes through these functions and nothing else.
//!
//! QoS, for every publish-subscribe channel:
//! - `max_publishers(1)`: a second plant, controller or driver cannot publish; its publisher is
//!   refused at creation (docs/architecture.md, "two plants are impossible by construction"). The
//!   exceptions are the command channels of people: the safety channel
//!   ([`MAX_SAFETY_PUBLISHERS`]) and the operator channel ([`MAX_OPERATOR_PUBLISHERS`]).
//! - `history_size(1)`: a late subscriber gets the newest sample at once.
//! - `subscriber_max_buffer_size(SUBSCRIBER_MAX_BUFFER)`: room for the recorder, which drains a
//!   2 kHz channel at a lower rate; real-time subscribers ask for [`REALTIME_BUFFER`] and take the
//!   newest sample each tick. Overflow is safe (the oldest sample is dropped, nobody blocks).

use core::fmt;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;

use crate::messages::*;

/// The iceoryx2 service flavour every process uses (inter-process, single-threaded ports).
pub type Ipc = ipc::Service;
/// A publish-subscribe service of message `T`.
pub type Channel<T> = iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, T, ()>;
/// A publisher of message `T`.
pub type Pub<T> = Publisher<Ipc, T, ()>;
/// A subscriber of message `T`.
pub type Sub<T> = Subscriber<Ipc, T, ()>;
/// An event service (lockstep wake-ups).
pub type EventChannel = iceoryx2::service::port_factory::event::PortFactory<Ipc>;
/// An event notifier.
pub type Notify = Notifier<Ipc>;
/// An event listener.
pub type Listen = Listener<Ipc>;

/// Subscribers per channel (controller, recorder, `husky top`, tests, spares).
pub const MAX_SUBSCRIBERS: usize = 8;
/// Nodes per service.
pub const MAX_NODES: usize = 16;
/// Largest subscriber buffer a channel offers (the recorder's).
pub const SUBSCRIBER_MAX_BUFFER: usize = 1024;
/// Buffer a real-time subscriber asks for: it drains to the newest sample every tick.
pub const REALTIME_BUFFER: usize = 4;
/// Samples a publisher may hold loaned at once.
pub const MAX_LOANED: usize = 2;

/// Publishers of the safety channel `husky/cmd/safety` (every process and a few operators may
/// publish an e-stop; every other channel has one publisher).
pub const MAX_SAFETY_PUBLISHERS: usize = 8;

/// Publishers of the operator channel `husky/cmd/operator`: `husky run`'s scenario and a few
/// `husky cmd` at once (each `husky cmd` holds its publisher until the controller has read it).
pub const MAX_OPERATOR_PUBLISHERS: usize = 8;

/// Lockstep: how many JointState ticks a plant may run ahead of the recorder's
/// [`RecordProgress`] before it waits (half of [`SUBSCRIBER_MAX_BUFFER`]: the recorder's
/// buffers then never overflow).
pub const RECORD_LAG_TICKS: u64 = (SUBSCRIBER_MAX_BUFFER / 2) as u64;

/// Lockstep: the plant has published state k (event service name).
pub const LOCKSTEP_STATE_EVENT: &str = "husky/lockstep/state";
/// Lockstep: the controller has published command k (event service name).
pub const LOCKSTEP_COMMAND_EVENT: &str = "husky/lockstep/command";

/// Failure to open a channel or a port, naming the service.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ChannelError {
    /// The service name is not valid for iceoryx2.
    Name {
        /// The name.
        service: String,
        /// iceoryx2's reason.
        reason: String,
    },
    /// The service could not be opened or created (incompatible QoS, type, resources).
    Open {
        /// The name.
        service: String,
        /// iceoryx2's reason.
        reason: String,
    },
    /// A port could not be created.
    Port {
        /// The name.
        service: String,
        /// Which port.
        port: &'static str,
        /// iceoryx2's reason.
        reason: String,
    },
    /// The channel already has its one publisher: another process owns it.
    PublisherTaken {
        /// The name.
        service: String,
    },
}

impl fmt::Display for ChannelError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Name { service, reason } => {
                write!(f, "invalid service name {service:?}: {reason}")
            }
            Self::Open { service, reason } => write!(f, "cannot open service {service}: {reason}"),
            Self::Port {
                service,
                port,
                reason,
            } => write!(f, "cannot create {port} on {service}: {reason}"),
            Self::PublisherTaken { service } => write!(
                f,
                "{service} already has a publisher (another process publishes it; only one may)"
            ),
        }
    }
}

impl std::error::Error for ChannelError {}

fn service_name(name: &str) -> Result<ServiceName, ChannelError> {
    ServiceName::new(name).map_err(|e| ChannelError::Name {
        service: name.to_string(),
        reason: format!("{e:?}"),
    })
}

/// Opens (or creates) the publish-subscribe channel `name` carrying `T` with the project's QoS.
pub fn open_channel_named<T: Message>(
    node: &Node<Ipc>,
    name: &str,
) -> Result<Channel<T>, ChannelError> {
    open_with_publishers::<T>(node, name, 1)
}

/// Opens (or creates) channel `name` of `T` with the QoS its owners give it (the safety
/// channel's [`MAX_SAFETY_PUBLISHERS`], the operator channel's [`MAX_OPERATOR_PUBLISHERS`],
/// one publisher elsewhere): for a process that only listens to every channel (the recorder).
/// A listener that opened a channel with another publisher count first would lock its owners
/// out (iceoryx2 refuses to open a service with a different QoS).
pub fn open_channel_as_owned<T: Message>(
    node: &Node<Ipc>,
    name: &str,
) -> Result<Channel<T>, ChannelError> {
    let max = if name == SafetyCommand::SERVICE {
        MAX_SAFETY_PUBLISHERS
    } else if name == OperatorCommand::SERVICE {
        MAX_OPERATOR_PUBLISHERS
    } else if name == LogRecord::SERVICE {
        MAX_LOG_PUBLISHERS
    } else {
        1
    };
    open_with_publishers::<T>(node, name, max)
}

fn open_with_publishers<T: Message>(
    node: &Node<Ipc>,
    name: &str,
    max_publishers: usize,
) -> Result<Channel<T>, ChannelError> {
    node.service_builder(&service_name(name)?)
        .publish_subscribe::<T>()
        .max_publishers(max_publishers)
        .max_subscribers(MAX_SUBSCRIBERS)
        .max_nodes(MAX_NODES)
        .history_size(1)
        .subscriber_max_buffer_size(SUBSCRIBER_MAX_BUFFER)
        .subscriber_max_borrowed_samples(2)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| ChannelError::Open {
            service: name.to_string(),
            reason: format!("{e:?}"),
        })
}

/// Opens the channel of message `T` under its fixed name ([`Message::SERVICE`]).
pub fn open_channel<T: Message>(node: &Node<Ipc>) -> Result<Channel<T>, ChannelError> {
    open_channel_named::<T>(node, T::SERVICE)
}

/// The service name of a node's status channel, `husky/status/<node>`.
pub fn status_service_name(node_name: &str) -> String {
    format!("{}{}", NodeStatus::SERVICE, node_name)
}

/// `husky/plant/joint_state`.
pub fn joint_state(node: &Node<Ipc>) -> Result<Channel<JointState>, ChannelError> {
    open_channel(node)
}
/// `husky/plant/body_state`.
pub fn body_state(node: &Node<Ipc>) -> Result<Channel<BodyState>, ChannelError> {
    open_channel(node)
}
/// `husky/cmd/joints`.
pub fn joint_command(node: &Node<Ipc>) -> Result<Channel<JointCommand>, ChannelError> {
    open_channel(node)
}
/// `husky/cmd/thrust`.
pub fn thrust_command(node: &Node<Ipc>) -> Result<Channel<ThrustCommand>, ChannelError> {
    open_channel(node)
}
/// `husky/cmd/operator`: up to [`MAX_OPERATOR_PUBLISHERS`] publishers (operators are not
/// plants: a second one is not a conflict). The controller reads every sample in order.
pub fn operator_command(node: &Node<Ipc>) -> Result<Channel<OperatorCommand>, ChannelError> {
    open_with_publishers::<OperatorCommand>(node, OperatorCommand::SERVICE, MAX_OPERATOR_PUBLISHERS)
}
/// `husky/est/grf`.
pub fn grf_estimate(node: &Node<Ipc>) -> Result<Channel<GrfEstimate>, ChannelError> {
    open_channel(node)
}
/// `husky/telemetry/controller`.
pub fn controller_telemetry(
    node: &Node<Ipc>,
) -> Result<Channel<ControllerTelemetry>, ChannelError> {
    open_channel(node)
}
/// `husky/sim/truth`.
pub fn sim_truth(node: &Node<Ipc>) -> Result<Channel<SimTruth>, ChannelError> {
    open_channel(node)
}
/// `husky/cmd/safety`: e-stop, clear, fault reset. Unlike every other channel it takes up to
/// [`MAX_SAFETY_PUBLISHERS`] publishers. Its receivers read every sample in order with
/// [`drain_safety`], never only the newest, and treat a malformed one as an e-stop.
pub fn safety_command(node: &Node<Ipc>) -> Result<Channel<SafetyCommand>, ChannelError> {
    open_with_publishers::<SafetyCommand>(node, SafetyCommand::SERVICE, MAX_SAFETY_PUBLISHERS)
}
/// `husky/log`: every process's log lines; up to [`MAX_LOG_PUBLISHERS`] publishers (one per
/// process). Nothing in a tick reads or writes it.
pub fn log_record(node: &Node<Ipc>) -> Result<Channel<LogRecord>, ChannelError> {
    open_with_publishers::<LogRecord>(node, LogRecord::SERVICE, MAX_LOG_PUBLISHERS)
}
/// `husky/record/progress`: the recorder's [`RecordProgress`].
pub fn record_progress(node: &Node<Ipc>) -> Result<Channel<RecordProgress>, ChannelError> {
    open_channel(node)
}
/// `husky/status/<node_name>`.
pub fn node_status(node: &Node<Ipc>, node_name: &str) -> Result<Channel<NodeStatus>, ChannelError> {
    open_channel_named::<NodeStatus>(node, &status_service_name(node_name))
}

/// Opens (or creates) a lockstep event service.
pub fn lockstep_event(node: &Node<Ipc>, name: &str) -> Result<EventChannel, ChannelError> {
    node.service_builder(&service_name(name)?)
        .event()
        .max_notifiers(4)
        .max_listeners(4)
        .max_nodes(MAX_NODES)
        .open_or_create()
        .map_err(|e| ChannelError::Open {
            service: name.to_string(),
            reason: format!("{e:?}"),
        })
}

/// The lockstep ports of one side: it waits on `listener` and wakes the other side with `notifier`.
#[derive(Debug)]
pub struct LockstepPorts {
    /// Wakes when the other side has published.
    pub listener: Listen,
    /// Wakes the other side after this side has published.
    pub notifier: Notify,
}

/// Opens both lockstep event services and the ports of one side: the plant listens on
/// [`LOCKSTEP_COMMAND_EVENT`] and notifies on [`LOCKSTEP_STATE_EVENT`], the controller the reverse.
pub fn lockstep_ports(
    node: &Node<Ipc>,
    listen_on: &str,
    notify_on: &str,
) -> Result<LockstepPorts, ChannelError> {
    // Both sides open the services in the same order.
    let state = lockstep_event(node, LOCKSTEP_STATE_EVENT)?;
    let command = lockstep_event(node, LOCKSTEP_COMMAND_EVENT)?;
    let pick = |name: &str| {
        if name == LOCKSTEP_STATE_EVENT {
            &state
        } else {
            &command
        }
    };
    let port_err = |service: &str, port: &'static str, e: String| ChannelError::Port {
        service: service.to_string(),
        port,
        reason: e,
    };
    let listener = pick(listen_on)
        .listener_builder()
        .create()
        .map_err(|e| port_err(listen_on, "listener", format!("{e:?}")))?;
    let notifier = pick(notify_on)
        .notifier_builder()
        .create()
        .map_err(|e| port_err(notify_on, "notifier", format!("{e:?}")))?;
    Ok(LockstepPorts { listener, notifier })
}

/// Creates the one publisher of a channel. A second one anywhere is refused with
/// [`ChannelError::PublisherTaken`].
pub fn publisher<T: Message>(channel: &Channel<T>) -> Result<Pub<T>, ChannelError> {
    channel
        .publisher_builder()
        .max_loaned_samples(MAX_LOANED)
        .create()
        .map_err(|e| {
            let service = channel.name().to_string();
            match e {
                iceoryx2::port::publisher::PublisherCreateError::ExceedsMaxSupportedPublishers => {
                    ChannelError::PublisherTaken { service }
                }
                other => ChannelError::Port {
                    service,
                    port: "publisher",
                    reason: format!("{other:?}"),
                },
            }
        })
}

/// Creates a subscriber with room for `buffer` samples (at most [`SUBSCRIBER_MAX_BUFFER`]).
pub fn subscriber<T: Message>(channel: &Channel<T>, buffer: usize) -> Result<Sub<T>, ChannelError> {
    channel
        .subscriber_builder()
        .buffer_size(buffer.clamp(1, SUBSCRIBER_MAX_BUFFER))
        .create()
        .map_err(|e| ChannelError::Port {
            service: channel.name().to_string(),
            port: "subscriber",
            reason: format!("{e:?}"),
        })
}

/// Sends a copy of `msg`. Allocation-free (the sample lives in shared memory).
pub fn send<T: Message>(publisher: &Pub<T>, msg: &T) -> Result<(), ChannelError> {
    let sample = publisher.loan_uninit().map_err(|e| ChannelError::Port {
        service: String::new(),
        port: "publisher loan",
        reason: format!("{e:?}"),
    })?;
    let sample = sample.write_payload(*msg);
    sample.send().map_err(|e| ChannelError::Port {
        service: String::new(),
        port: "publisher send",
        reason: format!("{e:?}"),
    })?;
    Ok(())
}

/// Outcome of draining a subscriber to its newest sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Drained {
    /// Samples received (valid or not).
    pub received: u32,
    /// Samples that failed validation (dropped).
    pub rejected: u32,
}

/// Takes every pending sample, validates each, and keeps the newest valid one in `newest`.
/// Returns the counts and the last validation error, if any. Allocation-free on success.
pub fn drain_newest<T: Message>(
    sub: &Sub<T>,
    newest: &mut Option<T>,
) -> (Drained, Option<crate::ValidationError>) {
    let mut d = Drained::default();
    let mut last_err = None;
    // A receive error (the publisher died mid-send) only means no more samples now.
    while let Ok(Some(sample)) = sub.receive() {
        d.received += 1;
        let msg: T = *sample.payload();
        match msg.validate() {
            Ok(()) => *newest = Some(msg),
            Err(e) => {
                d.rejected += 1;
                last_err = Some(e);
            }
        }
    }
    (d, last_err)
}

/// Applies every pending safety sample to `latch`, in order of arrival (validation failures
/// included: they read as e-stops). Returns how many were received. Allocation-free.
pub fn drain_safety(sub: &Sub<SafetyCommand>, latch: &mut EStopLatch) -> u32 {
    let mut n = 0;
    while let Ok(Some(sample)) = sub.receive() {
        n += 1;
        let msg: SafetyCommand = *sample.payload();
        latch.apply(&msg);
    }
    n
}
