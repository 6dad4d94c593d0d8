//! The paper-style tables: clustering in both readings of `tab:clustering`
//! (the minimum and maximum of the across-seed median NMI curve, and of the
//! seeds' final NMI) with success, and locomotion returns; the paper's
//! values beside ours where known.

use fgrl_policy::ModelKind;

use super::data::{band_by_generation, median, running_mean, Group, RunData, Task};

/// Generations the locomotion table's "final return" averages over: one
/// evaluation of the means is a handful of episodes, too noisy alone.
pub(crate) const FINAL_WINDOW: usize = 10;

/// Bins of environment steps over the longest run in which the seed-mean
/// curve averages each run's evaluations (1M steps at the paper's 2·10⁷).
pub(crate) const CURVE_BINS: usize = 20;

/// The paper's `tab:clustering`, typed from its source (see results/paper/).
const PAPER_CLUSTERING: &str = include_str!("../../../results/paper/clustering.csv");
/// The paper's MuJoCo normalisers (maximum returns obtained).
const PAPER_MUJOCO: &str = include_str!("../../../results/paper/mujoco.csv");

/// The paper's row name for a run's model: `FGNN`, `FDS (one-step goals)`.
pub(crate) fn paper_model(run: &RunData) -> String {
    let m = &run.config.model;
    let name = match m.kind {
        ModelKind::Fgnn => "FGNN",
        ModelKind::Fds => "FDS",
        ModelKind::Gnn => "GNN",
        ModelKind::Ds => "DS",
        ModelKind::Mlp => "MLP",
    };
    // Clustering holds goals for `goal_periods` steps; unset means every step.
    let one_step = m.kind.is_feudal()
        && matches!(run.task(), Task::Clustering { .. })
        && m.goal_periods
            .as_ref()
            .is_none_or(|p| p.iter().all(|&x| x <= 1));
    if one_step {
        format!("{name} (one-step goals)")
    } else {
        name.to_string()
    }
}

/// The paper's (min, max) NMI for a model and (β, N_β), if it has one.
pub(crate) fn paper_clustering(model: &str, beta: usize, n_beta: usize) -> Option<(f64, f64)> {
    PAPER_CLUSTERING.lines().skip(1).find_map(|l| {
        let f: Vec<&str> = l.split(',').collect();
        (f.len() == 5 && f[0] == model && f[1] == beta.to_string() && f[2] == n_beta.to_string())
            .then(|| Some((f[3].parse().ok()?, f[4].parse().ok()?)))
            .flatten()
    })
}

/// The paper's maximum return for an agent (its curves' normaliser).
pub(crate) fn paper_max_return(agent: &str) -> Option<f64> {
    PAPER_MUJOCO.lines().skip(1).find_map(|l| {
        let (a, v) = l.split_once(',')?;
        (a == agent).then(|| v.trim().parse().ok()).flatten()
    })
}

/// One row of the clustering table.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct ClusteringRow {
    /// Group name.
    pub group: String,
    /// Paper row name.
    pub model: String,
    /// Communities.
    pub beta: usize,
    /// Nodes per community.
    pub n_beta: usize,
    /// Seeds.
    pub seeds: usize,
    /// Seeds that solved the task.
    pub solved: usize,
    /// Median generation at which the solved seeds solved it.
    pub solved_at_median: f64,
    /// Mean over seeds of the last 20 evaluations' success.
    pub final_success: f64,
    /// Median over seeds of the last evaluation's median NMI.
    pub final_nmi_median: f64,
    /// Minimum of the across-seed median NMI curve.
    pub nmi_min: f64,
    /// Maximum of it.
    pub nmi_max: f64,
    /// Minimum over seeds of the last evaluation's median NMI: the other
    /// reading of the paper's table, (min, max) over its runs (see
    /// `docs/reproduction.md`, "How the paper's table reads").
    pub seed_final_nmi_min: f64,
    /// Maximum over seeds of the same.
    pub seed_final_nmi_max: f64,
    /// The paper's (min, max).
    pub paper: Option<(f64, f64)>,
    /// Most generations any seed ran.
    pub generations: usize,
    /// Median environment steps per seed.
    pub env_steps: f64,
    /// Machine hours of all seeds.
    pub machine_hours: f64,
}

