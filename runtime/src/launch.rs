//! `fgrl launch`: starts the trainer, the policy and the simulator processes
//! of a run as children, supervises them and stops them together.
//!
//! The process graph is checked before anything starts. Children get the
//! run id, the config and the overrides on their command line (an external
//! simulator command gets `FGRL_RUN_ID`, `FGRL_SEAT` and `FGRL_MANAGED=1` in
//! its environment); on Linux each child is also told to receive SIGTERM
//! should the launcher die. When the trainer finishes it tells the policy,
//! which tells the simulators. A child that dies is started again (see
//! [`launch`]); on Ctrl-C / SIGTERM, or when a child keeps dying, the others
//! are sent SIGTERM, and after a grace period SIGKILL.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::config::RunConfig;
use crate::processes::{GraphError, ProcessGraph};
use crate::roles::args::LimitArgs;
use fgrl_ipc::{check_run_id, cleanup_dead_nodes, remove_run_files, IpcError};

/// How long children get to stop after SIGTERM before SIGKILL.
pub(crate) const GRACE: Duration = Duration::from_secs(10);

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
    #[error("starting {role}: {cause}")]
    Spawn {
        /// The child's role.
        role: String,
        /// Why.
        cause: std::io::Error,
    },
    /// A child failed for a reason a restart does not fix.
    #[error("{role} failed (its error is above); the run was stopped with its checkpoint; fix the cause, then continue with `fgrl launch --resume {}`", run_dir.display())]
    Fatal {
        /// The child's role.
        role: String,
        /// Run folder.
        run_dir: PathBuf,
    },
    /// A child died at every start, however slowly.
    #[error("{role} died {deaths} times in a row without the run completing a generation (last: {last}); the run was stopped with its checkpoint; fix the cause, then continue with `fgrl launch --resume {}`", run_dir.display())]
    FailedStarts {
        /// The child's role.
        role: String,
        /// Deaths in a row.
        deaths: usize,
        /// How it died the last time.
        last: String,
        /// Run folder.
        run_dir: PathBuf,
    },
    /// A child kept dying.
    #[error("{role} died {deaths} times within {window_secs:.0} s (last: {last}); the run was stopped with its checkpoint; fix the cause, then continue with `fgrl launch --resume {}`", run_dir.display())]
    GaveUp {
        /// The child's role.
        role: String,
        /// Deaths within the window.
        deaths: usize,
        /// The window, seconds.
        window_secs: f64,
        /// How it died the last time.
        last: String,
        /// Run folder.
        run_dir: PathBuf,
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
    /// New limits on resume (the trainer's flags).
    pub limits: LimitArgs,
    /// No progress bar in the trainer.
    pub quiet: bool,
    /// The checked process graph.
    pub graph: ProcessGraph,
    /// `fgrl host`: what runs in the trainer's seat instead of `fgrl
    /// trainer` (the worker serving a remote trainer's batches).
    pub host_worker: Option<WorkerCommand>,
}

/// The serving process of a worker host (`fgrl host`), in the trainer's seat.
#[derive(Clone, Debug, Default)]
pub struct WorkerCommand {
    /// Arguments after `fgrl host-worker --run-id RUN --config CONFIG [--set ...]`.
    pub args: Vec<String>,
    /// Environment of the child (the token, kept off the command line).
    pub env: Vec<(String, String)>,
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
                limits: LimitArgs::default(),
                quiet: false,
                graph,
                host_worker: None,
            },
            cfg,
        ))
    }

    /// The command line of a child; `restart`: a trainer started again
    /// after it died continues from the run's checkpoint.
    fn child(&self, exe: &Path, role: &str, restart: bool) -> Command {
        self.child_with(exe, role, restart, None)
    }

    /// An fgrl role process: its argv from the role's own argument types
    /// ([`crate::roles::args`]), so flags are named once.
    fn child_with(&self, exe: &Path, role: &str, restart: bool, sim: Option<usize>) -> Command {
        use crate::roles::args::{PolicyArgs, RoleRun, SimArgs, TrainerArgs};
        let run = || RoleRun {
            run_id: self.run_id.clone(),
            config: self.config_path.clone(),
            set: self.overrides.clone(),
            profile_dir: Some(self.run_dir.join(fgrl_ipc::profiler::DIR)),
        };
        if let Some(w) = self.host_worker.as_ref().filter(|_| role == "trainer") {
            // `fgrl host`: the worker serving a remote trainer sits in the
            // trainer's seat.
            let mut c = Command::new(exe);
            c.arg("host-worker")
                .args(run().to_args())
                .args(&w.args)
                .envs(w.env.iter().map(|(k, v)| (k, v)));
            c.env(crate::logging::EVENTS_ENV, self.run_dir.join(LAUNCH_LOG));
            die_with_parent(&mut c);
            return c;
        }
        let args = match role {
            "trainer" => {
                let resume = self.resume || restart;
                TrainerArgs {
                    run_id: self.run_id.clone(),
                    config: (!resume).then(|| self.config_path.clone()),
                    set: if resume {
                        vec![]
                    } else {
                        self.overrides.clone()
                    },
                    out: (!resume).then(|| self.run_dir.clone()),
                    resume: resume.then(|| self.run_dir.clone()),
                    limits: if resume {
                        self.limits
                    } else {
                        LimitArgs::default()
                    },
                    quiet: self.quiet,
                }
                .to_args()
            }
            "policy" => PolicyArgs { run: run() }.to_args(),
            _ => SimArgs {
                run: run(),
                index: sim,
                managed: sim.is_some(),
            }
            .to_args(),
        };
        let mut c = Command::new(exe);
        c.arg(role).args(args);
        c.env(crate::logging::EVENTS_ENV, self.run_dir.join(LAUNCH_LOG));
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
pub(crate) fn default_run_id(cfg: &RunConfig) -> String {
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

/// What a child is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Role {
    Trainer,
    Policy,
    Sim(usize),
    External(usize),
}

impl std::fmt::Display for Role {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Role::Trainer => write!(f, "trainer"),
            Role::Policy => write!(f, "policy"),
            Role::Sim(i) => write!(f, "sim {i}"),
            Role::External(i) => write!(f, "external simulator {i}"),
        }
    }
}

