//! The channel names of a run (service names `fgrl/<run id>/<channel>`,
//! see [`crate::plane::RunNode`]) and how many ports each has room for.
//! `docs/protocol.md` lists the same table.

use std::time::Duration;

use crate::plane::Ports;
use crate::protocol::JOIN_PORTS;

/// simulators → policy: join requests.
pub const JOIN: &str = "join";
/// policy → simulators: answers to join requests.
pub const REPLY: &str = "join/reply";
/// trainer → policy: parameter batches.
pub const PARAMS: &str = "params";
/// policy → trainer: returns and hellos.
pub const RETURNS: &str = "returns";

/// How often a simulator repeats its join request until answered.
pub const JOIN_RESEND: Duration = Duration::from_millis(250);

/// Ports of the `join` channel (many simulators, one policy).
pub const JOIN_CHANNEL_PORTS: Ports = Ports {
    senders: JOIN_PORTS,
    receivers: 1,
    depth: crate::protocol::service::SUBSCRIBER_MAX_BUFFER_SIZE,
};
/// Ports of the `join/reply` channel (one policy, many simulators).
pub const REPLY_CHANNEL_PORTS: Ports = Ports {
    senders: 1,
    receivers: JOIN_PORTS,
    depth: crate::protocol::service::SUBSCRIBER_MAX_BUFFER_SIZE,
};

/// Name of a session channel (`"obs"` or `"act"`) of a seat:
/// `sim<seat>/<session as 16 hex digits>/<what>`.
pub fn session(seat: u32, session: u64, what: &str) -> String {
    format!("sim{seat}/{session:016x}/{what}")
}

/// The channel that wakes lane `k` of the policy process of session
/// `policy_session` (internal to that process).
pub fn policy_lane(policy_session: u64, k: usize) -> String {
    format!("policy/{policy_session:016x}/lane{k}")
}

/// The channel the lanes of a policy process wake its control thread on.
pub fn policy_control(policy_session: u64) -> String {
    format!("policy/{policy_session:016x}/control")
}

/// Ports of the `params` channel of a policy that may hold `queue` batches
/// (`processes.policy.batch_queue`): the trainer side (or a worker host's
/// worker, which queues a generation's parts there) may send that many
/// before the policy reads one.
pub const fn params_ports(queue: usize) -> Ports {
    Ports::one_to_one_deep(queue)
}

/// Ports of the `returns` channel of a policy that may hold `queue`
/// batches: a hello for each batch it takes and returns for each it
/// finishes, and room for the liveness hellos in between.
pub const fn returns_ports(queue: usize) -> Ports {
    Ports::one_to_one_deep(2 * queue + 8)
}