/// One row of the locomotion table.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct LocomotionRow {
    /// Group name.
    pub group: String,
    /// Agent.
    pub agent: String,
    /// Paper model name.
    pub model: String,
    /// Seeds.
    pub seeds: usize,
    /// Median over seeds of the mean evaluation return of the last
    /// [`FINAL_WINDOW`] generations.
    pub final_median: f64,
    /// The best seed's figure of the same.
    pub final_max: f64,
    /// Median over seeds of each seed's best evaluation return.
    pub best_median: f64,
    /// The best evaluation return of any seed.
    pub best_max: f64,
    /// The highest point of the seed-mean curve ([`seed_mean_curve_max`]):
    /// how the paper's figures, means over seeds, are read.
    pub seed_mean_max: f64,
    /// The paper's maximum return for the agent.
    pub paper_max: Option<f64>,
    /// Median environment steps per seed.
    pub env_steps: f64,
    /// Machine hours of all seeds.
    pub machine_hours: f64,
}

/// The maximum of a group's curve read as the paper draws its curves, means
/// over seeds: each run's evaluation returns are averaged within each of
/// [`CURVE_BINS`] equal bins of environment steps up to the longest run's
/// end, the bins that every run has an evaluation in are averaged over the
/// runs, and the highest of those means is returned (NaN when no bin has
/// every run). A single lucky evaluation moves it by a bin's share only.
pub(crate) fn seed_mean_curve_max(runs: &[RunData]) -> f64 {
    let curves: Vec<(Vec<f64>, Vec<f64>)> = runs
        .iter()
        .map(|r| (r.column("total_env_steps"), r.top_return()))
        .collect();
    let end = curves
        .iter()
        .filter_map(|(s, _)| s.last().copied())
        .fold(0.0, f64::max);
    if runs.is_empty() || end <= 0.0 {
        return f64::NAN;
    }
    let width = end / CURVE_BINS as f64;
    let mut sums = [0.0; CURVE_BINS];
    let mut complete = [true; CURVE_BINS];
    for (steps, ys) in &curves {
        let mut bins = [(0.0, 0usize); CURVE_BINS];
        for (&s, &y) in steps.iter().zip(ys) {
            if y.is_finite() {
                let b = ((s / width) as usize).min(CURVE_BINS - 1);
                bins[b].0 += y;
                bins[b].1 += 1;
            }
        }
        for (b, &(sum, n)) in bins.iter().enumerate() {
            if n == 0 {
                complete[b] = false;
            } else {
                sums[b] += sum / n as f64;
            }
        }
    }
    sums.iter()
        .zip(&complete)
        .filter(|(_, &c)| c)
        .map(|(s, _)| s / runs.len() as f64)
        .fold(f64::NAN, f64::max)
}

fn common(group: &Group) -> (usize, f64, f64) {
    let generations = group
        .runs
        .iter()
        .map(|r| r.metrics.rows.len())
        .max()
        .unwrap_or(0);
    let steps: Vec<f64> = group.runs.iter().map(|r| r.env_steps_done()).collect();
    let hours = group.runs.iter().map(RunData::machine_seconds).sum::<f64>() / 3600.0;
    (generations, median(&steps), hours)
}

