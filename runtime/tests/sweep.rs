//! `fgrl sweep`: a sweep stopped by SIGINT and run again skips its finished
//! cells, resumes the interrupted one and ends with every cell's figures equal
//! to uninterrupted runs'; a changed sweep file is refused, naming the change.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use fgrl_runtime::sweep::{CellStatus, SweepIndex};

fn fgrl() -> Command {
    Command::new(env!("CARGO_BIN_EXE_fgrl"))
}

fn workspace() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap()
}

fn rows(metrics: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(metrics).unwrap_or_default();
    fgrl_runtime::metrics::without_timing(&text)
}

/// Three cells run one at a time: two short, then one long enough to be
/// caught in the middle.
fn sweep_file(dir: &Path, sigma: &str) -> std::path::PathBuf {
    let base = workspace().join("configs/clustering/fgnn.toml");
    let text = format!(
        r#"
[sweep]
name = "t"
base = "{}"
seeds = [1]
parallel = 1
set = {{ optimizer.population = 16, run.eval_episodes = 8, run.episodes_per_candidate = 1, optimizer.sigma0 = {sigma} }}

[[variants]]
name = "ds"
set = {{ model.kind = "ds", run.generations = 4 }}
[[variants]]
name = "gnn"
set = {{ model.kind = "gnn", run.generations = 4 }}
[[variants]]
name = "fgnn"
set = {{ model.kind = "fgnn", run.generations = 150 }}
"#,
        base.display()
    );
    let path = dir.join("sweep.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// Runs `fgrl sweep FILE --out OUT --quiet` to its end.
fn sweep_quietly(file: &Path, out: &Path) -> std::process::ExitStatus {
    fgrl()
        .arg("sweep")
        .arg(file)
        .arg("--out")
        .arg(out)
        .arg("--quiet")
        .stderr(Stdio::null())
        .status()
        .unwrap()
}

fn index(dir: &Path) -> SweepIndex {
    SweepIndex::load(dir).unwrap()
}

#[test]
fn an_interrupted_sweep_resumes_to_the_figures_of_uninterrupted_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let file = sweep_file(tmp.path(), "0.25");
    let out = tmp.path().join("sweep");
    let mut child = fgrl()
        .arg("sweep")
        .arg(&file)
        .arg("--out")
        .arg(&out)
        .arg("--quiet")
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Wait until the two short cells are done and the long one is under way.
    let t0 = Instant::now();
    loop {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "the sweep did not get going"
        );
        if let Ok(ix) = SweepIndex::load(&out) {
            let c = &ix.cells;
            if c[0].status == CellStatus::Finished
                && c[1].status == CellStatus::Finished
                && c[2].generations_done >= 3
            {
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    // SAFETY: signalling our own child, which is alive (not yet waited for).
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let st = child.wait().unwrap();
    assert_eq!(st.code(), Some(130), "an interrupted sweep exits 130");
    let ix = index(&out);
    assert_eq!(ix.cells[2].status, CellStatus::Interrupted);
    let cut_at = ix.cells[2].generations_done;
    assert!(cut_at < 150);
    let short_rows: Vec<Vec<String>> = ix.cells[..2]
        .iter()
        .map(|c| rows(&out.join(&c.dir).join("metrics.csv")))
        .collect();
    let mtime = |c: &str| {
        std::fs::metadata(out.join(c).join("metrics.csv"))
            .unwrap()
            .modified()
            .unwrap()
    };
    let before = [mtime("ds-s1"), mtime("gnn-s1")];

    // Run again: the finished cells are not touched, the long one resumes.
    assert!(sweep_quietly(&file, &out).success());
    assert_eq!(
        before,
        [mtime("ds-s1"), mtime("gnn-s1")],
        "a finished cell ran again"
    );
    let ix = index(&out);
    assert!(ix.cells.iter().all(|c| c.status == CellStatus::Finished));
    assert_eq!(ix.cells[2].generations_done, 150);
    for (i, c) in ix.cells.iter().enumerate() {
        let got = rows(&out.join(&c.dir).join("metrics.csv"));
        if i < 2 {
            assert_eq!(got, short_rows[i]);
        }
        // The same cell as one uninterrupted `fgrl train`.
        let whole = tmp.path().join(format!("whole-{}", c.name));
        let cfg = out.join(&c.dir).join("config.toml");
        let st = fgrl()
            .arg("train")
            .arg(&cfg)
            .arg("--out")
            .arg(&whole)
            .arg("--quiet")
            .stderr(Stdio::null())
            .status()
            .unwrap();
        assert!(st.success());
        let gens: Vec<String> = got
            .iter()
            .skip(1)
            .map(|r| r.split(',').next().unwrap().to_string())
            .collect();
        let expect: Vec<String> = (0..gens.len()).map(|g| g.to_string()).collect();
        assert_eq!(gens, expect, "{}: a generation lost or repeated", c.name);
        assert_eq!(
            got,
            rows(&whole.join("metrics.csv")),
            "{} (cut at generation {cut_at}) differs from an uninterrupted run",
            c.name
        );
    }

    // A run with nothing left to run rewrites the index with the cells'
    // times as they were (from their metrics), not zeros.
    let seconds: Vec<f64> = index(&out).cells.iter().map(|c| c.seconds).collect();
    assert!(seconds.iter().all(|&s| s > 0.0), "{seconds:?}");
    assert!(sweep_quietly(&file, &out).success());
    let again: Vec<f64> = index(&out).cells.iter().map(|c| c.seconds).collect();
    // (The metrics hold each generation's time to the microsecond.)
    assert!(
        again
            .iter()
            .zip(&seconds)
            .all(|(a, b)| (a - b).abs() <= 1e-3 * b),
        "a finished sweep's index lost its times: {again:?} against {seconds:?}"
    );

    // A changed sweep file is refused, naming the cell and the key.
    let file = sweep_file(tmp.path(), "0.1");
    let o = fgrl()
        .arg("sweep")
        .arg(&file)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("cell ds-s1: optimizer.sigma0: was 0.25, now 0.1")
            && err.contains(&out.display().to_string()),
        "{err}"
    );
    // A cell dropped from the file is named too.
    let text = std::fs::read_to_string(sweep_file(tmp.path(), "0.25")).unwrap();
    let cut = text.split("[[variants]]\nname = \"fgnn\"").next().unwrap();
    std::fs::write(&file, cut).unwrap();
    let o = fgrl()
        .arg("sweep")
        .arg(&file)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains("cell fgnn-s1 is in the folder but not in the sweep file"),
        "{err}"
    );
}
