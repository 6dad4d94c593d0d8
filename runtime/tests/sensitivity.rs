//! `fgrl analyse sigma`: the change of each level's outputs is zero at
//! σ = 0, grows with σ, approaches chance for a huge σ, and the bisection
//! finds a σ whose change is the target.

use std::path::PathBuf;

use fgrl_runtime::config::RunConfig;
use fgrl_runtime::sensitivity::{measure, OutputKind, SensitivityOptions};

fn config(file: &str, set: &[&str]) -> RunConfig {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../configs")
        .join(file);
    let set: Vec<String> = set.iter().map(|s| s.to_string()).collect();
    RunConfig::load(&path, &set).expect("config")
}

fn opts(sigmas: &[f64], target: Option<f64>) -> SensitivityOptions {
    SensitivityOptions {
        sigmas: sigmas.to_vec(),
        means: 2,
        perturbations: 3,
        steps: 50,
        target,
    }
}

#[test]
fn change_is_zero_at_zero_and_grows_with_sigma() {
    let cfg = config("clustering/fgnn.toml", &["env.beta=4"]);
    let r = measure(&cfg, &opts(&[0.0, 0.01, 0.1, 1.0, 8.0], None)).expect("measure");
    assert_eq!(r.levels.len(), 3, "workers, sub-managers, manager");
    for l in &r.levels {
        assert_eq!(
            l.change[0], 0.0,
            "level {}: sigma 0 changed outputs",
            l.level
        );
        for w in l.change.windows(2).take(3) {
            assert!(
                w[1] > w[0],
                "level {}: change not growing: {:?}",
                l.level,
                l.change
            );
        }
        let chance = l.kind.chance().expect("clustering outputs are choices");
        assert!(
            l.change[4] > 0.6 * chance && l.change[4] <= 1.0,
            "level {}: sigma 8 changed {} of outputs, chance {chance}",
            l.level,
            l.change[4]
        );
    }
    assert!(matches!(r.levels[0].kind, OutputKind::Index { choices: 3 }));
    assert!(matches!(
        r.levels[1].kind,
        OutputKind::Argmax { choices: 4 }
    ));
}

#[test]
fn bisection_hits_the_target() {
    let cfg = config("clustering/fds.toml", &[]);
    let target = 0.2;
    let r = measure(&cfg, &opts(&[], Some(target))).expect("measure");
    for l in &r.levels {
        let s = l.sigma_for_target.expect("0.2 is reachable");
        let at = measure(&cfg, &opts(&[s], None)).expect("measure");
        let c = at.levels[l.level].change[0];
        assert!(
            (c - target).abs() < 0.05,
            "level {}: sigma {s} gives change {c}, target {target}",
            l.level
        );
    }
}

#[test]
fn bad_options_are_refused() {
    let cfg = config("clustering/fgnn.toml", &[]);
    let mut o = opts(&[0.1], None);
    o.means = 0;
    let e = measure(&cfg, &o).unwrap_err().to_string();
    assert!(e.contains("--means"), "{e}");
    let e = measure(&cfg, &opts(&[f64::NAN], None))
        .unwrap_err()
        .to_string();
    assert!(e.contains("--sigmas"), "{e}");
}
