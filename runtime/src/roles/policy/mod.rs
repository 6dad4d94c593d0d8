//! `fgrl policy`: the policy process. Its [`scheduler`] holds the batch in
//! hand and the simulator links and decides who runs what; the control
//! thread ([`control`]) and the lanes ([`lane`]) are its drivers: they do the
//! iceoryx2 I/O, read the clock, compute the actions and report.
//!
//! The control thread handles joins, parameter batches, liveness and
//! returns; each of the `processes.policy.threads` lanes serves the
//! simulators of its seats (seat mod lanes) on its own iceoryx2 node and
//! computes their actions itself, so a simulator's batch never waits for a
//! thread hand-over. The scheduler is shared under a lock held only to hand
//! jobs out and record them.

mod control;
mod lane;
pub(crate) mod scheduler;

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use fgrl_ipc::profiler::{Counter, Hop, Profiler};
use fgrl_ipc::protocol::{random_id, MAX_LEVELS};
use fgrl_ipc::{channels, IpcError, Ports, RunNode};
use fgrl_policy::Policy;

use super::RoleError;
use crate::config::{EnvConfig, RunConfig};
use crate::processes::ProcessGraph;
use crate::train::build_parts;
use fgrl_ipc::LIVENESS_TICK;
use scheduler::{Lost, RunRules, Scheduler};

/// What the control thread and the lanes share.
struct Shared {
    sched: Scheduler,
    /// A lane's fatal error.
    fatal: Option<RoleError>,
}

/// Everything a lane and the control thread read but do not change.
struct PolicyCtx<'a> {
    run_id: &'a str,
    config: &'a RunConfig,
    graph: &'a ProcessGraph,
    policy: &'a Policy,
    obs_len: usize,
    obs_dim: usize,
    /// Continuous actions (in [-1, 1]), else discrete choices.
    continuous: bool,
    act_len: usize,
    levels: usize,
    lanes: usize,
    /// The process's session: names its internal wake-up channels.
    session: u64,
    shared: &'a Mutex<Shared>,
    /// Signalled when a lane has opened a new link's ports (or failed to).
    opened: &'a Condvar,
    prof: &'a Profiles,
    /// The origin of the scheduler's clock.
    clock: Instant,
}

impl PolicyCtx<'_> {
    fn lock(&self) -> MutexGuard<'_, Shared> {
        self.shared.lock().unwrap_or_else(|e| e.into_inner())
    }
    /// Records a hop of the control thread.
    fn record(&self, hop: Hop, start: u64, end: u64, tid: u32, generation: u64) {
        self.prof
            .control
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .record(hop, start, end, tid, generation);
    }
    /// Records a hop of lane `lane`, in the lane's own counters (its mutex
    /// is contended only while the profile is written).
    fn record_lane(&self, lane: usize, hop: Hop, start: u64, end: u64, tid: u32, generation: u64) {
        self.prof.lanes[lane]
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .record(hop, start, end, tid, generation);
    }
    /// Records lane `lane`'s compute of one simulator batch of `slots`
    /// slots, `busy` of which ran an episode (the slot occupancy counters).
    #[allow(clippy::too_many_arguments)]
    fn record_compute(
        &self,
        lane: usize,
        start: u64,
        end: u64,
        tid: u32,
        generation: u64,
        busy: usize,
        slots: usize,
    ) {
        let mut p = self.prof.lanes[lane]
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        p.record(Hop::PolicyCompute, start, end, tid, generation);
        p.count(Counter::SlotSteps, slots as u64);
        p.count(Counter::BusySlotSteps, busy as u64);
    }
    /// The scheduler's time.
    fn now(&self) -> Duration {
        self.clock.elapsed()
    }
    /// The channel that wakes lane `k` (internal to this process).
    fn lane_channel(&self, k: usize) -> String {
        channels::policy_lane(self.session, k)
    }
    /// The channel lanes wake the control thread on.
    fn control_channel(&self) -> String {
        channels::policy_control(self.session)
    }
}

/// Reports a dropped link; kills its process when the scheduler says so (a
/// hung simulator the launcher manages: the launcher restarts it).
fn report_lost(l: &Lost) {
    tracing::warn!(
        event = "lost_simulator",
        simulator = %l.name,
        seat = l.seat,
        pid = l.pid,
        reason = %l.reason,
        requeued = l.requeued,
        killed = l.kill,
        "fgrl policy: lost simulator {:?} (seat {}, pid {}): {}; {} unfinished episode(s) will run again",
        l.name,
        l.seat,
        l.pid,
        l.reason,
        l.requeued
    );
    if l.kill {
        // A failure means it is gone already: the liveness check sees that.
        let _ = crate::signal::kill(l.pid, libc::SIGKILL);
    }
}

/// The policy process's latency counters: the control thread's and one set
/// per lane, so that lanes never wait for each other to record; merged into
/// the process's one file when written.
struct Profiles {
    control: Mutex<Profiler>,
    lanes: Vec<Mutex<Profiler>>,
}

