//! # fgrl-ipc: the multi-process protocol of fgrl, without fgrl's training
//!
//! Owns everything two processes of a run must agree on, and the code that
//! speaks it:
//! * [`protocol`]: the wire types (`#[repr(C)]` headers and payload rows),
//!   the protocol version and the layout fingerprint, the job → (parameter
//!   set, episode, seed) mapping of a parameter batch;
//! * [`seeds`]: the episode seed rules (the in-process trainer uses the same);
//! * [`channels`]: the channel names of a run and their port counts;
//! * [`agent`]: the agent a simulator declares when it joins, its codec and
//!   its check against the run's;
//! * [`plane`]: the iceoryx2 data plane ([`RunNode`], [`Sender`],
//!   [`Receiver`], [`Waiter`]);
//! * [`profiler`]: the latency recorder every process keeps;
//! * [`client`]: the simulator side ([`client::serve`]), for `fgrl sim` and
//!   for simulators written in Rust outside fgrl.
//!
//! It reports what happens to a session (a policy gone, a refused join)
//! through `tracing` events with an `event` field; a simulator binary
//! installs a subscriber to see them (the example simulator prints them).
//!
//! Must not touch: policies, optimisers, run configs, run folders (beyond a
//! process's own profile file). It knows environments only through
//! [`fgrl_sim::Env`] and [`fgrl_sim::EnvSpec`], so a simulator built on it
//! depends on this crate and `fgrl-sim` alone (no MuJoCo unless it asks).

pub mod agent;
pub mod channels;
pub mod client;
pub mod plane;
pub mod profiler;
pub mod protocol;
pub mod seeds;

pub use plane::{
    check_run_id, cleanup_dead_nodes, count_nodes, reap_dead_nodes, remove_run_files, run_config,
    woken, Element, Header, IpcError, Ports, Received, Receiver, RunNode, Sender, Svc, Waiter,
    Wake, Wakeup, LIVENESS_TICK,
};
