//! The messages between the trainer and its worker hosts, their key
//! expressions, and the admission rule (token, protocol version, run id).
//!
//! Every message is MessagePack (`rmp-serde`, exact for `f64`). Keys, all
//! under `fgrl/cluster`:
//!
//! | key | kind | from → to | what |
//! | --- | --- | --- | --- |
//! | `fgrl/cluster/join` | query | host → trainer | [`Hello`], answered by [`JoinReply`] |
//! | `fgrl/cluster/<run>/trainer` | liveliness | trainer | present while the trainer runs |
//! | `fgrl/cluster/<run>/alive/<host>` | liveliness | host | present while the host runs |
//! | `fgrl/cluster/<run>/host/<host>/part` | put | trainer → host | [`PartMsg`] |
//! | `fgrl/cluster/<run>/returns` | put | host → trainer | [`ReturnsMsg`] |
//! | `fgrl/cluster/<run>/beat` | put | host → trainer | [`Beat`], every second |
//! | `fgrl/cluster/<run>/bye` | put | trainer → hosts | the run is over |
//!
//! `<host>` is the host's id as 16 hex digits.

use serde::{Deserialize, Serialize};

use fgrl_trainer::SamplingRecipe;

/// Goes up with any change of meaning or layout of a message here.
/// 2: [`hash_sets`] hashes words, not bytes.
pub(crate) const CLUSTER_PROTOCOL: u32 = 2;

/// Where hosts ask to join.
pub(crate) const JOIN_KEY: &str = "fgrl/cluster/join";

/// The trainer's presence token of run `run`.
pub(crate) fn trainer_key(run: &str) -> String {
    format!("fgrl/cluster/{run}/trainer")
}
/// Host `host`'s presence token.
pub(crate) fn alive_key(run: &str, host: u64) -> String {
    format!("fgrl/cluster/{run}/alive/{host:016x}")
}
/// Every host's presence token of run `run`.
pub(crate) fn alive_all(run: &str) -> String {
    format!("fgrl/cluster/{run}/alive/*")
}
/// The host id of a presence key.
pub(crate) fn host_of_alive(key: &str) -> Option<u64> {
    u64::from_str_radix(key.rsplit('/').next()?, 16).ok()
}
/// Where host `host` receives parts.
pub(crate) fn part_key(run: &str, host: u64) -> String {
    format!("fgrl/cluster/{run}/host/{host:016x}/part")
}
/// Where the trainer receives returns.
pub(crate) fn returns_key(run: &str) -> String {
    format!("fgrl/cluster/{run}/returns")
}
/// Where the trainer receives heartbeats.
pub(crate) fn beat_key(run: &str) -> String {
    format!("fgrl/cluster/{run}/beat")
}

/// Where the trainer says that the run is over (the hosts stop).
pub(crate) fn bye_key(run: &str) -> String {
    format!("fgrl/cluster/{run}/bye")
}

/// A host asks to join.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(crate) struct Hello {
    /// [`CLUSTER_PROTOCOL`] of the host's build.
    pub protocol: u32,
    /// The fgrl layout fingerprint of the host's build (its policy process
    /// speaks the local protocol of that build).
    pub fingerprint: u64,
    /// The token the host presents.
    pub token: String,
    /// The run the host wants (`None`: whichever run the trainer runs).
    pub run_id: Option<String>,
    /// The host's id (random per host process).
    pub host: u64,
    /// Environment slots the host offers.
    pub slots: u32,
    /// The host's name, for logs.
    pub name: String,
    /// False: only asks whether it would be admitted, and for the config
    /// (the host starts its policy and simulators from it); true: ready for
    /// parts, the trainer may send them from now on.
    pub ready: bool,
}

/// The trainer's answer to a [`Hello`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum JoinReply {
    /// Joined.
    Welcome {
        /// The run's id.
        run_id: String,
        /// The trainer process's session (a restarted trainer has another).
        trainer_session: u64,
        /// The resolved config (TOML) the host's policy and simulators run.
        config_toml: String,
    },
    /// Refused; the reason names what differed.
    Refused {
        /// Why.
        reason: String,
    },
}

