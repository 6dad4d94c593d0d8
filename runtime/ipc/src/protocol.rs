//! The wire protocol of the multi-process runtime: every payload that crosses
//! a process boundary, in one module.
//!
//! All types are `#[repr(C)]`, contain only fixed-width numbers and fixed
//! arrays, and carry an explicit iceoryx2 type name (`fgrl.*`), so an
//! external simulator written in C or C++ can speak the protocol by mirroring
//! these structs. iceoryx2 compares type name, size and alignment when a port
//! opens a service; on top of that every header carries [`PROTOCOL_VERSION`]
//! and [`LAYOUT_FINGERPRINT`], checked by [`check_peer`].
//!
//! Channels of a run `ID` (service names `fgrl/ID/<channel>`, each a
//! publish-subscribe service paired with an event service of the same name;
//! `docs/protocol.md` documents every field):
//!
//! | channel | from → to | user header | payload slice |
//! | --- | --- | --- | --- |
//! | `join` | simulators → policy | [`JoinRequest`] | `u32`: `2 × num_edges` node indices |
//! | `join/reply` | policy → simulators | [`JoinReply`] | `u8`: a UTF-8 message |
//! | `sim<seat>/<session>/obs` | simulator → policy | [`ObsHeader`] | `f32`: `num_slots` × `obs_len` |
//! | `sim<seat>/<session>/act` | policy → simulator | [`ActHeader`] | `f32`: `num_slots` × `action_len` |
//! | `params` | trainer → policy | [`ParamsHeader`] | `f32`: `num_sets` × Σ level sizes |
//! | `returns` | policy → trainer | [`ReturnsHeader`] | [`EpisodeReturn`] per episode (none for a hello) |
//!
//! A simulator joins by declaring its agent ([`JoinRequest`]); an accepted
//! one gets a seat and a session, which name its two channels (see
//! [`crate::channels::session`]). One sample on a session's `obs` channel carries the
//! observations, rewards and episode flags of *every* slot of that simulator
//! (one wake-up per policy step, not per slot). Episode seeds are not sent
//! per job: they are a function of the [`ParamsHeader`]
//! ([`ParamsHeader::episode_seed`]), the same function the in-process
//! trainer uses, which is what makes `fgrl launch` reproduce `fgrl train`
//! exactly, and what lets the episodes of a lost simulator run again
//! elsewhere with the same result.

use iceoryx2::prelude::ZeroCopySend;

use crate::seeds::{batch_episode_seed, batch_job, eval_episode_seed};

/// Version of the protocol; bump on any change of meaning or layout.
pub const PROTOCOL_VERSION: u32 = 3;
/// Most hierarchy levels a message can describe.
pub const MAX_LEVELS: usize = 8;
/// Most environment slots one simulator process can host.
pub const MAX_SLOTS: usize = 64;

/// What a parameter batch is for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum Phase {
    /// Training episodes of a generation's candidates.
    Train = 0,
    /// Evaluation episodes of the means after the update.
    Eval = 1,
    /// No work: the run is over, every process stops.
    Shutdown = 2,
}

impl Phase {
    /// Decodes the wire value.
    pub fn from_wire(v: u32) -> Option<Phase> {
        match v {
            0 => Some(Phase::Train),
            1 => Some(Phase::Eval),
            2 => Some(Phase::Shutdown),
            _ => None,
        }
    }
}

/// trainer → policy: the parameter sets of one phase of one generation.
///
/// The payload holds `num_sets` parameter sets back to back; a set is its
/// levels' vectors back to back (`level_sizes[0]` values for level 0, …).
/// Job `j` of the batch runs set `j / episodes_per_set`, episode
/// `j % episodes_per_set`, with seed [`ParamsHeader::episode_seed`].
///
/// A training batch may lead with the evaluation of the previous
/// generation's means (`lead_eval_episodes` > 0): the payload then starts
/// with one more set, those means, and jobs `0..lead_eval_episodes` are its
/// evaluation episodes (tagged generation − 1, [`Phase::Eval`], set 0); the
/// training jobs follow. [`ParamsHeader::job`] maps a job to all of it.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
#[type_name("fgrl.ParamsHeader")]
pub struct ParamsHeader {
    /// [`PROTOCOL_VERSION`].
    pub version: u32,
    /// [`Phase`] as `u32`.
    pub phase: u32,
    /// [`LAYOUT_FINGERPRINT`].
    pub fingerprint: u64,
    /// Generation index (0-based).
    pub generation: u64,
    /// The run's master seed.
    pub run_seed: u64,
    /// Monotonic send time, ns (see [`now_ns`]).
    pub sent_ns: u64,
    /// Parameter sets in the payload (population for training, 1 for evaluation).
    pub num_sets: u32,
    /// Episodes per set.
    pub episodes_per_set: u32,
    /// 1 when all sets share episode seeds (common random numbers).
    pub common_seeds: u32,
    /// Levels used in `level_sizes`.
    pub num_levels: u32,
    /// Parameter count of each level.
    pub level_sizes: [u32; MAX_LEVELS],
    /// Random id of the trainer process that sent the batch (a restarted
    /// trainer has a new one; the policy then drops the old batch).
    pub trainer_session: u64,
    /// Evaluation episodes of the previous generation's means that lead a
    /// training batch (0: none).
    pub lead_eval_episodes: u32,
    /// The generation's index of the payload's first training set (0 for
    /// a whole generation). `fgrl cluster` sends a worker host's policy a
    /// contiguous part of a generation, sets `reserved .. reserved +
    /// num_sets`; their tags and seeds are those of the whole generation.
    /// (The field keeps its name so that the layout, and every peer's
    /// fingerprint, stay as they are; 0 means what it always did.)
    pub reserved: u32,
}

