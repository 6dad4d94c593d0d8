//! # fgrl-runtime: the `fgrl` command and the loops that wire the roles
//!
//! Owns run configs ([`config`]), episodes ([`rollout`]: sim → policy → sim,
//! per-level returns), the in-process training loop with its run folder
//! ([`train`], [`metrics`]) and the benchmarks ([`bench`]).
//!
//! The runtime is the only crate that knows all others; `sim`, `policy` and
//! `trainer` never see each other except through the message-shaped values
//! passed here (observation and action batches, parameter vectors, returns).

pub mod bench;
pub mod config;
pub mod metrics;
pub mod rollout;
pub mod train;
