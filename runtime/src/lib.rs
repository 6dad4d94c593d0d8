//! # fgrl-runtime: the `fgrl` command and the loops that wire the roles
//!
//! Owns run configs ([`config`], [`external`] for simulators outside fgrl,
//! [`processes`] for the process graph of `fgrl launch`), episodes
//! ([`rollout`]: sim → policy → sim, per-level returns), the in-process
//! training loop with its run folder ([`train`], [`metrics`],
//! [`tensorboard`]), evaluation trajectories ([`trajectory`]), sweeps
//! ([`sweep`]), reports and figures ([`report`], [`analyse`], `render`,
//! [`sensitivity`]), the
//! benchmarks ([`bench`](mod@bench)), the role processes of the multi-process
//! runtime ([`roles`]: simulator, policy, trainer), the supervisor
//! ([`launch`]), worker hosts over zenoh ([`cluster`]), its command line
//! ([`cli`]), the latency report ([`profile`]), logs and events
//! ([`logging`]) and the exit codes ([`exit`]). The wire protocol, the
//! shared-memory data plane and the simulator side are the `fgrl-ipc` crate.
//! The cargo feature `mujoco` (default) adds the modular MuJoCo environments
//! (`env.kind = "mujoco"`).
//!
//! The runtime is the only crate that knows all others. `trainer` sees
//! neither environments nor models; `policy` sees environments only through
//! `fgrl_sim::EnvSpec` (the agent graph and the sizes it builds models for),
//! never an environment's dynamics; `sim` sees neither. What passes between
//! them here is message-shaped: observation and action batches, parameter
//! vectors, returns.

pub mod analyse;
pub mod bench;
pub mod cli;
pub mod cluster;
pub mod config;
pub mod exit;
pub mod external;
#[cfg(feature = "mujoco")]
pub mod gait;
pub mod launch;
pub mod logging;
pub mod metrics;
pub mod processes;
pub mod profile;
#[cfg(feature = "mujoco")]
pub mod reach;
#[cfg(feature = "mujoco")]
pub mod render;
pub mod report;
pub mod roles;
pub mod rollout;
pub mod run_folder;
pub mod sensitivity;
pub mod signal;
pub mod sweep;
pub mod tensorboard;
pub mod train;
pub mod trajectory;
