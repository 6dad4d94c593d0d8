//! `fgrl eval RUN_DIR --trajectory FILE`: one evaluation episode of a run's
//! best parameters, step by step, as JSON lines for gait and goal analysis
//! and replay.
//!
//! The first line is a header object (`"format": "fgrl-trajectory"`) naming
//! the fields, the nodes and the hierarchy levels, with the state after the
//! reset (`initial_qpos`, `initial_state`). Then one object per step `t`:
//!
//! | field | value |
//! |---|---|
//! | `t` | step index, from 0 |
//! | `qpos` | simulator state after the step ([`fgrl_sim::Env::physics_state`]; MuJoCo `qpos`), or `null` |
//! | `state` | per node, the first `state_dim` observation values after the step |
//! | `actions` | the action batch of the step, `action_row_width` values per node |
//! | `reward` | extrinsic reward of the step |
//! | `intrinsic` | intrinsic reward of each level below the top, as computed (before `reward.scale` and `zero_on_terminal`) |
//! | `goals` | per level below the top, per node, the goal the step's actions were chosen with |
//! | `terminated`, `truncated` | the step's flags (the last line has one of them set) |
//!
//! The episode's seed is that of the first episode of `fgrl eval` with the
//! same `--seed`, so the trajectory's return is that episode's return.

use std::io::Write;
use std::path::{Path, PathBuf};

use serde_json::{json, Value};

use crate::config::RunConfig;
use crate::rollout::{Slot, StepView};
use crate::train::{build_parts, load_best_for, TrainError};
use fgrl_ipc::seeds::mix_seed;

/// Format name in the header line.
pub const FORMAT: &str = "fgrl-trajectory";
/// Format version in the header line.
pub(crate) const VERSION: u32 = 1;
/// Names of the per-step fields, in order.
pub const FIELDS: [&str; 9] = [
    "t",
    "qpos",
    "state",
    "actions",
    "reward",
    "intrinsic",
    "goals",
    "terminated",
    "truncated",
];

/// Reads a trajectory file: its header and one JSON object per step. The
/// error message names the line; the readers (`render`, `analyse goals`,
/// `analyse gait`) wrap it with the file's path in their own error types.
pub(crate) fn read_file(path: &Path) -> Result<(Value, Vec<Value>), String> {
    let text = std::fs::read_to_string(path).map_err(|e| e.to_string())?;
    let mut lines = text.lines().filter(|l| !l.trim().is_empty());
    let header: Value = serde_json::from_str(lines.next().ok_or("empty file")?)
        .map_err(|e| format!("line 1: {e}"))?;
    if header.get("format").and_then(Value::as_str) != Some(FORMAT) {
        return Err(format!(
            "line 1 is not a trajectory header (format {FORMAT:?}); trajectories are written by `fgrl eval RUN --trajectory FILE`"
        ));
    }
    let steps = lines
        .enumerate()
        .map(|(k, line)| serde_json::from_str(line).map_err(|e| format!("line {}: {e}", k + 2)))
        .collect::<Result<_, _>>()?;
    Ok((header, steps))
}

/// The graph's node names a trajectory's header lists (`node_names`).
pub(crate) fn node_names(header: &Value) -> Vec<String> {
    strings(header, "node_names")
}

/// The strings of the array `object[key]` (empty when there is none).
pub(crate) fn strings(object: &Value, key: &str) -> Vec<String> {
    object
        .get(key)
        .and_then(Value::as_array)
        .map(|a| {
            a.iter()
                .filter_map(|v| v.as_str().map(str::to_string))
                .collect()
        })
        .unwrap_or_default()
}

