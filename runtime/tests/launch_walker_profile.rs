//! `fgrl launch` of the Walker FGNN launch config for a couple of generations
//! with a tiny population: same figures as in-process `fgrl train`, profile
//! files written by every process, `fgrl profile` reports every hop and writes
//! a Chrome trace (feature `mujoco`).
#![cfg(feature = "mujoco")]

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use serde_json::Value;

const FGRL: &str = env!("CARGO_BIN_EXE_fgrl");

fn config(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../configs")
        .join(name)
}

const TINY: &[&str] = &[
    "run.generations=2",
    "optimizer.population=4",
    "run.eval_episodes=2",
    "run.threads=1",
    "env.max_steps=30",
    "run.seed=3",
    "processes.sim.slots=2",
];

fn fgrl(sub: &str, cfg: &Path, out: &Path) -> Output {
    let mut c = Command::new(FGRL);
    c.arg(sub).arg(cfg).arg("--quiet").arg("--out").arg(out);
    for s in TINY {
        c.arg("--set").arg(s);
    }
    let o = c.stdin(Stdio::null()).output().unwrap();
    assert!(
        o.status.success(),
        "fgrl {sub}: {:?}\n{}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

/// metrics.csv without the wall-time columns.
fn figures(dir: &Path) -> Vec<String> {
    fgrl_runtime::metrics::without_timing(
        &std::fs::read_to_string(dir.join("metrics.csv")).unwrap(),
    )
}

#[test]
fn walker_launch_trains_like_train_and_profiles_every_hop() {
    let tmp = tempfile::tempdir().unwrap();
    let (l, t) = (tmp.path().join("launch"), tmp.path().join("train"));
    fgrl("launch", &config("launch/walker-fgnn.toml"), &l);
    fgrl("train", &config("walker.toml"), &t);
    let f = figures(&l);
    assert_eq!(f.len(), 3, "header + 2 generations");
    assert_eq!(f, figures(&t), "launch and train differ");
    assert!(std::fs::read_to_string(l.join("run.json"))
        .unwrap()
        .contains("finished"));

    // Every process wrote its counters.
    let names = ["policy-0", "sim-0", "sim-1", "trainer-0"];
    for n in names {
        let p = l.join("profile").join(format!("{n}.json"));
        let v: Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        assert_eq!(v["format"], fgrl_ipc::profiler::FORMAT, "{n}");
        assert!(!v["hops"].as_object().unwrap().is_empty(), "{n}: no hops");
    }
    let profiles = fgrl_runtime::profile::load_dir(&l).unwrap();
    assert_eq!(profiles.len(), 4);

    // The table names every hop of one machine, each recorded (the
    // cross-host hops exist only in `fgrl cluster` runs).
    let o = Command::new(FGRL).arg("profile").arg(&l).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let table = String::from_utf8_lossy(&o.stdout);
    for hop in fgrl_ipc::profiler::HOPS
        .into_iter()
        .filter(|h| !h.is_cross_host())
    {
        let row = table
            .lines()
            .find(|r| r.starts_with(hop.name()))
            .unwrap_or_else(|| panic!("{} missing:\n{table}", hop.name()));
        assert!(!row.contains("not recorded"), "{row}");
        let p50: f64 = row.split_whitespace().nth(3).unwrap().parse().unwrap();
        assert!(p50 > 0.0 && p50 < 60e6, "{row}");
    }
    assert!(table.contains("sim (all)"), "{table}");

    // The trace: valid JSON, X events with µs times, one pid per process.
    let trace = l.join("profile").join("trace.json");
    let v: Value = serde_json::from_str(&std::fs::read_to_string(trace).unwrap()).unwrap();
    let events = v["traceEvents"].as_array().unwrap();
    let xs: Vec<&Value> = events.iter().filter(|e| e["ph"] == "X").collect();
    assert!(!xs.is_empty());
    for e in &xs {
        assert!(e["ts"].as_f64().unwrap() >= 0.0 && e["dur"].as_f64().unwrap() >= 0.0);
        assert!(e["pid"].is_u64() && e["tid"].is_u64() && e["name"].is_string());
    }
    // One pid per process: every process with events in the window shows
    // under its own pid, no two share one. A simulator may have no event:
    // the window is generation 1, whose few jobs the other simulator can
    // take all of while this one is descheduled (seen on a loaded 2-core CI
    // machine), so the policy, the trainer and one simulator are the floor.
    let mut pids: Vec<u64> = xs.iter().map(|e| e["pid"].as_u64().unwrap()).collect();
    pids.sort_unstable();
    pids.dedup();
    let mut with_events: Vec<u64> = profiles
        .iter()
        .filter(|p| !p.events.is_empty())
        .map(|p| u64::from(p.pid))
        .collect();
    with_events.sort_unstable();
    let processes = with_events.len();
    with_events.dedup();
    assert_eq!(with_events.len(), processes, "two processes share a pid");
    assert_eq!(pids, with_events, "the trace's pids are not the processes'");
    for role in ["policy", "trainer", "sim"] {
        assert!(
            profiles
                .iter()
                .any(|p| p.role == role && !p.events.is_empty()),
            "no {role} event in the trace window"
        );
    }
    for hop in [
        "sim_to_policy",
        "policy_compute",
        "policy_to_sim",
        "sim_step",
        "round_trip",
    ] {
        assert!(xs.iter().any(|e| e["name"] == hop), "no {hop} event");
    }
    let named = events
        .iter()
        .filter(|e| e["ph"] == "M" && e["name"] == "process_name")
        .count();
    assert_eq!(named, 4);
}

#[test]
fn launch_configs_are_their_in_process_configs_plus_a_process_graph() {
    use fgrl_runtime::config::RunConfig;
    use fgrl_runtime::processes::ProcessGraph;
    for (launch, plain) in [
        ("launch/walker-fgnn.toml", "walker.toml"),
        ("launch/clustering-fgnn.toml", "clustering/fgnn.toml"),
    ] {
        let mut l = RunConfig::load(&config(launch), &[]).unwrap();
        let g = ProcessGraph::from_config(&l).unwrap();
        assert!(g.simulators >= 2 && g.slots >= 2, "{launch}: {g:?}");
        let p = RunConfig::load(&config(plain), &[]).unwrap();
        l.processes = None;
        // Relative paths resolve to the same files from either folder.
        let canon = |c: &RunConfig| {
            c.to_toml()
                .replace("launch/../", "")
                .replace("/launch/..", "")
        };
        assert_eq!(canon(&l), canon(&p), "{launch} drifted from {plain}");
    }
}

#[test]
fn bench_runtime_writes_every_figure() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("runtime.jsonl");
    let o = Command::new(FGRL)
        .args(["bench", "runtime", "--generations", "2", "--config"])
        .arg(config("launch/walker-fgnn.toml"))
        .arg("--out")
        .arg(&out)
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(&out).unwrap();
    let lines: Vec<Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let value = |name: &str| {
        lines
            .iter()
            .find(|l| l["bench"] == name)
            .unwrap_or_else(|| panic!("{name} missing:\n{text}"))["value"]
            .as_f64()
            .unwrap_or_else(|| panic!("{name} has no value"))
    };
    for name in [
        "runtime.raw_ping_pong_us.p50",
        "runtime.raw_ping_pong_us.p99",
        "runtime.sim_policy_sim_us.p50",
        "runtime.sim_policy_sim_us.p99",
        "runtime.transport_us.p50",
        "runtime.transport_us.p99",
        "runtime.profile.record_ns",
    ] {
        assert!(value(name) > 0.0, "{name}");
    }
    assert!(value("runtime.raw_ping_pong_us.p99") >= value("runtime.raw_ping_pong_us.p50"));
    assert!(value("runtime.sim_policy_sim_us.p99") >= value("runtime.sim_policy_sim_us.p50"));
    assert!(value("runtime.transport_us.p99") >= value("runtime.transport_us.p50"));
    // The transport is the round trip less the compute of the same batches.
    assert!(value("runtime.transport_us.p50") <= value("runtime.sim_policy_sim_us.p50"));
    let ratio = value("runtime.launch_over_train");
    assert!(ratio > 0.0 && ratio.is_finite(), "{ratio}");
    for l in &lines {
        assert!(l["unit"].is_string(), "{l}");
    }
}
