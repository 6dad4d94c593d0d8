//! TensorBoard event files (`run.tensorboard = true`): every generation's
//! figures as scalars, so `tensorboard --logdir runs` shows live runs.
//!
//! The format is TFRecord framing around `tensorflow.Event` protocol
//! buffers: per record a little-endian u64 length, the masked CRC-32C of
//! those 8 bytes, the bytes, and their masked CRC-32C. The two messages
//! needed (`Event`, `Summary`) are declared here with prost's derive, field
//! numbers as in tensorflow/core/util/event.proto and summary.proto.
//!
//! The event file is derived data: it is written anew from `metrics.csv`
//! when a run resumes (so generations redone after a checkpoint appear once),
//! then appended to as generations end.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use prost::Message;

use crate::metrics::{GenerationRecord, MetricsTable};

/// `tensorflow.Event` (the fields fgrl writes).
#[derive(Clone, PartialEq, prost::Message)]
pub struct Event {
    /// Seconds since the Unix epoch.
    #[prost(double, tag = "1")]
    pub wall_time: f64,
    /// The generation.
    #[prost(int64, tag = "2")]
    pub step: i64,
    /// `brain.Event:2` in the first record of a file.
    #[prost(string, optional, tag = "3")]
    pub file_version: Option<String>,
    /// The scalars.
    #[prost(message, optional, tag = "5")]
    pub summary: Option<Summary>,
}

/// `tensorflow.Summary`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Summary {
    /// One value per tag.
    #[prost(message, repeated, tag = "1")]
    pub value: Vec<SummaryValue>,
}

/// `tensorflow.Summary.Value` with a `simple_value`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct SummaryValue {
    /// Tag (`eval/return_l2`).
    #[prost(string, tag = "1")]
    pub tag: String,
    /// The value.
    #[prost(float, optional, tag = "2")]
    pub simple_value: Option<f32>,
}

/// Errors of event files.
#[derive(Debug, thiserror::Error)]
pub enum EventError {
    /// Reading or writing failed.
    #[error("{path}: {cause}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        cause: std::io::Error,
    },
    /// A record is damaged.
    #[error("{path}: record {record}: {message}")]
    Corrupt {
        /// The file.
        path: String,
        /// 0-based record index.
        record: usize,
        /// What is wrong.
        message: String,
    },
}

