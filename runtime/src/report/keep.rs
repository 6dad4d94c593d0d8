//! `fgrl report --keep-runs`: the data behind a report, kept beside it.
//!
//! A run folder holds checkpoints, trajectories and event files that are
//! large and machine-bound; the report needs only each run's `config.toml`,
//! `metrics.csv` and `run.json`. This copies those three files of every
//! reported run into `OUT/runs/RUN/` with a sweep index over them, so
//! `OUT/runs` is itself a folder `fgrl report` reads: a later session
//! reports it together with its own sweep folder (`fgrl report OUT/runs
//! runs/sweeps/NAME --out OUT`), and seeds run in different sessions end up
//! in one table.

use std::path::{Path, PathBuf};

use crate::sweep::{CellEntry, CellStatus, SweepIndex};
use crate::train::files;

use super::data::{RunData, Study};
use super::ReportError;

/// The folder under a report's folder that holds the kept runs.
pub const KEPT_RUNS: &str = "runs";

/// Copies the report data of every run of `study` into `out/runs` (replacing
/// what was there once the copy is whole) and returns that folder.
pub(crate) fn keep_runs(study: &Study, out: &Path) -> Result<PathBuf, ReportError> {
    let target = out.join(KEPT_RUNS);
    // Built beside the target and swapped in at the end: the study may have
    // been read from the target itself (a report merged with its own kept
    // runs), so nothing there is touched before every file is copied.
    let fresh = out.join(format!(".{KEPT_RUNS}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&fresh);
    let mut cells = Vec::new();
    for run in study.groups.iter().flat_map(|g| &g.runs) {
        let dir = fresh.join(&run.name);
        mkdir(&dir)?;
        for name in [files::CONFIG, files::METRICS, files::STATUS] {
            let from = run.dir.join(name);
            if name == files::STATUS && !from.exists() {
                continue;
            }
            std::fs::copy(&from, dir.join(name)).map_err(|e| {
                ReportError::write(&dir.join(name), format!("copying {}: {e}", from.display()))
            })?;
        }
        cells.push(entry_of(run));
    }
    let axes = cells
        .iter()
        .find(|c| !c.values.is_empty())
        .map(|c| c.values.iter().map(|(k, _)| k.clone()).collect())
        .unwrap_or_default();
    let index = SweepIndex {
        name: study.title.clone(),
        reference: None,
        axes,
        cells,
    };
    index.write(&fresh)?;
    if target.exists() {
        std::fs::remove_dir_all(&target).map_err(|e| ReportError::write(&target, e))?;
    }
    std::fs::rename(&fresh, &target).map_err(|e| ReportError::write(&target, e))?;
    Ok(target)
}

fn mkdir(dir: &Path) -> Result<(), ReportError> {
    std::fs::create_dir_all(dir).map_err(|e| ReportError::write(dir, e))
}

/// The run's sweep-index entry, pointing at its kept folder; a lone run
/// folder gets one made from its files.
fn entry_of(run: &RunData) -> CellEntry {
    let rows = run.metrics.rows.len() as u64;
    let steps = run.env_steps_done() as u64;
    let seconds = run.column("wall_seconds").iter().sum();
    let mut cell = run.cell.clone().unwrap_or_else(|| CellEntry {
        name: run.name.clone(),
        group: run.group.clone(),
        dir: String::new(),
        variant: None,
        values: Vec::new(),
        seed: run.seed,
        status: match run.status.as_deref() {
            Some("finished") => CellStatus::Finished,
            _ => CellStatus::Interrupted,
        },
        generations_done: rows,
        env_steps_done: steps,
        seconds,
        error: None,
    });
    cell.dir = run.name.clone();
    // A cell read while its sweep ran says "running"; kept, it is stopped.
    if cell.status == CellStatus::Running {
        cell.status = CellStatus::Interrupted;
    }
    cell.generations_done = rows;
    cell.env_steps_done = steps;
    cell.seconds = seconds;
    cell
}
