//! Command-line glue of `fgrl cluster` (the trainer), `fgrl host` (a worker
//! host) and `fgrl host-worker` (the host's serving process, started by
//! `fgrl host`); the subcommands are declared in `main.rs` with these
//! argument structs, like [`crate::cli`]'s.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};

use super::host::{probe, serve, HostIdentity, WorkerPlan};
use super::trainer::{run_token, ClusterRunner};
use super::{ClusterConfig, ClusterError};
use crate::config::RunConfig;
use crate::exit;
use crate::launch::{default_run_id, launch, LaunchPlan, WorkerCommand};
use crate::roles::args::{RoleRun, StartArgs};
use crate::train::{Experiment, TrainError};

/// The file of a cluster run folder that keeps the run id (a restarted
/// trainer keeps it, so that its hosts re-join).
pub(crate) const RUN_ID_FILE: &str = "cluster-run-id";
/// The file of a host's folder that names the host's own run id (its
/// iceoryx2 resources).
pub(crate) const LOCAL_RUN_ID_FILE: &str = "local-run-id";

/// `fgrl cluster`: train with the episodes on worker hosts.
#[derive(clap::Args, Debug)]
pub struct ClusterArgs {
    /// The run (on `--resume` the hosts re-join).
    #[command(flatten)]
    pub start: StartArgs,
    /// The run id hosts join (default: from the run name; kept in the run folder).
    #[arg(long, conflicts_with = "resume")]
    pub run_id: Option<String>,
    /// Where to listen (overrides `[cluster] listen`), e.g. `tcp/0.0.0.0:7447`.
    #[arg(long)]
    pub listen: Option<String>,
    /// One line per generation instead of nothing.
    #[arg(long)]
    pub quiet: bool,
}

/// `fgrl host`: a worker host of a `fgrl cluster` run.
#[derive(clap::Args, Debug)]
pub struct HostArgs {
    /// The trainer's endpoint, e.g. `tcp/10.0.0.1:7447`.
    #[arg(long)]
    pub connect: String,
    /// The run's token (default: `$FGRL_CLUSTER_TOKEN`).
    #[arg(long)]
    pub token: Option<String>,
    /// Join only this run.
    #[arg(long)]
    pub run_id: Option<String>,
    /// Environment slots per simulator process (`processes.sim.slots`).
    #[arg(long)]
    pub slots: Option<usize>,
    /// Simulator processes (`processes.sim.count`).
    #[arg(long)]
    pub sims: Option<usize>,
    /// Override a value of the run's config on this host (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// The host's folder: config, logs, profile (default: a new one in $TMPDIR).
    #[arg(long)]
    pub dir: Option<PathBuf>,
    /// The host's name in the trainer's log (default: host-PID).
    #[arg(long)]
    pub name: Option<String>,
    /// A TOML file whose `[cluster]` table sets TLS and the timeout.
    #[arg(long)]
    pub cluster_config: Option<PathBuf>,
    /// Seconds to wait for the trainer's first answer.
    #[arg(long, default_value_t = 120.0)]
    pub wait: f64,
    /// Seconds to wait for a trainer that went away to come back (a
    /// restarted trainer of the run is joined again); past them the host
    /// ends with an error, so that a batch job frees its allocation.
    #[arg(long, default_value_t = 600.0)]
    pub rejoin_wait: f64,
    /// Run the host, its policy and its simulators on these CPUs only
    /// (`1`, `0-3`, `0,2`: as `taskset -c`), as on a machine of their own:
    /// for several hosts on one large machine. The policy then sees only
    /// these cores (its lanes pin to them).
    #[arg(long, value_name = "LIST")]
    pub cpus: Option<String>,
}

/// `fgrl host-worker`: the serving process `fgrl host` starts.
#[derive(clap::Args, Debug)]
pub struct HostWorkerArgs {
    /// The host's own run (its run id, the run's config as the host wrote
    /// it, overrides, profile folder), as every role process takes it.
    #[command(flatten)]
    pub run: RoleRun,
    /// The trainer's endpoint.
    #[arg(long)]
    pub connect: String,
    /// The cluster run.
    #[arg(long)]
    pub cluster_run: String,
    /// The host's id (16 hex digits).
    #[arg(long)]
    pub host_id: String,
    /// The host's name.
    #[arg(long)]
    pub name: String,
    /// Slots offered.
    #[arg(long)]
    pub slots: usize,
    /// `[cluster]` settings (TLS, timeout).
    #[arg(long)]
    pub cluster_config: Option<PathBuf>,
    /// Seconds to wait for a trainer that went away (`fgrl host --rejoin-wait`).
    #[arg(long, default_value_t = 600.0)]
    pub rejoin_wait: f64,
}

/// The `[cluster]` table of a TOML file (defaults without a file).
fn cluster_table(path: Option<&Path>) -> Result<ClusterConfig> {
    let Some(p) = path else {
        return Ok(ClusterConfig::default());
    };
    let text = std::fs::read_to_string(p).with_context(|| p.display().to_string())?;
    let t: toml::Table = toml::from_str(&text).with_context(|| p.display().to_string())?;
    let c = match t.get("cluster") {
        None => ClusterConfig::default(),
        Some(v) => v
            .clone()
            .try_into()
            .map_err(|e| ClusterError::Config(format!("{}: [cluster]: {e}", p.display())))?,
    };
    Ok(c)
}

