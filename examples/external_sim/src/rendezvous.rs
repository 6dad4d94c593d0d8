//! The rendezvous task: `N` point masses in the plane, linked in a chain,
//! must gather at one point.
//!
//! * Node `i` observes `[x, y, vx, vy, x - x̄, y - ȳ]`, where `(x̄, ȳ)` is the
//!   mean position of its graph neighbours (its own position when it has
//!   none), followed by `extra` zeros (a test knob that makes the declaration
//!   wrong on purpose).
//! * Its action is a force `(ux, uy)`, each value clamped to [-1, 1].
//! * Semi-implicit Euler with linear damping, unit mass:
//!   `v += DT · (FORCE · u - DAMPING · v)`, then `x += DT · v`.
//! * Reward per step: `-(mean distance of the nodes to their centroid)
//!   - 0.01 · mean |u|²`.
//! * Initial positions are uniform in [-1, 1]² from
//!   `ChaCha8Rng::seed_from_u64(seed)`, velocities zero: an episode is a
//!   function of its reset seed.
//! * Episodes are truncated after `MAX_STEPS` steps and never terminated.
//!   Success: the final mean distance to the centroid is below
//!   `SUCCESS_RADIUS`.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use fgrl_sim::{ActionSpace, AgentGraph, Env, EnvSpec, EpisodeStats, StepOutcome};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Observation values per node (without the test-only extra zeros).
pub const OBS_DIM: usize = 6;
/// Action values per node.
pub const ACTION_DIM: usize = 2;
/// Episode length: the step that reaches it is reported as truncated.
pub const MAX_STEPS: usize = 50;
/// Integration step, seconds.
pub const DT: f32 = 0.1;
/// Force per unit of action.
pub const FORCE: f32 = 1.0;
/// Linear damping, 1/s.
pub const DAMPING: f32 = 1.0;
/// Weight of the action cost in the reward.
pub const ACTION_COST: f32 = 0.01;
/// Final mean distance to the centroid under which an episode counts as solved.
pub const SUCCESS_RADIUS: f32 = 0.1;

/// When the process leaves on purpose (test knob `--exit-after-steps`):
/// a step counter shared by every slot of the process.
#[derive(Clone, Debug)]
pub struct ExitAfter {
    /// Steps taken so far by all slots.
    pub steps: Arc<AtomicU64>,
    /// The process exits (code 0) when the counter reaches this.
    pub limit: u64,
}

/// A bad value sent once (test knob `--bad-value-at-step`): at the
/// `at`-th environment step of the process (all slots together), the
/// reward or the first observation value is replaced by `value`.
#[derive(Clone, Debug)]
pub struct BadValue {
    /// Steps taken so far by all slots.
    pub steps: Arc<AtomicU64>,
    /// The step that sends the bad value.
    pub at: u64,
    /// True: the reward; false: the observation of node 0, value 0.
    pub reward: bool,
    /// NaN or an infinity.
    pub value: f32,
}

/// One rendezvous environment (one slot).
pub struct Rendezvous {
    spec: EnvSpec,
    extra: usize,
    neighbours: Vec<Vec<usize>>,
    pos: Vec<[f32; 2]>,
    vel: Vec<[f32; 2]>,
    t: usize,
    exit_after: Option<ExitAfter>,
    bad_value: Option<BadValue>,
}

/// The agent graph: nodes `n0..n{N-1}`, chain edges `(i, i + 1)`.
pub fn chain(nodes: usize) -> AgentGraph {
    AgentGraph {
        node_names: (0..nodes).map(|i| format!("n{i}")).collect(),
        edges: (1..nodes).map(|i| (i - 1, i)).collect(),
        node_features: vec![],
        feature_dim: 0,
    }
}

