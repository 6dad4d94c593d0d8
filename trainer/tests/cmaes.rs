//! Tests of `fgrl_trainer::cmaes`: convergence against pycma yardsticks,
//! argument errors, determinism and exact resume.

use fgrl_trainer::cmaes::{time_ask_tell, CmaConfig, CmaError, CmaEs, CmaState, CovarianceModel};

type Objective = fn(&[f64]) -> f64;

fn sphere(x: &[f64]) -> f64 {
    x.iter().map(|v| v * v).sum()
}

/// Axis-parallel ellipsoid, condition 1e6.
fn ellipsoid(x: &[f64]) -> f64 {
    let n = x.len();
    x.iter()
        .enumerate()
        .map(|(i, v)| 10f64.powf(6.0 * i as f64 / (n - 1) as f64) * v * v)
        .sum()
}

fn rosenbrock(x: &[f64]) -> f64 {
    x.windows(2)
        .map(|w| 100.0 * (w[1] - w[0] * w[0]).powi(2) + (1.0 - w[0]).powi(2))
        .sum()
}

fn config(model: CovarianceModel, n: usize, seed: u64) -> CmaConfig {
    CmaConfig {
        model,
        ..CmaConfig::new(n, 0.5, seed)
    }
}

// ---------------------------------------------------------------------------
// pycma yardsticks.
//
// Measured with pycma (`cma`) 4.6.0, numpy 2.4.6, Python 3.11, in a scratch venv:
// `cma.CMAEvolutionStrategy(n * [x0], 0.5, {'seed': s, 'verbose': -9} | opts)`,
// seeds s = 1..=11, default λ = 4 + ⌊3 ln n⌋, ask/tell loop until the best
// f-value of a generation is < 1e-8 (evaluations counted in whole generations,
// `es.countevals`), es.stop() not consulted (pycma's `tolupsigma` /
// `noeffectcoord` otherwise stop sep-CMA on Rosenbrock early), at most 3e5
// evaluations. x0 = 0.5 (sphere, ellipsoid) and 0.1 (Rosenbrock).
// "full" = default options (active CMA); "sep" = {'CMA_diagonal': True}.
// Medians over the 11 seeds (range in the comments); every run reached the
// target. (For reference, plain non-active CMA,
// {'CMA_active': False}, needs 5490 on the ellipsoid and 5400 on Rosenbrock;
// our full model is active CMA, so the yardstick is pycma's default.)
// ---------------------------------------------------------------------------
const PYCMA_FULL_SPHERE10: f64 = 1280.0; // 1130..=1380
const PYCMA_FULL_SPHERE20: f64 = 2364.0; // 2292..=2580
const PYCMA_FULL_ELLI10: f64 = 3930.0; // 3640..=4240
const PYCMA_FULL_ROSEN10: f64 = 4870.0; // 4270..=5430
const PYCMA_SEP_SPHERE10: f64 = 1070.0; // 910..=1140
const PYCMA_SEP_SPHERE20: f64 = 1992.0; // 1932..=2160
const PYCMA_SEP_ELLI10: f64 = 2090.0; // 1950..=2240
const PYCMA_SEP_ROSEN10: f64 = 105_550.0; // 102_510..=109_410

/// Our seeds for the yardstick comparisons.
const SEEDS: std::ops::RangeInclusive<u64> = 1..=7;

/// Evaluations until the best f of a generation is < 1e-8, or `None`.
fn evals_to_target(
    model: CovarianceModel,
    f: Objective,
    n: usize,
    x0: f64,
    seed: u64,
    max_evals: u64,
) -> Option<u64> {
    let mut es = CmaEs::new(config(model, n, seed), vec![x0; n]).unwrap();
    while es.evaluations() < max_evals {
        let fit: Vec<f64> = es.ask().iter().map(|x| f(x)).collect();
        es.tell(&fit).unwrap();
        if fit.iter().any(|&v| v < 1e-8) {
            return Some(es.evaluations());
        }
    }
    None
}

