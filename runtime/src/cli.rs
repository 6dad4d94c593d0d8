//! Command-line glue of `fgrl launch`, `fgrl sim`, `fgrl policy` and
//! `fgrl trainer` (the subcommands are declared in `main.rs` with these
//! argument structs).

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};

use crate::config::RunConfig;
use crate::exit;
use crate::launch::{launch, LaunchPlan};
use crate::metrics::GenerationRecord;
pub use crate::roles::args::{LimitArgs, PolicyArgs, RoleRun, SimArgs, StartArgs, TrainerArgs};
use crate::roles::{run_policy, run_sim, run_trainer, TrainerStart};

/// `fgrl launch`.
#[derive(clap::Args, Debug)]
pub struct LaunchArgs {
    /// The run (its config needs a `[processes]` table).
    #[command(flatten)]
    pub start: StartArgs,
    /// Run id naming the shared-memory resources (default: from name, pid and time).
    #[arg(long)]
    pub run_id: Option<String>,
    /// No progress bar; one line per generation.
    #[arg(long)]
    pub quiet: bool,
}

fn stopped(e: &crate::roles::RoleError) -> bool {
    e.is_stop()
}

fn failed(e: crate::roles::RoleError, what: String) -> Result<i32> {
    let fatal = e.is_fatal();
    let e = anyhow::Error::new(e).context(what);
    if fatal {
        eprintln!("fgrl: error: {e:#}");
        Ok(exit::FATAL)
    } else {
        Err(e)
    }
}

/// `fgrl sim`: exit code.
pub fn sim(a: SimArgs) -> Result<i32> {
    let cfg = RunConfig::load(&a.run.config, &a.run.set)?;
    match run_sim(&a.run.run_id, &cfg, a.index, a.managed, a.run.profile_dir) {
        Ok(()) => Ok(exit::OK),
        Err(e) if stopped(&e) => Ok(exit::INTERRUPTED),
        Err(e) => failed(
            e,
            match a.index {
                Some(i) => format!("simulator {i}"),
                None => "simulator".to_string(),
            },
        ),
    }
}

/// `fgrl policy`: exit code.
pub fn policy(a: PolicyArgs) -> Result<i32> {
    let cfg = RunConfig::load(&a.run.config, &a.run.set)?;
    match run_policy(&a.run.run_id, &cfg, a.run.profile_dir) {
        Ok(()) => Ok(exit::OK),
        Err(e) if stopped(&e) => Ok(exit::INTERRUPTED),
        Err(e) => failed(e, "policy".into()),
    }
}

fn describe(r: &GenerationRecord) -> String {
    let mut s = format!(
        "eval return {:.3}",
        r.eval_return.last().copied().unwrap_or(f64::NAN)
    );
    if r.eval_success.is_finite() {
        s += &format!(" | success {:.0}%", 100.0 * r.eval_success);
    }
    if r.eval_nmi_median.is_finite() {
        s += &format!(" | NMI {:.2}", r.eval_nmi_median);
    }
    s + &format!(" | {:.2}s/gen", r.wall_seconds)
}

