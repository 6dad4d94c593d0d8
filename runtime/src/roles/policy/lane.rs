//! A policy lane: serves the links of its seats, computing each simulator's
//! actions on its own thread (pinned to its CPU with `processes.policy.pin`);
//! a driver of the [`Scheduler`](super::scheduler::Scheduler) for
//! observation batches.

use std::sync::atomic::{AtomicBool, Ordering};

use fgrl_ipc::profiler::Hop;
use fgrl_ipc::protocol::{
    check_peer, control, first_non_finite, flags, now_ns, slot_kind, ActHeader, EpisodeReturn,
    EpisodeTag, ObsHeader, SlotReport, MAX_LEVELS,
};
use fgrl_ipc::LIVENESS_TICK;
use fgrl_ipc::{self as ipc, channels, IpcError, Ports, Receiver, RunNode, Sender, Waiter};
use fgrl_policy::{Policy, RewardConfig};

use super::scheduler::{
    act_header, kept_of, params_in, Arrival, KeptWork, KeptWorks, LaneSlots, LinkInfo, SlotNext,
};
use super::PolicyCtx;
use crate::roles::{lane_cpu, pin_to_cpu, RoleError};
use crate::rollout::{EpisodeCursor, Next};

/// What a slot's episode makes of its report: the cursor's sequence driven
/// by the simulator's reset and step reports.
#[allow(clippy::too_many_arguments)]
fn advance(
    cursor: &mut EpisodeCursor,
    policy: &Policy,
    reward: &RewardConfig,
    rep: &SlotReport,
    tag: EpisodeTag,
    obs: &[f32],
    act: &mut [f32],
    params: &[&[f32]],
) -> SlotNext {
    match rep.kind {
        slot_kind::RESET => {
            cursor.begin(policy);
            cursor.act(policy, params, obs, act);
            SlotNext::Step
        }
        slot_kind::STEP => {
            let terminated = rep.flags & flags::TERMINATED != 0;
            let truncated = rep.flags & flags::TRUNCATED != 0;
            match cursor.record(
                policy, reward, params, obs, rep.reward, terminated, truncated,
            ) {
                Next::Done => {
                    let ret = cursor.returns();
                    let mut r = EpisodeReturn {
                        tag,
                        steps: ret.steps,
                        flags: rep.flags & (flags::HAS_SUCCESS | flags::HAS_NMI),
                        success: rep.success,
                        nmi: rep.nmi,
                        ..EpisodeReturn::default()
                    };
                    r.returns[..ret.returns.len()].copy_from_slice(&ret.returns);
                    SlotNext::Finished(r)
                }
                Next::Act => {
                    cursor.act(policy, params, obs, act);
                    SlotNext::Step
                }
            }
        }
        _ => SlotNext::Idle,
    }
}

/// A link's episodes and the buffers of its batches (reused: nothing is
/// allocated per batch); what a lane computes, apart from its ports.
pub(super) struct LinkBatch {
    runs: Vec<EpisodeCursor>,
    jobs: LaneSlots,
    /// The actions of a batch, one row per slot.
    acts: Vec<f32>,
    /// What each slot's episode did in a batch.
    nexts: Vec<SlotNext>,
}

impl LinkBatch {
    /// `n` idle slots of batch epoch `epoch`.
    pub(super) fn new(policy: &Policy, n: usize, act_len: usize, epoch: u64) -> Self {
        LinkBatch {
            runs: (0..n).map(|_| EpisodeCursor::new(policy)).collect(),
            jobs: LaneSlots::new(n, epoch),
            acts: vec![0.0; n * act_len],
            nexts: vec![SlotNext::Idle; n],
        }
    }

    /// One observation batch: every slot's episode advanced on its report
    /// and observations (row `k` of `obs`, `obs_len` values), with the
    /// parameters of its job's batch (in `kept`), its actions into `acts`
    /// and what it did into `nexts`.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn compute(
        &mut self,
        policy: &Policy,
        reward: &RewardConfig,
        levels: usize,
        reports: &[SlotReport],
        obs: &[f32],
        obs_len: usize,
        kept: &[KeptWork],
    ) {
        let act_len = self.acts.len() / self.runs.len().max(1);
        self.acts.fill(0.0);
        for (k, ((run, a), next)) in self
            .runs
            .iter_mut()
            .zip(self.acts.chunks_mut(act_len))
            .zip(self.nexts.iter_mut())
            .enumerate()
        {
            let slot = self.jobs.slots[k];
            let p = slot
                .job
                .and_then(|j| kept_of(kept, j).map(|w| params_in(&w.header, &w.params, j.index)))
                .unwrap_or([&[][..]; MAX_LEVELS]);
            *next = advance(
                run,
                policy,
                reward,
                &reports[k],
                slot.tag,
                obs_of(obs, k, obs_len),
                a,
                &p[..levels],
            );
        }
    }
}

