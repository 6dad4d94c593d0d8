//! The wire protocol of the multi-process runtime: every payload that crosses
//! a process boundary, in one module.
//!
//! All types are `#[repr(C)]`, contain only fixed-width numbers and fixed
//! arrays, and carry an explicit iceoryx2 type name (`fgrl.v1.*`), so an
//! external simulator written in C or C++ can speak the protocol by mirroring
//! these structs. iceoryx2 compares type name, size and alignment when a port
//! opens a service; on top of that every header carries [`PROTOCOL_VERSION`]
//! and [`LAYOUT_FINGERPRINT`], checked by [`check_peer`].
//!
//! Channels of a run `ID` (service names `fgrl/ID/<channel>`, each a
//! publish-subscribe service paired with an event service of the same name):
//!
//! | channel | from → to | user header | payload slice |
//! | --- | --- | --- | --- |
//! | `params` | trainer → policy | [`ParamsHeader`] | `f32`: `num_sets` × Σ level sizes |
//! | `returns` | policy → trainer | [`ReturnsHeader`] | [`EpisodeReturn`] per episode |
//! | `sim<i>/obs` | simulator `i` → policy | [`ObsHeader`] | `f32`: `num_slots` × `obs_len` |
//! | `sim<i>/act` | policy → simulator `i` | [`ActHeader`] | `f32`: `num_slots` × `action_len` |
//!
//! One sample on `sim<i>/obs` carries the observations, rewards and episode
//! flags of *every* slot of that simulator (one wake-up per policy step, not
//! per slot). Episode seeds are not sent per job: they are a function of the
//! [`ParamsHeader`] ([`ParamsHeader::episode_seed`]), the same function the
//! in-process trainer uses, which is what makes `fgrl launch` reproduce
//! `fgrl train` exactly.

use iceoryx2::prelude::ZeroCopySend;

use crate::rollout::{eval_episode_seed, train_episode_seed};

/// Version of the protocol; bump on any change of meaning or layout.
pub const PROTOCOL_VERSION: u32 = 1;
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
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
#[type_name("fgrl.v1.ParamsHeader")]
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
    /// Episode jobs in the batch.
    pub fn num_jobs(&self) -> usize {
        self.num_sets as usize * self.episodes_per_set as usize
    }
    /// The seed of episode `episode` of set `set` (the in-process trainer's rule).
    pub fn episode_seed(&self, set: usize, episode: usize) -> u64 {
        if self.phase == Phase::Eval as u32 {
            eval_episode_seed(self.run_seed, self.generation, episode as u64)
        } else {
            let who = if self.common_seeds != 0 {
                0
            } else {
                set as u64
            };
            train_episode_seed(self.run_seed, self.generation, who, episode as u64)
        }
    }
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
#[type_name("fgrl.v1.EpisodeTag")]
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
#[type_name("fgrl.v1.SlotCommand")]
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
#[type_name("fgrl.v1.SlotReport")]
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

/// simulator → policy: header of one observation batch for all slots.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
#[type_name("fgrl.v1.ObsHeader")]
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
#[type_name("fgrl.v1.ActHeader")]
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

/// policy → trainer: header of the returns of one phase of one generation.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
#[type_name("fgrl.v1.ReturnsHeader")]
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
        }
    }
}

/// policy → trainer: the per-level returns of one episode of one candidate.
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("fgrl.v1.EpisodeReturn")]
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
        num_sets, episodes_per_set, common_seeds, num_levels, level_sizes);
    let t = layout!(EpisodeTag; generation, phase, set, episode, reserved);
    let c = layout!(SlotCommand; kind, reserved, seed, tag);
    let r = layout!(SlotReport; kind, flags, reward, success, nmi, reserved, tag);
    let o = layout!(ObsHeader; version, sim_id, fingerprint, step, sim_sent_ns, num_slots,
        obs_len, slots);
    let a = layout!(ActHeader; version, sim_id, fingerprint, step, obs_sent_ns, policy_recv_ns,
        policy_done_ns, control, action_len, num_slots, reserved, slots);
    let h = layout!(ReturnsHeader; version, phase, fingerprint, generation, sent_ns, num_levels,
        num_episodes);
    let e = layout!(EpisodeReturn; tag, steps, flags, success, nmi, reserved, returns);
    let head = [PROTOCOL_VERSION as usize, MAX_LEVELS, MAX_SLOTS];
    let parts: [&[usize]; 9] = [&head, &p, &t, &c, &r, &o, &a, &h, &e];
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
                "fgrl.v1.ParamsHeader",
                "fgrl.v1.ObsHeader",
                "fgrl.v1.ActHeader",
                "fgrl.v1.ReturnsHeader",
                "fgrl.v1.EpisodeReturn",
            ]
        );
        // No implicit padding in the types external code mirrors.
        assert_eq!(core::mem::size_of::<EpisodeTag>(), 24);
        assert_eq!(core::mem::size_of::<SlotCommand>(), 40);
        assert_eq!(core::mem::size_of::<SlotReport>(), 48);
        assert_eq!(core::mem::size_of::<EpisodeReturn>(), 48 + 8 * MAX_LEVELS);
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
}
