//! `fgrl bench faults`: what a crash costs a run of `fgrl launch`.
//!
//! Launches the config (default `configs/launch/clustering-fgnn.toml`) twice
//! with the same seed: once untouched, once while simulators
//! ([`SIM_KILLS`], alternating between the two) and then the policy
//! ([`POLICY_KILLS`]) are killed with SIGKILL, one kill every
//! [`KILL_EVERY`]. From the supervisor's and the policy's stderr lines it
//! times, per kill:
//!
//! * `faults.sim.detect_ms`: SIGKILL → the policy drops the simulator and
//!   queues its unfinished episodes again;
//! * `faults.sim.recover_ms`: SIGKILL → the replacement simulator has joined;
//! * `faults.policy.recover_ms`: SIGKILL → the restarted policy has both
//!   simulators back;
//! * `faults.cost_per_kill_s`: extra wall time of the whole run per kill,
//!   and `faults.extra_generation_s_per_kill`: the same from the
//!   generations' own wall times (less exposed to the machine's noise than
//!   the whole run's). Median times are reported; the run's figures are the
//!   same with and without the kills (`faults.same_figures`, and the crash
//!   tests).

use std::fs::File;
use std::path::Path;
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};

use super::runtime::{fgrl_command, metrics_column};
use super::suite::{BenchLog, ClusteringBench};
use crate::logging::{read_events, LoggedEvent};
use crate::metrics::median;
use crate::metrics::without_timing;

/// Simulator kills timed.
pub(crate) const SIM_KILLS: usize = 6;
/// Policy kills timed.
pub(crate) const POLICY_KILLS: usize = 3;
/// Time between kills.
pub(crate) const KILL_EVERY: Duration = Duration::from_millis(2500);

struct Watched {
    child: Child,
    err: std::path::PathBuf,
    dir: std::path::PathBuf,
}

impl Watched {
    fn text(&self) -> String {
        std::fs::read_to_string(&self.err).unwrap_or_default()
    }

    /// The run's events so far (`launch.log`).
    fn events(&self) -> Vec<LoggedEvent> {
        read_events(&self.dir.join(crate::launch::LAUNCH_LOG))
    }