/// The lane's side of a link: its ports and its batches.
struct LaneLink {
    nonce: u64,
    seat: u32,
    obs_rx: Receiver<f32, ObsHeader>,
    act_tx: Sender<f32, ActHeader>,
    batch: LinkBatch,
    step: u64,
    /// Its all-idle first batch arrived.
    ready: bool,
    /// The batches of its jobs: its observation batches are computed
    /// without the lock ([`Scheduler::batch_done`](super::scheduler::Scheduler::batch_done)
    /// checks they are still in hand).
    work: KeptWorks,
    /// Commands handed out under the lock, sent once it is released.
    pending: Option<ActHeader>,
}

impl LaneLink {
    fn open(
        node: &RunNode,
        info: LinkInfo,
        policy: &Policy,
        act_len: usize,
        epoch: u64,
    ) -> Result<Self, IpcError> {
        let n = info.num_slots;
        Ok(LaneLink {
            nonce: info.nonce,
            seat: info.seat,
            obs_rx: node.receiver::<f32, ObsHeader>(&channels::session(
                info.seat,
                info.session,
                "obs",
            ))?,
            act_tx: node.sender::<f32, ActHeader>(
                &channels::session(info.seat, info.session, "act"),
                n * act_len,
            )?,
            batch: LinkBatch::new(policy, n, act_len, epoch),
            step: 0,
            ready: false,
            work: KeptWorks::with_capacity(2),
            pending: None,
        })
    }
}

/// What serving a link's batches asks of the lane.
#[derive(Clone, Copy, Default)]
struct Served {
    /// A batch is complete or the link is broken: wake the control thread.
    wake_control: bool,
    /// The link went idle or away: look at the scheduler again.
    resync: bool,
}

/// Continuous actions as the protocol promises them: finite and in
/// [-1, 1]. They come from a tanh, so this changes nothing unless a value
/// went wrong; a NaN becomes 0.
pub(crate) fn bound_actions(actions: &mut [f32]) {
    for a in actions {
        *a = if a.is_nan() { 0.0 } else { a.clamp(-1.0, 1.0) };
    }
}

/// Row `k` of an observation batch.
fn obs_of(obs: &[f32], k: usize, obs_len: usize) -> &[f32] {
    &obs[k * obs_len..(k + 1) * obs_len]
}

/// A lane: serves the links of its seats, computing each simulator's
/// actions on this thread (pinned to its CPU with `processes.policy.pin`).
pub(super) fn lane_loop(
    ctx: &PolicyCtx<'_>,
    lane: usize,
    stop: &AtomicBool,
) -> Result<(), RoleError> {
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
            ..Ports::ONE_TO_ONE
        },
    )?;
    let waiter = Waiter::new()?;
    let mut links: Vec<LaneLink> = Vec::new();
    let mut woken: u128 = u128::MAX;
    // The scheduler is looked at (under the lock) when the control thread
    // woke the lane, at each liveness tick, and when a link of this lane
    // went idle or away; a batch in steady state takes only its own lock.
    let mut resync = true;
    loop {
        if ipc::woken(woken, 0) {
            while wake_rx.try_receive()?.is_some() {}
            resync = true;
        }
        if resync || stop.load(Ordering::SeqCst) {
            if !sync_links(ctx, &node, lane, stop, &mut links, &mut woken)? {
                return Ok(());
            }
            resync = false;
            for l in &mut links {
                if let Some(mut h) = l.pending.take() {
                    l.step += 1;
                    h.step = l.step;
                    h.policy_done_ns = now_ns();
                    l.act_tx.send(l.batch.runs.len() * ctx.act_len, |_| h)?;
                }
            }
        }
        // Observation batches of this lane's simulators.
        let mut wake_control = false;
        for (li, link) in links.iter_mut().enumerate() {
            if ipc::woken(woken, li + 1) {
                let served = serve_link(ctx, lane, link)?;
                wake_control |= served.wake_control;
                resync |= served.resync;
            }
        }
        if wake_control {
            control_tx.send(0, |_| 0)?;
        }
        let listeners =
            std::iter::once(wake_rx.listener()).chain(links.iter().map(|l| l.obs_rx.listener()));
        woken = match waiter.wait_which(listeners, LIVENESS_TICK)? {
            0 => u128::MAX,
            w => w,
        };
    }
}

