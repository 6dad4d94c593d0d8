//! Always-on latency counters of the multi-process runtime, and `fgrl profile`.
//!
//! Every hop of the data plane is timestamped with the machine-wide monotonic
//! clock of the protocol ([`now_ns`]): the simulator publishes an observation
//! batch (`ObsHeader::sim_sent_ns`), the policy receives it and has computed
//! the actions (`ActHeader::policy_recv_ns` / `policy_done_ns`), the simulator
//! receives them, the trainer receives the returns (`ReturnsHeader::sent_ns`).
//! The process that sees the end of a hop records its duration into an HDR
//! histogram of that hop ([`Hop`]); the simulator also counts each round
//! trip less the policy's compute of that batch (`transport`, the runtime's
//! own share of the round trip). Each process keeps a window of raw events (the
//! first [`WINDOW_EVENTS`] hops from generation [`WINDOW_GENERATION`] on)
//! for a Chrome trace.
//!
//! Cost per recorded hop: one `clock_gettime(CLOCK_MONOTONIC)` (vDSO, no
//! system call with the TSC clock source) where the protocol does not carry
//! the time already, one histogram increment (bucket index from a
//! leading-zero count, no allocation: the buckets are allocated when the
//! process starts), and while the window is open one push into a vector whose
//! capacity was reserved at start. `fgrl bench runtime` measures it
//! (`runtime.profile.record_ns`).
//!
//! Each process writes `profile/<role>-<id>.json` into the run folder when it
//! stops and at checkpoints: its histograms (V2 format, hex) and its event
//! window. A process restarted by the supervisor, or started again by
//! `fgrl resume`/`launch --resume`, adds its counts to what its predecessor
//! left in the file, so the table covers the whole run (counts recorded
//! after a crashed process's last write are lost with it). A simulator is
//! filed under its seat. [`load_dir`] reads them back; [`report`] prints p50/p90/p99/max
//! per hop and per process; [`chrome_trace`] builds the trace-event JSON
//! ("X" complete events, `ts`/`dur` in µs, one `pid` per process, one `tid`
//! per simulator link or thread) that Perfetto and chrome://tracing open.

use std::path::{Path, PathBuf};

use hdrhistogram::serialization::{Deserializer, Serializer, V2Serializer};
use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use crate::ipc::protocol::now_ns;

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
}

/// Every hop, in table order (which is also their numbering).
pub const HOPS: [Hop; 9] = [
    Hop::SimToPolicy,
    Hop::PolicyCompute,
    Hop::PolicyToSim,
    Hop::SimStep,
    Hop::RoundTrip,
    Hop::ParamsToPolicy,
    Hop::ReturnsToTrainer,
    Hop::Batch,
    Hop::Transport,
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
        }
    }
    /// The role whose process records this hop.
    pub fn recorder(self) -> &'static str {
        match self {
            Hop::SimToPolicy | Hop::PolicyCompute | Hop::ParamsToPolicy => "policy",
            Hop::PolicyToSim | Hop::SimStep | Hop::RoundTrip | Hop::Transport => "sim",
            Hop::ReturnsToTrainer | Hop::Batch => "trainer",
        }
    }
    /// By name.
    pub fn from_name(name: &str) -> Option<Hop> {
        HOPS.iter().copied().find(|h| h.name() == name)
    }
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
    events: Vec<Event>,
    dir: Option<PathBuf>,
    /// What an earlier process of the same role and id (before a restart or
    /// a resume) left in the file: added to this process's counts on write.
    /// Read at the first write.
    earlier: Option<(Vec<Histogram<u64>>, Vec<Event>)>,
}