/// Median evaluations over the successful runs of `SEEDS`; asserts that at
/// least `min_successes` runs reached the target.
fn median_evals(
    model: CovarianceModel,
    f: Objective,
    n: usize,
    x0: f64,
    max_evals: u64,
    min_successes: usize,
) -> f64 {
    let mut ok: Vec<u64> = SEEDS
        .filter_map(|s| evals_to_target(model, f, n, x0, s, max_evals))
        .collect();
    ok.sort_unstable();
    assert!(
        ok.len() >= min_successes,
        "{model:?}: only {} of {} runs reached 1e-8: {ok:?}",
        ok.len(),
        SEEDS.count()
    );
    let m = ok.len();
    if m % 2 == 1 {
        ok[m / 2] as f64
    } else {
        (ok[m / 2 - 1] + ok[m / 2]) as f64 / 2.0
    }
}

fn assert_near_yardstick(what: &str, ours: f64, pycma: f64) {
    let ratio = ours / pycma;
    println!("{what}: ours {ours}, pycma {pycma}, ratio {ratio:.3}");
    assert!(
        (0.6..=1.5).contains(&ratio),
        "{what}: median {ours} evaluations vs pycma {pycma} (ratio {ratio:.3} outside [0.6, 1.5])"
    );
}

const FULL: CovarianceModel = CovarianceModel::Full;
const SEP: CovarianceModel = CovarianceModel::Separable;

#[test]
fn full_sphere_matches_pycma() {
    let ours = median_evals(FULL, sphere, 10, 0.5, 20_000, 7);
    assert_near_yardstick("full sphere 10-D", ours, PYCMA_FULL_SPHERE10);
    let ours = median_evals(FULL, sphere, 20, 0.5, 40_000, 7);
    assert_near_yardstick("full sphere 20-D", ours, PYCMA_FULL_SPHERE20);
}

#[test]
fn full_ellipsoid_matches_pycma() {
    let ours = median_evals(FULL, ellipsoid, 10, 0.5, 40_000, 7);
    assert_near_yardstick("full ellipsoid 10-D", ours, PYCMA_FULL_ELLI10);
}

#[test]
fn full_rosenbrock_matches_pycma() {
    // A run may end in Rosenbrock's local optimum near x_1 = -1.
    let ours = median_evals(FULL, rosenbrock, 10, 0.1, 40_000, 5);
    assert_near_yardstick("full rosenbrock 10-D", ours, PYCMA_FULL_ROSEN10);
}

#[test]
fn sep_sphere_matches_pycma() {
    let ours = median_evals(SEP, sphere, 10, 0.5, 20_000, 7);
    assert_near_yardstick("sep sphere 10-D", ours, PYCMA_SEP_SPHERE10);
    let ours = median_evals(SEP, sphere, 20, 0.5, 40_000, 7);
    assert_near_yardstick("sep sphere 20-D", ours, PYCMA_SEP_SPHERE20);
}

#[test]
fn sep_ellipsoid_matches_pycma_and_beats_full() {
    let ours = median_evals(SEP, ellipsoid, 10, 0.5, 40_000, 7);
    assert_near_yardstick("sep ellipsoid 10-D", ours, PYCMA_SEP_ELLI10);
    let full = median_evals(FULL, ellipsoid, 10, 0.5, 40_000, 7);
    assert!(
        ours < 0.75 * full,
        "sep ({ours}) should need far fewer evaluations than full ({full}) on the axis-parallel ellipsoid"
    );
}

#[test]
fn sep_rosenbrock_matches_pycma_and_is_slower_than_full() {
    let ours = median_evals(SEP, rosenbrock, 10, 0.1, 300_000, 5);
    assert_near_yardstick("sep rosenbrock 10-D", ours, PYCMA_SEP_ROSEN10);
    let full = median_evals(FULL, rosenbrock, 10, 0.1, 40_000, 5);
    assert!(ours > 3.0 * full, "sep {ours} vs full {full} on Rosenbrock");
}

