//! The always-on latency recorder of the multi-process runtime: the hops
//! ([`Hop`]), one process's counters ([`Profiler`]: HDR histograms and a
//! bounded window of raw events, written to `profile/<role>-<id>.json`), and
//! the reading of such a file ([`load_file`]). The report and the trace
//! (`fgrl profile`) are the runtime's.
//!
//! Cost per recorded hop: one histogram increment (bucket index from a
//! leading-zero count, no allocation: the buckets are allocated when the
//! process starts), and while the window is open one push into a vector whose
//! capacity was reserved at start.

use std::io::Write;
use std::path::{Path, PathBuf};

use hdrhistogram::serialization::{Deserializer, Serializer, V2Serializer};
use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use crate::protocol::now_ns;

/// Format tag of a profile file.
pub const FORMAT: &str = "fgrl-profile-1";
/// Folder of the profile files inside a run folder.
pub const DIR: &str = "profile";
/// Raw events kept per process for the trace.
pub const WINDOW_EVENTS: usize = 4096;
/// The event window opens at this generation (generation 0 includes start-up).
pub const WINDOW_GENERATION: u64 = 1;
/// Largest duration a histogram holds (longer ones count as this), ns.
pub const MAX_NS: u64 = 60_000_000_000;

/// A timed hop of the data plane.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Hop {
    /// Simulator published an observation batch → policy received it (policy).
    SimToPolicy = 0,
    /// Policy received the batch → had computed the actions (policy).
    PolicyCompute = 1,
    /// Policy had computed the actions → simulator received them (simulator).
    PolicyToSim = 2,
    /// Simulator received actions → published the next observations (simulator).
    SimStep = 3,
    /// Simulator published observations → received the answering actions (simulator).
    RoundTrip = 4,
    /// Trainer sent a parameter batch → policy received it (policy).
    ParamsToPolicy = 5,
    /// Policy sent the returns → trainer received them (trainer).
    ReturnsToTrainer = 6,
    /// Trainer sent a parameter batch → received its returns (trainer).
    Batch = 7,
    /// The round trip less the policy's compute for that batch: what the
    /// data plane and the runtime's bookkeeping cost (simulator). A
    /// duration, not an interval: in the histograms, not in the trace.
    Transport = 8,
    /// `fgrl cluster`: the trainer sent a part of a batch → a worker host
    /// received it (trainer; wall clocks of two machines).
    ParamsToHost = 9,
    /// `fgrl cluster`: a worker host sent a part's returns → the trainer
    /// received them (trainer; wall clocks of two machines).
    ReturnsFromHost = 10,
}

/// Every hop, in table order (which is also their numbering).
pub const HOPS: [Hop; 11] = [
    Hop::SimToPolicy,
    Hop::PolicyCompute,
    Hop::PolicyToSim,
    Hop::SimStep,
    Hop::RoundTrip,
    Hop::ParamsToPolicy,
    Hop::ReturnsToTrainer,
    Hop::Batch,
    Hop::Transport,
    Hop::ParamsToHost,
    Hop::ReturnsFromHost,
];

impl Hop {
    /// The hop's name in files and tables.
    pub fn name(self) -> &'static str {
        match self {
            Hop::SimToPolicy => "sim_to_policy",
            Hop::PolicyCompute => "policy_compute",
            Hop::PolicyToSim => "policy_to_sim",
            Hop::SimStep => "sim_step",
            Hop::RoundTrip => "round_trip",
            Hop::ParamsToPolicy => "params_to_policy",
            Hop::ReturnsToTrainer => "returns_to_trainer",
            Hop::Batch => "batch",
            Hop::Transport => "transport",
            Hop::ParamsToHost => "params_to_host",
            Hop::ReturnsFromHost => "returns_from_host",
        }
    }
    /// The role whose process records this hop.
    pub fn recorder(self) -> &'static str {
        match self {
            Hop::SimToPolicy | Hop::PolicyCompute | Hop::ParamsToPolicy => "policy",
            Hop::PolicyToSim | Hop::SimStep | Hop::RoundTrip | Hop::Transport => "sim",
            Hop::ReturnsToTrainer | Hop::Batch | Hop::ParamsToHost | Hop::ReturnsFromHost => {
                "trainer"
            }
        }
    }
    /// Between machines (`fgrl cluster` and its hosts): recorded only in
    /// runs that span hosts.
    pub fn is_cross_host(self) -> bool {
        matches!(self, Hop::ParamsToHost | Hop::ReturnsFromHost)
    }
    /// By name.
    pub fn from_name(name: &str) -> Option<Hop> {
        HOPS.iter().copied().find(|h| h.name() == name)
    }
}

