//! `fgrl analyse reach RUN_DIR`: how far each worker's own action can turn
//! its state change towards the goal it was sent, one step at a time.
//!
//! Why: a MuJoCo worker earns `1 + cos(g, s' − s)` per step. In every run
//! so far that reward sits at its baseline (cos ≈ 0): the workers do not
//! follow their goals. Either they cannot (one torque per limb moves the
//! limb's 19-value state change too little to steer its direction) or they
//! could and the extrinsic return pays more for something else. This
//! tells the two apart without training.
//!
//! One evaluation episode of the run's best parameters (the episode of
//! `fgrl eval --seed SEED`). At every step, before the real step, each
//! actuated worker's action is replaced by each of `actions` values evenly
//! spaced over `[−1, 1]` (the others keep theirs), the step is simulated
//! from the same `qpos`/`qvel` on a second environment, and the worker's
//! `cos(g, s' − s)` recorded. Per worker, over the episode's steps:
//!
//! - `own`: the cosine its policy's action gives (the intrinsic reward − 1);
//! - `best` / `worst`: the largest / smallest over the candidate actions (and
//!   its own): what a greedy one-step follower would earn, and the least;
//! - `control`: mean ‖Δs(+1) − Δs(−1)‖ over mean ‖Δs(own)‖, how much of the
//!   state change the action moves at all;
//! - `aligned`: mean |cos(g, Δs(+1) − Δs(−1))|, how well the goal lines up
//!   with the one direction the worker's torque moves its state change in.
//!   When the action dominates the state change, `best` is about this; for
//!   goals blind to that direction it is about √(2/(π·19)) ≈ 0.18.
//!
//! And, over the actuated workers, each column group's share of ‖Δs‖²:
//! which part of the state the cosine is about. The replay check compares
//! the branch step with the worker's own action against the real step.
//!
//! One step is what the reward pays for: goals held over several steps
//! (`model.goal_periods`) are still scored step by step.

use std::fmt::Write as _;
use std::path::Path;

use fgrl_policy::{change_alignment, Policy};
use fgrl_sim::mujoco::ModularMujocoEnv;
use fgrl_sim::Env;

use crate::config::RunConfig;
use crate::rollout::{build_parts, EnvPrototype, EpisodeCursor, Next};
use crate::train::{load_best_for, run_folder_config, TrainError};
use crate::trajectory::eval_episode_seed;

/// The limb-state column groups of SMP's observation row
/// ([`fgrl_sim::mujoco`]'s table): name and columns.
pub const COLUMN_GROUPS: [(&str, std::ops::Range<usize>); 7] = [
    ("position", 0..3),
    ("linear velocity", 3..6),
    ("angular velocity", 6..9),
    ("orientation", 9..12),
    ("limb type", 12..16),
    ("joint angle", 16..17),
    ("joint range", 17..19),
];

/// Errors of the reach analysis.
#[derive(Debug, thiserror::Error)]
pub enum ReachError {
    /// The run could not be loaded or rebuilt.
    #[error(transparent)]
    Run(#[from] TrainError),
    /// The run is not one this analysis applies to.
    #[error("{path}: {message}")]
    Unsupported {
        /// The run's config file.
        path: String,
        /// Why.
        message: String,
    },
}

/// One worker's figures, means over the episode's steps.
#[derive(Clone, Debug, PartialEq)]
pub struct WorkerReach {
    /// Node name.
    pub name: String,
    /// Whether an actuator reads its action (the torso's is discarded).
    pub actuated: bool,
    /// Mean `cos(g, Δs)` with the policy's own action.
    pub own: f64,
    /// Mean of the largest cosine over the candidate actions.
    pub best: f64,
    /// Mean of the smallest.
    pub worst: f64,
    /// Mean `‖Δs(+1) − Δs(−1)‖` over mean `‖Δs(own)‖`.
    pub control: f64,
    /// Mean `|cos(g, Δs(+1) − Δs(−1))|`.
    pub aligned: f64,
}

/// The analysis of one episode.
#[derive(Clone, Debug)]
pub struct ReachReport {
    /// Steps of the episode.
    pub steps: usize,
    /// Candidate actions per worker and step.
    pub actions: usize,
    /// Per worker (graph node).
    pub workers: Vec<WorkerReach>,
    /// Per [`COLUMN_GROUPS`] entry: its mean share of ‖Δs‖² over the
    /// actuated workers and steps.
    pub group_share: Vec<f64>,
    /// Largest |branch − real| of a worker's `1 + cos` with its own action,
    /// over the steps (the replay check: near 0).
    pub replay_error: f64,
    /// The episode's workers' intrinsic reward per step, as the policy
    /// computed it (1 + the mean of `own` over all nodes, when no node's
    /// state change is zero).
    pub intrinsic_per_step: f64,
}

impl ReachReport {
    /// Means over the actuated workers: (own, best, worst, control, aligned).
    pub fn actuated_means(&self) -> (f64, f64, f64, f64, f64) {
        let a: Vec<&WorkerReach> = self.workers.iter().filter(|w| w.actuated).collect();
        let n = a.len().max(1) as f64;
        let mean = |f: fn(&WorkerReach) -> f64| a.iter().map(|w| f(w)).sum::<f64>() / n;
        (
            mean(|w| w.own),
            mean(|w| w.best),
            mean(|w| w.worst),
            mean(|w| w.control),
            mean(|w| w.aligned),
        )
    }

