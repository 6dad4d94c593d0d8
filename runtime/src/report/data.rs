//! What a report is made of: the runs of a run folder or a sweep folder,
//! grouped by cell (the runs of a group differ only by seed), and the
//! across-seed statistics of their curves.

use std::path::{Path, PathBuf};

use crate::config::{EnvConfig, RunConfig};
use crate::metrics::{solved, MetricsTable, SOLVED_WINDOW};
use crate::sweep::{CellEntry, SweepIndex};
use crate::train::{files, RunStatus};

use super::ReportError;

/// The task family of a run, which decides the report's figures and table.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Task {
    /// Graph clustering with β communities of N_β nodes.
    Clustering {
        /// Communities.
        beta: usize,
        /// Nodes per community.
        n_beta: usize,
    },
    /// Modular MuJoCo (or an external simulator): returns only.
    Locomotion {
        /// Agent name (`walker_7_main`).
        agent: String,
    },
}

/// One run read back.
#[derive(Clone, Debug)]
pub(crate) struct RunData {
    /// Folder name (the cell's name in a sweep).
    pub name: String,
    /// Group (cell without seed; the folder name for a lone run).
    pub group: String,
    /// Seed.
    pub seed: u64,
    /// The resolved config.
    pub config: RunConfig,
    /// Its metrics.
    pub metrics: MetricsTable,
    /// `run.json`'s status (`running`, `finished`, `interrupted`), if any.
    pub status: Option<String>,
    /// The folder it was read from.
    pub dir: PathBuf,
    /// Its entry in the sweep index it was read through (`None` for a lone
    /// run folder).
    pub cell: Option<CellEntry>,
}

impl RunData {
    /// Reads a run folder; `group` defaults to the folder name.
    pub fn load(dir: &Path, group: Option<&str>) -> Result<Self, ReportError> {
        let config_path = dir.join(files::CONFIG);
        if !config_path.exists() {
            return Err(ReportError::NotARun(dir.display().to_string()));
        }
        let config = RunConfig::load(&config_path, &[])?;
        let metrics = MetricsTable::read(&dir.join(files::METRICS))?;
        let status: Option<RunStatus> = std::fs::read(dir.join(files::STATUS))
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok());
        let name = dir.file_name().map_or_else(
            || dir.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        );
        Ok(RunData {
            group: group.map_or_else(|| name.clone(), str::to_string),
            name,
            seed: config.run.seed,
            status: status.map(|s| s.status),
            config,
            metrics,
            dir: dir.to_path_buf(),
            cell: None,
        })
    }

    /// The run's task.
    pub fn task(&self) -> Task {
        match &self.config.env {
            EnvConfig::Clustering(c) => Task::Clustering {
                beta: c.beta,
                n_beta: c.n_beta,
            },
            #[cfg(feature = "mujoco")]
            EnvConfig::Mujoco(m) => Task::Locomotion {
                agent: m.agent.name().to_string(),
            },
            EnvConfig::External(e) => Task::Locomotion {
                agent: e.name.clone(),
            },
        }
    }

    /// A column, or an empty vector when the file lacks it.
    pub fn column(&self, name: &str) -> Vec<f64> {
        self.metrics.column(name).unwrap_or_default()
    }

    /// Environment steps of the whole run so far (0 before its first row).
    pub(crate) fn env_steps_done(&self) -> f64 {
        self.column("total_env_steps")
            .last()
            .copied()
            .unwrap_or(0.0)
    }

    /// The top level's evaluation return per generation.
    pub(crate) fn top_return(&self) -> Vec<f64> {
        let top = self.metrics.levels().saturating_sub(1);
        self.column(&format!("eval_return_l{top}"))
    }

    /// Mean intrinsic reward per step of level `l` (below the top) in each
    /// generation's evaluation, before `reward.scale`: the level's return
    /// less the top level's (their difference is the scaled intrinsic sum;
    /// under reward hiding the level's return is that sum alone) and less
    /// what `reward.subordinate_intrinsic` paid it for the level below, over
    /// the evaluation's mean episode length. Empty when the run has no such
    /// level or no intrinsic reward.
    pub(crate) fn intrinsic_per_step(&self, l: usize) -> Vec<f64> {
        let levels = self.metrics.levels();
        let rw = &self.config.reward;
        if l + 1 >= levels || !rw.intrinsic || rw.scale == 0.0 {
            return Vec::new();
        }
        let episodes = self.config.run.eval_episodes.max(1) as f64;
        let returns: Vec<Vec<f64>> = (0..=l)
            .map(|k| self.column(&format!("eval_return_l{k}")))
            .collect();
        let top = self.top_return();
        let steps = self.column("env_steps");
        let train = self.column("train_env_steps");
        (0..returns[l].len())
            .map(|g| {
                let length = (steps[g] - train[g]) / episodes;
                if length <= 0.0 {
                    return f64::NAN;
                }
                let extrinsic = if rw.extrinsic_below_top { top[g] } else { 0.0 };
                // Unscaled intrinsic sums, level by level from the workers up:
                // level k's return is extrinsic + scale·I_k + w·I_(k-1).
                let mut below = 0.0;
                for r in &returns {
                    let paid_for_below = rw.subordinate_intrinsic as f64 * below;
                    below = (r[g] - extrinsic - paid_for_below) / rw.scale as f64;
                }
                below / length
            })
            .collect()
    }

    /// The first generation at which the task counts as solved, if any.
    pub fn solved_at(&self) -> Option<usize> {
        self.column("success_running20")
            .iter()
            .enumerate()
            .find(|(g, &r)| solved(g + 1, r))
            .map(|(g, _)| g)
    }

    /// True when the run stopped because it was solved (`run.stop_when_solved`):
    /// its curves then hold their last value for the rest of the group.
    pub(crate) fn ended_solved(&self) -> bool {
        self.config.run.stop_when_solved && {
            let r = self.column("success_running20");
            r.last().is_some_and(|&v| solved(r.len(), v))
        }
    }

    /// Machine seconds: wall seconds of its generations × its threads.
    pub(crate) fn machine_seconds(&self) -> f64 {
        let threads = match self.config.run.threads {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
            t => t,
        };
        self.column("wall_seconds").iter().sum::<f64>() * threads as f64
    }

    /// Mean of the last [`SOLVED_WINDOW`] evaluation success rates.
    pub fn final_success(&self) -> f64 {
        let s = self.column("eval_success");
        let tail = &s[s.len().saturating_sub(SOLVED_WINDOW)..];
        if tail.is_empty() {
            f64::NAN
        } else {
            tail.iter().sum::<f64>() / tail.len() as f64
        }
    }
}

