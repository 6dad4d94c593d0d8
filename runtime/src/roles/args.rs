//! The command lines of the role processes (`fgrl sim`, `fgrl policy`,
//! `fgrl trainer`): the clap types they are parsed into, and their argv
//! built back from the same types, which is how `fgrl launch` starts its
//! children, so a flag is named in one place (`child_argv_parses_back` in
//! [`crate::cli`] checks the round trip). Also what the commands that start
//! or resume a run share ([`StartArgs`], [`LimitArgs`]), so `fgrl resume`,
//! `fgrl launch`, `fgrl cluster` and the trainer they start take the same
//! flags with the same meaning.

use std::ffi::OsString;
use std::path::PathBuf;

use crate::train::NewLimits;

/// New limits for a resumed run (`None` keeps the run folder's config's);
/// the folder's `config.toml` keeps them.
#[derive(clap::Args, Debug, Clone, Copy, Default, PartialEq)]
pub struct LimitArgs {
    /// New generation target (default: the config's `run.generations`).
    #[arg(long)]
    pub generations: Option<u64>,
    /// New environment-step budget (default: the config's `run.max_env_steps`).
    #[arg(long)]
    pub max_env_steps: Option<u64>,
    /// New training-step budget, evaluation not counted (default: the
    /// config's `run.max_train_env_steps`).
    #[arg(long)]
    pub max_train_env_steps: Option<u64>,
}

impl LimitArgs {
    /// Whether any limit is given.
    pub fn any(&self) -> bool {
        self.generations.is_some()
            || self.max_env_steps.is_some()
            || self.max_train_env_steps.is_some()
    }

    fn push_args(&self, out: &mut Vec<OsString>) {
        let flags = [
            ("generations", self.generations),
            ("max-env-steps", self.max_env_steps),
            ("max-train-env-steps", self.max_train_env_steps),
        ];
        for (name, value) in flags {
            if let Some(v) = value {
                flag(out, name, v.to_string());
            }
        }
    }
}

impl From<LimitArgs> for NewLimits {
    fn from(a: LimitArgs) -> Self {
        NewLimits {
            generations: a.generations,
            max_env_steps: a.max_env_steps,
            max_train_env_steps: a.max_train_env_steps,
        }
    }
}

/// What `fgrl launch` and `fgrl cluster` share: a new run from a config,
/// or `--resume` of a run folder with new limits.
#[derive(clap::Args, Debug, Clone, Default, PartialEq)]
pub struct StartArgs {
    /// Run config (TOML).
    #[arg(required_unless_present = "resume")]
    pub config: Option<PathBuf>,
    /// Override a config value, e.g. `--set processes.sim.count=2` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Master seed (same as `--set run.seed=N`).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Run folder (default: runs/NAME-sSEED-YYYYMMDD-HHMMSS, UTC).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue the run in this folder instead of starting one.
    #[arg(long, conflicts_with_all = ["config", "out"])]
    pub resume: Option<PathBuf>,
    /// Limits that replace the run folder's (with --resume).
    #[command(flatten)]
    pub limits: LimitArgs,
}

impl StartArgs {
    /// The overrides of a new run (`--set`, then `--seed`); refuses the
    /// flags that do not apply: overrides on `--resume` (the run folder
    /// keeps its config) and new limits without it (a new run takes them
    /// from its config).
    pub fn overrides(&self) -> Result<Vec<String>, String> {
        if self.resume.is_some() {
            if !self.set.is_empty() || self.seed.is_some() {
                return Err("--set and --seed do not apply to --resume \
                            (the run folder keeps its config)"
                    .into());
            }
            return Ok(Vec::new());
        }
        if self.limits.any() {
            return Err("--generations, --max-env-steps and --max-train-env-steps \
                        apply to --resume; a new run takes its limits from the config \
                        (e.g. --set run.generations=N)"
                .into());
        }
        let mut set = self.set.clone();
        if let Some(s) = self.seed {
            set.push(format!("run.seed={s}"));
        }
        Ok(set)
    }
}