/// The clustering row of a group (None when its runs are not clustering).
pub(crate) fn clustering_row(group: &Group) -> Option<ClusteringRow> {
    let first = group.runs.first()?;
    let Task::Clustering { beta, n_beta } = first.task() else {
        return None;
    };
    let model = paper_model(first);
    let nmi = band_by_generation(&group.runs, &|r| r.column("eval_nmi_median"));
    let solved_at: Vec<f64> = group
        .runs
        .iter()
        .filter_map(|r| r.solved_at())
        .map(|g| g as f64)
        .collect();
    let finals: Vec<f64> = group
        .runs
        .iter()
        .map(|r| {
            r.column("eval_nmi_median")
                .last()
                .copied()
                .unwrap_or(f64::NAN)
        })
        .collect();
    let (generations, env_steps, machine_hours) = common(group);
    let fold = |init: f64, f: fn(f64, f64) -> f64| nmi.median.iter().copied().fold(init, f);
    Some(ClusteringRow {
        group: group.name.clone(),
        paper: paper_clustering(&model, beta, n_beta),
        model,
        beta,
        n_beta,
        seeds: group.runs.len(),
        solved: solved_at.len(),
        solved_at_median: median(&solved_at),
        final_success: group.runs.iter().map(RunData::final_success).sum::<f64>()
            / group.runs.len() as f64,
        final_nmi_median: median(&finals),
        seed_final_nmi_min: finals.iter().copied().fold(f64::NAN, f64::min),
        seed_final_nmi_max: finals.iter().copied().fold(f64::NAN, f64::max),
        nmi_min: if nmi.median.is_empty() {
            f64::NAN
        } else {
            fold(f64::INFINITY, f64::min)
        },
        nmi_max: if nmi.median.is_empty() {
            f64::NAN
        } else {
            fold(f64::NEG_INFINITY, f64::max)
        },
        generations,
        env_steps,
        machine_hours,
    })
}

/// The locomotion row of a group.
pub(crate) fn locomotion_row(group: &Group) -> Option<LocomotionRow> {
    let first = group.runs.first()?;
    let Task::Locomotion { agent } = first.task() else {
        return None;
    };
    let last: Vec<f64> = group
        .runs
        .iter()
        .map(|r| {
            running_mean(&r.top_return(), FINAL_WINDOW)
                .last()
                .copied()
                .unwrap_or(f64::NAN)
        })
        .collect();
    let best: Vec<f64> = group
        .runs
        .iter()
        .map(|r| {
            r.top_return()
                .into_iter()
                .filter(|v| v.is_finite())
                .fold(f64::NAN, f64::max)
        })
        .collect();
    let (_, env_steps, machine_hours) = common(group);
    let max = |v: &[f64]| {
        v.iter()
            .copied()
            .filter(|x| x.is_finite())
            .fold(f64::NAN, f64::max)
    };
    Some(LocomotionRow {
        group: group.name.clone(),
        paper_max: paper_max_return(&agent),
        model: paper_model(first),
        agent,
        seeds: group.runs.len(),
        final_median: median(&last),
        final_max: max(&last),
        best_median: median(&best),
        best_max: max(&best),
        seed_mean_max: seed_mean_curve_max(&group.runs),
        env_steps,
        machine_hours,
    })
}

/// A ratio to the paper's value, to two decimals, except that one short of
/// the paper that would round to 1.00 is cut to three (0.9969 reads 0.996):
/// only a figure that reaches the paper's reads 1.00.
fn ratio(x: f64) -> String {
    if (0.995..1.0).contains(&x) {
        format!("{:.3}", (x * 1000.0).floor() / 1000.0)
    } else {
        f2(x)
    }
}

fn f2(x: f64) -> String {
    if x.is_finite() {
        format!("{x:.2}")
    } else {
        "–".into()
    }
}

fn f0(x: f64) -> String {
    if x.is_finite() {
        format!("{x:.0}")
    } else {
        "–".into()
    }
}

fn steps(x: f64) -> String {
    if !x.is_finite() {
        "–".into()
    } else if x >= 1e6 {
        format!("{:.2}M", x / 1e6)
    } else if x >= 1e3 {
        format!("{:.0}k", x / 1e3)
    } else {
        format!("{x:.0}")
    }
}

