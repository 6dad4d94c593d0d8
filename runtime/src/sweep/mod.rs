//! `fgrl sweep`: a grid of ordinary runs under one folder, run concurrently
//! over the cores, resumable cell by cell.
//!
//! The sweep folder holds `sweep.toml` (the sweep file as last run),
//! `index.json` and `index.csv` (cell → run folder, status, generations and
//! steps done) and one run folder per cell, named after the cell. The run
//! folders are the truth: the index is rebuilt from them at every start, so
//! a sweep killed at any moment resumes where its checkpoints are.
//!
//! Re-running the same sweep file skips finished cells, resumes interrupted
//! ones from their checkpoints and starts the rest. A cell whose resolved
//! config differs from the one in its folder is refused, naming the keys
//! that differ; only the schedule keys ([`SCHEDULE_KEYS`]) may change (a
//! longer budget, another thread count), since they change no figure of the
//! generations already run.

pub mod spec;

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

pub use spec::{CellSpec, SpecError, SweepSpec};

use crate::config::RunConfig;
use crate::train::{files, Experiment, RunStatus};
use fgrl_trainer::checkpoint::write_atomic;

/// Config keys a re-run may change in an existing cell: they bound or
/// schedule the run but change no figure of the generations already run.
pub(crate) const SCHEDULE_KEYS: &[&str] = &[
    "run.generations",
    "run.max_env_steps",
    "run.max_train_env_steps",
    "run.stop_when_solved",
    "run.threads",
    "run.checkpoint_every",
    "run.tensorboard",
];

/// Files of a sweep folder.
pub mod sweep_files {
    /// The sweep file as last run.
    pub(crate) const SWEEP: &str = "sweep.toml";
    /// Machine-readable index.
    pub(crate) const INDEX_JSON: &str = "index.json";
    /// The same index as a table.
    pub(crate) const INDEX_CSV: &str = "index.csv";
}

/// Errors of a sweep.
#[derive(Debug, thiserror::Error)]
pub enum SweepError {
    /// The sweep file is wrong.
    #[error(transparent)]
    Spec(#[from] SpecError),
    /// The folder holds cells that this sweep file does not make.
    #[error("sweep folder {dir} was made by a different sweep file: {differences}; run the file that made it, or give another --out")]
    Changed {
        /// The sweep folder.
        dir: String,
        /// What differs, cell by cell and key by key.
        differences: String,
    },
    /// Folder IO failed.
    #[error("{path}: {message}")]
    Io {
        /// The file or folder.
        path: String,
        /// What failed.
        message: String,
    },
    /// Some cells failed (the others ran).
    #[error("{failed} of {total} cells failed: {names}; see their errors in {index}")]
    CellsFailed {
        /// Failed cells.
        failed: usize,
        /// All cells.
        total: usize,
        /// Their names.
        names: String,
        /// The index file.
        index: String,
    },
}

fn io_err(path: &Path, e: impl std::fmt::Display) -> SweepError {
    SweepError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// Where a cell stands.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CellStatus {
    /// Not started.
    Pending,
    /// Running now.
    Running,
    /// Stopped before its limit; resumes from its checkpoint.
    Interrupted,
    /// Reached its limit.
    Finished,
    /// Stopped by an error (in `error`); a re-run tries it again.
    Failed,
}

impl CellStatus {
    fn as_str(self) -> &'static str {
        match self {
            CellStatus::Pending => "pending",
            CellStatus::Running => "running",
            CellStatus::Interrupted => "interrupted",
            CellStatus::Finished => "finished",
            CellStatus::Failed => "failed",
        }
    }
}

/// One cell in the index.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CellEntry {
    /// Cell name (= its folder name).
    pub name: String,
    /// Its cells without the seed.
    pub group: String,
    /// Run folder, relative to the sweep folder.
    pub dir: String,
    /// Variant, if any.
    #[serde(default)]
    pub variant: Option<String>,
    /// Axis key → value (strings without quotes).
    pub values: Vec<(String, String)>,
    /// Seed.
    pub seed: u64,
    /// Status.
    pub status: CellStatus,
    /// Generations with a metrics row.
    pub generations_done: u64,
    /// Environment steps so far.
    pub env_steps_done: u64,
    /// Wall seconds of its generations so far.
    pub seconds: f64,
    /// The error of a failed cell.
    #[serde(default)]
    pub error: Option<String>,
}