/// Counts a process keeps beside its hops' histograms.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Counter {
    /// Slots of the simulator batches a policy computed (slots × batches):
    /// what its simulators could have stepped.
    SlotSteps = 0,
    /// Of those, the slots that ran an episode: the rest waited, idle, for
    /// the batch's other episodes (the tail of a batch or of a part of one).
    BusySlotSteps = 1,
}

/// Every counter, in their numbering.
pub const COUNTERS: [Counter; 2] = [Counter::SlotSteps, Counter::BusySlotSteps];

impl Counter {
    /// Its name in the profile file.
    pub fn name(self) -> &'static str {
        match self {
            Counter::SlotSteps => "slot_steps",
            Counter::BusySlotSteps => "busy_slot_steps",
        }
    }
}

/// Busy slot steps over slot steps: how full a policy kept its simulators'
/// slots (None before any batch).
pub fn slot_occupancy(counts: &[u64; COUNTERS.len()]) -> Option<f64> {
    let all = counts[Counter::SlotSteps as usize];
    (all > 0).then(|| counts[Counter::BusySlotSteps as usize] as f64 / all as f64)
}

/// One raw event of the window.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Event {
    /// [`Hop::name`].
    pub hop: u8,
    /// Thread or link within the process (the simulator index in the policy).
    pub tid: u32,
    /// Start, monotonic ns.
    pub start_ns: u64,
    /// Duration, ns.
    pub dur_ns: u64,
}

/// The counters of one process.
pub struct Profiler {
    role: String,
    id: usize,
    hists: Vec<Histogram<u64>>,
    counts: [u64; COUNTERS.len()],
    events: Vec<Event>,
    dir: Option<PathBuf>,
    /// What an earlier process of the same role and id (before a restart or
    /// a resume) left in the file: added to this process's counts on write.
    /// Read at the first write.
    earlier: Option<Earlier>,
}

/// The counts an earlier process left in the file.
struct Earlier {
    hists: Vec<Histogram<u64>>,
    counts: [u64; COUNTERS.len()],
    events: Vec<Event>,
}

/// An empty histogram with the bounds every profile uses (1 ns to [`MAX_NS`]).
pub fn new_hist() -> Histogram<u64> {
    Histogram::new_with_bounds(1, MAX_NS, 3).expect("valid histogram bounds")
}

impl Profiler {
    /// Counters of process `role`-`id`; `dir` is where [`Profiler::write`] puts
    /// the file (None: counted, never written).
    pub fn new(role: &str, id: usize, dir: Option<PathBuf>) -> Self {
        Profiler {
            role: role.to_string(),
            id,
            hists: HOPS.iter().map(|_| new_hist()).collect(),
            counts: [0; COUNTERS.len()],
            events: Vec::with_capacity(WINDOW_EVENTS),
            dir,
            earlier: None,
        }
    }

    /// Changes the index within the role (a simulator that took a free seat
    /// learns it when it joins). Only before the first write: a file's counts
    /// stay with the name they were first written under.
    pub fn set_id(&mut self, id: usize) {
        if self.earlier.is_none() {
            self.id = id;
        }
    }

    /// Loads, once, the counts an earlier process left under this file name;
    /// an unreadable file is reported and replaced.
    fn load_earlier(&mut self, path: &Path) {
        if self.earlier.is_some() {
            return;
        }
        let mut hists: Vec<Histogram<u64>> = HOPS.iter().map(|_| new_hist()).collect();
        let mut events = Vec::new();
        let mut counts = [0; COUNTERS.len()];
        if path.exists() {
            match load_file(path) {
                Ok(p) => {
                    for (hop, h) in p.hops {
                        // Same bounds, so adding cannot fail.
                        let _ = hists[hop as usize].add(&h);
                    }
                    events = p.events;
                    counts = p.counts;
                }
                Err(e) => tracing::warn!("fgrl {}: profile {e}; starting it again", self.role),
            }
        }
        self.earlier = Some(Earlier {
            hists,
            counts,
            events,
        });
    }