fn new_hist() -> Histogram<u64> {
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
        if path.exists() {
            match load_file(path) {
                Ok(p) => {
                    for (hop, h) in p.hops {
                        // Same bounds, so adding cannot fail.
                        let _ = hists[hop as usize].add(&h);
                    }
                    events = p.events;
                }
                Err(e) => eprintln!(
                    "fgrl {}: profile {}: {e:#}; starting it again",
                    self.role,
                    path.display()
                ),
            }
        }
        self.earlier = Some((hists, events));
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
            eprintln!("fgrl {}: profile {}: {e}", self.role, path.display());
        }
    }

    fn try_write(&self, path: &Path) -> Result<(), String> {
        if let Some(p) = path.parent() {
            std::fs::create_dir_all(p).map_err(|e| e.to_string())?;
        }
        let (earlier, earlier_events) = self.earlier.as_ref().expect("loaded before writing");
        let mut hops = serde_json::Map::new();
        for &hop in &HOPS {
            let mut h = earlier[hop as usize].clone();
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
            earlier_events
        } else {
            &self.events
        };
        let events: Vec<Value> = window
            .iter()
            .map(|e| json!([e.hop, e.tid, e.start_ns, e.dur_ns]))
            .collect();
        let doc = json!({
            "format": FORMAT,
            "role": self.role,
            "id": self.id,
            "pid": std::process::id(),
            "written_ns": now_ns(),
            "hops": hops,
            "events": events,
        });
        fgrl_trainer::checkpoint::write_atomic(path, doc.to_string().as_bytes())
            .map_err(|e| e.to_string())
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
    /// Event window.
    pub events: Vec<Event>,
}

impl ProcessProfile {
    /// `role-id`.
    pub fn label(&self) -> String {
        format!("{}-{}", self.role, self.id)
    }
}

/// Reads one profile file.
pub fn load_file(path: &Path) -> anyhow::Result<ProcessProfile> {
    use anyhow::Context;
    let text = std::fs::read_to_string(path).with_context(|| path.display().to_string())?;
    let v: Value = serde_json::from_str(&text).with_context(|| path.display().to_string())?;
    let bad = |what: &str| anyhow::anyhow!("{}: {what}", path.display());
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
    Ok(ProcessProfile {
        role: v["role"].as_str().ok_or_else(|| bad("role"))?.to_string(),
        id: v["id"].as_u64().ok_or_else(|| bad("id"))? as usize,
        pid: v["pid"].as_u64().unwrap_or(0) as u32,
        hops,
        events,
    })
}

/// Reads every profile file of a run folder (or of its `profile/` folder).
pub fn load_dir(run_dir: &Path) -> anyhow::Result<Vec<ProcessProfile>> {
    let dir = if run_dir.join(DIR).is_dir() {
        run_dir.join(DIR)
    } else {
        run_dir.to_path_buf()
    };
    let mut paths: Vec<PathBuf> = std::fs::read_dir(&dir)
        .map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension().is_some_and(|x| x == "json")
                && p.file_name().is_some_and(|n| n != "trace.json")
        })
        .collect();
    paths.sort();
    let mut out: Vec<ProcessProfile> = paths
        .iter()
        .map(|p| load_file(p))
        .collect::<anyhow::Result<_>>()?;
    if out.is_empty() {
        anyhow::bail!("{}: no profile files (<role>-<id>.json)", dir.display());
    }
    out.sort_by(|a, b| a.role.cmp(&b.role).then(a.id.cmp(&b.id)));
    Ok(out)
}

/// Percentiles of one histogram, µs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Summary {
    /// Samples.
    pub count: u64,
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
}

/// Percentiles of a histogram of ns, in µs.
pub fn summarize(h: &Histogram<u64>) -> Summary {
    let us = |v: u64| v as f64 / 1000.0;
    Summary {
        count: h.len(),
        p50: us(h.value_at_quantile(0.5)),
        p90: us(h.value_at_quantile(0.9)),
        p99: us(h.value_at_quantile(0.99)),
        max: us(h.max()),
    }
}

/// The merged histogram of `hop` over the processes of `role` (None: all).
pub fn merged(profiles: &[ProcessProfile], hop: Hop, role: Option<&str>) -> Histogram<u64> {
    let mut m = new_hist();
    for p in profiles.iter().filter(|p| role.is_none_or(|r| p.role == r)) {
        for (h, hist) in &p.hops {
            if *h == hop {
                m.add(hist).expect("same bounds");
            }
        }
    }
    m
}

