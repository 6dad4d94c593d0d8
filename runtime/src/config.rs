//! Run configuration: one TOML file, `--set key=value` overrides, strict
//! validation (an unknown key is an error that names the file and the key).

pub mod processes;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use fgrl_policy::{ModelConfig, RewardConfig};
use fgrl_sim::clustering::ClusteringConfig;
#[cfg(feature = "mujoco")]
use fgrl_sim::mujoco::MujocoConfig;
use fgrl_trainer::OptimizerConfig;

/// Errors of configuration loading.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file does not exist.
    #[error("config file {path} does not exist")]
    Missing {
        /// The file.
        path: String,
    },
    /// The file could not be read.
    #[error("cannot read config {path}: {cause}")]
    Io {
        /// The file.
        path: String,
        /// Why it failed.
        cause: std::io::Error,
    },
    /// The file or an override is not valid.
    #[error("config {path}: {message}")]
    Invalid {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
}

/// The `[run]` table: the training schedule.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSection {
    /// Run name (prefix of the run folder).
    pub name: String,
    /// Master seed: optimisers use `seed + level`, episodes derive theirs from it.
    #[serde(default = "default_seed")]
    pub seed: u64,
    /// Generations to train; optional when a step budget bounds the run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub generations: Option<u64>,
    /// Environment-step budget (training and evaluation steps): the run
    /// stops after the first generation whose total reaches it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_env_steps: Option<u64>,
    /// Training-step budget (evaluation steps not counted, as most RL
    /// libraries count): the run stops after the first generation whose
    /// training steps reach it. With `max_env_steps` too, whichever comes first.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_train_env_steps: Option<u64>,
    /// Stop once the task counts as solved ([`crate::metrics::solved`]:
    /// the mean success of the last 20 evaluations above 95 %).
    #[serde(default, skip_serializing_if = "is_false")]
    pub stop_when_solved: bool,
    /// Also write TensorBoard event files (`RUN_DIR/tensorboard/`).
    #[serde(default, skip_serializing_if = "is_false")]
    pub tensorboard: bool,
    /// Training episodes per candidate (their returns are averaged).
    #[serde(default = "one")]
    pub episodes_per_candidate: usize,
    /// Evaluation episodes of the means after every generation (0 = none).
    #[serde(default = "default_eval")]
    pub eval_episodes: usize,
    /// All candidates of a generation see the same episode seeds (common random numbers).
    #[serde(default)]
    pub common_seeds: bool,
    /// Worker threads for episodes (0 = all cores).
    #[serde(default)]
    pub threads: usize,
    /// Write a checkpoint every this many generations (and at the end / on
    /// Ctrl-C). One that took 0.5 s or more to write (a full covariance's)
    /// is followed by the next only after 20 times that.
    #[serde(default = "one_u64")]
    pub checkpoint_every: u64,
}

impl RunSection {
    /// The generation limit (unbounded when only a step budget is set).
    pub(crate) fn generation_limit(&self) -> u64 {
        self.generations.unwrap_or(u64::MAX)
    }

    /// True once a run with `generations` done, `env_steps` taken in all and
    /// `train_env_steps` of them in training has reached any of its limits.
    pub(crate) fn budget_reached(
        &self,
        generations: u64,
        env_steps: u64,
        train_env_steps: u64,
    ) -> bool {
        self.limit_reached(generations, env_steps, train_env_steps)
            .is_some()
    }

    /// The key of the first limit such a run has reached, if any.
    pub(crate) fn limit_reached(
        &self,
        generations: u64,
        env_steps: u64,
        train_env_steps: u64,
    ) -> Option<&'static str> {
        if generations >= self.generation_limit() {
            Some("run.generations")
        } else if self.max_env_steps.is_some_and(|max| env_steps >= max) {
            Some("run.max_env_steps")
        } else if self
            .max_train_env_steps
            .is_some_and(|max| train_env_steps >= max)
        {
            Some("run.max_train_env_steps")
        } else {
            None
        }
    }
}

fn is_false(b: &bool) -> bool {
    !*b
}

fn default_seed() -> u64 {
    1
}
fn one() -> usize {
    1
}
fn one_u64() -> u64 {
    1
}
fn default_eval() -> usize {
    64
}

