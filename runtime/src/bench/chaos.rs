//! `fgrl bench chaos`: a launched run soaked in faults for `--seconds`
//! (default 60), then compared with the same run undisturbed.
//!
//! The run (default `configs/launch/clustering-fgnn.toml`) has two `fgrl
//! sim` processes and one external seat, served by a simulator of the
//! bench's own (the hidden `fgrl bench-chaos-sim`) that sends a bad value
//! (NaN or an infinity, as a reward or an observation) every 1 to 5 s.
//! Every 1 to 4 s the bench injects one fault at random:
//!
//! * SIGKILL of a simulator, of the policy or of the trainer;
//! * SIGSTOP of a simulator (the policy's `processes.sim.timeout`, 1.5 s
//!   here, finds it; it is managed, so the policy kills it), or of the
//!   policy for 2 s (then SIGCONT).
//!
//! At the end the run is stopped (SIGINT: every completed generation is in
//! its metrics), and the same config is launched undisturbed, with a clean
//! simulator on the external seat, for as many generations. Figures:
//! faults injected per kind, bad values sent and sessions dropped for them,
//! restarts, generations, whether the disturbed run survived (it was still
//! running when stopped), and whether its figures equal the undisturbed
//! run's (`chaos.same_figures`).

use std::fs::File;
use std::path::Path;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use rand::{Rng, SeedableRng};

use super::suite::{BenchLog, ClusteringBench};
use crate::config::RunConfig;
use crate::metrics::without_timing;
use crate::rollout::EnvPrototype;
use crate::signal::child_with_args;
use fgrl_ipc::agent::AgentDecl;
use fgrl_ipc::client::{serve, ClientOptions};
use fgrl_ipc::profiler::Profiler;
use fgrl_sim::{Env, EnvSpec, EpisodeStats, StepOutcome};

/// Soak length when `--seconds` is left at its default (3 s is a throughput
/// window, not a soak).
pub(crate) const DEFAULT_SECONDS: f64 = 60.0;

/// Overrides of the soaked run (and of the undisturbed one).
fn chaos_sets(generations: u64) -> Vec<String> {
    vec![
        format!("run.generations={generations}"),
        "processes.sim.count=2".into(),
        "processes.external.count=1".into(),
        "processes.external.command=none".into(),
        "processes.sim.timeout=1.5".into(),
        // Faults come every few seconds for minutes: the restart limits are
        // for processes that cannot start, not for a soak.
        "processes.max_restarts=100000".into(),
        "run.checkpoint_every=1".into(),
    ]
}

fn launch(
    config: &Path,
    sets: &[String],
    dir: &Path,
    run_id: &str,
    err: &Path,
) -> anyhow::Result<Child> {
    let mut c = super::runtime::fgrl_command("launch", config, sets, dir)?;
    c.arg("--run-id").arg(run_id);
    Ok(c.stdout(Stdio::null()).stderr(File::create(err)?).spawn()?)
}

fn chaos_sim(config: &Path, run_id: &str, clean: bool, err: &Path) -> anyhow::Result<Child> {
    let mut c = Command::new(std::env::current_exe()?);
    c.args(["bench-chaos-sim", "--run-id", run_id, "--config"])
        .arg(config);
    if clean {
        c.arg("--clean");
    }
    Ok(c.stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(File::create(err)?)
        .spawn()?)
}

/// Signals a child of the launcher this bench started.
fn signal(pid: u32, sig: libc::c_int) -> bool {
    crate::signal::kill(pid, sig).is_ok()
}

fn count(path: &Path, needle: &str) -> usize {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .matches(needle)
        .count()
}

fn metrics_rows(dir: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join(crate::train::files::METRICS)).unwrap_or_default();
    without_timing(&text)
}

