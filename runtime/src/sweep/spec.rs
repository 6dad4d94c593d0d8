//! The sweep file and its expansion into cells: pure functions of the file's
//! text (no run folder, no clock), unit-tested alone.
//!
//! ```toml
//! [sweep]
//! name = "clustering-n10"
//! base = "../../configs/clustering/fgnn.toml"   # relative to the sweep file
//! seeds = [1, 2, 3, 4]
//! threads = 1                # run.threads of every cell
//! parallel = 2               # cells at once (default: cores / threads)
//! set = { run.generations = 1000, optimizer.sigma0 = 0.05 }   # every cell
//! reference = "clustering"   # the paper's table this sweep reproduces (a label: the
//!                            # report puts the paper's values by each cell's task)
//! order = "seed-major"       # run every cell's first seed first (default "grid")
//! seed_keys = ["env.seed"]   # keys that take each cell's seed too (here: every
//!                            # seed trains on a graph of its own)
//!
//! [axes]                     # the grid: every combination of these values
//! env.beta = [2, 4, 6]
//!
//! [[variants]]               # named groups of overrides, one more axis
//! name = "fgnn"
//! set = { model.kind = "fgnn" }
//! # base = "../../configs/walker.toml"   # a variant may have its own base
//! [[variants]]
//! name = "fgnn-onestep"
//! set = { model.kind = "fgnn", model.goal_periods = [1, 1] }
//! ```
//!
//! Cells are the variants × the axes (in file order, the last axis varying
//! fastest) × the seeds. A cell's overrides are applied in the order
//! `sweep.set`, the variant's `set`, the axes, then `run.seed` (and the
//! `seed_keys`) and `run.threads`, exactly as `--set` would apply them to
//! the base config.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::config::RunConfig;