/// `index.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SweepIndex {
    /// Sweep name.
    pub name: String,
    /// The paper's table the sweep reproduces, if any.
    #[serde(default)]
    pub reference: Option<String>,
    /// Axis keys, in order.
    pub axes: Vec<String>,
    /// Every cell, in sweep order.
    pub cells: Vec<CellEntry>,
}

impl SweepIndex {
    /// Reads `index.json` of a sweep folder.
    pub fn load(dir: &Path) -> Result<Self, SweepError> {
        let path = dir.join(sweep_files::INDEX_JSON);
        let bytes = std::fs::read(&path).map_err(|e| io_err(&path, e))?;
        serde_json::from_slice(&bytes).map_err(|e| io_err(&path, format!("malformed ({e})")))
    }

    /// Writes `index.json` and `index.csv` into `dir` (atomically each).
    pub(crate) fn write(&self, dir: &Path) -> Result<(), SweepError> {
        let path = dir.join(sweep_files::INDEX_JSON);
        let json = serde_json::to_vec_pretty(self).expect("the index serialises");
        write_atomic(&path, &json).map_err(|e| io_err(&path, e))?;
        let mut csv = String::from("name,group,variant");
        for a in &self.axes {
            csv += &format!(",{a}");
        }
        csv += ",seed,status,generations_done,env_steps_done,seconds,dir\n";
        for c in &self.cells {
            csv += &format!(
                "{},{},{}",
                c.name,
                c.group,
                c.variant.as_deref().unwrap_or("")
            );
            for (_, v) in &c.values {
                csv += &format!(",{}", csv_field(v));
            }
            csv += &format!(
                ",{},{},{},{},{:.1},{}\n",
                c.seed,
                c.status.as_str(),
                c.generations_done,
                c.env_steps_done,
                c.seconds,
                c.dir
            );
        }
        let path = dir.join(sweep_files::INDEX_CSV);
        write_atomic(&path, csv.as_bytes()).map_err(|e| io_err(&path, e))
    }
}

fn csv_field(v: &str) -> String {
    if v.contains([',', '"', '\n']) {
        format!("\"{}\"", v.replace('"', "\"\""))
    } else {
        v.to_string()
    }
}

/// A cell folder's `config.toml` as this build reads it: keys added to the
/// config since the cell ran appear with their defaults, so a new key that
/// keeps the old behaviour is no difference. A file this build no longer
/// accepts (a removed key, a new rule) is compared as written, so the
/// difference is named rather than hidden.
pub(crate) fn stored_config_as_read(text: &str) -> Result<toml::Table, String> {
    let written: toml::Table = text.parse().map_err(|e| format!("malformed ({e})"))?;
    Ok(RunConfig::from_toml_str(text, "", &[], None)
        .ok()
        .and_then(|c| c.to_toml().parse().ok())
        .unwrap_or(written))
}

/// Differences between two resolved configs as `key: was A, now B`,
/// leaving out [`SCHEDULE_KEYS`].
pub(crate) fn config_differences(was: &toml::Table, now: &toml::Table) -> Vec<String> {
    let mut out = Vec::new();
    diff_tables("", was, now, &mut out);
    out
}

fn diff_tables(prefix: &str, was: &toml::Table, now: &toml::Table, out: &mut Vec<String>) {
    let mut keys: Vec<&String> = was.keys().collect();
    keys.extend(now.keys().filter(|k| !was.contains_key(*k)));
    for k in keys {
        let key = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        if SCHEDULE_KEYS.contains(&key.as_str()) {
            continue;
        }
        match (was.get(k), now.get(k)) {
            (Some(toml::Value::Table(a)), Some(toml::Value::Table(b))) => {
                diff_tables(&key, a, b, out)
            }
            (a, b) if a == b => {}
            (a, b) => {
                let show =
                    |v: Option<&toml::Value>| v.map_or("unset".to_string(), |v| v.to_string());
                out.push(format!("{key}: was {}, now {}", show(a), show(b)));
            }
        }
    }
}

