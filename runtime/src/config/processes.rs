//! The `[processes]` table as a config file holds it (the schema serde
//! reads and writes); what it means, checked and with its defaults, is
//! [`crate::processes::ProcessGraph`].

use serde::{Deserialize, Serialize};

/// The `[processes]` table as written. Serde refuses unknown keys and wrong
/// types (naming the key); [`crate::processes::ProcessGraph::from_table`] checks the ranges and
/// the rules between fields and fills in the defaults.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProcessesTable {
    /// Restarts of one process allowed within `restart_window` (default 5).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_restarts: Option<i64>,
    /// Seconds of the restart window (default 60).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub restart_window: Option<f64>,
    /// `[processes.sim]`: simulators started by `fgrl launch`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sim: Option<SimTable>,
    /// `[processes.external]`: seats for simulators started by hand.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub external: Option<ExternalTable>,
    /// `[processes.policy]`: the policy process.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy: Option<PolicyTable>,
    /// `[processes.trainer]`: the trainer process.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trainer: Option<TrainerTable>,
}

/// `[processes.sim]` as written.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimTable {
    /// Simulator processes (default 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub count: Option<i64>,
    /// Environment slots per simulator (required when `count` > 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub slots: Option<i64>,
    /// Seconds a simulator may take to answer one action batch (default 30).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub timeout: Option<f64>,
}

/// `[processes.external]` as written.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExternalTable {
    /// Seats (default 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub count: Option<i64>,
    /// Seconds the run waits while no simulator is connected (default 300; 0: forever).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wait: Option<f64>,
    /// What `fgrl launch` starts for each seat.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub command: Option<ExternalCommand>,
}

/// `processes.external.command`: an argv, or `"none"` for seats left to
/// simulators started by hand (so `--set processes.external.command=none`
/// takes a config's command off without editing the file).
#[derive(Clone, Debug, PartialEq)]
pub enum ExternalCommand {
    /// `"none"`.
    ByHand,
    /// The argv `fgrl launch` starts (checked non-empty by [`crate::processes::ProcessGraph::from_table`]).
    Argv(Vec<String>),
}

impl Serialize for ExternalCommand {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            ExternalCommand::ByHand => s.serialize_str("none"),
            ExternalCommand::Argv(words) => words.serialize(s),
        }
    }
}

impl<'de> Deserialize<'de> for ExternalCommand {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::Error;
        match toml::Value::deserialize(d)? {
            toml::Value::String(s) if s == "none" => Ok(ExternalCommand::ByHand),
            toml::Value::Array(a) => a
                .iter()
                .map(|v| v.as_str().map(str::to_string))
                .collect::<Option<Vec<_>>>()
                .map(ExternalCommand::Argv)
                .ok_or_else(|| D::Error::custom(NOT_ARGV)),
            other => Err(D::Error::custom(format!(
                "must be an array of strings, or \"none\" for simulators started by hand, not {}",
                match other {
                    toml::Value::String(s) => format!("the string {s:?}"),
                    o => o.type_str().to_string(),
                }
            ))),
        }
    }
}

/// How a bad `processes.external.command` is told (after its key).
pub(crate) const NOT_ARGV: &str =
    "must be a non-empty array of strings, e.g. [\"python3\", \"sim.py\"]";

/// `[processes.policy]` as written.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyTable {
    /// Lanes (default 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub threads: Option<i64>,
    /// Pin lanes and simulators to cores (default true).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pin: Option<bool>,
    /// Parameter batches that may wait unread on the policy's channel
    /// (default 4; `fgrl host` raises it for the parts its worker queues).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub batch_queue: Option<i64>,
}

/// `[processes.trainer]` as written.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainerTable {
    /// Seconds the trainer waits for a policy process (default 120).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy_wait: Option<f64>,
}