/// Errors of a sweep file.
#[derive(Debug, thiserror::Error)]
pub enum SpecError {
    /// The file does not exist.
    #[error("sweep file {path} does not exist")]
    Missing {
        /// The file.
        path: String,
    },
    /// The file could not be read.
    #[error("cannot read sweep file {path}: {cause}")]
    Io {
        /// The file.
        path: String,
        /// Why (in the message, not a separate cause: said once).
        cause: std::io::Error,
    },
    /// The file is not a valid sweep.
    #[error("sweep file {path}: {message}")]
    Invalid {
        /// The file.
        path: String,
        /// What is wrong, naming the field.
        message: String,
    },
    /// A cell's config does not load.
    #[error("sweep file {path}: cell {cell}: {cause}")]
    Cell {
        /// The sweep file.
        path: String,
        /// The cell.
        cell: String,
        /// The config error (names the base file and the key).
        cause: crate::config::ConfigError,
    },
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SweepFile {
    sweep: SweepTable,
    #[serde(default)]
    axes: toml::Table,
    #[serde(default)]
    variants: Vec<VariantFile>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SweepTable {
    name: String,
    base: PathBuf,
    #[serde(default = "default_seeds")]
    seeds: Vec<u64>,
    #[serde(default = "one")]
    threads: usize,
    parallel: Option<usize>,
    #[serde(default)]
    set: toml::Table,
    out: Option<PathBuf>,
    reference: Option<String>,
    #[serde(default)]
    order: RunOrder,
    #[serde(default)]
    seed_keys: Vec<String>,
}

/// In which order a sweep runs its cells (it changes no cell).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RunOrder {
    /// The grid's order: all seeds of a cell, then the next cell.
    #[default]
    Grid,
    /// Every cell's first seed, then every cell's second seed, ...: a
    /// first look at every cell as early as possible.
    SeedMajor,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct VariantFile {
    name: String,
    base: Option<PathBuf>,
    #[serde(default)]
    set: toml::Table,
}

/// Keys every cell gets from `sweep.seeds` and `sweep.threads`, which no
/// axis or seed key may set.
fn set_by_the_sweep(key: &str) -> bool {
    matches!(key, "run.seed" | "run.threads")
}

fn default_seeds() -> Vec<u64> {
    vec![1]
}
fn one() -> usize {
    1
}

/// One axis of the grid: a config key and its values.
#[derive(Clone, Debug, PartialEq)]
pub struct Axis {
    /// Dotted config key (`env.beta`).
    pub key: String,
    /// Its values, in file order.
    pub values: Vec<toml::Value>,
}

/// A named group of overrides.
#[derive(Clone, Debug, PartialEq)]
pub struct Variant {
    /// Name (the first part of its cells' names).
    pub name: String,
    /// Its own base config (another agent, say), resolved like `sweep.base`.
    pub base: Option<PathBuf>,
    /// Dotted key → value.
    pub set: Vec<(String, toml::Value)>,
}

/// A parsed sweep file.
#[derive(Clone, Debug, PartialEq)]
pub struct SweepSpec {
    /// Sweep name (default folder `runs/sweeps/NAME`).
    pub name: String,
    /// The sweep file (as given).
    pub path: PathBuf,
    /// Base config, resolved against the sweep file's folder.
    pub base: PathBuf,
    /// Seeds of every cell.
    pub seeds: Vec<u64>,
    /// `run.threads` of every cell.
    pub threads: usize,
    /// Cells at once (None: cores / threads).
    pub parallel: Option<usize>,
    /// Overrides of every cell.
    pub set: Vec<(String, toml::Value)>,
    /// Sweep folder from the file (relative to the working directory).
    pub out: Option<PathBuf>,
    /// The paper's table this sweep reproduces (`clustering`, `mujoco`).
    pub reference: Option<String>,
    /// The order cells run in.
    pub order: RunOrder,
    /// Config keys set to each cell's seed besides `run.seed` (`env.seed`:
    /// the task instance drawn per seed, not one for all seeds).
    pub seed_keys: Vec<String>,
    /// The grid's axes.
    pub axes: Vec<Axis>,
    /// The variants (empty: one unnamed variant).
    pub variants: Vec<Variant>,
}

/// One run of a sweep.
#[derive(Clone, Debug, PartialEq)]
pub struct CellSpec {
    /// Folder name, unique in the sweep (`fgnn-beta4-s1`).
    pub name: String,
    /// Name of the cell without its seed: the cells of one group differ
    /// only by seed (the report's unit).
    pub group: String,
    /// Variant name, if the sweep has variants.
    pub variant: Option<String>,
    /// The value of each axis, for people (`env.beta` → `4`, `model.kind` → `fgnn`).
    pub values: Vec<(String, String)>,
    /// Master seed.
    pub seed: u64,
    /// The base config: the variant's, else the sweep's.
    pub base: PathBuf,
    /// `key=value` overrides of the base config, in application order.
    pub overrides: Vec<String>,
}

/// Keys of a nested TOML table as dotted paths, leaves in file order.
fn flatten(table: &toml::Table, prefix: &str, out: &mut Vec<(String, toml::Value)>) {
    for (k, v) in table {
        let key = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match v {
            toml::Value::Table(t) => flatten(t, &key, out),
            other => out.push((key, other.clone())),
        }
    }
}

fn flat(table: &toml::Table) -> Vec<(String, toml::Value)> {
    let mut out = Vec::new();
    flatten(table, "", &mut out);
    out
}

/// A value as `--set` takes it (TOML text: strings quoted, arrays inline).
pub(crate) fn toml_text(v: &toml::Value) -> String {
    v.to_string()
}

/// A value for people: strings without their quotes, the rest as TOML.
pub(crate) fn display_value(v: &toml::Value) -> String {
    match v {
        toml::Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// A value as a short piece of a folder name: `4`, `0.05`, `fgnn`, `1x1`.
fn name_piece(v: &toml::Value) -> String {
    match v {
        toml::Value::String(s) => s.clone(),
        toml::Value::Array(a) => a.iter().map(name_piece).collect::<Vec<_>>().join("x"),
        other => other.to_string(),
    }
}

fn sanitize(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-' | '+') {
                c
            } else {
                '_'
            }
        })
        .collect()
}

impl SweepSpec {
    /// Reads and checks a sweep file.
    pub fn load(path: &Path) -> Result<Self, SpecError> {
        let text = std::fs::read_to_string(path).map_err(|cause| {
            let path = path.display().to_string();
            if cause.kind() == std::io::ErrorKind::NotFound {
                SpecError::Missing { path }
            } else {
                SpecError::Io { path, cause }
            }
        })?;
        Self::from_toml_str(&text, path)
    }

