//! `metrics.csv`: one row per generation, appended and flushed as it ends.
//!
//! Columns: `generation, env_steps, train_env_steps, wall_seconds,
//! ask_seconds, episodes_seconds, tell_seconds, eval_seconds`, then per level
//! `l`: `train_fitness_mean_l, train_fitness_max_l, eval_return_l, sigma_l`,
//! then `eval_success, eval_nmi_median, success_running20, total_env_steps`.
//!
//! A generation's evaluation shares a batch with the next generation's
//! training episodes; `eval_seconds` and the next row's `episodes_seconds`
//! split that batch's time by env steps, and `wall_seconds` sums the stages,
//! so the column adds up to the run's time.

use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// Evaluations the "solved" criterion averages over.
pub(crate) const SOLVED_WINDOW: usize = 20;
/// Mean success over the window above which the task counts as solved.
pub(crate) const SOLVED_THRESHOLD: f64 = 0.95;

/// The paper's "solved the task": the running mean of the last
/// [`SOLVED_WINDOW`] evaluation success rates above [`SOLVED_THRESHOLD`],
/// once there are that many evaluations.
pub fn solved(evaluations: usize, running_mean: f64) -> bool {
    evaluations >= SOLVED_WINDOW && running_mean > SOLVED_THRESHOLD
}

/// The figures of one generation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GenerationRecord {
    /// Generation index (0-based).
    pub generation: u64,
    /// Environment steps of this generation (training and evaluation).
    pub env_steps: u64,
    /// Of those, training steps.
    pub train_env_steps: u64,
    /// Wall seconds of this generation.
    pub wall_seconds: f64,
    /// Per-stage wall seconds.
    pub times: StageTimes,
    /// Per-level mean training fitness (return minus L2 decay).
    pub train_fitness_mean: Vec<f64>,
    /// Per-level best training fitness.
    pub train_fitness_max: Vec<f64>,
    /// Per-level evaluation return of the means.
    pub eval_return: Vec<f64>,
    /// Evaluation success rate.
    pub eval_success: f64,
    /// Evaluation median NMI.
    pub eval_nmi_median: f64,
    /// Running mean of the last 20 evaluation success rates.
    pub success_running20: f64,
    /// Per-level step size after the update.
    pub sigma: Vec<f64>,
    /// Environment steps of the run so far.
    pub total_env_steps: u64,
}

/// The CSV header for `levels` levels.
pub fn header(levels: usize) -> String {
    let mut h = vec![
        "generation".to_string(),
        "env_steps".into(),
        "train_env_steps".into(),
        "wall_seconds".into(),
        "ask_seconds".into(),
        "episodes_seconds".into(),
        "tell_seconds".into(),
        "eval_seconds".into(),
    ];
    for l in 0..levels {
        h.push(format!("train_fitness_mean_l{l}"));
        h.push(format!("train_fitness_max_l{l}"));
        h.push(format!("eval_return_l{l}"));
        h.push(format!("sigma_l{l}"));
    }
    for c in [
        "eval_success",
        "eval_nmi_median",
        "success_running20",
        "total_env_steps",
    ] {
        h.push(c.into());
    }
    h.join(",")
}

fn row(r: &GenerationRecord) -> String {
    let mut v = vec![
        r.generation.to_string(),
        r.env_steps.to_string(),
        r.train_env_steps.to_string(),
        format!("{:.6}", r.wall_seconds),
        format!("{:.6}", r.times.ask),
        format!("{:.6}", r.times.episodes),
        format!("{:.6}", r.times.tell),
        format!("{:.6}", r.times.eval),
    ];
    for l in 0..r.sigma.len() {
        v.push(num(r.train_fitness_mean[l]));
        v.push(num(r.train_fitness_max[l]));
        v.push(num(r.eval_return[l]));
        v.push(num(r.sigma[l]));
    }
    v.push(num(r.eval_success));
    v.push(num(r.eval_nmi_median));
    v.push(num(r.success_running20));
    v.push(r.total_env_steps.to_string());
    v.join(",")
}