impl Default for ParamsHeader {
    fn default() -> Self {
        ParamsHeader {
            version: PROTOCOL_VERSION,
            phase: Phase::Shutdown as u32,
            fingerprint: LAYOUT_FINGERPRINT,
            generation: 0,
            run_seed: 0,
            sent_ns: 0,
            num_sets: 0,
            episodes_per_set: 0,
            common_seeds: 0,
            num_levels: 0,
            level_sizes: [0; MAX_LEVELS],
            trainer_session: 0,
            lead_eval_episodes: 0,
            reserved: 0,
        }
    }
}

impl ParamsHeader {
    /// Values in one parameter set.
    pub fn set_len(&self) -> usize {
        self.level_sizes[..self.num_levels as usize]
            .iter()
            .map(|&n| n as usize)
            .sum()
    }
    /// True when `other` is the same batch (a resend): the same trainer
    /// session, generation and phase, and the same part of the generation
    /// (its first set, [`Self::reserved`]).
    pub fn same_batch(&self, other: &ParamsHeader) -> bool {
        self.trainer_session == other.trainer_session
            && self.generation == other.generation
            && self.phase == other.phase
            && self.reserved == other.reserved
    }
    /// Episode jobs in the batch (leading evaluation episodes included).
    pub fn num_jobs(&self) -> usize {
        self.lead_eval_episodes as usize + self.num_sets as usize * self.episodes_per_set as usize
    }
    /// Parameter sets in the payload (the leading evaluation's means included).
    pub fn payload_sets(&self) -> usize {
        self.num_sets as usize + usize::from(self.lead_eval_episodes > 0)
    }
    /// The index in the payload of job `j`'s parameter set (what [`Self::job`]
    /// gives as `payload_set`, without deriving the tag and the seed).
    pub fn payload_set(&self, j: usize) -> usize {
        let lead = self.lead_eval_episodes as usize;
        if j < lead {
            0
        } else {
            (j - lead) / self.episodes_per_set.max(1) as usize + usize::from(lead > 0)
        }
    }
    /// What job `j` runs: its tag, its seed and its set's index in the payload.
    pub fn job(&self, j: usize) -> Job {
        let lead = self.lead_eval_episodes as usize;
        if j < lead {
            let generation = self.generation.saturating_sub(1);
            return Job {
                tag: EpisodeTag {
                    generation,
                    phase: Phase::Eval as u32,
                    set: 0,
                    episode: j as u32,
                    reserved: 0,
                },
                seed: eval_episode_seed(self.run_seed, generation, j as u64),
                payload_set: self.payload_set(j),
            };
        }
        let (set, episode, seed) = if self.reserved == 0 {
            batch_job(
                self.run_seed,
                self.generation,
                self.phase == Phase::Eval as u32,
                self.common_seeds != 0,
                self.episodes_per_set as usize,
                j - lead,
            )
        } else {
            // A part of a generation: set numbers (and seeds) count from its first set.
            let eps = self.episodes_per_set.max(1) as usize;
            let set = self.reserved as usize + (j - lead) / eps;
            let episode = (j - lead) % eps;
            (set, episode, self.episode_seed(set, episode))
        };
        Job {
            tag: EpisodeTag {
                generation: self.generation,
                phase: self.phase,
                set: set as u32,
                episode: episode as u32,
                reserved: 0,
            },
            seed,
            payload_set: self.payload_set(j),
        }
    }
    /// The seed of episode `episode` of set `set` (the in-process trainer's rule).
    pub fn episode_seed(&self, set: usize, episode: usize) -> u64 {
        batch_episode_seed(
            self.run_seed,
            self.generation,
            self.phase == Phase::Eval as u32,
            self.common_seeds != 0,
            set as u64,
            episode as u64,
        )
    }
}

/// One job of a batch ([`ParamsHeader::job`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Job {
    /// The tag its slot carries.
    pub tag: EpisodeTag,
    /// Its episode seed.
    pub seed: u64,
    /// Index of its parameter set in the payload.
    pub payload_set: usize,
}