struct Running {
    role: Role,
    child: Child,
    status: Option<ExitStatus>,
    /// When it was (re)started after dying, within the restart window.
    restarts: VecDeque<Instant>,
    /// It died and is started again at this time.
    restart_at: Option<Instant>,
    /// When it was last started.
    started: Instant,
    /// The run's progress mark ([`progress_mark`]) when it was last started.
    mark_at_start: u64,
    /// Deaths in a row with no progress of the run since the start before.
    failed_starts: usize,
}

/// A mark that changes whenever the run completes a generation: the length
/// of its `metrics.csv` (0 before the first).
fn progress_mark(run_dir: &Path) -> u64 {
    std::fs::metadata(run_dir.join(crate::train::files::METRICS)).map_or(0, |m| m.len())
}

/// Counts a death: `progressed` when the run completed a generation since
/// the process was last started. Returns the deaths in a row without progress
/// (a "failed start"), whatever their spacing in time.
pub(crate) fn count_failed_start(failed_starts: &mut usize, progressed: bool) -> usize {
    *failed_starts = if progressed { 0 } else { *failed_starts + 1 };
    *failed_starts
}

/// A process that lived at least this long before it died is started again
/// at once; one that dies sooner waits [`restart_delay`].
pub(crate) const HEALTHY_UPTIME: Duration = Duration::from_secs(2);

/// The pause before restarting a process that died soon after it started:
/// none for the first death within the window, then 0.5 s, doubling up to
/// 5 s (so a process that dies at once is not restarted in a tight loop).
pub(crate) fn restart_delay(deaths_in_window: usize) -> Duration {
    match deaths_in_window {
        0 | 1 => Duration::ZERO,
        k => Duration::from_millis(500u64 << (k - 2).min(4)).min(Duration::from_secs(5)),
    }
}

fn describe(status: &ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exit code {c}"),
        (None, Some(9)) => "signal 9 (SIGKILL)".into(),
        (None, Some(15)) => "signal 15 (SIGTERM)".into(),
        (None, Some(6)) => "signal 6 (SIGABRT)".into(),
        (None, Some(11)) => "signal 11 (SIGSEGV)".into(),
        (None, Some(s)) => format!("signal {s}"),
        _ => status.to_string(),
    }
}