    /// Records a hop from `start_ns` to `end_ns` (ignored when `start_ns` is 0,
    /// i.e. unknown). Never allocates.
    #[inline]
    pub fn record(&mut self, hop: Hop, start_ns: u64, end_ns: u64, tid: u32, generation: u64) {
        if start_ns == 0 {
            return;
        }
        let dur = end_ns.saturating_sub(start_ns);
        self.hists[hop as usize].saturating_record(dur);
        if generation >= WINDOW_GENERATION && self.events.len() < self.events.capacity() {
            self.events.push(Event {
                hop: hop as u8,
                tid,
                start_ns,
                dur_ns: dur,
            });
        }
    }

    /// Adds `n` to counter `c`. Never allocates.
    #[inline]
    pub fn count(&mut self, c: Counter, n: u64) {
        self.counts[c as usize] += n;
    }

    /// Moves `other`'s counts into these (a policy lane's into its
    /// process's, before a write): `other` is empty afterwards. Trace events
    /// beyond the window's room are dropped, as [`Profiler::record`] does.
    pub fn absorb(&mut self, other: &mut Profiler) {
        for (h, o) in self.hists.iter_mut().zip(other.hists.iter_mut()) {
            // Same bounds, so adding cannot fail.
            let _ = h.add(&*o);
            o.reset();
        }
        for (c, o) in self.counts.iter_mut().zip(other.counts.iter_mut()) {
            *c += std::mem::take(o);
        }
        let room = WINDOW_EVENTS.saturating_sub(self.events.len());
        self.events.extend(other.events.drain(..).take(room));
    }

    /// Counts a duration that is not one interval of time (no trace event).
    pub fn record_duration(&mut self, hop: Hop, dur_ns: u64) {
        self.hists[hop as usize].saturating_record(dur_ns);
    }

    /// The histogram of a hop.
    pub fn hist(&self, hop: Hop) -> &Histogram<u64> {
        &self.hists[hop as usize]
    }

    /// The file this process writes.
    pub fn path(&self) -> Option<PathBuf> {
        self.dir
            .as_ref()
            .map(|d| d.join(format!("{}-{}.json", self.role, self.id)))
    }

    /// Writes the counters (atomically), added to those an earlier process of
    /// the same role and id left in the file (a restarted or resumed process
    /// continues its predecessor's counts); a failure is reported, not fatal.
    pub fn write(&mut self) {
        let Some(path) = self.path() else { return };
        self.load_earlier(&path);
        if let Err(e) = self.try_write(&path) {
            tracing::warn!("fgrl {}: profile {}: {e}", self.role, path.display());
        }
    }

    fn try_write(&self, path: &Path) -> Result<(), String> {
        if let Some(p) = path.parent() {
            std::fs::create_dir_all(p).map_err(|e| e.to_string())?;
        }
        let earlier = self.earlier.as_ref().expect("loaded before writing");
        let mut hops = serde_json::Map::new();
        for &hop in &HOPS {
            let mut h = earlier.hists[hop as usize].clone();
            h.add(&self.hists[hop as usize])
                .map_err(|e| format!("{e:?}"))?;
            if h.is_empty() {
                continue;
            }
            let mut bytes = Vec::new();
            V2Serializer::new()
                .serialize(&h, &mut bytes)
                .map_err(|e| format!("{e:?}"))?;
            hops.insert(hop.name().into(), json!(hex(&bytes)));
        }
        // The trace window is one process's: the earlier one's until this one has its own.
        let window = if self.events.is_empty() {
            &earlier.events
        } else {
            &self.events
        };
        let events: Vec<Value> = window
            .iter()
            .map(|e| json!([e.hop, e.tid, e.start_ns, e.dur_ns]))
            .collect();
        let counters: serde_json::Map<String, Value> = COUNTERS
            .iter()
            .map(|&c| (c, earlier.counts[c as usize] + self.counts[c as usize]))
            .filter(|&(_, n)| n > 0)
            .map(|(c, n)| (c.name().to_string(), json!(n)))
            .collect();
        let doc = json!({
            "format": FORMAT,
            "role": self.role,
            "id": self.id,
            "pid": std::process::id(),
            "written_ns": now_ns(),
            "hops": hops,
            "counters": counters,
            "events": events,
        });
        write_atomic(path, doc.to_string().as_bytes()).map_err(|e| e.to_string())
    }
}

fn hex(b: &[u8]) -> String {
    const D: &[u8; 16] = b"0123456789abcdef";
    let mut s = String::with_capacity(b.len() * 2);
    for &x in b {
        s.push(D[(x >> 4) as usize] as char);
        s.push(D[(x & 15) as usize] as char);
    }
    s
}