/// Runs the suite.
pub(crate) fn chaos_suite(opts: &ClusteringBench, log: &mut BenchLog) -> anyhow::Result<()> {
    let seconds = if opts.seconds == 3.0 {
        DEFAULT_SECONDS
    } else {
        opts.seconds
    };
    let tmp = tempfile::tempdir()?;
    let id = format!("chaos-{}", std::process::id());
    let soaked = tmp.path().join("soaked");
    let mut run = launch(
        opts.config,
        &chaos_sets(1_000_000_000),
        &soaked,
        &id,
        &tmp.path().join("soaked.err"),
    )?;
    let sim_err = tmp.path().join("chaos-sim.err");
    let mut bad_sim = chaos_sim(opts.config, &id, false, &sim_err)?;
    let t0 = Instant::now();
    let (kinds, injected, died_early) = inject_faults(&mut run, seconds)?;
    let survived = died_early.is_none();
    if survived {
        // The launcher this bench started: stop it as Ctrl-C does.
        let _ = crate::signal::kill(run.id(), libc::SIGINT);
    }
    let st = run.wait()?;
    let _ = crate::signal::kill(bad_sim.id(), libc::SIGTERM);
    bad_sim.wait().ok();
    let soak_wall = t0.elapsed().as_secs_f64();
    let rows = metrics_rows(&soaked);
    let generations = rows.len().saturating_sub(1) as u64;
    if generations == 0 {
        bail!(
            "the soaked run completed no generation ({st}):\n{}",
            std::fs::read_to_string(tmp.path().join("soaked.err")).unwrap_or_default()
        );
    }

    // The same run, undisturbed, for as many generations.
    let (calm_rows, calm_wall) = calm_run(opts, generations, tmp.path())?;
    let same = calm_rows == rows;

    let err = tmp.path().join("soaked.err");
    // What happened, from the run's events (not from message text).
    let events = crate::logging::read_events(&soaked.join(crate::launch::LAUNCH_LOG));
    let lost: Vec<_> = events
        .iter()
        .filter(|e| e.kind() == Some("lost_simulator"))
        .collect();
    log.record("chaos.seconds", soak_wall, "s of faults");
    for (k, n) in kinds.iter().zip(injected) {
        log.record(&format!("chaos.injected.{k}"), n as f64, "faults");
    }
    let bad = count(&sim_err, "chaos-sim: sending");
    log.record(
        "chaos.injected.bad_values",
        bad as f64,
        "non-finite values sent",
    );
    let total = injected.iter().sum::<usize>() + bad;
    log.record("chaos.injected.total", total as f64, "faults");
    log.record(
        "chaos.dropped_for_bad_values",
        lost.iter()
            .filter(|e| {
                e.str("reason")
                    .is_some_and(|r| r.contains("must be finite"))
            })
            .count() as f64,
        "sessions the policy dropped for a non-finite value",
    );
    log.record(
        "chaos.lost_simulators",
        lost.len() as f64,
        "sessions the policy dropped (any reason)",
    );
    log.record(
        "chaos.restarts",
        events
            .iter()
            .filter(|e| e.kind() == Some("died") && e.process() == Some("launch"))
            .count() as f64,
        "processes the launcher started again",
    );
    log.record(
        "chaos.survived",
        if survived { 1.0 } else { 0.0 },
        "1 when the run was still going when the soak ended",
    );
    log.record(
        "chaos.faults_survived",
        if survived { total as f64 } else { f64::NAN },
        "faults",
    );
    log.record(
        "chaos.generations",
        generations as f64,
        "generations in the soak",
    );
    log.record("chaos.soaked_wall_s", soak_wall, "s");
    log.record(
        "chaos.calm_wall_s",
        calm_wall,
        "s (same generations, no faults)",
    );
    log.record(
        "chaos.same_figures",
        if same { 1.0 } else { 0.0 },
        "1 when the soaked run's metrics equal the undisturbed run's",
    );
    if let Some(st) = died_early {
        bail!(
            "the run ended during the soak ({st}):\n{}",
            std::fs::read_to_string(&err).unwrap_or_default()
        );
    }
    Ok(())
}

/// The five kinds of fault the soak injects, in the order of their counts.
const FAULT_KINDS: [&str; 5] = [
    "sigkill.sim",
    "sigkill.policy",
    "sigkill.trainer",
    "sigstop.sim",
    "sigstop.policy",
];

