//! The trainer's per-batch account of its hosts, `profile/cluster.jsonl`:
//! one JSON line per batch, written by the cluster trainer and read by
//! `fgrl profile`, `fgrl bench cluster` and the cluster tests. One type for
//! all of them, so a field renamed on one side cannot go unread on another.

use std::io::Write;

use serde::{Deserialize, Serialize};

/// The file, in the run's profile folder.
pub const TRAFFIC_FILE: &str = "cluster.jsonl";

/// One batch: which hosts were admitted and what each did in it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BatchTraffic {
    /// The batch's generation.
    pub generation: u64,
    /// `"train"` or `"eval"`.
    pub phase: String,
    /// How long the batch took, s.
    #[serde(default)]
    pub seconds: f64,
    /// The hosts admitted when the batch ended, in id order.
    pub hosts: Vec<HostTraffic>,
}

impl BatchTraffic {
    /// A training batch (not an evaluation alone)?
    pub fn is_train(&self) -> bool {
        self.phase == "train"
    }
}

/// One host in one batch.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct HostTraffic {
    /// The host's id, 16 hex digits.
    pub host: String,
    /// Its `--name`.
    pub name: String,
    /// Its environment slots.
    pub slots: u64,
    /// Parts it finished in the batch.
    pub parts: u64,
    /// Parts it was sent as a recipe (candidates rebuilt on the host).
    pub recipe_parts: u64,
    /// Bytes the trainer sent it.
    pub bytes_to_host: u64,
    /// Bytes it sent the trainer.
    pub bytes_to_trainer: u64,
}

/// The batches of a `cluster.jsonl` text. A line that does not parse is
/// skipped: a trainer killed mid-write leaves half a line, and a reader
/// that polls a running trainer may see one.
pub fn parse(text: &str) -> Vec<BatchTraffic> {
    text.lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// Appends `batch` as one line with a single write, so that a reader never
/// sees a line cut between two of its fields by this process.
pub(crate) fn append(out: &mut impl Write, batch: &BatchTraffic) -> std::io::Result<()> {
    let mut line = serde_json::to_vec(batch).map_err(std::io::Error::other)?;
    line.push(b'\n');
    out.write_all(&line)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_round_trip_and_a_half_line_is_skipped() {
        let b = BatchTraffic {
            generation: 3,
            phase: "train".into(),
            seconds: 0.25,
            hosts: vec![HostTraffic {
                host: "00000000000000aa".into(),
                name: "a".into(),
                slots: 3,
                parts: 2,
                recipe_parts: 1,
                bytes_to_host: 900,
                bytes_to_trainer: 80,
            }],
        };
        let mut text = Vec::new();
        append(&mut text, &b).unwrap();
        append(&mut text, &b).unwrap();
        let whole = String::from_utf8(text).unwrap();
        let cut = &whole[..whole.len() - 10];
        assert_eq!(parse(&whole), vec![b.clone(), b.clone()]);
        assert_eq!(parse(cut), vec![b]);
    }
}