/// The `[env]` table: which environment, with its own fields.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum EnvConfig {
    /// The synthetic graph clustering task.
    Clustering(ClusteringConfig),
    /// A modular MuJoCo locomotion agent (feature `mujoco`); a relative
    /// `model_file` is relative to the config file.
    #[cfg(feature = "mujoco")]
    Mujoco(MujocoConfig),
    /// Simulators outside fgrl that join the run ([`crate::external`]);
    /// only under `fgrl launch`.
    External(crate::external::ExternalConfig),
}

/// The `[hierarchy]` table. Feudal models (FGNN, FDS) need one; flat models
/// (GNN, DS, MLP) do not use it, so a feudal config stays valid under
/// `--set model.kind=gnn` (see [`RunConfig::notes`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum HierarchyConfig {
    /// Flat models: no hierarchy.
    None,
    /// Clustering: one sub-manager per community, one manager.
    Communities,
    /// Every worker under one manager.
    TwoLevel,
    /// A hierarchy file (relative paths are relative to the config file).
    File {
        /// Path of the TOML hierarchy file.
        path: PathBuf,
    },
}

/// A serde error led by the whole key it is about: "unknown field `k` ...
/// in `a.b`" becomes `a.b.k: unknown field ...`, and any other message that
/// ends "in `a.b`" (a wrong type or value) becomes `a.b: ...`; a message
/// without a key is returned as it is.
pub(crate) fn name_the_key(message: &str) -> String {
    let field = message
        .strip_prefix("unknown field `")
        .and_then(|rest| rest.split_once('`'))
        .map(|(k, _)| k);
    let table = message
        .rsplit_once("in `")
        .and_then(|(_, rest)| rest.split_once('`'))
        .map(|(t, _)| t);
    match (table, field) {
        (Some(t), Some(k)) => format!("{t}.{k}: {message}"),
        (None, Some(k)) => format!("{k}: {message}"),
        (Some(t), None) => format!("{t}: {message}"),
        (None, None) => message.to_string(),
    }
}

/// A whole run configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Schedule.
    pub run: RunSection,
    /// Environment.
    pub env: EnvConfig,
    /// Hierarchy (feudal models).
    #[serde(default = "no_hierarchy")]
    pub hierarchy: HierarchyConfig,
    /// Model.
    pub model: ModelConfig,
    /// Reward scheme.
    pub reward: RewardConfig,
    /// Optimiser.
    #[serde(default)]
    pub optimizer: OptimizerConfig,
    /// The process graph of `fgrl launch` (validated by
    /// [`crate::processes::ProcessGraph::from_config`]; `fgrl train` ignores it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub processes: Option<processes::ProcessesTable>,
    /// Worker hosts of `fgrl cluster` (read by [`crate::cluster::ClusterConfig`];
    /// every other command ignores it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cluster: Option<toml::Table>,
}

fn no_hierarchy() -> HierarchyConfig {
    HierarchyConfig::None
}

