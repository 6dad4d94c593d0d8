//! The role processes of the multi-process runtime: `fgrl sim`, `fgrl policy`
//! and `fgrl trainer`, each joined to one run by `--run-id`.
//!
//! * A **simulator** owns `processes.sim.slots` environments. It blocks until
//!   an action batch arrives, carries out every slot's command (reset with a
//!   seed, step with the slot's action row, or idle) and answers with one
//!   observation batch for all its slots.
//! * The **policy** owns the [`Policy`], one [`PolicyState`] and one
//!   [`LevelReturns`] per slot of every simulator. It turns parameter batches
//!   from the trainer into episode jobs, hands them to free slots, computes
//!   actions for one simulator while the others step, and sends the returns
//!   of the whole batch to the trainer in job order. Its control thread
//!   handles joins, parameter batches, liveness and returns; each of its
//!   `processes.policy.threads` lanes serves the simulators of its seats
//!   (seat mod lanes) on its own iceoryx2 node and computes their actions
//!   itself, so a simulator's batch never waits for a thread hand-over. With
//!   a lane per core, lane `k` and its launched simulators are pinned to CPU
//!   `k`: their wake-ups stay on one CPU. Jobs and results are shared under a
//!   lock held only to hand jobs out and record them.
//! * The **trainer** is the in-process [`Experiment`] (run folder, metrics,
//!   checkpoints, resume) whose episodes run through [`IpcRunner`].

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::config::{EnvConfig, RunConfig};
use crate::metrics::GenerationRecord;
use crate::processes::{GraphError, ProcessGraph};
use crate::rollout::{EnvPrototype, EpisodeResult, SetupError};
use crate::train::{build_parts, BatchPhase, EpisodeBatch, EpisodeRunner, Experiment, TrainError};
use fgrl_ipc::agent::AgentDecl;
use fgrl_ipc::channels::{self, JOIN_CHANNEL_PORTS, REPLY_CHANNEL_PORTS};
use fgrl_ipc::client::{self as sim_client, stats_from_wire, ClientError, ClientOptions};
use fgrl_ipc::profiler::{Hop, Profiler};
use fgrl_ipc::protocol::{
    check_peer, control, first_non_finite, flags, get_name, join_flags, join_status, now_ns,
    random_id, returns_kind, slot_kind, version_refusal, ActHeader, EpisodeReturn, EpisodeTag,
    JoinReply, JoinRequest, ObsHeader, ParamsHeader, Phase, ReturnsHeader, SlotCommand, SlotReport,
    ANY_SEAT, MAX_LEVELS,
};
use fgrl_ipc::{
    self as ipc, IpcError, Ports, Receiver, RunNode, Sender, Waiter, Wake, LIVENESS_TICK,
};
use fgrl_policy::{LevelReturns, Policy, PolicyState, RewardConfig};

/// How long a process waits for its peers to appear at start-up.
pub const STARTUP_TIMEOUT: Duration = Duration::from_secs(120);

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
    pub fn is_fatal(&self) -> bool {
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

fn protocol(e: String) -> IpcError {
    IpcError::Protocol(e)
}

// ---------------------------------------------------------------- simulator

/// Runs a simulator of the config's environment until the run is over:
/// seat `index` of `processes.sim` (`fgrl launch`'s), or with `None` any
/// free external seat. Its latency counters go to `profile_dir` (see
/// [`fgrl_ipc::profiler`]) at checkpoints and when it stops. `managed`: started
/// by `fgrl launch`, which restarts it when it dies.
pub fn run_sim(
    run_id: &str,
    config: &RunConfig,
    index: Option<usize>,
    managed: bool,
    profile_dir: Option<PathBuf>,
) -> Result<(), RoleError> {
    let graph = ProcessGraph::from_config(config)?;
    if let Some(index) = index.filter(|&i| i >= graph.simulators) {
        return Err(RoleError::Invalid(format!(
            "--index {index}: processes.sim.count is {}",
            graph.simulators
        )));
    }
    let proto = EnvPrototype::new(&config.env)?;
    if proto.is_external() {
        return Err(RoleError::Invalid(format!(
            "env.kind = \"external\": environment {:?} runs in its own simulator, not in `fgrl sim`",
            proto.spec().name
        )));
    }
    if let (true, Some(i)) = (graph.pins(), index) {
        pin_to_cpu(sim_cpu(i, graph.policy_threads), "sim");
    }
    let mut envs: Vec<_> = (0..graph.slots).map(|_| proto.instantiate()).collect();
    let name = index.map_or("fgrl sim".to_string(), |i| format!("fgrl sim {i}"));
    let agent = AgentDecl::of_spec(&name, proto.spec());
    let opts = ClientOptions {
        seat: index,
        managed,
        join_timeout: STARTUP_TIMEOUT,
        profile_every: config.run.checkpoint_every,
        ..ClientOptions::default()
    };
    let mut prof = Profiler::new("sim", index.unwrap_or(graph.simulators), profile_dir);
    let r = sim_client::serve(run_id, &mut envs, &agent, &opts, &mut prof);
    prof.write();
    r.map_err(|e| match e {
        ClientError::Ipc(e) => RoleError::Ipc(e),
        e => RoleError::Client(e),
    })
}

// ------------------------------------------------------------------- policy

enum Next {
    Idle,
    Step,
    Finished(EpisodeReturn),
}

struct SlotRun {
    job: Option<usize>,
    tag: EpisodeTag,
    state: PolicyState,
    returns: LevelReturns,
    r_int: Vec<f32>,
}

impl SlotRun {
    fn new(policy: &Policy) -> Self {
        SlotRun {
            job: None,
            tag: EpisodeTag::default(),
            state: policy.new_state(),
            returns: LevelReturns::new(policy.num_levels()),
            r_int: vec![0.0; policy.num_levels()],
        }
    }

    /// The same sequence as [`crate::rollout::Slot::run_episode`]: reset →
    /// act; then per step intrinsic → add_step → (done? finish : act).
    fn advance(
        &mut self,
        policy: &Policy,
        reward: &RewardConfig,
        rep: &SlotReport,
        obs: &[f32],
        act: &mut [f32],
        params: &[&[f32]],
    ) -> Next {
        match rep.kind {
            slot_kind::RESET => {
                self.returns.clear();
                self.r_int.fill(0.0);
                policy.reset(&mut self.state);
                policy.act(params, obs, &mut self.state, act);
                Next::Step
            }
            slot_kind::STEP => {
                if policy.is_feudal() && reward.intrinsic {
                    policy.intrinsic(params, reward.kind, obs, &mut self.state, &mut self.r_int);
                }
                let terminated = rep.flags & flags::TERMINATED != 0;
                self.returns
                    .add_step(reward, rep.reward, &self.r_int, terminated);
                if rep.flags & (flags::TERMINATED | flags::TRUNCATED) != 0 {
                    let mut r = EpisodeReturn {
                        tag: self.tag,
                        steps: self.returns.steps,
                        flags: rep.flags & (flags::HAS_SUCCESS | flags::HAS_NMI),
                        success: rep.success,
                        nmi: rep.nmi,
                        ..EpisodeReturn::default()
                    };
                    r.returns[..self.returns.returns.len()].copy_from_slice(&self.returns.returns);
                    Next::Finished(r)
                } else {
                    policy.act(params, obs, &mut self.state, act);
                    Next::Step
                }
            }
            _ => Next::Idle,
        }
    }
}

struct Work {
    header: ParamsHeader,
    /// Shared with the lanes, which compute without holding the lock.
    params: Arc<Vec<f32>>,
    next_job: usize,
    /// Jobs of lost simulators, run again before new ones (largest first, popped from the end).
    requeued: Vec<usize>,
    results: Vec<Option<EpisodeReturn>>,
    done: usize,
    /// Per job: sessions dropped in a row for a non-finite value in it.
    non_finite: Vec<u8>,
}

/// Sessions an episode job may lose to non-finite values before the policy
/// stops the run: on that many simulators the task itself produced them.
pub const NON_FINITE_STRIKES: u8 = 3;

/// The parameter vectors (one per level) of `job` in a batch's payload.
fn params_in<'a>(header: &ParamsHeader, params: &'a [f32], job: usize) -> [&'a [f32]; MAX_LEVELS] {
    let mut at = header.payload_set(job) * header.set_len();
    let mut out: [&[f32]; MAX_LEVELS] = [&[]; MAX_LEVELS];
    for (l, o) in out.iter_mut().enumerate().take(header.num_levels as usize) {
        let n = header.level_sizes[l] as usize;
        *o = &params[at..at + n];
        at += n;
    }
    out
}