#[test]
fn isotropic_learns_no_covariance_and_is_beaten_on_the_ellipsoid() {
    let iso = CovarianceModel::Isotropic;
    // σ alone solves the sphere about as fast as the separable model...
    let ours = median_evals(iso, sphere, 10, 0.5, 20_000, 7);
    let sep = median_evals(SEP, sphere, 10, 0.5, 20_000, 7);
    assert!(
        (0.6..=1.5).contains(&(ours / sep)),
        "isotropic sphere {ours} against separable {sep}"
    );
    // ...but not an ill-conditioned ellipsoid, which needs the diagonal:
    // after the same 600 generations it is far behind.
    let after = |model| {
        let mut es = CmaEs::new(config(model, 10, 11), vec![1.0; 10]).unwrap();
        for _ in 0..600 {
            let f: Vec<f64> = es.ask().iter().map(|x| ellipsoid(x)).collect();
            es.tell(&f).unwrap();
        }
        es.best().unwrap().0
    };
    let (ours, sep) = (after(iso), after(SEP));
    assert!(
        ours > 1e3 * sep,
        "isotropic {ours:e} vs separable {sep:e} on the ellipsoid"
    );
    // The search distribution stays round: every coordinate's std is σ.
    let mut es = CmaEs::new(config(iso, 6, 3), vec![1.0; 6]).unwrap();
    for _ in 0..30 {
        let f: Vec<f64> = es.ask().iter().map(|x| ellipsoid(x)).collect();
        es.tell(&f).unwrap();
    }
    let stds = es.stds();
    assert!(
        stds.iter().all(|s| (s / stds[0] - 1.0).abs() < 1e-12),
        "{stds:?}"
    );
}

// ---------------------------------------------------------------------------
// Argument errors.
// ---------------------------------------------------------------------------

#[test]
fn new_rejects_bad_arguments() {
    let cfg = CmaConfig::new(10, 0.5, 1);
    match CmaEs::new(cfg.clone(), vec![0.0; 9]) {
        Err(
            e @ CmaError::MeanLength {
                expected: 10,
                got: 9,
            },
        ) => {
            assert!(e.to_string().contains("10") && e.to_string().contains('9'))
        }
        other => panic!("{other:?}"),
    }
    let mut mean = vec![0.0; 10];
    mean[3] = f64::NAN;
    assert!(matches!(
        CmaEs::new(cfg.clone(), mean),
        Err(CmaError::NonFiniteMean { index: 3, .. })
    ));
    for bad in [
        CmaConfig {
            dim: 0,
            ..cfg.clone()
        },
        CmaConfig {
            population: 1,
            ..cfg.clone()
        },
        CmaConfig {
            sigma0: 0.0,
            ..cfg.clone()
        },
        CmaConfig {
            sigma0: f64::NAN,
            ..cfg.clone()
        },
        CmaConfig {
            sigma0: -1.0,
            ..cfg.clone()
        },
    ] {
        let n = bad.dim;
        assert!(
            matches!(
                CmaEs::new(bad, vec![0.0; n]),
                Err(CmaError::InvalidConfig(_))
            ),
            "config accepted"
        );
    }
}

#[test]
fn tell_rejects_wrong_length_nan_and_missing_ask_without_side_effects() {
    for model in [SEP, FULL] {
        let mut es = CmaEs::new(config(model, 5, 3), vec![0.5; 5]).unwrap();
        let lambda = es.config().population;
        assert!(matches!(
            es.tell(&vec![0.0; lambda]),
            Err(CmaError::TellWithoutAsk)
        ));

        let xs = es.ask().to_vec();
        assert_eq!(xs.len(), lambda);
        assert!(xs.iter().all(|x| x.len() == 5));
        let before = es.state().to_bytes().unwrap();

        let err = es.tell(&vec![0.0; lambda - 1]).unwrap_err();
        assert!(
            matches!(err, CmaError::FitnessLength { expected, got } if expected == lambda && got == lambda - 1)
        );
        assert!(
            err.to_string().contains(&format!("{}", lambda - 1)),
            "{err}"
        );
        assert!(matches!(
            es.tell(&vec![0.0; lambda + 1]),
            Err(CmaError::FitnessLength { .. })
        ));

        let mut fit: Vec<f64> = xs.iter().map(|x| sphere(x)).collect();
        fit[2] = f64::NAN;
        let err = es.tell(&fit).unwrap_err();
        assert!(matches!(err, CmaError::NanFitness { index: 2 }), "{err:?}");
        assert!(err.to_string().contains('2'));

        // Nothing changed: same state, same candidates, tell still accepted.
        assert_eq!(es.state().to_bytes().unwrap(), before);
        assert_eq!(
            es.ask(),
            &xs[..],
            "ask before tell must repeat the candidates"
        );
        fit[2] = f64::INFINITY; // infinite fitness ranks last, it is not an error
        es.tell(&fit).unwrap();
        assert_eq!(es.generation(), 1);
        assert!(matches!(es.tell(&fit), Err(CmaError::TellWithoutAsk)));
    }
}