/// Faults every 1-4 s for `seconds` (a fixed random schedule): the counts
/// injected per kind, and the launcher's status if the run ended early.
fn inject_faults(
    run: &mut Child,
    seconds: f64,
) -> anyhow::Result<([&'static str; 5], [usize; 5], Option<ExitStatus>)> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(0xc4a05);
    let kinds = FAULT_KINDS;
    let t0 = Instant::now();
    let mut injected = [0usize; 5];
    let mut died_early = None;
    while t0.elapsed().as_secs_f64() < seconds {
        std::thread::sleep(Duration::from_millis(rng.random_range(1000..4000)));
        if let Some(st) = run.try_wait()? {
            died_early = Some(st);
            break;
        }
        let k = rng.random_range(0..kinds.len());
        let sim = rng.random_range(0..2usize).to_string();
        let pid = match k {
            0 | 3 => child_with_args(run.id(), &["sim", "--index", &sim, "--managed"]),
            1 | 4 => child_with_args(run.id(), &["policy"]),
            _ => child_with_args(run.id(), &["trainer"]),
        };
        let Some(pid) = pid else {
            continue; // between a death and its restart
        };
        let ok = match k {
            0..=2 => signal(pid, libc::SIGKILL),
            3 => signal(pid, libc::SIGSTOP),
            _ => {
                let stopped = signal(pid, libc::SIGSTOP);
                std::thread::sleep(Duration::from_secs(2));
                stopped && signal(pid, libc::SIGCONT)
            }
        };
        if ok {
            injected[k] += 1;
        }
    }
    Ok((kinds, injected, died_early))
}

/// The soaked run's config undisturbed for `generations`: its metrics rows
/// (time columns aside) and its wall time.
fn calm_run(
    opts: &ClusteringBench,
    generations: u64,
    tmp: &Path,
) -> anyhow::Result<(Vec<String>, f64)> {
    let calm = tmp.join("calm");
    let calm_id = format!("chaos-calm-{}", std::process::id());
    let mut run = launch(
        opts.config,
        &chaos_sets(generations),
        &calm,
        &calm_id,
        &tmp.join("calm.err"),
    )?;
    let mut good_sim = chaos_sim(opts.config, &calm_id, true, &tmp.join("calm-sim.err"))?;
    let t1 = Instant::now();
    let cst = run.wait()?;
    let calm_wall = t1.elapsed().as_secs_f64();
    good_sim.wait().ok();
    if !cst.success() {
        bail!(
            "the undisturbed run failed ({cst}):\n{}",
            std::fs::read_to_string(tmp.join("calm.err")).unwrap_or_default()
        );
    }
    Ok((metrics_rows(&calm), calm_wall))
}

/// An environment that sends a bad value (NaN or an infinity, as the reward
/// or the first observation value) every 1 to 5 s of its process; the
/// schedule is shared by every slot.
struct Injector {
    inner: Box<dyn Env>,
    next: Arc<Mutex<(Instant, rand::rngs::StdRng)>>,
}

impl Env for Injector {
    fn spec(&self) -> &EnvSpec {
        self.inner.spec()
    }
    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        self.inner.reset(seed, obs)
    }
    fn step(&mut self, actions: &[f32], obs: &mut [f32]) -> StepOutcome {
        let mut out = self.inner.step(actions, obs);
        let mut g = self.next.lock().unwrap_or_else(|e| e.into_inner());
        if Instant::now() >= g.0 {
            let wait = g.1.random_range(1000..5000);
            let (value, reward) = match g.1.random_range(0..4) {
                0 => (f32::NAN, true),
                1 => (f32::INFINITY, true),
                2 => (f32::NAN, false),
                _ => (f32::NEG_INFINITY, false),
            };
            g.0 = Instant::now() + Duration::from_millis(wait);
            eprintln!(
                "chaos-sim: sending {value} as the {}",
                if reward { "reward" } else { "observation" }
            );
            if reward {
                out.reward = value;
            } else if let Some(o) = obs.first_mut() {
                *o = value;
            }
        }
        out
    }
    fn episode_stats(&self) -> EpisodeStats {
        self.inner.episode_stats()
    }
}

/// The hidden `fgrl bench-chaos-sim`: serves the config's environment on a
/// free external seat, sending bad values unless `clean`, until SIGTERM.
pub fn chaos_sim_process(run_id: &str, config: &Path, clean: bool) -> anyhow::Result<()> {
    let cfg = RunConfig::load(config, &[])?;
    let proto = EnvPrototype::new(&cfg.env)?;
    let slots = 8;
    let next = Arc::new(Mutex::new((
        Instant::now() + Duration::from_secs(2),
        rand::rngs::StdRng::seed_from_u64(u64::from(std::process::id())),
    )));
    let mut envs: Vec<Box<dyn Env>> = (0..slots)
        .map(|_| {
            let inner = proto.instantiate();
            if clean {
                inner
            } else {
                Box::new(Injector {
                    inner,
                    next: next.clone(),
                }) as Box<dyn Env>
            }
        })
        .collect();
    let agent = AgentDecl::of_spec("chaos-sim", proto.spec());
    let opts = ClientOptions {
        join_timeout: Duration::from_secs(120),
        ..ClientOptions::default()
    };
    let mut prof = Profiler::new("external", 0, None);
    match serve(run_id, &mut envs, &agent, &opts, &mut prof) {
        Ok(()) => Ok(()),
        Err(e) if e.is_stop() => Ok(()),
        Err(e) => Err(e).context("chaos simulator"),
    }
}
