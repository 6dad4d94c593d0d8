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

use hdrhistogram::Histogram;
use serde_json::{json, Value};

use fgrl_ipc::profiler::{
    load_file, new_hist, slot_occupancy, Counter, Hop, ProcessProfile, Profiler, DIR, HOPS,
};
use fgrl_ipc::protocol::now_ns;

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
        .map(|p| load_file(p).map_err(anyhow::Error::from))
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
pub(crate) fn merged(profiles: &[ProcessProfile], hop: Hop, role: Option<&str>) -> Histogram<u64> {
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
    for p in profiles {
        if let Some(o) = slot_occupancy(&p.counts) {
            s.push_str(&format!(
                "{:<20} {:<10} {:>9.1} % of {} slot steps ran an episode\n",
                "slot occupancy",
                p.label(),
                100.0 * o,
                p.counts[Counter::SlotSteps as usize]
            ));
        }
    }
    s
}

/// The event windows as Chrome trace-event JSON (`{"traceEvents": [...]}`):
/// "X" events with `ts`/`dur` in µs from the earliest event, `pid` per
/// process, `tid` per link or thread, and "M" events naming them.
pub(crate) fn chrome_trace(profiles: &[ProcessProfile]) -> Value {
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

/// One worker host of an `fgrl cluster` run, summed over the batches of
/// the trainer's `profile/cluster.jsonl`.
#[derive(Clone, Debug, Default, PartialEq)]
pub(crate) struct HostProgress {
    /// The host's id (hex) as the trainer knows it.
    pub id: String,
    /// Its `--name`.
    pub name: String,
    /// Its slots when last seen.
    pub slots: u64,
    /// Batches it was admitted for.
    pub batches: u64,
    /// Parts it finished.
    pub parts: u64,
    /// Of those, parts whose candidates it rebuilt from the recipe.
    pub recipe_parts: u64,
    /// Bytes sent to it.
    pub bytes_to_host: u64,
    /// Bytes it sent the trainer.
    pub bytes_to_trainer: u64,
    /// The last generation it was admitted for, and that batch's phase.
    pub last_seen: (u64, String),
}

/// Per-host progress from the trainer's `cluster.jsonl` lines (one per
/// batch: generation, phase, and per admitted host its counters for that
/// batch), hosts in the order they first appear; malformed lines are
/// skipped (a trainer killed mid-write leaves half a line).
pub(crate) fn host_progress(jsonl: &str) -> Vec<HostProgress> {
    let mut hosts: Vec<HostProgress> = Vec::new();
    for batch in crate::cluster::traffic::parse(jsonl) {
        for h in batch.hosts {
            let i = match hosts.iter().position(|p| p.id == h.host) {
                Some(i) => i,
                None => {
                    hosts.push(HostProgress {
                        id: h.host.clone(),
                        ..HostProgress::default()
                    });
                    hosts.len() - 1
                }
            };
            let p = &mut hosts[i];
            p.name = h.name;
            p.slots = h.slots;
            p.batches += 1;
            p.parts += h.parts;
            p.recipe_parts += h.recipe_parts;
            p.bytes_to_host += h.bytes_to_host;
            p.bytes_to_trainer += h.bytes_to_trainer;
            p.last_seen = (batch.generation, batch.phase.clone());
        }
    }
    hosts
}

/// The hosts table `fgrl profile` adds for an `fgrl cluster` run.
pub(crate) fn hosts_table(hosts: &[HostProgress]) -> String {
    let total: u64 = hosts.iter().map(|h| h.parts).sum::<u64>().max(1);
    let mut s = format!(
        "\n{:<16} {:<12} {:>5} {:>7} {:>7} {:>6} {:>7} {:>12} {:>12} {:>10}\n",
        "host",
        "name",
        "slots",
        "batches",
        "parts",
        "share",
        "recipe",
        "KB to host",
        "KB back",
        "last seen"
    );
    for h in hosts {
        s.push_str(&format!(
            "{:<16} {:<12} {:>5} {:>7} {:>7} {:>5.1}% {:>7} {:>12.1} {:>12.1} {:>10}\n",
            h.id,
            h.name,
            h.slots,
            h.batches,
            h.parts,
            100.0 * h.parts as f64 / total as f64,
            h.recipe_parts,
            h.bytes_to_host as f64 / 1e3,
            h.bytes_to_trainer as f64 / 1e3,
            format!("{} {}", h.last_seen.1, h.last_seen.0)
        ));
    }
    s
}

/// `fgrl profile RUN_DIR`: the table, and the trace written to `trace`
/// (default `RUN_DIR/profile/trace.json`); returns the table and the trace path.
/// For an `fgrl cluster` run the table ends with one row per worker host
/// ([`host_progress`]).
pub fn profile_cmd(run_dir: &Path, trace: Option<&Path>) -> anyhow::Result<(String, PathBuf)> {
    let profiles = load_dir(run_dir)?;
    let mut table = report(&profiles);
    let traffic = run_dir
        .join(DIR)
        .join(crate::cluster::traffic::TRAFFIC_FILE);
    if let Ok(text) = std::fs::read_to_string(&traffic) {
        table += &hosts_table(&host_progress(&text));
    }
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
pub(crate) fn record_cost_ns(n: u64) -> f64 {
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
    #[test]
    fn host_progress_sums_each_hosts_batches() {
        let jsonl = concat!(
            r#"{"generation":0,"phase":"train","seconds":1.0,"hosts":[{"host":"00000000000000aa","name":"a","slots":8,"parts":3,"recipe_parts":1,"bytes_to_host":1000,"bytes_to_trainer":200}]}"#,
            "\n",
            r#"{"generation":0,"phase":"eval","seconds":0.5,"hosts":[{"host":"00000000000000aa","name":"a","slots":8,"parts":1,"recipe_parts":0,"bytes_to_host":100,"bytes_to_trainer":50},{"host":"00000000000000bb","name":"b","slots":4,"parts":2,"recipe_parts":2,"bytes_to_host":900,"bytes_to_trainer":70}]}"#,
            "\n",
            r#"{"generation":1,"phase":"train","seconds":1.0,"hosts":[{"host":"00000000000000bb","name":"b","slots":4,"parts":2,"recipe_parts":1,"bytes_to_host":800,"bytes_to_trainer":"#,
        );
        let hosts = host_progress(jsonl);
        assert_eq!(hosts.len(), 2, "{hosts:?}");
        let (a, b) = (&hosts[0], &hosts[1]);
        assert_eq!((a.name.as_str(), a.slots, a.batches), ("a", 8, 2));
        assert_eq!((a.parts, a.recipe_parts), (4, 1));
        assert_eq!((a.bytes_to_host, a.bytes_to_trainer), (1100, 250));
        assert_eq!(a.last_seen, (0, "eval".to_string()));
        // The half-written last line is skipped.
        assert_eq!((b.batches, b.parts, b.bytes_to_host), (1, 2, 900));
        let table = hosts_table(&hosts);
        let row_a = table
            .lines()
            .find(|l| l.starts_with("00000000000000aa"))
            .unwrap();
        assert!(row_a.contains(" 66.7% "), "{table}");
        assert!(row_a.ends_with("eval 0"), "{table}");
    }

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
        pol.count(Counter::SlotSteps, 800);
        pol.count(Counter::BusySlotSteps, 600);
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
        assert_eq!(ps[0].counts, [800, 600]);
        assert_eq!(ps[1].counts, [0, 0]);
        assert!(
            table.contains("75.0 % of 800 slot steps"),
            "the policy's slot occupancy: {table}"
        );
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
                p.count(Counter::SlotSteps, 2);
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
        assert_eq!(
            p.counts[Counter::SlotSteps as usize],
            1000,
            "counters add up too"
        );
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
    fn recording_a_hop_costs_less_than_a_microsecond() {
        assert!(record_cost_ns(10_000) < 10_000.0);
    }
}