#[test]
fn divergence_gives_typed_error_not_panic() {
    for model in [SEP, FULL] {
        let mut es = CmaEs::new(config(model, 4, 9), vec![0.0; 4]).unwrap();
        let err = loop {
            assert!(
                es.generation() < 5_000,
                "{model:?}: no error after 5000 generations"
            );
            if let Err(e) = es.step(|x| x[0]) {
                break e;
            }
        };
        assert!(
            matches!(
                err,
                CmaError::SigmaOutOfRange { .. } | CmaError::Numerical { .. }
            ),
            "{model:?}: {err:?}"
        );
    }
}

// ---------------------------------------------------------------------------
// Determinism and exact resume.
// ---------------------------------------------------------------------------

/// Runs `gens` generations on Rosenbrock, returning all
/// candidates (as bits) and the final state bytes.
fn trace(es: &mut CmaEs, gens: usize) -> (Vec<u64>, Vec<u8>) {
    let mut bits = Vec::new();
    for _ in 0..gens {
        let xs = es.ask();
        bits.extend(xs.iter().flatten().map(|v| v.to_bits()));
        let fit: Vec<f64> = xs.iter().map(|x| rosenbrock(x)).collect();
        es.tell(&fit).unwrap();
    }
    bits.push(es.sigma().to_bits());
    bits.extend(es.mean().iter().map(|v| v.to_bits()));
    (bits, es.state().to_bytes().unwrap())
}

#[test]
fn same_seed_same_sequence() {
    for model in [SEP, FULL] {
        let run = |seed| {
            trace(
                &mut CmaEs::new(config(model, 30, seed), vec![0.1; 30]).unwrap(),
                40,
            )
        };
        let (a, sa) = run(5);
        let (b, sb) = run(5);
        let (c, _) = run(6);
        assert_eq!(a, b, "{model:?}");
        assert_eq!(sa, sb, "{model:?}");
        assert_ne!(a, c, "{model:?}: different seeds gave the same run");
    }
}

/// Snapshot after `k` generations (optionally between ask and tell), restore
/// through MessagePack bytes, and compare the continuation bit for bit.
fn check_resume(model: CovarianceModel, n: usize, k: usize, mid_generation: bool) {
    let mut a = CmaEs::new(config(model, n, 11), vec![0.1; n]).unwrap();
    trace(&mut a, k);
    if mid_generation {
        a.ask();
    }
    let bytes = a.state().to_bytes().unwrap();
    let mut b = CmaEs::from_state(CmaState::from_bytes(&bytes).unwrap()).unwrap();
    assert_eq!(b.generation(), a.generation());
    assert_eq!(
        b.state().to_bytes().unwrap(),
        bytes,
        "restored state differs"
    );
    if mid_generation {
        assert_eq!(a.ask(), b.ask(), "pending candidates not restored");
    }
    let (ta, sa) = trace(&mut a, 12);
    let (tb, sb) = trace(&mut b, 12);
    assert!(
        ta == tb,
        "{model:?} n={n} k={k} mid={mid_generation}: continuation differs"
    );
    assert!(
        sa == sb,
        "{model:?} n={n} k={k} mid={mid_generation}: final state differs"
    );
    assert_eq!(
        a.best().map(|b| b.0.to_bits()),
        b.best().map(|b| b.0.to_bits())
    );
}

#[test]
fn resume_is_exact_separable() {
    for k in [0, 1, 7, 30] {
        check_resume(SEP, 12, k, false);
        check_resume(SEP, 12, k, true);
    }
}

#[test]
fn resume_is_exact_isotropic() {
    for k in [0, 1, 7, 30] {
        check_resume(CovarianceModel::Isotropic, 12, k, false);
        check_resume(CovarianceModel::Isotropic, 12, k, true);
    }
}