/// The runs of one group (the seeds of one cell).
#[derive(Clone, Debug)]
pub(crate) struct Group {
    /// Group name.
    pub name: String,
    /// Its runs, in sweep order.
    pub runs: Vec<RunData>,
}

/// What a report covers.
#[derive(Clone, Debug)]
pub(crate) struct Study {
    /// Title (the sweep's or the run's name).
    pub title: String,
    /// The folders reported on (several when reports of one sweep's
    /// sessions are merged, [`Study::load_all`]).
    pub sources: Vec<PathBuf>,
    /// Groups, in sweep order.
    pub groups: Vec<Group>,
}

impl Study {
    /// Reads a sweep folder (with `index.json`) or a run folder. Cells of a
    /// sweep without metrics yet are left out.
    pub fn load(dir: &Path) -> Result<Self, ReportError> {
        if dir.join(crate::sweep::sweep_files::INDEX_JSON).exists() {
            let index = SweepIndex::load(dir)?;
            let mut groups: Vec<Group> = Vec::new();
            for c in &index.cells {
                let run_dir = dir.join(&c.dir);
                if !run_dir.join(files::METRICS).exists() {
                    continue;
                }
                let mut run = RunData::load(&run_dir, Some(&c.group))?;
                run.cell = Some(c.clone());
                if run.metrics.rows.is_empty() {
                    continue;
                }
                match groups.iter_mut().find(|g| g.name == c.group) {
                    Some(g) => g.runs.push(run),
                    None => groups.push(Group {
                        name: c.group.clone(),
                        runs: vec![run],
                    }),
                }
            }
            if groups.is_empty() {
                return Err(ReportError::Empty(dir.display().to_string()));
            }
            Ok(Study {
                title: index.name,
                sources: vec![dir.to_path_buf()],
                groups,
            })
        } else {
            let run = RunData::load(dir, None)?;
            if run.metrics.rows.is_empty() {
                return Err(ReportError::Empty(dir.display().to_string()));
            }
            Ok(Study {
                title: run.name.clone(),
                sources: vec![dir.to_path_buf()],
                groups: vec![Group {
                    name: run.name.clone(),
                    runs: vec![run],
                }],
            })
        }
    }

    /// Reads several sweep or run folders as one study: the sessions of one
    /// sweep (a machine that does not outlive a session keeps only what a
    /// session committed, `fgrl report --keep-runs`), or several sweeps.
    /// Groups keep the order they are first seen in; a run found in several
    /// folders under one name is taken once, from the folder where it went
    /// furthest (the most generations). Runs of one name whose configs
    /// differ beyond `[run]` are refused.
    pub fn load_all(dirs: &[PathBuf]) -> Result<Self, ReportError> {
        let (first, rest) = dirs
            .split_first()
            .ok_or_else(|| ReportError::Empty("no folder".into()))?;
        let mut study = Study::load(first)?;
        for dir in rest {
            study.absorb(Study::load(dir)?)?;
        }
        Ok(study)
    }