/// A sweep bound to its folder, every cell checked against it.
pub struct SweepPlan {
    /// The sweep file.
    pub spec: SweepSpec,
    /// The sweep folder.
    pub dir: PathBuf,
    /// The cells with their resolved configs, in order.
    pub cells: Vec<(CellSpec, RunConfig)>,
    /// The index, rebuilt from the run folders.
    pub index: SweepIndex,
}

/// What a cell's folder holds at the start of a sweep.
fn folder_state(dir: &Path) -> (CellStatus, u64, u64) {
    let status: Option<RunStatus> = std::fs::read(dir.join(files::STATUS))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok());
    if !dir.join(files::CHECKPOINT).exists() {
        return (CellStatus::Pending, 0, 0);
    }
    match status {
        Some(s) if s.status == "finished" => {
            (CellStatus::Finished, s.generations_done, s.env_steps_done)
        }
        Some(s) => (
            CellStatus::Interrupted,
            s.generations_done,
            s.env_steps_done,
        ),
        None => (CellStatus::Interrupted, 0, 0),
    }
}

impl SweepPlan {
    /// Expands the sweep, checks every existing cell folder under `dir`
    /// against it and writes the sweep file and the index there.
    pub fn prepare(spec: SweepSpec, dir: &Path) -> Result<Self, SweepError> {
        let cells = spec.cells()?;
        let mut resolved = Vec::with_capacity(cells.len());
        let mut differences = Vec::new();
        let mut entries = Vec::with_capacity(cells.len());
        for cell in cells {
            let cfg = spec.resolve(&cell)?;
            let cell_dir = dir.join(&cell.name);
            let (mut status, generations_done, env_steps_done) = folder_state(&cell_dir);
            if let Ok(text) = std::fs::read_to_string(cell_dir.join(files::CONFIG)) {
                let was = stored_config_as_read(&text)
                    .map_err(|e| io_err(&cell_dir.join(files::CONFIG), e))?;
                let now: toml::Table = cfg.to_toml().parse().expect("a config's own TOML parses");
                let d = config_differences(&was, &now);
                if !d.is_empty() {
                    differences.push(format!("cell {}: {}", cell.name, d.join(", ")));
                } else if was != now && status == CellStatus::Finished {
                    // A new limit: the cell may have more to run.
                    status = CellStatus::Interrupted;
                }
            }
            entries.push(CellEntry {
                name: cell.name.clone(),
                group: cell.group.clone(),
                dir: cell.name.clone(),
                variant: cell.variant.clone(),
                values: cell.values.clone(),
                seed: cell.seed,
                status,
                generations_done,
                env_steps_done,
                seconds: run_seconds(&cell_dir).unwrap_or(0.0),
                error: None,
            });
            resolved.push((cell, cfg));
        }
        // Cells of an earlier sweep file that this one does not make.
        if let Ok(old) = SweepIndex::load(dir) {
            for c in &old.cells {
                if !entries.iter().any(|e| e.name == c.name) && dir.join(&c.dir).exists() {
                    differences.push(format!(
                        "cell {} is in the folder but not in the sweep file",
                        c.name
                    ));
                }
            }
        }
        if !differences.is_empty() {
            return Err(SweepError::Changed {
                dir: dir.display().to_string(),
                differences: differences.join("; "),
            });
        }
        std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
        let text = std::fs::read(&spec.path).map_err(|e| io_err(&spec.path, e))?;
        let copy = dir.join(sweep_files::SWEEP);
        write_atomic(&copy, &text).map_err(|e| io_err(&copy, e))?;
        let index = SweepIndex {
            name: spec.name.clone(),
            reference: spec.reference.clone(),
            axes: spec.axes.iter().map(|a| a.key.clone()).collect(),
            cells: entries,
        };
        index.write(dir)?;
        Ok(SweepPlan {
            spec,
            dir: dir.to_path_buf(),
            cells: resolved,
            index,
        })
    }

    /// Cells at once: the sweep's `parallel`, or the cores over `threads`.
    pub fn default_parallel(&self) -> usize {
        self.spec.parallel.unwrap_or_else(|| {
            let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
            (cores / self.spec.threads).max(1)
        })
    }
}