    /// Parses sweep text; `path` names it in errors and anchors `base`.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Self, SpecError> {
        let invalid = |message: String| SpecError::Invalid {
            path: path.display().to_string(),
            message,
        };
        let file: SweepFile = toml::from_str(text).map_err(|e| invalid(e.to_string()))?;
        let s = file.sweep;
        if s.name.trim().is_empty() || sanitize(&s.name) != s.name {
            return Err(invalid(format!(
                "sweep.name {:?} must be a non-empty folder name (letters, digits, . _ - +)",
                s.name
            )));
        }
        if s.seeds.is_empty() {
            return Err(invalid("sweep.seeds must list at least one seed".into()));
        }
        let mut seen = std::collections::HashSet::new();
        if let Some(d) = s.seeds.iter().find(|x| !seen.insert(**x)) {
            return Err(invalid(format!("sweep.seeds lists seed {d} twice")));
        }
        if s.threads == 0 {
            return Err(invalid("sweep.threads must be at least 1".into()));
        }
        if s.parallel == Some(0) {
            return Err(invalid("sweep.parallel must be at least 1".into()));
        }
        let base_dir = path.parent().unwrap_or(Path::new("."));
        // One spelling of a base (and so of the files it names) whatever
        // the working directory: cells compare their resolved configs.
        let resolve = |b: &Path| {
            let b = if b.is_relative() {
                base_dir.join(b)
            } else {
                b.to_path_buf()
            };
            std::fs::canonicalize(&b).unwrap_or(b)
        };
        let base = resolve(&s.base);
        let mut axes = Vec::new();
        for (key, v) in flat(&file.axes) {
            let toml::Value::Array(values) = v else {
                return Err(invalid(format!(
                    "axes.{key} must be a list of values (write [{}] for one value)",
                    toml_text(&v)
                )));
            };
            if values.is_empty() {
                return Err(invalid(format!("axes.{key} has no values")));
            }
            if set_by_the_sweep(&key) {
                return Err(invalid(format!(
                    "axes.{key}: set it with sweep.{} instead",
                    if key == "run.seed" {
                        "seeds"
                    } else {
                        "threads"
                    }
                )));
            }
            axes.push(Axis { key, values });
        }
        for key in &s.seed_keys {
            if set_by_the_sweep(key) {
                return Err(invalid(format!(
                    "sweep.seed_keys lists {key}, which the sweep sets itself"
                )));
            }
            if axes.iter().any(|a| &a.key == key) {
                return Err(invalid(format!(
                    "sweep.seed_keys lists {key}, which is also an axis: a cell would set it twice"
                )));
            }
        }
        let mut variants = Vec::new();
        for (i, v) in file.variants.into_iter().enumerate() {
            if v.name.is_empty() || sanitize(&v.name) != v.name {
                return Err(invalid(format!(
                    "variants[{i}].name {:?} must be a non-empty folder name (letters, digits, . _ - +)",
                    v.name
                )));
            }
            if variants.iter().any(|w: &Variant| w.name == v.name) {
                return Err(invalid(format!("two variants are named {:?}", v.name)));
            }
            variants.push(Variant {
                name: v.name,
                base: v.base.as_deref().map(resolve),
                set: flat(&v.set),
            });
        }
        Ok(SweepSpec {
            name: s.name,
            path: path.to_path_buf(),
            base,
            seeds: s.seeds,
            threads: s.threads,
            parallel: s.parallel,
            set: flat(&s.set),
            out: s.out,
            reference: s.reference,
            order: s.order,
            seed_keys: s.seed_keys,
            axes,
            variants,
        })
    }

