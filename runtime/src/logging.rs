//! Logs and events of every fgrl process, through `tracing`.
//!
//! Two sinks, both filtered by `RUST_LOG` (`tracing-subscriber`'s
//! env-filter syntax, default `info`):
//! - stderr: the event's message, one line each, for the person watching;
//! - the run's event file (`RUN_DIR/launch.log` of a launched run): the
//!   same events as JSON lines with their fields (`event`, `role`, `seat`,
//!   `status`, ...), the launcher's and its children's in one file. The
//!   launcher names the file to its children in [`EVENTS_ENV`].
//!
//! Tests and benches read the file with [`read_events`] and match on fields,
//! never on message text. Every event that says something happened to a
//! process (a death, a restart, a lost simulator, a requeue, a refusal, a
//! resent batch) carries an `event` field naming the kind.

use std::io::Write;
use std::path::Path;
use std::sync::{Mutex, OnceLock};

use serde_json::{Map, Value};
use tracing::field::{Field, Visit};
use tracing::{Event, Subscriber};
use tracing_subscriber::layer::{Context, Layer, SubscriberExt};
use tracing_subscriber::util::SubscriberInitExt;
use tracing_subscriber::EnvFilter;

/// Environment variable naming the event file a launched process appends to.
pub(crate) const EVENTS_ENV: &str = "FGRL_EVENTS_FILE";

/// The event file, once named (by [`EVENTS_ENV`] or [`write_events_to`]).
fn sink() -> &'static Mutex<Option<std::fs::File>> {
    static SINK: OnceLock<Mutex<Option<std::fs::File>>> = OnceLock::new();
    SINK.get_or_init(|| Mutex::new(None))
}

fn process_name() -> &'static OnceLock<String> {
    static NAME: OnceLock<String> = OnceLock::new();
    &NAME
}

/// Installs the subscriber for this process (`process` names it in the
/// event file: `launch`, `trainer`, `policy`, `sim`, ...). Opens the event
/// file of [`EVENTS_ENV`] when it is set. Safe to call more than once (the
/// first call wins).
pub fn init(process: &str) {
    let _ = process_name().set(process.to_string());
    if let Some(path) = std::env::var_os(EVENTS_ENV) {
        if let Err(e) = write_events_to(Path::new(&path)) {
            eprintln!(
                "fgrl {process}: cannot open the event file {}: {e}",
                Path::new(&path).display()
            );
        }
    }
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let _ = tracing_subscriber::registry()
        .with(filter)
        .with(StderrLines)
        .with(JsonLines)
        .try_init();
}

/// From now on, this process's events are also appended to `path`.
pub(crate) fn write_events_to(path: &Path) -> std::io::Result<()> {
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)?;
    *sink().lock().unwrap_or_else(|e| e.into_inner()) = Some(file);
    Ok(())
}

/// An event's fields, the message among them.
struct Fields(Map<String, Value>);

impl Visit for Fields {
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        self.0
            .insert(field.name().into(), Value::String(format!("{value:?}")));
    }
    fn record_str(&mut self, field: &Field, value: &str) {
        self.0
            .insert(field.name().into(), Value::String(value.into()));
    }
    fn record_i64(&mut self, field: &Field, value: i64) {
        self.0.insert(field.name().into(), Value::from(value));
    }
    fn record_u64(&mut self, field: &Field, value: u64) {
        self.0.insert(field.name().into(), Value::from(value));
    }
    fn record_f64(&mut self, field: &Field, value: f64) {
        self.0.insert(field.name().into(), Value::from(value));
    }
    fn record_bool(&mut self, field: &Field, value: bool) {
        self.0.insert(field.name().into(), Value::from(value));
    }
}

fn fields_of(event: &Event<'_>) -> Map<String, Value> {
    let mut f = Fields(Map::new());
    event.record(&mut f);
    f.0
}

/// The message on stderr (errors prefixed), as fgrl printed before tracing.
struct StderrLines;

impl<S: Subscriber> Layer<S> for StderrLines {
    fn on_event(&self, event: &Event<'_>, _ctx: Context<'_, S>) {
        let fields = fields_of(event);
        let msg = fields.get("message").and_then(Value::as_str).unwrap_or("");
        if *event.metadata().level() == tracing::Level::ERROR {
            eprintln!("error: {msg}");
        } else {
            eprintln!("{msg}");
        }
    }
}

/// The event as one JSON line in the event file, when there is one.
struct JsonLines;

impl<S: Subscriber> Layer<S> for JsonLines {
    fn on_event(&self, event: &Event<'_>, _ctx: Context<'_, S>) {
        let mut guard = sink().lock().unwrap_or_else(|e| e.into_inner());
        let Some(file) = guard.as_mut() else {
            return;
        };
        let mut line = Map::new();
        let ts = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64());
        line.insert("ts".into(), Value::from(ts));
        line.insert(
            "level".into(),
            Value::String(event.metadata().level().to_string()),
        );
        line.insert(
            "process".into(),
            Value::String(process_name().get().cloned().unwrap_or_default()),
        );
        line.insert("pid".into(), Value::from(std::process::id()));
        line.insert(
            "target".into(),
            Value::String(event.metadata().target().into()),
        );
        for (k, v) in fields_of(event) {
            // The event's own fields win over the line's (a `pid` field
            // names the process the event is about).
            line.insert(k, v);
        }
        let mut text = Value::Object(line).to_string();
        text.push('\n');
        // One write per line: with O_APPEND, lines of several processes do
        // not interleave. A failed write loses one line, not the run.
        let _ = file.write_all(text.as_bytes());
    }
}

/// One line of an event file.
#[derive(Clone, Debug, PartialEq)]
pub struct LoggedEvent(pub Map<String, Value>);

impl LoggedEvent {
    /// The kind of event (`died`, `restarting`, `lost_simulator`, ...), if it names one.
    pub fn kind(&self) -> Option<&str> {
        self.str("event")
    }
    /// A string field.
    pub fn str(&self, key: &str) -> Option<&str> {
        self.0.get(key).and_then(Value::as_str)
    }
    /// An unsigned integer field.
    pub fn u64(&self, key: &str) -> Option<u64> {
        self.0.get(key).and_then(Value::as_u64)
    }
    /// The process that logged it (`launch`, `trainer`, `policy`, `sim`).
    pub fn process(&self) -> Option<&str> {
        self.str("process")
    }
}

/// Reads an event file (a missing file has no events). Lines that are not
/// JSON objects (a line cut by a crash) are skipped.
pub fn read_events(path: &Path) -> Vec<LoggedEvent> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    text.lines()
        .filter_map(|l| match serde_json::from_str::<Value>(l) {
            Ok(Value::Object(m)) => Some(LoggedEvent(m)),
            _ => None,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn read_events_keeps_objects_and_skips_cut_lines() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("launch.log");
        std::fs::write(
            &p,
            "{\"event\":\"died\",\"role\":\"sim 1\",\"restart\":2}\n{\"event\":\"lost_simul\n[1]\n",
        )
        .unwrap();
        let ev = read_events(&p);
        assert_eq!(ev.len(), 1);
        assert_eq!(ev[0].kind(), Some("died"));
        assert_eq!(ev[0].str("role"), Some("sim 1"));
        assert_eq!(ev[0].u64("restart"), Some(2));
        assert!(read_events(&dir.path().join("none")).is_empty());
    }
}