/// The parameters of a part: rebuilt from the generation's distribution,
/// or given.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(crate) enum PartParams {
    /// Rebuild the training sets from the generation's [`SamplingRecipe`];
    /// the leading evaluation (if any) runs the recipe's means.
    Recipe {
        /// The recipe; `None` when this host was sent it with an earlier
        /// part of the same generation (it keeps the last one).
        recipe: Option<Box<SamplingRecipe>>,
        /// Hash ([`hash_sets`]) of the part's sets as the trainer has them,
        /// the evaluation's means first: the host checks its rebuild.
        hash: u64,
    },
    /// The part's sets themselves (`[set][level]`, the evaluation's means
    /// first): for full covariance, for an evaluation alone, and for a
    /// host whose rebuild did not match.
    Explicit {
        /// The sets.
        sets: Vec<Vec<Vec<f32>>>,
    },
}

/// A part of a batch for one host.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(crate) struct PartMsg {
    /// The trainer process's session.
    pub trainer_session: u64,
    /// The batch's sequence number in this trainer process.
    pub batch: u64,
    /// Index of the part in the batch.
    pub part: u32,
    /// Generation of the batch.
    pub generation: u64,
    /// True for an evaluation batch (of the means), false for training.
    pub eval: bool,
    /// The run's seed.
    pub run_seed: u64,
    /// Common random numbers.
    pub common_seeds: bool,
    /// Episodes per set.
    pub episodes_per_set: u32,
    /// Evaluation episodes of generation `generation - 1` leading the part.
    pub lead_eval: u32,
    /// The batch's index of the part's first set.
    pub first_set: u32,
    /// Sets in the part.
    pub num_sets: u32,
    /// The parameters.
    pub params: PartParams,
    /// Wall-clock send time, ns since the Unix epoch (cross-host hop).
    pub sent_unix_ns: u64,
}

/// One episode's outcome.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(crate) struct WireReturn {
    /// Return of each level.
    pub returns: Vec<f64>,
    /// Environment steps.
    pub steps: u64,
    /// Which figures are set (`fgrl_ipc::protocol::flags`).
    pub flags: u32,
    /// Success.
    pub success: f32,
    /// NMI.
    pub nmi: f32,
}

/// What a host sends back for a part.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(crate) struct ReturnsMsg {
    /// The host.
    pub host: u64,
    /// The trainer session the part came from.
    pub trainer_session: u64,
    /// The batch.
    pub batch: u64,
    /// The part.
    pub part: u32,
    /// The outcome.
    pub outcome: PartOutcome,
    /// The part's [`PartMsg::sent_unix_ns`], echoed (the trainer times the
    /// hop to the host from it).
    pub part_sent_unix_ns: u64,
    /// Wall-clock time the host received the part, ns since the epoch.
    pub recv_unix_ns: u64,
    /// Wall-clock time the host sent this, ns since the epoch.
    pub sent_unix_ns: u64,
}

/// A part's outcome.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(crate) enum PartOutcome {
    /// Every job's result, in job order.
    Done(Vec<WireReturn>),
    /// The host's rebuild of the candidates does not match the trainer's
    /// (another build or CPU): send this host explicit parameters.
    RecipeMismatch,
    /// The host could not run the part (it names why); it runs elsewhere.
    Failed(String),
}

/// A host's heartbeat.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(crate) struct Beat {
    /// The host.
    pub host: u64,
}

/// Encodes a message.
pub fn encode<T: Serialize>(m: &T) -> Vec<u8> {
    rmp_serde::to_vec(m).expect("cluster messages serialise")
}

/// Decodes a message.
pub fn decode<T: for<'de> Deserialize<'de>>(b: &[u8]) -> Result<T, String> {
    rmp_serde::from_slice(b).map_err(|e| format!("undecodable cluster message: {e}"))
}

/// A hash of the bits of every value of `sets`, in order, and of each
/// level's length: a multiply-rotate step per 64-bit word (two values).
/// Each step is a bijection of the state, so a set that differs in one word
/// always hashes differently; byte-wise FNV-1a cost the trainer and each host
/// a few ms a generation at Walker's 813k values.
pub(crate) fn hash_sets<'a>(sets: impl IntoIterator<Item = &'a Vec<Vec<f32>>>) -> u64 {
    const K: u64 = 0x9e37_79b9_7f4a_7c15;
    let step = |h: u64, w: u64| (h ^ w).wrapping_mul(K).rotate_left(27);
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for set in sets {
        for level in set {
            h = step(h, level.len() as u64);
            let mut pairs = level.chunks_exact(2);
            for p in &mut pairs {
                h = step(
                    h,
                    u64::from(p[0].to_bits()) | u64::from(p[1].to_bits()) << 32,
                );
            }
            if let [last] = pairs.remainder() {
                h = step(h, u64::from(last.to_bits()));
            }
        }
    }
    h
}

