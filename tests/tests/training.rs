//! End-to-end training in one process: determinism and exact resume.

mod common;

use std::sync::atomic::{AtomicBool, Ordering};

use fgrl_runtime::train::{files, Experiment};

const SMALL: &[&str] = &[
    "run.generations=6",
    "optimizer.population=16",
    "run.eval_episodes=8",
    "run.seed=3",
];

#[test]
fn same_seed_gives_the_same_metrics_twice() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    for dir in [&a, &b] {
        let mut exp = Experiment::create(
            common::config("configs/clustering/fgnn.toml", SMALL),
            dir.path(),
        )
        .unwrap();
        assert!(exp.run(&AtomicBool::new(false), |_| {}).unwrap());
    }
    let ra = common::deterministic_rows(&a.path().join(files::METRICS));
    let rb = common::deterministic_rows(&b.path().join(files::METRICS));
    assert_eq!(ra.len(), 6);
    assert_eq!(ra, rb);
    // A different seed gives different figures.
    let c = tempfile::tempdir().unwrap();
    let mut o = SMALL.to_vec();
    o.push("run.seed=4");
    let mut exp =
        Experiment::create(common::config("configs/clustering/fgnn.toml", &o), c.path()).unwrap();
    exp.run(&AtomicBool::new(false), |_| {}).unwrap();
    assert_ne!(
        common::deterministic_rows(&c.path().join(files::METRICS)),
        ra
    );
}

#[test]
fn interrupted_run_resumes_without_losing_or_repeating_a_generation() {
    // With a restart every second generation (nothing counts as progress),
    // the cut falls between a restart's generations.
    let restarts = [
        "optimizer.restart_patience=1",
        "optimizer.restart_tolerance=1e9",
    ];
    for (model, extra) in [("fgnn", &[][..]), ("gnn", &[]), ("fgnn", &restarts)] {
        let cfg = format!("configs/clustering/{model}.toml");
        let overrides = [SMALL, extra].concat();
        let whole = tempfile::tempdir().unwrap();
        let mut exp = Experiment::create(common::config(&cfg, &overrides), whole.path()).unwrap();
        exp.run(&AtomicBool::new(false), |_| {}).unwrap();
        if !extra.is_empty() {
            let table =
                fgrl_runtime::metrics::MetricsTable::read(&whole.path().join(files::METRICS))
                    .unwrap();
            let sigma0 = common::config(&cfg, &overrides).optimizer.sigma0;
            let sigmas = table.column("sigma_l0").unwrap();
            let reset: Vec<bool> = sigmas.iter().map(|&s| s == sigma0).collect();
            assert_eq!(reset, [false, true, false, true, false, true], "{sigmas:?}");
        }

        let cut = tempfile::tempdir().unwrap();
        let stop = AtomicBool::new(false);
        let mut exp = Experiment::create(common::config(&cfg, &overrides), cut.path()).unwrap();
        let finished = exp
            .run(&stop, |r| {
                if r.generation == 2 {
                    stop.store(true, Ordering::SeqCst);
                }
            })
            .unwrap();
        assert!(!finished);
        assert_eq!(exp.generation(), 3);
        drop(exp);
        let status = std::fs::read_to_string(cut.path().join(files::STATUS)).unwrap();
        assert!(status.contains("interrupted"), "{status}");

        let mut exp = Experiment::resume(cut.path(), None).unwrap();
        assert_eq!(exp.generation(), 3);
        assert!(exp.run(&AtomicBool::new(false), |_| {}).unwrap());
        let a = common::deterministic_rows(&whole.path().join(files::METRICS));
        let b = common::deterministic_rows(&cut.path().join(files::METRICS));
        let gens: Vec<&str> = b.iter().map(|r| r[0].as_str()).collect();
        assert_eq!(gens, ["0", "1", "2", "3", "4", "5"], "{model}");
        assert_eq!(
            a, b,
            "{model}: resumed run differs from the uninterrupted one"
        );
    }
}