    fn absorb(&mut self, other: Study) -> Result<(), ReportError> {
        if !self.title.split(" + ").any(|t| t == other.title) {
            self.title = format!("{} + {}", self.title, other.title);
        }
        self.sources.extend(other.sources);
        for run in other.groups.into_iter().flat_map(|g| g.runs) {
            let known = self
                .groups
                .iter_mut()
                .flat_map(|g| g.runs.iter_mut())
                .find(|r| r.name == run.name);
            match known {
                Some(mine) => {
                    let differ = config_differences(&mine.config, &run.config);
                    if !differ.is_empty() {
                        return Err(ReportError::Mismatch {
                            first: mine.dir.display().to_string(),
                            second: run.dir.display().to_string(),
                            sections: differ.join(", "),
                        });
                    }
                    if run.metrics.rows.len() > mine.metrics.rows.len() {
                        let group = std::mem::take(&mut mine.group);
                        *mine = RunData { group, ..run };
                    }
                }
                None => match self.groups.iter_mut().find(|g| g.name == run.group) {
                    Some(g) => g.runs.push(run),
                    None => self.groups.push(Group {
                        name: run.group.clone(),
                        runs: vec![run],
                    }),
                },
            }
        }
        Ok(())
    }

    /// True when every run is a clustering run.
    pub(crate) fn is_clustering(&self) -> bool {
        self.groups
            .iter()
            .flat_map(|g| &g.runs)
            .all(|r| matches!(r.task(), Task::Clustering { .. }))
    }
}

/// The sections in which two runs' configs differ, `[run]` (budgets,
/// threads) and the process tables aside: two runs of one cell may have
/// run with other budgets or on other machines, never with another model,
/// environment, reward or optimiser.
fn config_differences(a: &RunConfig, b: &RunConfig) -> Vec<&'static str> {
    let mut d = Vec::new();
    if a.run.seed != b.run.seed {
        d.push("run.seed");
    }
    if a.env != b.env {
        d.push("env");
    }
    if a.hierarchy != b.hierarchy {
        d.push("hierarchy");
    }
    if a.model != b.model {
        d.push("model");
    }
    if a.reward != b.reward {
        d.push("reward");
    }
    if a.optimizer != b.optimizer {
        d.push("optimizer");
    }
    d
}

/// Median, minimum and maximum across seeds at each point of a curve.
#[derive(Clone, Debug, Default, PartialEq)]
pub(crate) struct Band {
    /// x of each point.
    pub x: Vec<f64>,
    /// Median across the seeds that have the point.
    pub median: Vec<f64>,
    /// Minimum across them.
    pub min: Vec<f64>,
    /// Maximum across them.
    pub max: Vec<f64>,
}

fn stats(values: &mut [f64]) -> Option<(f64, f64, f64)> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(f64::total_cmp);
    let n = values.len();
    let med = if n % 2 == 1 {
        values[n / 2]
    } else {
        0.5 * (values[n / 2 - 1] + values[n / 2])
    };
    Some((med, values[0], values[n - 1]))
}

/// The across-seed band of `column` per generation. A run that ended
/// solved holds its last value to the group's longest run; other runs count
/// only where they have a row. Generations where no run has a finite value
/// are left out.
pub(crate) fn band_by_generation(runs: &[RunData], column: &dyn Fn(&RunData) -> Vec<f64>) -> Band {
    let curves: Vec<(Vec<f64>, bool)> =
        runs.iter().map(|r| (column(r), r.ended_solved())).collect();
    let len = curves.iter().map(|(c, _)| c.len()).max().unwrap_or(0);
    let mut band = Band::default();
    for g in 0..len {
        let mut v: Vec<f64> = curves
            .iter()
            .filter_map(|(c, hold)| match c.get(g) {
                Some(&y) => Some(y),
                None if *hold => c.last().copied(),
                None => None,
            })
            .filter(|y| y.is_finite())
            .collect();
        if let Some((m, lo, hi)) = stats(&mut v) {
            band.x.push(g as f64);
            band.median.push(m);
            band.min.push(lo);
            band.max.push(hi);
        }
    }
    band
}