/// What `fgrl sim` and `fgrl policy` share: which run, which config.
#[derive(clap::Args, Debug, Clone, PartialEq)]
pub struct RoleRun {
    /// Run id (the same for every process of a run).
    #[arg(long)]
    pub run_id: String,
    /// Run config.
    #[arg(long)]
    pub config: PathBuf,
    /// Config overrides.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Where to write the latency counters (`fgrl launch`: RUN_DIR/profile).
    #[arg(long)]
    pub profile_dir: Option<PathBuf>,
}

/// `fgrl sim`.
#[derive(clap::Args, Debug, Clone, PartialEq)]
pub struct SimArgs {
    /// The run.
    #[command(flatten)]
    pub run: RoleRun,
    /// The seat of one of `fgrl launch`'s simulators (0-based, below
    /// processes.sim.count); without it, the simulator takes any free seat
    /// for simulators started by hand (processes.external.count).
    #[arg(long)]
    pub index: Option<usize>,
    /// Started by `fgrl launch`, which replaces it when it dies (the policy
    /// may then kill it when it hangs).
    #[arg(long)]
    pub managed: bool,
}

/// `fgrl policy`.
#[derive(clap::Args, Debug, Clone, PartialEq)]
pub struct PolicyArgs {
    /// The run.
    #[command(flatten)]
    pub run: RoleRun,
}

/// `fgrl trainer`.
#[derive(clap::Args, Debug, Clone, PartialEq)]
pub struct TrainerArgs {
    /// Run id.
    #[arg(long)]
    pub run_id: String,
    /// Run config (for a new run).
    #[arg(long, required_unless_present = "resume")]
    pub config: Option<PathBuf>,
    /// Config overrides.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Run folder of a new run.
    #[arg(long, required_unless_present = "resume")]
    pub out: Option<PathBuf>,
    /// Continue the run in this folder.
    #[arg(long, conflicts_with_all = ["config", "out"])]
    pub resume: Option<PathBuf>,
    /// New limits (with --resume).
    #[command(flatten)]
    pub limits: LimitArgs,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

fn flag(out: &mut Vec<OsString>, name: &str, value: impl Into<OsString>) {
    out.push(format!("--{name}").into());
    out.push(value.into());
}

impl RoleRun {
    /// The run's arguments (`--run-id`, `--config`, `--set`, `--profile-dir`).
    pub(crate) fn to_args(&self) -> Vec<OsString> {
        let mut out = Vec::new();
        self.push_args(&mut out);
        out
    }

    fn push_args(&self, out: &mut Vec<OsString>) {
        flag(out, "run-id", &self.run_id);
        flag(out, "config", &self.config);
        for s in &self.set {
            flag(out, "set", s);
        }
        if let Some(d) = &self.profile_dir {
            flag(out, "profile-dir", d);
        }
    }
}

impl SimArgs {
    /// The arguments after `fgrl sim`.
    pub(crate) fn to_args(&self) -> Vec<OsString> {
        let mut out = Vec::new();
        self.run.push_args(&mut out);
        if let Some(i) = self.index {
            flag(&mut out, "index", i.to_string());
        }
        if self.managed {
            out.push("--managed".into());
        }
        out
    }
}

impl PolicyArgs {
    /// The arguments after `fgrl policy`.
    pub(crate) fn to_args(&self) -> Vec<OsString> {
        let mut out = Vec::new();
        self.run.push_args(&mut out);
        out
    }
}

impl TrainerArgs {
    /// The arguments after `fgrl trainer`.
    pub(crate) fn to_args(&self) -> Vec<OsString> {
        let mut out = Vec::new();
        flag(&mut out, "run-id", &self.run_id);
        if let Some(c) = &self.config {
            flag(&mut out, "config", c);
        }
        for s in &self.set {
            flag(&mut out, "set", s);
        }
        if let Some(o) = &self.out {
            flag(&mut out, "out", o);
        }
        if let Some(r) = &self.resume {
            flag(&mut out, "resume", r);
        }
        self.limits.push_args(&mut out);
        if self.quiet {
            out.push("--quiet".into());
        }
        out
    }
}
