//! `fgrl analyse goals`: goals drawn from separated clusters come out
//! separated in the 1-D t-SNE embedding, with the exact and with the
//! interpolated (large-sample) t-SNE.

use fgrl_runtime::analyse::{analyse_goals, EXACT_UP_TO};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

/// A trajectory whose left worker's goals sit near +c and the right one's
/// near −c in 19 dimensions, with noise.
fn trajectory(path: &std::path::Path, steps: usize) {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut text = json!({
        "format": "fgrl-trajectory",
        "version": 1,
        "levels": [
            {"level": 0, "name": "workers", "nodes": ["torso", "left1", "right1"]},
            {"level": 1, "name": "manager", "nodes": ["manager"]},
        ],
    })
    .to_string()
        + "\n";
    let mut goal = |centre: f32| -> Vec<f32> {
        (0..19)
            .map(|_| centre + rng.random_range(-0.3..0.3))
            .collect()
    };
    for t in 0..steps {
        let g = vec![goal(0.0), goal(0.8), goal(-0.8)];
        text += &(json!({"t": t, "goals": [g]}).to_string() + "\n");
    }
    std::fs::write(path, text).unwrap();
}

#[test]
fn goals_from_separated_clusters_are_separated() {
    // 2 × 150 samples: exact t-SNE; 2 × 400: the interpolated one.
    for steps in [150, 400] {
        assert_eq!(2 * steps <= EXACT_UP_TO, steps == 150);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.jsonl");
        trajectory(&path, steps);
        let a = analyse_goals(&path, &[], None, 30.0, 10).unwrap();
        assert_eq!(a.pairs, ["level 0: left1 / right1"]);
        let (left, right) = &a.embeddings[0];
        assert_eq!((left.len(), right.len()), (steps, steps));
        let (lmin, lmax) = left
            .iter()
            .fold((f32::MAX, f32::MIN), |(a, b), &x| (a.min(x), b.max(x)));
        let (rmin, rmax) = right
            .iter()
            .fold((f32::MAX, f32::MIN), |(a, b), &x| (a.min(x), b.max(x)));
        assert!(
            lmax < rmin || rmax < lmin,
            "{steps} steps: left [{lmin}, {lmax}] and right [{rmin}, {rmax}] overlap"
        );
        assert!(a.figure.exists() && a.figure.with_extension("png").exists());
        let csv = std::fs::read_to_string(&a.csv).unwrap();
        assert_eq!(csv.lines().count(), 1 + 2 * steps);
        // A pair that names an unknown node is refused, naming the nodes there are.
        let e = analyse_goals(&path, &["left1:nope".into()], None, 30.0, 10)
            .unwrap_err()
            .to_string();
        assert!(e.contains("nope") && e.contains("right1"), "{e}");
    }
}
