//! `docs/protocol.md` against the wire types of `runtime/ipc/src/protocol.rs`:
//! every layout table (field order, offsets, sizes, type names, struct size
//! and alignment), the constants, and the sizes in its C header, so that the
//! document an external simulator is written from cannot drift from the code.

use std::collections::BTreeMap;
use std::path::Path;

use fgrl_ipc::protocol::*;
use iceoryx2::prelude::ZeroCopySend;

/// One type as the code defines it: iceoryx2 name, size, alignment, fields.
struct Layout {
    name: &'static str,
    size: usize,
    align: usize,
    fields: Vec<(&'static str, usize, usize)>,
}

macro_rules! layout {
    ($t:ty; $($f:ident),* $(,)?) => {{
        let v = <$t>::default();
        Layout {
            // SAFETY: the name is only compared, never used to reinterpret memory.
            name: unsafe { <$t as ZeroCopySend>::type_name() },
            size: core::mem::size_of::<$t>(),
            align: core::mem::align_of::<$t>(),
            fields: vec![$((stringify!($f), core::mem::offset_of!($t, $f), core::mem::size_of_val(&v.$f))),*],
        }
    }};
}

fn code() -> Vec<Layout> {
    vec![
        layout!(JoinRequest; version, flags, fingerprint, nonce, pid, seat, num_slots, num_nodes,
            obs_dim, action_dim, feature_dim, num_edges, max_steps, action_choices, name, morphology),
        layout!(JoinReply; version, status, fingerprint, nonce, session, seat, num_slots,
            step_timeout_ms, max_steps),
        layout!(EpisodeTag; generation, phase, set, episode, reserved),
        layout!(SlotCommand; kind, reserved, seed, tag),
        layout!(SlotReport; kind, flags, reward, success, nmi, reserved, tag),
        layout!(ActHeader; version, sim_id, fingerprint, step, obs_sent_ns, policy_recv_ns,
            policy_done_ns, control, action_len, num_slots, reserved, slots),
        layout!(ObsHeader; version, sim_id, fingerprint, step, sim_sent_ns, num_slots, obs_len,
            slots),
        layout!(ParamsHeader; version, phase, fingerprint, generation, run_seed, sent_ns,
            num_sets, episodes_per_set, common_seeds, num_levels, level_sizes, trainer_session,
            lead_eval_episodes, reserved),
        layout!(ReturnsHeader; version, phase, fingerprint, generation, sent_ns, num_levels,
            num_episodes, kind, has_batch, policy_session, trainer_session),
        layout!(EpisodeReturn; tag, steps, flags, success, nmi, reserved, returns),
    ]
}

fn doc() -> String {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/protocol.md");
    std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// The cells of a table row (`| a | b |` → `["a", "b"]`).
fn cells(line: &str) -> Option<Vec<String>> {
    let l = line.trim();
    (l.starts_with('|') && l.ends_with('|') && l.len() > 1).then(|| {
        l[1..l.len() - 1]
            .split('|')
            .map(|c| c.trim().trim_matches('`').to_string())
            .collect()
    })
}

/// Bytes of a type as the tables write it: `u32`, `u8[64]`, `EpisodeTag`, `SlotReport[64]`.
fn type_size(t: &str) -> usize {
    let (base, n) = match t.split_once('[') {
        Some((b, n)) => (b, n.trim_end_matches(']').parse::<usize>().unwrap()),
        None => (t, 1),
    };
    let one = match base {
        "u8" => 1,
        "u32" | "f32" => 4,
        "u64" | "f64" => 8,
        "EpisodeTag" => core::mem::size_of::<EpisodeTag>(),
        "SlotCommand" => core::mem::size_of::<SlotCommand>(),
        "SlotReport" => core::mem::size_of::<SlotReport>(),
        other => panic!("unknown type {other:?} in a layout table"),
    };
    one * n
}

/// A documented type: size, alignment, fields (name, offset, size).
type DocLayout = (usize, usize, Vec<(String, usize, usize)>);

/// The layout sections of the document: `### `fgrl.X` — N bytes, alignment A`
/// followed by a table of `offset | field | type | size | meaning`.
fn doc_layouts(text: &str) -> BTreeMap<String, DocLayout> {
    let mut out = BTreeMap::new();
    let mut current: Option<String> = None;
    for line in text.lines() {
        if let Some(h) = line.strip_prefix("### ") {
            current = None;
            let Some(rest) = h.strip_prefix("`fgrl.") else {
                continue;
            };
            let (name, rest) = rest.split_once('`').unwrap();
            let words: Vec<&str> = rest.split_whitespace().collect();
            // "— N bytes, alignment A"
            let size: usize = words[1].parse().unwrap();
            let align: usize = words[4].parse().unwrap();
            let name = format!("fgrl.{name}");
            out.insert(name.clone(), (size, align, Vec::new()));
            current = Some(name);
            continue;
        }
        let (Some(name), Some(c)) = (&current, cells(line)) else {
            continue;
        };
        let Ok(offset) = c[0].parse::<usize>() else {
            continue; // the table's head
        };
        assert_eq!(c.len(), 5, "{name}: row {line:?}");
        let size: usize = c[3].parse().unwrap();
        assert_eq!(
            type_size(&c[2]),
            size,
            "{name}.{}: type {} vs size",
            c[1],
            c[2]
        );
        out.get_mut(name)
            .unwrap()
            .2
            .push((c[1].clone(), offset, size));
    }
    out
}

#[test]
fn every_layout_table_matches_the_code() {
    let text = doc();
    let tables = doc_layouts(&text);
    let code = code();
    assert_eq!(
        tables.keys().collect::<Vec<_>>(),
        {
            let mut names: Vec<&str> = code.iter().map(|l| l.name).collect();
            names.sort_unstable();
            names
        },
        "one table per wire type"
    );
    for l in &code {
        let (size, align, fields) = &tables[l.name];
        assert_eq!(
            (*size, *align),
            (l.size, l.align),
            "{}: size, alignment",
            l.name
        );
        let want: Vec<(String, usize, usize)> = l
            .fields
            .iter()
            .map(|&(f, o, s)| (f.to_string(), o, s))
            .collect();
        assert_eq!(fields, &want, "{}: fields (name, offset, size)", l.name);
        // No implicit padding: the fields tile the struct.
        let covered: usize = l.fields.iter().map(|f| f.2).sum();
        assert_eq!(covered, l.size, "{}: padding", l.name);
    }
}

#[test]
fn constants_and_the_c_header_match_the_code() {
    let text = doc();
    let mut table: BTreeMap<String, String> = BTreeMap::new();
    for c in text.lines().filter_map(cells) {
        if c.len() >= 2 {
            table.entry(c[0].clone()).or_insert_with(|| c[1].clone());
        }
    }
    let first = |k: &str| -> String {
        let v = table.get(k).unwrap_or_else(|| panic!("no row for {k}"));
        v.split_whitespace()
            .next()
            .unwrap()
            .trim_matches('`')
            .to_string()
    };
    assert_eq!(first("PROTOCOL_VERSION"), PROTOCOL_VERSION.to_string());
    assert_eq!(
        first("LAYOUT_FINGERPRINT"),
        format!("{LAYOUT_FINGERPRINT:#018x}")
    );
    assert_eq!(first("MAX_SLOTS"), MAX_SLOTS.to_string());
    assert_eq!(first("MAX_LEVELS"), MAX_LEVELS.to_string());
    assert_eq!(first("NAME_LEN"), NAME_LEN.to_string());
    assert_eq!(first("ANY_SEAT"), ANY_SEAT.to_string());
    assert_eq!(first("JOIN_PORTS"), JOIN_PORTS.to_string());
    for (k, v) in [
        ("IDLE", slot_kind::IDLE),
        ("RESET", slot_kind::RESET),
        ("STEP", slot_kind::STEP),
        ("TERMINATED", flags::TERMINATED),
        ("TRUNCATED", flags::TRUNCATED),
        ("HAS_SUCCESS", flags::HAS_SUCCESS),
        ("HAS_NMI", flags::HAS_NMI),
    ] {
        assert_eq!(first(k), v.to_string(), "{k}");
    }
    for (k, v) in [
        ("`RUN` = ", control::RUN),
        ("`SHUTDOWN` = ", control::SHUTDOWN),
        ("`MANAGED` = ", join_flags::MANAGED),
        ("`ACCEPTED` = ", join_status::ACCEPTED),
        ("`REFUSED` = ", join_status::REFUSED),
        ("`RETURNS` = ", returns_kind::RETURNS),
        ("`HELLO` = ", returns_kind::HELLO),
        ("`TRAIN` = ", Phase::Train as u32),
        ("`EVAL` = ", Phase::Eval as u32),
    ] {
        assert!(text.contains(&format!("{k}{v}")), "{k}{v}");
    }
    assert!(text.contains(&format!("`SHUTDOWN` = {}.", Phase::Shutdown as u32)));
    // The C header.
    assert!(text.contains(&format!(
        "#define FGRL_LAYOUT_FINGERPRINT {LAYOUT_FINGERPRINT:#018x}ull"
    )));
    assert!(text.contains(&format!(
        "#define FGRL_PROTOCOL_VERSION {PROTOCOL_VERSION}u"
    )));
    let sizes: BTreeMap<String, usize> = code()
        .iter()
        .map(|l| (l.name.replace("fgrl.", "fgrl_"), l.size))
        .collect();
    let mut checked = 0;
    for line in text.lines() {
        if let Some(rest) = line.strip_prefix("_Static_assert(sizeof(") {
            let (name, rest) = rest.split_once(')').unwrap();
            let n: usize = rest
                .trim_start_matches(" == ")
                .split(',')
                .next()
                .unwrap()
                .parse()
                .unwrap();
            assert_eq!(Some(&n), sizes.get(name), "C header: {name}");
            checked += 1;
        }
    }
    assert_eq!(checked, 7, "the C header's size checks");
}

/// Every place the prose names the protocol version says this build's.
fn version_mentions(text: &str) -> Vec<(String, u32)> {
    let patterns = [
        "Protocol version described here: **",
        "`version` = ",
        "JoinRequest{version ",
        "FGRL_PROTOCOL_VERSION ",
    ];
    let mut out = Vec::new();
    for p in patterns {
        for (at, _) in text.match_indices(p) {
            let digits: String = text[at + p.len()..]
                .chars()
                .take_while(char::is_ascii_digit)
                .collect();
            if let Ok(v) = digits.parse() {
                out.push((p.to_string(), v));
            }
        }
    }
    out
}

#[test]
fn the_prose_names_one_protocol_version() {
    let text = doc();
    let found = version_mentions(&text);
    // The title line, section 4 step 4, the outline and the C header.
    assert!(found.len() >= 4, "{found:?}");
    for (p, v) in &found {
        assert_eq!(*v, PROTOCOL_VERSION, "`{p}{v}` in docs/protocol.md");
    }
    // The check fails on a stale version.
    let stale = text.replacen(
        &format!("`version` = {PROTOCOL_VERSION}"),
        &format!("`version` = {}", PROTOCOL_VERSION - 1),
        1,
    );
    assert!(version_mentions(&stale)
        .iter()
        .any(|(_, v)| *v != PROTOCOL_VERSION));
}

/// The rows of the "Service settings" table: setting → value.
fn service_rows(text: &str) -> BTreeMap<String, String> {
    let start = text
        .find("### Service settings")
        .expect("a Service settings section");
    let end = start + text[start..].find("\n### ").unwrap_or(text.len() - start);
    text[start..end]
        .lines()
        .filter_map(cells)
        .filter(|c| c.len() == 2)
        .map(|c| (c[0].clone(), c[1].clone()))
        .collect()
}

fn check_service_settings(text: &str) -> Result<(), String> {
    let rows = service_rows(text);
    let get = |k: &str| rows.get(k).cloned().ok_or(format!("no row `{k}`"));
    let first_number = |v: &str| -> Option<usize> {
        v.split(|c: char| !c.is_ascii_digit())
            .find(|w| !w.is_empty())
            .and_then(|w| w.parse().ok())
    };
    let want = [
        ("history size", service::HISTORY_SIZE),
        (
            "subscriber max buffer size",
            service::SUBSCRIBER_MAX_BUFFER_SIZE,
        ),
        (
            "subscriber max borrowed samples",
            service::SUBSCRIBER_MAX_BORROWED_SAMPLES,
        ),
        ("max publishers", service::JOIN_PUBLISHERS),
        ("max subscribers", service::REPLY_SUBSCRIBERS),
        ("max nodes", service::JOIN_MAX_NODES),
    ];
    for (k, v) in want {
        let row = get(k)?;
        if first_number(&row) != Some(v) {
            return Err(format!("`{k}`: the document says {row:?}, the code {v}"));
        }
    }
    let nodes = get("max nodes")?;
    let other = format!("{} for every other channel", service::ONE_TO_ONE_MAX_NODES);
    if !nodes.contains(&other) {
        return Err(format!("`max nodes`: {nodes:?} lacks {other:?}"));
    }
    for (channel, p, s) in [
        ("join", service::JOIN_PUBLISHERS, 1),
        ("join/reply", 1, service::REPLY_SUBSCRIBERS),
    ] {
        if service::max_nodes(p, s) != service::JOIN_MAX_NODES {
            return Err(format!("{channel}: max nodes differ"));
        }
    }
    // The channel table's port counts.
    for line in text.lines().filter_map(cells) {
        if line.len() == 6 && (line[0] == "join" || line[0] == "join/reply") {
            let (p, s) = if line[0] == "join" {
                (service::JOIN_PUBLISHERS, 1)
            } else {
                (1, service::REPLY_SUBSCRIBERS)
            };
            if line[4] != p.to_string() || line[5] != s.to_string() {
                return Err(format!("channel {}: ports {:?}", line[0], &line[4..]));
            }
        }
    }
    Ok(())
}

#[test]
fn the_service_settings_are_the_codes() {
    let text = doc();
    check_service_settings(&text).unwrap();
    // The check fails on a wrong setting.
    for (from, to) in [
        ("| max nodes | 162", "| max nodes | 20"),
        (
            "| subscriber max buffer size | 4",
            "| subscriber max buffer size | 8",
        ),
        ("| history size | 0", "| history size | 1"),
    ] {
        assert!(text.contains(from), "{from}");
        let wrong = text.replacen(from, to, 1);
        assert!(check_service_settings(&wrong).is_err(), "{to} passed");
    }
}
