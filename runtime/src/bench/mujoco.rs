//! `fgrl bench mujoco`: what the modular MuJoCo environments and the policy
//! cost on top of the physics, per agent, on one thread and on all cores.
//!
//! Three figures per agent and thread count, in environment steps per
//! second (one step = `frame_skip` calls of `mj_step`), measured on the
//! *same* episodes so the ratios compare like with like. Each thread first
//! records a workload: training episodes for `--seconds / 3` (their seeds and
//! actions, with the optimiser's initial means). Then it runs each recorded
//! episode through three loops, one after the other and [`REPEATS`] times
//! over, before it goes on to the next episode (so a slow spell of a shared
//! machine, which lasts longer than an episode, slows the three alike):
//! 1. `train_<model>`: the training inner loop ([`Slot::run_episode`](crate::rollout::Slot::run_episode):
//!    the model's forward pass, the environment step with observations, the
//!    intrinsic reward) on the workload's seeds;
//! 2. `env`: the recorded actions replayed through [`fgrl_sim::Env::step`]
//!    (observations, reward, termination; no policy);
//! 3. `raw`: the recorded actions written to `ctrl` of a bare `MjData` and
//!    `mj_step` called `frame_skip` times per step (no observation).
//!
//! Replays start from the same reset states, so all three simulate the same
//! physics, step for step (the step counts are checked). `*_steps_per_second`
//! is wall-clock throughput (the first repeat, resets included). Every step is
//! also timed on its own; `*_steps_per_busy_second` divides the steps by the
//! sum over steps of each step's best time across the repeats, which removes
//! the time other processes took the core (on a shared machine the wall
//! figures swing by tens of percent). The ratios `env_over_raw` (target
//! ≥ 0.9) and `train_over_raw` (target ≥ 0.7) are of the busy-second rates.
//!
//! `--config DIR` measures `DIR/{walker,humanoid,cheetah,hopper}.toml` (the
//! default, `configs`); `--config FILE` one MuJoCo run config.

use super::suite::{BenchLog, ClusteringBench};

/// The run configs measured when `--config` is a folder.
pub(crate) const SUITE_CONFIGS: [&str; 4] = ["walker", "humanoid", "cheetah", "hopper"];

/// How many times each loop runs on the workload.
pub(crate) const REPEATS: usize = 3;

/// Runs the MuJoCo suite (needs the `mujoco` feature).
pub(crate) fn mujoco_suite(opts: &ClusteringBench, log: &mut BenchLog) -> anyhow::Result<()> {
    #[cfg(feature = "mujoco")]
    {
        imp::run(opts, log)
    }
    #[cfg(not(feature = "mujoco"))]
    {
        let _ = (opts, log);
        anyhow::bail!("fgrl was built without the `mujoco` feature")
    }
}

#[cfg(feature = "mujoco")]
mod imp {
    use std::path::PathBuf;
    use std::sync::Arc;
    use std::time::Instant;

    use anyhow::bail;

    use fgrl_policy::{Policy, RewardConfig};
    use fgrl_sim::mujoco::mujoco_rs::prelude::{MjData, MjModel};
    use fgrl_sim::mujoco::ModularMujocoEnv;
    use fgrl_sim::Env;

    use super::{REPEATS, SUITE_CONFIGS};
    use crate::bench::suite::{BenchLog, ClusteringBench};
    use crate::config::{EnvConfig, RunConfig};
    use crate::rollout::{EnvPrototype, Slot};
    use crate::train::build_parts;
    use fgrl_ipc::seeds::mix_seed;

    /// Reference training inner loop, Walker-7 FGNN, one core (steps/s).
    const REFERENCE_TRAIN_WALKER: f64 = 340.0;

    /// One recorded episode: its reset seed and its action batches, concatenated.
    struct Episode {
        seed: u64,
        actions: Vec<f32>,
    }

    /// One run of a loop over the workload: wall seconds and each step's seconds.
    #[derive(Default)]
    struct Timing {
        wall: f64,
        steps: Vec<f64>,
    }

    impl Timing {
        /// One more episode, begun at `start`, with its steps' seconds.
        fn add(&mut self, start: Instant, steps: Vec<f64>) {
            self.wall += start.elapsed().as_secs_f64();
            self.steps.extend(steps);
        }
    }

    /// Per thread and loop: the first run's wall seconds and the per-step best times.
    #[derive(Clone, Default)]
    struct Figures {
        steps: u64,
        wall: f64,
        busy: f64,
    }

