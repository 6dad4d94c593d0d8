//! `fgrl report` on fixture folders: the table's medians, minima and maxima
//! are the ones computed by hand, and every figure is written as a non-empty
//! SVG carrying its axis labels and a PNG.

use std::path::Path;

use fgrl_runtime::config::RunConfig;
use fgrl_runtime::metrics::header;
use fgrl_runtime::report::report;
use fgrl_runtime::sweep::{CellEntry, CellStatus, SweepIndex};

fn workspace() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap()
}

/// A metrics.csv of `levels` levels from per-generation NMI, success and top return.
fn metrics(levels: usize, nmi: &[f64], success: &[f64], top: &[f64], steps_per_gen: u64) -> String {
    let mut s = header(levels) + "\n";
    let mut running = Vec::new();
    for g in 0..nmi.len() {
        running.push(success[g]);
        let tail = &running[running.len().saturating_sub(20)..];
        let r20 = tail.iter().sum::<f64>() / tail.len() as f64;
        let mut row = vec![
            g.to_string(),
            steps_per_gen.to_string(),
            steps_per_gen.to_string(),
            "0.5".into(),
            "0.1".into(),
            "0.3".into(),
            "0.05".into(),
            "0.05".into(),
        ];
        for l in 0..levels {
            let ret = if l + 1 == levels {
                top[g]
            } else {
                top[g] + 1.0
            };
            row.extend([
                format!("{ret}"),
                format!("{ret}"),
                format!("{ret}"),
                "0.25".into(),
            ]);
        }
        row.extend([
            format!("{}", success[g]),
            format!("{}", nmi[g]),
            format!("{r20}"),
            format!("{}", steps_per_gen * (g as u64 + 1)),
        ]);
        s += &(row.join(",") + "\n");
    }
    s
}

/// The text of every `<text>` element of an SVG, trimmed.
fn svg_texts(svg: &str) -> Vec<String> {
    svg.split("<text")
        .skip(1)
        .filter_map(|t| {
            let body = &t[t.find('>')? + 1..];
            Some(body[..body.find("</text>")?].trim().to_string())
        })
        .collect()
}

/// The index entry of FGNN at β = 4, seed `seed`, `gens` generations of
/// 1,000 steps.
fn fgnn_beta4_cell(seed: u64, gens: usize, status: CellStatus, seconds: f64) -> CellEntry {
    let name = format!("fgnn-beta4-s{seed}");
    CellEntry {
        name: name.clone(),
        group: "fgnn-beta4".into(),
        dir: name,
        variant: Some("fgnn".into()),
        values: vec![("env.beta".into(), "4".into())],
        seed,
        status,
        generations_done: gens as u64,
        env_steps_done: 1000 * gens as u64,
        seconds,
        error: None,
    }
}

fn run_folder(dir: &Path, config: &RunConfig, metrics_text: &str) {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join("config.toml"), config.to_toml()).unwrap();
    std::fs::write(dir.join("metrics.csv"), metrics_text).unwrap();
}