impl Work {
    /// Jobs not handed out yet.
    fn remaining(&self) -> usize {
        self.results.len() - self.next_job + self.requeued.len()
    }

    fn queued(&self) -> bool {
        self.remaining() > 0
    }

    fn take_job(&mut self) -> Option<usize> {
        if let Some(j) = self.requeued.pop() {
            return Some(j);
        }
        (self.next_job < self.results.len()).then(|| {
            self.next_job += 1;
            self.next_job - 1
        })
    }

    /// A job whose simulator was lost runs again from its reset (its seed is
    /// a function of the job, so the result is the same wherever it runs).
    fn requeue(&mut self, job: usize) {
        if self.results[job].is_none() && !self.requeued.contains(&job) {
            self.requeued.push(job);
            self.requeued.sort_unstable_by(|a, b| b.cmp(a));
        }
    }

    /// Hands the next job to a slot (`job` is its record): its reset command.
    fn assign(&mut self, job: &mut Option<usize>) -> SlotCommand {
        let Some(j) = self.take_job() else {
            *job = None;
            return SlotCommand::default();
        };
        *job = Some(j);
        let spec = self.header.job(j);
        SlotCommand {
            kind: slot_kind::RESET,
            reserved: 0,
            seed: spec.seed,
            tag: spec.tag,
        }
    }
}

/// One simulator session as the whole policy sees it (shared by the control
/// thread and the lane that serves it).
struct LinkMeta {
    seat: u32,
    nonce: u64,
    pid: u32,
    managed: bool,
    name: String,
    session: u64,
    num_slots: usize,
    reply: JoinReply,
    /// The lane (policy thread) that serves it.
    lane: usize,
    /// The job of each slot (a mirror of the lane's slots, for requeueing).
    jobs: Vec<Option<usize>>,
    /// The simulator's all-idle first batch arrived.
    ready: bool,
    /// An action batch is out (or, before `ready`, the first batch is awaited).
    busy: bool,
    sent_at: Instant,
    /// The lane has opened the session's ports.
    opened: bool,
    /// Set by the lane when it finds the link broken; the control thread drops it.
    lost: Option<String>,
    /// With `lost`: the job whose episode sent a non-finite value.
    non_finite_job: Option<usize>,
}

/// What the control thread and the lanes share.
struct Shared {
    work: Option<Work>,
    links: Vec<LinkMeta>,
    /// Bumped when a batch is replaced: lanes forget their slots' jobs.
    epoch: u64,
    shutdown: bool,
    /// A lane's fatal error.
    fatal: Option<RoleError>,
}

impl Shared {
    /// Hands jobs to a lane's links whose slots are all free, spread evenly
    /// over every free link of the run (a batch smaller than the slots, e.g.
    /// an evaluation, still runs on every simulator). Returns, per link
    /// served, its nonce, its command header and its slots' jobs.
    fn commands_for_idle(
        &mut self,
        lane: usize,
        act_len: usize,
    ) -> Vec<(u64, ActHeader, Vec<Option<usize>>)> {
        let Some(w) = self.work.as_mut() else {
            return Vec::new();
        };
        let free = self
            .links
            .iter()
            .filter(|l| l.ready && !l.busy)
            .count()
            .max(1);
        let quota = w.remaining().div_ceil(free);
        let mut out = Vec::new();
        for link in self
            .links
            .iter_mut()
            .filter(|l| l.lane == lane && l.ready && !l.busy)
        {
            if !w.queued() {
                break;
            }
            let mut h = act_header(link.seat, 0, link.num_slots, act_len);
            for k in 0..link.num_slots {
                h.slots[k] = if k < quota {
                    w.assign(&mut link.jobs[k])
                } else {
                    link.jobs[k] = None;
                    SlotCommand::default()
                };
            }
            link.busy = true;
            link.sent_at = Instant::now();
            out.push((link.nonce, h, link.jobs.clone()));
        }
        out
    }
}

/// The lane's side of a link: its ports and its slots.
struct LaneLink {
    nonce: u64,
    seat: u32,
    obs_rx: Receiver<f32, ObsHeader>,
    act_tx: Sender<f32, ActHeader>,
    slots: Vec<SlotRun>,
    step: u64,
    /// Its all-idle first batch arrived.
    ready: bool,
    /// The batch epoch its slots' jobs belong to.
    epoch: u64,
}

impl LaneLink {
    /// A replaced batch (a restarted trainer's, `epoch` bumped): the slots
    /// forget their jobs, so reports of its episodes are ignored.
    fn follow(&mut self, epoch: u64) {
        if self.epoch != epoch {
            self.epoch = epoch;
            for s in &mut self.slots {
                s.job = None;
            }
        }
    }
}

/// The header of an action batch for the simulator of `seat`.
fn act_header(seat: u32, step: u64, num_slots: usize, act_len: usize) -> ActHeader {
    ActHeader {
        sim_id: seat,
        step,
        num_slots: num_slots as u32,
        action_len: act_len as u32,
        ..ActHeader::default()
    }
}

/// What the policy knows about the agent simulators must declare.
struct Admission<'a> {
    run_id: &'a str,
    graph: &'a ProcessGraph,
    spec: &'a fgrl_sim::EnvSpec,
    morphology: Option<&'a str>,
}

