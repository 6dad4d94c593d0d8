//! The `[processes]` table of a run config: the process graph of `fgrl launch`.
//!
//! ```toml
//! [processes]
//! max_restarts = 5      # a process that dies more often than this …
//! restart_window = 60   # … within this many seconds is given up on
//! [processes.sim]
//! count = 2      # simulator processes started by `fgrl launch`
//! slots = 8      # environment slots per simulator
//! timeout = 30   # seconds a simulator may take to answer one action batch
//! [processes.external]
//! count = 1      # seats for simulators started by hand (`--run-id`)
//! wait = 300     # seconds the run waits while no simulator is connected (0: forever)
//! command = ["python3", "my_sim.py"]   # optional: `fgrl launch` starts and supervises it
//!                                      # ("none": as if absent, e.g. `--set processes.external.command=none`)
//! [processes.policy]
//! threads = 1    # lanes of the policy process: lane k serves seats k, k + threads, ...
//! pin = true     # with a lane per core: lane k and its simulators on CPU k
//! batch_queue = 4  # parameter batches that may wait unread on the policy's channel
//! [processes.trainer]
//! policy_wait = 120   # seconds the trainer waits for a policy process
//! ```
//!
//! Validated before anything starts; every error names the field.

use fgrl_ipc::protocol::MAX_SLOTS;

/// Most simulators (launched and external) one run can have.
pub(crate) const MAX_SEATS: usize = 64;
/// Most parameter batches `processes.policy.batch_queue` may let wait.
pub(crate) const MAX_BATCH_QUEUE: usize = 256;
use crate::config::processes::NOT_ARGV;
pub use crate::config::processes::{
    ExternalCommand, ExternalTable, PolicyTable, ProcessesTable, SimTable, TrainerTable,
};
use crate::config::RunConfig;

use std::time::Duration;

/// A validated process graph.
#[derive(Clone, Debug, PartialEq)]
pub struct ProcessGraph {
    /// Simulator processes started by `fgrl launch` (seats `0..simulators`).
    pub simulators: usize,
    /// Environment slots per launched simulator.
    pub slots: usize,
    /// Threads (lanes) of the policy process; lane `k` serves the simulators
    /// of seats `k, k + threads, ...`.
    pub policy_threads: usize,
    /// Pin policy lane `k` and the launched simulators it serves to CPU
    /// `k mod cores` (`processes.policy.pin`, default true; in effect only
    /// with at least as many lanes as cores, see [`ProcessGraph::pins`]).
    pub pin: bool,
    /// How long a simulator may take to answer one action batch.
    pub sim_timeout: Duration,
    /// Seats for simulators started by hand (seats `simulators..simulators + external_seats`).
    pub external_seats: usize,
    /// How long the run waits while no simulator is connected (`None`: forever).
    pub sim_wait: Option<Duration>,
    /// A command `fgrl launch` starts for each external seat, if any.
    pub external_command: Option<Vec<String>>,
    /// Restarts of one process allowed within `restart_window`.
    pub max_restarts: usize,
    /// The window of `max_restarts`.
    pub restart_window: Duration,
    /// How long the trainer waits for a policy process, at start and
    /// whenever it went away (`processes.trainer.policy_wait`, default 120 s).
    pub policy_wait: Duration,
    /// Parameter batches that may wait unread on the policy's `params`
    /// channel (`processes.policy.batch_queue`, default 4): its depth, and
    /// that of the `returns` channel ([`fgrl_ipc::channels::returns_ports`]).
    /// The trainer sends one batch at a time; a worker host of `fgrl
    /// cluster` queues many parts, and `fgrl host` sets this to fit them.
    pub batch_queue: usize,
}

impl ProcessGraph {
    /// True when lanes and launched simulators are pinned: `pin` is on and
    /// the policy has a lane for every core (with fewer, pinning would leave
    /// cores unused).
    pub(crate) fn pins(&self) -> bool {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        self.pin && self.policy_threads >= cores
    }

    /// All seats: launched simulators first, then external ones.
    pub fn seats(&self) -> usize {
        self.simulators + self.external_seats
    }
}

/// A process graph that cannot run; the message names the field.
#[derive(Debug, thiserror::Error)]
#[error("process graph: {0}")]
pub struct GraphError(pub String);

/// `value` (or `default`) as a count of at least `min`; `field` names it.
fn count(value: Option<i64>, field: &str, default: i64, min: i64) -> Result<usize, GraphError> {
    let v = value.unwrap_or(default);
    if v < min {
        return Err(GraphError(format!(
            "{field} must be at least {min} (is {v})"
        )));
    }
    Ok(v as usize)
}

/// `value` (or `default`) seconds, at least `min`; `field` names it.
fn seconds(value: Option<f64>, field: &str, default: f64, min: f64) -> Result<f64, GraphError> {
    let v = value.unwrap_or(default);
    if !(v >= min && v.is_finite()) {
        return Err(GraphError(format!(
            "{field} must be at least {min} s (is {v})"
        )));
    }
    Ok(v)
}