fn num(x: f64) -> String {
    if x.is_nan() {
        String::new()
    } else {
        format!("{x:.6}")
    }
}

/// The metrics file of a run.
pub(crate) struct MetricsCsv {
    file: File,
    #[allow(dead_code)]
    path: PathBuf,
}

impl MetricsCsv {
    /// Creates the file with its header.
    pub fn create(path: &Path, levels: usize) -> std::io::Result<Self> {
        let mut file = File::create(path)?;
        writeln!(file, "{}", header(levels))?;
        file.sync_data()?;
        Ok(MetricsCsv {
            file,
            path: path.to_path_buf(),
        })
    }

    /// Reopens for appending after keeping only the rows of generations
    /// `< generations_done` (rows written after the checkpoint are dropped,
    /// so a resumed run neither repeats nor loses a generation).
    pub(crate) fn reopen(
        path: &Path,
        levels: usize,
        generations_done: u64,
    ) -> std::io::Result<Self> {
        let want = header(levels);
        let mut kept = vec![want.clone()];
        if let Ok(f) = File::open(path) {
            let mut lines = BufReader::new(f).lines();
            if let Some(h) = lines.next() {
                let h = h?;
                if h != want {
                    return Err(std::io::Error::other(format!(
                        "header does not match this run's levels (expected `{want}`)"
                    )));
                }
            }
            for line in lines {
                let line = line?;
                let g: Option<u64> = line.split(',').next().and_then(|v| v.parse().ok());
                match g {
                    Some(g) if g < generations_done => kept.push(line),
                    _ => {}
                }
            }
        }
        let body = kept.join("\n") + "\n";
        fgrl_trainer::checkpoint::write_atomic(path, body.as_bytes())
            .map_err(std::io::Error::other)?;
        let file = OpenOptions::new().append(true).open(path)?;
        Ok(MetricsCsv {
            file,
            path: path.to_path_buf(),
        })
    }

    /// Appends one generation's row and flushes it to disk.
    pub fn append(&mut self, r: &GenerationRecord) -> std::io::Result<()> {
        writeln!(self.file, "{}", row(r))?;
        self.file.flush()
    }
}

/// The lines of a `metrics.csv` text, header first, without its wall-time
/// columns (`*_seconds`): what two runs of one config and seed agree on,
/// however their processes were scheduled (or crashed and recovered).
pub fn without_timing(text: &str) -> Vec<String> {
    let mut lines = text.lines();
    let Some(head) = lines.next() else {
        return Vec::new();
    };
    let timed: Vec<bool> = head.split(',').map(|h| h.ends_with("_seconds")).collect();
    std::iter::once(head)
        .chain(lines)
        .map(|l| {
            l.split(',')
                .enumerate()
                .filter(|(i, _)| !timed.get(*i).copied().unwrap_or(false))
                .map(|(_, v)| v)
                .collect::<Vec<_>>()
                .join(",")
        })
        .collect()
}

/// A `metrics.csv` read back: its header and its rows as numbers (an empty
/// field, written for a figure the task does not have, reads as NaN). The
/// one reader of the file for benches, reports and tests.
#[derive(Clone, Debug, PartialEq)]
pub struct MetricsTable {
    /// Column names.
    pub header: Vec<String>,
    /// One row per generation, a value per column.
    pub rows: Vec<Vec<f64>>,
}

/// Errors reading a `metrics.csv`.
#[derive(Debug, thiserror::Error)]
pub enum MetricsReadError {
    /// The file could not be read.
    #[error("cannot read {path}: {cause}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        cause: std::io::Error,
    },
    /// A line is not a row of numbers under the header.
    #[error("{path}: line {line}: {message}")]
    Malformed {
        /// The file.
        path: String,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
}