/// `fgrl trainer`: exit code (0 finished, 130 interrupted).
pub fn trainer(a: TrainerArgs) -> Result<i32> {
    let start = match (&a.resume, &a.config, &a.out) {
        (Some(dir), _, _) => TrainerStart::Resume {
            dir: dir.clone(),
            limits: a.limits.into(),
        },
        (None, Some(c), Some(out)) => TrainerStart::New {
            config: Box::new(RunConfig::load(c, &a.set)?),
            dir: out.clone(),
        },
        _ => anyhow::bail!("fgrl trainer needs --config and --out, or --resume"),
    };
    let bar = if a.quiet {
        ProgressBar::hidden()
    } else {
        let b = ProgressBar::new(0);
        b.set_style(
            ProgressStyle::with_template(
                "{spinner} gen {pos}/{len} [{bar:30}] {elapsed_precise} ETA {eta} {msg}",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        b
    };
    let lines = bar.is_hidden();
    let finished = run_trainer(&a.run_id, start, |r, target| {
        bar.set_length(target);
        bar.set_position(r.generation + 1);
        bar.set_message(describe(r));
        if lines {
            eprintln!("gen {}/{}: {}", r.generation + 1, target, describe(r));
        }
    });
    bar.finish();
    match finished {
        Ok(true) => Ok(exit::OK),
        Ok(false) => Ok(exit::INTERRUPTED),
        Err(e) => failed(e, "trainer".into()),
    }
}

/// `fgrl launch`: exit code (0 finished, 130 interrupted).
pub fn launch_cmd(a: LaunchArgs) -> Result<i32> {
    let set = a
        .start
        .overrides()
        .map_err(|e| anyhow::anyhow!("fgrl launch: {e}"))?;
    let (config_path, run_dir, resume) = match (&a.start.resume, &a.start.config) {
        (Some(dir), _) => (crate::train::run_folder_config(dir)?, dir.clone(), true),
        (None, Some(c)) => (c.clone(), PathBuf::new(), false),
        (None, None) => anyhow::bail!("fgrl launch needs CONFIG or --resume RUN_DIR"),
    };
    let (mut plan, cfg) = LaunchPlan::new(&config_path, &set, run_dir, resume, a.run_id)?;
    if !resume {
        plan.run_dir = a
            .start
            .out
            .unwrap_or_else(|| crate::run_folder::default_dir(&cfg));
    }
    plan.limits = a.start.limits;
    plan.quiet = a.quiet;
    let g = &plan.graph;
    let external = match (g.external_seats, &g.external_command) {
        (0, _) => String::new(),
        (n, Some(c)) => format!(", {n} external simulator(s) started as `{}`", c.join(" ")),
        (n, None) => format!(
            ", {n} seat(s) for simulators started by hand (`--run-id {}`)",
            plan.run_id
        ),
    };
    eprintln!(
        "fgrl launch: run {} in {}: {} simulator process(es) × {} slots{external}, policy with {} lane(s){}, trainer",
        plan.run_id,
        plan.run_dir.display(),
        g.simulators,
        g.slots,
        g.policy_threads,
        if g.pins() { " (pinned, one CPU each)" } else { "" }
    );
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    ctrlc::set_handler(move || s.store(true, Ordering::SeqCst))
        .context("installing the Ctrl-C handler")?;
    let dir = plan.run_dir.display().to_string();
    let launched = launch(&plan, stop);
    if let Err(e) = &launched {
        if !resume {
            crate::train::mark_failed_start(&plan.run_dir, &format!("{e:#}")).ok();
        }
    }
    if launched? {
        eprintln!("fgrl launch: done; run folder {dir}");
        Ok(exit::OK)
    } else {
        eprintln!("fgrl launch: interrupted; continue with `fgrl launch --resume {dir}`");
        Ok(exit::INTERRUPTED)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;
    use std::ffi::OsString;

    #[derive(Parser, Debug)]
    struct Fgrl {
        #[command(subcommand)]
        role: Role,
    }

    #[derive(clap::Subcommand, Debug)]
    enum Role {
        Sim(SimArgs),
        Policy(PolicyArgs),
        Trainer(TrainerArgs),
    }

    fn parse(role: &str, args: Vec<OsString>) -> Role {
        let argv = [OsString::from("fgrl"), role.into()]
            .into_iter()
            .chain(args);
        Fgrl::try_parse_from(argv).expect("the argv parses").role
    }

    #[test]
    fn child_argv_parses_back() {
        let run = RoleRun {
            run_id: "r-1".into(),
            config: "configs/launch/walker-fgnn.toml".into(),
            set: vec!["run.seed=3".into(), "processes.sim.count=2".into()],
            profile_dir: Some("runs/x/profile".into()),
        };
        let sim = SimArgs {
            run: run.clone(),
            index: Some(1),
            managed: true,
        };
        assert!(matches!(parse("sim", sim.to_args()), Role::Sim(a) if a == sim));
        let policy = PolicyArgs {
            run: RoleRun {
                profile_dir: None,
                ..run.clone()
            },
        };
        assert!(matches!(parse("policy", policy.to_args()), Role::Policy(a) if a == policy));
        let fresh = TrainerArgs {
            run_id: "r-1".into(),
            config: Some("c.toml".into()),
            set: vec!["run.generations=3".into()],
            out: Some("runs/x".into()),
            resume: None,
            limits: LimitArgs::default(),
            quiet: true,
        };
        assert!(matches!(parse("trainer", fresh.to_args()), Role::Trainer(a) if a == fresh));
        let resumed = TrainerArgs {
            config: None,
            set: vec![],
            out: None,
            resume: Some("runs/x".into()),
            limits: LimitArgs {
                generations: Some(9),
                max_env_steps: None,
                max_train_env_steps: Some(20_000_000),
            },
            quiet: false,
            ..fresh
        };
        assert!(matches!(parse("trainer", resumed.to_args()), Role::Trainer(a) if a == resumed));
    }
}