/// Header and cells of the clustering table (for markdown, CSV and HTML).
pub(crate) fn clustering_cells(rows: &[ClusteringRow]) -> (Vec<&'static str>, Vec<Vec<String>>) {
    let header = vec![
        "cell",
        "model",
        "β",
        "N_β",
        "solved",
        "solved at (median gen)",
        "final success",
        "final NMI (median)",
        "median NMI curve (min, max)",
        "final NMI over seeds (min, max)",
        "paper NMI (min, max)",
        "generations",
        "env steps",
        "machine h",
    ];
    let cells = rows
        .iter()
        .map(|r| {
            vec![
                r.group.clone(),
                r.model.clone(),
                r.beta.to_string(),
                r.n_beta.to_string(),
                format!("{}/{}", r.solved, r.seeds),
                f0(r.solved_at_median),
                format!("{:.0}%", 100.0 * r.final_success),
                f2(r.final_nmi_median),
                format!("({}, {})", f2(r.nmi_min), f2(r.nmi_max)),
                format!(
                    "({}, {})",
                    f2(r.seed_final_nmi_min),
                    f2(r.seed_final_nmi_max)
                ),
                r.paper
                    .map_or("–".into(), |(a, b)| format!("({}, {})", f2(a), f2(b))),
                r.generations.to_string(),
                steps(r.env_steps),
                format!("{:.2}", r.machine_hours),
            ]
        })
        .collect();
    (header, cells)
}

/// Header and cells of the locomotion table.
pub(crate) fn locomotion_cells(rows: &[LocomotionRow]) -> (Vec<&'static str>, Vec<Vec<String>>) {
    let header = vec![
        "cell",
        "agent",
        "model",
        "seeds",
        "final return, last 10 gens (median)",
        "final return, last 10 gens (best seed)",
        "best evaluation (median)",
        "best evaluation (any seed)",
        "seed-mean curve max",
        "paper max",
        "best / paper",
        "seed-mean max / paper",
        "env steps",
        "machine h",
    ];
    let cells = rows
        .iter()
        .map(|r| {
            vec![
                r.group.clone(),
                r.agent.clone(),
                r.model.clone(),
                r.seeds.to_string(),
                f0(r.final_median),
                f0(r.final_max),
                f0(r.best_median),
                f0(r.best_max),
                f0(r.seed_mean_max),
                r.paper_max.map_or("–".into(), f0),
                r.paper_max.map_or("–".into(), |p| ratio(r.best_max / p)),
                r.paper_max
                    .map_or("–".into(), |p| ratio(r.seed_mean_max / p)),
                steps(r.env_steps),
                format!("{:.2}", r.machine_hours),
            ]
        })
        .collect();
    (header, cells)
}

/// A markdown table.
pub fn markdown(header: &[&str], cells: &[Vec<String>]) -> String {
    let mut s = format!("| {} |\n", header.join(" | "));
    s += &format!("|{}\n", "---|".repeat(header.len()));
    for row in cells {
        s += &format!("| {} |\n", row.join(" | "));
    }
    s
}

/// A number as a CSV field: plain digits, empty where it is missing (NaN).
fn csv_number(x: f64) -> String {
    if x.is_finite() {
        format!("{x}")
    } else {
        String::new()
    }
}

/// The same table as CSV (machine-readable: plain numbers, no formatting).
pub(crate) fn clustering_csv(rows: &[ClusteringRow]) -> String {
    let mut s = String::from(
        "cell,model,beta,n_beta,seeds,solved,solved_at_median,final_success,final_nmi_median,nmi_min,nmi_max,seed_final_nmi_min,seed_final_nmi_max,paper_nmi_min,paper_nmi_max,generations,env_steps,machine_hours\n",
    );
    let n = csv_number;
    for r in rows {
        s += &format!(
            "{},\"{}\",{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            r.group,
            r.model,
            r.beta,
            r.n_beta,
            r.seeds,
            r.solved,
            n(r.solved_at_median),
            n(r.final_success),
            n(r.final_nmi_median),
            n(r.nmi_min),
            n(r.nmi_max),
            n(r.seed_final_nmi_min),
            n(r.seed_final_nmi_max),
            r.paper.map_or(String::new(), |p| n(p.0)),
            r.paper.map_or(String::new(), |p| n(p.1)),
            r.generations,
            n(r.env_steps),
            n(r.machine_hours),
        );
    }
    s
}

