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
//!   of the whole batch to the trainer in job order.
//! * The **trainer** is the in-process [`Experiment`] (run folder, metrics,
//!   checkpoints, resume) whose episodes run through [`IpcRunner`].

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use rayon::prelude::*;

use crate::config::{EnvConfig, RunConfig};
use crate::external::AgentDecl;
use crate::ipc::graph::{GraphError, ProcessGraph};
use crate::ipc::protocol::{
    check_peer, control, flags, get_name, join_flags, join_status, now_ns, random_id, returns_kind,
    session_channel, slot_kind, ActHeader, EpisodeReturn, EpisodeTag, JoinReply, JoinRequest,
    ObsHeader, ParamsHeader, Phase, ReturnsHeader, SlotCommand, SlotReport, ANY_SEAT,
    LAYOUT_FINGERPRINT, MAX_LEVELS, PROTOCOL_VERSION,
};
use crate::ipc::{IpcError, Receiver, RunNode, Sender, Waiter, Wake, LIVENESS_TICK};
use crate::metrics::GenerationRecord;
use crate::profile::{Hop, Profiler};
use crate::rollout::{EnvPrototype, EpisodeResult, SetupError};
use crate::sim_client::{
    self, stats_from_wire, ClientError, ClientOptions, JOIN_CHANNEL, JOIN_CHANNEL_PORTS,
    REPLY_CHANNEL, REPLY_CHANNEL_PORTS,
};
use crate::train::{build_parts, BatchPhase, EpisodeBatch, EpisodeRunner, Experiment, TrainError};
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
}

impl RoleError {
    /// True when starting the process again cannot help: the config, the
    /// environment or a peer's declaration is wrong, or the run waited for
    /// simulators in vain (`fgrl launch` then stops the run instead of
    /// restarting the process).
    pub fn is_fatal(&self) -> bool {
        matches!(
            self,
            RoleError::Config(_)
                | RoleError::Graph(_)
                | RoleError::Setup(_)
                | RoleError::Invalid(_)
                | RoleError::NoSimulator(_)
                | RoleError::Train(TrainError::Setup(_))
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

fn channel_params() -> &'static str {
    "params"
}
fn channel_returns() -> &'static str {
    "returns"
}
fn protocol(e: String) -> IpcError {
    IpcError::Protocol(e)
}

// ---------------------------------------------------------------- simulator

/// Runs a simulator of the config's environment until the run is over:
/// seat `index` of `processes.sim` (`fgrl launch`'s), or with `None` any
/// free external seat. Its latency counters go to `profile_dir` (see
/// [`crate::profile`]) at checkpoints and when it stops. `managed`: started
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
    params: Vec<f32>,
    next_job: usize,
    /// Jobs of lost simulators, run again before new ones (largest first, popped from the end).
    requeued: Vec<usize>,
    results: Vec<Option<EpisodeReturn>>,
    done: usize,
}

impl Work {
    fn params_of(&self, job: usize) -> [&[f32]; MAX_LEVELS] {
        let set = job / self.header.episodes_per_set as usize;
        let mut at = set * self.header.set_len();
        let mut out: [&[f32]; MAX_LEVELS] = [&[]; MAX_LEVELS];
        for (l, o) in out
            .iter_mut()
            .enumerate()
            .take(self.header.num_levels as usize)
        {
            let n = self.header.level_sizes[l] as usize;
            *o = &self.params[at..at + n];
            at += n;
        }
        out
    }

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

    /// Hands the next job to `slot`: its reset command.
    fn assign(&mut self, slot: &mut SlotRun) -> SlotCommand {
        let Some(j) = self.take_job() else {
            slot.job = None;
            return SlotCommand::default();
        };
        let eps = self.header.episodes_per_set as usize;
        let (set, episode) = (j / eps, j % eps);
        slot.job = Some(j);
        slot.tag = EpisodeTag {
            generation: self.header.generation,
            phase: self.header.phase,
            set: set as u32,
            episode: episode as u32,
            reserved: 0,
        };
        SlotCommand {
            kind: slot_kind::RESET,
            reserved: 0,
            seed: self.header.episode_seed(set, episode),
            tag: slot.tag,
        }
    }
}

