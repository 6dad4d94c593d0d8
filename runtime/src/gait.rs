//! `fgrl analyse gait TRAJECTORY`: do a MuJoCo agent's left and right limbs
//! move together (a hop) or in turn (a walk)?
//!
//! For each pair of nodes whose names differ only by `left` ↔ `right`, the
//! joint-angle columns of their state rows ([`JOINT_ANGLE_COL`], the angle
//! normalised to its range) over the episode are compared: Pearson's r at
//! lag 0, the lag (in steps) at which one leads the other best, and that
//! lag as a fraction of the first limb's period. A hop is r ≈ 1 at lag 0; a
//! walk is a lag near half a period. The distance is `qpos[0]` (the root's
//! x slide) at the end less at the reset.
//!
//! It reads only the trajectory file (`fgrl eval RUN --trajectory FILE`).

use std::path::Path;

use serde_json::Value;

use fgrl_sim::mujoco::JOINT_ANGLE_COL;

use crate::analyse::left_right_pairs;

/// Largest lead or lag tried, in steps.
pub const MAX_LAG: usize = 100;

/// Errors of the gait analysis.
#[derive(Debug, thiserror::Error)]
pub enum GaitError {
    /// The trajectory is unreadable or not a MuJoCo trajectory.
    #[error("trajectory {path}: {message}")]
    Trajectory {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// A pair names a node the trajectory does not have, or there are none.
    #[error("--pairs: {0}")]
    Pair(String),
}

/// One pair of limbs.
#[derive(Clone, Debug, PartialEq)]
pub struct LimbPair {
    /// First node's name (the `left` one when found automatically).
    pub a: String,
    /// Second node's name.
    pub b: String,
    /// Pearson's r of the two joint angles at lag 0 (NaN if one is constant).
    pub r0: f64,
    /// Steps by which `b` follows `a` at the best correlation (negative:
    /// leads), within half a period of `a` either way.
    pub lag: i64,
    /// r at that lag.
    pub r_lag: f64,
    /// Period of `a`'s joint angle in steps (first autocorrelation peak), if any.
    pub period: Option<usize>,
    /// Standard deviations of the two joint angles (normalised units).
    pub spread: (f64, f64),
}

impl LimbPair {
    /// |lag| as a fraction of the period, in [0, 0.5]: 0 in phase, 0.5 in turn.
    pub fn phase(&self) -> Option<f64> {
        self.period
            .map(|p| self.lag.unsigned_abs() as f64 / p as f64)
    }
}

/// The analysis of one trajectory.
#[derive(Clone, Debug, PartialEq)]
pub struct Gait {
    /// Steps in the episode.
    pub steps: usize,
    /// Sum of the extrinsic rewards.
    pub episode_return: f64,
    /// Root x at the end less at the reset.
    pub distance: f64,
    /// The pairs.
    pub pairs: Vec<LimbPair>,
}

impl Gait {
    /// The pairs as a markdown table.
    pub fn markdown(&self) -> String {
        let mut s = String::from(
            "| pair | r at lag 0 | best lag (steps) | r at best lag | period (steps) | phase | spread a / b |\n|---|---|---|---|---|---|---|\n",
        );
        for p in &self.pairs {
            s += &format!(
                "| {} / {} | {:.3} | {} | {:.3} | {} | {} | {:.3} / {:.3} |\n",
                p.a,
                p.b,
                p.r0,
                p.lag,
                p.r_lag,
                p.period.map_or("–".into(), |v| v.to_string()),
                p.phase().map_or("–".into(), |v| format!("{v:.2}")),
                p.spread.0,
                p.spread.1
            );
        }
        s
    }

