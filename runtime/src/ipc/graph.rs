//! The `[processes]` table of a run config: the process graph of `fgrl launch`.
//!
//! ```toml
//! [processes.sim]
//! count = 2      # simulator processes
//! slots = 8      # environment slots per simulator
//! [processes.policy]
//! threads = 1    # threads of the policy process
//! [processes.trainer]
//! ```
//!
//! Validated before anything starts; every error names the field.

use super::protocol::MAX_SLOTS;
use crate::config::RunConfig;

/// The roles a process can have.
pub const ROLES: [&str; 3] = ["sim", "policy", "trainer"];

/// A validated process graph.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ProcessGraph {
    /// Simulator processes.
    pub simulators: usize,
    /// Environment slots per simulator.
    pub slots: usize,
    /// Threads of the policy process.
    pub policy_threads: usize,
}

/// A process graph that cannot run; the message names the field.
#[derive(Debug, thiserror::Error)]
#[error("process graph: {0}")]
pub struct GraphError(pub String);

fn uint(
    table: &toml::Table,
    role: &str,
    key: &str,
    default: Option<i64>,
) -> Result<usize, GraphError> {
    let field = format!("processes.{role}.{key}");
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
    if v < 1 {
        return Err(GraphError(format!("{field} must be at least 1 (is {v})")));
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
            if !ROLES.contains(&role.as_str()) {
                return Err(GraphError(format!(
                    "processes.{role}: unknown role (known: {})",
                    ROLES.join(", ")
                )));
            }
            let t = v.as_table().ok_or_else(|| {
                GraphError(format!(
                    "processes.{role} must be a table ([processes.{role}])"
                ))
            })?;
            roles.insert(role.as_str(), t);
        }
        let sim = roles.get("sim").copied().ok_or_else(|| {
            GraphError(
                "processes.sim is missing: a run needs at least one simulator process".into(),
            )
        })?;
        known_keys(sim, "sim", &["count", "slots"])?;
        let simulators = uint(sim, "sim", "count", None)?;
        let slots = uint(sim, "sim", "slots", None)?;
        if slots > MAX_SLOTS {
            return Err(GraphError(format!(
                "processes.sim.slots = {slots} exceeds the protocol's {MAX_SLOTS} slots per simulator; add simulator processes instead"
            )));
        }
        let policy = roles.get("policy").copied().unwrap_or(&empty);
        known_keys(policy, "policy", &["threads"])?;
        let policy_threads = uint(policy, "policy", "threads", Some(1))?;
        known_keys(
            roles.get("trainer").copied().unwrap_or(&empty),
            "trainer",
            &[],
        )?;
        Ok(ProcessGraph {
            simulators,
            slots,
            policy_threads,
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
    fn good_graph_with_defaults() {
        let g = parse("[processes.sim]\ncount = 2\nslots = 4\n").unwrap();
        assert_eq!(
            g,
            ProcessGraph {
                simulators: 2,
                slots: 4,
                policy_threads: 1
            }
        );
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
        ] {
            let msg = parse(text).unwrap_err().to_string();
            assert!(msg.contains(field), "{text:?}: {msg}");
        }
    }
}
