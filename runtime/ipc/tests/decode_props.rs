//! Property tests of what the policy decodes from simulators it does not
//! control: join requests (every field and the edge payload arbitrary) and
//! observation batches (reports and values arbitrary, NaN and infinities
//! included). Decoding never panics; a refusal names the field.

use fgrl_ipc::agent::AgentDecl;
use fgrl_ipc::protocol::{
    first_non_finite, flags, put_name, slot_kind, version_refusal, JoinRequest, SlotReport,
    LAYOUT_FINGERPRINT, MAX_SLOTS, NAME_LEN, PROTOCOL_VERSION,
};
use fgrl_sim::{ActionSpace, AgentGraph, EnvSpec};
use proptest::prelude::*;

/// The run's agent: 4 nodes on a chain, 5 observation values (1 feature), 2 actions.
fn spec() -> EnvSpec {
    EnvSpec {
        name: "chain-4".into(),
        graph: AgentGraph {
            node_names: (0..4).map(|i| format!("n{i}")).collect(),
            edges: vec![(0, 1), (1, 2), (2, 3)],
            node_features: vec![0.0; 4],
            feature_dim: 1,
        },
        obs_dim: 5,
        state_dim: 4,
        action_space: ActionSpace::Continuous { dim: 2 },
        max_steps: 10,
    }
}

/// A u32 that is often one of the run's numbers, sometimes anything.
fn near(values: &'static [u32]) -> impl Strategy<Value = u32> {
    prop_oneof![
        3 => proptest::sample::select(values),
        1 => any::<u32>(),
    ]
}

fn name() -> impl Strategy<Value = Vec<u8>> {
    proptest::collection::vec(any::<u8>(), 0..=NAME_LEN)
}

prop_compose! {
    fn request()(
        version in near(&[PROTOCOL_VERSION, PROTOCOL_VERSION + 1, 0]),
        fingerprint in prop_oneof![3 => Just(LAYOUT_FINGERPRINT), 1 => any::<u64>()],
        num_slots in near(&[1, 4, 64, 65, 0]),
        num_nodes in near(&[4, 3, 0]),
        obs_dim in near(&[5, 6, 0]),
        action_dim in near(&[2, 1]),
        feature_dim in near(&[1, 0]),
        action_choices in near(&[0, 2]),
        max_steps in any::<u32>(),
        seat in any::<u32>(),
        raw_name in name(),
        raw_morphology in name(),
        edges in proptest::collection::vec(near(&[0, 1, 2, 3, 4]), 0..16),
        count_ok in prop_oneof![3 => Just(true), 1 => Just(false)],
        num_edges_any in any::<u32>(),
    ) -> (JoinRequest, Vec<u32>) {
        let mut req = JoinRequest {
            version,
            fingerprint,
            num_slots,
            num_nodes,
            obs_dim,
            action_dim,
            feature_dim,
            action_choices,
            max_steps,
            seat,
            num_edges: if count_ok { (edges.len() / 2) as u32 } else { num_edges_any },
            ..JoinRequest::default()
        };
        // Names as raw bytes (not always UTF-8, not always zero-terminated).
        req.name[..raw_name.len()].copy_from_slice(&raw_name);
        req.morphology[..raw_morphology.len()].copy_from_slice(&raw_morphology);
        let mut edges = edges;
        if count_ok {
            edges.truncate(2 * (edges.len() / 2));
        }
        (req, edges)
    }
}