/// Errors of writing a trajectory.
#[derive(Debug, thiserror::Error)]
pub enum TrajectoryError {
    /// The run could not be loaded or rebuilt.
    #[error(transparent)]
    Run(#[from] TrainError),
    /// The trajectory file could not be written.
    #[error("cannot write trajectory {path}: {cause}")]
    Io {
        /// The file.
        path: String,
        /// Why it failed.
        cause: std::io::Error,
    },
}

/// What was written.
#[derive(Clone, Debug, PartialEq)]
pub struct TrajectorySummary {
    /// The file.
    pub path: PathBuf,
    /// Steps of the episode (lines after the header).
    pub steps: u64,
    /// Return of each level.
    pub returns: Vec<f64>,
    /// Generation of the parameters.
    pub generation: u64,
    /// Seed of the episode.
    pub episode_seed: u64,
}

/// The episode seed `fgrl eval --seed SEED` uses for its first episode.
pub fn eval_episode_seed(seed: u64) -> u64 {
    mix_seed(&[seed, 3, 0])
}

fn state_rows(obs: &[f32], obs_dim: usize, state_dim: usize) -> Vec<&[f32]> {
    obs.chunks_exact(obs_dim).map(|r| &r[..state_dim]).collect()
}

/// Runs one episode of the best parameters of `run_dir` and writes it to `out`.
pub fn write_trajectory(
    run_dir: &Path,
    seed: u64,
    out: &Path,
) -> Result<TrajectorySummary, TrajectoryError> {
    let config = RunConfig::load(&crate::train::run_folder_config(run_dir)?, &[])
        .map_err(TrainError::from)?;
    let (proto, policy) = build_parts(&config).map_err(TrainError::from)?;
    let best = load_best_for(run_dir, &policy)?;
    let params: Vec<&[f32]> = best.params.iter().map(|p| p.as_slice()).collect();
    let io = |cause| TrajectoryError::Io {
        path: out.display().to_string(),
        cause,
    };
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    let mut w = std::io::BufWriter::new(std::fs::File::create(out).map_err(io)?);

    let spec = proto.spec().clone();
    let (obs_dim, state_dim) = (spec.obs_dim, spec.state_dim);
    let hierarchy = policy.hierarchy();
    let top = hierarchy.num_levels() - 1;
    let levels: Vec<Value> = hierarchy
        .levels
        .iter()
        .enumerate()
        .map(|(l, lv)| {
            json!({
                "level": l,
                "name": lv.name,
                "nodes": lv.node_names,
                "children": lv.children,
                "edges": lv.edges,
                "goal_period": lv.goal_period,
            })
        })
        .collect();
    let episode_seed = eval_episode_seed(seed);
    let mut slot = Slot::new(&proto, &policy);
    let mut result: std::io::Result<()> = Ok(());
    let env_json = serde_json::to_value(&config.env).unwrap_or(Value::Null);
    let res = slot.run_episode_observed(
        &policy,
        &params,
        &config.reward,
        episode_seed,
        |v: &StepView| {
            if result.is_err() {
                return;
            }
            let line = match v.step {
                None => {
                    let goal_dims: Vec<usize> = (0..top)
                        .map(|l| v.policy.goals(l).len() / hierarchy.levels[l].len().max(1))
                        .collect();
                    json!({
                        "format": FORMAT,
                        "version": VERSION,
                        "fields": FIELDS,
                        "env": spec.name,
                        "env_config": env_json,
                        "model": config.model.kind,
                        "run_dir": run_dir.display().to_string(),
                        "generation": best.generation,
                        "seed": seed,
                        "episode_seed": episode_seed,
                        "node_names": spec.graph.node_names,
                        "state_dim": state_dim,
                        "action_row_width": spec.action_space.row_width(),
                        "levels": levels,
                        "goal_dims": goal_dims,
                        "initial_qpos": v.env.physics_state(),
                        "initial_state": state_rows(v.obs, obs_dim, state_dim),
                    })
                }
                Some(t) => {
                    let goals: Vec<Vec<&[f32]>> = (0..top)
                        .map(|l| {
                            let g = v.policy.goals(l);
                            let n = hierarchy.levels[l].len().max(1);
                            g.chunks_exact((g.len() / n).max(1)).collect()
                        })
                        .collect();
                    json!({
                        "t": t,
                        "qpos": v.env.physics_state(),
                        "state": state_rows(v.obs, obs_dim, state_dim),
                        "actions": v.actions,
                        "reward": v.outcome.reward,
                        "intrinsic": &v.r_int[..top.min(v.r_int.len())],
                        "goals": goals,
                        "terminated": v.outcome.terminated,
                        "truncated": v.outcome.truncated,
                    })
                }
            };
            result = serde_json::to_writer(&mut w, &line)
                .map_err(std::io::Error::from)
                .and_then(|()| w.write_all(b"\n"));
        },
    );
    result.map_err(io)?;
    w.flush().map_err(io)?;
    Ok(TrajectorySummary {
        path: out.to_path_buf(),
        steps: res.steps,
        returns: res.returns,
        generation: best.generation,
        episode_seed,
    })
}