fn masked_crc(bytes: &[u8]) -> u32 {
    let c = crc32c::crc32c(bytes);
    c.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// The event folder of a run.
pub(crate) fn event_dir(run_dir: &Path) -> PathBuf {
    run_dir.join("tensorboard")
}

/// The scalars of one generation: tag and value (NaN figures are left out).
pub fn scalars(r: &GenerationRecord) -> Vec<(String, f64)> {
    let mut v = Vec::new();
    for l in 0..r.sigma.len() {
        v.push((format!("train/fitness_mean_l{l}"), r.train_fitness_mean[l]));
        v.push((format!("train/fitness_max_l{l}"), r.train_fitness_max[l]));
        v.push((format!("eval/return_l{l}"), r.eval_return[l]));
        v.push((format!("optimizer/sigma_l{l}"), r.sigma[l]));
    }
    v.push(("eval/success".into(), r.eval_success));
    v.push(("eval/nmi_median".into(), r.eval_nmi_median));
    v.push(("eval/success_running20".into(), r.success_running20));
    v.push(("time/generation_seconds".into(), r.wall_seconds));
    v.push(("env/total_steps".into(), r.total_env_steps as f64));
    v.retain(|(_, x)| x.is_finite());
    v
}

/// The same scalars from a `metrics.csv` row (for a resumed run's rewrite).
fn scalars_of_row(table: &MetricsTable, row: &[f64]) -> Vec<(String, f64)> {
    let get = |name: &str| {
        table
            .header
            .iter()
            .position(|h| h == name)
            .map_or(f64::NAN, |i| row[i])
    };
    let mut v = Vec::new();
    for l in 0..table.levels() {
        v.push((
            format!("train/fitness_mean_l{l}"),
            get(&format!("train_fitness_mean_l{l}")),
        ));
        v.push((
            format!("train/fitness_max_l{l}"),
            get(&format!("train_fitness_max_l{l}")),
        ));
        v.push((
            format!("eval/return_l{l}"),
            get(&format!("eval_return_l{l}")),
        ));
        v.push((format!("optimizer/sigma_l{l}"), get(&format!("sigma_l{l}"))));
    }
    v.push(("eval/success".into(), get("eval_success")));
    v.push(("eval/nmi_median".into(), get("eval_nmi_median")));
    v.push(("eval/success_running20".into(), get("success_running20")));
    v.push(("time/generation_seconds".into(), get("wall_seconds")));
    v.push(("env/total_steps".into(), get("total_env_steps")));
    v.retain(|(_, x)| x.is_finite());
    v
}

/// An open event file.
pub(crate) struct EventWriter {
    file: BufWriter<File>,
    path: PathBuf,
}

fn now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

impl EventWriter {
    /// Starts the run's event file anew (any earlier one is removed) and
    /// writes the rows of `metrics` (None: a new run without rows).
    pub fn start(run_dir: &Path, metrics: Option<&MetricsTable>) -> Result<Self, EventError> {
        let dir = event_dir(run_dir);
        let io = |path: &Path| {
            let path = path.display().to_string();
            move |cause| EventError::Io { path, cause }
        };
        if dir.exists() {
            std::fs::remove_dir_all(&dir).map_err(io(&dir))?;
        }
        std::fs::create_dir_all(&dir).map_err(io(&dir))?;
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .map(|h| h.trim().to_string())
            .unwrap_or_else(|_| "localhost".into());
        let path = dir.join(format!("events.out.tfevents.{}.{host}", now() as u64));
        let file = File::create(&path).map_err(io(&path))?;
        let mut w = EventWriter {
            file: BufWriter::new(file),
            path,
        };
        w.record(&Event {
            wall_time: now(),
            step: 0,
            file_version: Some("brain.Event:2".into()),
            summary: None,
        })?;
        if let Some(t) = metrics {
            let gen = t.header.iter().position(|h| h == "generation");
            for row in &t.rows {
                let step = gen.map_or(0, |i| row[i] as i64);
                w.scalars(step, &scalars_of_row(t, row))?;
            }
        }
        w.flush()?;
        Ok(w)
    }

    /// Appends one generation and flushes it.
    pub fn append(&mut self, r: &GenerationRecord) -> Result<(), EventError> {
        self.scalars(r.generation as i64, &scalars(r))?;
        self.flush()
    }

    fn scalars(&mut self, step: i64, values: &[(String, f64)]) -> Result<(), EventError> {
        self.record(&Event {
            wall_time: now(),
            step,
            file_version: None,
            summary: Some(Summary {
                value: values
                    .iter()
                    .map(|(tag, v)| SummaryValue {
                        tag: tag.clone(),
                        simple_value: Some(*v as f32),
                    })
                    .collect(),
            }),
        })
    }

    fn record(&mut self, e: &Event) -> Result<(), EventError> {
        let data = e.encode_to_vec();
        let len = (data.len() as u64).to_le_bytes();
        let io = |cause| EventError::Io {
            path: self.path.display().to_string(),
            cause,
        };
        let mut buf = Vec::with_capacity(data.len() + 16);
        buf.extend_from_slice(&len);
        buf.extend_from_slice(&masked_crc(&len).to_le_bytes());
        buf.extend_from_slice(&data);
        buf.extend_from_slice(&masked_crc(&data).to_le_bytes());
        self.file.write_all(&buf).map_err(io)
    }

    fn flush(&mut self) -> Result<(), EventError> {
        self.file.flush().map_err(|cause| EventError::Io {
            path: self.path.display().to_string(),
            cause,
        })
    }
}

/// Reads every event of a file, checking both CRCs of every record.
pub fn read_events(path: &Path) -> Result<Vec<Event>, EventError> {
    let bytes = std::fs::read(path).map_err(|cause| EventError::Io {
        path: path.display().to_string(),
        cause,
    })?;
    let corrupt = |record, message: &str| EventError::Corrupt {
        path: path.display().to_string(),
        record,
        message: message.into(),
    };
    let mut events = Vec::new();
    let mut at = 0;
    while at < bytes.len() {
        let k = events.len();
        let head = bytes
            .get(at..at + 12)
            .ok_or_else(|| corrupt(k, "truncated header"))?;
        let len_bytes: [u8; 8] = head[..8].try_into().expect("8 bytes");
        let crc = u32::from_le_bytes(head[8..12].try_into().expect("4 bytes"));
        if crc != masked_crc(&len_bytes) {
            return Err(corrupt(k, "length CRC mismatch"));
        }
        let len = u64::from_le_bytes(len_bytes) as usize;
        let data = bytes
            .get(at + 12..at + 12 + len)
            .ok_or_else(|| corrupt(k, "truncated data"))?;
        let crc = bytes
            .get(at + 12 + len..at + 16 + len)
            .ok_or_else(|| corrupt(k, "truncated data CRC"))?;
        if u32::from_le_bytes(crc.try_into().expect("4 bytes")) != masked_crc(data) {
            return Err(corrupt(k, "data CRC mismatch"));
        }
        events.push(Event::decode(data).map_err(|e| corrupt(k, &e.to_string()))?);
        at += 16 + len;
    }
    Ok(events)
}

/// The event file of a run folder (the newest, if there are several).
pub fn event_file(run_dir: &Path) -> Option<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(event_dir(run_dir))
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("events.out.tfevents."))
        })
        .collect();
    files.sort();
    files.pop()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_masked_crc_is_tensorflows() {
        // CRC-32C of "123456789" is 0xE3069283 (the check value of the
        // Castagnoli polynomial); masking rotates right by 15 and adds a constant.
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(
            masked_crc(b"123456789"),
            0xe306_9283u32.rotate_right(15).wrapping_add(0xa282_ead8)
        );
    }

    #[test]
    fn a_damaged_record_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = EventWriter::start(dir.path(), None).unwrap();
        w.flush().unwrap();
        let path = event_file(dir.path()).unwrap();
        assert_eq!(read_events(&path).unwrap().len(), 1);
        let mut bytes = std::fs::read(&path).unwrap();
        let n = bytes.len();
        bytes[n - 6] ^= 0xff;
        std::fs::write(&path, &bytes).unwrap();
        let e = read_events(&path).unwrap_err().to_string();
        assert!(e.contains("record 0") && e.contains("CRC"), "{e}");
    }
}