/// Words a refusal uses for each field of the declaration.
const FIELD_WORDS: &[&str] = &[
    "edges",
    "node indices",
    "slots",
    "nodes",
    "observation values",
    "action values",
    "static features",
    "continuous actions",
    "choice",
    "morphology",
    "protocol version",
    "layout",
];

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn join_requests_decode_without_panicking_and_refusals_name_the_field(
        (req, edges) in request(),
        run_morphology in proptest::option::of(Just("chain_4")),
    ) {
        let spec = spec();
        let verdict = match version_refusal("sim", "run", req.version, req.fingerprint) {
            Some(why) => Err(why),
            None => AgentDecl::read(&req, &edges)
                .and_then(|d| d.check(req.num_slots as usize, &spec, run_morphology)),
        };
        if let Err(why) = &verdict {
            prop_assert!(
                FIELD_WORDS.iter().any(|w| why.contains(w)),
                "a refusal that names no field: {why}"
            );
        }
        // What the check accepts is the run's agent.
        if verdict.is_ok() {
            prop_assert_eq!(req.version, PROTOCOL_VERSION);
            prop_assert_eq!(req.fingerprint, LAYOUT_FINGERPRINT);
            prop_assert!((1..=MAX_SLOTS as u32).contains(&req.num_slots));
            prop_assert_eq!(
                (req.num_nodes, req.obs_dim, req.action_dim, req.feature_dim, req.action_choices),
                (4, 5, 2, 1, 0)
            );
        }
    }

    #[test]
    fn version_and_layout_refusals_say_which(version in any::<u32>(), fingerprint in any::<u64>()) {
        let r = version_refusal("sim", "run", version, fingerprint);
        prop_assert_eq!(
            r.is_none(),
            version == PROTOCOL_VERSION && fingerprint == LAYOUT_FINGERPRINT
        );
        if let Some(why) = r {
            if version != PROTOCOL_VERSION {
                prop_assert!(why.contains("use a client of protocol version"), "{}", why);
            } else {
                prop_assert!(why.contains("same version, other layout"), "{}", why);
            }
        }
    }

    #[test]
    fn every_non_finite_value_of_an_active_slot_is_found_and_nothing_else(
        kinds in proptest::collection::vec(0u32..4, 1..8),
        report_bits in proptest::collection::vec(any::<u32>(), 8 * 4),
        values in proptest::collection::vec(
            prop_oneof![
                8 => (-1e3f32..1e3).boxed(),
                1 => Just(f32::NAN).boxed(),
                1 => Just(f32::INFINITY).boxed(),
                1 => Just(f32::NEG_INFINITY).boxed(),
                1 => any::<u32>().prop_map(f32::from_bits).boxed(),
            ],
            0..8 * 6 * 3,
        ),
        obs_dim in 1usize..4,
        nodes in 1usize..3,
    ) {
        let obs_len = obs_dim * nodes;
        let reports: Vec<SlotReport> = kinds
            .iter()
            .enumerate()
            .map(|(k, &kind)| SlotReport {
                kind,
                flags: report_bits[4 * k] & (flags::HAS_SUCCESS | flags::HAS_NMI),
                reward: f32::from_bits(report_bits[4 * k + 1]),
                success: f32::from_bits(report_bits[4 * k + 2]),
                nmi: f32::from_bits(report_bits[4 * k + 3]),
                ..SlotReport::default()
            })
            .collect();
        let found = first_non_finite(&reports, &values, obs_len, obs_dim);
        // The reference: a plain scan in the same order.
        let mut want = None;
        'slots: for (k, r) in reports.iter().enumerate() {
            if r.kind != slot_kind::RESET && r.kind != slot_kind::STEP {
                continue;
            }
            let mut checks = Vec::new();
            if r.kind == slot_kind::STEP {
                checks.push(("reward".to_string(), r.reward));
            }
            if r.flags & flags::HAS_SUCCESS != 0 {
                checks.push(("success".to_string(), r.success));
            }
            if r.flags & flags::HAS_NMI != 0 {
                checks.push(("nmi".to_string(), r.nmi));
            }
            if let Some(row) = values.get(k * obs_len..(k + 1) * obs_len) {
                for (i, &v) in row.iter().enumerate() {
                    checks.push((format!("observation[node {}][{}]", i / obs_dim, i % obs_dim), v));
                }
            }
            for (field, v) in checks {
                if !v.is_finite() {
                    want = Some((k, field));
                    break 'slots;
                }
            }
        }
        prop_assert_eq!(found.as_ref().map(|f| (f.slot, f.field.clone())), want);
        if let Some(f) = found {
            prop_assert!(!f.value.is_finite());
            let msg = f.to_string();
            prop_assert!(msg.contains(&format!("slot {}", f.slot)) && msg.contains(&f.field), "{}", msg);
        }
    }
}

#[test]
fn a_name_without_zero_and_not_utf8_is_read() {
    let mut req = JoinRequest {
        name: [0xff; NAME_LEN],
        ..JoinRequest::default()
    };
    put_name(&mut req.morphology, "walker_7_main");
    let d = AgentDecl::read(&req, &[]).unwrap();
    assert_eq!(d.morphology.as_deref(), Some("walker_7_main"));
}