impl RunConfig {
    /// Loads a config file and applies `key=value` overrides (dotted keys, TOML values;
    /// a value that is not valid TOML is taken as a string).
    pub fn load(path: &Path, overrides: &[String]) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|cause| {
            let path = path.display().to_string();
            if cause.kind() == std::io::ErrorKind::NotFound {
                ConfigError::Missing { path }
            } else {
                ConfigError::Io { path, cause }
            }
        })?;
        Self::from_toml_str(&text, &path.display().to_string(), overrides, path.parent())
    }

    /// Parses config text; `origin` names it in errors; relative file paths are
    /// resolved against `base_dir`.
    pub fn from_toml_str(
        text: &str,
        origin: &str,
        overrides: &[String],
        base_dir: Option<&Path>,
    ) -> Result<Self, ConfigError> {
        let invalid = |message: String| ConfigError::Invalid {
            path: origin.to_string(),
            message,
        };
        let mut value: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| invalid(e.to_string()))?;
        for o in overrides {
            apply_override(&mut value, o).map_err(|m| invalid(format!("--set {o}: {m}")))?;
        }
        let mut config: RunConfig = toml::Value::Table(value)
            .try_into()
            .map_err(|e: toml::de::Error| invalid(name_the_key(&e.to_string())))?;
        if let Some(base) = base_dir {
            config.resolve_paths(base);
        }
        config.validate().map_err(invalid)?;
        Ok(config)
    }

    fn resolve_paths(&mut self, base: &Path) {
        let fix = |p: &mut PathBuf| {
            if p.is_relative() && !p.exists() && base.join(&*p).exists() {
                *p = base.join(&*p);
            }
        };
        if let HierarchyConfig::File { path } = &mut self.hierarchy {
            fix(path);
        }
        match &mut self.env {
            EnvConfig::Clustering(c) => {
                if let Some(p) = &mut c.graph_file {
                    fix(p);
                }
            }
            #[cfg(feature = "mujoco")]
            EnvConfig::Mujoco(c) => {
                if let Some(p) = &mut c.model_file {
                    fix(p);
                }
            }
            EnvConfig::External(_) => {}
        }
        // Words of an external simulator command that name files next to the config.
        if let Some(processes::ExternalCommand::Argv(words)) = self
            .processes
            .as_mut()
            .and_then(|p| p.external.as_mut())
            .and_then(|e| e.command.as_mut())
        {
            for word in words.iter_mut() {
                let p = PathBuf::from(&*word);
                // A bare program name (`python3`) is looked up in PATH.
                if p.is_relative() && word.contains('/') && base.join(&p).exists() {
                    let abs = std::path::absolute(base.join(&p)).unwrap_or(base.join(&p));
                    *word = abs.to_string_lossy().into_owned();
                }
            }
        }
    }

    /// Checks cross-field rules; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        let r = &self.run;
        if r.generations.is_none() && r.max_env_steps.is_none() && r.max_train_env_steps.is_none() {
            return Err("run.generations, run.max_env_steps or run.max_train_env_steps must be set (the run needs a limit)".into());
        }
        for (key, value) in [
            ("run.generations", r.generations),
            ("run.max_env_steps", r.max_env_steps),
            ("run.max_train_env_steps", r.max_train_env_steps),
        ] {
            if value == Some(0) {
                return Err(format!("{key} must be at least 1"));
            }
        }
        if self.run.episodes_per_candidate == 0 {
            return Err("run.episodes_per_candidate must be at least 1".into());
        }
        if self.run.checkpoint_every == 0 {
            return Err("run.checkpoint_every must be at least 1".into());
        }
        if self.optimizer.population < 2 {
            return Err("optimizer.population must be at least 2".into());
        }
        if !(self.optimizer.sigma0 > 0.0 && self.optimizer.sigma0.is_finite()) {
            return Err("optimizer.sigma0 must be a positive number".into());
        }
        self.optimizer.validate().map_err(|e| e.to_string())?;
        if self.model.kind.is_feudal() {
            match &self.hierarchy {
                HierarchyConfig::None => {
                    return Err(format!(
                        "model.kind = {:?} needs a hierarchy: set hierarchy.kind",
                        self.model.kind
                    ))
                }
                HierarchyConfig::Communities if !matches!(self.env, EnvConfig::Clustering(_)) => {
                    return Err(
                        "hierarchy.kind = \"communities\" needs env.kind = \"clustering\"".into(),
                    )
                }
                _ => {}
            }
        }
        Ok(())
    }

    /// True when the config has a hierarchy that its (flat) model does not use.
    pub fn hierarchy_unused(&self) -> bool {
        !self.model.kind.is_feudal() && self.hierarchy != HierarchyConfig::None
    }

    /// Remarks worth printing at the start of a run (nothing is wrong).
    pub fn notes(&self) -> Vec<String> {
        let mut notes = Vec::new();
        if self.hierarchy_unused() {
            notes.push(format!(
                "model.kind = {:?} is flat: the [hierarchy] table is not used (one level, extrinsic return only)",
                self.model.kind
            ));
        }
        notes
    }

    /// The resolved config as TOML text (what a run folder keeps).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("a RunConfig always serialises")
    }
}

