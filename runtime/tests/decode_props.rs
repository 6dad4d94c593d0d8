//! Property tests of the files a user hands fgrl: run configs (and `--set`
//! overrides), the `[processes]` table, hierarchy files and graph files.
//! Parsing never panics; an error names the file and, for a key of a
//! config, the key.

use std::path::Path;

use fgrl_policy::Hierarchy;
use fgrl_runtime::config::{ConfigError, RunConfig};
use fgrl_runtime::processes::ProcessGraph;
use fgrl_sim::clustering::CommunityGraph;
use proptest::prelude::*;

fn base_config() -> String {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/launch/clustering-fgnn.toml");
    std::fs::read_to_string(p).unwrap()
}

/// Keys of the config, as `--set` takes them.
const KEYS: &[&str] = &[
    "run.name",
    "run.seed",
    "run.generations",
    "run.max_env_steps",
    "run.max_train_env_steps",
    "run.episodes_per_candidate",
    "run.eval_episodes",
    "run.threads",
    "run.checkpoint_every",
    "env.kind",
    "env.beta",
    "env.n_beta",
    "env.max_steps",
    "env.normalize_coordinates",
    "hierarchy.kind",
    "model.kind",
    "model.hidden",
    "model.rounds",
    "model.goal_periods",
    "reward.kind",
    "reward.scale",
    "optimizer.population",
    "optimizer.sigma0",
    "optimizer.covariance",
    "processes.sim.count",
    "processes.sim.slots",
    "processes.sim.timeout",
    "processes.external.count",
    "processes.external.command",
    "processes.policy.threads",
    "processes.trainer.policy_wait",
    "processes.max_restarts",
];

/// A TOML value of any kind (as `--set` text).
fn value() -> impl Strategy<Value = String> {
    prop_oneof![
        any::<i64>().prop_map(|i| i.to_string()),
        (-1e9f64..1e9).prop_map(|f| format!("{f:?}")),
        Just("nan".to_string()),
        Just("inf".to_string()),
        Just("-1".to_string()),
        Just("0".to_string()),
        Just("true".to_string()),
        Just("none".to_string()),
        Just("[]".to_string()),
        Just("[1, 2]".to_string()),
        Just("{ a = 1 }".to_string()),
        "[a-z]{0,6}".prop_map(|s| s),
    ]
}

fn parse(text: &str, sets: &[String]) -> Result<(RunConfig, Option<ProcessGraph>), String> {
    let c = RunConfig::from_toml_str(text, "test.toml", sets, None).map_err(|e| e.to_string())?;
    let g = match c.processes {
        Some(_) => Some(ProcessGraph::from_config(&c).map_err(|e| e.to_string())?),
        None => None,
    };
    Ok((c, g))
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(400))]

    #[test]
    fn overrides_of_any_key_with_any_value_parse_or_name_the_key(
        picks in proptest::collection::vec((proptest::sample::select(KEYS), value()), 1..4),
    ) {
        let text = base_config();
        let sets: Vec<String> = picks.iter().map(|(k, v)| format!("{k}={v}")).collect();
        if let Err(e) = parse(&text, &sets) {
            let named = picks.iter().any(|(k, _)| {
                let mut parts = k.split('.');
                let table = parts.next().unwrap();
                let rest: Vec<&str> = parts.collect();
                e.contains(k)
                    || e.contains(&format!("`{table}"))
                    || rest.iter().any(|p| e.contains(p))
            });
            prop_assert!(e.starts_with("config test.toml:") || e.starts_with("process graph:"), "{}", e);
            prop_assert!(named, "the error names none of {:?}: {}", sets, e);
        }
    }

    #[test]
    fn any_text_as_a_config_is_refused_or_read_without_panicking(
        cut in 0usize..4000,
        noise in proptest::collection::vec(any::<char>(), 0..40),
    ) {
        // A valid config cut anywhere, with arbitrary characters after the cut.
        let text = base_config();
        let mut at = cut.min(text.len());
        while !text.is_char_boundary(at) {
            at -= 1;
        }
        let mangled: String = text[..at].chars().chain(noise).collect();
        match RunConfig::from_toml_str(&mangled, "cut.toml", &[], None) {
            Ok(_) => {}
            Err(ConfigError::Invalid { path, .. }) => prop_assert_eq!(path, "cut.toml"),
            Err(e) => prop_assert!(false, "unexpected error kind: {}", e),
        }
    }

    #[test]
    fn hierarchy_files_are_refused_in_words_or_read(
        levels in proptest::collection::vec(
            (
                "[a-z]{1,3}",
                0u32..4,
                proptest::collection::vec(
                    ("[a-z]{1,3}", prop_oneof![
                        Just("\"all\"".to_string()),
                        proptest::collection::vec(0u32..6, 0..4).prop_map(|v| format!("{v:?}")),
                        proptest::collection::vec("[a-z0-9]{1,3}", 0..3)
                            .prop_map(|v| format!("{v:?}")),
                    ]),
                    0..4,
                ),
            ),
            0..4,
        ),
    ) {
        let mut text = String::new();
        for (name, period, nodes) in &levels {
            text += &format!("[[levels]]\nname = {name:?}\ngoal_period = {period}\nnodes = [\n");
            for (n, children) in nodes {
                text += &format!("  {{ name = {n:?}, children = {children} }},\n");
            }
            text += "]\n";
        }
        let workers: Vec<String> = (0..4).map(|i| format!("w{i}")).collect();
        if let Err(e) = Hierarchy::from_toml_str(&text, "h.toml", &workers) {
            let msg = e.to_string();
            prop_assert!(msg.starts_with("hierarchy file h.toml") || msg.starts_with("hierarchy h.toml"), "{}", msg);
        }
    }

    #[test]
    fn graph_files_are_refused_in_words_or_read(
        n_nodes in 0usize..8,
        communities in proptest::collection::vec(0usize..4, 0..8),
        coords in proptest::collection::vec(
            (prop_oneof![(-1e3f64..1e3).boxed(), Just(1e39).boxed()], -1e3f64..1e3),
            0..8,
        ),
        edges in proptest::collection::vec((0usize..9, 0usize..9), 0..12),
        degrees in proptest::option::of(proptest::collection::vec(0usize..5, 0..8)),
    ) {
        let mut text = format!(
            "{{\"n_nodes\": {n_nodes}, \"community_of_node\": {communities:?}, \"coords_float32\": {:?}, \"undirected_edges\": {:?}",
            coords.iter().map(|&(x, y)| [x, y]).collect::<Vec<_>>(),
            edges.iter().map(|&(a, b)| [a, b]).collect::<Vec<_>>()
        );
        if let Some(d) = &degrees {
            text += &format!(", \"degrees\": {d:?}");
        }
        text += "}";
        match CommunityGraph::from_json_str(&text) {
            Ok(g) => {
                prop_assert_eq!(g.num_nodes, n_nodes);
                prop_assert!(g.coords.iter().flatten().all(|c| c.is_finite()), "{:?}", g.coords);
            }
            Err(e) => prop_assert!(e.to_string().starts_with("graph file "), "{}", e),
        }
        // Cut short: never JSON.
        prop_assert!(CommunityGraph::from_json_str(&text[..text.len() / 2]).is_err());
    }
}