impl MetricsTable {
    /// Reads a metrics file.
    pub fn read(path: &Path) -> Result<Self, MetricsReadError> {
        let text = std::fs::read_to_string(path).map_err(|cause| MetricsReadError::Io {
            path: path.display().to_string(),
            cause,
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Parses metrics text; `origin` names it in errors.
    pub fn parse(text: &str, origin: &str) -> Result<Self, MetricsReadError> {
        let mut lines = text.lines();
        let header: Vec<String> = lines
            .next()
            .ok_or_else(|| MetricsReadError::Malformed {
                path: origin.into(),
                line: 1,
                message: "empty file (no header)".into(),
            })?
            .split(',')
            .map(str::to_string)
            .collect();
        let mut rows = Vec::new();
        for (n, line) in lines.enumerate() {
            if line.is_empty() {
                continue;
            }
            let fields: Vec<&str> = line.split(',').collect();
            if fields.len() != header.len() {
                return Err(MetricsReadError::Malformed {
                    path: origin.into(),
                    line: n + 2,
                    message: format!("{} fields under a header of {}", fields.len(), header.len()),
                });
            }
            let row = fields
                .iter()
                .zip(&header)
                .map(|(f, h)| {
                    if f.is_empty() {
                        Ok(f64::NAN)
                    } else {
                        f.parse::<f64>().map_err(|_| MetricsReadError::Malformed {
                            path: origin.into(),
                            line: n + 2,
                            message: format!("column {h}: {f:?} is not a number"),
                        })
                    }
                })
                .collect::<Result<Vec<f64>, _>>()?;
            rows.push(row);
        }
        Ok(MetricsTable { header, rows })
    }

    /// The values of a column, or None when the file has no such column.
    pub fn column(&self, name: &str) -> Option<Vec<f64>> {
        let i = self.header.iter().position(|h| h == name)?;
        Some(self.rows.iter().map(|r| r[i]).collect())
    }

    /// Levels of the run (from its `eval_return_l*` columns).
    pub fn levels(&self) -> usize {
        self.header
            .iter()
            .filter(|h| h.starts_with("eval_return_l"))
            .count()
    }
}

/// Per-stage wall time of a generation, in seconds.
///
/// A generation's evaluation and the next generation's training episodes run
/// as one batch ([`crate::train::Experiment::step_generation`]); that batch's time is split
/// between the two by env steps.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StageTimes {
    /// CMA-ES sampling.
    pub ask: f64,
    /// Training episodes (their share of a shared batch).
    pub episodes: f64,
    /// CMA-ES update.
    pub tell: f64,
    /// Evaluation of the means (its share of a shared batch).
    pub eval: f64,
}

/// The median of `values` (sorted in place; NaN when empty).
pub fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    median_sorted(values)
}

pub(crate) fn median_sorted(x: &[f64]) -> f64 {
    match x.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => x[n / 2],
        n => 0.5 * (x[n / 2 - 1] + x[n / 2]),
    }
}

#[cfg(test)]
mod tests {
    use super::without_timing;

    #[test]
    fn metrics_tables_read_numbers_and_empty_fields_as_nan() {
        let t = super::MetricsTable::parse(
            "generation,eval_return_l0,eval_return_l1,eval_success\n0,1.5,2,\n1,2.5,3,0.5\n",
            "m.csv",
        )
        .unwrap();
        assert_eq!(t.column("eval_return_l0").unwrap(), [1.5, 2.5]);
        assert!(t.column("eval_success").unwrap()[0].is_nan());
        assert_eq!(t.levels(), 2);
        assert!(t.column("nope").is_none());
        let e = super::MetricsTable::parse("a,b\n1\n", "m.csv")
            .unwrap_err()
            .to_string();
        assert!(e.contains("m.csv: line 2"), "{e}");
        let e = super::MetricsTable::parse("a,b\n1,x\n", "m.csv")
            .unwrap_err()
            .to_string();
        assert!(e.contains("column b"), "{e}");
    }

    #[test]
    fn timing_columns_are_dropped_from_every_line() {
        let text =
            "generation,wall_seconds,eval_return_l0,eval_seconds\n0,1.5,-0.25,0.3\n1,2.5,0.5,0.4\n";
        assert_eq!(
            without_timing(text),
            ["generation,eval_return_l0", "0,-0.25", "1,0.5"]
        );
        assert!(without_timing("").is_empty());
    }
}
