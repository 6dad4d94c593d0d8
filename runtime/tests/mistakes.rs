//! The common mistakes, walked through the `fgrl` binary: a missing file of
//! each kind, a folder that is not a run, a wrong key, a malformed file of
//! each kind. Each error says what the thing is, once; a `fgrl train` that
//! fails at set-up leaves no run folder.

use std::path::{Path, PathBuf};
use std::process::Command;

fn workspace() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap()
}

fn config(name: &str) -> PathBuf {
    workspace().join("configs").join(name)
}

/// Runs `fgrl ARGS`, expects it to fail, returns its stderr.
fn fails(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_fgrl"))
        .args(args)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(
        !out.status.success(),
        "fgrl {args:?} succeeded; stderr: {err}"
    );
    err
}

/// No clause of the error chain appears twice ("x: y: y").
fn said_once(err: &str) {
    let line = err.lines().find(|l| l.contains("error:")).unwrap_or(err);
    let parts: Vec<&str> = line.split(": ").map(str::trim).collect();
    for (i, p) in parts.iter().enumerate() {
        if p.len() >= 8 {
            assert!(
                !parts[i + 1..].contains(p),
                "`{p}` is said twice in: {line}"
            );
        }
    }
}

fn expect(args: &[&str], wanted: &str) {
    let err = fails(args);
    assert!(
        err.contains(wanted),
        "fgrl {args:?}\nwanted: {wanted}\ngot: {err}"
    );
    said_once(&err);
}

#[test]
fn said_once_catches_a_repeated_cause() {
    let r = std::panic::catch_unwind(|| {
        said_once("fgrl: error: cannot read x: No such file or directory (os error 2): No such file or directory (os error 2)")
    });
    assert!(r.is_err());
    said_once("fgrl: error: config file /x does not exist");
}

#[test]
fn folders_that_are_not_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let empty = tmp.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let e = empty.to_str().unwrap();
    let not_run = format!(
        "{e} is not a run folder (no config.toml); run folders are made by `fgrl train` and `fgrl launch`"
    );
    expect(&["eval", e], &not_run);
    expect(&["resume", e], &not_run);
    expect(&["launch", "--resume", e], &not_run);
    let gone = tmp.path().join("gone");
    let g = gone.to_str().unwrap();
    expect(
        &["eval", g],
        &format!("{g} is not a run folder (no config.toml)"),
    );

    // A run folder whose start never completed: a config and nothing else.
    let half = tmp.path().join("half");
    std::fs::create_dir(&half).unwrap();
    std::fs::copy(config("clustering/fgnn.toml"), half.join("config.toml")).unwrap();
    let h = half.to_str().unwrap();
    expect(
        &["resume", h],
        "checkpoint.msgpack: no checkpoint: the run never completed its start",
    );
    expect(
        &["eval", h],
        &format!("{h}: has no best.json yet: the run has not finished a generation"),
    );
    expect(
        &["report", e],
        &format!("{e} is not a run folder (no config.toml) nor a sweep folder"),
    );
}

#[test]
fn missing_and_malformed_configs_and_keys() {
    let tmp = tempfile::tempdir().unwrap();
    let none = tmp.path().join("none.toml");
    let n = none.to_str().unwrap();
    expect(&["train", n], &format!("config file {n} does not exist"));
    expect(&["launch", n], &format!("config file {n} does not exist"));
    // Flags of the other kind of start: limits need --resume, overrides
    // do not apply to it.
    let clustering = config("clustering/fgnn.toml");
    let c = clustering.to_str().unwrap();
    let e = tmp.path().to_str().unwrap();
    for cmd in ["launch", "cluster"] {
        expect(
            &[cmd, c, "--max-env-steps", "5"],
            "--generations, --max-env-steps and --max-train-env-steps apply to --resume",
        );
        expect(
            &[cmd, "--resume", e, "--set", "run.generations=5"],
            "--set and --seed do not apply to --resume",
        );
    }
    let sweep = tmp.path().join("sweep.toml");
    let s = sweep.to_str().unwrap();
    expect(&["sweep", s], &format!("sweep file {s} does not exist"));

    let clustering = config("clustering/fgnn.toml");
    let c = clustering.to_str().unwrap();
    let out = tmp.path().join("run");
    let o = out.to_str().unwrap();
    expect(
        &["train", c, "--set", "run.bogus=1", "--out", o],
        "run.bogus: unknown field `bogus`",
    );
    expect(
        &["train", c, "--set", "model.kind=xyz", "--out", o],
        "unknown variant `xyz`",
    );
    expect(
        &["train", c, "--set", "envbeta", "--out", o],
        "--set envbeta: expected key=value",
    );
    expect(
        &["train", c, "--set", "optimizer.initial_range=0", "--out", o],
        "optimizer.initial_range must be a positive number",
    );
    expect(
        &[
            "train",
            c,
            "--set",
            "optimizer.restart_tolerance=-0.5",
            "--out",
            o,
        ],
        "optimizer.restart_tolerance must be a number of at least 0",
    );
    let text = std::fs::read_to_string(&clustering).unwrap();
    let bad_key = tmp.path().join("bad-key.toml");
    std::fs::write(&bad_key, text.replacen("[run]", "[run]\nbogus = 1", 1)).unwrap();
    expect(
        &["train", bad_key.to_str().unwrap(), "--out", o],
        &format!(
            "config {}: run.bogus: unknown field `bogus`",
            bad_key.display()
        ),
    );
    let malformed = tmp.path().join("malformed.toml");
    std::fs::write(&malformed, "run = [\n").unwrap();
    expect(
        &["train", malformed.to_str().unwrap(), "--out", o],
        &format!("config {}: TOML parse error", malformed.display()),
    );
    assert!(!out.exists(), "a failed start left {o}");
}