#[test]
fn a_sweep_report_has_the_known_table_and_labelled_figures() {
    let tmp = tempfile::tempdir().unwrap();
    let sweep = tmp.path().join("sweep");
    let base = workspace().join("configs/clustering/fgnn.toml");
    let gens = 25;
    // Three seeds of FGNN at (4, 10): NMI 0.04 g, 0.02 g and 1 − 0.04 g, so
    // the across-seed median is 0.04 g up to g = 12, then 1 − 0.04 g up to
    // g = 16, then 0.02 g: minimum 0 (g = 0), maximum 0.48 (g = 12, 13, 24).
    let curves: [fn(f64) -> f64; 3] = [|g| 0.04 * g, |g| 0.02 * g, |g| 1.0 - 0.04 * g];
    let mut cells = Vec::new();
    for (k, f) in curves.iter().enumerate() {
        let seed = k as u64 + 1;
        let cfg =
            RunConfig::load(&base, &["env.beta=4".into(), format!("run.seed={seed}")]).unwrap();
        let nmi: Vec<f64> = (0..gens).map(|g| f(g as f64)).collect();
        // Seed 1 succeeds at every evaluation: solved at generation 19.
        let success = vec![if seed == 1 { 1.0 } else { 0.0 }; gens];
        let name = format!("fgnn-beta4-s{seed}");
        run_folder(
            &sweep.join(&name),
            &cfg,
            &metrics(3, &nmi, &success, &vec![0.0; gens], 1000),
        );
        cells.push(fgnn_beta4_cell(seed, gens, CellStatus::Finished, 12.5));
    }
    // One DS seed at (2, 10) that ran 10 generations.
    let cfg = RunConfig::load(&base, &["model.kind=ds".into()]).unwrap();
    let nmi: Vec<f64> = (0..10).map(|g| 0.1 * g as f64).collect();
    run_folder(
        &sweep.join("ds-beta2-s1"),
        &cfg,
        &metrics(1, &nmi, &[0.0; 10], &[0.0; 10], 500),
    );
    cells.push(CellEntry {
        name: "ds-beta2-s1".into(),
        group: "ds-beta2".into(),
        dir: "ds-beta2-s1".into(),
        variant: Some("ds".into()),
        values: vec![("env.beta".into(), "2".into())],
        seed: 1,
        status: CellStatus::Interrupted,
        generations_done: 10,
        env_steps_done: 5000,
        seconds: 5.0,
        error: None,
    });
    let index = SweepIndex {
        name: "fixture".into(),
        reference: Some("clustering".into()),
        axes: vec!["env.beta".into()],
        cells,
    };
    std::fs::write(
        sweep.join("index.json"),
        serde_json::to_vec(&index).unwrap(),
    )
    .unwrap();

    let out = report(&sweep).unwrap();
    let csv = std::fs::read_to_string(out.dir.join("table.csv")).unwrap();
    let mut lines = csv.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let rows: Vec<Vec<String>> = lines
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect();
    let get = |row: &[String], col: &str| -> String {
        row[head.iter().position(|h| *h == col).unwrap()].clone()
    };
    let num = |row: &[String], col: &str| -> f64 { get(row, col).parse().unwrap() };
    assert_eq!(rows.len(), 2);
    let fgnn = &rows[0];
    assert_eq!(get(fgnn, "model"), "\"FGNN\"");
    assert_eq!(num(fgnn, "beta"), 4.0);
    assert_eq!(num(fgnn, "seeds"), 3.0);
    assert_eq!(num(fgnn, "solved"), 1.0);
    assert_eq!(num(fgnn, "solved_at_median"), 19.0);
    assert!((num(fgnn, "nmi_min") - 0.0).abs() < 1e-9);
    assert!((num(fgnn, "nmi_max") - 0.48).abs() < 1e-9, "{fgnn:?}");
    assert!((num(fgnn, "final_nmi_median") - 0.48).abs() < 1e-9);
    // The seeds end (g = 24) at 0.96, 0.48 and 0.04.
    assert!((num(fgnn, "seed_final_nmi_min") - 0.04).abs() < 1e-9);
    assert!((num(fgnn, "seed_final_nmi_max") - 0.96).abs() < 1e-9);
    assert!((num(fgnn, "final_success") - 1.0 / 3.0).abs() < 1e-9);
    // The paper's values for FGNN at (4, 10) stand beside ours.
    assert_eq!(num(fgnn, "paper_nmi_min"), 0.10);
    assert_eq!(num(fgnn, "paper_nmi_max"), 1.00);
    assert_eq!(num(fgnn, "generations"), 25.0);
    assert_eq!(num(fgnn, "env_steps"), 25_000.0);
    let ds = &rows[1];
    assert_eq!(get(ds, "model"), "\"DS\"");
    assert!((num(ds, "nmi_max") - 0.9).abs() < 1e-9);
    assert!((num(ds, "seed_final_nmi_min") - 0.9).abs() < 1e-9);
    assert_eq!(num(ds, "solved"), 0.0);
    let md = std::fs::read_to_string(out.dir.join("table.md")).unwrap();
    assert!(
        md.contains("| fgnn-beta4 | FGNN | 4 | 10 | 1/3 | 19 |"),
        "{md}"
    );
    assert!(
        md.contains("(0.00, 0.48) | (0.04, 0.96) | (0.10, 1.00)"),
        "{md}"
    );

    for stem in [
        "nmi_vs_generation",
        "nmi_vs_steps",
        "success_vs_generation",
        "success_vs_steps",
    ] {
        let svg = std::fs::read_to_string(out.dir.join(format!("{stem}.svg"))).unwrap();
        let x = if stem.ends_with("generation") {
            "generation"
        } else {
            "environment steps"
        };
        let y = if stem.starts_with("nmi") {
            "median NMI"
        } else {
            "evaluation success"
        };
        let texts = svg_texts(&svg);
        assert!(
            texts.iter().any(|t| t == x) && texts.iter().any(|t| t == y),
            "{stem}: axis labels missing from {texts:?}"
        );
        assert!(
            svg.contains("fgnn-beta4 (3 seeds)"),
            "{stem}: panel title missing"
        );
        let png = std::fs::read(out.dir.join(format!("{stem}.png"))).unwrap();
        assert!(
            png.len() > 5_000 && png.starts_with(b"\x89PNG\r\n\x1a\n"),
            "{stem}.png"
        );
    }
    let html = std::fs::read_to_string(out.dir.join("index.html")).unwrap();
    assert!(html.contains("<img src=\"nmi_vs_generation.svg\"") && html.contains("fgnn-beta4"));
    assert!(
        !html.contains("http://") && !html.contains("https://"),
        "the page needs no network"
    );
}

