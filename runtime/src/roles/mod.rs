//! The role processes of the multi-process runtime: `fgrl sim`, `fgrl policy`
//! and `fgrl trainer`, each joined to one run by `--run-id`.
//!
//! * A **simulator** owns `processes.sim.slots` environments. It blocks until
//!   an action batch arrives, carries out every slot's command (reset with a
//!   seed, step with the slot's action row, or idle) and answers with one
//!   observation batch for all its slots.
//! * The **policy** ([`policy`]) owns the `Policy`, one `PolicyState` and
//!   one `LevelReturns` per slot of every simulator. It turns parameter batches
//!   from the trainer into episode jobs, hands them to free slots, computes
//!   actions for one simulator while the others step, and sends the returns
//!   of the whole batch to the trainer in job order. Its control thread
//!   handles joins, parameter batches, liveness and returns; each of its
//!   `processes.policy.threads` lanes serves the simulators of its seats
//!   (seat mod lanes) on its own iceoryx2 node and computes their actions
//!   itself, so a simulator's batch never waits for a thread hand-over. With
//!   a lane per core, lane `k` and its launched simulators are pinned to CPU
//!   `k`: their wake-ups stay on one CPU. Who runs what is decided by a
//!   state machine without I/O ([`policy::scheduler`]), shared under a lock
//!   held only to hand jobs out and record them.
//! * The **trainer** ([`trainer`]) is the in-process `Experiment` (run
//!   folder, metrics, checkpoints, resume) whose episodes run through
//!   [`IpcRunner`].

pub mod args;
pub mod policy;
pub mod sim;
pub mod trainer;

pub use policy::run_policy;
pub use sim::run_sim;
pub use trainer::{run_trainer, IpcRunner, TrainerStart};

use std::time::Duration;

use fgrl_ipc::client::ClientError;
use fgrl_ipc::IpcError;

use crate::processes::GraphError;
use crate::rollout::SetupError;
use crate::train::TrainError;

/// How long a process waits for its peers to appear at start-up.
pub(crate) const STARTUP_TIMEOUT: Duration = Duration::from_secs(120);

