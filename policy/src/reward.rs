//! Per-level rewards: the intrinsic reward for following goals, and the
//! per-level returns that each level's optimiser is told.
//!
//! Level `l` below the top earns, per step, `scale * r_int_l + r_ext` (or
//! `scale * r_int_l` alone under reward hiding); the top level earns `r_ext`
//! alone (flat models have only that level). Off the paper, a middle level
//! can also be paid for how well its own goals were followed
//! ([`RewardConfig::subordinate_intrinsic`]).

use serde::{Deserialize, Serialize};

/// How the intrinsic reward compares goals with what happened.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum IntrinsicKind {
    /// Clustering: workers `onehot(argmax g) · s' - 0.5`, sub-managers
    /// `cos(onehot(argmax g), mean of children's s') - 0.5`.
    LabelMatch,
    /// MuJoCo: workers `1 + cos(g, s' - s)`, sub-managers `1 + cos(g, h0')`.
    Cosine,
}

/// `cos(g, s1[c] − s0[c])` over the state columns `c` of `columns` (one per
/// goal value): a MuJoCo worker's intrinsic reward less 1
/// ([`IntrinsicKind::Cosine`]). `None` when the goal or the change is zero:
/// the reward then pays nothing.
pub fn change_alignment(g: &[f32], s0: &[f32], s1: &[f32], columns: &[usize]) -> Option<f32> {
    let (mut gg, mut dd, mut gd) = (0.0f32, 0.0f32, 0.0f32);
    for (&g, &c) in g.iter().zip(columns) {
        let d = s1[c] - s0[c];
        gg += g * g;
        dd += d * d;
        gd += g * d;
    }
    (gg > 0.0 && dd > 0.0).then(|| gd / (gg.sqrt() * dd.sqrt()))
}

/// The reward scheme of a run (the `[reward]` table of a run config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RewardConfig {
    /// Add the intrinsic reward to the levels below the top (false: the
    /// "no intrinsic reward" ablation, every level on the extrinsic return).
    #[serde(default = "yes")]
    pub intrinsic: bool,
    /// Which intrinsic reward.
    pub kind: IntrinsicKind,
    /// Factor on the intrinsic reward (1/T in clustering, 1 in MuJoCo).
    #[serde(default = "unit")]
    pub scale: f32,
    /// No intrinsic reward on the terminal step (MuJoCo).
    #[serde(default)]
    pub zero_on_terminal: bool,
    /// Add the extrinsic reward to the levels below the top, as the paper
    /// does (false: reward hiding, Dayan & Hinton 1992: only the top level
    /// sees the environment's reward, the levels below earn their intrinsic
    /// reward alone; the paper names it as the alternative, section 3).
    #[serde(default = "yes")]
    pub extrinsic_below_top: bool,
    /// Off the paper (0, the default, is the paper): each level strictly
    /// between the workers and the top also earns this factor times the
    /// intrinsic reward of the level below it, which measures how well the
    /// goals it sent were followed: a supervisor is then paid for goals its
    /// children follow, not only for goals that help the extrinsic return
    /// (on Walker it did not make the goals followable:
    /// `results/mujoco/probe-walker-subordinate/`). The top level is left
    /// out so that its return stays the task's return (the number every
    /// report reads).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub subordinate_intrinsic: f32,
}

fn is_zero(x: &f32) -> bool {
    *x == 0.0
}

fn yes() -> bool {
    true
}
fn unit() -> f32 {
    1.0
}

/// Per-level returns of one episode in progress.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LevelReturns {
    /// Return of each level (index 0 = workers, last = top).
    pub returns: Vec<f64>,
    /// Steps taken.
    pub steps: u64,
}

impl LevelReturns {
    /// Zeroed returns for `levels` levels.
    pub fn new(levels: usize) -> Self {
        LevelReturns {
            returns: vec![0.0; levels],
            steps: 0,
        }
    }

    /// Adds one step: extrinsic reward and the intrinsic reward of each level below the top.
    pub fn add_step(&mut self, config: &RewardConfig, r_ext: f32, r_int: &[f32], terminated: bool) {
        let top = self.returns.len() - 1;
        let use_int = config.intrinsic && !(terminated && config.zero_on_terminal);
        for (l, ret) in self.returns.iter_mut().enumerate() {
            let mut r = if l == top || config.extrinsic_below_top {
                r_ext as f64
            } else {
                0.0
            };
            if l < top && use_int {
                r += (config.scale * r_int[l]) as f64;
                if l > 0 {
                    r += (config.subordinate_intrinsic * r_int[l - 1]) as f64;
                }
            }
            *ret += r;
        }
        self.steps += 1;
    }

    /// Zeroes the returns.
    pub fn clear(&mut self) {
        self.returns.fill(0.0);
        self.steps = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(extrinsic_below_top: bool) -> RewardConfig {
        RewardConfig {
            intrinsic: true,
            kind: IntrinsicKind::Cosine,
            scale: 2.0,
            zero_on_terminal: true,
            extrinsic_below_top,
            subordinate_intrinsic: 0.0,
        }
    }

    #[test]
    fn levels_below_the_top_earn_both_rewards_by_default() {
        let mut r = LevelReturns::new(3);
        r.add_step(&config(true), 10.0, &[1.5, 0.5], false);
        assert_eq!(r.returns, vec![13.0, 11.0, 10.0]);
        // The terminal step earns no intrinsic reward.
        r.add_step(&config(true), 1.0, &[1.5, 0.5], true);
        assert_eq!(r.returns, vec![14.0, 12.0, 11.0]);
        assert_eq!(r.steps, 2);
    }

    #[test]
    fn reward_hiding_leaves_the_extrinsic_reward_to_the_top() {
        let mut r = LevelReturns::new(3);
        r.add_step(&config(false), 10.0, &[1.5, 0.5], false);
        assert_eq!(r.returns, vec![3.0, 1.0, 10.0]);
        r.add_step(&config(false), 1.0, &[1.5, 0.5], true);
        assert_eq!(r.returns, vec![3.0, 1.0, 11.0]);
    }

    #[test]
    fn a_middle_level_can_be_paid_for_the_goals_its_children_followed() {
        let mut c = config(true);
        c.subordinate_intrinsic = 0.5;
        let mut r = LevelReturns::new(4);
        r.add_step(&c, 10.0, &[1.5, 0.5, 0.25], false);
        // Workers as in the paper; levels 1 and 2 add half the intrinsic
        // reward of the level below; the top earns the extrinsic reward.
        assert_eq!(r.returns, vec![13.0, 11.75, 10.75, 10.0]);
        // No intrinsic reward of any kind on the terminal step.
        r.add_step(&c, 1.0, &[1.5, 0.5, 0.25], true);
        assert_eq!(r.returns, vec![14.0, 12.75, 11.75, 11.0]);
    }

    #[test]
    fn an_old_reward_table_parses_with_the_extrinsic_reward_below_the_top() {
        let c: RewardConfig = toml::from_str("kind = \"cosine\"").unwrap();
        assert!(c.extrinsic_below_top && c.intrinsic && c.scale == 1.0);
        assert_eq!(c.subordinate_intrinsic, 0.0);
        // The paper's default is not written out, so the run folders of
        // cells run before the key existed compare equal.
        assert!(!toml::to_string(&c).unwrap().contains("subordinate"));
    }
}
