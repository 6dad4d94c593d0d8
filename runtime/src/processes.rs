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
//! [processes.trainer]
//! policy_wait = 120   # seconds the trainer waits for a policy process
//! ```
//!
//! Validated before anything starts; every error names the field.

use fgrl_ipc::protocol::MAX_SLOTS;

/// Most simulators (launched and external) one run can have.
pub const MAX_SEATS: usize = 64;
use crate::config::RunConfig;

use std::time::Duration;

/// The roles a process can have.
pub const ROLES: [&str; 4] = ["sim", "external", "policy", "trainer"];
/// Keys of the `[processes]` table itself (besides the role tables).
pub const SUPERVISOR_KEYS: [&str; 2] = ["max_restarts", "restart_window"];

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
}

impl ProcessGraph {
    /// True when lanes and launched simulators are pinned: `pin` is on and
    /// the policy has a lane for every core (with fewer, pinning would leave
    /// cores unused).
    pub fn pins(&self) -> bool {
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

fn field_name(role: &str, key: &str) -> String {
    if role.is_empty() {
        format!("processes.{key}")
    } else {
        format!("processes.{role}.{key}")
    }
}

fn seconds(
    table: &toml::Table,
    role: &str,
    key: &str,
    default: f64,
    min: f64,
) -> Result<f64, GraphError> {
    let field = field_name(role, key);
    let v = match table.get(key) {
        None => default,
        Some(toml::Value::Integer(i)) => *i as f64,
        Some(toml::Value::Float(f)) => *f,
        Some(other) => {
            return Err(GraphError(format!(
                "{field} must be a number of seconds, not {}",
                other.type_str()
            )))
        }
    };
    if !(v >= min && v.is_finite()) {
        return Err(GraphError(format!(
            "{field} must be at least {min} s (is {v})"
        )));
    }
    Ok(v)
}

fn uint(
    table: &toml::Table,
    role: &str,
    key: &str,
    default: Option<i64>,
) -> Result<usize, GraphError> {
    uint_min(table, role, key, default, 1)
}

fn uint_min(
    table: &toml::Table,
    role: &str,
    key: &str,
    default: Option<i64>,
    min: i64,
) -> Result<usize, GraphError> {
    let field = field_name(role, key);
    let v = match table.get(key) {
        None => default.ok_or_else(|| GraphError(format!("{field} is missing")))?,
        Some(toml::Value::Integer(i)) => *i,
        Some(other) => {
            return Err(GraphError(format!(
                "{field} must be an integer, not {}",
                other.type_str()
            )))
        }
    };
    if v < min {
        return Err(GraphError(format!(
            "{field} must be at least {min} (is {v})"
        )));
    }
    Ok(v as usize)
}

fn known_keys(table: &toml::Table, role: &str, keys: &[&str]) -> Result<(), GraphError> {
    for k in table.keys() {
        if !keys.contains(&k.as_str()) {
            return Err(GraphError(format!(
                "processes.{role}.{k}: unknown key (known: {})",
                keys.join(", ")
            )));
        }
    }
    Ok(())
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

    /// Checks a `[processes]` table.
    pub fn from_table(table: &toml::Table) -> Result<Self, GraphError> {
        let empty = toml::Table::new();
        let mut roles = std::collections::BTreeMap::new();
        for (role, v) in table {
            if SUPERVISOR_KEYS.contains(&role.as_str()) {
                continue;
            }
            if !ROLES.contains(&role.as_str()) {
                return Err(GraphError(format!(
                    "processes.{role}: unknown role (known: {}; settings: {})",
                    ROLES.join(", "),
                    SUPERVISOR_KEYS.join(", ")
                )));
            }
            let t = v.as_table().ok_or_else(|| {
                GraphError(format!(
                    "processes.{role} must be a table ([processes.{role}])"
                ))
            })?;
            roles.insert(role.as_str(), t);
        }
        let sim = roles.get("sim").copied().unwrap_or(&empty);
        let external = roles.get("external").copied().unwrap_or(&empty);
        known_keys(sim, "sim", &["count", "slots", "timeout"])?;
        known_keys(external, "external", &["count", "wait", "command"])?;
        let external_seats = uint_min(external, "external", "count", Some(0), 0)?;
        let simulators = uint_min(sim, "sim", "count", Some(0), 0)?;
        if simulators == 0 && external_seats == 0 {
            return Err(GraphError(
                "processes.sim.count is missing or 0 and there is no processes.external.count: a run needs at least one simulator".into(),
            ));
        }
        let slots = if simulators > 0 {
            uint(sim, "sim", "slots", None)?
        } else {
            uint(sim, "sim", "slots", Some(1))?
        };
        if slots > MAX_SLOTS {
            return Err(GraphError(format!(
                "processes.sim.slots = {slots} exceeds the protocol's {MAX_SLOTS} slots per simulator; add simulator processes instead"
            )));
        }
        let sim_timeout = Duration::from_secs_f64(seconds(sim, "sim", "timeout", 30.0, 0.1)?);
        let wait = seconds(external, "external", "wait", 300.0, 0.0)?;
        let sim_wait = (wait > 0.0).then(|| Duration::from_secs_f64(wait));
        let external_command = match external.get("command") {
            // `--set processes.external.command=none`: the seats stay, for
            // simulators started by hand (a config's command taken off
            // without editing the file).
            None => None,
            Some(toml::Value::String(s)) if s == "none" => None,
            Some(toml::Value::Array(a)) => {
                let words = a
                    .iter()
                    .map(|v| v.as_str().map(str::to_string))
                    .collect::<Option<Vec<_>>>()
                    .filter(|w| !w.is_empty())
                    .ok_or_else(|| {
                        GraphError(
                            "processes.external.command must be a non-empty array of strings, e.g. [\"python3\", \"sim.py\"]".into(),
                        )
                    })?;
                if external_seats == 0 {
                    return Err(GraphError(
                        "processes.external.command is set but processes.external.count is 0"
                            .into(),
                    ));
                }
                Some(words)
            }
            Some(other) => {
                return Err(GraphError(format!(
                    "processes.external.command must be an array of strings, or \"none\" for simulators started by hand, not {}",
                    match other {
                        toml::Value::String(s) => format!("the string {s:?}"),
                        o => o.type_str().to_string(),
                    }
                )))
            }
        };
        if simulators + external_seats > MAX_SEATS {
            return Err(GraphError(format!(
                "processes.sim.count + processes.external.count = {} exceeds {MAX_SEATS} simulators",
                simulators + external_seats
            )));
        }
        let max_restarts = uint_min(table, "", "max_restarts", Some(5), 0)?;
        let restart_window =
            Duration::from_secs_f64(seconds(table, "", "restart_window", 60.0, 1.0)?);
        let policy = roles.get("policy").copied().unwrap_or(&empty);
        known_keys(policy, "policy", &["threads", "pin"])?;
        let policy_threads = uint(policy, "policy", "threads", Some(1))?;
        let pin = match policy.get("pin") {
            None => true,
            Some(toml::Value::Boolean(b)) => *b,
            Some(other) => {
                return Err(GraphError(format!(
                    "processes.policy.pin must be true or false, not {}",
                    other.type_str()
                )))
            }
        };
        let trainer = roles.get("trainer").copied().unwrap_or(&empty);
        known_keys(trainer, "trainer", &["policy_wait"])?;
        let policy_wait =
            Duration::from_secs_f64(seconds(trainer, "trainer", "policy_wait", 120.0, 1.0)?);
        Ok(ProcessGraph {
            simulators,
            slots,
            policy_threads,
            pin,
            sim_timeout,
            external_seats,
            sim_wait,
            external_command,
            max_restarts,
            restart_window,
            policy_wait,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<ProcessGraph, GraphError> {
        let t: toml::Table = text.parse().unwrap();
        ProcessGraph::from_table(t.get("processes").unwrap().as_table().unwrap())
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
