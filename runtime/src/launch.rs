//! `fgrl launch`: starts the trainer, the policy and the simulator processes
//! of a run as children, supervises them and stops them together.
//!
//! The process graph is checked before anything starts. Children get the
//! run id, the config and the overrides on their command line; on Linux each
//! child is also told to receive SIGTERM should the launcher die. When the
//! trainer finishes it tells the policy, which tells the simulators; when
//! any child fails, or Ctrl-C / SIGTERM reaches the launcher, the others are
//! sent SIGTERM, and after a grace period SIGKILL.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::config::RunConfig;
use crate::ipc::graph::{GraphError, ProcessGraph};
use crate::ipc::{check_run_id, cleanup_dead_nodes, remove_run_files, IpcError};

/// How long children get to stop after SIGTERM before SIGKILL.
pub const GRACE: Duration = Duration::from_secs(10);

/// Errors of `fgrl launch`.
#[derive(Debug, thiserror::Error)]
pub enum LaunchError {
    /// The config could not be read.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    /// The process graph is not valid.
    #[error(transparent)]
    Graph(#[from] GraphError),
    /// The data plane failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// A child could not be started.
    #[error("starting {role}: {source}")]
    Spawn {
        /// The child's role.
        role: String,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// A child failed.
    #[error("{role} exited with {status}; the other processes were stopped")]
    Child {
        /// The child's role.
        role: String,
        /// Its exit status.
        status: ExitStatus,
    },
}

/// What to launch.
pub struct LaunchPlan {
    /// Run id (names the iceoryx2 resources).
    pub run_id: String,
    /// The config file the children read (`config.toml` of the run folder on resume).
    pub config_path: PathBuf,
    /// Overrides passed to every child.
    pub overrides: Vec<String>,
    /// Run folder.
    pub run_dir: PathBuf,
    /// Continue the run in `run_dir`.
    pub resume: bool,
    /// New generation target on resume.
    pub generations: Option<u64>,
    /// No progress bar in the trainer.
    pub quiet: bool,
    /// The checked process graph.
    pub graph: ProcessGraph,
}

impl LaunchPlan {
    /// Reads the config, checks it and the process graph; nothing starts.
    pub fn new(
        config_path: &Path,
        overrides: &[String],
        run_dir: PathBuf,
        resume: bool,
        run_id: Option<String>,
    ) -> Result<(Self, RunConfig), LaunchError> {
        let cfg = RunConfig::load(config_path, overrides)?;
        let graph = ProcessGraph::from_config(&cfg)?;
        let run_id = match run_id {
            Some(id) => id,
            None => default_run_id(&cfg),
        };
        check_run_id(&run_id)?;
        Ok((
            LaunchPlan {
                run_id,
                config_path: config_path.to_path_buf(),
                overrides: overrides.to_vec(),
                run_dir,
                resume,
                generations: None,
                quiet: false,
                graph,
            },
            cfg,
        ))
    }

    fn child(&self, exe: &Path, role: &str) -> Command {
        let mut c = Command::new(exe);
        c.arg(role).arg("--run-id").arg(&self.run_id);
        if role == "trainer" && self.resume {
            c.arg("--resume").arg(&self.run_dir);
            if let Some(g) = self.generations {
                c.arg("--generations").arg(g.to_string());
            }
        } else {
            c.arg("--config").arg(&self.config_path);
            for o in &self.overrides {
                c.arg("--set").arg(o);
            }
            if role == "trainer" {
                c.arg("--out").arg(&self.run_dir);
            }
        }
        if role != "trainer" {
            c.arg("--profile-dir")
                .arg(self.run_dir.join(crate::profile::DIR));
        }
        if role == "trainer" && self.quiet {
            c.arg("--quiet");
        }
        die_with_parent(&mut c);
        c
    }
}

#[cfg(target_os = "linux")]
fn die_with_parent(c: &mut Command) {
    use std::os::unix::process::CommandExt;
    // SAFETY: the closure runs in the forked child before exec and only calls
    // prctl, which is async-signal-safe; it touches no memory of the parent.
    unsafe {
        c.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
}

#[cfg(not(target_os = "linux"))]
fn die_with_parent(_c: &mut Command) {}

/// A run id from the run name, the process id and the time.
pub fn default_run_id(cfg: &RunConfig) -> String {
    let name: String = cfg
        .run
        .name
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
        .take(20)
        .collect();
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64 % 1_000_000_000);
    format!("{name}-{}-{t}", std::process::id())
}

struct Running {
    role: String,
    child: Child,
    status: Option<ExitStatus>,
}

fn terminate(children: &mut [Running]) {
    for c in children.iter_mut().filter(|c| c.status.is_none()) {
        // SAFETY: kill(2) on the pid of a child we spawned and have not reaped.
        unsafe { libc::kill(c.child.id() as libc::pid_t, libc::SIGTERM) };
    }
    let t0 = Instant::now();
    while children.iter().any(|c| c.status.is_none()) {
        for c in children.iter_mut().filter(|c| c.status.is_none()) {
            if let Ok(Some(s)) = c.child.try_wait() {
                c.status = Some(s);
            }
        }
        if t0.elapsed() > GRACE {
            for c in children.iter_mut().filter(|c| c.status.is_none()) {
                let _ = c.child.kill();
                c.status = c.child.wait().ok();
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Starts every process of the plan and supervises them until the trainer
/// finishes (Ok(true)), is interrupted (Ok(false)) or something fails.
pub fn launch(plan: &LaunchPlan, stop: Arc<AtomicBool>) -> Result<bool, LaunchError> {
    let removed = cleanup_dead_nodes(&plan.run_id)?;
    if removed > 0 {
        eprintln!(
            "fgrl launch: removed the leftovers of {removed} dead process(es) of run {}",
            plan.run_id
        );
    }
    // Files of half-created services of killed processes (not owned by any node).
    remove_run_files(&plan.run_id)?;
    let exe = std::env::current_exe().map_err(|source| LaunchError::Spawn {
        role: "fgrl".into(),
        source,
    })?;
    let mut roles: Vec<(String, Command)> = Vec::new();
    roles.push(("trainer".into(), plan.child(&exe, "trainer")));
    roles.push(("policy".into(), plan.child(&exe, "policy")));
    for i in 0..plan.graph.simulators {
        let mut c = plan.child(&exe, "sim");
        c.arg("--index").arg(i.to_string());
        roles.push((format!("sim {i}"), c));
    }
    let mut children: Vec<Running> = Vec::new();
    for (role, mut cmd) in roles {
        match cmd.spawn() {
            Ok(child) => children.push(Running {
                role,
                child,
                status: None,
            }),
            Err(source) => {
                terminate(&mut children);
                return Err(LaunchError::Spawn { role, source });
            }
        }
    }
    loop {
        if stop.load(Ordering::SeqCst) {
            terminate(&mut children);
            return match children[0].status.and_then(|s| s.code()) {
                Some(0) => Ok(true),
                _ => Ok(false),
            };
        }
        for c in children.iter_mut().filter(|c| c.status.is_none()) {
            if let Ok(Some(s)) = c.child.try_wait() {
                c.status = Some(s);
            }
        }
        // The trainer decides: 0 = finished, 130 = interrupted, else failed.
        if let Some(s) = children[0].status {
            let t0 = Instant::now();
            while children.iter().any(|c| c.status.is_none()) && t0.elapsed() < GRACE {
                for c in children.iter_mut().filter(|c| c.status.is_none()) {
                    if let Ok(Some(st)) = c.child.try_wait() {
                        c.status = Some(st);
                    }
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            terminate(&mut children);
            return match s.code() {
                Some(0) => Ok(true),
                Some(130) => Ok(false),
                _ => Err(LaunchError::Child {
                    role: "trainer".into(),
                    status: s,
                }),
            };
        }
        if let Some(bad) = children
            .iter()
            .find(|c| c.status.is_some_and(|s| !s.success()))
        {
            let (role, status) = (bad.role.clone(), bad.status.expect("checked"));
            terminate(&mut children);
            return Err(LaunchError::Child { role, status });
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}