/// Errors of a role process.
#[derive(Debug, thiserror::Error)]
pub enum RoleError {
    /// The config could not be read.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    /// The process graph is not valid.
    #[error(transparent)]
    Graph(#[from] GraphError),
    /// Building environments or the policy failed.
    #[error(transparent)]
    Setup(#[from] SetupError),
    /// The data plane failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// Training failed.
    #[error(transparent)]
    Train(#[from] TrainError),
    /// A setting does not fit.
    #[error("{0}")]
    Invalid(String),
    /// The simulator could not serve the run.
    #[error(transparent)]
    Client(#[from] ClientError),
    /// The run waited for simulators in vain.
    #[error("{0}")]
    NoSimulator(String),
    /// An episode sent non-finite values wherever it ran.
    #[error("{0}")]
    NonFinite(String),
}

impl RoleError {
    /// True when starting the process again cannot help: the config, the
    /// environment or a peer's declaration is wrong, or the run waited for
    /// simulators in vain (`fgrl launch` then stops the run instead of
    /// restarting the process).
    pub(crate) fn is_fatal(&self) -> bool {
        if let RoleError::Train(e) = self {
            return e.is_fatal();
        }
        matches!(
            self,
            RoleError::Config(_)
                | RoleError::Graph(_)
                | RoleError::Setup(_)
                | RoleError::Invalid(_)
                | RoleError::NoSimulator(_)
                | RoleError::NonFinite(_)
                | RoleError::Client(ClientError::Refused { .. })
                | RoleError::Client(ClientError::Invalid(_))
        )
    }

    /// True when the process was stopped by SIGINT/SIGTERM.
    pub fn is_stop(&self) -> bool {
        matches!(
            self,
            RoleError::Ipc(IpcError::Stopped) | RoleError::Train(TrainError::Interrupted)
        )
    }
}

pub(crate) fn protocol(e: String) -> IpcError {
    IpcError::Protocol(e)
}

/// The CPU a policy lane, and the launched simulators it serves, run on when
/// `processes.policy.pin` is in effect ([`ProcessGraph::pins`]): lane `k` on
/// the process's CPU `k mod cores` ([`lane_cpu`]), and the simulator of seat `s` on its lane's CPU. A simulator and the thread that computes its
/// actions then wake each other on one CPU (cheap), not across CPUs.
pub(crate) fn sim_cpu(seat: usize, lanes: usize) -> usize {
    lane_cpu(seat % lanes.max(1))
}

/// Lane `k`'s CPU: the `k mod n`-th of the `n` CPUs this process may run on
/// (all of the machine's, or those `fgrl host --cpus` gave the host).
pub(crate) fn lane_cpu(lane: usize) -> usize {
    let cpus = allowed_cpus();
    cpus.get(lane % cpus.len().max(1)).copied().unwrap_or(0)
}

/// The CPUs this process may run on (its affinity mask), ascending.
pub(crate) fn allowed_cpus() -> Vec<usize> {
    // SAFETY: cpu_set_t is plain data, zeroed is the empty set;
    // sched_getaffinity fills it for pid 0 (this thread) given its size, and
    // CPU_ISSET reads it.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return vec![0];
        }
        (0..libc::CPU_SETSIZE as usize)
            .filter(|&c| libc::CPU_ISSET(c, &set))
            .collect()
    }
}

/// Restricts the calling thread, and every thread and process it starts
/// after the call, to `cpus` (called first thing in a process: the whole
/// process, e.g. a host given CPUs of its own, like a machine of its own).
pub(crate) fn restrict_to_cpus(cpus: &[usize]) -> std::io::Result<()> {
    // SAFETY: cpu_set_t is plain data, zeroed is the empty set; CPU_SET is
    // given indices below CPU_SETSIZE (lane_cpu's come from the affinity
    // mask, parse_cpu_list checks the rest), and sched_setaffinity gets a
    // pointer to the set and its size, pid 0 being this thread.
    let rc = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for &c in cpus {
            libc::CPU_SET(c, &mut set);
        }
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
    };
    if rc != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(())
}

/// A CPU list as `taskset -c` takes it: `1`, `0-3`, `0,2,4-5`.
pub(crate) fn parse_cpu_list(text: &str) -> Result<Vec<usize>, String> {
    let max = libc::CPU_SETSIZE as usize;
    let mut cpus = Vec::new();
    for item in text.split(',').map(str::trim) {
        let num = |s: &str| {
            s.trim()
                .parse::<usize>()
                .ok()
                .filter(|&c| c < max)
                .ok_or_else(|| format!("\"{s}\" in \"{text}\" is not a CPU number (0..{max})"))
        };
        let (lo, hi) = match item.split_once('-') {
            Some((a, b)) => (num(a)?, num(b)?),
            None => (num(item)?, num(item)?),
        };
        if lo > hi {
            return Err(format!(
                "\"{item}\" in \"{text}\": the range runs backwards"
            ));
        }
        cpus.extend(lo..=hi);
    }
    cpus.sort_unstable();
    cpus.dedup();
    Ok(cpus)
}

/// Pins the calling thread to `cpu` (best effort: a failure is reported).
pub(crate) fn pin_to_cpu(cpu: usize, who: &str) {
    if let Err(e) = restrict_to_cpus(&[cpu]) {
        tracing::warn!("fgrl {who}: could not pin to CPU {cpu}: {e}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_lists_read_as_taskset_reads_them_and_bad_ones_are_named() {
        assert_eq!(parse_cpu_list("1").unwrap(), vec![1]);
        assert_eq!(parse_cpu_list("0,2,4-5").unwrap(), vec![0, 2, 4, 5]);
        assert_eq!(
            parse_cpu_list("3-1").unwrap_err(),
            "\"3-1\" in \"3-1\": the range runs backwards"
        );
        assert!(parse_cpu_list("a").unwrap_err().contains("\"a\""));
        assert!(parse_cpu_list("0,").is_err());
        assert!(!allowed_cpus().is_empty());
        assert!(allowed_cpus().contains(&lane_cpu(0)));
    }
}
