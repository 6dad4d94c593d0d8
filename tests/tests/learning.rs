//! The learning test: FGNN solves graph clustering with beta = 2, N_beta = 10.
//!
//! Budget: 300 generations of 64 candidates x 4 episodes (seed 1, the committed
//! config). "Solved" is the paper's criterion: the running mean of the last 20
//! evaluation success rates (64 episodes each, with the CMA means) exceeds 95%.
//! Measured here with the committed config (the paper's MinCut denominator,
//! sigma0 0.05): solved at generation 71.

mod common;

use std::sync::atomic::{AtomicBool, Ordering};

use fgrl_runtime::train::Experiment;

#[test]
fn fgnn_solves_clustering_b2_n10() {
    let budget = 300;
    let dir = tempfile::tempdir().unwrap();
    let cfg = common::config(
        "configs/clustering/fgnn.toml",
        &[&format!("run.generations={budget}"), "run.seed=1"],
    );
    let mut exp = Experiment::create(cfg, dir.path()).unwrap();
    let stop = AtomicBool::new(false);
    let mut solved_at = None;
    let mut best_success: f64 = 0.0;
    let mut history = Vec::new();
    exp.run(&stop, |r| {
        best_success = best_success.max(r.eval_success);
        if r.generation % 10 == 0 {
            history.push(format!("{}:{:.2}", r.generation, r.eval_success));
        }
        if r.success_running20 > 0.95 && r.generation >= 19 && solved_at.is_none() {
            solved_at = Some(r.generation);
            stop.store(true, Ordering::SeqCst);
        }
    })
    .unwrap();
    assert!(
        solved_at.is_some(),
        "not solved within {budget} generations (best evaluation success {best_success:.2}; success every 10 generations: {})",
        history.join(" ")
    );
    // The best parameters reproduce the success on fresh episodes.
    let (_, s) = fgrl_runtime::train::eval_run(dir.path(), 64, 777).unwrap();
    assert!(
        s.success >= 0.9,
        "re-evaluation of best.json: success {:.2}",
        s.success
    );
    assert!(s.nmi_median > 0.99, "median NMI {:.3}", s.nmi_median);
}