#[test]
fn rows_written_after_the_checkpoint_are_redone_identically() {
    // A crash between the metrics row and the next checkpoint leaves rows
    // past the checkpoint; resume drops them and recomputes them identically.
    let whole = tempfile::tempdir().unwrap();
    let mut o = SMALL.to_vec();
    o.push("run.checkpoint_every=4");
    let mut exp = Experiment::create(
        common::config("configs/clustering/fgnn.toml", &o),
        whole.path(),
    )
    .unwrap();
    exp.run(&AtomicBool::new(false), |_| {}).unwrap();

    let crashed = tempfile::tempdir().unwrap();
    let mut exp = Experiment::create(
        common::config("configs/clustering/fgnn.toml", &o),
        crashed.path(),
    )
    .unwrap();
    for _ in 0..6 {
        exp.step_generation().unwrap();
    }
    // Simulated crash: no final checkpoint; the last one is after generation 4.
    drop(exp);
    let before = common::deterministic_rows(&crashed.path().join(files::METRICS));
    assert_eq!(before.len(), 6);
    let mut exp = Experiment::resume(crashed.path(), None).unwrap();
    assert_eq!(exp.generation(), 4);
    exp.run(&AtomicBool::new(false), |_| {}).unwrap();
    assert_eq!(
        common::deterministic_rows(&crashed.path().join(files::METRICS)),
        common::deterministic_rows(&whole.path().join(files::METRICS))
    );
}

#[test]
fn every_model_trains_a_few_generations() {
    for model in ["fgnn", "fds", "gnn", "ds", "mlp"] {
        let dir = tempfile::tempdir().unwrap();
        let cfg = common::config(
            &format!("configs/clustering/{model}.toml"),
            &[
                "run.generations=2",
                "optimizer.population=8",
                "run.eval_episodes=4",
            ],
        );
        let mut exp = Experiment::create(cfg, dir.path()).unwrap();
        let mut recs = Vec::new();
        exp.run(&AtomicBool::new(false), |r| recs.push(r.clone()))
            .unwrap();
        assert_eq!(recs.len(), 2, "{model}");
        assert!(
            recs.iter()
                .all(|r| r.train_env_steps > 0 && r.eval_return.iter().all(|v| v.is_finite())),
            "{model}"
        );
        let best = fgrl_runtime::train::load_best(dir.path()).unwrap();
        assert_eq!(best.params.len(), exp.policy().num_levels(), "{model}");
    }
}

/// A run of SMALL without a step budget: its deterministic rows, and its
/// total and cumulative training steps after each generation.
fn unbounded_run() -> (Vec<Vec<String>>, Vec<u64>, Vec<u64>) {
    let whole = tempfile::tempdir().unwrap();
    let mut exp = Experiment::create(
        common::config("configs/clustering/fgnn.toml", SMALL),
        whole.path(),
    )
    .unwrap();
    assert!(exp.run(&AtomicBool::new(false), |_| {}).unwrap());
    let path = whole.path().join(files::METRICS);
    let metrics = fgrl_runtime::metrics::MetricsTable::read(&path).unwrap();
    let totals = metrics.column("total_env_steps").unwrap();
    let cumulative_train = metrics
        .column("train_env_steps")
        .unwrap()
        .iter()
        .scan(0.0, |sum, s| {
            *sum += s;
            Some(*sum)
        })
        .collect::<Vec<f64>>();
    let as_u64 = |v: Vec<f64>| v.into_iter().map(|x| x as u64).collect();
    (
        common::deterministic_rows(&path),
        as_u64(totals),
        as_u64(cumulative_train),
    )
}

/// A run of SMALL with `key = budget` and a generation limit it never
/// reaches: the generations it ran and their deterministic rows (it must
/// have finished).
fn budget_run(key: &str, budget: u64) -> (u64, Vec<Vec<String>>) {
    let (generations, cut) = budget_run_folder(key, budget);
    (
        generations,
        common::deterministic_rows(&cut.path().join(files::METRICS)),
    )
}

/// [`budget_run`]'s run: the generations it ran and its folder.
fn budget_run_folder(key: &str, budget: u64) -> (u64, tempfile::TempDir) {
    let cut = tempfile::tempdir().unwrap();
    let b = format!("{key}={budget}");
    let mut o = SMALL.to_vec();
    o.extend([b.as_str(), "run.generations=1000"]);
    let mut exp = Experiment::create(
        common::config("configs/clustering/fgnn.toml", &o),
        cut.path(),
    )
    .unwrap();
    assert!(exp.run(&AtomicBool::new(false), |_| {}).unwrap());
    let status = std::fs::read_to_string(cut.path().join(files::STATUS)).unwrap();
    assert!(status.contains("finished"), "{status}");
    (exp.generation(), cut)
}