#[test]
fn a_locomotion_run_report_has_returns_beside_the_papers_maximum() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("walker-s1");
    let cfg = RunConfig::load(&workspace().join("configs/walker.toml"), &[]).unwrap();
    let top = [100.0, 900.0, 1500.0, 1200.0];
    run_folder(
        &run,
        &cfg,
        &metrics(3, &[f64::NAN; 4], &[f64::NAN; 4], &top, 50_000),
    );
    let out = report(&run).unwrap();
    let csv = std::fs::read_to_string(out.dir.join("table.csv")).unwrap();
    let row = csv.lines().nth(1).unwrap();
    assert!(
        // One seed, one evaluation per step bin: the seed-mean curve's
        // maximum is the best evaluation.
        row.starts_with("walker-s1,walker_7_main,\"FGNN\",1,925,925,1500,1500,1500,2817,"),
        "{row}"
    );
    let svg = std::fs::read_to_string(out.dir.join("return_normalised_vs_steps.svg")).unwrap();
    let texts = svg_texts(&svg);
    assert!(
        texts
            .iter()
            .any(|t| t == "return / paper's maximum" || t == "return / paper&apos;s maximum"),
        "normalised axis label missing from {texts:?}"
    );
    // A folder that is neither a run nor a sweep is named as such.
    let e = report(tmp.path()).unwrap_err().to_string();
    assert!(
        e.contains("is not a run folder") && e.contains("fgrl train"),
        "{e}"
    );
}

/// A sweep of agents with different depths (Walker's three levels, Hopper's
/// two): the second level's intrinsic reward exists only for Walker, and the
/// report is written for both (it panicked on the missing column).
#[test]
fn a_sweep_of_agents_with_different_depths_is_reported() {
    let tmp = tempfile::tempdir().unwrap();
    let sweep = tmp.path().join("sweep");
    let mut cells = Vec::new();
    for (name, file, levels) in [("walker", "walker.toml", 3), ("hopper", "hopper.toml", 2)] {
        let cfg = RunConfig::load(&workspace().join("configs").join(file), &[]).unwrap();
        let dir = format!("{name}-s1");
        let top = [100.0, 400.0, 800.0];
        run_folder(
            &sweep.join(&dir),
            &cfg,
            &metrics(levels, &[f64::NAN; 3], &[f64::NAN; 3], &top, 10_000),
        );
        cells.push(CellEntry {
            name: dir.clone(),
            group: name.into(),
            dir,
            variant: Some(name.into()),
            values: vec![],
            seed: 1,
            status: CellStatus::Running,
            generations_done: 3,
            env_steps_done: 30_000,
            seconds: 1.0,
            error: None,
        });
    }
    let index = SweepIndex {
        name: "depths".into(),
        reference: Some("mujoco".into()),
        axes: vec![],
        cells,
    };
    std::fs::write(
        sweep.join("index.json"),
        serde_json::to_vec(&index).unwrap(),
    )
    .unwrap();
    let out = report(&sweep).unwrap();
    let table = std::fs::read_to_string(out.dir.join("table.md")).unwrap();
    assert!(
        table.contains("walker") && table.contains("hopper"),
        "{table}"
    );
    let svg = std::fs::read_to_string(out.dir.join("return_vs_steps.svg")).unwrap();
    assert!(!svg.is_empty());
}

