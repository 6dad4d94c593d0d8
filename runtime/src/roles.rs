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
use std::time::Duration;

use rayon::prelude::*;

use fgrl_policy::{LevelReturns, Policy, PolicyState, RewardConfig};
use fgrl_sim::{EpisodeStats, StepOutcome};

use crate::config::RunConfig;
use crate::ipc::graph::{GraphError, ProcessGraph};
use crate::ipc::protocol::{
    check_peer, control, flags, now_ns, slot_kind, ActHeader, EpisodeReturn, EpisodeTag, ObsHeader,
    ParamsHeader, Phase, ReturnsHeader, SlotCommand, SlotReport, MAX_LEVELS,
};
use crate::ipc::{IpcError, Receiver, RunNode, Sender, Waiter, Wake, LIVENESS_TICK};
use crate::metrics::GenerationRecord;
use crate::profile::{Hop, Profiler};
use crate::rollout::{EnvPrototype, EpisodeResult, SetupError};
use crate::train::{build_parts, BatchPhase, EpisodeBatch, EpisodeRunner, Experiment, TrainError};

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
}

impl RoleError {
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
/// Observation channel of simulator `i`.
pub fn channel_obs(i: usize) -> String {
    format!("sim{i}/obs")
}
/// Action channel of simulator `i`.
pub fn channel_act(i: usize) -> String {
    format!("sim{i}/act")
}

fn protocol(e: String) -> IpcError {
    IpcError::Protocol(e)
}

// ---------------------------------------------------------------- simulator

/// Runs simulator `index` of the run until the policy says the run is over;
/// its latency counters go to `profile_dir` (see [`crate::profile`]) at
/// checkpoints and when it stops.
pub fn run_sim(
    run_id: &str,
    config: &RunConfig,
    index: usize,
    profile_dir: Option<PathBuf>,
) -> Result<(), RoleError> {
    let mut prof = Profiler::new("sim", index, profile_dir);
    let r = sim_loop(run_id, config, index, &mut prof);
    prof.write();
    r
}

fn sim_loop(
    run_id: &str,
    config: &RunConfig,
    index: usize,
    prof: &mut Profiler,
) -> Result<(), RoleError> {
    let every = config.run.checkpoint_every.max(1);
    let mut last_gen = 0u64;
    let graph = ProcessGraph::from_config(config)?;
    if index >= graph.simulators {
        return Err(RoleError::Invalid(format!(
            "--index {index}: processes.sim.count is {}",
            graph.simulators
        )));
    }
    let proto = EnvPrototype::new(&config.env)?;
    let mut envs: Vec<_> = (0..graph.slots).map(|_| proto.instantiate()).collect();
    let (obs_len, act_len) = (proto.spec().obs_len(), proto.spec().action_len());
    let node = RunNode::open(run_id, &format!("sim{index}"))?;
    let mut act_rx = node.receiver::<f32, ActHeader>(&channel_act(index))?;
    let obs_tx = node.sender::<f32, ObsHeader>(&channel_obs(index), graph.slots * obs_len)?;
    let waiter = Waiter::new()?;
    loop {
        while let Some(sample) = act_rx.try_receive()? {
            let recv_ns = now_ns();
            let h = *sample.user_header();
            check_peer(act_rx.channel(), h.version, h.fingerprint).map_err(protocol)?;
            if h.control == control::SHUTDOWN {
                return Ok(());
            }
            let generation = h.slots[..graph.slots.min(h.num_slots as usize)]
                .iter()
                .filter(|c| c.kind != slot_kind::IDLE)
                .map(|c| c.tag.generation)
                .max()
                .unwrap_or(last_gen);
            if generation != last_gen {
                last_gen = generation;
                if generation.is_multiple_of(every) {
                    prof.write();
                }
            }
            prof.record(Hop::PolicyToSim, h.policy_done_ns, recv_ns, 0, generation);
            prof.record(Hop::RoundTrip, h.obs_sent_ns, recv_ns, 0, generation);
            if h.num_slots as usize != graph.slots || h.action_len as usize != act_len {
                return Err(protocol(format!(
                    "{}: {} slots × {} actions, this simulator has {} × {act_len}",
                    act_rx.channel(),
                    h.num_slots,
                    h.action_len,
                    graph.slots
                ))
                .into());
            }
            let actions = sample.payload();
            obs_tx.send(graph.slots * obs_len, |obs| {
                let mut out = ObsHeader {
                    sim_id: index as u32,
                    step: h.step,
                    num_slots: graph.slots as u32,
                    obs_len: obs_len as u32,
                    ..ObsHeader::default()
                };
                for (k, env) in envs.iter_mut().enumerate() {
                    let cmd = h.slots[k];
                    let o = &mut obs[k * obs_len..(k + 1) * obs_len];
                    let mut rep = SlotReport {
                        kind: cmd.kind,
                        tag: cmd.tag,
                        ..SlotReport::default()
                    };
                    match cmd.kind {
                        slot_kind::RESET => env.reset(cmd.seed, o),
                        slot_kind::STEP => {
                            let so = env.step(&actions[k * act_len..(k + 1) * act_len], o);
                            rep.reward = so.reward;
                            rep.flags = outcome_flags(so);
                            if so.done() {
                                let (f, s, n) = stats_wire(env.episode_stats());
                                rep.flags |= f;
                                rep.success = s;
                                rep.nmi = n;
                            }
                        }
                        _ => rep.kind = slot_kind::IDLE,
                    }
                    out.slots[k] = rep;
                }
                out.sim_sent_ns = now_ns();
                prof.record(Hop::SimStep, recv_ns, out.sim_sent_ns, 0, generation);
                out
            })?;
        }
        match waiter.wait(&[act_rx.listener()], LIVENESS_TICK)? {
            Wake::Event => {}
            Wake::Tick => act_rx.check_alive()?,
        }
    }
}

fn outcome_flags(o: StepOutcome) -> u32 {
    (if o.terminated { flags::TERMINATED } else { 0 })
        | (if o.truncated { flags::TRUNCATED } else { 0 })
}

fn stats_wire(s: EpisodeStats) -> (u32, f32, f32) {
    let mut f = 0;
    if s.success.is_some() {
        f |= flags::HAS_SUCCESS;
    }
    if s.nmi.is_some() {
        f |= flags::HAS_NMI;
    }
    (f, s.success.unwrap_or(f32::NAN), s.nmi.unwrap_or(f32::NAN))
}

fn stats_from_wire(f: u32, success: f32, nmi: f32) -> EpisodeStats {
    EpisodeStats {
        success: (f & flags::HAS_SUCCESS != 0).then_some(success),
        nmi: (f & flags::HAS_NMI != 0).then_some(nmi),
    }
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

    /// Hands the next job to `slot`: its reset command.
    fn assign(&mut self, slot: &mut SlotRun) -> SlotCommand {
        if self.next_job >= self.results.len() {
            slot.job = None;
            return SlotCommand::default();
        }
        let j = self.next_job;
        self.next_job += 1;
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

    fn queued(&self) -> bool {
        self.next_job < self.results.len()
    }
}

struct SimLink {
    index: usize,
    obs_rx: Receiver<f32, ObsHeader>,
    act_tx: Sender<f32, ActHeader>,
    slots: Vec<SlotRun>,
    busy: bool,
    step: u64,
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
    let (obs_len, act_len) = (proto.spec().obs_len(), proto.spec().action_len());
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(graph.policy_threads)
        .build()
        .map_err(|e| RoleError::Invalid(format!("processes.policy.threads: {e}")))?;

    let node = RunNode::open(run_id, "policy")?;
    let mut params_rx = node.receiver::<f32, ParamsHeader>(channel_params())?;
    let returns_tx = node.sender::<EpisodeReturn, ReturnsHeader>(channel_returns(), 1024)?;
    let mut sims = Vec::with_capacity(graph.simulators);
    for i in 0..graph.simulators {
        sims.push(SimLink {
            index: i,
            obs_rx: node.receiver::<f32, ObsHeader>(&channel_obs(i))?,
            act_tx: node.sender::<f32, ActHeader>(&channel_act(i), graph.slots * act_len)?,
            slots: (0..graph.slots).map(|_| SlotRun::new(&policy)).collect(),
            busy: false,
            step: 0,
        });
    }
    for s in &sims {
        s.act_tx.wait_connected(&node, STARTUP_TIMEOUT)?;
    }
    let waiter = Waiter::new()?;
    let mut work: Option<Work> = None;
    let act_header = |sim: &SimLink| ActHeader {
        sim_id: sim.index as u32,
        step: sim.step + 1,
        num_slots: graph.slots as u32,
        action_len: act_len as u32,
        ..ActHeader::default()
    };
    loop {
        // Parameter batches from the trainer.
        while let Some(sample) = params_rx.try_receive()? {
            let recv_ns = now_ns();
            let h = *sample.user_header();
            check_peer(params_rx.channel(), h.version, h.fingerprint).map_err(protocol)?;
            prof.record(Hop::ParamsToPolicy, h.sent_ns, recv_ns, 0, h.generation);
            if h.phase == Phase::Train as u32 && h.generation.is_multiple_of(every) {
                prof.write();
            }
            match Phase::from_wire(h.phase) {
                Some(Phase::Shutdown) => {
                    for s in &sims {
                        s.act_tx.send(0, |_| ActHeader {
                            control: control::SHUTDOWN,
                            ..act_header(s)
                        })?;
                    }
                    return Ok(());
                }
                None => return Err(protocol(format!("params: unknown phase {}", h.phase)).into()),
                _ => {}
            }
            if work.is_some() {
                return Err(
                    protocol("params: a new batch before the last one finished".into()).into(),
                );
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
            work = Some(Work {
                header: h,
                params: sample.payload().to_vec(),
                next_job: 0,
                results: vec![None; h.num_jobs()],
                done: 0,
            });
        }

        // Jobs to simulators whose slots are all free, spread evenly over
        // them (a batch smaller than the slots, e.g. an evaluation, still
        // runs on every simulator; the schedule never changes the results).
        if let Some(w) = work.as_mut() {
            let free = sims.iter().filter(|s| !s.busy).count().max(1);
            let quota = (w.results.len() - w.next_job).div_ceil(free);
            for sim in sims.iter_mut().filter(|s| !s.busy) {
                if !w.queued() {
                    break;
                }
                let mut h = act_header(sim);
                for (k, slot) in sim.slots.iter_mut().enumerate() {
                    h.slots[k] = if k < quota {
                        w.assign(slot)
                    } else {
                        slot.job = None;
                        SlotCommand::default()
                    };
                }
                h.policy_done_ns = now_ns();
                sim.act_tx.send(graph.slots * act_len, |_| h)?;
                sim.step += 1;
                sim.busy = true;
            }
        }

        // Observation batches: compute one simulator's actions while the others step.
        for sim in sims.iter_mut() {
            while let Some(sample) = sim.obs_rx.try_receive()? {
                let recv_ns = now_ns();
                let h = *sample.user_header();
                check_peer(sim.obs_rx.channel(), h.version, h.fingerprint).map_err(protocol)?;
                if h.num_slots as usize != graph.slots || h.obs_len as usize != obs_len {
                    return Err(protocol(format!(
                        "{}: {} slots × {} observations, expected {} × {obs_len}",
                        sim.obs_rx.channel(),
                        h.num_slots,
                        h.obs_len,
                        graph.slots
                    ))
                    .into());
                }
                sim.busy = false;
                let Some(w) = work.as_mut() else {
                    continue;
                };
                let generation = w.header.generation;
                let link = sim.index as u32;
                prof.record(Hop::SimToPolicy, h.sim_sent_ns, recv_ns, link, generation);
                for (k, slot) in sim.slots.iter().enumerate() {
                    let rep = &h.slots[k];
                    if rep.kind != slot_kind::IDLE && (slot.job.is_none() || rep.tag != slot.tag) {
                        return Err(protocol(format!(
                            "{}: slot {k} reports {:?}, expected {:?}",
                            sim.obs_rx.channel(),
                            rep.tag,
                            slot.tag
                        ))
                        .into());
                    }
                }
                let continuing = h.slots[..graph.slots].iter().any(|r| {
                    r.kind == slot_kind::RESET
                        || (r.kind == slot_kind::STEP
                            && r.flags & (flags::TERMINATED | flags::TRUNCATED) == 0)
                });
                let mut cmds = act_header(sim);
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
                    let slots = &mut sim.slots;
                    sim.act_tx.send(graph.slots * act_len, |acts| {
                        ctx.step(slots, w, &h.slots, sample.payload(), acts, &mut cmds);
                        cmds.policy_done_ns = now_ns();
                        prof.record(
                            Hop::PolicyCompute,
                            recv_ns,
                            cmds.policy_done_ns,
                            link,
                            generation,
                        );
                        cmds
                    })?;
                    sim.step += 1;
                    sim.busy = true;
                } else {
                    // Every slot finishes now and no job is left: record, stay idle.
                    let mut scratch = vec![0.0; graph.slots * act_len];
                    ctx.step(
                        &mut sim.slots,
                        w,
                        &h.slots,
                        sample.payload(),
                        &mut scratch,
                        &mut cmds,
                    );
                    prof.record(Hop::PolicyCompute, recv_ns, now_ns(), link, generation);
                }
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
                    ..ReturnsHeader::default()
                }
            })?;
            continue; // a sample may be waiting already
        }

        let mut listeners = vec![params_rx.listener()];
        listeners.extend(sims.iter().map(|s| s.obs_rx.listener()));
        if waiter.wait(&listeners, LIVENESS_TICK)? == Wake::Tick {
            params_rx.check_alive()?;
            for s in sims.iter_mut() {
                s.obs_rx.check_alive()?;
            }
        }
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
pub struct IpcRunner {
    node: RunNode,
    params_tx: Sender<f32, ParamsHeader>,
    returns_rx: Receiver<EpisodeReturn, ReturnsHeader>,
    waiter: Waiter,
    sizes: Vec<usize>,
    prof: Profiler,
    checkpoint_every: u64,
}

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
        })
    }

    fn header(&self, phase: Phase) -> ParamsHeader {
        let mut h = ParamsHeader {
            phase: phase as u32,
            num_levels: self.sizes.len() as u32,
            ..ParamsHeader::default()
        };
        for (d, &s) in h.level_sizes.iter_mut().zip(&self.sizes) {
            *d = s as u32;
        }
        h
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
        let set_len = h.set_len();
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
        self.params_tx
            .send(batch.param_sets.len() * set_len, |out| {
                let mut at = 0;
                for level in batch.param_sets.iter().flatten() {
                    out[at..at + level.len()].copy_from_slice(level);
                    at += level.len();
                }
                h.sent_ns = now_ns();
                h
            })?;
        loop {
            if let Some(sample) = self.returns_rx.try_receive()? {
                let recv_ns = now_ns();
                let rh = *sample.user_header();
                let g = h.generation;
                self.prof
                    .record(Hop::ReturnsToTrainer, rh.sent_ns, recv_ns, 0, g);
                self.prof.record(Hop::Batch, h.sent_ns, recv_ns, 0, g);
                check_peer(self.returns_rx.channel(), rh.version, rh.fingerprint)
                    .map_err(IpcError::Protocol)?;
                if rh.generation != h.generation
                    || rh.phase != h.phase
                    || rh.num_episodes as usize != h.num_jobs()
                    || sample.payload().len() != h.num_jobs()
                {
                    return Err(IpcError::Protocol(format!(
                        "returns of generation {} phase {} with {} episodes; expected generation {} phase {} with {}",
                        rh.generation, rh.phase, rh.num_episodes, h.generation, h.phase, h.num_jobs()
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
            if self
                .waiter
                .wait(&[self.returns_rx.listener()], LIVENESS_TICK)?
                == Wake::Tick
            {
                self.returns_rx.check_alive()?;
                if !self.params_tx.connected() {
                    return Err(IpcError::PeerGone("the policy process stopped".into()));
                }
            }
        }
    }

    /// Tells the policy (and through it every simulator) that the run is over.
    pub fn shutdown(&self) -> Result<(), IpcError> {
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