    /// Every cell: variants × axes × seeds, names unique.
    pub fn cells(&self) -> Result<Vec<CellSpec>, SpecError> {
        // An axis is named by the last part of its key unless two axes share it.
        let leaf = |k: &str| k.rsplit('.').next().unwrap_or(k).to_string();
        let labels: Vec<String> = self
            .axes
            .iter()
            .map(|a| {
                let l = leaf(&a.key);
                if self.axes.iter().filter(|b| leaf(&b.key) == l).count() > 1 {
                    a.key.replace('.', "_")
                } else {
                    l
                }
            })
            .collect();
        let mut combos: Vec<Vec<usize>> = vec![vec![]];
        for a in &self.axes {
            combos = combos
                .into_iter()
                .flat_map(|c| {
                    (0..a.values.len()).map(move |i| {
                        let mut c = c.clone();
                        c.push(i);
                        c
                    })
                })
                .collect();
        }
        let variants: Vec<Option<&Variant>> = if self.variants.is_empty() {
            vec![None]
        } else {
            self.variants.iter().map(Some).collect()
        };
        let mut cells = Vec::new();
        for v in &variants {
            for combo in &combos {
                let mut parts: Vec<String> = v.iter().map(|v| v.name.clone()).collect();
                let mut overrides: Vec<String> = self
                    .set
                    .iter()
                    .chain(v.iter().flat_map(|v| v.set.iter()))
                    .map(|(k, val)| format!("{k}={}", toml_text(val)))
                    .collect();
                let mut values = Vec::new();
                for ((a, &i), label) in self.axes.iter().zip(combo).zip(&labels) {
                    let val = &a.values[i];
                    // A string names itself (`fgnn`); a number needs its key (`beta4`).
                    parts.push(match val {
                        toml::Value::String(s) => s.clone(),
                        // `sigma0_0.05`, not `sigma0_0.05`.
                        v if label.ends_with(|c: char| c.is_ascii_digit()) => {
                            format!("{label}_{}", name_piece(v))
                        }
                        v => format!("{label}{}", name_piece(v)),
                    });
                    overrides.push(format!("{}={}", a.key, toml_text(val)));
                    values.push((a.key.clone(), display_value(val)));
                }
                let group = if parts.is_empty() {
                    self.name.clone()
                } else {
                    sanitize(&parts.join("-"))
                };
                for &seed in &self.seeds {
                    let mut o = overrides.clone();
                    o.push(format!("run.seed={seed}"));
                    o.extend(self.seed_keys.iter().map(|k| format!("{k}={seed}")));
                    o.push(format!("run.threads={}", self.threads));
                    cells.push(CellSpec {
                        name: format!("{group}-s{seed}"),
                        group: group.clone(),
                        variant: v.map(|v| v.name.clone()),
                        values: values.clone(),
                        seed,
                        base: v
                            .and_then(|v| v.base.clone())
                            .unwrap_or_else(|| self.base.clone()),
                        overrides: o,
                    });
                }
            }
        }
        let mut names = std::collections::HashSet::new();
        for c in &cells {
            if !names.insert(c.name.as_str()) {
                return Err(SpecError::Invalid {
                    path: self.path.display().to_string(),
                    message: format!(
                        "two cells are named {:?}: axis values that differ only in characters a folder name cannot hold",
                        c.name
                    ),
                });
            }
        }
        if let Some(c) = cells
            .iter()
            .find(|c| c.name.starts_with("report-") || c.name == "report")
        {
            return Err(SpecError::Invalid {
                path: self.path.display().to_string(),
                message: format!("cell name {:?} would clash with the report folder", c.name),
            });
        }
        Ok(cells)
    }