/// One simulator session, as the policy sees it.
struct SimLink {
    seat: u32,
    nonce: u64,
    pid: u32,
    managed: bool,
    name: String,
    obs_rx: Receiver<f32, ObsHeader>,
    act_tx: Sender<f32, ActHeader>,
    reply: JoinReply,
    slots: Vec<SlotRun>,
    /// The simulator's all-idle first batch arrived.
    ready: bool,
    /// An action batch is out (or, before `ready`, the first batch is awaited).
    busy: bool,
    sent_at: Instant,
    step: u64,
}

impl SimLink {
    fn act_header(&self, act_len: usize) -> ActHeader {
        ActHeader {
            sim_id: self.seat,
            step: self.step + 1,
            num_slots: self.slots.len() as u32,
            action_len: act_len as u32,
            ..ActHeader::default()
        }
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
        links: &[SimLink],
    ) -> Result<(u32, Option<usize>), String> {
        let name = get_name(&req.name);
        if req.version != PROTOCOL_VERSION || req.fingerprint != LAYOUT_FINGERPRINT {
            return Err(format!(
                "simulator {name:?} speaks fgrl protocol version {} (layout {:#018x}); run {} speaks version {PROTOCOL_VERSION} (layout {LAYOUT_FINGERPRINT:#018x}): use a client of protocol version {PROTOCOL_VERSION}",
                req.version, req.fingerprint, self.run_id
            ));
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
    let mut prof = Profiler::new("policy", 0, profile_dir);
    let r = policy_loop(run_id, config, &mut prof);
    prof.write();
    r
}

/// Removes link `k`: its unfinished jobs run again elsewhere; a hung
/// simulator the launcher manages is killed so that the launcher replaces it.
fn drop_link(
    links: &mut Vec<SimLink>,
    k: usize,
    work: &mut Option<Work>,
    reason: &str,
    kill: bool,
) {
    let link = links.remove(k);
    let mut again = 0;
    if let Some(w) = work.as_mut() {
        for j in link.slots.iter().filter_map(|s| s.job) {
            w.requeue(j);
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
}

fn policy_loop(run_id: &str, config: &RunConfig, prof: &mut Profiler) -> Result<(), RoleError> {
    let every = config.run.checkpoint_every.max(1);
    let graph = ProcessGraph::from_config(config)?;
    let (proto, policy) = build_parts(config)?;
    let levels = policy.num_levels();
    if levels > MAX_LEVELS {
        return Err(RoleError::Invalid(format!(
            "the hierarchy has {levels} levels; the protocol carries at most {MAX_LEVELS}"
        )));
    }
    let sizes = policy.param_counts();
    let spec = proto.spec().clone();
    let (obs_len, act_len) = (spec.obs_len(), spec.action_len());
    let morphology = match &config.env {
        EnvConfig::External(c) => c.morphology.clone(),
        _ => None,
    };
    let admission = Admission {
        run_id,
        graph: &graph,
        spec: &spec,
        morphology: morphology.as_deref(),
    };
    // This thread is one of the pool's workers: a batch starts computing here
    // at once instead of waking a worker and sleeping until it is done.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(graph.policy_threads)
        .use_current_thread()
        .build()
        .map_err(|e| RoleError::Invalid(format!("processes.policy.threads: {e}")))?;

    let node = RunNode::open(run_id, "policy")?;
    let session = random_id();
    let params_rx = node.receiver::<f32, ParamsHeader>(channel_params())?;
    let returns_tx = node.sender::<EpisodeReturn, ReturnsHeader>(channel_returns(), 1024)?;
    let join_rx = node.receiver_with::<u32, JoinRequest>(JOIN_CHANNEL, JOIN_CHANNEL_PORTS)?;
    let reply_tx = node.sender_with::<u8, JoinReply>(REPLY_CHANNEL, 256, REPLY_CHANNEL_PORTS)?;
    let waiter = Waiter::new()?;
    let mut links: Vec<SimLink> = Vec::new();
    let mut work: Option<Work> = None;
    let mut last_done: Option<ParamsHeader> = None;
    let mut last_check = Instant::now();
    let mut last_served = Instant::now();
    let sim_wait = graph.sim_wait;
    let hello = |work: &Option<Work>| {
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
    hello(&work)?;
    // Which channels to look at: bit 0 params, bit 1 join, bit 2 + k link k
    // (everything after anything but a wait).
    let mut woken: u128 = u128::MAX;
    let has = |woken: u128, bit: usize| bit >= 127 || woken & (1 << bit) != 0;
    loop {
        // Simulators asking to join.
        while has(woken, 1) {
            let Some(sample) = join_rx.try_receive()? else {
                break;
            };
            let req = *sample.user_header();
            let name = get_name(&req.name);
            // A repeated request (our reply crossed it): answer the same again.
            if let Some(l) = links.iter().find(|l| l.nonce == req.nonce) {
                let r = l.reply;
                reply_tx.send(0, |_| r)?;
                continue;
            }
            match admission.admit(&req, sample.payload(), &links) {
                Err(message) => {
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
                    if let Some(k) = replaced {
                        drop_link(
                            &mut links,
                            k,
                            &mut work,
                            "a new process took its seat",
                            false,
                        );
                    }
                    let sess = random_id();
                    let slots = req.num_slots as usize;
                    let reply = JoinReply {
                        status: join_status::ACCEPTED,
                        nonce: req.nonce,
                        session: sess,
                        seat,
                        num_slots: slots as u32,
                        step_timeout_ms: graph.sim_timeout.as_millis() as u32,
                        max_steps: spec.max_steps as u32,
                        ..JoinReply::default()
                    };
                    let link = SimLink {
                        seat,
                        nonce: req.nonce,
                        pid: req.pid,
                        managed: req.flags & join_flags::MANAGED != 0,
                        name: name.clone(),
                        obs_rx: node
                            .receiver::<f32, ObsHeader>(&session_channel(seat, sess, "obs"))?,
                        act_tx: node.sender::<f32, ActHeader>(
                            &session_channel(seat, sess, "act"),
                            slots * act_len,
                        )?,
                        reply,
                        slots: (0..slots).map(|_| SlotRun::new(&policy)).collect(),
                        ready: false,
                        busy: true,
                        sent_at: Instant::now(),
                        step: 0,
                    };
                    links.push(link);
                    reply_tx.send(0, |_| reply)?;
                    eprintln!(
                        "fgrl policy: simulator {name:?} (pid {}, {slots} slots) joined as seat {seat}",
                        req.pid
                    );
                }
            }
        }

        // Parameter batches from the trainer.
        while has(woken, 0) {
            let Some(sample) = params_rx.try_receive()? else {
                break;
            };
            let recv_ns = now_ns();
            let h = *sample.user_header();
            check_peer(params_rx.channel(), h.version, h.fingerprint).map_err(protocol)?;
            prof.record(Hop::ParamsToPolicy, h.sent_ns, recv_ns, 0, h.generation);
            match Phase::from_wire(h.phase) {
                Some(Phase::Shutdown) => {
                    for l in &links {
                        l.act_tx.send(0, |_| ActHeader {
                            control: control::SHUTDOWN,
                            ..l.act_header(act_len)
                        })?;
                    }
                    return Ok(());
                }
                None => return Err(protocol(format!("params: unknown phase {}", h.phase)).into()),
                _ => {}
            }
            // The trainer repeats a batch until it hears that it arrived.
            if work.as_ref().is_some_and(|w| w.header.same_batch(&h))
                || last_done.is_some_and(|d| d.same_batch(&h))
            {
                continue;
            }
            if h.phase == Phase::Train as u32 && h.generation.is_multiple_of(every) {
                prof.write();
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
            if sample.payload().len() != h.num_sets as usize * h.set_len() {
                return Err(protocol(format!(
                    "params: {} values for {} sets of {}",
                    sample.payload().len(),
                    h.num_sets,
                    h.set_len()
                ))
                .into());
            }
            if let Some(old) = work.take() {
                // A restarted trainer sends its own batch: the old one is dropped
                // (reports of its episodes still on the way are ignored).
                eprintln!(
                    "fgrl policy: generation {} from a new trainer session replaces generation {}",
                    h.generation, old.header.generation
                );
                for slot in links.iter_mut().flat_map(|l| l.slots.iter_mut()) {
                    slot.job = None;
                }
            }
            work = Some(Work {
                header: h,
                params: sample.payload().to_vec(),
                next_job: 0,
                requeued: Vec::new(),
                results: vec![None; h.num_jobs()],
                done: 0,
            });
            hello(&work)?;
        }

        // Jobs to simulators whose slots are all free, spread evenly over
        // them (a batch smaller than the slots, e.g. an evaluation, still
        // runs on every simulator; the schedule never changes the results).
        if let Some(w) = work.as_mut() {
            let free = links.iter().filter(|l| l.ready && !l.busy).count().max(1);
            let quota = w.remaining().div_ceil(free);
            for link in links.iter_mut().filter(|l| l.ready && !l.busy) {
                if !w.queued() {
                    break;
                }
                let mut h = link.act_header(act_len);
                for (k, slot) in link.slots.iter_mut().enumerate() {
                    h.slots[k] = if k < quota {
                        w.assign(slot)
                    } else {
                        slot.job = None;
                        SlotCommand::default()
                    };
                }
                h.policy_done_ns = now_ns();
                link.act_tx.send(link.slots.len() * act_len, |_| h)?;
                link.step += 1;
                link.busy = true;
                link.sent_at = Instant::now();
            }
        }

        // Observation batches: compute one simulator's actions while the others step.
        let mut lost: Vec<(usize, String, bool)> = Vec::new();
        'links: for (li, link) in links.iter_mut().enumerate() {
            if !has(woken, 2 + li) {
                continue;
            }
            while let Some(sample) = link.obs_rx.try_receive()? {
                let recv_ns = now_ns();
                let h = *sample.user_header();
                let n = link.slots.len();
                if let Err(e) = check_peer(link.obs_rx.channel(), h.version, h.fingerprint) {
                    lost.push((li, e, false));
                    continue 'links;
                }
                if h.num_slots as usize != n || h.obs_len as usize != obs_len {
                    let e = format!(
                        "it sent {} slots × {} observations, expected {n} × {obs_len}",
                        h.num_slots, h.obs_len
                    );
                    lost.push((li, e, false));
                    continue 'links;
                }
                link.busy = false;
                if !link.ready {
                    link.ready = true;
                    continue;
                }
                let Some(w) = work.as_mut() else {
                    continue;
                };
                let generation = w.header.generation;
                let seat = link.seat;
                prof.record(Hop::SimToPolicy, h.sim_sent_ns, recv_ns, seat, generation);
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
                        lost.push((li, e, false));
                        continue 'links;
                    }
                }
                let continuing = reports[..n].iter().any(|r| {
                    r.kind == slot_kind::RESET
                        || (r.kind == slot_kind::STEP
                            && r.flags & (flags::TERMINATED | flags::TRUNCATED) == 0)
                });
                let mut cmds = link.act_header(act_len);
                cmds.obs_sent_ns = h.sim_sent_ns;
                cmds.policy_recv_ns = recv_ns;
                let ctx = StepCtx {
                    policy: &policy,
                    reward: &config.reward,
                    pool: &pool,
                    obs_len,
                    act_len,
                    levels,
                };
                if continuing || w.queued() {
                    let slots = &mut link.slots;
                    link.act_tx.send(n * act_len, |acts| {
                        ctx.step(slots, w, &reports, sample.payload(), acts, &mut cmds);
                        cmds.policy_done_ns = now_ns();
                        prof.record(
                            Hop::PolicyCompute,
                            recv_ns,
                            cmds.policy_done_ns,
                            seat,
                            generation,
                        );
                        cmds
                    })?;
                    link.step += 1;
                    link.busy = true;
                    link.sent_at = Instant::now();
                } else {
                    // Every slot finishes now and no job is left: record, stay idle.
                    let mut scratch = vec![0.0; n * act_len];
                    ctx.step(
                        &mut link.slots,
                        w,
                        &reports,
                        sample.payload(),
                        &mut scratch,
                        &mut cmds,
                    );
                    prof.record(Hop::PolicyCompute, recv_ns, now_ns(), seat, generation);
                }
            }
        }

        // Liveness, at most every tick: dead processes, silent or hung simulators.
        if last_check.elapsed() >= LIVENESS_TICK || !lost.is_empty() {
            last_check = Instant::now();
            let dead = node.reap_dead()?;
            for (li, link) in links.iter().enumerate() {
                let id = format!("{:016x}", link.nonce);
                if dead.iter().any(|d| d.ends_with(&id)) {
                    lost.push((li, "its process died".into(), false));
                } else if link.ready && !link.obs_rx.connected() {
                    lost.push((li, "it left the run".into(), false));
                } else if link.busy && link.sent_at.elapsed() > graph.sim_timeout {
                    let e = format!(
                        "no answer within {:.1} s (processes.sim.timeout)",
                        graph.sim_timeout.as_secs_f64()
                    );
                    lost.push((li, e, true));
                }
            }
            lost.sort_by_key(|l| std::cmp::Reverse(l.0));
            lost.dedup_by_key(|l| l.0);
            for (li, reason, kill) in lost.drain(..) {
                drop_link(&mut links, li, &mut work, &reason, kill);
            }
            if links.iter().any(|l| l.ready) || work.is_none() {
                last_served = Instant::now();
            } else if let Some(w) = sim_wait.filter(|&w| last_served.elapsed() > w) {
                return Err(RoleError::NoSimulator(format!(
                    "no simulator has served run {run_id} for {:.0} s (processes.external.wait): {} launched, {} seats for simulators started by hand",
                    w.as_secs_f64(),
                    graph.simulators,
                    graph.external_seats
                )));
            }
            if work.is_none() {
                hello(&work)?;
            }
        }

        // A finished batch goes back to the trainer, in job order.
        if work.as_ref().is_some_and(|w| w.done == w.results.len()) {
            let w = work.take().expect("checked");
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

        let mut listeners = vec![params_rx.listener(), join_rx.listener()];
        listeners.extend(links.iter().map(|l| l.obs_rx.listener()));
        woken = match waiter.wait_which(&listeners, LIVENESS_TICK)? {
            0 => u128::MAX, // the tick: look at everything
            w => w,
        };
    }
}

struct StepCtx<'a> {
    policy: &'a Policy,
    reward: &'a RewardConfig,
    pool: &'a rayon::ThreadPool,
    obs_len: usize,
    act_len: usize,
    levels: usize,
}

impl StepCtx<'_> {
    /// Advances every slot of one simulator (in parallel over the pool), then
    /// records finished episodes and hands out the next jobs (in slot order,
    /// so the schedule does not depend on thread timing).
    fn step(
        &self,
        slots: &mut [SlotRun],
        w: &mut Work,
        reports: &[SlotReport],
        obs: &[f32],
        acts: &mut [f32],
        cmds: &mut ActHeader,
    ) {
        let wr = &*w;
        let nexts: Vec<Next> = self.pool.install(|| {
            slots
                .par_iter_mut()
                .zip(acts.par_chunks_mut(self.act_len))
                .enumerate()
                .map(|(k, (slot, a))| {
                    let params = slot.job.map_or([&[][..]; MAX_LEVELS], |j| wr.params_of(j));
                    slot.advance(
                        self.policy,
                        self.reward,
                        &reports[k],
                        &obs[k * self.obs_len..(k + 1) * self.obs_len],
                        a,
                        &params[..self.levels],
                    )
                })
                .collect()
        });
        for (k, (slot, next)) in slots.iter_mut().zip(nexts).enumerate() {
            cmds.slots[k] = match next {
                Next::Step => SlotCommand {
                    kind: slot_kind::STEP,
                    reserved: 0,
                    seed: 0,
                    tag: slot.tag,
                },
                Next::Finished(r) => {
                    if let Some(j) = slot.job.take() {
                        w.results[j] = Some(r);
                        w.done += 1;
                    }
                    w.assign(slot)
                }
                Next::Idle => w.assign(slot),
            };
        }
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
}

/// How long the trainer waits for the policy to acknowledge a batch before it sends it again.
pub const ACK_TIMEOUT: Duration = Duration::from_secs(1);

impl IpcRunner {
    /// Joins the run and waits for the policy process to appear; the latency
    /// counters go to `profile_dir` every `checkpoint_every` generations and at the end.
    pub fn connect(
        node: RunNode,
        sizes: Vec<usize>,
        profile_dir: Option<PathBuf>,
        checkpoint_every: u64,
    ) -> Result<Self, IpcError> {
        if sizes.len() > MAX_LEVELS {
            return Err(IpcError::Protocol(format!(
                "{} levels; the protocol carries at most {MAX_LEVELS}",
                sizes.len()
            )));
        }
        let returns_rx = node.receiver::<EpisodeReturn, ReturnsHeader>(channel_returns())?;
        let total: usize = sizes.iter().sum();
        let params_tx = node.sender::<f32, ParamsHeader>(channel_params(), total * 8)?;
        params_tx.wait_connected(&node, STARTUP_TIMEOUT)?;
        Ok(IpcRunner {
            node,
            params_tx,
            returns_rx,
            waiter: Waiter::new()?,
            sizes,
            prof: Profiler::new("trainer", 0, profile_dir),
            checkpoint_every: checkpoint_every.max(1),
            session: random_id(),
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

    fn send_batch(&self, batch: &EpisodeBatch, h: &mut ParamsHeader) -> Result<(), IpcError> {
        let set_len = h.set_len();
        self.params_tx
            .send(batch.param_sets.len() * set_len, |out| {
                let mut at = 0;
                for level in batch.param_sets.iter().flatten() {
                    out[at..at + level.len()].copy_from_slice(level);
                    at += level.len();
                }
                h.sent_ns = now_ns();
                *h
            })
    }

    fn run_batch(&mut self, batch: &EpisodeBatch) -> Result<Vec<EpisodeResult>, IpcError> {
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
        if phase == Phase::Train && batch.generation.is_multiple_of(self.checkpoint_every) {
            self.prof.write();
        }
        for set in batch.param_sets {
            let lens: Vec<usize> = set.iter().map(|p| p.len()).collect();
            if lens != self.sizes {
                return Err(IpcError::Protocol(format!(
                    "parameter set of sizes {lens:?}, expected {:?}",
                    self.sizes
                )));
            }
        }
        self.send_batch(batch, &mut h)?;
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
                        self.send_batch(batch, &mut h)?;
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
                let eps = h.episodes_per_set as usize;
                return sample
                    .payload()
                    .iter()
                    .enumerate()
                    .map(|(j, r)| {
                        if r.tag.set as usize != j / eps || r.tag.episode as usize != j % eps {
                            return Err(IpcError::Protocol(format!(
                                "returns: job {j} holds set {} episode {}",
                                r.tag.set, r.tag.episode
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
                self.send_batch(batch, &mut h)?;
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
                    if t.elapsed() > STARTUP_TIMEOUT {
                        return Err(IpcError::PeerGone(format!(
                            "no policy process for {:.0} s",
                            STARTUP_TIMEOUT.as_secs_f64()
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
        self.run_batch(batch).map_err(|e| match e {
            IpcError::Stopped => TrainError::Interrupted,
            e => TrainError::Runner(e.to_string()),
        })
    }
    fn finish(&mut self) {
        if let Err(e) = self.shutdown() {
            eprintln!("fgrl trainer: could not tell the other processes to stop: {e}");
        }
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
    let mut exp = match start {
        TrainerStart::New { config, dir } => {
            ProcessGraph::from_config(&config)?;
            Experiment::create(*config, &dir)?
        }
        TrainerStart::Resume { dir, generations } => {
            let exp = Experiment::resume(&dir, generations)?;
            ProcessGraph::from_config(exp.config())?;
            exp
        }
    };
    let node = RunNode::open(run_id, "trainer")?;
    let runner = match IpcRunner::connect(
        node,
        exp.policy().param_counts(),
        Some(exp.run_dir().join(crate::profile::DIR)),
        exp.config().run.checkpoint_every,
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
    let target = exp.config().run.generations;
    let never = AtomicBool::new(false);
    let result = exp.run(&never, |r| observe(r, target));
    if let Some(mut r) = exp.take_runner() {
        r.finish();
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
