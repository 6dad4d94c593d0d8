//! The command lines of the role processes (`fgrl sim`, `fgrl policy`,
//! `fgrl trainer`): the clap types they are parsed into, and their argv
//! built back from the same types, which is how `fgrl launch` starts its
//! children, so a flag is named in one place (`child_argv_parses_back` in
//! [`crate::cli`] checks the round trip).

use std::ffi::OsString;
use std::path::PathBuf;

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
    /// New generation target (with --resume).
    #[arg(long)]
    pub generations: Option<u64>,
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
        if let Some(g) = self.generations {
            flag(&mut out, "generations", g.to_string());
        }
        if self.quiet {
            out.push("--quiet".into());
        }
        out
    }
}