/// Under the lock: the run's stop or shutdown (false: the lane ends), the
/// batch epoch, dropped links, new links (their ports opened), jobs for idle
/// links (their commands `pending`, sent after the lock is released).
fn sync_links(
    ctx: &PolicyCtx<'_>,
    node: &RunNode,
    lane: usize,
    stop: &AtomicBool,
    links: &mut Vec<LaneLink>,
    woken: &mut u128,
) -> Result<bool, RoleError> {
    let mut sh = ctx.lock();
    let sched = &mut sh.sched;
    if !sched.is_shutdown() && stop.load(Ordering::SeqCst) {
        return Ok(false);
    }
    if sched.is_shutdown() {
        for l in links.iter() {
            l.act_tx.send(0, |_| ActHeader {
                control: control::SHUTDOWN,
                ..act_header(l.seat, l.step + 1, l.batch.runs.len(), ctx.act_len)
            })?;
        }
        return Ok(false);
    }
    for l in links.iter_mut() {
        l.batch.jobs.follow(sched.epoch());
    }
    let before = links.len();
    links.retain(|l| sched.has_link(l.nonce));
    if links.len() != before {
        // The woken bits were for the old list: look at every link.
        *woken = u128::MAX;
    }
    for i in 0..sched.num_links() {
        let info = sched.link_info(i);
        if info.lane != lane || links.iter().any(|l| l.nonce == info.nonce) {
            continue;
        }
        let opened = LaneLink::open(node, info, ctx.policy, ctx.act_len, sched.epoch());
        let result = match opened {
            Ok(l) => {
                links.push(l);
                Ok(())
            }
            Err(e) => Err(e.to_string()),
        };
        sched.link_opened(info.nonce, result, ctx.now());
        ctx.opened.notify_all();
    }
    sched.commands_for_idle(lane, ctx.act_len, ctx.now(), |nonce, h, jobs| {
        let Some(l) = links.iter_mut().find(|l| l.nonce == nonce) else {
            return;
        };
        for ((slot, &cmd), &job) in l.batch.jobs.slots.iter_mut().zip(&h.slots).zip(jobs) {
            slot.set(cmd, job);
        }
        l.pending = Some(h);
    });
    for l in links.iter_mut().filter(|l| l.pending.is_some()) {
        sched.keep_works(&l.batch.jobs.slots, &mut l.work);
    }
    Ok(true)
}