/// Flags of an episode or a step ([`SlotReport::flags`], [`EpisodeReturn::flags`]).
pub mod flags {
    /// The episode ended by the task's rule.
    pub const TERMINATED: u32 = 1;
    /// The episode ended by the step limit.
    pub const TRUNCATED: u32 = 2;
    /// `success` holds a value.
    pub const HAS_SUCCESS: u32 = 4;
    /// `nmi` holds a value.
    pub const HAS_NMI: u32 = 8;
}

/// What a slot does on this step ([`SlotCommand::kind`], [`SlotReport::kind`]).
pub mod slot_kind {
    /// Nothing: the slot has no episode.
    pub const IDLE: u32 = 0;
    /// Start an episode from `seed` (the report holds the first observation).
    pub const RESET: u32 = 1;
    /// Apply the slot's action row (the report holds reward, flags and the next observation).
    pub const STEP: u32 = 2;
}

/// Which episode a slot is running: echoed from command to report.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("fgrl.EpisodeTag")]
pub struct EpisodeTag {
    /// Generation index.
    pub generation: u64,
    /// [`Phase`] as `u32`.
    pub phase: u32,
    /// Parameter set (the candidate in training).
    pub set: u32,
    /// Episode index within the set.
    pub episode: u32,
    /// Padding (zero).
    pub reserved: u32,
}

/// policy → simulator: what one slot does.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("fgrl.SlotCommand")]
pub struct SlotCommand {
    /// [`slot_kind`].
    pub kind: u32,
    /// Padding (zero).
    pub reserved: u32,
    /// Reset seed (for [`slot_kind::RESET`]).
    pub seed: u64,
    /// The episode.
    pub tag: EpisodeTag,
}

/// simulator → policy: what one slot did.
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("fgrl.SlotReport")]
pub struct SlotReport {
    /// [`slot_kind`] of the command that was carried out.
    pub kind: u32,
    /// [`flags`] of the step (and of the episode's figures when it ended).
    pub flags: u32,
    /// Extrinsic reward of the step.
    pub reward: f32,
    /// Episode success (with [`flags::HAS_SUCCESS`], when the episode ended).
    pub success: f32,
    /// Episode NMI (with [`flags::HAS_NMI`], when the episode ended).
    pub nmi: f32,
    /// Padding (zero).
    pub reserved: u32,
    /// The episode.
    pub tag: EpisodeTag,
}

/// The first non-finite value of an observation batch ([`first_non_finite`]).
#[derive(Clone, Debug, PartialEq)]
pub struct NonFinite {
    /// The slot.
    pub slot: usize,
    /// The field: `reward`, `success`, `nmi`, or `observation[node n][i]`.
    pub field: String,
    /// The value (NaN or ±inf).
    pub value: f32,
}

impl std::fmt::Display for NonFinite {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "slot {} sent {} = {} (every value must be finite)",
            self.slot, self.field, self.value
        )
    }
}

/// True for NaN and ±inf: the exponent bits all set. On the bits, so that
/// the loop over a row is integer work the compiler vectorises.
#[inline]
fn non_finite_bits(v: f32) -> bool {
    v.to_bits() & 0x7f80_0000 == 0x7f80_0000
}

/// Checks one observation batch in one pass: the reward of every `STEP`
/// report, `success` and `nmi` where their flags say they are set, and the
/// observation row (`obs_len` values, `obs_dim` per node) of every slot
/// reporting `RESET` or `STEP`. Idle slots and slots from `reports.len()`
/// on are not read. Returns the first non-finite value, located.
pub fn first_non_finite(
    reports: &[SlotReport],
    payload: &[f32],
    obs_len: usize,
    obs_dim: usize,
) -> Option<NonFinite> {
    for (k, r) in reports.iter().enumerate() {
        if r.kind != slot_kind::RESET && r.kind != slot_kind::STEP {
            continue;
        }
        let bad = |field: &str, value: f32| NonFinite {
            slot: k,
            field: field.to_string(),
            value,
        };
        if r.kind == slot_kind::STEP && !r.reward.is_finite() {
            return Some(bad("reward", r.reward));
        }
        if r.flags & flags::HAS_SUCCESS != 0 && !r.success.is_finite() {
            return Some(bad("success", r.success));
        }
        if r.flags & flags::HAS_NMI != 0 && !r.nmi.is_finite() {
            return Some(bad("nmi", r.nmi));
        }
        let Some(row) = payload.get(k * obs_len..(k + 1) * obs_len) else {
            continue; // a short payload is refused by its length check
        };
        // One pass over the row with no branch per value; the slow search
        // below runs only for a row that holds a non-finite value.
        if row.iter().fold(false, |any, &v| any | non_finite_bits(v)) {
            let i = row.iter().position(|&v| non_finite_bits(v)).unwrap_or(0);
            let d = obs_dim.max(1);
            return Some(bad(
                &format!("observation[node {}][{}]", i / d, i % d),
                row[i],
            ));
        }
    }
    None
}