impl Rendezvous {
    /// `nodes` point masses; each observation row gets `extra` zeros after
    /// the [`OBS_DIM`] values.
    pub fn new(nodes: usize, extra: usize, exit_after: Option<ExitAfter>) -> Self {
        let graph = chain(nodes);
        let mut neighbours = vec![Vec::new(); nodes];
        for &(i, j) in &graph.edges {
            neighbours[i].push(j);
            neighbours[j].push(i);
        }
        let obs_dim = OBS_DIM + extra;
        Rendezvous {
            spec: EnvSpec {
                name: format!("rendezvous-{nodes}"),
                graph,
                obs_dim,
                state_dim: obs_dim,
                action_space: ActionSpace::Continuous { dim: ACTION_DIM },
                max_steps: MAX_STEPS,
            },
            extra,
            neighbours,
            pos: vec![[0.0; 2]; nodes],
            vel: vec![[0.0; 2]; nodes],
            t: 0,
            exit_after,
            bad_value: None,
        }
    }

    /// Sends `bad` once (see [`BadValue`]).
    pub fn with_bad_value(mut self, bad: Option<BadValue>) -> Self {
        self.bad_value = bad;
        self
    }

    fn centroid(&self) -> [f32; 2] {
        let n = self.pos.len() as f32;
        let (sx, sy) = self
            .pos
            .iter()
            .fold((0.0, 0.0), |(sx, sy), p| (sx + p[0], sy + p[1]));
        [sx / n, sy / n]
    }

    /// Mean distance of the nodes to their centroid.
    pub fn spread(&self) -> f32 {
        let c = self.centroid();
        let total: f32 = self
            .pos
            .iter()
            .map(|p| ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2)).sqrt())
            .sum();
        total / self.pos.len() as f32
    }

    fn write_obs(&self, obs: &mut [f32]) {
        let width = OBS_DIM + self.extra;
        for (i, row) in obs.chunks_exact_mut(width).enumerate() {
            let [x, y] = self.pos[i];
            let [vx, vy] = self.vel[i];
            let nb = &self.neighbours[i];
            let (mx, my) = if nb.is_empty() {
                (x, y)
            } else {
                let k = nb.len() as f32;
                let (sx, sy) = nb.iter().fold((0.0, 0.0), |(sx, sy), &j| {
                    (sx + self.pos[j][0], sy + self.pos[j][1])
                });
                (sx / k, sy / k)
            };
            row[..OBS_DIM].copy_from_slice(&[x, y, vx, vy, x - mx, y - my]);
            row[OBS_DIM..].fill(0.0);
        }
    }
}

/// An action value as a force component: clamped to [-1, 1], 0 when not finite.
fn force(a: f32) -> f32 {
    if a.is_finite() {
        a.clamp(-1.0, 1.0)
    } else {
        0.0
    }
}

