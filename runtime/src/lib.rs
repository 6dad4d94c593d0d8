//! # fgrl-runtime: the `fgrl` command and the loops that wire the roles
//!
//! Owns run configs ([`config`]), episodes ([`rollout`]: sim → policy → sim,
//! per-level returns), the in-process training loop with its run folder
//! ([`train`], [`metrics`]), evaluation trajectories ([`trajectory`]) and the
//! benchmarks ([`bench`](mod@bench), [`bench_mujoco`], [`bench_runtime`],
//! [`bench_faults`]). The multi-process runtime is [`ipc`] (the shared-memory
//! data plane and the wire protocol), [`roles`] (the simulator, policy and
//! trainer processes), [`launch`] (the supervisor) and [`sim_client`] (the
//! simulator side of the protocol, for external simulators in Rust too, with
//! [`external`] for the agent they declare). The cargo feature `mujoco`
//! (default) adds the modular MuJoCo environments (`env.kind = "mujoco"`).
//!
//! The runtime is the only crate that knows all others; `sim`, `policy` and
//! `trainer` never see each other except through the message-shaped values
//! passed here (observation and action batches, parameter vectors, returns).

pub mod analyse;
pub mod bench;
pub mod bench_faults;
pub mod bench_mujoco;
pub mod bench_runtime;
pub mod cli;
pub mod config;
pub mod external;
pub mod ipc;
pub mod launch;
pub mod metrics;
pub mod profile;
#[cfg(feature = "mujoco")]
pub mod render;
pub mod report;
pub mod roles;
pub mod rollout;
pub mod sensitivity;
pub mod sim_client;
pub mod sweep;
pub mod tensorboard;
pub mod train;
pub mod trajectory;