/// simulator → policy: header of one observation batch for all slots.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
#[type_name("fgrl.ObsHeader")]
pub struct ObsHeader {
    /// [`PROTOCOL_VERSION`].
    pub version: u32,
    /// Simulator index.
    pub sim_id: u32,
    /// [`LAYOUT_FINGERPRINT`].
    pub fingerprint: u64,
    /// Step counter of this simulator (answers the act batch of the same step).
    pub step: u64,
    /// Monotonic time the simulator published this batch, ns.
    pub sim_sent_ns: u64,
    /// Slots in use (rows of the payload).
    pub num_slots: u32,
    /// Values per slot in the payload.
    pub obs_len: u32,
    /// One report per slot.
    pub slots: [SlotReport; MAX_SLOTS],
}

impl Default for ObsHeader {
    fn default() -> Self {
        ObsHeader {
            version: PROTOCOL_VERSION,
            sim_id: 0,
            fingerprint: LAYOUT_FINGERPRINT,
            step: 0,
            sim_sent_ns: 0,
            num_slots: 0,
            obs_len: 0,
            slots: [SlotReport::default(); MAX_SLOTS],
        }
    }
}

/// What the whole simulator does ([`ActHeader::control`]).
pub mod control {
    /// Carry out the slot commands.
    pub const RUN: u32 = 0;
    /// Stop the process (the run is over).
    pub const SHUTDOWN: u32 = 1;
}

/// policy → simulator: header of one action batch for all slots.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
#[type_name("fgrl.ActHeader")]
pub struct ActHeader {
    /// [`PROTOCOL_VERSION`].
    pub version: u32,
    /// Simulator index.
    pub sim_id: u32,
    /// [`LAYOUT_FINGERPRINT`].
    pub fingerprint: u64,
    /// Step counter: the simulator answers with an [`ObsHeader`] of the same step.
    pub step: u64,
    /// Echo of the observation batch's `sim_sent_ns` this answers (0 for the first).
    pub obs_sent_ns: u64,
    /// Monotonic time the policy received that batch, ns.
    pub policy_recv_ns: u64,
    /// Monotonic time the policy had computed these actions, ns.
    pub policy_done_ns: u64,
    /// [`control`].
    pub control: u32,
    /// Values per slot in the payload.
    pub action_len: u32,
    /// Slots in use.
    pub num_slots: u32,
    /// Padding (zero).
    pub reserved: u32,
    /// One command per slot.
    pub slots: [SlotCommand; MAX_SLOTS],
}

impl Default for ActHeader {
    fn default() -> Self {
        ActHeader {
            version: PROTOCOL_VERSION,
            sim_id: 0,
            fingerprint: LAYOUT_FINGERPRINT,
            step: 0,
            obs_sent_ns: 0,
            policy_recv_ns: 0,
            policy_done_ns: 0,
            control: control::RUN,
            action_len: 0,
            num_slots: 0,
            reserved: 0,
            slots: [SlotCommand::default(); MAX_SLOTS],
        }
    }
}

/// What a `returns` sample is ([`ReturnsHeader::kind`]).
pub mod returns_kind {
    /// The returns of a finished batch (payload: one [`super::EpisodeReturn`] per job).
    pub const RETURNS: u32 = 0;
    /// The policy is up: sent when it starts, every liveness tick while it
    /// has no batch, and when it accepts one (`has_batch` = 1, naming the
    /// batch in `trainer_session` / `generation` / `phase`). Empty payload.
    pub const HELLO: u32 = 1;
}

/// policy → trainer: header of the returns of one phase of one generation,
/// or a hello ([`returns_kind`]).
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
#[type_name("fgrl.ReturnsHeader")]
pub struct ReturnsHeader {
    /// [`PROTOCOL_VERSION`].
    pub version: u32,
    /// [`Phase`] as `u32`.
    pub phase: u32,
    /// [`LAYOUT_FINGERPRINT`].
    pub fingerprint: u64,
    /// Generation index.
    pub generation: u64,
    /// Monotonic send time, ns.
    pub sent_ns: u64,
    /// Levels used in [`EpisodeReturn::returns`].
    pub num_levels: u32,
    /// Episodes in the payload (all jobs of the batch, in job order).
    pub num_episodes: u32,
    /// [`returns_kind`].
    pub kind: u32,
    /// 1 when the policy holds the batch named by `trainer_session`, `generation`, `phase`.
    pub has_batch: u32,
    /// Random id of the policy process (a restarted policy has a new one).
    pub policy_session: u64,
    /// The trainer session of the batch these returns (or this hello) are about.
    pub trainer_session: u64,
}