impl Env for Rendezvous {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for p in &mut self.pos {
            *p = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
        }
        self.vel.fill([0.0; 2]);
        self.t = 0;
        self.write_obs(obs);
    }

    fn step(&mut self, actions: &[f32], obs: &mut [f32]) -> StepOutcome {
        assert_eq!(
            actions.len(),
            self.pos.len() * ACTION_DIM,
            "action batch length"
        );
        if let Some(e) = &self.exit_after {
            let done = e.steps.fetch_add(1, Ordering::Relaxed) + 1;
            if done >= e.limit {
                eprintln!(
                    "fgrl-external-sim: --exit-after-steps {}: leaving now, in the middle of an episode (step {} of {MAX_STEPS})",
                    e.limit,
                    self.t + 1
                );
                std::process::exit(0);
            }
        }
        let mut effort = 0.0;
        for (i, a) in actions.chunks_exact(ACTION_DIM).enumerate() {
            let u = [force(a[0]), force(a[1])];
            effort += u[0] * u[0] + u[1] * u[1];
            let (v, x) = (&mut self.vel[i], &mut self.pos[i]);
            for ((v, x), u) in v.iter_mut().zip(x.iter_mut()).zip(u) {
                *v += DT * (FORCE * u - DAMPING * *v);
                *x += DT * *v;
            }
        }
        self.t += 1;
        let n = self.pos.len() as f32;
        let mut reward = -self.spread() - ACTION_COST * effort / n;
        self.write_obs(obs);
        if let Some(b) = &self.bad_value {
            if b.steps.fetch_add(1, Ordering::Relaxed) + 1 == b.at {
                eprintln!(
                    "fgrl-external-sim: --bad-value-at-step {}: sending {} as the {} (step {} of an episode)",
                    b.at,
                    b.value,
                    if b.reward { "reward" } else { "observation[node 0][0]" },
                    self.t
                );
                if b.reward {
                    reward = b.value;
                } else {
                    obs[0] = b.value;
                }
            }
        }
        StepOutcome {
            reward,
            terminated: false,
            truncated: self.t >= MAX_STEPS,
        }
    }

    fn episode_stats(&self) -> EpisodeStats {
        EpisodeStats {
            success: Some(if self.spread() < SUCCESS_RADIUS {
                1.0
            } else {
                0.0
            }),
            nmi: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode(env: &mut Rendezvous, seed: u64, push: f32) -> (Vec<f32>, Vec<f32>) {
        let spec = env.spec().clone();
        let mut obs = vec![0.0; spec.obs_len()];
        env.reset(seed, &mut obs);
        let first = obs.clone();
        let mut rewards = Vec::new();
        // Every node pushed towards its neighbours.
        loop {
            let acts: Vec<f32> = obs
                .chunks_exact(spec.obs_dim)
                .flat_map(|r| [-push * r[4], -push * r[5]])
                .collect();
            let o = env.step(&acts, &mut obs);
            rewards.push(o.reward);
            assert!(!o.terminated);
            if o.truncated {
                break;
            }
        }
        (first, rewards)
    }

    #[test]
    fn episodes_are_a_function_of_the_seed_and_last_max_steps() {
        let mut a = Rendezvous::new(6, 0, None);
        let mut b = Rendezvous::new(6, 0, None);
        let (fa, ra) = episode(&mut a, 7, 3.0);
        episode(&mut b, 8, 3.0);
        let (fb, rb) = episode(&mut b, 7, 3.0);
        assert_eq!(fa, fb);
        assert_eq!(ra, rb);
        assert_eq!(ra.len(), MAX_STEPS);
        let (fc, _) = episode(&mut b, 8, 3.0);
        assert_ne!(fa, fc, "another seed, another start");
    }

    #[test]
    fn observations_follow_the_chain_and_pushing_together_pays() {
        let mut env = Rendezvous::new(6, 1, None);
        assert_eq!(env.spec().obs_dim, 7);
        assert_eq!(
            env.spec().graph.edges,
            vec![(0, 1), (1, 2), (2, 3), (3, 4), (4, 5)]
        );
        let mut obs = vec![1.0; env.spec().obs_len()];
        env.reset(3, &mut obs);
        let row = |i: usize| &obs[i * 7..(i + 1) * 7];
        // End node: one neighbour; middle node: the mean of two.
        assert!((row(0)[4] - (row(0)[0] - row(1)[0])).abs() < 1e-6);
        let mid = (row(1)[1] + row(3)[1]) / 2.0;
        assert!((row(2)[5] - (row(2)[1] - mid)).abs() < 1e-6);
        assert_eq!(row(4)[2..4], [0.0, 0.0]);
        assert_eq!(row(5)[6], 0.0);
        let mut env = Rendezvous::new(6, 0, None);
        let (_, idle) = episode(&mut env, 5, 0.0);
        let (_, gather) = episode(&mut env, 5, 3.0);
        let sum = |r: &[f32]| r.iter().sum::<f32>();
        assert!(
            sum(&gather) > sum(&idle),
            "{} vs {}",
            sum(&gather),
            sum(&idle)
        );
        assert!(idle.iter().all(|r| *r < 0.0));
    }
}