/// The locomotion table as CSV.
pub(crate) fn locomotion_csv(rows: &[LocomotionRow]) -> String {
    let mut s = String::from(
        "cell,agent,model,seeds,final_median,final_max,best_median,best_max,seed_mean_max,paper_max,env_steps,machine_hours\n",
    );
    let n = csv_number;
    for r in rows {
        s += &format!(
            "{},{},\"{}\",{},{},{},{},{},{},{},{},{}\n",
            r.group,
            r.agent,
            r.model,
            r.seeds,
            n(r.final_median),
            n(r.final_max),
            n(r.best_median),
            n(r.best_max),
            n(r.seed_mean_max),
            r.paper_max.map_or(String::new(), n),
            n(r.env_steps),
            n(r.machine_hours),
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_paper_tables_are_read() {
        assert_eq!(paper_clustering("FGNN", 6, 40), Some((0.84, 0.94)));
        assert_eq!(
            paper_clustering("FDS (one-step goals)", 2, 40),
            Some((0.004, 0.013))
        );
        assert_eq!(paper_clustering("MLP", 2, 10), None);
        assert_eq!(paper_max_return("walker_7_main"), Some(2817.0));
        assert_eq!(paper_max_return("hopper_3"), None);
        // Every line of the file parses.
        assert_eq!(PAPER_CLUSTERING.lines().skip(1).count(), 36);
    }

    #[test]
    fn a_ratio_short_of_the_paper_never_reads_as_reaching_it() {
        assert_eq!(ratio(1912.0 / 1918.0), "0.996");
        assert_eq!(ratio(0.9999), "0.999");
        assert_eq!(ratio(1.0), "1.00");
        assert_eq!(ratio(3328.0 / 3175.0), "1.05");
        assert_eq!(ratio(2338.0 / 2817.0), "0.83");
        assert_eq!(ratio(f64::NAN), "–");
    }

    /// A run whose evaluations returned `returns[i]` after `steps[i]` steps.
    fn run(steps: &[f64], returns: &[f64]) -> RunData {
        let mut csv = String::from("generation,total_env_steps,eval_return_l0,eval_return_l1\n");
        for (g, (s, r)) in steps.iter().zip(returns).enumerate() {
            csv += &format!("{g},{s},0,{r}\n");
        }
        RunData::fixture(&[], &csv)
    }

    #[test]
    fn the_seed_mean_curve_averages_bins_before_seeds() {
        // Bins are 1 step wide (20 steps, 20 bins). Seed a's single high
        // evaluation at step 10.5 shares its bin with a low one.
        let a = run(
            &[0.5, 10.2, 10.5, 19.5, 20.0],
            &[0.0, 100.0, 300.0, 50.0, 50.0],
        );
        let b = run(&[0.5, 10.9, 19.9], &[10.0, 100.0, 150.0]);
        // Bin 10: (200 + 100) / 2; bin 19: (50 + 150) / 2; bin 0: 5.
        assert_eq!(seed_mean_curve_max(&[a.clone(), b.clone()]), 150.0);
        // Not the best single evaluation (300), nor the best seed's.
        assert_eq!(seed_mean_curve_max(std::slice::from_ref(&a)), 200.0);
        // A bin one seed has no evaluation in does not count.
        let c = run(&[0.5], &[1000.0]);
        let d = run(&[3.5, 20.0], &[7.0, 9.0]);
        assert!(seed_mean_curve_max(&[c, d]).is_nan());
        assert!(seed_mean_curve_max(&[]).is_nan());
    }
}