impl Default for ReturnsHeader {
    fn default() -> Self {
        ReturnsHeader {
            version: PROTOCOL_VERSION,
            phase: Phase::Train as u32,
            fingerprint: LAYOUT_FINGERPRINT,
            generation: 0,
            sent_ns: 0,
            num_levels: 0,
            num_episodes: 0,
            kind: returns_kind::RETURNS,
            has_batch: 0,
            policy_session: 0,
            trainer_session: 0,
        }
    }
}

/// policy → trainer: the per-level returns of one episode of one candidate.
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("fgrl.EpisodeReturn")]
pub struct EpisodeReturn {
    /// Generation, phase, parameter set (candidate) and episode.
    pub tag: EpisodeTag,
    /// Environment steps of the episode.
    pub steps: u64,
    /// [`flags`] of the episode's figures.
    pub flags: u32,
    /// Success (with [`flags::HAS_SUCCESS`]).
    pub success: f32,
    /// NMI (with [`flags::HAS_NMI`]).
    pub nmi: f32,
    /// Padding (zero).
    pub reserved: u32,
    /// Return of each level (index 0 = workers).
    pub returns: [f64; MAX_LEVELS],
}

// ---------------------------------------------------------------- joining

/// [`JoinRequest::seat`] of a simulator that takes any free external seat.
pub const ANY_SEAT: u32 = u32::MAX;
/// Simulators that may wait on the `join` channel at once.
pub const JOIN_PORTS: usize = 80;
/// Longest simulator name and morphology name in a [`JoinRequest`], bytes.
pub const NAME_LEN: usize = 64;

/// The settings of every service of a run, one place for all sides: the
/// first process to open a service creates it with these, and iceoryx2 lets
/// a later one open it only if it offers at least what that one asks for.
/// So a simulator that comes first must create with the same numbers
/// (`docs/protocol.md`, "Service settings"; `runtime/tests/protocol_doc.rs`
/// checks the document against these).
pub mod service {
    use super::JOIN_PORTS;

    /// Samples kept for late subscribers: none.
    pub const HISTORY_SIZE: usize = 0;
    /// Samples a subscriber's buffer holds before the oldest is dropped.
    pub const SUBSCRIBER_MAX_BUFFER_SIZE: usize = 4;
    /// Samples a subscriber may hold at once.
    pub const SUBSCRIBER_MAX_BORROWED_SAMPLES: usize = 2;
    /// The fewest nodes a service has room for (iceoryx2's default).
    pub const MIN_NODES: usize = 20;

    /// Nodes a service with room for `publishers` and `subscribers` ports
    /// has room for: every port's, plus as many for nodes that died and
    /// are not removed yet, at least [`MIN_NODES`].
    pub const fn max_nodes(publishers: usize, subscribers: usize) -> usize {
        let n = 2 * (publishers + subscribers);
        if n > MIN_NODES {
            n
        } else {
            MIN_NODES
        }
    }

    /// Publishers (and notifiers) of `join`: one per waiting simulator.
    pub const JOIN_PUBLISHERS: usize = JOIN_PORTS;
    /// Subscribers (and listeners) of `join/reply`: one per waiting simulator.
    pub const REPLY_SUBSCRIBERS: usize = JOIN_PORTS;
    /// Nodes of `join` and of `join/reply` (both services of each channel): 162.
    pub const JOIN_MAX_NODES: usize = max_nodes(JOIN_PORTS, 1);
    /// Nodes of every one-to-one channel (session, `params`, `returns`): 20.
    pub const ONE_TO_ONE_MAX_NODES: usize = max_nodes(1, 1);
}

/// Flags of a [`JoinRequest`].
pub mod join_flags {
    /// Started by `fgrl launch` (which restarts it when it dies); the policy
    /// may SIGKILL such a simulator when it hangs.
    pub const MANAGED: u32 = 1;
}

/// Answers of a [`JoinReply`].
pub mod join_status {
    /// The simulator has a seat: open the session channels.
    pub const ACCEPTED: u32 = 0;
    /// The simulator cannot serve this run; the payload says why.
    pub const REFUSED: u32 = 1;
}

