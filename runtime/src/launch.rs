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
use fgrl_ipc::{check_run_id, cleanup_dead_nodes, remove_run_files, IpcError};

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
    /// New generation target on resume.
    pub generations: Option<u64>,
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
                generations: None,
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
        let mut c = Command::new(exe);
        if let Some(w) = self.host_worker.as_ref().filter(|_| role == "trainer") {
            c.arg("host-worker").arg("--run-id").arg(&self.run_id);
            c.arg("--config").arg(&self.config_path);
            for o in &self.overrides {
                c.arg("--set").arg(o);
            }
            c.arg("--profile-dir")
                .arg(self.run_dir.join(fgrl_ipc::profiler::DIR));
            c.args(&w.args).envs(w.env.iter().map(|(k, v)| (k, v)));
            die_with_parent(&mut c);
            return c;
        }
        c.arg(role).arg("--run-id").arg(&self.run_id);
        if role == "trainer" && (self.resume || restart) {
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
                .arg(self.run_dir.join(fgrl_ipc::profiler::DIR));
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
pub fn count_failed_start(failed_starts: &mut usize, progressed: bool) -> usize {
    *failed_starts = if progressed { 0 } else { *failed_starts + 1 };
    *failed_starts
}

/// A process that lived at least this long before it died is started again
/// at once; one that dies sooner waits [`restart_delay`].
pub const HEALTHY_UPTIME: Duration = Duration::from_secs(2);

/// The pause before restarting a process that died soon after it started:
/// none for the first death within the window, then 0.5 s, doubling up to
/// 5 s (so a process that dies at once is not restarted in a tight loop).
pub fn restart_delay(deaths_in_window: usize) -> Duration {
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

/// The supervisor's notes: stderr and `RUN_DIR/launch.log` (appended).
struct Log {
    file: Option<std::fs::File>,
    t0: Instant,
}

impl Log {
    fn open(run_dir: &Path) -> Self {
        let file = std::fs::create_dir_all(run_dir)
            .and_then(|_| {
                std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(run_dir.join(LAUNCH_LOG))
            })
            .ok();
        Log {
            file,
            t0: Instant::now(),
        }
    }

    fn note(&mut self, msg: &str) {
        use std::io::Write;
        eprintln!("fgrl launch: {msg}");
        if let Some(f) = self.file.as_mut() {
            let _ = writeln!(f, "{:.3} {msg}", self.t0.elapsed().as_secs_f64());
        }
    }
}

/// The supervisor's log in the run folder: one line per start, death and
/// restart, with seconds since the launch.
pub const LAUNCH_LOG: &str = "launch.log";

impl LaunchPlan {
    fn command(&self, exe: &Path, role: Role, restart: bool) -> Command {
        match role {
            Role::Trainer => self.child(exe, "trainer", restart),
            Role::Policy => self.child(exe, "policy", restart),
            Role::Sim(i) => {
                let mut c = self.child(exe, "sim", restart);
                c.arg("--index").arg(i.to_string()).arg("--managed");
                c
            }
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
        eprintln!(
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
    let mut roles = vec![Role::Trainer, Role::Policy];
    roles.extend((0..plan.graph.simulators).map(Role::Sim));
    if plan.graph.external_command.is_some() {
        roles.extend((0..plan.graph.external_seats).map(Role::External));
    }
    let mut log = Log::open(&plan.run_dir);
    let mut children: Vec<Running> = Vec::new();
    for role in roles {
        match spawn(plan, &exe, role, false) {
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
    let window = plan.graph.restart_window;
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
        // The trainer decides: 0 = finished, 130 = interrupted, else it crashed.
        if let Some(s) = children[0]
            .status
            .filter(|s| matches!(s.code(), Some(0) | Some(130)))
        {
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
            return Ok(s.code() == Some(0));
        }
        for k in 0..children.len() {
            let Some(status) = children[k].status else {
                continue;
            };
            let role = children[k].role;
            if let Some(at) = children[k].restart_at {
                if Instant::now() >= at {
                    match spawn(plan, &exe, role, true) {
                        Ok(child) => {
                            children[k].child = child;
                            children[k].status = None;
                            children[k].restart_at = None;
                            children[k].started = Instant::now();
                            children[k].mark_at_start = progress_mark(&plan.run_dir);
                        }
                        Err(e) => {
                            terminate(&mut children);
                            return Err(e);
                        }
                    }
                }
                continue;
            }
            if status.success() && role != Role::Trainer {
                continue; // stopped when told to (the run is ending)
            }
            // fgrl's own processes say so by their exit code (an external
            // command's codes are its own).
            if status.code() == Some(crate::exit::FATAL) && !matches!(role, Role::External(_)) {
                log.note(&format!(
                    "{role} failed for a reason a restart does not fix (its error is above); stopping the run"
                ));
                terminate(&mut children);
                return Err(LaunchError::Fatal {
                    role: role.to_string(),
                    run_dir: plan.run_dir.clone(),
                });
            }
            let progressed = progress_mark(&plan.run_dir) != children[k].mark_at_start;
            let in_a_row = count_failed_start(&mut children[k].failed_starts, progressed);
            if in_a_row > plan.graph.max_restarts {
                log.note(&format!(
                    "{role} died ({}), {in_a_row} time(s) in a row without the run completing a generation; giving up (processes.max_restarts = {})",
                    describe(&status),
                    plan.graph.max_restarts
                ));
                terminate(&mut children);
                return Err(LaunchError::FailedStarts {
                    role: role.to_string(),
                    deaths: in_a_row,
                    last: describe(&status),
                    run_dir: plan.run_dir.clone(),
                });
            }
            let now = Instant::now();
            let restarts = &mut children[k].restarts;
            while restarts.front().is_some_and(|t| now - *t > window) {
                restarts.pop_front();
            }
            if restarts.len() >= plan.graph.max_restarts {
                let n = restarts.len() + 1;
                log.note(&format!(
                    "{role} died ({}), {n} time(s) within {:.0} s; giving up (processes.max_restarts = {})",
                    describe(&status),
                    window.as_secs_f64(),
                    plan.graph.max_restarts
                ));
                terminate(&mut children);
                return Err(LaunchError::GaveUp {
                    role: role.to_string(),
                    deaths: n,
                    window_secs: window.as_secs_f64(),
                    last: describe(&status),
                    run_dir: plan.run_dir.clone(),
                });
            }
            restarts.push_back(now);
            let n = restarts.len();
            let delay = if now - children[k].started >= HEALTHY_UPTIME {
                Duration::ZERO
            } else {
                restart_delay(n)
            };
            let when = if delay.is_zero() {
                String::new()
            } else {
                format!(" in {:.1} s", delay.as_secs_f64())
            };
            log.note(&format!(
                "{role} died ({}); starting it again{when} (restart {n} of at most {} within {:.0} s)",
                describe(&status),
                plan.graph.max_restarts,
                window.as_secs_f64()
            ));
            children[k].restart_at = Some(now + delay);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}