/// Runs [`budget_run`] for each `(budget, last)`: it must stop after
/// generation `last` with the unbounded run's rows up to it.
fn assert_budget_stops(key: &str, cases: &[(u64, usize)], rows: &[Vec<String>]) {
    for &(budget, last) in cases {
        let (generations, got) = budget_run(key, budget);
        assert_eq!(generations, last as u64 + 1, "{key} {budget}");
        assert_eq!(got, rows[..=last], "{key} {budget}");
    }
}

/// `run.max_env_steps`: the run stops after the first generation whose total
/// reaches the budget, and the generations it ran are those of an unbounded
/// run (the episodes run ahead for a generation that never comes are unused).
#[test]
fn step_budget_stops_after_the_first_generation_that_reaches_it() {
    let (rows, totals, _) = unbounded_run();
    let (_, dir) = budget_run_folder("run.max_env_steps", totals[1]);
    let exp = Experiment::resume(dir.path(), None).unwrap();
    assert_eq!(exp.limit_reached(), Some("run.max_env_steps"));
    drop(exp);
    // A budget one step past generation 2's total ends with generation 3;
    // generation 3's exact total ends there too.
    assert_budget_stops(
        "run.max_env_steps",
        &[(totals[2] + 1, 3), (totals[3], 3), (totals[0], 0)],
        &rows,
    );
    // Without a generation limit the budget alone bounds the run.
    let only = tempfile::tempdir().unwrap();
    let mut cfg = common::config("configs/clustering/fgnn.toml", SMALL);
    cfg.run.generations = None;
    cfg.run.max_env_steps = Some(totals[1]);
    let mut exp = Experiment::create(cfg, only.path()).unwrap();
    assert!(exp.run(&AtomicBool::new(false), |_| {}).unwrap());
    assert_eq!(exp.generation(), 2);
}

/// `run.max_train_env_steps`: the run stops after the first generation whose
/// training steps (evaluation not counted) reach the budget, and a run
/// resumed from a checkpoint that did not keep its training steps (written
/// before they were counted) recounts them from its metrics.
#[test]
fn training_step_budget_counts_training_steps_only() {
    use fgrl_trainer::{Checkpointer, FileCheckpointer};
    let (rows, totals, cumulative) = unbounded_run();
    // Evaluation steps make the totals larger: the same budget on them
    // would stop at generation 3, not 4.
    assert!(totals[3] > cumulative[3] + 1, "{totals:?} {cumulative:?}");
    assert_budget_stops(
        "run.max_train_env_steps",
        &[
            (cumulative[2] + 1, 3),
            (cumulative[3], 3),
            (cumulative[3] + 1, 4),
        ],
        &rows,
    );
    // Two generations, then a checkpoint without its training steps.
    let old = tempfile::tempdir().unwrap();
    let mut cfg = common::config("configs/clustering/fgnn.toml", SMALL);
    cfg.run.generations = None;
    cfg.run.max_train_env_steps = Some(cumulative[1]);
    let mut exp = Experiment::create(cfg, old.path()).unwrap();
    assert!(exp.run(&AtomicBool::new(false), |_| {}).unwrap());
    assert_eq!(exp.generation(), 2);
    drop(exp);
    let ck_file = FileCheckpointer::new(old.path().join(files::CHECKPOINT));
    let mut ck = ck_file.load().unwrap().unwrap();
    ck.progress.train_env_steps = 0;
    ck_file.save(&ck).unwrap();
    let limits = fgrl_runtime::train::NewLimits {
        max_train_env_steps: Some(cumulative[3]),
        ..Default::default()
    };
    let mut exp = Experiment::resume_with(old.path(), limits).unwrap();
    assert!(exp.run(&AtomicBool::new(false), |_| {}).unwrap());
    assert_eq!(exp.generation(), 4);
    assert_eq!(
        common::deterministic_rows(&old.path().join(files::METRICS)),
        rows[..4]
    );
    drop(exp);
    // The folder keeps the new budget: a plain resume does not go back to
    // the old one.
    let exp = Experiment::resume(old.path(), None).unwrap();
    assert_eq!(exp.config().run.max_train_env_steps, Some(cumulative[3]));
    // It has nothing to run, and says which limit it reached.
    assert_eq!(exp.limit_reached(), Some("run.max_train_env_steps"));
    drop(exp);
    // A bad new limit is refused with its key and the folder's config named.
    let zero = fgrl_runtime::train::NewLimits {
        max_train_env_steps: Some(0),
        ..Default::default()
    };
    let e = Experiment::resume_with(old.path(), zero)
        .err()
        .expect("a zero budget is refused")
        .to_string();
    assert!(
        e.contains("run.max_train_env_steps must be at least 1") && e.contains("config.toml"),
        "{e}"
    );
}