/// simulator → policy on the `join` channel: "I want to serve this run; this
/// is my agent." The payload holds the agent's undirected edges as
/// `2 × num_edges` `u32` node indices (`i0, j0, i1, j1, …`).
///
/// The layouts of [`JoinRequest`] and [`JoinReply`] are frozen: they never
/// change between protocol versions (later versions may only give meaning to
/// reserved fields), so a simulator of any version can always be told, in
/// words, that its version differs.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
#[type_name("fgrl.JoinRequest")]
pub struct JoinRequest {
    /// The simulator's [`PROTOCOL_VERSION`].
    pub version: u32,
    /// [`join_flags`].
    pub flags: u32,
    /// The simulator's [`LAYOUT_FINGERPRINT`].
    pub fingerprint: u64,
    /// Random number chosen by the simulator, echoed by the reply.
    pub nonce: u64,
    /// Process id of the simulator (0 when not known).
    pub pid: u32,
    /// The seat asked for ([`ANY_SEAT`] for any free external seat).
    pub seat: u32,
    /// Environment slots the simulator hosts (1 to [`MAX_SLOTS`]).
    pub num_slots: u32,
    /// Nodes (limbs) of the agent.
    pub num_nodes: u32,
    /// Observation values per node.
    pub obs_dim: u32,
    /// Action values per node.
    pub action_dim: u32,
    /// Static feature values per node, included in `obs_dim`.
    pub feature_dim: u32,
    /// Undirected edges in the payload.
    pub num_edges: u32,
    /// Episode step limit (0: not declared).
    pub max_steps: u32,
    /// 0 for continuous actions (`action_dim` values in [-1, 1] per node);
    /// `n` ≥ 2 for one choice among `n` per node (`action_dim` is then 1:
    /// the chosen index as an f32).
    pub action_choices: u32,
    /// The simulator's name for messages (UTF-8, zero-padded).
    pub name: [u8; NAME_LEN],
    /// A morphology the agent follows, e.g. `walker_7_main` (UTF-8,
    /// zero-padded; empty when not declared).
    pub morphology: [u8; NAME_LEN],
}

impl Default for JoinRequest {
    fn default() -> Self {
        JoinRequest {
            version: PROTOCOL_VERSION,
            flags: 0,
            fingerprint: LAYOUT_FINGERPRINT,
            nonce: 0,
            pid: 0,
            seat: ANY_SEAT,
            num_slots: 0,
            num_nodes: 0,
            obs_dim: 0,
            action_dim: 0,
            feature_dim: 0,
            num_edges: 0,
            max_steps: 0,
            action_choices: 0,
            name: [0; NAME_LEN],
            morphology: [0; NAME_LEN],
        }
    }
}

/// policy → simulators on the `join/reply` channel: the answer to the
/// [`JoinRequest`] with the same `nonce`. The payload is a UTF-8 message
/// (why a request was refused; empty when accepted).
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
#[type_name("fgrl.JoinReply")]
pub struct JoinReply {
    /// The policy's [`PROTOCOL_VERSION`].
    pub version: u32,
    /// [`join_status`].
    pub status: u32,
    /// The policy's [`LAYOUT_FINGERPRINT`].
    pub fingerprint: u64,
    /// The request's nonce.
    pub nonce: u64,
    /// The session: names the simulator's channels (see [`crate::channels::session`]).
    pub session: u64,
    /// The seat given.
    pub seat: u32,
    /// Slots the policy will use (the request's `num_slots`).
    pub num_slots: u32,
    /// How long the policy waits for an answer to an action batch, ms.
    pub step_timeout_ms: u32,
    /// The run's episode step limit (`env.max_steps`, overrides included):
    /// the simulator truncates its episodes there (0: not set).
    pub max_steps: u32,
}

impl Default for JoinReply {
    fn default() -> Self {
        JoinReply {
            version: PROTOCOL_VERSION,
            status: join_status::REFUSED,
            fingerprint: LAYOUT_FINGERPRINT,
            nonce: 0,
            session: 0,
            seat: 0,
            num_slots: 0,
            step_timeout_ms: 0,
            max_steps: 0,
        }
    }
}

/// Writes `s` into a zero-padded name field, cut at a character boundary.
pub fn put_name(field: &mut [u8; NAME_LEN], s: &str) {
    *field = [0; NAME_LEN];
    let mut n = s.len().min(NAME_LEN);
    while !s.is_char_boundary(n) {
        n -= 1;
    }
    field[..n].copy_from_slice(&s.as_bytes()[..n]);
}

/// Reads a zero-padded name field.
pub fn get_name(field: &[u8; NAME_LEN]) -> String {
    let n = field.iter().position(|&b| b == 0).unwrap_or(NAME_LEN);
    String::from_utf8_lossy(&field[..n]).into_owned()
}

/// A random 64-bit id (sessions and nonces), never 0.
pub fn random_id() -> u64 {
    use rand::RngCore;
    rand::rng().next_u64().max(1)
}

/// Monotonic clock shared by all processes of the machine (`CLOCK_MONOTONIC`), ns.
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Checks a peer's version and layout fingerprint.
pub fn check_peer(what: &str, version: u32, fingerprint: u64) -> Result<(), String> {
    if version != PROTOCOL_VERSION || fingerprint != LAYOUT_FINGERPRINT {
        return Err(format!(
            "{what}: protocol version {version} / layout {fingerprint:#018x}, \
             expected {PROTOCOL_VERSION} / {LAYOUT_FINGERPRINT:#018x} (mixed fgrl builds?)"
        ));
    }
    Ok(())
}