/// A snapshot of a sweep's progress, for a display.
#[derive(Clone, Debug, Default)]
pub struct SweepProgress {
    /// Cells finished (including those finished before this start).
    pub done: usize,
    /// Cells running now.
    pub running: usize,
    /// Cells not started or interrupted, not running.
    pub left: usize,
    /// Cells failed.
    pub failed: usize,
    /// Fraction of the estimated work done, 0 to 1.
    pub fraction: f64,
    /// Estimated seconds left (None until a generation time is measured).
    pub eta_seconds: Option<f64>,
    /// The cell that just changed and what happened, for a line log.
    pub event: Option<String>,
}

/// Per-cell bookkeeping of a sweep in progress.
struct Tracker {
    index: SweepIndex,
    dir: PathBuf,
    /// Estimated generations of each cell (from its limits and its pace).
    limits: Vec<CellLimits>,
    parallel: usize,
    /// Cells this run may start (`--only`); the progress counts only these.
    selected: Vec<bool>,
    last_write: Instant,
}

#[derive(Clone, Copy)]
struct CellLimits {
    generations: Option<u64>,
    max_env_steps: Option<u64>,
    max_train_env_steps: Option<u64>,
}

impl Tracker {
    fn seconds_per_generation(&self, i: usize) -> Option<f64> {
        let c = &self.index.cells[i];
        (c.generations_done > 0 && c.seconds > 0.0).then(|| c.seconds / c.generations_done as f64)
    }

    /// Estimated (generations, seconds) still to run for cell `i`.
    fn remaining(&self, i: usize, fallback_spg: f64, fallback_steps: f64) -> (f64, f64) {
        let c = &self.index.cells[i];
        if matches!(c.status, CellStatus::Finished) {
            return (0.0, 0.0);
        }
        let done = c.generations_done as f64;
        let steps_per_gen = if c.generations_done > 0 {
            c.env_steps_done as f64 / done
        } else {
            fallback_steps
        };
        let l = self.limits[i];
        let by_gens = l.generations.map(|g| (g as f64 - done).max(0.0));
        let to_go = |m: u64| {
            ((m as f64 - c.env_steps_done as f64) / steps_per_gen.max(1.0))
                .ceil()
                .max(0.0)
        };
        // The index counts all steps, so a training-step budget is
        // estimated as if evaluation steps were training ones: an ETA a
        // little short (evaluation is about a tenth of a MuJoCo run's steps).
        let gens = [
            by_gens,
            l.max_env_steps.map(to_go),
            l.max_train_env_steps.map(to_go),
        ]
        .into_iter()
        .flatten()
        .reduce(f64::min)
        .unwrap_or(0.0);
        let spg = self.seconds_per_generation(i).unwrap_or(fallback_spg);
        (gens, gens * spg)
    }