/// `run.tensorboard`: the event file read back holds every generation's
/// figures as `metrics.csv` has them, once each, also after a resume that
/// redoes the generations written after the last checkpoint.
#[test]
fn tensorboard_events_read_back_equal_the_metrics() {
    use fgrl_runtime::metrics::MetricsTable;
    use fgrl_runtime::tensorboard::{event_file, read_events};
    let dir = tempfile::tempdir().unwrap();
    let mut o = SMALL.to_vec();
    o.extend(["run.tensorboard=true", "run.checkpoint_every=4"]);
    let mut exp = Experiment::create(
        common::config("configs/clustering/fgnn.toml", &o),
        dir.path(),
    )
    .unwrap();
    // A crash after 6 generations: the last checkpoint is after generation
    // 4, so the resumed run redoes generations 4 and 5 (their events too).
    for _ in 0..6 {
        exp.step_generation().unwrap();
    }
    drop(exp);
    let before = read_events(&event_file(dir.path()).unwrap()).unwrap();
    assert_eq!(before.iter().filter(|e| e.summary.is_some()).count(), 6);
    let mut exp = Experiment::resume(dir.path(), None).unwrap();
    assert_eq!(exp.generation(), 4);
    assert!(exp.run(&AtomicBool::new(false), |_| {}).unwrap());
    drop(exp);

    let table = MetricsTable::read(&dir.path().join(files::METRICS)).unwrap();
    let events = read_events(&event_file(dir.path()).unwrap()).unwrap();
    assert_eq!(events[0].file_version.as_deref(), Some("brain.Event:2"));
    let scalars: Vec<_> = events.iter().filter(|e| e.summary.is_some()).collect();
    assert_eq!(scalars.len(), table.rows.len(), "one event per generation");
    let pairs = [
        ("eval/return_l2", "eval_return_l2"),
        ("train/fitness_mean_l0", "train_fitness_mean_l0"),
        ("train/fitness_max_l1", "train_fitness_max_l1"),
        ("optimizer/sigma_l2", "sigma_l2"),
        ("eval/success", "eval_success"),
        ("eval/nmi_median", "eval_nmi_median"),
        ("time/generation_seconds", "wall_seconds"),
        ("env/total_steps", "total_env_steps"),
    ];
    for (g, e) in scalars.iter().enumerate() {
        assert_eq!(e.step, g as i64);
        let values = &e.summary.as_ref().unwrap().value;
        for (tag, col) in pairs {
            let want = table.column(col).unwrap()[g];
            let got = values
                .iter()
                .find(|v| v.tag == tag)
                .and_then(|v| v.simple_value)
                .unwrap_or_else(|| panic!("generation {g}: no {tag}"));
            // metrics.csv keeps 6 decimals; events keep an f32.
            let tol = 1e-6 * want.abs().max(1.0) + 1e-6;
            assert!(
                (got as f64 - want).abs() <= tol,
                "generation {g} {tag}: {got} vs {want}"
            );
        }
    }
}

/// Under `optimizer.mode = "joint"` one optimiser is told one fitness (the
/// top level's return less the L2 decay of all parameters); every level's
/// fitness column shows it, as `PopulationTrainer::tell` returned it.
#[test]
fn joint_mode_metrics_show_the_fitness_the_optimiser_was_told() {
    let dir = tempfile::tempdir().unwrap();
    let mut o = SMALL.to_vec();
    o.extend(["optimizer.mode=joint", "run.generations=2"]);
    let mut exp = Experiment::create(
        common::config("configs/clustering/fgnn.toml", &o),
        dir.path(),
    )
    .unwrap();
    let r = exp.step_generation().unwrap();
    assert_eq!(r.train_fitness_mean.len(), 3);
    assert_eq!(r.train_fitness_mean[0], r.train_fitness_mean[2]);
    assert_eq!(r.train_fitness_max[1], r.train_fitness_max[2]);
    // Per level, the columns differ (each level's own return and decay).
    let dir = tempfile::tempdir().unwrap();
    let mut exp = Experiment::create(
        common::config("configs/clustering/fgnn.toml", SMALL),
        dir.path(),
    )
    .unwrap();
    let r = exp.step_generation().unwrap();
    assert_ne!(r.train_fitness_mean[0], r.train_fitness_mean[2]);
}