/// Why a join request of `version` and `fingerprint` from simulator `name`
/// is refused by run `run_id`, or `None` when both are this build's. A
/// version that differs asks for a client of this version; the same version
/// with another layout means the client's structs differ from this build's.
pub fn version_refusal(name: &str, run_id: &str, version: u32, fingerprint: u64) -> Option<String> {
    let theirs = format!(
        "simulator {name:?} speaks fgrl protocol version {version} (layout {fingerprint:#018x}); run {run_id} speaks version {PROTOCOL_VERSION} (layout {LAYOUT_FINGERPRINT:#018x})"
    );
    if version != PROTOCOL_VERSION {
        Some(format!(
            "{theirs}: use a client of protocol version {PROTOCOL_VERSION}"
        ))
    } else if fingerprint != LAYOUT_FINGERPRINT {
        Some(format!(
            "{theirs}: same version, other layout: the simulator's structs (sizes, alignments or field offsets) or its MAX_SLOTS / MAX_LEVELS differ from this build's; mirror the layouts of docs/protocol.md exactly"
        ))
    } else {
        None
    }
}

const fn fnv1a(words: &[usize]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut i = 0;
    while i < words.len() {
        let mut w = words[i] as u64;
        let mut b = 0;
        while b < 8 {
            h ^= w & 0xff;
            h = h.wrapping_mul(0x0100_0000_01b3);
            w >>= 8;
            b += 1;
        }
        i += 1;
    }
    h
}

macro_rules! layout {
    ($t:ty; $($f:ident),*) => {
        [core::mem::size_of::<$t>(), core::mem::align_of::<$t>() $(, core::mem::offset_of!($t, $f))*]
    };
}

/// Hash of the protocol version, [`MAX_LEVELS`], [`MAX_SLOTS`] and the size,
/// alignment and field offsets of every payload type.
pub const LAYOUT_FINGERPRINT: u64 = {
    let p = layout!(ParamsHeader; version, phase, fingerprint, generation, run_seed, sent_ns,
        num_sets, episodes_per_set, common_seeds, num_levels, level_sizes, trainer_session,
        lead_eval_episodes, reserved);
    let t = layout!(EpisodeTag; generation, phase, set, episode, reserved);
    let c = layout!(SlotCommand; kind, reserved, seed, tag);
    let r = layout!(SlotReport; kind, flags, reward, success, nmi, reserved, tag);
    let o = layout!(ObsHeader; version, sim_id, fingerprint, step, sim_sent_ns, num_slots,
        obs_len, slots);
    let a = layout!(ActHeader; version, sim_id, fingerprint, step, obs_sent_ns, policy_recv_ns,
        policy_done_ns, control, action_len, num_slots, reserved, slots);
    let h = layout!(ReturnsHeader; version, phase, fingerprint, generation, sent_ns, num_levels,
        num_episodes, kind, has_batch, policy_session, trainer_session);
    let e = layout!(EpisodeReturn; tag, steps, flags, success, nmi, reserved, returns);
    let jq = layout!(JoinRequest; version, flags, fingerprint, nonce, pid, seat, num_slots,
        num_nodes, obs_dim, action_dim, feature_dim, num_edges, max_steps, action_choices, name,
        morphology);
    let jr = layout!(JoinReply; version, status, fingerprint, nonce, session, seat, num_slots,
        step_timeout_ms, max_steps);
    let head = [PROTOCOL_VERSION as usize, MAX_LEVELS, MAX_SLOTS];
    let parts: [&[usize]; 11] = [&head, &p, &t, &c, &r, &o, &a, &h, &e, &jq, &jr];
    let mut acc = 0u64;
    let mut i = 0;
    while i < parts.len() {
        acc ^= fnv1a(parts[i]).rotate_left(i as u32 * 7);
        i += 1;
    }
    acc
};

#[cfg(test)]
mod tests {
    use super::*;
    use crate::seeds::train_episode_seed;
    use iceoryx2::prelude::ZeroCopySend;

