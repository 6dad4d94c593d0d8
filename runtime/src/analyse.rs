//! `fgrl analyse goals TRAJECTORY`: the paper's analysis of generated goals
//! (its `goals_fig`). For each pair of nodes with symmetric roles (left and
//! right knee, left and right leg's sub-manager), the goals both received
//! over an episode are embedded together in one dimension with t-SNE, and
//! each node's embedding is plotted against time (with a running mean), so
//! a gait's rhythm shows as two interleaved curves.
//!
//! t-SNE is the `bhtsne` crate (exact t-SNE, parallel, maintained), started
//! from a seeded embedding so the figure is the same every time.

use std::path::{Path, PathBuf};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde_json::Value;

use crate::report::data::{running_mean, Band};
use crate::report::plot::{write_figure, Figure, Panel, Series};

/// Errors of the goal analysis.
#[derive(Debug, thiserror::Error)]
pub enum AnalyseError {
    /// The trajectory is unreadable or lacks goals.
    #[error("trajectory {path}: {message}")]
    Trajectory {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// A pair names a node the trajectory does not have.
    #[error("--pairs: {0}")]
    Pair(String),
    /// Writing an output failed.
    #[error(transparent)]
    Report(#[from] crate::report::ReportError),
    /// Writing the CSV failed.
    #[error("cannot write {path}: {message}")]
    Write {
        /// The file.
        path: String,
        /// Why.
        message: String,
    },
}

/// The goals a trajectory holds: per level below the top, per node, per step.
#[derive(Clone, Debug)]
pub(crate) struct GoalSeries {
    /// Per level: its node names.
    pub names: Vec<Vec<String>>,
    /// Per level, per node: the goal received at each step.
    pub goals: Vec<Vec<Vec<Vec<f32>>>>,
}

impl GoalSeries {
    /// Reads the goals of a trajectory file.
    pub fn read(path: &Path) -> Result<Self, AnalyseError> {
        let bad = |message: String| AnalyseError::Trajectory {
            path: path.display().to_string(),
            message,
        };
        let (header, steps) = crate::trajectory::read_file(path).map_err(bad)?;
        let levels = header
            .get("levels")
            .and_then(Value::as_array)
            .cloned()
            .unwrap_or_default();
        let below_top = levels.len().saturating_sub(1);
        if below_top == 0 {
            return Err(bad(
                "the run's model is flat: no level receives goals".into()
            ));
        }
        let names: Vec<Vec<String>> = levels[..below_top]
            .iter()
            .map(|l| crate::trajectory::strings(l, "nodes"))
            .collect();
        let mut goals: Vec<Vec<Vec<Vec<f32>>>> =
            names.iter().map(|n| vec![Vec::new(); n.len()]).collect();
        for (k, step) in steps.iter().enumerate() {
            let g = step
                .get("goals")
                .and_then(Value::as_array)
                .ok_or_else(|| bad(format!("line {}: no goals", k + 2)))?;
            for (l, per_node) in g.iter().enumerate().take(below_top) {
                let rows = per_node
                    .as_array()
                    .ok_or_else(|| bad(format!("line {}: goals[{l}] is not a list", k + 2)))?;
                if rows.len() != names[l].len() {
                    return Err(bad(format!(
                        "line {}: goals[{l}] has {} nodes, level {l} has {}",
                        k + 2,
                        rows.len(),
                        names[l].len()
                    )));
                }
                for (i, r) in rows.iter().enumerate() {
                    let v: Vec<f32> = r
                        .as_array()
                        .map(|a| {
                            a.iter()
                                .map(|x| x.as_f64().unwrap_or(f64::NAN) as f32)
                                .collect()
                        })
                        .unwrap_or_default();
                    goals[l][i].push(v);
                }
            }
        }
        Ok(GoalSeries { names, goals })
    }

    /// Pairs of nodes whose names differ only by `left` ↔ `right`, per level.
    pub(crate) fn symmetric_pairs(&self) -> Vec<(usize, usize, usize)> {
        self.names
            .iter()
            .enumerate()
            .flat_map(|(l, names)| {
                left_right_pairs(names)
                    .into_iter()
                    .map(move |(i, j)| (l, i, j))
            })
            .collect()
    }

    /// Finds `a:b` (node names of one level).
    pub fn pair(&self, spec: &str) -> Result<(usize, usize, usize), AnalyseError> {
        let (a, b) = spec
            .split_once(':')
            .ok_or_else(|| AnalyseError::Pair(format!("{spec:?} is not NODE:NODE")))?;
        for (l, names) in self.names.iter().enumerate() {
            if let (Some(i), Some(j)) = (
                names.iter().position(|n| n == a),
                names.iter().position(|n| n == b),
            ) {
                return Ok((l, i, j));
            }
        }
        let all: Vec<String> = self.names.iter().flatten().cloned().collect();
        Err(AnalyseError::Pair(format!(
            "{spec:?}: no level has both nodes (nodes that receive goals: {})",
            all.join(", ")
        )))
    }
}

/// Indices of names that differ only by `left` ↔ `right` (left first).
pub(crate) fn left_right_pairs(names: &[String]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    for (i, a) in names.iter().enumerate() {
        if !a.contains("left") {
            continue;
        }
        let partner = a.replace("left", "right");
        if let Some(j) = names.iter().position(|b| *b == partner) {
            out.push((i, j));
        }
    }
    out
}

/// Samples up to which t-SNE is exact (above: FIt-SNE's interpolation).
pub const EXACT_UP_TO: usize = 600;

/// One-dimensional t-SNE of `samples` (rows of equal length), from a seeded start.
pub(crate) fn tsne_1d(samples: &[Vec<f32>], perplexity: f32, seed: u64) -> Vec<f32> {
    let n = samples.len();
    if n < 4 {
        return vec![0.0; n];
    }
    // bhtsne requires 3·perplexity < n − 1.
    let perplexity = perplexity.min((n as f32 - 2.0) / 3.0).max(1.0);
    let rows: Vec<&[f32]> = samples.iter().map(|s| s.as_slice()).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let normal = Normal::new(0.0f32, 1e-4).expect("valid normal");
    let init: Vec<f32> = (0..n).map(|_| normal.sample(&mut rng)).collect();
    let mut t: bhtsne::tSNE<f32, &[f32], 1> = bhtsne::tSNE::new(&rows);
    t.perplexity(perplexity)
        .epochs(1000)
        .initial_embedding(init);
    if n <= EXACT_UP_TO {
        t.exact(|a, b| {
            a.iter()
                .zip(b.iter())
                .map(|(x, y)| (x - y) * (x - y))
                .sum::<f32>()
        });
    } else {
        // FIt-SNE (FFT-interpolated repulsion, 1-D capable): O(n) per epoch
        // instead of O(n²); its neighbour tree needs a metric.
        t.fit_sne(|a, b| {
            a.iter()
                .zip(b.iter())
                .map(|(x, y)| (x - y) * (x - y))
                .sum::<f32>()
                .sqrt()
        });
    }
    t.embedding()
}

/// What `fgrl analyse goals` wrote.
#[derive(Clone, Debug)]
pub struct GoalAnalysis {
    /// The pairs analysed, as `level: a / b`.
    pub pairs: Vec<String>,
    /// The CSV.
    pub csv: PathBuf,
    /// The figure (SVG; a PNG beside it).
    pub figure: PathBuf,
    /// Per pair, the embeddings of the first node's and the second node's goals.
    pub embeddings: Vec<(Vec<f32>, Vec<f32>)>,
}

/// Runs the analysis: `pairs` as `a:b` names (empty: the symmetric pairs).
pub fn analyse_goals(
    path: &Path,
    pairs: &[String],
    out_dir: Option<&Path>,
    perplexity: f32,
    smooth: usize,
) -> Result<GoalAnalysis, AnalyseError> {
    let series = GoalSeries::read(path)?;
    let chosen: Vec<(usize, usize, usize)> = if pairs.is_empty() {
        series.symmetric_pairs()
    } else {
        pairs
            .iter()
            .map(|p| series.pair(p))
            .collect::<Result<_, _>>()?
    };
    if chosen.is_empty() {
        return Err(AnalyseError::Pair(
            "no left/right pairs among the nodes; name them with --pairs A:B".into(),
        ));
    }
    let dir = out_dir.map(Path::to_path_buf).unwrap_or_else(|| {
        path.parent()
            .map_or_else(|| PathBuf::from("."), Path::to_path_buf)
    });
    std::fs::create_dir_all(&dir).map_err(|e| AnalyseError::Write {
        path: dir.display().to_string(),
        message: e.to_string(),
    })?;
    let stem = path
        .file_stem()
        .map_or_else(|| "trajectory".into(), |s| s.to_string_lossy().into_owned());
    let mut csv = String::from("level,pair,node,t,tsne,tsne_smoothed\n");
    let mut panels = Vec::new();
    let mut labels = Vec::new();
    let mut embeddings = Vec::new();
    for (k, &(l, i, j)) in chosen.iter().enumerate() {
        let (a, b) = (&series.goals[l][i], &series.goals[l][j]);
        let samples: Vec<Vec<f32>> = a.iter().chain(b.iter()).cloned().collect();
        let e = tsne_1d(&samples, perplexity, 1 + k as u64);
        let (ea, eb) = e.split_at(a.len());
        let (na, nb) = (&series.names[l][i], &series.names[l][j]);
        let label = format!("level {l}: {na} / {nb}");
        let mut series_out = Vec::new();
        for (name, emb) in [(na, ea), (nb, eb)] {
            let raw: Vec<f64> = emb.iter().map(|&v| v as f64).collect();
            let sm = running_mean(&raw, smooth);
            for (t, (r, s)) in raw.iter().zip(&sm).enumerate() {
                csv += &format!("{l},{k},{name},{t},{r},{s}\n");
            }
            let x: Vec<f64> = (0..sm.len()).map(|t| t as f64).collect();
            series_out.push(Series {
                label: name.clone(),
                band: Band {
                    x,
                    median: sm.clone(),
                    min: sm.clone(),
                    max: sm,
                },
            });
        }
        panels.push(Panel {
            title: label.clone(),
            series: series_out,
        });
        labels.push(label);
        embeddings.push((ea.to_vec(), eb.to_vec()));
    }
    let csv_path = dir.join(format!("{stem}-goals.csv"));
    std::fs::write(&csv_path, csv).map_err(|e| AnalyseError::Write {
        path: csv_path.display().to_string(),
        message: e.to_string(),
    })?;
    let fig = Figure {
        stem: format!("{stem}-goals"),
        title: format!("goals received, 1-D t-SNE ({smooth}-step running mean)"),
        x_label: "step".into(),
        y_label: "t-SNE embedding".into(),
        y_range: None,
        panels,
    };
    let (svg, _png) = write_figure(&dir, &fig)?;
    Ok(GoalAnalysis {
        pairs: labels,
        csv: csv_path,
        figure: svg,
        embeddings,
    })
}