fn stop_flag() -> Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    ctrlc::set_handler(move || s.store(true, Ordering::SeqCst))
        .context("installing the Ctrl-C handler")?;
    Ok(stop)
}

/// Opens the trainer's session and hands the experiment its cluster
/// runner; returns the run's stop flag.
fn start_runner(exp: &mut Experiment, cc: ClusterConfig, run_id: &str) -> Result<Arc<AtomicBool>> {
    let token = run_token(&cc, exp.run_dir())?;
    let stop = stop_flag()?;
    // The hosts get the config without the token (they presented it).
    let mut for_hosts = exp.config().clone();
    if let Some(t) = for_hosts.cluster.as_mut() {
        t.remove("token");
    }
    let runner = ClusterRunner::start(
        &cc,
        run_id,
        token,
        for_hosts.to_toml(),
        exp.policy().num_levels(),
        Some(exp.run_dir().join(fgrl_ipc::profiler::DIR)),
        exp.config().run.checkpoint_every,
        stop.clone(),
    )?;
    exp.set_runner(Box::new(runner));
    Ok(stop)
}

/// `fgrl cluster`.
pub fn cluster_cmd(a: ClusterArgs) -> Result<i32> {
    // The `[cluster]` table with `--listen` applied, checked before the
    // run folder is made.
    let cluster_config = |cfg: &RunConfig| -> Result<ClusterConfig> {
        let mut cc = ClusterConfig::from_run(cfg)?;
        if let Some(l) = &a.listen {
            cc.listen = l.clone();
        }
        cc.check_tls(true)?;
        Ok(cc)
    };
    // A run folder this call made, removed again when the trainer cannot start.
    let mut made = None;
    let set = a
        .start
        .overrides()
        .map_err(|e| anyhow::anyhow!("fgrl cluster: {e}"))?;
    let (mut exp, run_id) = match &a.start.resume {
        Some(dir) => {
            let exp = Experiment::resume_with(dir, a.start.limits.into())?;
            let id = std::fs::read_to_string(dir.join(RUN_ID_FILE))
                .with_context(|| format!("{}: not a `fgrl cluster` run folder", dir.display()))?;
            (exp, id.trim().to_string())
        }
        None => {
            let path = a.start.config.as_ref().expect("clap: config or resume");
            let cfg = RunConfig::load(path, &set)?;
            cluster_config(&cfg)?;
            let id = a.run_id.clone().unwrap_or_else(|| default_run_id(&cfg));
            fgrl_ipc::check_run_id(&id)?;
            let dir = a
                .start
                .out
                .clone()
                .unwrap_or_else(|| crate::run_folder::default_dir(&cfg));
            if !dir.exists() {
                made = Some(dir.clone());
            }
            let exp = Experiment::create(cfg, &dir)?;
            std::fs::write(dir.join(RUN_ID_FILE), format!("{id}\n"))?;
            (exp, id)
        }
    };
    let cc = cluster_config(exp.config())?;
    let started = start_runner(&mut exp, cc, &run_id);
    let stop = match started {
        Ok(stop) => stop,
        Err(e) => {
            if let Some(dir) = made {
                let _ = std::fs::remove_dir_all(dir);
            }
            return Err(e);
        }
    };
    let target = exp.config().run.generation_limit();

    let quiet = a.quiet;
    let result = exp.run(&stop, |r| {
        if !quiet {
            eprintln!(
                "gen {}/{target}: eval return {:.3} | {:.2}s/gen",
                r.generation + 1,
                r.eval_return.last().copied().unwrap_or(f64::NAN),
                r.wall_seconds
            );
        }
    });
    match result {
        Ok(true) => {
            // The hosts stop with the run.
            exp.finish_runner();
            Ok(exit::OK)
        }
        Ok(false) | Err(TrainError::Interrupted) => {
            exp.mark_interrupted()?;
            Ok(exit::INTERRUPTED)
        }
        Err(e) => {
            exp.mark_interrupted().ok();
            Err(e.into())
        }
    }
}