    fn snapshot(&self, event: Option<String>) -> SweepProgress {
        let cells = &self.index.cells;
        let count = |s: CellStatus| {
            cells
                .iter()
                .zip(&self.selected)
                .filter(|(c, &sel)| sel && c.status == s)
                .count()
        };
        // Cells not yet timed borrow the mean pace of their group, else of all.
        let measured: Vec<(usize, f64)> = (0..cells.len())
            .filter_map(|i| self.seconds_per_generation(i).map(|s| (i, s)))
            .collect();
        let mean_of = |pred: &dyn Fn(usize) -> bool| {
            let v: Vec<f64> = measured
                .iter()
                .filter(|(i, _)| pred(*i))
                .map(|p| p.1)
                .collect();
            (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
        };
        let all_spg = mean_of(&|_| true);
        let steps: Vec<f64> = cells
            .iter()
            .filter(|c| c.generations_done > 0)
            .map(|c| c.env_steps_done as f64 / c.generations_done as f64)
            .collect();
        let mean_steps = if steps.is_empty() {
            1.0
        } else {
            steps.iter().sum::<f64>() / steps.len() as f64
        };
        let (mut left_s, mut left_g, mut done_g) = (0.0, 0.0, 0.0);
        for (i, c) in cells.iter().enumerate() {
            if !self.selected[i] {
                continue;
            }
            let spg = mean_of(&|j| cells[j].group == c.group)
                .or(all_spg)
                .unwrap_or(0.0);
            let (g, s) = self.remaining(i, spg, mean_steps);
            left_g += g;
            left_s += s;
            done_g += c.generations_done as f64;
        }
        let running = count(CellStatus::Running);
        SweepProgress {
            done: count(CellStatus::Finished),
            running,
            left: count(CellStatus::Pending) + count(CellStatus::Interrupted),
            failed: count(CellStatus::Failed),
            fraction: if done_g + left_g > 0.0 {
                done_g / (done_g + left_g)
            } else {
                1.0
            },
            eta_seconds: all_spg.map(|_| left_s / self.parallel.max(1) as f64),
            event,
        }
    }

    fn save(&mut self, force: bool) {
        if force || self.last_write.elapsed() > Duration::from_secs(2) {
            // The run folders are the truth; a failed index write only
            // delays what the index shows.
            if let Err(e) = self.index.write(&self.dir) {
                tracing::warn!(error = %e, "fgrl sweep: the sweep index was not written: {e}");
            }
            self.last_write = Instant::now();
        }
    }
}

/// How a sweep run ended.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SweepOutcome {
    /// Every selected cell finished.
    pub complete: bool,
    /// Cells finished in this run (not before).
    pub finished_now: usize,
}

/// Whether a cell name matches one of `patterns` (`*` matches any run of
/// characters; a pattern without `*` must equal the name). No patterns
/// select every cell.
pub fn cell_selected(name: &str, patterns: &[String]) -> bool {
    patterns.is_empty() || patterns.iter().any(|p| wildcard_match(p, name))
}

fn wildcard_match(pattern: &str, text: &str) -> bool {
    let parts: Vec<&str> = pattern.split('*').collect();
    if parts.len() == 1 {
        return pattern == text;
    }
    let (first, last) = (parts[0], parts[parts.len() - 1]);
    if !text.starts_with(first) || !text.ends_with(last) || text.len() < first.len() + last.len() {
        return false;
    }
    let mut rest = &text[first.len()..text.len() - last.len()];
    for part in &parts[1..parts.len() - 1] {
        match rest.find(part) {
            Some(at) => rest = &rest[at + part.len()..],
            None => return false,
        }
    }
    true
}

/// Runs the plan's unfinished cells whose names `only` selects (see
/// [`cell_selected`]), `parallel` at once, until all are done or `stop` is
/// raised (the running cells then finish their generation and checkpoint).
/// Cells left out keep their state. `observe` sees every change.
pub fn run(
    plan: &SweepPlan,
    parallel: usize,
    only: &[String],
    stop: &AtomicBool,
    observe: &(dyn Fn(&SweepProgress) + Sync),
) -> Result<SweepOutcome, SweepError> {
    let limits = plan
        .cells
        .iter()
        .map(|(_, c)| CellLimits {
            generations: c.run.generations,
            max_env_steps: c.run.max_env_steps,
            max_train_env_steps: c.run.max_train_env_steps,
        })
        .collect();
    let tracker = Mutex::new(Tracker {
        index: plan.index.clone(),
        dir: plan.dir.clone(),
        limits,
        parallel,
        selected: plan
            .index
            .cells
            .iter()
            .map(|c| cell_selected(&c.name, only))
            .collect(),
        last_write: Instant::now(),
    });
    let mut order: Vec<usize> = (0..plan.index.cells.len())
        .filter(|&i| plan.index.cells[i].status != CellStatus::Finished)
        .filter(|&i| cell_selected(&plan.index.cells[i].name, only))
        .collect();
    if plan.spec.order == spec::RunOrder::SeedMajor {
        let rank = |i: usize| {
            let seed = plan.index.cells[i].seed;
            plan.spec.seeds.iter().position(|&s| s == seed).unwrap_or(0)
        };
        order.sort_by_key(|&i| (rank(i), i));
    }
    let queue: Mutex<VecDeque<usize>> = Mutex::new(order.into_iter().collect());
    observe(&tracker.lock().expect("tracker lock").snapshot(None));
    let finished_now = std::sync::atomic::AtomicUsize::new(0);
    let work = Workers {
        plan,
        queue: &queue,
        tracker: &tracker,
        stop,
        observe,
        finished_now: &finished_now,
    };
    std::thread::scope(|scope| {
        for _ in 0..parallel.max(1) {
            scope.spawn(|| work.take_cells());
        }
    });
    let t = tracker.into_inner().expect("tracker lock");
    let failed: Vec<&str> = t
        .index
        .cells
        .iter()
        .filter(|c| c.status == CellStatus::Failed)
        .map(|c| c.name.as_str())
        .collect();
    if !failed.is_empty() {
        return Err(SweepError::CellsFailed {
            failed: failed.len(),
            total: t.index.cells.len(),
            names: failed.join(", "),
            index: plan.dir.join(sweep_files::INDEX_JSON).display().to_string(),
        });
    }
    Ok(SweepOutcome {
        complete: t
            .index
            .cells
            .iter()
            .filter(|c| cell_selected(&c.name, only))
            .all(|c| c.status == CellStatus::Finished),
        finished_now: finished_now.into_inner(),
    })
}