#[test]
fn missing_and_malformed_model_graph_and_hierarchy_files() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let o = out.to_str().unwrap();
    let walker = config("walker.toml");
    let w = walker.to_str().unwrap();
    let clustering = config("clustering/fgnn.toml");
    let c = clustering.to_str().unwrap();

    let bad_xml = tmp.path().join("bad.xml");
    std::fs::write(&bad_xml, "<mujoco").unwrap();
    let bad_toml = tmp.path().join("bad.toml");
    std::fs::write(&bad_toml, "levels = [\n").unwrap();
    let bad_json = tmp.path().join("bad.json");
    std::fs::write(&bad_json, "{").unwrap();
    let set = |k: &str, v: &Path| format!("{k}={}", v.display());

    let cases: Vec<(&str, Vec<String>, String)> = vec![
        (
            w,
            vec![set("env.model_file", Path::new("/nonexistent.xml"))],
            "MuJoCo model file /nonexistent.xml does not exist".into(),
        ),
        (
            w,
            vec![set("env.model_file", &bad_xml)],
            format!("MuJoCo model file {}: ", bad_xml.display()),
        ),
        (
            w,
            vec![set("hierarchy.path", Path::new("/nonexistent-h.toml"))],
            "hierarchy file /nonexistent-h.toml does not exist".into(),
        ),
        (
            w,
            vec![set("hierarchy.path", &bad_toml)],
            format!("hierarchy file {}: TOML parse error", bad_toml.display()),
        ),
        (
            c,
            vec![set("env.graph_file", Path::new("/nonexistent-g.json"))],
            "graph file /nonexistent-g.json does not exist".into(),
        ),
        (
            c,
            vec![set("env.graph_file", &bad_json)],
            format!("graph file {}: ", bad_json.display()),
        ),
    ];
    for (cfg, sets, wanted) in cases {
        let mut args = vec!["train", cfg];
        for s in &sets {
            args.push("--set");
            args.push(s);
        }
        args.extend(["--out", o]);
        expect(&args, &wanted);
        assert!(!out.exists(), "fgrl {args:?} left the run folder {o}");
    }
}

/// A launched run whose trainer fails at set-up (a missing model file)
/// leaves a run folder that says why: `run.json` with status `failed`.
#[test]
fn a_launch_that_fails_at_set_up_says_why_in_its_run_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let cfg = config("launch/walker-fgnn.toml");
    let err = fails(&[
        "launch",
        cfg.to_str().unwrap(),
        "--quiet",
        "--set",
        "env.model_file=/nonexistent.xml",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        err.contains("MuJoCo model file /nonexistent.xml does not exist"),
        "{err}"
    );
    let status = std::fs::read_to_string(out.join("run.json")).unwrap();
    assert!(status.contains("\"status\": \"failed\""), "{status}");
    // The error of the process that failed first (trainer, policy or a
    // simulator: each builds the environment) is above, in stderr.
    assert!(status.contains("failed (its error is above)"), "{status}");
    assert!(!out.join("checkpoint.msgpack").exists());
}