    /// Polls the run's events (every 2 ms) until `done` holds for those
    /// after the first `from`; the elapsed time since `t0`.
    fn wait_for(
        &mut self,
        from: usize,
        t0: Instant,
        done: impl Fn(&[LoggedEvent]) -> bool,
    ) -> anyhow::Result<Option<f64>> {
        loop {
            let ev = self.events();
            if done(ev.get(from..).unwrap_or(&[])) {
                return Ok(Some(t0.elapsed().as_secs_f64() * 1e3));
            }
            if self.child.try_wait()?.is_some() || t0.elapsed() > Duration::from_secs(60) {
                return Ok(None);
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    fn pid_of(&self, words: &[&str]) -> Option<u32> {
        crate::signal::child_with_args(self.child.id(), words)
    }

    fn kill(&self, words: &[&str]) -> anyhow::Result<()> {
        let pid = self
            .pid_of(words)
            .with_context(|| format!("no child {words:?}"))?;
        // A child of the launcher this bench started.
        crate::signal::kill(pid, libc::SIGKILL).with_context(|| format!("kill {pid}"))?;
        Ok(())
    }
}

/// Simulators among `events` that joined the policy (at `seat`, or any).
fn joined(events: &[LoggedEvent], seat: Option<u64>) -> usize {
    events
        .iter()
        .filter(|e| e.kind() == Some("joined") && seat.is_none_or(|s| e.u64("seat") == Some(s)))
        .count()
}

fn launch(config: &Path, sets: &[String], dir: &Path, err: &Path) -> anyhow::Result<Watched> {
    let child = fgrl_command("launch", config, sets, dir)?
        .stdout(Stdio::null())
        .stderr(File::create(err)?)
        .spawn()?;
    Ok(Watched {
        child,
        err: err.to_path_buf(),
        dir: dir.to_path_buf(),
    })
}

/// Generations for a run long enough for every kill, with room after the
/// last one: seconds per generation from a probe run's own figures, the
/// first generation left out (its process time includes start-up, and its
/// first generation warms up: either makes the runs too short for every
/// kill), with half as many generations again as margin for the kills' cost.
fn generations_for_kills(opts: &ClusteringBench, tmp: &Path, kills: usize) -> anyhow::Result<u64> {
    let span = KILL_EVERY.as_secs_f64() * (kills as f64 + 2.0);
    let probe_sets = vec![
        "run.generations=3".to_string(),
        "processes.sim.count=2".into(),
        "run.checkpoint_every=1000".into(),
    ];
    let probe = tmp.join("probe");
    let mut w = launch(opts.config, &probe_sets, &probe, &tmp.join("probe.err"))?;
    let st = w.child.wait()?;
    if !st.success() {
        bail!("fgrl launch {}: {st}\n{}", opts.config.display(), w.text());
    }
    let walls = metrics_column(&probe, "wall_seconds")?;
    let later = &walls[1.min(walls.len())..];
    let per_gen = later.iter().sum::<f64>() / later.len().max(1) as f64;
    Ok(((1.5 * span / per_gen.max(1e-3)).ceil() as u64).max(10))
}

/// What the kills of a run measured, in ms from each kill.
#[derive(Default)]
struct KillTimes {
    /// Until the policy reported a killed simulator lost.
    detect: Vec<f64>,
    /// Until the killed simulator's seat joined again.
    recover: Vec<f64>,
    /// Until both simulators joined a restarted policy process.
    policy_recover: Vec<f64>,
}

/// Kills `kills` processes of the launched run `w`, one every
/// [`KILL_EVERY`]: first simulators (alternating seats), then the policy.
fn kill_in_turn(w: &mut Watched, kills: usize) -> anyhow::Result<KillTimes> {
    let mut t = KillTimes::default();
    for k in 0..kills {
        std::thread::sleep(KILL_EVERY);
        if w.child.try_wait()?.is_some() {
            break;
        }
        let from = w.events().len();
        let t0 = Instant::now();
        if k < SIM_KILLS {
            let i = (k % 2).to_string();
            w.kill(&["sim", "--index", &i, "--managed"])?;
            let seat = k as u64 % 2;
            let lost = |e: &[LoggedEvent]| e.iter().any(|e| e.kind() == Some("lost_simulator"));
            if let Some(ms) = w.wait_for(from, t0, lost)? {
                t.detect.push(ms);
            }
            if let Some(ms) = w.wait_for(from, t0, |e| joined(e, Some(seat)) >= 1)? {
                t.recover.push(ms);
            }
        } else {
            w.kill(&["policy"])?;
            if let Some(ms) = w.wait_for(from, t0, |e| joined(e, None) >= 2)? {
                t.policy_recover.push(ms);
            }
        }
    }
    Ok(t)
}

/// Runs the suite.
pub(crate) fn faults_suite(opts: &ClusteringBench, log: &mut BenchLog) -> anyhow::Result<()> {
    let tmp = tempfile::tempdir()?;
    let kills = SIM_KILLS + POLICY_KILLS;
    let generations = generations_for_kills(opts, tmp.path(), kills)?;
    let sets = vec![
        format!("run.generations={generations}"),
        "processes.sim.count=2".into(),
        "run.checkpoint_every=1000".into(),
    ];

    let mut base = launch(
        opts.config,
        &sets,
        &tmp.path().join("base"),
        &tmp.path().join("base.err"),
    )?;
    let t0 = Instant::now();
    let st = base.child.wait()?;
    let base_wall = t0.elapsed().as_secs_f64();
    if !st.success() {
        bail!("baseline launch: {st}\n{}", base.text());
    }

    let mut w = launch(
        opts.config,
        &sets,
        &tmp.path().join("faulty"),
        &tmp.path().join("faulty.err"),
    )?;
    let t_start = Instant::now();
    w.wait_for(0, t_start, |e| joined(e, None) >= 2)?
        .context("the simulators never joined")?;
    let KillTimes {
        mut detect,
        mut recover,
        mut policy_recover,
    } = kill_in_turn(&mut w, kills)?;
    let st = w.child.wait()?;
    let faulty_wall = t_start.elapsed().as_secs_f64();
    if !st.success() {
        bail!("launch with kills: {st}\n{}", w.text());
    }
    let done = detect.len() + policy_recover.len();
    let f = |d: &Path| std::fs::read_to_string(d.join(crate::train::files::METRICS));
    let same = without_timing(&f(&base.dir)?) == without_timing(&f(&w.dir)?);
    log.record(
        "faults.generations",
        generations as f64,
        "generations per run",
    );
    log.record("faults.sim.kills", detect.len() as f64, "simulators killed");
    log.record("faults.sim.detect_ms.median", median(&mut detect), "ms");
    log.record("faults.sim.recover_ms.median", median(&mut recover), "ms");
    log.record(
        "faults.policy.kills",
        policy_recover.len() as f64,
        "policy processes killed",
    );
    log.record(
        "faults.policy.recover_ms.median",
        median(&mut policy_recover),
        "ms (until both simulators are back)",
    );
    log.record("faults.base_wall_s", base_wall, "s");
    log.record("faults.faulty_wall_s", faulty_wall, "s");
    log.record(
        "faults.cost_per_kill_s",
        (faulty_wall - base_wall) / done.max(1) as f64,
        "s of extra wall time per kill",
    );
    // Generations with a kill run longer; the excess over the median
    // generation, less the same excess of the untouched run, per kill.
    let excess = |d: &Path| -> anyhow::Result<f64> {
        let mut w = metrics_column(d, "wall_seconds")?;
        let m = median(&mut w);
        Ok(w.iter()
            .filter(|x| x.is_finite())
            .map(|x| (x - m).max(0.0))
            .sum())
    };
    log.record(
        "faults.extra_generation_s_per_kill",
        (excess(&w.dir)? - excess(&base.dir)?) / done.max(1) as f64,
        "s (generation wall times above the median, killed run minus untouched run, per kill)",
    );
    log.record(
        "faults.same_figures",
        if same { 1.0 } else { 0.0 },
        "1 when the killed run's metrics equal the untouched run's",
    );
    Ok(())
}