fn terminate(children: &mut [Running]) {
    for c in children.iter_mut().filter(|c| c.status.is_none()) {
        // A child we spawned and have not reaped; it may have just exited.
        let _ = crate::signal::kill(c.child.id(), libc::SIGTERM);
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

/// The run's event file in its folder: JSON lines of the supervisor's and
/// its processes' events (deaths, restarts, lost simulators, requeues,
/// refusals), read with [`crate::logging::read_events`].
pub(crate) const LAUNCH_LOG: &str = "launch.log";

impl LaunchPlan {
    fn command(&self, exe: &Path, role: Role, restart: bool) -> Command {
        match role {
            Role::Trainer => self.child(exe, "trainer", restart),
            Role::Policy => self.child(exe, "policy", restart),
            Role::Sim(i) => self.child_with(exe, "sim", restart, Some(i)),
            Role::External(i) => {
                let words = self
                    .graph
                    .external_command
                    .as_ref()
                    .expect("external children only with a command");
                let mut c = Command::new(&words[0]);
                c.args(&words[1..])
                    .env("FGRL_RUN_ID", &self.run_id)
                    .env("FGRL_SEAT", (self.graph.simulators + i).to_string())
                    .env("FGRL_MANAGED", "1")
                    .env("FGRL_CONFIG", absolute(&self.config_path))
                    .env("FGRL_RUN_DIR", absolute(&self.run_dir));
                if let Some(dir) = self
                    .config_path
                    .parent()
                    .filter(|d| !d.as_os_str().is_empty())
                {
                    c.current_dir(dir);
                }
                die_with_parent(&mut c);
                c
            }
        }
    }
}

/// `p` from the root (the command runs in another folder).
fn absolute(p: &Path) -> PathBuf {
    std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf())
}

fn spawn(plan: &LaunchPlan, exe: &Path, role: Role, restart: bool) -> Result<Child, LaunchError> {
    plan.command(exe, role, restart)
        .spawn()
        .map_err(|cause| LaunchError::Spawn {
            role: role.to_string(),
            cause,
        })
}

/// Starts every process of the plan and supervises them until the trainer
/// finishes (Ok(true)), is interrupted (Ok(false)) or something fails.
///
/// A child that dies (a signal or a non-zero exit) is started again: a
/// trainer from the run's checkpoint, a policy or simulator as it was (the
/// others notice and carry on). A child that dies more than
/// `processes.max_restarts` times within `processes.restart_window` is given
/// up on: the others are stopped (the trainer keeps its checkpoint) and
/// [`LaunchError::GaveUp`] says who and why. Every child is reaped, and the
/// run's shared-memory files are removed when it is over.
pub fn launch(plan: &LaunchPlan, stop: Arc<AtomicBool>) -> Result<bool, LaunchError> {
    let removed = cleanup_dead_nodes(&plan.run_id)?;
    if removed > 0 {
        tracing::info!(
            event = "leftovers_removed",
            processes = removed,
            run_id = %plan.run_id,
            "fgrl launch: removed the leftovers of {removed} dead process(es) of run {}",
            plan.run_id
        );
    }
    // Files of half-created services of killed processes (not owned by any node).
    remove_run_files(&plan.run_id, Duration::from_secs(2))?;
    if removed > 0 {
        // A process killed while it created a service leaves files too young
        // for the pass above (they may have been a starting process's); once
        // they are old enough, and still no process of the run is alive,
        // they go too, before the run's processes trip over them
        // (iceoryx2: "HangsInCreation").
        std::thread::sleep(Duration::from_secs(2));
        remove_run_files(&plan.run_id, Duration::from_secs(2))?;
    }
    let r = supervise(plan, stop);
    // Nothing of the run stays in shared memory.
    cleanup_dead_nodes(&plan.run_id).ok();
    remove_run_files(&plan.run_id, Duration::ZERO).ok();
    r
}

fn supervise(plan: &LaunchPlan, stop: Arc<AtomicBool>) -> Result<bool, LaunchError> {
    let exe = std::env::current_exe().map_err(|cause| LaunchError::Spawn {
        role: "fgrl".into(),
        cause,
    })?;
    if std::fs::create_dir_all(&plan.run_dir).is_ok() {
        if let Err(e) = crate::logging::write_events_to(&plan.run_dir.join(LAUNCH_LOG)) {
            tracing::warn!(
                "fgrl launch: cannot write {}: {e}",
                plan.run_dir.join(LAUNCH_LOG).display()
            );
        }
    }
    let mut children = start_all(plan, &exe)?;
    loop {
        if stop.load(Ordering::SeqCst) {
            terminate(&mut children);
            return match children[0].status.and_then(|s| s.code()) {
                Some(0) => Ok(true),
                _ => Ok(false),
            };
        }
        reap(&mut children);
        // The trainer decides: 0 = finished, 130 = interrupted, else it crashed.
        if let Some(s) = children[0]
            .status
            .filter(|s| matches!(s.code(), Some(0) | Some(130)))
        {
            let t0 = Instant::now();
            while children.iter().any(|c| c.status.is_none()) && t0.elapsed() < GRACE {
                reap(&mut children);
                std::thread::sleep(Duration::from_millis(20));
            }
            terminate(&mut children);
            return Ok(s.code() == Some(0));
        }
        for k in 0..children.len() {
            if let Err(e) = tend(plan, &exe, &mut children[k]) {
                terminate(&mut children);
                return Err(e);
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Starts every process of the plan: the trainer first, then the policy,
/// the simulators and the external seats' command.
fn start_all(plan: &LaunchPlan, exe: &Path) -> Result<Vec<Running>, LaunchError> {
    let mut roles = vec![Role::Trainer, Role::Policy];
    roles.extend((0..plan.graph.simulators).map(Role::Sim));
    if plan.graph.external_command.is_some() {
        roles.extend((0..plan.graph.external_seats).map(Role::External));
    }
    let mut children: Vec<Running> = Vec::new();
    for role in roles {
        match spawn(plan, exe, role, false) {
            Ok(child) => children.push(Running {
                role,
                child,
                status: None,
                restarts: VecDeque::new(),
                restart_at: None,
                started: Instant::now(),
                mark_at_start: progress_mark(&plan.run_dir),
                failed_starts: 0,
            }),
            Err(e) => {
                terminate(&mut children);
                return Err(e);
            }
        }
    }
    Ok(children)
}

/// Notes the exit status of every child that has ended.
fn reap(children: &mut [Running]) {
    for c in children.iter_mut().filter(|c| c.status.is_none()) {
        if let Ok(Some(s)) = c.child.try_wait() {
            c.status = Some(s);
        }
    }
}

/// Looks after one child: starts it again when its restart is due, or
/// decides what its death means (a restart, or the end of the run).
fn tend(plan: &LaunchPlan, exe: &Path, c: &mut Running) -> Result<(), LaunchError> {
    let Some(status) = c.status else {
        return Ok(());
    };
    let role = c.role;
    if let Some(at) = c.restart_at {
        if Instant::now() >= at {
            c.child = spawn(plan, exe, role, true)?;
            c.status = None;
            c.restart_at = None;
            c.started = Instant::now();
            c.mark_at_start = progress_mark(&plan.run_dir);
            tracing::info!(
                event = "restarted",
                role = %role,
                restart = c.restarts.len(),
                pid = c.child.id(),
                "fgrl launch: {role} started again (pid {})",
                c.child.id()
            );
        }
        return Ok(());
    }
    if status.success() && role != Role::Trainer {
        return Ok(()); // stopped when told to (the run is ending)
    }
    let died = describe(&status);
    // fgrl's own processes say so by their exit code (an external
    // command's codes are its own).
    if status.code() == Some(crate::exit::FATAL) && !matches!(role, Role::External(_)) {
        tracing::error!(
            event = "fatal",
            role = %role,
            status = %died,
            "fgrl launch: {role} failed for a reason a restart does not fix (its error is above); stopping the run"
        );
        return Err(LaunchError::Fatal {
            role: role.to_string(),
            run_dir: plan.run_dir.clone(),
        });
    }
    let max = plan.graph.max_restarts;
    let progressed = progress_mark(&plan.run_dir) != c.mark_at_start;
    let in_a_row = count_failed_start(&mut c.failed_starts, progressed);
    if in_a_row > max {
        tracing::error!(
            event = "gave_up",
            why = "failed_starts",
            role = %role,
            status = %died,
            deaths = in_a_row,
            "fgrl launch: {role} died ({died}), {in_a_row} time(s) in a row without the run completing a generation; giving up (processes.max_restarts = {max})"
        );
        return Err(LaunchError::FailedStarts {
            role: role.to_string(),
            deaths: in_a_row,
            last: died,
            run_dir: plan.run_dir.clone(),
        });
    }
    let window = plan.graph.restart_window;
    let now = Instant::now();
    while c.restarts.front().is_some_and(|t| now - *t > window) {
        c.restarts.pop_front();
    }
    if c.restarts.len() >= max {
        let n = c.restarts.len() + 1;
        tracing::error!(
            event = "gave_up",
            why = "restart_window",
            role = %role,
            status = %died,
            deaths = n,
            "fgrl launch: {role} died ({died}), {n} time(s) within {:.0} s; giving up (processes.max_restarts = {max})",
            window.as_secs_f64()
        );
        return Err(LaunchError::GaveUp {
            role: role.to_string(),
            deaths: n,
            window_secs: window.as_secs_f64(),
            last: died,
            run_dir: plan.run_dir.clone(),
        });
    }
    c.restarts.push_back(now);
    let n = c.restarts.len();
    let delay = if now - c.started >= HEALTHY_UPTIME {
        Duration::ZERO
    } else {
        restart_delay(n)
    };
    let when = if delay.is_zero() {
        String::new()
    } else {
        format!(" in {:.1} s", delay.as_secs_f64())
    };
    tracing::warn!(
        event = "died",
        role = %role,
        status = %died,
        restart = n,
        max_restarts = max,
        delay_s = delay.as_secs_f64(),
        "fgrl launch: {role} died ({died}); starting it again{when} (restart {n} of at most {max} within {:.0} s)",
        window.as_secs_f64()
    );
    c.restart_at = Some(now + delay);
    Ok(())
}