/// The table `fgrl profile` prints: per hop, one row per process and, where a
/// role has several processes, one row for the role as a whole.
pub fn report(profiles: &[ProcessProfile]) -> String {
    let mut s = format!(
        "{:<20} {:<10} {:>9} {:>10} {:>10} {:>10} {:>10}\n",
        "hop", "process", "count", "p50 µs", "p90 µs", "p99 µs", "max µs"
    );
    let row = |s: &mut String, hop: Hop, who: &str, h: &Histogram<u64>| {
        let m = summarize(h);
        s.push_str(&format!(
            "{:<20} {:<10} {:>9} {:>10.1} {:>10.1} {:>10.1} {:>10.1}\n",
            hop.name(),
            who,
            m.count,
            m.p50,
            m.p90,
            m.p99,
            m.max
        ));
    };
    for &hop in &HOPS {
        let mut any = false;
        let mut roles: Vec<&str> = Vec::new();
        for p in profiles {
            if let Some((_, h)) = p.hops.iter().find(|(x, _)| *x == hop) {
                row(&mut s, hop, &p.label(), h);
                any = true;
                if !roles.contains(&p.role.as_str()) {
                    roles.push(&p.role);
                }
            }
        }
        for r in roles {
            if profiles
                .iter()
                .filter(|p| p.role == r && p.hops.iter().any(|(x, _)| *x == hop))
                .count()
                > 1
            {
                row(
                    &mut s,
                    hop,
                    &format!("{r} (all)"),
                    &merged(profiles, hop, Some(r)),
                );
            }
        }
        if !any {
            s.push_str(&format!(
                "{:<20} {:<10} {:>9}   (not recorded)\n",
                hop.name(),
                hop.recorder(),
                0
            ));
        }
    }
    s
}

/// The event windows as Chrome trace-event JSON (`{"traceEvents": [...]}`):
/// "X" events with `ts`/`dur` in µs from the earliest event, `pid` per
/// process, `tid` per link or thread, and "M" events naming them.
pub fn chrome_trace(profiles: &[ProcessProfile]) -> Value {
    let t0 = profiles
        .iter()
        .flat_map(|p| p.events.iter().map(|e| e.start_ns))
        .min()
        .unwrap_or(0);
    let mut ev = Vec::new();
    for (k, p) in profiles.iter().enumerate() {
        // Distinct even if a pid was reused or is unknown.
        let pid = if p.pid != 0 {
            p.pid as u64
        } else {
            k as u64 + 1
        };
        ev.push(
            json!({"name": "process_name", "ph": "M", "pid": pid, "tid": 0,
            "args": {"name": format!("{} {}", p.role, p.id)}}),
        );
        let mut tids: Vec<u32> = p.events.iter().map(|e| e.tid).collect();
        tids.sort_unstable();
        tids.dedup();
        for t in tids {
            let name = if p.role == "policy" {
                format!("sim{t} link")
            } else {
                format!("{} {}", p.role, p.id)
            };
            ev.push(
                json!({"name": "thread_name", "ph": "M", "pid": pid, "tid": t,
                "args": {"name": name}}),
            );
        }
        for e in &p.events {
            let name = HOPS.get(e.hop as usize).map_or("unknown", |h| h.name());
            ev.push(json!({
                "name": name,
                "cat": "fgrl",
                "ph": "X",
                "ts": (e.start_ns - t0) as f64 / 1000.0,
                "dur": e.dur_ns as f64 / 1000.0,
                "pid": pid,
                "tid": e.tid,
            }));
        }
    }
    json!({"traceEvents": ev, "displayTimeUnit": "ms"})
}

/// `fgrl profile RUN_DIR`: the table, and the trace written to `trace`
/// (default `RUN_DIR/profile/trace.json`); returns the table and the trace path.
pub fn profile_cmd(run_dir: &Path, trace: Option<&Path>) -> anyhow::Result<(String, PathBuf)> {
    let profiles = load_dir(run_dir)?;
    let table = report(&profiles);
    let path = trace.map_or_else(
        || {
            if run_dir.join(DIR).is_dir() {
                run_dir.join(DIR).join("trace.json")
            } else {
                run_dir.join("trace.json")
            }
        },
        Path::to_path_buf,
    );
    std::fs::write(&path, chrome_trace(&profiles).to_string())
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok((table, path))
}