#[test]
fn resume_is_exact_full() {
    // n = 6 decomposes inline, n = 40 on a background thread.
    for n in [6, 40] {
        for k in [0, 1, 2, 5, 17] {
            check_resume(FULL, n, k, false);
            check_resume(FULL, n, k, true);
        }
    }
}

fn has_unapplied_eigen(state: &CmaState) -> bool {
    let v = serde_json::to_value(state).unwrap();
    !v["covariance"]["Full"]["unapplied_eigen"].is_null()
}

#[test]
fn resume_is_exact_with_pending_decomposition() {
    // n = 40, λ = 15: a decomposition is started every generation on a
    // background thread, and picked up at the next tell.
    let n = 40;
    let mut a = CmaEs::new(config(FULL, n, 2), vec![0.1; n]).unwrap();
    let mut pending_seen = 0;
    for g in 0..25 {
        // Snapshot straight after tell (thread likely still running), and
        // between ask and tell.
        for mid in [false, true] {
            if mid {
                a.ask();
            }
            let state = a.state();
            pending_seen += usize::from(has_unapplied_eigen(&state));
            let mut b =
                CmaEs::from_state(CmaState::from_bytes(&state.to_bytes().unwrap()).unwrap())
                    .unwrap();
            let mut a2 = CmaEs::from_state(a.state()).unwrap();
            let (ta, sa) = trace(&mut a2, 3);
            let (tb, sb) = trace(&mut b, 3);
            assert!(
                ta == tb && sa == sb,
                "generation {g}, mid {mid}: resume not exact"
            );
        }
        let fit: Vec<f64> = a.ask().iter().map(|x| rosenbrock(x)).collect();
        a.tell(&fit).unwrap();
    }
    assert!(
        pending_seen >= 40,
        "only {pending_seen} snapshots had a pending decomposition"
    );

    // Continuing the original (whose thread results were collected by
    // `state()`) equals a fresh run that never took snapshots.
    let mut fresh = CmaEs::new(config(FULL, n, 2), vec![0.1; n]).unwrap();
    trace(&mut fresh, 25);
    assert!(
        trace(&mut a, 5) == trace(&mut fresh, 5),
        "state() changed the run"
    );
}

#[test]
fn optimiser_and_state_are_send_and_sync() {
    fn check<T: Send + Sync>() {}
    check::<CmaEs>();
    check::<CmaState>();
}

#[test]
fn state_checks_consistency() {
    let es = CmaEs::new(config(FULL, 3, 1), vec![0.0; 3]).unwrap();
    let mut v = serde_json::to_value(es.state()).unwrap();
    v["config"]["model"] = serde_json::json!("Separable");
    let bad: CmaState = serde_json::from_value(v).unwrap();
    assert!(matches!(
        CmaEs::from_state(bad),
        Err(CmaError::InvalidState(_))
    ));
    assert!(matches!(
        CmaState::from_bytes(b"\x01\x02"),
        Err(CmaError::Decode(_))
    ));
}

// ---------------------------------------------------------------------------
// Large separable problem and the timing helper (no timing assertions).
// ---------------------------------------------------------------------------

#[test]
fn separable_runs_at_12700_dims() {
    let n = 12_700;
    let cfg = CmaConfig {
        population: 64,
        ..CmaConfig::new(n, 0.1, 4)
    };
    let mut es = CmaEs::new(cfg, vec![0.3; n]).unwrap();
    let f0 = sphere(es.mean());
    for _ in 0..5 {
        es.step(sphere).unwrap();
    }
    assert_eq!(es.generation(), 5);
    assert!(es.mean().iter().all(|v| v.is_finite()));
    assert!(sphere(es.mean()) < f0);
    let timing = time_ask_tell(&mut es, 2).unwrap();
    assert_eq!(timing.generations, 2);
    assert_eq!(es.generation(), 7);
    let restored =
        CmaEs::from_state(CmaState::from_bytes(&es.state().to_bytes().unwrap()).unwrap()).unwrap();
    assert_eq!(restored.mean(), es.mean());
}
