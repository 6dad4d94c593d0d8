//! The `fgrl` binary: Ctrl-C saves and stops, resume continues, bad input is named.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn fgrl() -> Command {
    Command::new(env!("CARGO_BIN_EXE_fgrl"))
}

fn workspace() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap()
}

fn rows(metrics: &Path) -> Vec<String> {
    // Without the header and the wall-time columns, which differ run to run.
    let text = std::fs::read_to_string(metrics).unwrap_or_default();
    fgrl_runtime::metrics::without_timing(&text)
        .into_iter()
        .skip(1)
        .collect()
}

const SETS: &[&str] = &[
    "--set",
    "optimizer.population=16",
    "--set",
    "run.eval_episodes=8",
    "--set",
    "run.generations=40",
];

#[test]
fn ctrl_c_checkpoints_and_resume_finishes_identically() {
    let cfg = workspace().join("configs/clustering/fgnn.toml");
    let whole = tempfile::tempdir().unwrap();
    let st = fgrl()
        .arg("train")
        .arg(&cfg)
        .args(SETS)
        .arg("--out")
        .arg(whole.path().join("run"))
        .arg("--quiet")
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());

    let cut = tempfile::tempdir().unwrap();
    let dir = cut.path().join("run");
    let mut child = fgrl()
        .arg("train")
        .arg(&cfg)
        .args(SETS)
        .arg("--out")
        .arg(&dir)
        .arg("--quiet")
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while rows(&dir.join("metrics.csv")).len() < 3 {
        assert!(start.elapsed() < Duration::from_secs(120), "no progress");
        std::thread::sleep(Duration::from_millis(20));
    }
    let st = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    let code = child.wait().unwrap();
    let status = std::fs::read_to_string(dir.join("run.json")).unwrap();
    if status.contains("finished") {
        // The run was faster than the signal; nothing to resume.
        return;
    }
    assert_eq!(code.code(), Some(130), "exit status after Ctrl-C");
    assert!(status.contains("interrupted"), "{status}");
    let done = rows(&dir.join("metrics.csv")).len();
    assert!(done < 40);
    let st = fgrl()
        .arg("resume")
        .arg(&dir)
        .arg("--quiet")
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
    assert_eq!(
        rows(&dir.join("metrics.csv")),
        rows(&whole.path().join("run/metrics.csv")),
        "interrupted at {done} generations"
    );
    // Resumed again at its limit: it says which limit, runs nothing and
    // stays finished.
    let out = fgrl()
        .arg("resume")
        .arg(&dir)
        .arg("--quiet")
        .output()
        .unwrap();
    assert!(out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("already reached its limit run.generations"),
        "{err}"
    );
    let status = std::fs::read_to_string(dir.join("run.json")).unwrap();
    assert!(status.contains("finished"), "{status}");
    assert_eq!(
        rows(&dir.join("metrics.csv")),
        rows(&whole.path().join("run/metrics.csv"))
    );
}

#[test]
fn bad_input_names_the_file_and_field() {
    let cfg = workspace().join("configs/clustering/fgnn.toml");
    let out = fgrl()
        .arg("train")
        .arg(&cfg)
        .args(["--set", "model.hiden=3"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("fgnn.toml") && err.contains("hiden"), "{err}");

    let out = fgrl()
        .arg("train")
        .arg("configs/nope.toml")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("nope.toml"), "{err}");

    // An external environment cannot train in-process: refused before any run folder.
    let dir = tempfile::tempdir().unwrap();
    let out = fgrl()
        .arg("train")
        .arg(workspace().join("configs/external/rendezvous.toml"))
        .arg("--out")
        .arg(dir.path().join("ext"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("rendezvous.toml") && err.contains("fgrl launch"),
        "{err}"
    );
    assert!(!dir.path().join("ext").exists());

    // A malformed best.json is named by eval.
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let st = fgrl()
        .arg("train")
        .arg(&cfg)
        .args([
            "--set",
            "run.generations=1",
            "--set",
            "optimizer.population=4",
            "--set",
            "run.eval_episodes=2",
        ])
        .arg("--out")
        .arg(&run)
        .arg("--quiet")
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
    std::fs::write(
        run.join("best.json"),
        "{\"generation\": 0, \"params\": [[1.0]]}",
    )
    .unwrap();
    let out = fgrl().arg("eval").arg(&run).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("best.json"), "{err}");
    // Starting a second run in the same folder is refused.
    let out = fgrl()
        .arg("train")
        .arg(&cfg)
        .arg("--out")
        .arg(&run)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("already holds a run"),
        "{err}"
    );
}