    /// The pairs as CSV.
    pub fn csv(&self) -> String {
        let mut s = String::from("a,b,r0,lag,r_lag,period,phase,spread_a,spread_b\n");
        for p in &self.pairs {
            s += &format!(
                "{},{},{},{},{},{},{},{},{}\n",
                p.a,
                p.b,
                p.r0,
                p.lag,
                p.r_lag,
                p.period.map_or(String::new(), |v| v.to_string()),
                p.phase().map_or(String::new(), |v| v.to_string()),
                p.spread.0,
                p.spread.1
            );
        }
        s
    }
}

/// Analyses `path`; `pairs` as `A:B` node names (empty: every left/right pair).
pub fn analyse_gait(path: &Path, pairs: &[String]) -> Result<Gait, GaitError> {
    let bad = |message: String| GaitError::Trajectory {
        path: path.display().to_string(),
        message,
    };
    let (header, step_lines) = crate::trajectory::read_file(path).map_err(bad)?;
    let names = crate::trajectory::node_names(&header);
    let state_dim = header.get("state_dim").and_then(Value::as_u64).unwrap_or(0) as usize;
    if state_dim <= JOINT_ANGLE_COL {
        return Err(bad(format!(
            "state rows of {state_dim} values have no joint-angle column {JOINT_ANGLE_COL}: not a MuJoCo trajectory"
        )));
    }
    let root_x = |v: &Value| v.as_array().and_then(|a| a.first()).and_then(Value::as_f64);
    let x0 = header.get("initial_qpos").and_then(root_x);
    let mut angles: Vec<Vec<f64>> = vec![Vec::new(); names.len()];
    let steps = step_lines.len();
    let (mut episode_return, mut last_x) = (0.0, None);
    for (k, step) in step_lines.iter().enumerate() {
        let rows = step
            .get("state")
            .and_then(Value::as_array)
            .filter(|r| r.len() == names.len())
            .ok_or_else(|| bad(format!("line {}: no state row per node", k + 2)))?;
        for (i, row) in rows.iter().enumerate() {
            let v = row
                .as_array()
                .and_then(|r| r.get(JOINT_ANGLE_COL))
                .and_then(Value::as_f64)
                .ok_or_else(|| bad(format!("line {}: state[{i}] is short", k + 2)))?;
            angles[i].push(v);
        }
        episode_return += step.get("reward").and_then(Value::as_f64).unwrap_or(0.0);
        last_x = step.get("qpos").and_then(root_x).or(last_x);
    }
    let chosen: Vec<(usize, usize)> = if pairs.is_empty() {
        left_right_pairs(&names)
    } else {
        pairs
            .iter()
            .map(|p| {
                let (a, b) = p
                    .split_once(':')
                    .ok_or_else(|| GaitError::Pair(format!("{p:?} is not NODE:NODE")))?;
                let find = |n: &str| {
                    names.iter().position(|m| m == n).ok_or_else(|| {
                        GaitError::Pair(format!(
                            "{n:?} is not a node (nodes: {})",
                            names.join(", ")
                        ))
                    })
                };
                Ok((find(a)?, find(b)?))
            })
            .collect::<Result<_, GaitError>>()?
    };
    if chosen.is_empty() {
        return Err(GaitError::Pair(format!(
            "no left/right pairs among the nodes ({}); name them with --pairs A:B",
            names.join(", ")
        )));
    }
    let pairs = chosen
        .into_iter()
        .map(|(i, j)| {
            let (a, b) = (&angles[i], &angles[j]);
            let period = period(a, MAX_LAG.min(steps / 2));
            // Within half a period either way, a lag is unique up to its sign.
            let reach = period.map_or(MAX_LAG.min(steps / 2), |p| p.div_ceil(2));
            let (lag, r_lag) = best_lag(a, b, reach);
            LimbPair {
                a: names[i].clone(),
                b: names[j].clone(),
                r0: correlation(a, b, 0),
                lag,
                r_lag,
                period,
                spread: (std_dev(a), std_dev(b)),
            }
        })
        .collect();
    Ok(Gait {
        steps,
        episode_return,
        distance: match (x0, last_x) {
            (Some(a), Some(b)) => b - a,
            _ => f64::NAN,
        },
        pairs,
    })
}

fn std_dev(x: &[f64]) -> f64 {
    let n = x.len().max(1) as f64;
    let m = x.iter().sum::<f64>() / n;
    (x.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / n).sqrt()
}

/// Pearson's r of `a[t]` against `b[t + lag]` over the overlap.
fn correlation(a: &[f64], b: &[f64], lag: i64) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = if lag >= 0 {
        let l = (lag as usize).min(n);
        (&a[..n - l], &b[l..n])
    } else {
        let l = (lag.unsigned_abs() as usize).min(n);
        (&a[l..n], &b[..n - l])
    };
    let m = a.len() as f64;
    if m < 3.0 {
        return f64::NAN;
    }
    let (ma, mb) = (a.iter().sum::<f64>() / m, b.iter().sum::<f64>() / m);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma) * (x - ma);
        sbb += (y - mb) * (y - mb);
    }
    sab / (saa * sbb).sqrt()
}