impl Admission<'_> {
    /// The seat a join request gets, or why it is refused; `Ok((seat, Some(k)))`
    /// when link `k` holds the seat and is replaced.
    fn admit(
        &self,
        req: &JoinRequest,
        edges: &[u32],
        links: &[LinkMeta],
    ) -> Result<(u32, Option<usize>), String> {
        let name = get_name(&req.name);
        if let Some(why) = version_refusal(&name, self.run_id, req.version, req.fingerprint) {
            return Err(why);
        }
        let decl = AgentDecl::read(req, edges)?;
        decl.check(req.num_slots as usize, self.spec, self.morphology)?;
        let (launched, seats) = (self.graph.simulators as u32, self.graph.seats() as u32);
        let holder = |seat: u32| links.iter().position(|l| l.seat == seat);
        if req.seat == ANY_SEAT {
            if self.graph.external_seats == 0 {
                return Err(format!(
                    "run {} takes no simulators started by hand (processes.external.count is 0)",
                    self.run_id
                ));
            }
            return (launched..seats)
                .find(|&s| holder(s).is_none())
                .map(|s| (s, None))
                .ok_or_else(|| {
                    format!(
                        "all {} external seats of run {} are taken (processes.external.count)",
                        self.graph.external_seats, self.run_id
                    )
                });
        }
        let seat = req.seat;
        if seat >= seats {
            return Err(format!(
                "seat {seat} does not exist: run {} has seats 0..{seats} ({launched} for `fgrl launch`'s simulators, {} for simulators started by hand)",
                self.run_id, self.graph.external_seats
            ));
        }
        match holder(seat) {
            // The launcher starts one process per seat: a new one means the old one is gone.
            Some(k) if req.flags & join_flags::MANAGED != 0 => Ok((seat, Some(k))),
            Some(k) => Err(format!(
                "seat {seat} of run {} is taken by simulator {:?}",
                self.run_id, links[k].name
            )),
            None => Ok((seat, None)),
        }
    }
}

/// Runs the policy process of the run until the trainer says the run is
/// over; its latency counters go to `profile_dir` at checkpoints and when it stops.
pub fn run_policy(
    run_id: &str,
    config: &RunConfig,
    profile_dir: Option<PathBuf>,
) -> Result<(), RoleError> {
    let prof = Mutex::new(Profiler::new("policy", 0, profile_dir));
    let r = policy_process(run_id, config, &prof);
    prof.lock().unwrap_or_else(|e| e.into_inner()).write();
    r
}

/// Removes link `k`: its unfinished jobs run again elsewhere; a hung
/// simulator the launcher manages is killed so that the launcher replaces it.
fn drop_link(shared: &mut Shared, k: usize, reason: &str, kill: bool) -> LinkMeta {
    let link = shared.links.remove(k);
    let mut again = 0;
    if let Some(w) = shared.work.as_mut() {
        for j in link.jobs.iter().flatten() {
            w.requeue(*j);
            again += 1;
        }
    }
    eprintln!(
        "fgrl policy: lost simulator {:?} (seat {}, pid {}): {reason}; {again} unfinished episode(s) will run again",
        link.name, link.seat, link.pid
    );
    if kill && link.managed && link.pid > 0 {
        // SAFETY: kill(2) with a pid the simulator declared; SIGKILL of a
        // process of this run that stopped answering (the launcher restarts it).
        unsafe { libc::kill(link.pid as libc::pid_t, libc::SIGKILL) };
    }
    link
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
    opened: &'a std::sync::Condvar,
    prof: &'a Mutex<Profiler>,
}