/// `fgrl host`.
pub fn host_cmd(a: HostArgs) -> Result<i32> {
    if let Some(list) = &a.cpus {
        restrict_host_to(list)?;
    }
    let token = match a.token.clone() {
        Some(t) => t,
        None => std::env::var("FGRL_CLUSTER_TOKEN")
            .ok()
            .filter(|t| !t.is_empty())
            .context("fgrl host needs the run's token: --token or $FGRL_CLUSTER_TOKEN (the trainer keeps a generated one in RUN_DIR/cluster-token)")?,
    };
    let mut cc = cluster_table(a.cluster_config.as_deref())?;
    cc.connect = a.connect.clone();
    let host = fgrl_ipc::protocol::random_id();
    let mut me = HostIdentity {
        host,
        name: a
            .name
            .clone()
            .unwrap_or_else(|| format!("host-{}", std::process::id())),
        token: token.clone(),
        run_id: a.run_id.clone(),
        slots: 0,
    };
    let welcome = probe(&cc, &me, Duration::from_secs_f64(a.wait.max(0.0)))?;
    let dir = a.dir.clone().unwrap_or_else(|| {
        std::env::temp_dir().join(format!("fgrl-host-{}-{host:016x}", welcome.run_id))
    });
    std::fs::create_dir_all(&dir).with_context(|| dir.display().to_string())?;
    let config_path = dir.join("config.toml");
    std::fs::write(&config_path, &welcome.config_toml)
        .with_context(|| config_path.display().to_string())?;
    let mut set = a.set.clone();
    if let Some(n) = a.sims {
        set.push(format!("processes.sim.count={n}"));
    }
    if let Some(n) = a.slots {
        set.push(format!("processes.sim.slots={n}"));
    }
    // The worker queues up to MAX_HELD_PARTS parts at the host's policy;
    // last, so that no --set of the host's lowers it.
    set.push(format!(
        "processes.policy.batch_queue={}",
        super::dispatch::HOST_BATCH_QUEUE
    ));
    let local_id = format!("host-{:08x}", host as u32);
    // Named in the host's folder: what to clean up after a host killed with SIGKILL.
    std::fs::write(dir.join(LOCAL_RUN_ID_FILE), format!("{local_id}\n"))?;
    let (mut plan, _) = LaunchPlan::new(&config_path, &set, dir.clone(), false, Some(local_id))?;
    me.slots = plan.graph.simulators * plan.graph.slots + plan.graph.external_seats;
    let mut args = vec![
        "--connect".to_string(),
        a.connect.clone(),
        "--cluster-run".into(),
        welcome.run_id.clone(),
        "--host-id".into(),
        format!("{host:016x}"),
        "--name".into(),
        me.name.clone(),
        "--slots".into(),
        me.slots.to_string(),
        "--rejoin-wait".into(),
        a.rejoin_wait.max(0.0).to_string(),
    ];
    if let Some(p) = &a.cluster_config {
        args.extend(["--cluster-config".to_string(), p.display().to_string()]);
    }
    plan.host_worker = Some(WorkerCommand {
        args,
        env: vec![("FGRL_CLUSTER_TOKEN".into(), token)],
    });
    eprintln!(
        "fgrl host: {} admitted to run {}: {} simulator process(es) × {} slots, in {}",
        me.name,
        welcome.run_id,
        plan.graph.simulators,
        plan.graph.slots,
        dir.display()
    );
    let stop = stop_flag()?;
    Ok(match launch(&plan, stop)? {
        true => exit::OK,
        false => exit::INTERRUPTED,
    })
}

/// `fgrl host --cpus LIST`: this process and all it starts on `LIST`.
fn restrict_host_to(list: &str) -> Result<()> {
    use crate::roles::{allowed_cpus, parse_cpu_list, restrict_to_cpus};
    let cpus = parse_cpu_list(list).map_err(|e| anyhow::anyhow!("--cpus: {e}"))?;
    let allowed = allowed_cpus();
    let missing: Vec<String> = cpus
        .iter()
        .filter(|c| !allowed.contains(c))
        .map(|c| c.to_string())
        .collect();
    if !missing.is_empty() {
        anyhow::bail!(
            "--cpus {list}: CPU {} not available to this process (it may use {:?})",
            missing.join(", "),
            allowed
        );
    }
    restrict_to_cpus(&cpus).with_context(|| format!("--cpus {list}"))
}

/// `fgrl host-worker`.
pub fn host_worker_cmd(a: HostWorkerArgs) -> Result<i32> {
    let config = RunConfig::load(&a.run.config, &a.run.set)?;
    let mut cluster = cluster_table(a.cluster_config.as_deref())?;
    cluster.connect = a.connect.clone();
    let host = u64::from_str_radix(&a.host_id, 16).context("--host-id: 16 hex digits")?;
    let token = std::env::var("FGRL_CLUSTER_TOKEN").unwrap_or_default();
    let plan = WorkerPlan {
        local_run_id: a.run.run_id,
        config,
        cluster,
        me: HostIdentity {
            host,
            name: a.name,
            token,
            run_id: Some(a.cluster_run),
            slots: a.slots,
        },
        profile_dir: a.run.profile_dir,
        rejoin_wait: Duration::from_secs_f64(a.rejoin_wait.max(0.0)),
    };
    match serve(plan) {
        Ok(()) => Ok(exit::OK),
        Err(ClusterError::Stopped) | Err(ClusterError::Ipc(fgrl_ipc::IpcError::Stopped)) => {
            Ok(exit::INTERRUPTED)
        }
        // A restart fixes neither: the supervisor must end the host.
        Err(e @ (ClusterError::Refused(_) | ClusterError::NoTrainer(_))) => {
            eprintln!("fgrl host-worker: error: {e}");
            Ok(exit::FATAL)
        }
        Err(e) => Err(e.into()),
    }
}