/// Handles the observation batches waiting on `link`: computes the actions,
/// records finished episodes, sends the next commands.
fn serve_link(ctx: &PolicyCtx<'_>, lane: usize, link: &mut LaneLink) -> Result<Served, RoleError> {
    let (obs_len, act_len) = (ctx.obs_len, ctx.act_len);
    let nonce = link.nonce;
    const BROKEN: Served = Served {
        wake_control: true,
        resync: true,
    };
    let lost = |reason: String| {
        ctx.lock().sched.link_lost(nonce, reason);
        Ok(BROKEN)
    };
    if link.ready && !link.obs_rx.connected() {
        return lost("it left the run".into());
    }
    let mut served = Served::default();
    while let Some(sample) = link.obs_rx.try_receive()? {
        let recv_ns = now_ns();
        let h = *sample.user_header();
        let n = link.batch.runs.len();
        if let Err(e) = check_peer(link.obs_rx.channel(), h.version, h.fingerprint) {
            return lost(e);
        }
        if h.num_slots as usize != n || h.obs_len as usize != obs_len {
            return lost(format!(
                "it sent {} slots × {} observations, expected {n} × {obs_len}",
                h.num_slots, h.obs_len
            ));
        }
        // The batches: those kept with the link's jobs, else (its first
        // batch, or none kept) asked for under the lock.
        if !link.ready || link.work.is_empty() {
            let mut sh = ctx.lock();
            link.batch.jobs.follow(sh.sched.epoch());
            match sh.sched.obs_arrived(nonce) {
                Arrival::Gone => {
                    served.resync = true;
                    return Ok(served);
                }
                Arrival::Ready => {
                    link.ready = true;
                    continue;
                }
                Arrival::NoWork => continue,
                Arrival::Work => sh.sched.keep_works(&link.batch.jobs.slots, &mut link.work),
            }
        }
        let generation = link.work.first().map_or(0, |w| w.header.generation);
        let seat = link.seat;
        ctx.record_lane(
            lane,
            Hop::SimToPolicy,
            h.sim_sent_ns,
            recv_ns,
            seat,
            generation,
        );
        let mut reports = h.slots;
        if let Err(e) = link.batch.jobs.screen(&mut reports[..n]) {
            return lost(e);
        }
        // Non-finite values are a protocol error of this simulator, never
        // data: the session is dropped, its episodes run again.
        if let Some(bad) = first_non_finite(&reports[..n], sample.payload(), obs_len, ctx.obs_dim) {
            let job = link.batch.jobs.slots[bad.slot].job;
            ctx.lock()
                .sched
                .link_non_finite(nonce, bad.to_string(), job);
            return Ok(BROKEN);
        }
        let mut cmds = ActHeader {
            obs_sent_ns: h.sim_sent_ns,
            policy_recv_ns: recv_ns,
            ..act_header(seat, link.step + 1, n, act_len)
        };
        let busy = link
            .batch
            .jobs
            .slots
            .iter()
            .filter(|s| s.job.is_some())
            .count();
        link.batch.compute(
            ctx.policy,
            &ctx.config.reward,
            ctx.levels,
            &reports[..n],
            sample.payload(),
            obs_len,
            &link.work,
        );
        // Record finished episodes, hand out the next jobs (in slot order),
        // keep the batches they belong to.
        let b = &mut link.batch;
        let done = {
            let mut sh = ctx.lock();
            let done = sh.sched.batch_done(
                nonce,
                b.jobs.epoch,
                &b.nexts,
                &mut b.jobs.slots,
                &mut cmds.slots[..n],
                ctx.now(),
            );
            sh.sched.keep_works(&b.jobs.slots, &mut link.work);
            done
        };
        let done_ns = now_ns();
        ctx.record_compute(lane, recv_ns, done_ns, seat, generation, busy, n);
        if done.continuing {
            link.step += 1;
            cmds.policy_done_ns = done_ns;
            if ctx.continuous {
                bound_actions(&mut link.batch.acts);
            }
            let acts = &link.batch.acts;
            link.act_tx.send(n * act_len, |out| {
                out.copy_from_slice(acts);
                cmds
            })?;
        } else {
            served.resync = true;
        }
        served.wake_control |= done.done;
    }
    Ok(served)
}

#[cfg(test)]
mod tests {
    use std::alloc::{GlobalAlloc, Layout, System};
    use std::cell::Cell;
    use std::time::Duration;

    use fgrl_ipc::protocol::{SlotCommand, SlotReport};
    use fgrl_policy::{
        Aggregation, GoalActivation, Hierarchy, IntrinsicKind, ModelConfig, ModelKind, Policy,
        RewardConfig,
    };

    use super::super::scheduler::tests::{header, ready_link, rules, spec};
    use super::super::scheduler::{RunRules, Scheduler, SlotNext};
    use super::*;