/// The across-seed band of `column` against environment steps, on `points`
/// evenly spaced step counts up to the longest run: each run contributes
/// its value at the last generation ending at or before the point.
pub(crate) fn band_by_steps(
    runs: &[RunData],
    column: &dyn Fn(&RunData) -> Vec<f64>,
    points: usize,
) -> Band {
    let curves: Vec<(Vec<f64>, Vec<f64>, bool)> = runs
        .iter()
        .map(|r| (r.column("total_env_steps"), column(r), r.ended_solved()))
        .collect();
    let end = curves
        .iter()
        .filter_map(|(s, _, _)| s.last().copied())
        .fold(0.0, f64::max);
    let start = curves
        .iter()
        .filter_map(|(s, _, _)| s.first().copied())
        .fold(f64::INFINITY, f64::min);
    let mut band = Band::default();
    // `end` is NaN-free here (a fold from 0.0 with f64::max), so `<=` is exact.
    if end <= 0.0 || points == 0 {
        return band;
    }
    for p in 0..points {
        let x = start + (end - start) * p as f64 / (points.max(2) - 1) as f64;
        let mut v: Vec<f64> = curves
            .iter()
            .filter_map(|(steps, ys, hold)| {
                let last = *steps.last()?;
                if x > last && !*hold {
                    return None;
                }
                // A run without this column (a level it does not have) has no value.
                let i = steps.partition_point(|&s| s <= x);
                i.checked_sub(1).and_then(|i| ys.get(i).copied())
            })
            .filter(|y| y.is_finite())
            .collect();
        if let Some((m, lo, hi)) = stats(&mut v) {
            band.x.push(x);
            band.median.push(m);
            band.min.push(lo);
            band.max.push(hi);
        }
    }
    band
}

/// Running mean over the last `window` values (fewer at the start); NaN
/// values are skipped. `window` 1 returns the curve as it is.
pub(crate) fn running_mean(values: &[f64], window: usize) -> Vec<f64> {
    (0..values.len())
        .map(|i| {
            let w = &values[(i + 1).saturating_sub(window.max(1))..=i];
            let finite: Vec<f64> = w.iter().copied().filter(|v| v.is_finite()).collect();
            if finite.is_empty() {
                f64::NAN
            } else {
                finite.iter().sum::<f64>() / finite.len() as f64
            }
        })
        .collect()
}

/// Median of the finite values (NaN when none).
pub fn median(values: &[f64]) -> f64 {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    stats(&mut v).map_or(f64::NAN, |s| s.0)
}

#[cfg(test)]
impl RunData {
    /// A run of the clustering FGNN config with `set` overrides and the
    /// metrics `csv`, for the report's unit tests.
    pub(crate) fn fixture(set: &[String], csv: &str) -> RunData {
        let config = RunConfig::load(
            &Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/clustering/fgnn.toml"),
            set,
        )
        .unwrap();
        RunData {
            name: "r".into(),
            group: "r".into(),
            seed: 1,
            config,
            metrics: MetricsTable::parse(csv, "metrics.csv").unwrap(),
            status: None,
            dir: PathBuf::new(),
            cell: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A two-level run whose one evaluation episode (of 10 steps) returned
    /// `workers` to the workers and 5 to the top.
    fn run(extrinsic_below_top: bool, workers: f64) -> RunData {
        let csv = format!(
            "generation,env_steps,train_env_steps,eval_return_l0,eval_return_l1\n0,110,100,{workers},5\n"
        );
        run_with(
            &[format!("reward.extrinsic_below_top={extrinsic_below_top}")],
            &csv,
        )
    }

    fn run_with(set: &[String], csv: &str) -> RunData {
        let mut set = set.to_vec();
        set.extend(["run.eval_episodes=1".into(), "reward.scale=0.5".into()]);
        RunData::fixture(&set, csv)
    }

    #[test]
    fn the_intrinsic_reward_is_the_level_return_less_the_top_return() {
        // (6 - 5) / 0.5 over 10 steps.
        assert_eq!(run(true, 6.0).intrinsic_per_step(0), vec![0.2]);
        assert!(run(true, 6.0).intrinsic_per_step(1).is_empty());
    }

    #[test]
    fn under_reward_hiding_the_intrinsic_reward_is_the_whole_return() {
        // 6 / 0.5 over 10 steps.
        assert_eq!(run(false, 6.0).intrinsic_per_step(0), vec![1.2]);
    }

    #[test]
    fn a_middle_level_is_read_without_what_it_was_paid_for_the_level_below() {
        // Three levels, 10 steps, scale 0.5, w 2: the workers' intrinsic sum
        // is (6 - 5) / 0.5 = 2; level 1 returned 5 + 0.5·I_1 + 2·2 = 10,
        // so I_1 = 2, 0.2 a step.
        let csv = "generation,env_steps,train_env_steps,eval_return_l0,eval_return_l1,eval_return_l2\n0,110,100,6,10,5\n";
        let r = run_with(&["reward.subordinate_intrinsic=2".into()], csv);
        assert_eq!(r.intrinsic_per_step(0), vec![0.2]);
        assert_eq!(r.intrinsic_per_step(1), vec![0.2]);
        // Read as the paper's reward, level 1 would seem to follow 5x better.
        let paper = run_with(&[], csv);
        assert_eq!(paper.intrinsic_per_step(1), vec![1.0]);
    }
}