    /// The tables as Markdown.
    pub fn markdown(&self) -> String {
        let mut s = String::from(
            "| worker | actuated | own cos | best cos | worst cos | control | aligned |\n|---|---|---|---|---|---|---|\n",
        );
        for w in &self.workers {
            let _ = writeln!(
                s,
                "| {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |",
                w.name,
                if w.actuated { "yes" } else { "no" },
                w.own,
                w.best,
                w.worst,
                w.control,
                w.aligned
            );
        }
        let (own, best, worst, control, aligned) = self.actuated_means();
        let _ = writeln!(
            s,
            "| **actuated, mean** | | **{own:.3}** | **{best:.3}** | **{worst:.3}** | **{control:.3}** | **{aligned:.3}** |"
        );
        s += "\n| state columns | share of ‖Δs‖² |\n|---|---|\n";
        for ((name, cols), share) in COLUMN_GROUPS.iter().zip(&self.group_share) {
            let _ = writeln!(s, "| {name} ({}..{}) | {share:.3} |", cols.start, cols.end);
        }
        s
    }

    /// The per-worker table as CSV.
    pub fn csv(&self) -> String {
        let mut s = String::from("worker,actuated,own_cos,best_cos,worst_cos,control,aligned\n");
        for w in &self.workers {
            let _ = writeln!(
                s,
                "{},{},{},{},{},{},{}",
                w.name, w.actuated, w.own, w.best, w.worst, w.control, w.aligned
            );
        }
        s
    }
}

/// Runs the analysis on the best parameters of `run_dir`.
pub fn reach(run_dir: &Path, seed: u64, actions: usize) -> Result<ReachReport, ReachError> {
    let config_path = run_folder_config(run_dir)?;
    let config = RunConfig::load(&config_path, &[]).map_err(TrainError::from)?;
    let (proto, policy) = build_parts(&config).map_err(TrainError::from)?;
    let unsupported = |message: &str| ReachError::Unsupported {
        path: config_path.display().to_string(),
        message: message.to_string(),
    };
    let EnvPrototype::Mujoco(env) = proto else {
        return Err(unsupported(
            "reach needs a MuJoCo environment (env.kind = \"mujoco\")",
        ));
    };
    if !policy.is_feudal() || policy.num_levels() < 2 {
        return Err(unsupported(
            "reach needs a feudal model (FGNN or FDS): workers with goals",
        ));
    }
    let best = load_best_for(run_dir, &policy)?;
    let params: Vec<&[f32]> = best.params.iter().map(|p| p.as_slice()).collect();
    Ok(reach_episode(
        &policy,
        &params,
        &config,
        &env,
        eval_episode_seed(seed),
        actions,
    ))
}

/// The analysis of one episode from `episode_seed` with `params`, on
/// clones of `env`. `actions` is clamped to at least 2 (the ends of
/// `[−1, 1]`).
pub fn reach_episode(
    policy: &Policy,
    params: &[&[f32]],
    config: &RunConfig,
    env: &ModularMujocoEnv,
    episode_seed: u64,
    actions: usize,
) -> ReachReport {
    let mut main = env.clone();
    let mut branch = env.clone();
    let spec = main.spec().clone();
    let (n, obs_dim, sd) = (spec.graph.num_nodes(), spec.obs_dim, spec.state_dim);
    let k = actions.max(2);
    let grid: Vec<f32> = (0..k)
        .map(|i| -1.0 + 2.0 * i as f32 / (k - 1) as f32)
        .collect();
    let mut actuated = vec![false; n];
    for &node in main.actuator_nodes() {
        actuated[node] = true;
    }

    let mut obs = vec![0.0f32; spec.obs_len()];
    let mut next = vec![0.0f32; spec.obs_len()];
    let mut branch_obs = vec![0.0f32; spec.obs_len()];
    let mut act = vec![0.0f32; spec.action_len()];
    let mut trial = vec![0.0f32; spec.action_len()];
    let mut cursor = EpisodeCursor::new(policy);
    cursor.begin(policy);
    main.reset(episode_seed, &mut obs);
    // A branch environment is stepped from states set by hand: reset it once.
    branch.reset(episode_seed, &mut branch_obs);

    // Per node: own, best, worst, ‖Δs(+1) − Δs(−1)‖, ‖Δs(own)‖, aligned.
    let mut sums = vec![[0.0f64; 6]; n];
    let mut group = vec![0.0f64; COLUMN_GROUPS.len()];
    let mut group_steps = 0usize;
    let (mut replay_error, mut intrinsic_sum) = (0.0f64, 0.0f64);
    let mut steps = 0usize;
    let row = |o: &[f32], i: usize| -> Vec<f32> { o[i * obs_dim..i * obs_dim + sd].to_vec() };
    let cols = policy.worker_goal_columns();
    loop {
        cursor.act(policy, params, &obs, &mut act);
        let goals = cursor.state().goals(0);
        let gd = goals.len() / n;
        let (qpos, qvel) = (main.qpos().to_vec(), main.qvel().to_vec());
        let mut step_from = |actions: &[f32], out: &mut [f32]| {
            branch.set_state(&qpos, &qvel);
            branch.step(actions, out);
        };
        // The policy's own actions, on the branch (the replay check).
        step_from(&act, &mut branch_obs);
        let own_after: Vec<Vec<f32>> = (0..n).map(|i| row(&branch_obs, i)).collect();
        let outcome = main.step(&act, &mut next);
        for (i, s_own) in own_after.iter().enumerate() {
            let g = &goals[i * gd..(i + 1) * gd];
            let s0 = row(&obs, i);
            let d_own = difference(s_own, &s0);
            let c_own = cosine(g, &s0, s_own, cols);
            let c_real = cosine(g, &s0, &row(&next, i), cols);
            replay_error = replay_error.max((c_own - c_real).abs());
            let (mut best, mut worst) = (c_own, c_own);
            let (mut swing, mut aligned) = (0.0, 0.0);
            if actuated[i] {
                trial.copy_from_slice(&act);
                // The state after the smallest and the largest torque.
                let mut ends = (Vec::new(), Vec::new());
                for (j, &a) in grid.iter().enumerate() {
                    trial[i] = a;
                    step_from(&trial, &mut branch_obs);
                    let s1 = row(&branch_obs, i);
                    let c = cosine(g, &s0, &s1, cols);
                    best = best.max(c);
                    worst = worst.min(c);
                    if j == 0 {
                        ends.0 = s1;
                    } else if j == k - 1 {
                        ends.1 = s1;
                    }
                }
                // Δs(+1) − Δs(−1) is s(+1) − s(−1).
                swing = norm(&difference(&ends.1, &ends.0));
                aligned = cosine(g, &ends.0, &ends.1, cols).abs();
                let total: f64 = d_own.iter().map(|x| x * x).sum();
                if total > 0.0 {
                    for (share, (_, cols)) in group.iter_mut().zip(COLUMN_GROUPS.iter()) {
                        let part: f64 = d_own[cols.clone()].iter().map(|x| x * x).sum();
                        *share += part / total;
                    }
                    group_steps += 1;
                }
            }
            let s = &mut sums[i];
            s[0] += c_own;
            s[1] += best;
            s[2] += worst;
            s[3] += swing;
            s[4] += norm(&d_own);
            s[5] += aligned;
        }
        steps += 1;
        let done = cursor.record(
            policy,
            &config.reward,
            params,
            &next,
            outcome.reward,
            outcome.terminated,
            outcome.truncated,
        );
        intrinsic_sum += f64::from(cursor.r_int()[0]);
        obs.copy_from_slice(&next);
        if done == Next::Done {
            break;
        }
    }

    let per_step = steps.max(1) as f64;
    let workers = (0..n)
        .map(|i| WorkerReach {
            name: spec.graph.node_names[i].clone(),
            actuated: actuated[i],
            own: sums[i][0] / per_step,
            best: sums[i][1] / per_step,
            worst: sums[i][2] / per_step,
            control: if sums[i][4] > 0.0 {
                sums[i][3] / sums[i][4]
            } else {
                0.0
            },
            aligned: sums[i][5] / per_step,
        })
        .collect();
    ReachReport {
        steps,
        actions: k,
        workers,
        group_share: group
            .iter()
            .map(|g| g / group_steps.max(1) as f64)
            .collect(),
        replay_error,
        intrinsic_per_step: intrinsic_sum / per_step,
    }
}

fn norm(x: &[f64]) -> f64 {
    x.iter().map(|v| v * v).sum::<f64>().sqrt()
}

/// `after − before`, in f64.
fn difference(after: &[f32], before: &[f32]) -> Vec<f64> {
    after
        .iter()
        .zip(before)
        .map(|(&a, &b)| f64::from(a) - f64::from(b))
        .collect()
}

/// The cosine the intrinsic reward uses ([`change_alignment`], over the
/// state columns the workers' goals are over); −1 when the goal or the
/// change is zero (the reward then pays the node nothing, as `1 + cos` with
/// cos = −1).
fn cosine(g: &[f32], s0: &[f32], s1: &[f32], columns: &[usize]) -> f64 {
    change_alignment(g, s0, s1, columns).map_or(-1.0, f64::from)
}