/// A sweep folder of FGNN at (4, 10) holding `seeds` (seed, generations),
/// NMI 0.01 g (seed 1) or 0.02 g (others), seed 1 succeeding throughout.
fn session(dir: &Path, seeds: &[(u64, usize)], overrides: &[&str]) {
    let base = workspace().join("configs/clustering/fgnn.toml");
    let mut cells = Vec::new();
    for &(seed, gens) in seeds {
        let mut sets = vec!["env.beta=4".to_string(), format!("run.seed={seed}")];
        sets.extend(overrides.iter().map(|s| s.to_string()));
        let cfg = RunConfig::load(&base, &sets).unwrap();
        let slope = if seed == 1 { 0.01 } else { 0.02 };
        let nmi: Vec<f64> = (0..gens).map(|g| slope * g as f64).collect();
        let success = vec![if seed == 1 { 1.0 } else { 0.0 }; gens];
        let name = format!("fgnn-beta4-s{seed}");
        run_folder(
            &dir.join(&name),
            &cfg,
            &metrics(3, &nmi, &success, &vec![0.0; gens], 1000),
        );
        cells.push(fgnn_beta4_cell(seed, gens, CellStatus::Running, 1.0));
    }
    let index = SweepIndex {
        name: "fixture".into(),
        reference: None,
        axes: vec!["env.beta".into()],
        cells,
    };
    std::fs::write(dir.join("index.json"), serde_json::to_vec(&index).unwrap()).unwrap();
}

fn table_rows(csv: &Path) -> Vec<std::collections::BTreeMap<String, String>> {
    let text = std::fs::read_to_string(csv).unwrap();
    let mut lines = text.lines();
    let head: Vec<String> = lines.next().unwrap().split(',').map(String::from).collect();
    lines
        .map(|l| {
            head.iter()
                .cloned()
                .zip(l.split(',').map(String::from))
                .collect()
        })
        .collect()
}

#[test]
fn sessions_of_one_sweep_make_one_table_and_kept_runs_remake_it() {
    use fgrl_runtime::report::{report_all_to, ReportError};
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    // Session a ran seed 1 to 30 generations; session b ran seed 1 again
    // only to 10 and seed 2 to 20.
    session(&a, &[(1, 30)], &[]);
    session(&b, &[(1, 10), (2, 20)], &[]);
    let out = tmp.path().join("out");
    report_all_to(&[a.clone(), b.clone()], &out, true).unwrap();
    let rows = table_rows(&out.join("table.csv"));
    assert_eq!(rows.len(), 1, "{rows:?}");
    let r = &rows[0];
    assert_eq!(r["seeds"], "2");
    assert_eq!(r["solved"], "1");
    // Seed 1 from session a (30 generations, not b's 10).
    assert_eq!(r["generations"], "30", "{r:?}");
    // Median of 0.01 g and 0.02 g up to g = 19, then seed 1 alone: its
    // largest value is at g = 29 (0.29), above 0.015 * 19.
    let max: f64 = r["nmi_max"].parse().unwrap();
    assert!((max - 0.29).abs() < 1e-9, "{r:?}");

    // The kept runs are a folder fgrl report reads, with the same table,
    // the running cells marked stopped.
    let kept = out.join("runs");
    let index = SweepIndex::load(&kept).unwrap();
    let names: Vec<_> = index.cells.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, ["fgnn-beta4-s1", "fgnn-beta4-s2"]);
    assert_eq!(index.cells[0].generations_done, 30);
    assert!(index
        .cells
        .iter()
        .all(|c| c.status == CellStatus::Interrupted));
    for f in ["config.toml", "metrics.csv"] {
        assert_eq!(
            std::fs::read(kept.join("fgnn-beta4-s1").join(f)).unwrap(),
            std::fs::read(a.join("fgnn-beta4-s1").join(f)).unwrap()
        );
    }
    let again = tmp.path().join("again");
    report_all_to(std::slice::from_ref(&kept), &again, false).unwrap();
    assert_eq!(
        std::fs::read(again.join("table.csv")).unwrap(),
        std::fs::read(out.join("table.csv")).unwrap()
    );
    // A report merged with its own kept runs, written over them, keeps them.
    report_all_to(&[kept.clone(), b.clone()], &out, true).unwrap();
    assert_eq!(SweepIndex::load(&kept).unwrap().cells.len(), 2);
    assert_eq!(table_rows(&out.join("table.csv"))[0]["generations"], "30");

    // A run of the same name with another model is not the same cell.
    let c = tmp.path().join("c");
    session(&c, &[(2, 20)], &["optimizer.sigma0=0.5"]);
    let err = report_all_to(&[a, b.clone(), c.clone()], &tmp.path().join("x"), false).unwrap_err();
    assert!(matches!(err, ReportError::Mismatch { .. }), "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains(&b.join("fgnn-beta4-s2").display().to_string())
            && msg.contains(&c.join("fgnn-beta4-s2").display().to_string())
            && msg.contains("optimizer"),
        "{msg}"
    );
}