/// Cost of one counter update with its clock read (ns), measured over `n` records.
pub fn record_cost_ns(n: u64) -> f64 {
    let mut p = Profiler::new("bench", 0, None);
    let t0 = std::time::Instant::now();
    let mut last = now_ns();
    for i in 0..n {
        let t = now_ns();
        p.record(Hop::SimStep, last, t, 0, i & 1);
        last = t;
    }
    std::hint::black_box(&p);
    t0.elapsed().as_nanos() as f64 / n as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn files_round_trip_and_feed_the_table_and_the_trace() {
        let dir = tempfile::tempdir().unwrap();
        let pdir = dir.path().join(DIR);
        let mut sim = Profiler::new("sim", 0, Some(pdir.clone()));
        let mut pol = Profiler::new("policy", 0, Some(pdir.clone()));
        for i in 1..=1000u64 {
            sim.record(
                Hop::RoundTrip,
                1_000_000 * i,
                1_000_000 * i + 100_000 + i,
                0,
                0,
            );
            sim.record(Hop::SimStep, 5_000_000 * i, 5_000_000 * i + 2_000, 0, 1);
            pol.record(Hop::SimToPolicy, 7 * i, 7 * i + 50_000, 1, 2);
        }
        sim.record(Hop::Batch, 0, 10, 0, 5); // unknown start: ignored
        assert!(sim.hist(Hop::Batch).is_empty());
        assert_eq!(sim.hist(Hop::RoundTrip).len(), 1000);
        sim.write();
        pol.write();
        let ps = load_dir(dir.path()).unwrap();
        assert_eq!(ps.len(), 2);
        assert_eq!(ps[0].label(), "policy-0");
        let rt = summarize(&merged(&ps, Hop::RoundTrip, None));
        assert_eq!(rt.count, 1000);
        assert!((rt.p50 - 100.5).abs() < 0.5, "{rt:?}");
        assert!((rt.max - 101.0).abs() < 0.2, "{rt:?}");
        // Events only from generation 1 on.
        assert_eq!(ps[1].events.len(), 1000);
        assert!(ps[1].events.iter().all(|e| e.hop == Hop::SimStep as u8));
        let table = report(&ps);
        for hop in HOPS {
            assert!(table.contains(hop.name()), "{table}");
        }
        assert!(table.contains("not recorded"));
        let (_, trace) = profile_cmd(dir.path(), None).unwrap();
        let v: Value = serde_json::from_str(&std::fs::read_to_string(trace).unwrap()).unwrap();
        let xs: Vec<&Value> = v["traceEvents"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|e| e["ph"] == "X")
            .collect();
        assert_eq!(xs.len(), 2000);
        assert!(xs.iter().all(|e| e["ts"].as_f64().unwrap() >= 0.0));
        assert!(xs
            .iter()
            .any(|e| e["name"] == "sim_to_policy" && e["dur"] == 50.0));
    }

    /// A restarted (or resumed) process adds to its predecessor's counts
    /// instead of replacing them; a simulator renamed before its first write
    /// writes under the new name.
    #[test]
    fn a_restarted_process_continues_the_counts_of_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let first = |n: u64| {
            let mut p = Profiler::new("policy", 0, Some(dir.path().to_path_buf()));
            for i in 1..=n {
                p.record(Hop::PolicyCompute, i, i + 1000, 0, 1);
            }
            p.write();
            p.write(); // writing twice does not count twice
            p
        };
        first(300);
        first(200);
        let p = load_file(&dir.path().join("policy-0.json")).unwrap();
        let h = &p
            .hops
            .iter()
            .find(|(h, _)| *h == Hop::PolicyCompute)
            .unwrap()
            .1;
        assert_eq!(h.len(), 500);
        assert_eq!(p.events.len(), 200, "the window is the latest process's");

        let mut sim = Profiler::new("sim", 2, Some(dir.path().to_path_buf()));
        sim.set_id(5);
        sim.record(Hop::SimStep, 1, 2, 0, 0);
        sim.write();
        sim.set_id(6); // too late: ignored
        sim.write();
        assert!(dir.path().join("sim-5.json").is_file());
        assert!(!dir.path().join("sim-2.json").exists() && !dir.path().join("sim-6.json").exists());
        // A damaged file is replaced, not fatal.
        std::fs::write(dir.path().join("trainer-0.json"), "{ not json").unwrap();
        let mut t = Profiler::new("trainer", 0, Some(dir.path().to_path_buf()));
        t.record(Hop::Batch, 1, 2, 0, 0);
        t.write();
        assert!(load_file(&dir.path().join("trainer-0.json")).is_ok());
    }

    #[test]
    fn the_window_is_bounded_and_recording_never_allocates_past_it() {
        let mut p = Profiler::new("sim", 0, None);
        let cap = p.events.capacity();
        for i in 1..(cap as u64 + 100) {
            p.record(Hop::SimStep, i, i + 1, 0, 1);
        }
        assert_eq!(p.events.len(), cap);
        assert_eq!(p.events.capacity(), cap);
        assert!(record_cost_ns(10_000) < 10_000.0);
    }
}