    /// Counts the allocations of the threads that opted in (the other tests
    /// of this binary run beside this one).
    struct Counting;
    thread_local! {
        static COUNTING: Cell<bool> = const { Cell::new(false) };
        static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
    }
    // SAFETY: every call is forwarded to `System` unchanged; the counters are
    // const-initialised thread locals, which never allocate.
    unsafe impl GlobalAlloc for Counting {
        unsafe fn alloc(&self, l: Layout) -> *mut u8 {
            if COUNTING.with(Cell::get) {
                ALLOCATIONS.with(|a| a.set(a.get() + 1));
            }
            // SAFETY: `l` is the caller's layout, passed on as it is.
            unsafe { System.alloc(l) }
        }
        unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
            // SAFETY: `p` was allocated by `System` with layout `l`.
            unsafe { System.dealloc(p, l) }
        }
        unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
            if COUNTING.with(Cell::get) {
                ALLOCATIONS.with(|a| a.set(a.get() + 1));
            }
            // SAFETY: `p` was allocated by `System` with layout `l`.
            unsafe { System.realloc(p, l, new) }
        }
    }
    #[global_allocator]
    static GLOBAL: Counting = Counting;

    fn allocations_in(f: impl FnOnce()) -> usize {
        ALLOCATIONS.with(|a| a.set(0));
        COUNTING.with(|c| c.set(true));
        f();
        COUNTING.with(|c| c.set(false));
        ALLOCATIONS.with(Cell::get)
    }

    fn fgnn(spec: &fgrl_sim::EnvSpec) -> Policy {
        let config = ModelConfig {
            kind: ModelKind::Fgnn,
            hidden: 8,
            representation: 4,
            rounds: 2,
            child_aggregation: Aggregation::Mean,
            goal_aggregation: Aggregation::Sum,
            goal_activation: GoalActivation::Softmax,
            upper_goal_dim: None,
            worker_goal_columns: None,
            goal_periods: None,
            message_aggregation: Aggregation::Sum,
        };
        let h = Hierarchy::two_level(&spec.graph.node_names, &spec.graph.edges, 1).unwrap();
        Policy::new(&config, spec, Some(h)).unwrap()
    }

    /// A lane's batches in steady state, kept works and all: the episodes'
    /// steps and ends, the scheduler's bookkeeping, the next jobs handed
    /// out and the batches kept for them allocate nothing, once the first
    /// batches have sized the buffers.
    #[test]
    fn a_lane_batch_allocates_nothing() {
        let spec = spec();
        let policy = fgnn(&spec);
        let reward = RewardConfig {
            intrinsic: true,
            kind: IntrinsicKind::Cosine,
            scale: 1.0,
            zero_on_terminal: true,
            extrinsic_below_top: true,
            subordinate_intrinsic: 0.0,
        };
        let counts = policy.param_counts();
        let mut s = Scheduler::new(
            RunRules {
                level_sizes: counts.clone(),
                ..rules(1)
            },
            Duration::ZERO,
        );
        let slots = 3;
        let link = ready_link(&mut s, 0, slots, Duration::ZERO);
        // 40 sets of 2 episodes over 3 slots: each slot runs many episodes.
        let mut h = header(9, 0, 40, 2);
        h.num_levels = counts.len() as u32;
        for (l, &c) in counts.iter().enumerate() {
            h.level_sizes[l] = c as u32;
        }
        let payload: Vec<f32> = (0..h.payload_sets() * h.set_len())
            .map(|i| ((i * 7919) % 1000) as f32 / 2000.0 - 0.25)
            .collect();
        s.params(&h, &payload).unwrap();
        let (obs_len, act_len) = (spec.num_nodes() * spec.obs_dim, spec.num_nodes());
        let mut batch = LinkBatch::new(&policy, slots, act_len, s.epoch());
        let mut reports = [SlotReport::default(); 3];
        s.commands_for_idle(0, act_len, Duration::ZERO, |_, cmd, jobs| {
            for (k, ((slot, &c), &job)) in batch
                .jobs
                .slots
                .iter_mut()
                .zip(&cmd.slots)
                .zip(jobs)
                .enumerate()
            {
                slot.set(c, job);
                reports[k] = SlotReport {
                    kind: c.kind,
                    tag: c.tag,
                    ..SlotReport::default()
                };
            }
        });
        let mut kept = KeptWorks::with_capacity(2);
        s.keep_works(&batch.jobs.slots, &mut kept);
        assert_eq!(kept.len(), 1);
        let obs: Vec<f32> = (0..slots * obs_len)
            .map(|i| (i as f32 * 0.37).sin())
            .collect();
        let mut cmds = [SlotCommand::default(); 3];
        let (mut batches, mut episodes) = (0usize, 0usize);
        // What a simulator does with its commands: a step after a reset or
        // a step, with episodes of 5 steps (the spec's `max_steps`).
        let mut steps = [0u32; 3];
        let mut one_batch = |s: &mut Scheduler, batch: &mut LinkBatch| -> bool {
            batch.compute(&policy, &reward, 2, &reports, &obs, obs_len, &kept);
            episodes += batch
                .nexts
                .iter()
                .filter(|n| matches!(n, SlotNext::Finished(_)))
                .count();
            let done = s.batch_done(
                link.nonce,
                batch.jobs.epoch,
                &batch.nexts,
                &mut batch.jobs.slots,
                &mut cmds,
                Duration::ZERO,
            );
            s.keep_works(&batch.jobs.slots, &mut kept);
            for (k, c) in cmds.iter().enumerate() {
                steps[k] = if c.kind == slot_kind::RESET {
                    0
                } else {
                    steps[k] + 1
                };
                let truncated = steps[k] + 1 >= 5;
                reports[k] = SlotReport {
                    kind: c.kind,
                    flags: if truncated { flags::TRUNCATED } else { 0 },
                    reward: 0.5,
                    tag: c.tag,
                    ..SlotReport::default()
                };
            }
            batches += 1;
            done.continuing
        };
        for _ in 0..12 {
            assert!(one_batch(&mut s, &mut batch));
        }
        let n = allocations_in(|| {
            for _ in 0..200 {
                if !one_batch(&mut s, &mut batch) {
                    break;
                }
            }
        });
        assert!(episodes >= 60, "{episodes} episodes in {batches} batches");
        assert_eq!(n, 0, "allocations in {batches} batches");
    }
}