impl Profiles {
    fn new(profile_dir: Option<PathBuf>, lanes: usize) -> Self {
        Profiles {
            control: Mutex::new(Profiler::new("policy", 0, profile_dir)),
            lanes: (0..lanes)
                .map(|k| Mutex::new(Profiler::new("policy-lane", k, None)))
                .collect(),
        }
    }

    /// Writes the process's file: the lanes' counts moved into the control
    /// thread's, then written.
    fn write(&self) {
        let mut all = self.control.lock().unwrap_or_else(|e| e.into_inner());
        for lane in &self.lanes {
            all.absorb(&mut lane.lock().unwrap_or_else(|e| e.into_inner()));
        }
        all.write();
    }
}

/// Runs the policy process of the run until the trainer says the run is
/// over; its latency counters go to `profile_dir` at checkpoints and when it stops.
pub fn run_policy(
    run_id: &str,
    config: &RunConfig,
    profile_dir: Option<PathBuf>,
) -> Result<(), RoleError> {
    let lanes = ProcessGraph::from_config(config).map_or(1, |g| g.policy_threads.max(1));
    let prof = Profiles::new(profile_dir, lanes);
    let r = policy_process(run_id, config, &prof);
    prof.write();
    r
}

/// The scheduler's rules for this run.
fn rules(
    run_id: &str,
    config: &RunConfig,
    graph: &ProcessGraph,
    policy: &Policy,
    spec: fgrl_sim::EnvSpec,
) -> RunRules {
    RunRules {
        run_id: run_id.to_string(),
        simulators: graph.simulators as u32,
        external_seats: graph.external_seats as u32,
        lanes: graph.policy_threads.max(1),
        sim_timeout: graph.sim_timeout,
        sim_wait: graph.sim_wait,
        level_sizes: policy.param_counts(),
        spec,
        morphology: match &config.env {
            EnvConfig::External(c) => c.morphology.clone(),
            _ => None,
        },
        liveness_tick: LIVENESS_TICK,
    }
}

fn policy_process(run_id: &str, config: &RunConfig, prof: &Profiles) -> Result<(), RoleError> {
    let graph = ProcessGraph::from_config(config)?;
    let (proto, policy) = build_parts(config)?;
    let levels = policy.num_levels();
    if levels > MAX_LEVELS {
        return Err(RoleError::Invalid(format!(
            "the hierarchy has {levels} levels; the protocol carries at most {MAX_LEVELS}"
        )));
    }
    let spec = proto.spec().clone();
    let clock = Instant::now();
    let shared = Mutex::new(Shared {
        sched: Scheduler::new(
            rules(run_id, config, &graph, &policy, spec.clone()),
            clock.elapsed(),
        ),
        fatal: None,
    });
    let opened = Condvar::new();
    let ctx = PolicyCtx {
        run_id,
        config,
        graph: &graph,
        policy: &policy,
        obs_len: spec.obs_len(),
        obs_dim: spec.obs_dim,
        continuous: matches!(spec.action_space, fgrl_sim::ActionSpace::Continuous { .. }),
        act_len: spec.action_len(),
        levels,
        lanes: graph.policy_threads.max(1),
        session: random_id(),
        shared: &shared,
        opened: &opened,
        prof,
        clock,
    };
    let stop = AtomicBool::new(false);
    std::thread::scope(|s| {
        // The control thread's node exists before the lanes start (they wake it).
        let node = RunNode::open(run_id, "policy")?;
        let control_rx = node.receiver_with::<u8, u64>(
            &ctx.control_channel(),
            Ports {
                senders: ctx.lanes,
                ..Ports::ONE_TO_ONE
            },
        )?;
        let lanes: Vec<_> = (0..ctx.lanes)
            .map(|k| {
                let (ctx, stop) = (&ctx, &stop);
                s.spawn(move || {
                    let r = lane::lane_loop(ctx, k, stop);
                    let mut sh = ctx.lock();
                    if let Err(e) = r {
                        if sh.fatal.is_none() && !matches!(e, RoleError::Ipc(IpcError::Stopped)) {
                            sh.fatal = Some(e);
                        }
                    }
                    // Under the lock: a control thread waiting for this lane
                    // to open a link sees the stop or gets the notification.
                    stop.store(true, Ordering::SeqCst);
                    drop(sh);
                    ctx.opened.notify_all();
                })
            })
            .collect();
        let r = control::control_loop(&ctx, &node, &control_rx, &stop);
        stop.store(true, Ordering::SeqCst);
        // Wake the lanes so that they see the stop at once.
        for k in 0..ctx.lanes {
            if let Ok(tx) = node.sender::<u8, u64>(&ctx.lane_channel(k), 1) {
                let _ = tx.send(0, |_| 0);
            }
        }
        for l in lanes {
            let _ = l.join();
        }
        let fatal = ctx.lock().fatal.take();
        match (r, fatal) {
            (Err(RoleError::Ipc(IpcError::Stopped)), Some(e)) => Err(e),
            (Err(e), _) => Err(e),
            (Ok(()), Some(e)) => Err(e),
            (Ok(()), None) => Ok(()),
        }
    })
}