/// The cell runners of [`run`]: each takes cells from the queue until it is
/// empty or the sweep is stopped.
struct Workers<'a> {
    plan: &'a SweepPlan,
    queue: &'a Mutex<VecDeque<usize>>,
    tracker: &'a Mutex<Tracker>,
    stop: &'a AtomicBool,
    observe: &'a (dyn Fn(&SweepProgress) + Sync),
    finished_now: &'a std::sync::atomic::AtomicUsize,
}

impl Workers<'_> {
    fn take_cells(&self) {
        loop {
            if self.stop.load(Ordering::SeqCst) {
                return;
            }
            let Some(i) = self.queue.lock().expect("queue lock").pop_front() else {
                return;
            };
            self.run_one(i);
        }
    }

    /// Runs cell `i` and books its outcome in the index.
    fn run_one(&self, i: usize) {
        let (cell, cfg) = &self.plan.cells[i];
        let name = cell.name.clone();
        {
            let mut t = self.tracker.lock().expect("tracker lock");
            t.index.cells[i].status = CellStatus::Running;
            t.index.cells[i].error = None;
            t.save(true);
            (self.observe)(&t.snapshot(Some(format!("{name}: started"))));
        }
        let result = run_cell(
            &self.plan.dir.join(&name),
            cfg,
            self.stop,
            &|gens, steps, secs| {
                let mut t = self.tracker.lock().expect("tracker lock");
                let c = &mut t.index.cells[i];
                c.generations_done = gens;
                c.env_steps_done = steps;
                c.seconds = secs;
                t.save(false);
                (self.observe)(&t.snapshot(None));
            },
        );
        let mut t = self.tracker.lock().expect("tracker lock");
        let event = match result {
            Ok(true) => {
                t.index.cells[i].status = CellStatus::Finished;
                self.finished_now.fetch_add(1, Ordering::SeqCst);
                format!("{name}: finished")
            }
            Ok(false) => {
                t.index.cells[i].status = CellStatus::Interrupted;
                format!("{name}: interrupted")
            }
            Err(e) => {
                t.index.cells[i].status = CellStatus::Failed;
                t.index.cells[i].error = Some(e.clone());
                tracing::error!(cell = %name, error = %e, "sweep cell {name} failed: {e}");
                format!("{name}: failed: {e}")
            }
        };
        t.save(true);
        (self.observe)(&t.snapshot(Some(event)));
    }
}

/// Wall seconds of a run folder's generations so far (from its metrics).
fn run_seconds(dir: &Path) -> Option<f64> {
    let table = crate::metrics::MetricsTable::read(&dir.join(files::METRICS)).ok()?;
    Some(table.column("wall_seconds")?.iter().sum())
}