impl ProcessGraph {
    /// Reads and checks the `[processes]` table of a config.
    pub fn from_config(config: &RunConfig) -> Result<Self, GraphError> {
        let table = config.processes.as_ref().ok_or_else(|| {
            GraphError(
                "the config has no [processes] table: set at least processes.sim.count and processes.sim.slots"
                    .into(),
            )
        })?;
        Self::from_table(table)
    }

    /// Checks a `[processes]` table and fills in its defaults.
    pub(crate) fn from_table(table: &ProcessesTable) -> Result<Self, GraphError> {
        let sim = table.sim.clone().unwrap_or_default();
        let external = table.external.clone().unwrap_or_default();
        let policy = table.policy.clone().unwrap_or_default();
        let trainer = table.trainer.clone().unwrap_or_default();
        let external_seats = count(external.count, "processes.external.count", 0, 0)?;
        let simulators = count(sim.count, "processes.sim.count", 0, 0)?;
        if simulators == 0 && external_seats == 0 {
            return Err(GraphError(
                "processes.sim.count is missing or 0 and there is no processes.external.count: a run needs at least one simulator".into(),
            ));
        }
        let slots = match sim.slots {
            None if simulators > 0 => {
                return Err(GraphError("processes.sim.slots is missing".into()))
            }
            slots => count(slots, "processes.sim.slots", 1, 1)?,
        };
        if slots > MAX_SLOTS {
            return Err(GraphError(format!(
                "processes.sim.slots = {slots} exceeds the protocol's {MAX_SLOTS} slots per simulator; add simulator processes instead"
            )));
        }
        let sim_timeout =
            Duration::from_secs_f64(seconds(sim.timeout, "processes.sim.timeout", 30.0, 0.1)?);
        let wait = seconds(external.wait, "processes.external.wait", 300.0, 0.0)?;
        let sim_wait = (wait > 0.0).then(|| Duration::from_secs_f64(wait));
        let external_command = match external.command {
            None | Some(ExternalCommand::ByHand) => None,
            Some(ExternalCommand::Argv(words)) if words.is_empty() => {
                return Err(GraphError(format!("processes.external.command {NOT_ARGV}")))
            }
            Some(ExternalCommand::Argv(_)) if external_seats == 0 => {
                return Err(GraphError(
                    "processes.external.command is set but processes.external.count is 0".into(),
                ))
            }
            Some(ExternalCommand::Argv(words)) => Some(words),
        };
        if simulators + external_seats > MAX_SEATS {
            return Err(GraphError(format!(
                "processes.sim.count + processes.external.count = {} exceeds {MAX_SEATS} simulators",
                simulators + external_seats
            )));
        }
        let max_restarts = count(table.max_restarts, "processes.max_restarts", 5, 0)?;
        let restart_window = Duration::from_secs_f64(seconds(
            table.restart_window,
            "processes.restart_window",
            60.0,
            1.0,
        )?);
        let policy_threads = count(policy.threads, "processes.policy.threads", 1, 1)?;
        let batch_queue = count(
            policy.batch_queue,
            "processes.policy.batch_queue",
            fgrl_ipc::protocol::service::SUBSCRIBER_MAX_BUFFER_SIZE as i64,
            1,
        )?;
        if batch_queue > MAX_BATCH_QUEUE {
            return Err(GraphError(format!(
                "processes.policy.batch_queue = {batch_queue} exceeds {MAX_BATCH_QUEUE}"
            )));
        }
        let policy_wait = Duration::from_secs_f64(seconds(
            trainer.policy_wait,
            "processes.trainer.policy_wait",
            120.0,
            1.0,
        )?);
        Ok(ProcessGraph {
            simulators,
            slots,
            policy_threads,
            pin: policy.pin.unwrap_or(true),
            sim_timeout,
            external_seats,
            sim_wait,
            external_command,
            max_restarts,
            restart_window,
            policy_wait,
            batch_queue,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    /// The table through serde as a config reads it, then the graph's checks.
    fn parse(text: &str) -> Result<ProcessGraph, String> {
        #[derive(Deserialize)]
        struct Config {
            processes: ProcessesTable,
        }
        // As `RunConfig::from_toml_str` reads a config: text to a table, then
        // the table to the typed config.
        let table: toml::Table = text.parse().map_err(|e| format!("{e}"))?;
        let c: Config = toml::Value::Table(table)
            .try_into()
            .map_err(|e: toml::de::Error| crate::config::name_the_key(&e.to_string()))?;
        ProcessGraph::from_table(&c.processes).map_err(|e| e.to_string())
    }

    #[test]
    fn the_policys_batch_queue_defaults_to_the_channel_depth_and_is_bounded() {
        let base = "[processes.sim]\ncount = 1\nslots = 1\n";
        assert_eq!(parse(base).unwrap().batch_queue, 4);
        let deep = parse(&format!("{base}[processes.policy]\nbatch_queue = 40\n")).unwrap();
        assert_eq!(deep.batch_queue, 40);
        for (v, says) in [(0, "at least 1"), (257, "exceeds 256")] {
            let e = parse(&format!("{base}[processes.policy]\nbatch_queue = {v}\n")).unwrap_err();
            assert!(
                e.contains("processes.policy.batch_queue") && e.contains(says),
                "{e}"
            );
        }
    }

    #[test]
    fn an_external_command_of_none_leaves_the_seats_to_simulators_started_by_hand() {
        let base = "[processes.sim]\ncount = 0\n[processes.external]\ncount = 2\n";
        let launched = parse(&format!("{base}command = [\"sim\"]\n")).unwrap();
        assert_eq!(launched.external_command, Some(vec!["sim".to_string()]));
        let by_hand = parse(&format!("{base}command = \"none\"\n")).unwrap();
        assert_eq!(
            (by_hand.external_command, by_hand.external_seats),
            (None, 2)
        );
        let e = parse(&format!("{base}command = \"sim.py\"\n")).unwrap_err();
        assert!(
            e.to_string()
                .contains("or \"none\" for simulators started by hand, not the string \"sim.py\""),
            "{e}"
        );
        let e = parse(&format!("{base}command = []\n")).unwrap_err();
        assert!(e.to_string().contains("non-empty array"), "{e}");
        let t =
            parse("[processes.sim]\ncount = 1\nslots = 1\n[processes.trainer]\npolicy_wait = 5\n");
        assert_eq!(t.unwrap().policy_wait, Duration::from_secs(5));
        let e =
            parse("[processes.sim]\ncount = 1\nslots = 1\n[processes.trainer]\npolicy_wait = 0\n");
        assert!(e
            .unwrap_err()
            .to_string()
            .contains("processes.trainer.policy_wait must be at least 1 s"));
    }

    #[test]
    fn good_graph_with_defaults() {
        let g = parse("[processes.sim]\ncount = 2\nslots = 4\n").unwrap();
        assert_eq!((g.simulators, g.slots, g.policy_threads), (2, 4, 1));
        assert_eq!(g.sim_timeout, Duration::from_secs(30));
        assert_eq!((g.external_seats, g.max_restarts), (0, 5));
        // Pinning is on by default, in effect only with a lane per core.
        assert!(g.pin);
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        assert_eq!(g.pins(), cores == 1);
        let many = format!(
            "[processes.sim]\ncount = 2\nslots = 4\n[processes.policy]\nthreads = {cores}\n"
        );
        assert!(parse(&many).unwrap().pins());
        let off = format!("{many}pin = false\n");
        assert!(!parse(&off).unwrap().pins());
        let g = parse(
            "[processes]\nmax_restarts = 2\n[processes.external]\ncount = 2\nwait = 0\ncommand = [\"sh\", \"x\"]\n",
        )
        .unwrap();
        assert_eq!((g.simulators, g.external_seats, g.seats()), (0, 2, 2));
        assert_eq!(g.sim_wait, None);
        assert_eq!(g.external_command.as_deref().unwrap().len(), 2);
    }

    #[test]
    fn bad_graphs_name_the_field() {
        for (text, field) in [
            ("[processes.policy]\nthreads = 1\n", "processes.sim"),
            (
                "[processes.sim]\ncount = 0\nslots = 4\n",
                "processes.sim.count",
            ),
            (
                "[processes.sim]\ncount = 1\nslots = 4\ntimeout = 0\n",
                "processes.sim.timeout",
            ),
            (
                "[processes.external]\ncount = 1\ncommand = \"sim.py\"\n",
                "processes.external.command",
            ),
            (
                "[processes.sim]\ncount = 1\nslots = 4\n[processes.external]\ncommand = [\"a\"]\n",
                "processes.external.command",
            ),
            (
                "[processes]\nmax_restart = 1\n[processes.sim]\ncount = 1\nslots = 4\n",
                "processes.max_restart",
            ),
            (
                "[processes.sim]\ncount = 1\nslots = 0\n",
                "processes.sim.slots",
            ),
            ("[processes.sim]\ncount = 1\n", "processes.sim.slots"),
            (
                "[processes.sim]\ncount = 1\nslots = 999\n",
                "processes.sim.slots",
            ),
            (
                "[processes.sim]\ncount = 1\nslots = 2\n[processes.gpu]\nx = 1\n",
                "processes.gpu",
            ),
            (
                "[processes.sim]\ncount = 1\nslots = 2\nslot = 3\n",
                "processes.sim.slot",
            ),
            (
                "[processes.sim]\ncount = 1\nslots = 2\n[processes.policy]\nthreads = 0\n",
                "processes.policy.threads",
            ),
            (
                "[processes.sim]\ncount = 1\nslots = 2\n[processes.policy]\npin = 1\n",
                "processes.policy.pin",
            ),
        ] {
            let msg = parse(text).unwrap_err().to_string();
            assert!(msg.contains(field), "{text:?}: {msg}");
        }
    }
}
