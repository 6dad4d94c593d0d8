//! What every suite gets: its options ([`ClusteringBench`]) and its log
//! ([`BenchLog`]).

use std::io::Write;
use std::path::Path;

use serde_json::json;

/// Collects bench records, prints each as it comes and writes them all at the end.
pub(crate) struct BenchLog {
    lines: Vec<String>,
}

impl BenchLog {
    pub(crate) fn new() -> Self {
        BenchLog { lines: Vec::new() }
    }
    /// Records one figure.
    pub fn record(&mut self, bench: &str, value: f64, unit: &str) {
        let v = if value.is_finite() {
            json!(value)
        } else {
            json!(null)
        };
        let line = json!({"bench": bench, "value": v, "unit": unit}).to_string();
        println!("{line}");
        let _ = std::io::stdout().flush();
        self.lines.push(line);
    }
    /// Records a figure that was not measured, with the reason.
    pub fn skipped(&mut self, bench: &str, unit: &str, reason: &str) {
        let line =
            json!({"bench": bench, "value": null, "unit": unit, "skipped": reason}).to_string();
        println!("{line}");
        self.lines.push(line);
    }
    pub(crate) fn write(&self, path: &Path) -> std::io::Result<()> {
        if let Some(p) = path.parent() {
            std::fs::create_dir_all(p)?;
        }
        std::fs::write(path, self.lines.join("\n") + "\n")
    }
}

/// Options of the clustering suite.
pub struct ClusteringBench<'a> {
    /// The run config to measure (FGNN clustering).
    pub config: &'a Path,
    /// Generations to time for the per-stage split.
    pub generations: u64,
    /// Seconds per throughput measurement.
    pub seconds: f64,
    /// Largest dimension for full-covariance CMA-ES timings.
    pub full_max_dim: usize,
    /// Where to write the JSON lines.
    pub out: &'a Path,
}