impl PolicyCtx<'_> {
    fn lock(&self) -> std::sync::MutexGuard<'_, Shared> {
        self.shared.lock().unwrap_or_else(|e| e.into_inner())
    }
    fn record(&self, hop: Hop, start: u64, end: u64, tid: u32, generation: u64) {
        self.prof
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .record(hop, start, end, tid, generation);
    }
    /// The lane that serves `seat`: launched simulators are spread over the
    /// lanes as the launcher spreads them over the CPUs (see [`sim_cpu`]).
    fn lane_of(&self, seat: u32) -> usize {
        seat as usize % self.lanes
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

/// The CPU a policy lane, and the launched simulators it serves, run on when
/// `processes.policy.pin` is in effect ([`ProcessGraph::pins`]): lane `k` on
/// CPU `k mod cores`, and the simulator of seat `s` on its lane's CPU. A simulator and the thread that computes its
/// actions then wake each other on one CPU (cheap), not across CPUs.
pub fn sim_cpu(seat: usize, lanes: usize) -> usize {
    lane_cpu(seat % lanes.max(1))
}

fn lane_cpu(lane: usize) -> usize {
    lane % std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Pins the calling thread to `cpu` (best effort: a failure is reported).
pub fn pin_to_cpu(cpu: usize, who: &str) {
    // SAFETY: cpu_set_t is plain data, zeroed is the empty set; CPU_SET and
    // sched_setaffinity get a pointer to it and its size, pid 0 is this thread.
    let rc = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
    };
    if rc != 0 {
        eprintln!(
            "fgrl {who}: could not pin to CPU {cpu}: {}",
            std::io::Error::last_os_error()
        );
    }
}

fn policy_process(
    run_id: &str,
    config: &RunConfig,
    prof: &Mutex<Profiler>,
) -> Result<(), RoleError> {
    let graph = ProcessGraph::from_config(config)?;
    let (proto, policy) = build_parts(config)?;
    let levels = policy.num_levels();
    if levels > MAX_LEVELS {
        return Err(RoleError::Invalid(format!(
            "the hierarchy has {levels} levels; the protocol carries at most {MAX_LEVELS}"
        )));
    }
    let spec = proto.spec().clone();
    let shared = Mutex::new(Shared {
        work: None,
        links: Vec::new(),
        epoch: 0,
        shutdown: false,
        fatal: None,
    });
    let opened = std::sync::Condvar::new();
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
    };
    let stop = AtomicBool::new(false);
    std::thread::scope(|s| {
        // The control thread's node exists before the lanes start (they wake it).
        let node = RunNode::open(run_id, "policy")?;
        let control_rx = node.receiver_with::<u8, u64>(
            &ctx.control_channel(),
            Ports {
                senders: ctx.lanes,
                receivers: 1,
            },
        )?;
        let lanes: Vec<_> = (0..ctx.lanes)
            .map(|k| {
                let (ctx, stop) = (&ctx, &stop);
                s.spawn(move || {
                    let r = lane_loop(ctx, k, stop);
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
        let r = control_loop(&ctx, &node, &control_rx, &spec, &stop);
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

/// The control thread: joins, parameter batches, liveness, returns.
fn control_loop(
    ctx: &PolicyCtx<'_>,
    node: &RunNode,
    control_rx: &Receiver<u8, u64>,
    spec: &fgrl_sim::EnvSpec,
    stop: &AtomicBool,
) -> Result<(), RoleError> {
    let (graph, run_id) = (ctx.graph, ctx.run_id);
    let every = ctx.config.run.checkpoint_every.max(1);
    let sizes = ctx.policy.param_counts();
    let morphology = match &ctx.config.env {
        EnvConfig::External(c) => c.morphology.clone(),
        _ => None,
    };
    let admission = Admission {
        run_id,
        graph,
        spec,
        morphology: morphology.as_deref(),
    };
    let params_rx = node.receiver::<f32, ParamsHeader>(channels::PARAMS)?;
    let returns_tx = node.sender::<EpisodeReturn, ReturnsHeader>(channels::RETURNS, 1024)?;
    let join_rx = node.receiver_with::<u32, JoinRequest>(channels::JOIN, JOIN_CHANNEL_PORTS)?;
    let reply_tx = node.sender_with::<u8, JoinReply>(channels::REPLY, 256, REPLY_CHANNEL_PORTS)?;
    let lane_tx = (0..ctx.lanes)
        .map(|k| node.sender::<u8, u64>(&ctx.lane_channel(k), 1))
        .collect::<Result<Vec<_>, _>>()?;
    let wake_lane = |k: usize| lane_tx[k].send(0, |_| 0);
    let wake_all = || -> Result<(), IpcError> {
        for k in 0..ctx.lanes {
            wake_lane(k)?;
        }
        Ok(())
    };
    let waiter = Waiter::new()?;
    let mut last_done: Option<ParamsHeader> = None;
    let mut last_check = Instant::now();
    let mut last_served = Instant::now();
    let levels = ctx.levels;
    let session = ctx.session;
    let hello = |work: Option<&Work>| {
        returns_tx.send(0, |_| {
            let mut r = ReturnsHeader {
                kind: returns_kind::HELLO,
                policy_session: session,
                num_levels: levels as u32,
                sent_ns: now_ns(),
                ..ReturnsHeader::default()
            };
            if let Some(w) = work {
                r.has_batch = 1;
                r.trainer_session = w.header.trainer_session;
                r.generation = w.header.generation;
                r.phase = w.header.phase;
            }
            r
        })
    };
    hello(None)?;
    // Which channels to look at: bit 0 params, bit 1 join, bit 2 the lanes.
    let mut woken: u128 = u128::MAX;
    loop {
        if stop.load(Ordering::SeqCst) {
            return Ok(());
        }
        // Simulators asking to join.
        while ipc::woken(woken, 1) {
            let Some(sample) = join_rx.try_receive()? else {
                break;
            };
            let req = *sample.user_header();
            let name = get_name(&req.name);
            let mut sh = ctx.lock();
            // A repeated request (our reply crossed it): answer the same again.
            if let Some(l) = sh.links.iter().find(|l| l.nonce == req.nonce) {
                let r = l.reply;
                reply_tx.send(0, |_| r)?;
                continue;
            }
            match admission.admit(&req, sample.payload(), &sh.links) {
                Err(message) => {
                    drop(sh);
                    eprintln!(
                        "fgrl policy: refused simulator {name:?} (pid {}): {message}",
                        req.pid
                    );
                    reply_tx.send(message.len(), |p| {
                        p.copy_from_slice(message.as_bytes());
                        JoinReply {
                            status: join_status::REFUSED,
                            nonce: req.nonce,
                            ..JoinReply::default()
                        }
                    })?;
                }
                Ok((seat, replaced)) => {
                    let mut woke = Vec::new();
                    if let Some(k) = replaced {
                        let old = drop_link(&mut sh, k, "a new process took its seat", false);
                        woke.push(old.lane);
                    }
                    let slots = req.num_slots as usize;
                    let reply = JoinReply {
                        status: join_status::ACCEPTED,
                        nonce: req.nonce,
                        session: random_id(),
                        seat,
                        num_slots: slots as u32,
                        step_timeout_ms: graph.sim_timeout.as_millis() as u32,
                        max_steps: spec.max_steps as u32,
                        ..JoinReply::default()
                    };
                    let lane = ctx.lane_of(seat);
                    sh.links.push(LinkMeta {
                        seat,
                        nonce: req.nonce,
                        pid: req.pid,
                        managed: req.flags & join_flags::MANAGED != 0,
                        name: name.clone(),
                        session: reply.session,
                        num_slots: slots,
                        reply,
                        lane,
                        jobs: vec![None; slots],
                        ready: false,
                        busy: true,
                        sent_at: Instant::now(),
                        opened: false,
                        lost: None,
                        non_finite_job: None,
                    });
                    drop(sh);
                    woke.push(lane);
                    // The lane opens the session's ports before the reply goes
                    // out, so the simulator never races it creating them.
                    for k in woke {
                        wake_lane(k)?;
                    }
                    let waiting = |sh: &mut Shared| {
                        !stop.load(Ordering::SeqCst)
                            && sh
                                .links
                                .iter()
                                .find(|l| l.nonce == req.nonce)
                                .is_some_and(|l| !l.opened && l.lost.is_none())
                    };
                    drop(
                        ctx.opened
                            .wait_timeout_while(ctx.lock(), Duration::from_secs(5), waiting)
                            .unwrap_or_else(|e| e.into_inner()),
                    );
                    reply_tx.send(0, |_| reply)?;
                    eprintln!(
                        "fgrl policy: simulator {name:?} (pid {}, {slots} slots) joined as seat {seat}",
                        req.pid
                    );
                }
            }
        }

        // Parameter batches from the trainer.
        while ipc::woken(woken, 0) {
            let Some(sample) = params_rx.try_receive()? else {
                break;
            };
            let recv_ns = now_ns();
            let h = *sample.user_header();
            check_peer(params_rx.channel(), h.version, h.fingerprint).map_err(protocol)?;
            ctx.record(Hop::ParamsToPolicy, h.sent_ns, recv_ns, 0, h.generation);
            match Phase::from_wire(h.phase) {
                Some(Phase::Shutdown) => {
                    ctx.lock().shutdown = true;
                    wake_all()?;
                    return Ok(());
                }
                None => return Err(protocol(format!("params: unknown phase {}", h.phase)).into()),
                _ => {}
            }
            let mut sh = ctx.lock();
            // The trainer repeats a batch until it hears that it arrived.
            if sh.work.as_ref().is_some_and(|w| w.header.same_batch(&h))
                || last_done.is_some_and(|d| d.same_batch(&h))
            {
                continue;
            }
            if h.phase == Phase::Train as u32 && h.generation.is_multiple_of(every) {
                ctx.prof.lock().unwrap_or_else(|e| e.into_inner()).write();
            }
            let theirs: Vec<usize> = h.level_sizes[..(h.num_levels as usize).min(MAX_LEVELS)]
                .iter()
                .map(|&n| n as usize)
                .collect();
            if theirs != sizes {
                return Err(protocol(format!(
                    "params: level sizes {theirs:?}, this policy has {sizes:?} (different configs?)"
                ))
                .into());
            }
            if sample.payload().len() != h.payload_sets() * h.set_len() {
                return Err(protocol(format!(
                    "params: {} values for {} sets of {}",
                    sample.payload().len(),
                    h.payload_sets(),
                    h.set_len()
                ))
                .into());
            }
            if let Some(old) = sh.work.take() {
                // A restarted trainer sends its own batch: the old one is dropped
                // (reports of its episodes still on the way are ignored).
                eprintln!(
                    "fgrl policy: generation {} from a new trainer session replaces generation {}",
                    h.generation, old.header.generation
                );
                sh.epoch += 1;
                for l in &mut sh.links {
                    l.jobs.fill(None);
                }
            }
            sh.work = Some(Work {
                header: h,
                params: Arc::new(sample.payload().to_vec()),
                next_job: 0,
                requeued: Vec::new(),
                non_finite: vec![0; h.num_jobs()],
                results: vec![None; h.num_jobs()],
                done: 0,
            });
            hello(sh.work.as_ref())?;
            drop(sh);
            wake_all()?;
        }
        if ipc::woken(woken, 2) {
            while control_rx.try_receive()?.is_some() {}
        }

        // Liveness, at most every tick: dead processes, silent or hung
        // simulators, links a lane found broken.
        let mut sh = ctx.lock();
        let flagged = sh.links.iter().any(|l| l.lost.is_some());
        if last_check.elapsed() >= LIVENESS_TICK || flagged {
            let dead = if last_check.elapsed() >= LIVENESS_TICK {
                last_check = Instant::now();
                drop(sh);
                let d = node.reap_dead()?;
                sh = ctx.lock();
                d
            } else {
                Vec::new()
            };
            let mut lost: Vec<(usize, String, bool)> = Vec::new();
            for (li, link) in sh.links.iter().enumerate() {
                let id = format!("{:016x}", link.nonce);
                if let Some(e) = &link.lost {
                    // A managed simulator that sent a non-finite value is
                    // killed and replaced, like a hung one.
                    lost.push((li, e.clone(), link.non_finite_job.is_some()));
                } else if dead.iter().any(|d| d.ends_with(&id)) {
                    lost.push((li, "its process died".into(), false));
                } else if link.busy && link.sent_at.elapsed() > graph.sim_timeout {
                    let e = format!(
                        "no answer within {:.1} s (processes.sim.timeout)",
                        graph.sim_timeout.as_secs_f64()
                    );
                    lost.push((li, e, true));
                }
            }
            let requeued = !lost.is_empty();
            for (li, reason, kill) in lost.into_iter().rev() {
                let gone = drop_link(&mut sh, li, &reason, kill);
                if let (Some(j), Some(w)) = (gone.non_finite_job, sh.work.as_mut()) {
                    if let Some(n) = w.non_finite.get_mut(j) {
                        *n += 1;
                        if *n >= NON_FINITE_STRIKES {
                            let tag = w.header.job(j).tag;
                            return Err(RoleError::NonFinite(format!(
                                "episode {} of parameter set {} (generation {}, phase {}) sent non-finite values on {n} simulators in a row (last: seat {}: {reason}): the task itself produces them at this episode's seed; the run was stopped",
                                tag.episode, tag.set, tag.generation, tag.phase, gone.seat
                            )));
                        }
                    }
                }
            }
            if sh.links.iter().any(|l| l.ready) || sh.work.is_none() {
                last_served = Instant::now();
            } else if let Some(w) = graph.sim_wait.filter(|&w| last_served.elapsed() > w) {
                return Err(RoleError::NoSimulator(format!(
                    "no simulator has served run {run_id} for {:.0} s (processes.external.wait): {} launched, {} seats for simulators started by hand",
                    w.as_secs_f64(),
                    graph.simulators,
                    graph.external_seats
                )));
            }
            let idle = sh.work.is_none();
            drop(sh);
            if idle {
                hello(None)?;
            }
            if requeued {
                // Dropped links' ports go, and their jobs may go to any lane.
                wake_all()?;
            }
            sh = ctx.lock();
        }

        // A finished batch goes back to the trainer, in job order.
        if sh.work.as_ref().is_some_and(|w| w.done == w.results.len()) {
            let w = sh.work.take().expect("checked");
            drop(sh);
            let n = w.results.len();
            returns_tx.send(n, |out| {
                for (o, r) in out.iter_mut().zip(&w.results) {
                    *o = r.expect("every job finished");
                }
                ReturnsHeader {
                    generation: w.header.generation,
                    phase: w.header.phase,
                    num_levels: levels as u32,
                    num_episodes: n as u32,
                    sent_ns: now_ns(),
                    policy_session: session,
                    trainer_session: w.header.trainer_session,
                    ..ReturnsHeader::default()
                }
            })?;
            last_done = Some(w.header);
            woken = u128::MAX;
            continue; // a sample may be waiting already
        }
        drop(sh);

        let listeners = [
            params_rx.listener(),
            join_rx.listener(),
            control_rx.listener(),
        ];
        woken = match waiter.wait_which(&listeners, LIVENESS_TICK)? {
            0 => u128::MAX, // the tick: look at everything
            w => w,
        };
    }
}

/// A lane: serves the links of its seats, computing each simulator's
/// actions on this thread (pinned to its CPU with `processes.policy.pin`).
fn lane_loop(ctx: &PolicyCtx<'_>, lane: usize, stop: &AtomicBool) -> Result<(), RoleError> {
    if ctx.graph.pins() {
        pin_to_cpu(lane_cpu(lane), "policy");
    }
    let node = RunNode::open(ctx.run_id, &format!("policy-lane{lane}"))?;
    let wake_rx = node.receiver::<u8, u64>(&ctx.lane_channel(lane))?;
    let control_tx = node.sender_with::<u8, u64>(
        &ctx.control_channel(),
        1,
        Ports {
            senders: ctx.lanes,
            receivers: 1,
        },
    )?;
    let waiter = Waiter::new()?;
    let mut links: Vec<LaneLink> = Vec::new();
    let (obs_len, act_len, levels) = (ctx.obs_len, ctx.act_len, ctx.levels);
    let mut woken: u128 = u128::MAX;
    loop {
        if ipc::woken(woken, 0) {
            while wake_rx.try_receive()?.is_some() {}
        }
        // New links, dropped links, a replaced batch, jobs for idle links.
        let mut sh = ctx.lock();
        if !sh.shutdown && stop.load(Ordering::SeqCst) {
            return Ok(());
        }
        if sh.shutdown {
            for l in &links {
                l.act_tx.send(0, |_| ActHeader {
                    control: control::SHUTDOWN,
                    ..act_header(l.seat, l.step + 1, l.slots.len(), act_len)
                })?;
            }
            return Ok(());
        }
        for l in &mut links {
            l.follow(sh.epoch);
        }
        let before = links.len();
        links.retain(|l| sh.links.iter().any(|m| m.nonce == l.nonce));
        if links.len() != before {
            // The woken bits were for the old list: look at every link.
            woken = u128::MAX;
        }
        let sh_epoch = sh.epoch;
        for m in sh.links.iter_mut().filter(|m| m.lane == lane) {
            if links.iter().any(|l| l.nonce == m.nonce) {
                continue;
            }
            let opened = (|| -> Result<LaneLink, IpcError> {
                Ok(LaneLink {
                    nonce: m.nonce,
                    seat: m.seat,
                    obs_rx: node
                        .receiver::<f32, ObsHeader>(&channels::session(m.seat, m.session, "obs"))?,
                    act_tx: node.sender::<f32, ActHeader>(
                        &channels::session(m.seat, m.session, "act"),
                        m.num_slots * act_len,
                    )?,
                    slots: (0..m.num_slots).map(|_| SlotRun::new(ctx.policy)).collect(),
                    step: 0,
                    ready: false,
                    epoch: sh_epoch,
                })
            })();
            m.sent_at = Instant::now();
            m.opened = true;
            match opened {
                Ok(l) => links.push(l),
                Err(e) => m.lost = Some(format!("its session's ports could not be opened: {e}")),
            }
            ctx.opened.notify_all();
        }
        let cmds = sh.commands_for_idle(lane, act_len);
        drop(sh);
        for (nonce, mut h, jobs) in cmds {
            let Some(l) = links.iter_mut().find(|l| l.nonce == nonce) else {
                continue;
            };
            for ((slot, &cmd), job) in l.slots.iter_mut().zip(&h.slots).zip(jobs) {
                set_job(slot, cmd, job);
            }
            l.step += 1;
            h.step = l.step;
            h.policy_done_ns = now_ns();
            l.act_tx.send(l.slots.len() * act_len, |_| h)?;
        }

        // Observation batches of this lane's simulators.
        let mut finished_batch = false;
        'links: for (li, link) in links.iter_mut().enumerate() {
            if !ipc::woken(woken, li + 1) {
                continue;
            }
            if link.ready && !link.obs_rx.connected() {
                flag_lost(ctx, link.nonce, "it left the run".into());
                finished_batch = true;
                continue;
            }
            while let Some(sample) = link.obs_rx.try_receive()? {
                let recv_ns = now_ns();
                let h = *sample.user_header();
                let n = link.slots.len();
                if let Err(e) = check_peer(link.obs_rx.channel(), h.version, h.fingerprint) {
                    flag_lost(ctx, link.nonce, e);
                    finished_batch = true;
                    continue 'links;
                }
                if h.num_slots as usize != n || h.obs_len as usize != obs_len {
                    let e = format!(
                        "it sent {} slots × {} observations, expected {n} × {obs_len}",
                        h.num_slots, h.obs_len
                    );
                    flag_lost(ctx, link.nonce, e);
                    finished_batch = true;
                    continue 'links;
                }
                // The batch state, under the lock: is there work, is this link still ours.
                let mut sh = ctx.lock();
                link.follow(sh.epoch);
                let Some(meta) = sh.links.iter_mut().find(|m| m.nonce == link.nonce) else {
                    continue 'links;
                };
                meta.busy = false;
                if !meta.ready {
                    meta.ready = true;
                    link.ready = true;
                    continue;
                }
                let Some(w) = sh.work.as_ref() else {
                    continue;
                };
                let (header, params) = (w.header, Arc::clone(&w.params));
                drop(sh);
                let generation = header.generation;
                let seat = link.seat;
                ctx.record(Hop::SimToPolicy, h.sim_sent_ns, recv_ns, seat, generation);
                let mut reports = h.slots;
                for (k, slot) in link.slots.iter().enumerate() {
                    let rep = &mut reports[k];
                    if rep.kind == slot_kind::IDLE {
                        continue;
                    }
                    if slot.job.is_none() {
                        // An episode of a dropped batch: forget it.
                        rep.kind = slot_kind::IDLE;
                    } else if rep.tag != slot.tag {
                        let e = format!("slot {k} reports {:?}, expected {:?}", rep.tag, slot.tag);
                        flag_lost(ctx, link.nonce, e);
                        finished_batch = true;
                        continue 'links;
                    }
                }
                // Non-finite values are a protocol error of this simulator,
                // never data: the session is dropped, its episodes run again.
                if let Some(bad) =
                    first_non_finite(&reports[..n], sample.payload(), obs_len, ctx.obs_dim)
                {
                    let job = link.slots[bad.slot].job;
                    flag_non_finite(ctx, link.nonce, bad.to_string(), job);
                    finished_batch = true;
                    continue 'links;
                }
                let mut cmds = ActHeader {
                    obs_sent_ns: h.sim_sent_ns,
                    policy_recv_ns: recv_ns,
                    ..act_header(seat, link.step + 1, n, act_len)
                };
                let (nonce, epoch) = (link.nonce, link.epoch);
                let mut scratch = vec![0.0f32; n * act_len];
                let step = |acts: &mut [f32], cmds: &mut ActHeader, slots: &mut [SlotRun]| {
                    let nexts: Vec<Next> = slots
                        .iter_mut()
                        .zip(acts.chunks_mut(act_len))
                        .enumerate()
                        .map(|(k, (slot, a))| {
                            let p = slot
                                .job
                                .map_or([&[][..]; MAX_LEVELS], |j| params_in(&header, &params, j));
                            slot.advance(
                                ctx.policy,
                                &ctx.config.reward,
                                &reports[k],
                                obs_of(sample.payload(), k, obs_len),
                                a,
                                &p[..levels],
                            )
                        })
                        .collect();
                    // Record finished episodes, hand out the next jobs (in slot order).
                    let mut sh = ctx.lock();
                    let same = sh
                        .work
                        .as_ref()
                        .is_some_and(|w| w.header.same_batch(&header))
                        && sh.epoch == epoch;
                    let mut continuing = false;
                    let Some(meta_i) = sh.links.iter().position(|m| m.nonce == nonce) else {
                        return (false, false);
                    };
                    let sh = &mut *sh;
                    for (k, (slot, next)) in slots.iter_mut().zip(nexts).enumerate() {
                        let w = sh.work.as_mut().filter(|_| same);
                        let cmd = match (next, w) {
                            (_, None) => {
                                slot.job = None;
                                SlotCommand::default()
                            }
                            (Next::Step, Some(_)) => SlotCommand {
                                kind: slot_kind::STEP,
                                reserved: 0,
                                seed: 0,
                                tag: slot.tag,
                            },
                            (next, Some(w)) => {
                                // Finished or idle: record, then the next job.
                                if let Next::Finished(r) = next {
                                    if let Some(j) = slot.job.take() {
                                        w.results[j] = Some(r);
                                        w.done += 1;
                                    }
                                }
                                let c = w.assign(&mut sh.links[meta_i].jobs[k]);
                                set_job(slot, c, sh.links[meta_i].jobs[k]);
                                c
                            }
                        };
                        continuing |= cmd.kind != slot_kind::IDLE;
                        sh.links[meta_i].jobs[k] = slot.job;
                        cmds.slots[k] = cmd;
                    }
                    let done = sh.work.as_ref().is_some_and(|w| w.done == w.results.len());
                    let meta = &mut sh.links[meta_i];
                    if continuing {
                        meta.busy = true;
                        meta.sent_at = Instant::now();
                    }
                    (continuing, done)
                };
                let (continuing, done) = step(&mut scratch, &mut cmds, &mut link.slots);
                let done_ns = now_ns();
                ctx.record(Hop::PolicyCompute, recv_ns, done_ns, seat, generation);
                if continuing {
                    link.step += 1;
                    cmds.policy_done_ns = done_ns;
                    if ctx.continuous {
                        bound_actions(&mut scratch);
                    }
                    link.act_tx.send(n * act_len, |acts| {
                        acts.copy_from_slice(&scratch);
                        cmds
                    })?;
                }
                if done {
                    finished_batch = true;
                }
            }
        }
        if finished_batch {
            control_tx.send(0, |_| 0)?;
        }

        let mut listeners = vec![wake_rx.listener()];
        listeners.extend(links.iter().map(|l| l.obs_rx.listener()));
        woken = match waiter.wait_which(&listeners, LIVENESS_TICK)? {
            0 => u128::MAX,
            w => w,
        };
    }
}

/// Continuous actions as the protocol promises them: finite and in
/// [-1, 1]. They come from a tanh, so this changes nothing unless a value
/// went wrong; a NaN becomes 0.
pub fn bound_actions(actions: &mut [f32]) {
    for a in actions {
        *a = if a.is_nan() { 0.0 } else { a.clamp(-1.0, 1.0) };
    }
}

/// Row `k` of an observation batch.
fn obs_of(obs: &[f32], k: usize, obs_len: usize) -> &[f32] {
    &obs[k * obs_len..(k + 1) * obs_len]
}

/// Marks a link broken for the control thread (which drops it and requeues its jobs).
fn flag_lost(ctx: &PolicyCtx<'_>, nonce: u64, reason: String) {
    if let Some(m) = ctx.lock().links.iter_mut().find(|m| m.nonce == nonce) {
        m.lost.get_or_insert(reason);
    }
}

/// [`flag_lost`] for a non-finite value in the episode of `job`.
fn flag_non_finite(ctx: &PolicyCtx<'_>, nonce: u64, reason: String, job: Option<usize>) {
    if let Some(m) = ctx.lock().links.iter_mut().find(|m| m.nonce == nonce) {
        if m.lost.is_none() {
            m.lost = Some(reason);
            m.non_finite_job = job;
        }
    }
}

/// Gives a lane's slot the job recorded for it and, with a reset, its tag.
fn set_job(slot: &mut SlotRun, cmd: SlotCommand, job: Option<usize>) {
    slot.job = job;
    if cmd.kind == slot_kind::RESET {
        slot.tag = cmd.tag;
    }
}

// ------------------------------------------------------------------ trainer

/// Runs an [`Experiment`]'s episode batches on the policy and simulator
/// processes: one `params` sample out, one `returns` sample back per batch.
///
/// The batch is sent again until the policy acknowledges it (a hello naming
/// it), and again whenever a policy with another session says hello (the
/// policy was restarted and lost it), so a policy crash costs the batch's
/// episodes, never the generation.
pub struct IpcRunner {
    node: RunNode,
    params_tx: Sender<f32, ParamsHeader>,
    returns_rx: Receiver<EpisodeReturn, ReturnsHeader>,
    waiter: Waiter,
    sizes: Vec<usize>,
    prof: Profiler,
    checkpoint_every: u64,
    session: u64,
    policy_wait: Duration,
}

/// How long the trainer waits for the policy to acknowledge a batch before it sends it again.
pub const ACK_TIMEOUT: Duration = Duration::from_secs(1);

impl IpcRunner {
    /// Joins the run and waits up to `policy_wait` for the policy process to
    /// appear (and, later, for it to come back when it went away); the latency
    /// counters go to `profile_dir` every `checkpoint_every` generations and at the end.
    pub fn connect(
        node: RunNode,
        sizes: Vec<usize>,
        profile_dir: Option<PathBuf>,
        checkpoint_every: u64,
        policy_wait: Duration,
    ) -> Result<Self, IpcError> {
        if sizes.len() > MAX_LEVELS {
            return Err(IpcError::Protocol(format!(
                "{} levels; the protocol carries at most {MAX_LEVELS}",
                sizes.len()
            )));
        }
        let returns_rx = node.receiver::<EpisodeReturn, ReturnsHeader>(channels::RETURNS)?;
        let total: usize = sizes.iter().sum();
        let params_tx = node.sender::<f32, ParamsHeader>(channels::PARAMS, total * 8)?;
        params_tx.wait_connected(&node, policy_wait)?;
        Ok(IpcRunner {
            node,
            params_tx,
            returns_rx,
            waiter: Waiter::new()?,
            sizes,
            prof: Profiler::new("trainer", 0, profile_dir),
            checkpoint_every: checkpoint_every.max(1),
            session: random_id(),
            policy_wait,
        })
    }

    fn header(&self, phase: Phase) -> ParamsHeader {
        let mut h = ParamsHeader {
            phase: phase as u32,
            num_levels: self.sizes.len() as u32,
            trainer_session: self.session,
            ..ParamsHeader::default()
        };
        for (d, &s) in h.level_sizes.iter_mut().zip(&self.sizes) {
            *d = s as u32;
        }
        h
    }

    fn send_batch(&self, sets: &[&Vec<Vec<f32>>], h: &mut ParamsHeader) -> Result<(), IpcError> {
        let set_len = h.set_len();
        self.params_tx.send(sets.len() * set_len, |out| {
            let mut at = 0;
            for level in sets.iter().copied().flatten() {
                out[at..at + level.len()].copy_from_slice(level);
                at += level.len();
            }
            h.sent_ns = now_ns();
            *h
        })
    }

    /// Runs `batch`, led by the evaluation `lead` of the previous
    /// generation's means when given; the results of every job, the lead's first.
    fn run_batch(
        &mut self,
        batch: &EpisodeBatch,
        lead: Option<&EpisodeBatch>,
    ) -> Result<Vec<EpisodeResult>, IpcError> {
        let phase = match batch.phase {
            BatchPhase::Train => Phase::Train,
            BatchPhase::Eval => Phase::Eval,
        };
        let mut h = self.header(phase);
        h.generation = batch.generation;
        h.run_seed = batch.run_seed;
        h.common_seeds = batch.common_seeds as u32;
        h.num_sets = batch.param_sets.len() as u32;
        h.episodes_per_set = batch.episodes_per_set as u32;
        if let Some(e) = lead {
            let fits = phase == Phase::Train
                && e.phase == BatchPhase::Eval
                && e.param_sets.len() == 1
                && e.generation + 1 == batch.generation
                && e.run_seed == batch.run_seed
                && e.num_jobs() > 0;
            if !fits {
                return Err(IpcError::Protocol(format!(
                    "an evaluation of generation {} cannot lead the training batch of generation {}",
                    e.generation, batch.generation
                )));
            }
            h.lead_eval_episodes = e.num_jobs() as u32;
        }
        if phase == Phase::Train && batch.generation.is_multiple_of(self.checkpoint_every) {
            self.prof.write();
        }
        let sets: Vec<&Vec<Vec<f32>>> = lead
            .iter()
            .flat_map(|e| e.param_sets.iter())
            .chain(batch.param_sets.iter())
            .collect();
        for set in &sets {
            let lens: Vec<usize> = set.iter().map(|p| p.len()).collect();
            if lens != self.sizes {
                return Err(IpcError::Protocol(format!(
                    "parameter set of sizes {lens:?}, expected {:?}",
                    self.sizes
                )));
            }
        }
        self.send_batch(&sets, &mut h)?;
        let first_sent_ns = h.sent_ns;
        let mut sent_at = Instant::now();
        let mut acked_by: Option<u64> = None;
        let mut policy_missing: Option<Instant> = None;
        let mut policy_lost = false;
        loop {
            while let Some(sample) = self.returns_rx.try_receive()? {
                let recv_ns = now_ns();
                let rh = *sample.user_header();
                check_peer(self.returns_rx.channel(), rh.version, rh.fingerprint)
                    .map_err(IpcError::Protocol)?;
                let ours = rh.trainer_session == h.trainer_session
                    && rh.generation == h.generation
                    && rh.phase == h.phase;
                if rh.kind == returns_kind::HELLO {
                    if rh.has_batch != 0 && ours {
                        acked_by = Some(rh.policy_session);
                    } else if acked_by.is_some_and(|p| p != rh.policy_session) {
                        eprintln!(
                            "fgrl trainer: the policy process was restarted; sending generation {} again",
                            h.generation
                        );
                        self.send_batch(&sets, &mut h)?;
                        sent_at = Instant::now();
                        acked_by = None;
                    }
                    continue;
                }
                if !ours {
                    continue; // returns of a batch of an earlier trainer process
                }
                let g = h.generation;
                self.prof
                    .record(Hop::ReturnsToTrainer, rh.sent_ns, recv_ns, 0, g);
                self.prof.record(Hop::Batch, first_sent_ns, recv_ns, 0, g);
                if rh.num_episodes as usize != h.num_jobs()
                    || sample.payload().len() != h.num_jobs()
                {
                    return Err(IpcError::Protocol(format!(
                        "returns of generation {} phase {} with {} episodes; expected {}",
                        rh.generation,
                        rh.phase,
                        rh.num_episodes,
                        h.num_jobs()
                    )));
                }
                let levels = self.sizes.len();
                return sample
                    .payload()
                    .iter()
                    .enumerate()
                    .map(|(j, r)| {
                        let want = h.job(j).tag;
                        if r.tag != want {
                            return Err(IpcError::Protocol(format!(
                                "returns: job {j} holds {:?}, expected {want:?}",
                                r.tag
                            )));
                        }
                        Ok(EpisodeResult {
                            returns: r.returns[..levels].to_vec(),
                            steps: r.steps,
                            stats: stats_from_wire(r.flags, r.success, r.nmi),
                        })
                    })
                    .collect();
            }
            if acked_by.is_none() && sent_at.elapsed() > ACK_TIMEOUT && self.params_tx.connected() {
                if std::mem::take(&mut policy_lost) {
                    eprintln!(
                        "fgrl trainer: the policy process was restarted; sending generation {} again",
                        h.generation
                    );
                } else {
                    eprintln!(
                        "fgrl trainer: no policy process acknowledged generation {} within {:.0} s; sending generation {} again",
                        h.generation,
                        ACK_TIMEOUT.as_secs_f64(),
                        h.generation
                    );
                }
                self.send_batch(&sets, &mut h)?;
                sent_at = Instant::now();
            }
            if self
                .waiter
                .wait(&[self.returns_rx.listener()], LIVENESS_TICK)?
                == Wake::Tick
            {
                // A killed policy's ports linger until its node is removed.
                self.node.reap_dead()?;
                if self.params_tx.connected() {
                    policy_missing = None;
                } else {
                    acked_by = None;
                    policy_lost = true;
                    let t = *policy_missing.get_or_insert_with(Instant::now);
                    if t.elapsed() > self.policy_wait {
                        return Err(IpcError::PeerGone(format!(
                            "no policy process for {:.0} s (processes.trainer.policy_wait)",
                            self.policy_wait.as_secs_f64()
                        )));
                    }
                }
            }
        }
    }

    /// Tells the policy (and through it every simulator) that the run is over.
    pub fn shutdown(&mut self) -> Result<(), IpcError> {
        self.prof.write();
        let h = self.header(Phase::Shutdown);
        self.params_tx.send(0, |_| h)?;
        // Give the policy a moment to forward it before our node goes away.
        self.node.sleep(Duration::from_millis(20)).ok();
        Ok(())
    }
}

impl EpisodeRunner for IpcRunner {
    fn run(&mut self, batch: &EpisodeBatch) -> Result<Vec<EpisodeResult>, TrainError> {
        self.run_batch(batch, None).map_err(runner_error)
    }
    /// One batch on the wire: the training batch led by the evaluation
    /// ([`ParamsHeader::lead_eval_episodes`]).
    fn run_with_eval(
        &mut self,
        eval: &EpisodeBatch,
        train: &EpisodeBatch,
    ) -> Result<(Vec<EpisodeResult>, Vec<EpisodeResult>), TrainError> {
        let mut all = self.run_batch(train, Some(eval)).map_err(runner_error)?;
        let train_results = all.split_off(eval.num_jobs());
        Ok((all, train_results))
    }
    fn finish(&mut self) {
        if let Err(e) = self.shutdown() {
            eprintln!("fgrl trainer: could not tell the other processes to stop: {e}");
        }
    }
}

fn runner_error(e: IpcError) -> TrainError {
    match e {
        IpcError::Stopped => TrainError::Interrupted,
        e => TrainError::Runner(e.to_string()),
    }
}

/// How the trainer process starts.
pub enum TrainerStart {
    /// A new run in `dir`.
    New {
        /// The resolved config.
        config: Box<RunConfig>,
        /// Run folder.
        dir: PathBuf,
    },
    /// Continue the run in `dir`.
    Resume {
        /// Run folder.
        dir: PathBuf,
        /// New generation target.
        generations: Option<u64>,
    },
}

/// Runs the trainer process; returns true when the target generation was
/// reached, false when a signal stopped it (the run folder says `interrupted`).
pub fn run_trainer(
    run_id: &str,
    start: TrainerStart,
    mut observe: impl FnMut(&GenerationRecord, u64),
) -> Result<bool, RoleError> {
    let (mut exp, graph) = match start {
        TrainerStart::New { config, dir } => {
            let graph = ProcessGraph::from_config(&config)?;
            (Experiment::create(*config, &dir)?, graph)
        }
        TrainerStart::Resume { dir, generations } => {
            let exp = Experiment::resume(&dir, generations)?;
            let graph = ProcessGraph::from_config(exp.config())?;
            (exp, graph)
        }
    };
    let node = RunNode::open(run_id, "trainer")?;
    let runner = match IpcRunner::connect(
        node,
        exp.policy().param_counts(),
        Some(exp.run_dir().join(fgrl_ipc::profiler::DIR)),
        exp.config().run.checkpoint_every,
        graph.policy_wait,
    ) {
        Ok(r) => r,
        Err(IpcError::Stopped) => {
            exp.mark_interrupted()?;
            return Ok(false);
        }
        Err(e) => {
            exp.mark_interrupted()?;
            return Err(e.into());
        }
    };
    exp.set_runner(Box::new(runner));
    let target = exp.config().run.generation_limit();
    let never = AtomicBool::new(false);
    let result = exp.run(&never, |r| observe(r, target));
    // The others stop with the run: when it is over, or stopped for a reason
    // a restart cannot fix. A trainer that fails otherwise is restarted by
    // `fgrl launch` and needs the policy and the simulators as they are.
    let ends_run = match &result {
        Ok(_) | Err(TrainError::Interrupted) => true,
        Err(e) => e.is_fatal(),
    };
    if let Some(mut r) = exp.take_runner() {
        if ends_run {
            r.finish();
        }
    }
    match result {
        Ok(done) => Ok(done),
        Err(TrainError::Interrupted) => {
            exp.mark_interrupted()?;
            Ok(false)
        }
        Err(e) => {
            exp.mark_interrupted().ok();
            Err(e.into())
        }
    }
}