/// Sets `a.b.c = value` in a TOML table, creating intermediate tables.
fn apply_override(table: &mut toml::Table, assignment: &str) -> Result<(), String> {
    let (key, raw) = assignment
        .split_once('=')
        .ok_or_else(|| "expected key=value".to_string())?;
    let key = key.trim();
    if key.is_empty() {
        return Err("empty key".into());
    }
    let raw = raw.trim();
    let value: toml::Value = match format!("v = {raw}").parse::<toml::Table>() {
        Ok(mut t) => t.remove("v").expect("just parsed"),
        Err(_) => toml::Value::String(raw.to_string()),
    };
    let parts: Vec<&str> = key.split('.').collect();
    let mut cur = table;
    for (i, p) in parts.iter().enumerate() {
        if i + 1 == parts.len() {
            cur.insert(p.to_string(), value);
            return Ok(());
        }
        let entry = cur
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        cur = entry
            .as_table_mut()
            .ok_or_else(|| format!("`{}` is not a table", parts[..=i].join(".")))?;
    }
    unreachable!("the loop returns on the last part")
}

#[cfg(test)]
mod tests {
    use super::*;

    const BASE: &str = r#"
        [run]
        name = "t"
        generations = 3
        [env]
        kind = "clustering"
        beta = 2
        n_beta = 10
        seed = 0
        [hierarchy]
        kind = "communities"
        [model]
        kind = "fgnn"
        [reward]
        kind = "label-match"
        scale = 0.02
    "#;

    #[test]
    fn loads_with_defaults_and_overrides() {
        let c = RunConfig::from_toml_str(
            BASE,
            "x.toml",
            &["env.beta=4".into(), "run.seed=7".into()],
            None,
        )
        .unwrap();
        assert_eq!(c.optimizer.population, 64);
        assert_eq!(c.run.seed, 7);
        match &c.env {
            EnvConfig::Clustering(e) => assert_eq!(e.beta, 4),
            #[allow(unreachable_patterns)]
            _ => panic!("clustering expected"),
        }
        // Round trip through the resolved form.
        let again = RunConfig::from_toml_str(&c.to_toml(), "resolved", &[], None).unwrap();
        assert_eq!(again, c);
    }

    #[test]
    fn flat_models_leave_the_hierarchy_unused() {
        let c = RunConfig::from_toml_str(BASE, "x.toml", &["model.kind=gnn".into()], None).unwrap();
        assert!(c.hierarchy_unused());
        assert!(c.notes()[0].contains("flat"), "{:?}", c.notes());
        let c = RunConfig::from_toml_str(BASE, "x.toml", &[], None).unwrap();
        assert!(!c.hierarchy_unused() && c.notes().is_empty());
    }

    #[test]
    fn serde_errors_are_led_by_their_whole_key() {
        assert_eq!(
            name_the_key("unknown field `slot`, expected `slots`\nin `processes.sim`\n"),
            "processes.sim.slot: unknown field `slot`, expected `slots`\nin `processes.sim`\n"
        );
        assert_eq!(
            name_the_key("invalid type: integer `1`, expected a boolean\nin `processes.policy.pin`"),
            "processes.policy.pin: invalid type: integer `1`, expected a boolean\nin `processes.policy.pin`"
        );
        assert_eq!(
            name_the_key("unknown field `gpu`"),
            "gpu: unknown field `gpu`"
        );
        assert_eq!(name_the_key("missing field `run`"), "missing field `run`");
        // The real path, through a whole config: a wrong type names its key
        // (inside an internally tagged table such as `env` serde knows only
        // the table).
        let msg =
            RunConfig::from_toml_str(BASE, "x.toml", &["run.generations=\"four\"".into()], None)
                .unwrap_err()
                .to_string();
        assert!(msg.contains("x.toml: run.generations: "), "{msg}");
    }

    #[test]
    fn unknown_keys_name_file_and_key() {
        let msg = RunConfig::from_toml_str(BASE, "x.toml", &["env.betta=4".into()], None)
            .unwrap_err()
            .to_string();
        assert!(msg.contains("x.toml") && msg.contains("betta"), "{msg}");
        let msg = RunConfig::from_toml_str(BASE, "x.toml", &["model.hiden=4".into()], None)
            .unwrap_err()
            .to_string();
        assert!(msg.contains("hiden"), "{msg}");
        let msg = RunConfig::from_toml_str(BASE, "x.toml", &["hierarchy.kind=none".into()], None)
            .unwrap_err()
            .to_string();
        assert!(msg.contains("needs a hierarchy"), "{msg}");
        let msg = RunConfig::from_toml_str(BASE, "x.toml", &["oops".into()], None)
            .unwrap_err()
            .to_string();
        assert!(msg.contains("key=value"), "{msg}");
    }
}