fn unhex(s: &str) -> Option<Vec<u8>> {
    if !s.len().is_multiple_of(2) {
        return None;
    }
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(s.get(i..i + 2)?, 16).ok())
        .collect()
}

/// One process's profile, read back.
pub struct ProcessProfile {
    /// Role (`sim`, `policy`, `trainer`).
    pub role: String,
    /// Index within the role.
    pub id: usize,
    /// OS process id.
    pub pid: u32,
    /// Histograms by hop.
    pub hops: Vec<(Hop, Histogram<u64>)>,
    /// The counters, by [`Counter`] (0 where the file has none).
    pub counts: [u64; COUNTERS.len()],
    /// Event window.
    pub events: Vec<Event>,
}

impl ProcessProfile {
    /// `role-id`.
    pub fn label(&self) -> String {
        format!("{}-{}", self.role, self.id)
    }
}

/// Why a profile file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ProfileError {
    /// The file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// What failed.
        source: std::io::Error,
    },
    /// The file is not JSON.
    #[error("{path}: {source}")]
    Json {
        /// The file.
        path: String,
        /// What failed.
        source: serde_json::Error,
    },
    /// The file is not an fgrl profile, or a field is broken.
    #[error("{path}: {what}")]
    Format {
        /// The file.
        path: String,
        /// Which field.
        what: String,
    },
}

/// Reads one profile file.
pub fn load_file(path: &Path) -> Result<ProcessProfile, ProfileError> {
    let name = || path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| ProfileError::Io {
        path: name(),
        source,
    })?;
    let v: Value = serde_json::from_str(&text).map_err(|source| ProfileError::Json {
        path: name(),
        source,
    })?;
    let bad = |what: &str| ProfileError::Format {
        path: name(),
        what: what.to_string(),
    };
    if v["format"] != FORMAT {
        return Err(bad("not an fgrl profile (format)"));
    }
    let mut hops = Vec::new();
    for (name, h) in v["hops"].as_object().ok_or_else(|| bad("hops"))? {
        let hop = Hop::from_name(name).ok_or_else(|| bad(&format!("unknown hop {name}")))?;
        let bytes = h
            .as_str()
            .and_then(unhex)
            .ok_or_else(|| bad(&format!("hops.{name}")))?;
        let hist: Histogram<u64> = Deserializer::new()
            .deserialize(&mut bytes.as_slice())
            .map_err(|e| bad(&format!("hops.{name}: {e:?}")))?;
        hops.push((hop, hist));
    }
    let mut events = Vec::new();
    for e in v["events"].as_array().ok_or_else(|| bad("events"))? {
        let f = |i: usize| e.get(i).and_then(Value::as_u64).ok_or_else(|| bad("event"));
        events.push(Event {
            hop: f(0)? as u8,
            tid: f(1)? as u32,
            start_ns: f(2)?,
            dur_ns: f(3)?,
        });
    }
    let mut counts = [0; COUNTERS.len()];
    // Files written before the counters existed have none.
    if let Some(cs) = v.get("counters") {
        for (name, n) in cs.as_object().ok_or_else(|| bad("counters"))? {
            let c = COUNTERS
                .iter()
                .find(|c| c.name() == name)
                .ok_or_else(|| bad(&format!("unknown counter {name}")))?;
            counts[*c as usize] = n.as_u64().ok_or_else(|| bad(&format!("counters.{name}")))?;
        }
    }
    Ok(ProcessProfile {
        role: v["role"].as_str().ok_or_else(|| bad("role"))?.to_string(),
        id: v["id"].as_u64().ok_or_else(|| bad("id"))? as usize,
        pid: v["pid"].as_u64().unwrap_or(0) as u32,
        hops,
        counts,
        events,
    })
}

/// Writes `bytes` to `path` atomically: a temporary file beside it, fsync,
/// rename (a reader never sees half a file).
fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "profile".into());
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_window_is_bounded_and_recording_never_allocates_past_it() {
        let mut p = Profiler::new("sim", 0, None);
        let cap = p.events.capacity();
        for i in 1..(cap as u64 + 100) {
            p.record(Hop::SimStep, i, i + 1, 0, 1);
        }
        assert_eq!(p.events.len(), cap);
        assert_eq!(p.events.capacity(), cap);
    }
}