/// Runs one cell to its limit or until `stop`: creates its run folder, or
/// resumes it from its checkpoint. True when it reached its limit.
fn run_cell(
    dir: &Path,
    cfg: &RunConfig,
    stop: &AtomicBool,
    progress: &dyn Fn(u64, u64, f64),
) -> Result<bool, String> {
    let mut exp = if dir.join(files::CHECKPOINT).exists() {
        // The schedule keys may have changed: the folder keeps the new ones.
        write_atomic(&dir.join(files::CONFIG), cfg.to_toml().as_bytes())
            .map_err(|e| e.to_string())?;
        Experiment::resume(dir, None).map_err(|e| format!("{e:#}"))?
    } else {
        if dir.exists() {
            // A start that never wrote its first checkpoint: nothing to keep.
            std::fs::remove_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        }
        Experiment::create(cfg.clone(), dir).map_err(|e| format!("{e:#}"))?
    };
    let mut seconds = exp.progress().wall_seconds;
    exp.run(stop, |r| {
        seconds += r.wall_seconds;
        progress(r.generation + 1, r.total_env_steps, seconds);
    })
    .map_err(|e| format!("{e:#}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_patterns_select_cells_by_name() {
        let p = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        assert!(cell_selected("walker-s1", &[]));
        assert!(cell_selected("walker-s1", &p(&["walker-s1"])));
        assert!(!cell_selected("walker-s10", &p(&["walker-s1"])));
        assert!(cell_selected("walker-s2", &p(&["walker-*"])));
        assert!(cell_selected("fgnn-beta4-s2", &p(&["hopper-*", "*-s2"])));
        assert!(!cell_selected("fgnn-beta4-s3", &p(&["*-s2"])));
        assert!(cell_selected("fgnn-beta4-s3", &p(&["fgnn-*-s3"])));
        assert!(!cell_selected("fds-beta4-s3", &p(&["fgnn-*-s3"])));
        assert!(!cell_selected("ab", &p(&["ab*b"])));
        assert!(cell_selected("abb", &p(&["ab*b"])));
        assert!(cell_selected("anything", &p(&["*"])));
    }

    #[test]
    fn config_differences_name_every_changed_key_but_the_schedule() {
        let was: toml::Table = r#"
            [run]
            seed = 1
            generations = 10
            threads = 1
            [optimizer]
            sigma0 = 0.05
            mode = "per-level"
        "#
        .parse()
        .unwrap();
        let now: toml::Table = r#"
            [run]
            seed = 1
            generations = 20
            threads = 2
            [optimizer]
            sigma0 = 0.1
            population = 64
        "#
        .parse()
        .unwrap();
        assert_eq!(
            config_differences(&was, &now),
            [
                "optimizer.sigma0: was 0.05, now 0.1",
                "optimizer.mode: was \"per-level\", now unset",
                "optimizer.population: was unset, now 64",
            ]
        );
        assert!(config_differences(&was, &was).is_empty());
    }

    #[test]
    fn a_key_added_since_a_cell_ran_is_read_with_its_default() {
        let base = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../configs/clustering/fgnn.toml");
        let cfg = RunConfig::load(&base, &[]).unwrap();
        let now: toml::Table = cfg.to_toml().parse().unwrap();
        // The folder of a cell run before `reward.extrinsic_below_top` existed.
        let mut old = now.clone();
        let reward = old["reward"].as_table_mut().unwrap();
        assert_eq!(reward.remove("extrinsic_below_top"), Some(true.into()));
        let old_text = toml::to_string(&old).unwrap();
        let was = stored_config_as_read(&old_text).unwrap();
        assert!(config_differences(&was, &now).is_empty());
        // A real change is still named, with the default filled in.
        old["reward"]
            .as_table_mut()
            .unwrap()
            .insert("scale".into(), 0.5.into());
        let was = stored_config_as_read(&toml::to_string(&old).unwrap()).unwrap();
        let d = config_differences(&was, &now);
        assert_eq!(d.len(), 1, "{d:?}");
        assert!(d[0].starts_with("reward.scale: was 0.5"), "{d:?}");
        // A file this build refuses is compared as written.
        old["reward"]
            .as_table_mut()
            .unwrap()
            .insert("no_such_key".into(), 1.into());
        let was = stored_config_as_read(&toml::to_string(&old).unwrap()).unwrap();
        assert!(config_differences(&was, &now)
            .iter()
            .any(|d| d == "reward.no_such_key: was 1, now unset"));
        assert!(stored_config_as_read("[run").is_err());
    }
}