    /// A cell's resolved config: the base config with the cell's overrides.
    pub fn resolve(&self, cell: &CellSpec) -> Result<RunConfig, SpecError> {
        RunConfig::load(&cell.base, &cell.overrides).map_err(|cause| SpecError::Cell {
            path: self.path.display().to_string(),
            cell: cell.name.clone(),
            cause,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(text: &str) -> SweepSpec {
        SweepSpec::from_toml_str(text, Path::new("experiments/x.toml")).unwrap()
    }

    #[test]
    fn a_grid_expands_into_named_cells_in_file_order() {
        let s = spec(
            r#"
            [sweep]
            name = "t"
            base = "../configs/clustering/fgnn.toml"
            seeds = [1, 2]
            set = { run.generations = 10 }
            [axes]
            env.beta = [2, 4]
            optimizer.sigma0 = [0.05, 0.25]
            [[variants]]
            name = "fgnn"
            set = { model.kind = "fgnn" }
            [[variants]]
            name = "fgnn-onestep"
            base = "other.toml"
            set = { model.kind = "fgnn", model.goal_periods = [1, 1] }
            "#,
        );
        assert_eq!(
            s.base,
            Path::new("experiments/../configs/clustering/fgnn.toml")
        );
        let cells = s.cells().unwrap();
        let names: Vec<&str> = cells.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(cells.len(), 2 * 2 * 2 * 2);
        assert_eq!(
            names[..5],
            [
                "fgnn-beta2-sigma0_0.05-s1",
                "fgnn-beta2-sigma0_0.05-s2",
                "fgnn-beta2-sigma0_0.25-s1",
                "fgnn-beta2-sigma0_0.25-s2",
                "fgnn-beta4-sigma0_0.05-s1",
            ]
        );
        assert_eq!(names[8], "fgnn-onestep-beta2-sigma0_0.05-s1");
        let c = &cells[8];
        assert_eq!(c.group, "fgnn-onestep-beta2-sigma0_0.05");
        assert_eq!(c.base, Path::new("experiments/other.toml"));
        assert_eq!(cells[0].base, s.base);
        assert_eq!(
            c.overrides,
            [
                "run.generations=10",
                "model.kind=\"fgnn\"",
                "model.goal_periods=[1, 1]",
                "env.beta=2",
                "optimizer.sigma0=0.05",
                "run.seed=1",
                "run.threads=1",
            ]
        );
        assert_eq!(
            c.values,
            [
                ("env.beta".to_string(), "2".to_string()),
                ("optimizer.sigma0".to_string(), "0.05".to_string())
            ]
        );
    }

    #[test]
    fn axes_sharing_a_leaf_are_named_by_their_whole_key() {
        let s = spec(
            r#"
            [sweep]
            name = "t"
            base = "b.toml"
            [axes]
            env.seed = [0, 1]
            run.seed_dummy = [3]
            model.seed = [5]
            "#,
        );
        let cells = s.cells().unwrap();
        assert_eq!(cells[0].name, "env_seed0-seed_dummy3-model_seed5-s1");
        assert_eq!(cells.len(), 2);
    }

    #[test]
    fn bad_sweep_files_name_the_field() {
        let bad = |text: &str| {
            SweepSpec::from_toml_str(text, Path::new("s.toml"))
                .unwrap_err()
                .to_string()
        };
        let head = "[sweep]\nname = \"t\"\nbase = \"b.toml\"\n";
        let m = bad(&format!("{head}[axes]\nenv.beta = 4\n"));
        assert!(
            m.contains("s.toml") && m.contains("axes.env.beta must be a list"),
            "{m}"
        );
        let m = bad(&format!("{head}bogus = 1\n"));
        assert!(m.contains("bogus"), "{m}");
        let m = bad(&format!("{head}seeds = []\n"));
        assert!(m.contains("sweep.seeds"), "{m}");
        let m = bad(&format!("{head}seeds = [1, 1]\n"));
        assert!(m.contains("seed 1 twice"), "{m}");
        let m = bad(&format!("{head}[axes]\nrun.seed = [1, 2]\n"));
        assert!(m.contains("sweep.seeds"), "{m}");
        let m = bad("[sweep]\nname = \"a b\"\nbase = \"b.toml\"\n");
        assert!(m.contains("sweep.name"), "{m}");
        let m = bad(&format!(
            "{head}[[variants]]\nname = \"v\"\n[[variants]]\nname = \"v\"\n"
        ));
        assert!(m.contains("two variants"), "{m}");
        let m = bad(&format!("{head}[axes]\nenv.beta = []\n"));
        assert!(m.contains("no values"), "{m}");
        let m = bad(&format!("{head}seed_keys = [\"run.seed\"]\n"));
        assert!(m.contains("sweep.seed_keys lists run.seed"), "{m}");
        let m = bad(&format!(
            "{head}seed_keys = [\"env.seed\"]\n[axes]\nenv.seed = [1]\n"
        ));
        assert!(m.contains("also an axis"), "{m}");
    }

    #[test]
    fn seed_keys_take_each_cells_seed() {
        let s = spec(
            r#"
            [sweep]
            name = "t"
            base = "b.toml"
            seeds = [3, 4]
            seed_keys = ["env.seed"]
            [axes]
            env.beta = [6]
            "#,
        );
        let cells = s.cells().unwrap();
        assert_eq!(cells[1].name, "beta6-s4");
        assert_eq!(
            cells[1].overrides,
            ["env.beta=6", "run.seed=4", "env.seed=4", "run.threads=1"]
        );
    }
}