    impl Figures {
        /// From the repeats of one loop (the first gives the wall time).
        fn from_runs<'a>(runs: impl Iterator<Item = &'a Timing> + Clone) -> Self {
            let first = runs.clone().next().expect("at least one repeat");
            let n = first.steps.len();
            let busy = (0..n)
                .map(|i| {
                    runs.clone()
                        .map(|r| r.steps[i])
                        .fold(f64::INFINITY, f64::min)
                })
                .sum();
            Figures {
                steps: n as u64,
                wall: first.wall,
                busy,
            }
        }
    }

    /// Summed over threads: steps per wall second and per busy second.
    fn rates(f: &[Figures]) -> (f64, f64) {
        let per = |t: fn(&Figures) -> f64| -> f64 {
            f.iter().map(|x| x.steps as f64 / t(x).max(1e-12)).sum()
        };
        (per(|x| x.wall), per(|x| x.busy))
    }

    fn threads_label(t: usize) -> String {
        if t == 1 {
            "1_thread".into()
        } else {
            format!("{t}_threads")
        }
    }

    /// Runs `f(worker)` on `threads` threads at once and collects the results.
    fn on_threads<T: Send>(threads: usize, f: impl Fn(usize) -> T + Sync) -> Vec<T> {
        std::thread::scope(|s| {
            let handles: Vec<_> = (0..threads)
                .map(|w| {
                    let f = &f;
                    s.spawn(move || f(w))
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("bench thread panicked"))
                .collect()
        })
    }

    pub(super) fn run(opts: &ClusteringBench, log: &mut BenchLog) -> anyhow::Result<()> {
        let paths: Vec<PathBuf> = if opts.config.is_dir() {
            SUITE_CONFIGS
                .iter()
                .map(|n| opts.config.join(format!("{n}.toml")))
                .collect()
        } else {
            vec![opts.config.to_path_buf()]
        };
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let mut thread_counts = vec![1];
        if cores > 1 {
            thread_counts.push(cores);
        }
        for path in &paths {
            let config = RunConfig::load(path, &[])?;
            let EnvConfig::Mujoco(mc) = &config.env else {
                bail!(
                    "{}: not a MuJoCo config (env.kind = \"mujoco\")",
                    path.display()
                );
            };
            let (proto, policy) = build_parts(&config)?;
            let EnvPrototype::Mujoco(env) = &proto else {
                bail!("{}: not a MuJoCo environment", path.display());
            };
            let means = crate::train::initial_means(&config, &policy)?;
            let params: Vec<&[f32]> = means.iter().map(|p| p.as_slice()).collect();
            let agent = mc.agent.name();
            let model = format!("{:?}", config.model.kind).to_lowercase();
            let frame_skip = mc.frame_skip;
            for &threads in &thread_counts {
                let per_thread: Vec<anyhow::Result<[Figures; 3]>> = on_threads(threads, |w| {
                    let mut slot = Slot::new(&proto, &policy);
                    let reward = &config.reward;
                    let workload =
                        record(&mut slot, &policy, &params, reward, w, opts.seconds / 3.0);
                    // Per repeat: the train, env and raw loops' timings.
                    let mut repeats: Vec<[Timing; 3]> =
                        (0..REPEATS).map(|_| Default::default()).collect();
                    let mut env_replay = EnvReplay::new(env);
                    let mut raw = RawReplay::new(env, frame_skip);
                    // One episode at a time through all three loops, each
                    // repeated: a slow spell of the shared machine then
                    // slows the three alike instead of one of them.
                    for ep in &workload {
                        for [train, env_loop, raw_loop] in &mut repeats {
                            let t = Instant::now();
                            train.add(t, time_train(&mut slot, &policy, &params, reward, ep));
                            let t = Instant::now();
                            env_loop.add(t, env_replay.replay(ep));
                            let t = Instant::now();
                            raw_loop.add(t, raw.replay(ep));
                        }
                    }
                    let n = repeats[0][0].steps.len();
                    if let Some(bad) = repeats.iter().flatten().find(|r| r.steps.len() != n) {
                        bail!(
                            "{agent}: a replay took {} steps, the training loop {n}",
                            bad.steps.len()
                        );
                    }
                    Ok([0, 1, 2].map(|k| Figures::from_runs(repeats.iter().map(|r| &r[k]))))
                });
                let per_thread = per_thread.into_iter().collect::<anyhow::Result<Vec<_>>>()?;
                let column =
                    |k: usize| rates(&per_thread.iter().map(|f| f[k].clone()).collect::<Vec<_>>());
                let ((train, train_busy), (env_wall, env_busy), (raw_wall, raw_busy)) =
                    (column(0), column(1), column(2));
                let tl = threads_label(threads);
                let name = |what: &str| format!("mujoco.{agent}.{what}.{tl}");
                for (what, wall, busy) in [
                    ("raw".to_string(), raw_wall, raw_busy),
                    ("env".to_string(), env_wall, env_busy),
                    (format!("train_{model}"), train, train_busy),
                ] {
                    log.record(&name(&format!("{what}_steps_per_second")), wall, "steps/s");
                    log.record(
                        &name(&format!("{what}_steps_per_busy_second")),
                        busy,
                        "steps/s",
                    );
                }
                log.record(
                    &name("env_over_raw"),
                    env_busy / raw_busy,
                    "ratio (target >= 0.9)",
                );
                log.record(
                    &name("train_over_raw"),
                    train_busy / raw_busy,
                    "ratio (target >= 0.7)",
                );
                if threads == 1 {
                    log.record(
                        &format!("mujoco.{agent}.{model}_forward_and_intrinsic_us_per_step"),
                        1e6 * (1.0 / train_busy - 1.0 / env_busy),
                        "us",
                    );
                    log.record(
                        &format!("mujoco.{agent}.observation_us_per_step"),
                        1e6 * (1.0 / env_busy - 1.0 / raw_busy),
                        "us",
                    );
                    if agent == "walker_7_main" && model == "fgnn" {
                        log.record(
                            "mujoco.walker_7_main.train_fgnn_speedup_vs_reference",
                            train_busy / REFERENCE_TRAIN_WALKER,
                            "x (reference: 340 steps/s/core)",
                        );
                    }
                }
            }
        }
        Ok(())
    }

    /// Runs training episodes for `seconds`, recording their seeds and actions.
    fn record(
        slot: &mut Slot,
        policy: &Policy,
        params: &[&[f32]],
        reward: &RewardConfig,
        worker: usize,
        seconds: f64,
    ) -> Vec<Episode> {
        let mut episodes = Vec::new();
        let start = Instant::now();
        while start.elapsed().as_secs_f64() < seconds || episodes.is_empty() {
            let seed = mix_seed(&[worker as u64, episodes.len() as u64, 7]);
            let mut actions = Vec::new();
            slot.run_episode_observed(policy, params, reward, seed, |v| {
                if v.step.is_some() {
                    actions.extend_from_slice(v.actions);
                }
            });
            episodes.push(Episode { seed, actions });
        }
        episodes
    }

    /// One episode of the training inner loop, on the workload's seed: each
    /// step's seconds, from one view of the episode to the next (act, env
    /// step, intrinsic reward).
    fn time_train(
        slot: &mut Slot,
        policy: &Policy,
        params: &[&[f32]],
        reward: &RewardConfig,
        ep: &Episode,
    ) -> Vec<f64> {
        let mut steps = Vec::new();
        let mut last = Instant::now();
        slot.run_episode_observed(policy, params, reward, ep.seed, |v| {
            let now = Instant::now();
            if v.step.is_some() {
                steps.push((now - last).as_secs_f64());
            }
            last = now;
        });
        steps
    }

    /// The recorded actions through [`Env::step`] (observations, reward,
    /// termination; no policy).
    struct EnvReplay {
        env: ModularMujocoEnv,
        obs: Vec<f32>,
        width: usize,
    }

    impl EnvReplay {
        fn new(proto: &ModularMujocoEnv) -> Self {
            EnvReplay {
                env: proto.clone(),
                obs: vec![0.0; proto.spec().obs_len()],
                width: proto.spec().action_len(),
            }
        }

        /// One episode: each step's seconds (the reset outside the clock).
        fn replay(&mut self, ep: &Episode) -> Vec<f64> {
            let mut steps = Vec::new();
            self.env.reset(ep.seed, &mut self.obs);
            for a in ep.actions.chunks_exact(self.width) {
                let t = Instant::now();
                let done = self.env.step(a, &mut self.obs).done();
                steps.push(t.elapsed().as_secs_f64());
                if done {
                    break;
                }
            }
            steps
        }
    }

    /// The recorded actions written to `ctrl` of a bare `MjData`, from the
    /// environment's reset states.
    struct RawReplay {
        resetter: ModularMujocoEnv,
        obs: Vec<f32>,
        data: MjData<Arc<MjModel>>,
        nodes: Vec<usize>,
        width: usize,
        frame_skip: usize,
    }

    impl RawReplay {
        fn new(proto: &ModularMujocoEnv, frame_skip: usize) -> Self {
            RawReplay {
                resetter: proto.clone(),
                obs: vec![0.0; proto.spec().obs_len()],
                data: proto.data().clone(),
                nodes: proto.actuator_nodes().to_vec(),
                width: proto.spec().action_len(),
                frame_skip,
            }
        }

        /// One episode: each step's seconds (the reset outside the clock).
        fn replay(&mut self, ep: &Episode) -> Vec<f64> {
            // The environment's reset state (noise drawn from the seed).
            self.resetter.reset(ep.seed, &mut self.obs);
            let data = &mut self.data;
            data.reset();
            data.qpos_mut().copy_from_slice(self.resetter.qpos());
            data.qvel_mut().copy_from_slice(self.resetter.qvel());
            data.forward();
            let mut steps = Vec::new();
            for a in ep.actions.chunks_exact(self.width) {
                let t = Instant::now();
                for (c, &node) in data.ctrl_mut().iter_mut().zip(&self.nodes) {
                    *c = f64::from(a[node]);
                }
                for _ in 0..self.frame_skip {
                    data.step();
                }
                steps.push(t.elapsed().as_secs_f64());
            }
            steps
        }
    }
}