/// The lag in `-max..=max` of the highest correlation (the smallest |lag|
/// on ties, to rounding).
fn best_lag(a: &[f64], b: &[f64], max: usize) -> (i64, f64) {
    let mut best = (0, correlation(a, b, 0));
    for k in 1..=max as i64 {
        for lag in [k, -k] {
            let r = correlation(a, b, lag);
            if r > best.1 + 1e-9 || best.1.is_nan() {
                best = (lag, r);
            }
        }
    }
    best
}

/// The first local maximum of the autocorrelation after it has gone below 0.
fn period(a: &[f64], max: usize) -> Option<usize> {
    let ac: Vec<f64> = (0..=max).map(|k| correlation(a, a, k as i64)).collect();
    let below = ac.iter().position(|&r| r < 0.0)?;
    (below.max(1)..max).find(|&k| ac[k] > 0.0 && ac[k] >= ac[k - 1] && ac[k] >= ac[k + 1])
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    /// A trajectory file of a torso and two legs whose joint angles are
    /// sines of period 40 steps, the right one `shift` steps behind.
    fn write(dir: &Path, shift: usize) -> std::path::PathBuf {
        let names = ["torso", "left_leg", "right_leg"];
        let mut text = json!({
            "format": crate::trajectory::FORMAT,
            "node_names": names,
            "state_dim": 19,
            "initial_qpos": [0.0, 1.2],
        })
        .to_string()
            + "\n";
        let angle = |t: usize| 0.5 + 0.3 * (2.0 * std::f64::consts::PI * t as f64 / 40.0).sin();
        for t in 0..400 {
            let row = |v: f64| {
                let mut r = vec![0.0; 19];
                r[JOINT_ANGLE_COL] = v;
                r
            };
            let state = vec![row(0.0), row(angle(t + 100)), row(angle(t + 100 - shift))];
            text += &json!({"t": t, "qpos": [0.01 * (t + 1) as f64, 1.2], "state": state, "reward": 1.5})
                .to_string();
            text += "\n";
        }
        let path = dir.join(format!("shift-{shift}.jsonl"));
        std::fs::write(&path, text).unwrap();
        path
    }

    #[test]
    fn a_hop_and_a_walk_are_told_apart() {
        let dir = tempfile::tempdir().unwrap();
        let hop = analyse_gait(&write(dir.path(), 0), &[]).unwrap();
        assert_eq!(hop.steps, 400);
        assert!((hop.episode_return - 600.0).abs() < 1e-9);
        assert!((hop.distance - 4.0).abs() < 1e-9, "{}", hop.distance);
        let p = &hop.pairs[0];
        assert_eq!((p.a.as_str(), p.b.as_str()), ("left_leg", "right_leg"));
        assert!(p.r0 > 0.999 && p.lag == 0, "{p:?}");
        assert_eq!(p.period, Some(40));
        assert_eq!(p.phase(), Some(0.0));

        let walk = analyse_gait(&write(dir.path(), 20), &[]).unwrap();
        let p = &walk.pairs[0];
        assert!(p.r0 < -0.999, "{p:?}");
        assert_eq!(p.lag.abs(), 20, "{p:?}");
        assert!(p.r_lag > 0.999, "{p:?}");
        assert_eq!(p.phase(), Some(0.5));

        let quarter = analyse_gait(&write(dir.path(), 10), &["left_leg:right_leg".into()]).unwrap();
        assert_eq!(quarter.pairs[0].lag, 10, "{:?}", quarter.pairs[0]);
        assert!(quarter.pairs[0].r0.abs() < 0.05);
        assert!(quarter.markdown().contains("| left_leg / right_leg | "));
        assert_eq!(quarter.csv().lines().count(), 2);
    }

    #[test]
    fn bad_input_names_the_file_or_the_node() {
        let dir = tempfile::tempdir().unwrap();
        let path = write(dir.path(), 0);
        let e = analyse_gait(&path, &["left_leg:middle_leg".into()]).unwrap_err();
        assert!(
            e.to_string().contains("\"middle_leg\" is not a node"),
            "{e}"
        );
        let junk = dir.path().join("junk.jsonl");
        std::fs::write(&junk, "{\"a\": 1}\n").unwrap();
        let e = analyse_gait(&junk, &[]).unwrap_err().to_string();
        assert!(
            e.contains("junk.jsonl") && e.contains("not a trajectory header"),
            "{e}"
        );
    }
}