/// What the trainer admits: its run id, its token, this build's protocol.
#[derive(Clone, Debug)]
pub(crate) struct Admission {
    /// The run's id.
    pub run_id: String,
    /// The run's token.
    pub token: String,
}

impl Admission {
    /// `None` when `hello` may join; else the refusal, naming what differed.
    pub(crate) fn refuse(&self, hello: &Hello) -> Option<String> {
        if hello.protocol != CLUSTER_PROTOCOL {
            return Some(format!(
                "protocol version differs: the host speaks cluster protocol {}, the trainer {CLUSTER_PROTOCOL}",
                hello.protocol
            ));
        }
        if hello.fingerprint != fgrl_ipc::protocol::LAYOUT_FINGERPRINT {
            return Some(format!(
                "protocol version differs: the host's fgrl build has layout fingerprint {:016x}, the trainer's {:016x} (mixed fgrl builds?)",
                hello.fingerprint,
                fgrl_ipc::protocol::LAYOUT_FINGERPRINT
            ));
        }
        if let Some(id) = &hello.run_id {
            if id != &self.run_id {
                return Some(format!(
                    "run id differs: the host asked for run {id:?}, this trainer runs {:?}",
                    self.run_id
                ));
            }
        }
        if !constant_time_eq(hello.token.as_bytes(), self.token.as_bytes()) {
            return Some("token differs: the host presented a wrong token for this run".into());
        }
        None
    }
}

/// Compares without an early exit on the first differing byte.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Wall-clock ns since the Unix epoch.
pub(crate) fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hello() -> Hello {
        Hello {
            protocol: CLUSTER_PROTOCOL,
            fingerprint: fgrl_ipc::protocol::LAYOUT_FINGERPRINT,
            token: "s3cret".into(),
            run_id: None,
            host: 7,
            slots: 8,
            name: "h".into(),
            ready: true,
        }
    }

    #[test]
    fn a_refusal_names_what_differed() {
        let a = Admission {
            run_id: "run-a".into(),
            token: "s3cret".into(),
        };
        assert_eq!(a.refuse(&hello()), None);
        let wrong = |f: fn(&mut Hello)| {
            let mut h = hello();
            f(&mut h);
            a.refuse(&h).expect("refused")
        };
        assert!(wrong(|h| h.token = "guess".into()).contains("token"));
        assert!(wrong(|h| h.protocol += 1).contains("protocol version"));
        assert!(wrong(|h| h.fingerprint ^= 1).contains("protocol version"));
        assert!(wrong(|h| h.run_id = Some("run-b".into())).contains("run id"));
        let mut h = hello();
        h.run_id = Some("run-a".into());
        assert_eq!(a.refuse(&h), None);
    }

    #[test]
    fn messages_round_trip_and_keys_parse() {
        let m = ReturnsMsg {
            host: 3,
            trainer_session: 4,
            batch: 5,
            part: 6,
            outcome: PartOutcome::Done(vec![WireReturn {
                returns: vec![0.1, f64::MIN_POSITIVE],
                steps: 9,
                flags: 1,
                success: 1.0,
                nmi: 0.5,
            }]),
            part_sent_unix_ns: 1,
            recv_unix_ns: 2,
            sent_unix_ns: 3,
        };
        assert_eq!(decode::<ReturnsMsg>(&encode(&m)).unwrap(), m);
        assert!(decode::<ReturnsMsg>(b"junk").is_err());
        assert_eq!(host_of_alive(&alive_key("r", 0xabc)), Some(0xabc));
        let a = vec![vec![vec![1.0f32, 2.0, 3.0]]];
        for (i, j) in [(0, 0), (0, 1), (0, 2)] {
            let mut b = a.clone();
            b[i][0][j] = f32::from_bits(b[i][0][j].to_bits() ^ 1);
            assert_ne!(hash_sets(&a), hash_sets(&b), "value {j}");
        }
        // The same values split into other levels are other sets.
        let split = vec![vec![vec![1.0f32], vec![2.0, 3.0]]];
        assert_ne!(hash_sets(&a), hash_sets(&split));
        assert_eq!(hash_sets(&a), hash_sets(&a.clone()));
    }
}