    #[test]
    fn payload_types_have_explicit_names_and_stable_layouts() {
        // SAFETY: `type_name` is only read, never used to reinterpret memory.
        let names = unsafe {
            [
                <ParamsHeader as ZeroCopySend>::type_name(),
                <ObsHeader as ZeroCopySend>::type_name(),
                <ActHeader as ZeroCopySend>::type_name(),
                <ReturnsHeader as ZeroCopySend>::type_name(),
                <EpisodeReturn as ZeroCopySend>::type_name(),
            ]
        };
        assert_eq!(
            names,
            [
                "fgrl.ParamsHeader",
                "fgrl.ObsHeader",
                "fgrl.ActHeader",
                "fgrl.ReturnsHeader",
                "fgrl.EpisodeReturn",
            ]
        );
        // No implicit padding in the types external code mirrors.
        assert_eq!(core::mem::size_of::<EpisodeTag>(), 24);
        assert_eq!(core::mem::size_of::<SlotCommand>(), 40);
        assert_eq!(core::mem::size_of::<SlotReport>(), 48);
        assert_eq!(core::mem::size_of::<EpisodeReturn>(), 48 + 8 * MAX_LEVELS);
        assert_eq!(core::mem::size_of::<JoinRequest>(), 64 + 2 * NAME_LEN);
        assert_eq!(core::mem::size_of::<JoinReply>(), 48);
        assert_eq!(core::mem::size_of::<ReturnsHeader>(), 64);
        assert_eq!(core::mem::size_of::<ParamsHeader>(), 104);
        let mut n = [0u8; NAME_LEN];
        put_name(&mut n, "walker_7_main");
        assert_eq!(get_name(&n), "walker_7_main");
        assert_ne!(LAYOUT_FINGERPRINT, 0);
        assert!(check_peer("x", PROTOCOL_VERSION, LAYOUT_FINGERPRINT).is_ok());
        assert!(check_peer("x", PROTOCOL_VERSION + 1, LAYOUT_FINGERPRINT).is_err());
    }

    #[test]
    fn episode_seeds_follow_the_in_process_rule() {
        let mut h = ParamsHeader {
            phase: Phase::Train as u32,
            generation: 3,
            run_seed: 9,
            num_sets: 4,
            episodes_per_set: 2,
            common_seeds: 1,
            ..ParamsHeader::default()
        };
        assert_eq!(h.episode_seed(0, 1), h.episode_seed(3, 1));
        assert_eq!(h.episode_seed(2, 1), train_episode_seed(9, 3, 0, 1));
        h.common_seeds = 0;
        assert_eq!(h.episode_seed(2, 1), train_episode_seed(9, 3, 2, 1));
        h.phase = Phase::Eval as u32;
        assert_eq!(h.episode_seed(0, 5), eval_episode_seed(9, 3, 5));
        assert_eq!(h.num_jobs(), 8);
    }

    #[test]
    fn a_part_of_a_generation_has_the_whole_generations_tags_and_seeds() {
        let whole = ParamsHeader {
            phase: Phase::Train as u32,
            generation: 4,
            run_seed: 7,
            num_sets: 6,
            episodes_per_set: 2,
            lead_eval_episodes: 3,
            ..ParamsHeader::default()
        };
        for common in [0, 1] {
            let whole = ParamsHeader {
                common_seeds: common,
                ..whole
            };
            // Sets 2..5 with the evaluation leading, then sets 5..6 alone.
            let part = ParamsHeader {
                num_sets: 3,
                reserved: 2,
                ..whole
            };
            let tail = ParamsHeader {
                num_sets: 1,
                reserved: 5,
                lead_eval_episodes: 0,
                ..whole
            };
            for j in 0..3 {
                assert_eq!(part.job(j), whole.job(j));
            }
            for j in 3..part.num_jobs() {
                let w = whole.job(j + 4);
                assert_eq!((part.job(j).tag, part.job(j).seed), (w.tag, w.seed));
                assert_eq!(part.job(j).payload_set, 1 + (j - 3) / 2);
            }
            let w = whole.job(3 + 10 + 1);
            assert_eq!((tail.job(1).tag, tail.job(1).seed), (w.tag, w.seed));
            assert_eq!(tail.job(1).payload_set, 0);
        }
    }

    #[test]
    fn a_leading_evaluation_takes_the_first_jobs_and_the_first_set() {
        let h = ParamsHeader {
            phase: Phase::Train as u32,
            generation: 3,
            run_seed: 9,
            num_sets: 4,
            episodes_per_set: 2,
            lead_eval_episodes: 3,
            ..ParamsHeader::default()
        };
        assert_eq!((h.num_jobs(), h.payload_sets()), (11, 5));
        let tag = |generation, phase: Phase, set, episode| EpisodeTag {
            generation,
            phase: phase as u32,
            set,
            episode,
            reserved: 0,
        };
        let eval = Job {
            tag: tag(2, Phase::Eval, 0, 2),
            seed: eval_episode_seed(9, 2, 2),
            payload_set: 0,
        };
        assert_eq!(h.job(2), eval);
        // Training job 5 (set 2, episode 1) is job 3 + 5 and reads payload set 3.
        let train = Job {
            tag: tag(3, Phase::Train, 2, 1),
            seed: train_episode_seed(9, 3, 2, 1),
            payload_set: 3,
        };
        assert_eq!(h.job(8), train);
        let plain = ParamsHeader {
            lead_eval_episodes: 0,
            ..h
        };
        assert_eq!((plain.num_jobs(), plain.payload_sets()), (8, 4));
        assert_eq!(plain.job(5).tag.set, 2);
        assert_eq!(plain.job(5).payload_set, 2);
    }
}
