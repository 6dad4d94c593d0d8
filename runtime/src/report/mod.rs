//! `fgrl report DIR`: learning curves (SVG and PNG), the paper-style table
//! (markdown and CSV, the paper's values beside ours) and a static
//! `index.html` showing all of it, for a run folder or a sweep folder.
//!
//! Reads only the folders (config.toml, metrics.csv, run.json, the sweep
//! index) and the paper's figures compiled into the binary; writes only
//! the report's folder (`DIR/report/` or `--out`). Several folders make one
//! report ([`Study::load_all`]); `--keep-runs` keeps the data behind it
//! ([`keep`]).

pub mod data;
pub mod keep;
pub mod plot;
pub mod table;

use std::path::{Path, PathBuf};

use data::{band_by_generation, band_by_steps, Group, RunData, Study, Task};
use plot::{write_figure, Figure, Panel, Series};

/// Errors of a report.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// The folder is neither a run folder nor a sweep folder.
    #[error("{0} is not a run folder (no config.toml) nor a sweep folder (no index.json); run folders are made by `fgrl train`, sweep folders by `fgrl sweep`")]
    NotARun(String),
    /// Nothing to report yet.
    #[error("{0} has no generation with metrics yet")]
    Empty(String),
    /// A run's config does not load.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    /// A metrics file is unreadable.
    #[error(transparent)]
    Metrics(#[from] crate::metrics::MetricsReadError),
    /// The sweep index is unreadable.
    #[error(transparent)]
    Sweep(#[from] crate::sweep::SweepError),
    /// Two folders hold a run of one name with other settings.
    #[error("{first} and {second} are runs of one name with different {sections}: they are not the same cell, so one report cannot hold both")]
    Mismatch {
        /// The run read first.
        first: String,
        /// The other.
        second: String,
        /// The config sections that differ.
        sections: String,
    },
    /// Writing a report file failed.
    #[error("cannot write {path}: {message}")]
    Write {
        /// The file.
        path: String,
        /// Why.
        message: String,
    },
}

impl ReportError {
    /// Writing (or copying, renaming, making) `path` failed with `why`.
    pub(crate) fn write(path: &Path, why: impl std::fmt::Display) -> Self {
        ReportError::Write {
            path: path.display().to_string(),
            message: why.to_string(),
        }
    }
}

/// What `fgrl report` wrote.
#[derive(Clone, Debug)]
pub struct ReportOutput {
    /// The report folder.
    pub dir: PathBuf,
    /// Every file written.
    pub files: Vec<PathBuf>,
    /// The table as markdown (also in `table.md`).
    pub table_markdown: String,
}

fn write(path: &Path, text: &str) -> Result<PathBuf, ReportError> {
    std::fs::write(path, text).map_err(|e| ReportError::write(path, e))?;
    Ok(path.to_path_buf())
}

/// Points of a curve against environment steps.
const STEP_POINTS: usize = 200;

/// The environment cell a group belongs to, for the comparison figures:
/// `β = 4, N_β = 10` or the agent's name.
fn env_label(run: &RunData) -> String {
    match run.task() {
        Task::Clustering { beta, n_beta } => format!("β = {beta}, N_β = {n_beta}"),
        Task::Locomotion { agent } => agent,
    }
}

type Column = fn(&RunData) -> Vec<f64>;

/// A curve a figure shows.
struct Metric {
    stem: &'static str,
    y_label: &'static str,
    y_range: Option<(f64, f64)>,
    column: Column,
}

/// Generations the locomotion curves are smoothed over (as the paper's
/// figures are: a running mean), before the across-seed statistics.
pub(crate) const SMOOTHING: usize = 10;

fn success(r: &RunData) -> Vec<f64> {
    r.column("eval_success")
}
fn nmi(r: &RunData) -> Vec<f64> {
    r.column("eval_nmi_median")
}
fn top_return(r: &RunData) -> Vec<f64> {
    data::running_mean(&r.top_return(), SMOOTHING)
}
fn normalised_return(r: &RunData) -> Vec<f64> {
    let Task::Locomotion { agent } = r.task() else {
        return Vec::new();
    };
    match table::paper_max_return(&agent) {
        Some(m) => data::running_mean(&r.top_return(), SMOOTHING)
            .iter()
            .map(|v| v / m)
            .collect(),
        None => Vec::new(),
    }
}

fn intrinsic_l0(r: &RunData) -> Vec<f64> {
    r.intrinsic_per_step(0)
}
fn intrinsic_l1(r: &RunData) -> Vec<f64> {
    r.intrinsic_per_step(1)
}

fn metrics_for(study: &Study) -> Vec<Metric> {
    if study.is_clustering() {
        vec![
            Metric {
                stem: "success",
                y_label: "evaluation success",
                y_range: Some((0.0, 1.0)),
                column: success,
            },
            Metric {
                stem: "nmi",
                y_label: "median NMI",
                y_range: Some((0.0, 1.0)),
                column: nmi,
            },
        ]
    } else {
        vec![
            Metric {
                stem: "return",
                y_label: "evaluation return",
                y_range: None,
                column: top_return,
            },
            Metric {
                stem: "return_normalised",
                y_label: "return / paper's maximum",
                y_range: None,
                column: normalised_return,
            },
            // Goal following: 1 + cos per step, 1 when goals are ignored.
            Metric {
                stem: "intrinsic_l0",
                y_label: "workers' intrinsic reward per step",
                y_range: None,
                column: intrinsic_l0,
            },
            Metric {
                stem: "intrinsic_l1",
                y_label: "sub-managers' intrinsic reward per step",
                y_range: None,
                column: intrinsic_l1,
            },
        ]
    }
}

/// The figures: per metric, against generations and against steps, one
/// panel per group; and, when several groups share an environment cell,
/// a comparison with one panel per environment cell and a series per group.
fn figures(study: &Study) -> Vec<Figure> {
    let mut out = Vec::new();
    let seeds = |g: &Group| {
        let n = g.runs.len();
        format!("{} ({n} seed{})", g.name, if n == 1 { "" } else { "s" })
    };
    let mut envs: Vec<String> = Vec::new();
    for g in &study.groups {
        let e = env_label(&g.runs[0]);
        if !envs.contains(&e) {
            envs.push(e);
        }
    }
    let compare = envs.len() < study.groups.len();
    for m in metrics_for(study) {
        let col = m.column;
        for (by_steps, suffix, x_label) in [
            (false, "generation", "generation"),
            (true, "steps", "environment steps"),
        ] {
            let band = |g: &Group| {
                if by_steps {
                    band_by_steps(&g.runs, &col, STEP_POINTS)
                } else {
                    band_by_generation(&g.runs, &col)
                }
            };
            let panels: Vec<Panel> = study
                .groups
                .iter()
                .map(|g| Panel {
                    title: seeds(g),
                    series: vec![Series {
                        label: String::new(),
                        band: band(g),
                    }],
                })
                .filter(|p| !p.series[0].band.x.is_empty())
                .collect();
            if panels.is_empty() {
                continue;
            }
            let what = format!("{} against {x_label}", m.y_label);
            out.push(Figure {
                stem: format!("{}_vs_{suffix}", m.stem),
                title: format!("{}: {what}", study.title),
                x_label: x_label.into(),
                y_label: m.y_label.into(),
                y_range: m.y_range,
                panels,
            });
            if compare {
                let panels = envs
                    .iter()
                    .map(|e| Panel {
                        title: e.clone(),
                        series: study
                            .groups
                            .iter()
                            .filter(|g| &env_label(&g.runs[0]) == e)
                            .map(|g| Series {
                                label: g.name.clone(),
                                band: band(g),
                            })
                            .collect(),
                    })
                    .collect();
                out.push(Figure {
                    stem: format!("{}_vs_{suffix}_compared", m.stem),
                    title: format!("{}: {what} (cells compared)", study.title),
                    x_label: x_label.into(),
                    y_label: m.y_label.into(),
                    y_range: m.y_range,
                    panels,
                });
            }
        }
    }
    out
}

fn html_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

fn html_table(header: &[&str], cells: &[Vec<String>]) -> String {
    let mut s = String::from("<table>\n<thead><tr>");
    for h in header {
        s += &format!("<th>{}</th>", html_escape(h));
    }
    s += "</tr></thead>\n<tbody>\n";
    for row in cells {
        s += "<tr>";
        for c in row {
            s += &format!("<td>{}</td>", html_escape(c));
        }
        s += "</tr>\n";
    }
    s + "</tbody>\n</table>\n"
}

fn html(
    study: &Study,
    header: &[&str],
    cells: &[Vec<String>],
    figures: &[Figure],
    runs: &str,
) -> String {
    let mut s = format!(
        r#"<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>fgrl report: {title}</title>
<style>
body {{ font-family: sans-serif; margin: 24px; color: #222; max-width: 1700px; }}
h1 {{ font-size: 22px; }} h2 {{ font-size: 18px; margin-top: 32px; }}
table {{ border-collapse: collapse; font-size: 13px; }}
th, td {{ border: 1px solid #ccc; padding: 4px 8px; text-align: right; }}
th {{ background: #f2f2f2; }} td:first-child, th:first-child {{ text-align: left; }}
img {{ max-width: 100%; border: 1px solid #ddd; margin: 8px 0; }}
.note {{ color: #555; font-size: 13px; }}
</style>
</head>
<body>
<h1>fgrl report: {title}</h1>
<p class="note">Folder <code>{dir}</code>; {n} run(s) in {g} cell(s); made by fgrl {version}. Figures show the median over seeds with a min–max band.</p>
<h2>Table</h2>
"#,
        title = html_escape(&study.title),
        dir = html_escape(
            &study
                .sources
                .iter()
                .map(|d| d.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
        n = study.groups.iter().map(|g| g.runs.len()).sum::<usize>(),
        g = study.groups.len(),
        version = env!("CARGO_PKG_VERSION"),
    );
    s += &html_table(header, cells);
    if study.is_clustering() {
        s += "<p class=\"note\">solved: seeds whose mean success over 20 consecutive evaluations exceeded 95 %. median NMI curve (min, max): the minimum and maximum over generations of the across-seed median NMI curve. final NMI over seeds (min, max): the lowest and highest seed's last evaluation. The paper's tab:clustering gives \"the maximum and minimum values achieved by the models\"; its minima of 1.00 and 0.84 cannot be the minima of a curve that starts from random labels, so the second reading fits it better (docs/reproduction.md, \"How the paper's table reads\"). Runs that stopped once solved hold their last values in the curves.</p>\n";
    } else {
        s += "<p class=\"note\">Returns are the top level's evaluation return of the CMA means. Final return: the mean over the last 10 generations' evaluations; best evaluation: the highest single evaluation (optimistic: it picks the luckiest of many noisy evaluations). paper max: the maximum returns the paper normalises its curves by. Curves are running means over 10 generations, as the paper's.</p>\n";
    }
    s += "<h2>Figures</h2>\n";
    for f in figures {
        s += &format!(
            "<h3>{}</h3>\n<img src=\"{}.svg\" alt=\"{}\">\n",
            html_escape(&f.title),
            f.stem,
            html_escape(&f.title)
        );
    }
    s += "<h2>Runs</h2>\n";
    s += runs;
    s + "</body>\n</html>\n"
}

/// Writes the report of a run folder or a sweep folder into `DIR/report/`.
pub fn report(dir: &Path) -> Result<ReportOutput, ReportError> {
    report_to(dir, &dir.join("report"))
}

/// Writes the report of `dir` into `out` (a results folder, say).
pub fn report_to(dir: &Path, out: &Path) -> Result<ReportOutput, ReportError> {
    report_all_to(&[dir.to_path_buf()], out, false)
}

/// Writes one report of the runs of `dirs` (run or sweep folders, merged by
/// [`Study::load_all`]) into `out`; with `keep_runs`, also the data behind
/// it into `out/runs` ([`keep::keep_runs`]).
pub fn report_all_to(
    dirs: &[PathBuf],
    out: &Path,
    keep_runs: bool,
) -> Result<ReportOutput, ReportError> {
    let study = Study::load_all(dirs)?;
    let out = out.to_path_buf();
    std::fs::create_dir_all(&out).map_err(|e| ReportError::write(&out, e))?;
    let mut files = Vec::new();
    let (header, cells, csv) = if study.is_clustering() {
        let rows: Vec<_> = study
            .groups
            .iter()
            .filter_map(table::clustering_row)
            .collect();
        let (h, c) = table::clustering_cells(&rows);
        (h, c, table::clustering_csv(&rows))
    } else {
        let rows: Vec<_> = study
            .groups
            .iter()
            .filter_map(table::locomotion_row)
            .collect();
        let (h, c) = table::locomotion_cells(&rows);
        (h, c, table::locomotion_csv(&rows))
    };
    let md = table::markdown(&header, &cells);
    files.push(write(&out.join("table.md"), &md)?);
    files.push(write(&out.join("table.csv"), &csv)?);
    let figs = figures(&study);
    for f in &figs {
        let (svg, png) = write_figure(&out, f)?;
        files.push(svg);
        files.push(png);
    }
    // One line per run: where it stands.
    let run_header = [
        "run",
        "cell",
        "seed",
        "status",
        "generations",
        "env steps",
        "last top return",
        "machine h",
    ];
    let run_cells: Vec<Vec<String>> = study
        .groups
        .iter()
        .flat_map(|g| &g.runs)
        .map(|r| {
            vec![
                r.name.clone(),
                r.group.clone(),
                r.seed.to_string(),
                r.status.clone().unwrap_or_else(|| "?".into()),
                r.metrics.rows.len().to_string(),
                format!("{:.0}", r.env_steps_done()),
                format!("{:.3}", r.top_return().last().copied().unwrap_or(f64::NAN)),
                format!("{:.2}", r.machine_seconds() / 3600.0),
            ]
        })
        .collect();
    let page = html(
        &study,
        &header,
        &cells,
        &figs,
        &html_table(&run_header, &run_cells),
    );
    files.push(write(&out.join("index.html"), &page)?);
    if keep_runs {
        files.push(keep::keep_runs(&study, &out)?);
    }
    Ok(ReportOutput {
        dir: out,
        files,
        table_markdown: md,
    })
}
