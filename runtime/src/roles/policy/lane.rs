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

use super::scheduler::{act_header, params_in, Arrival, LaneSlots, LinkInfo, SlotNext};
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

/// The lane's side of a link: its ports, its slots' episodes and jobs, and
/// the buffers of its batches (reused: nothing is allocated per batch).
struct LaneLink {
    nonce: u64,
    seat: u32,
    obs_rx: Receiver<f32, ObsHeader>,
    act_tx: Sender<f32, ActHeader>,
    runs: Vec<EpisodeCursor>,
    jobs: LaneSlots,
    step: u64,
    /// Its all-idle first batch arrived.
    ready: bool,
    /// The actions of a batch, one row per slot.
    acts: Vec<f32>,
    /// What each slot's episode did in a batch.
    nexts: Vec<SlotNext>,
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
            runs: (0..n).map(|_| EpisodeCursor::new(policy)).collect(),
            jobs: LaneSlots::new(n, epoch),
            step: 0,
            ready: false,
            acts: vec![0.0; n * act_len],
            nexts: vec![SlotNext::Idle; n],
        })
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
            receivers: 1,
        },
    )?;
    let waiter = Waiter::new()?;
    let mut links: Vec<LaneLink> = Vec::new();
    let mut idle_cmds: Vec<(u64, ActHeader, Vec<Option<usize>>)> = Vec::new();
    let mut woken: u128 = u128::MAX;
    loop {
        if ipc::woken(woken, 0) {
            while wake_rx.try_receive()?.is_some() {}
        }
        if !sync_links(
            ctx,
            &node,
            lane,
            stop,
            &mut links,
            &mut idle_cmds,
            &mut woken,
        )? {
            return Ok(());
        }
        // Jobs for idle links.
        for (nonce, mut h, jobs) in idle_cmds.drain(..) {
            let Some(l) = links.iter_mut().find(|l| l.nonce == nonce) else {
                continue;
            };
            for ((slot, &cmd), job) in l.jobs.slots.iter_mut().zip(&h.slots).zip(jobs) {
                slot.set(cmd, job);
            }
            l.step += 1;
            h.step = l.step;
            h.policy_done_ns = now_ns();
            l.act_tx.send(l.runs.len() * ctx.act_len, |_| h)?;
        }
        // Observation batches of this lane's simulators.
        let mut finished_batch = false;
        for (li, link) in links.iter_mut().enumerate() {
            if ipc::woken(woken, li + 1) {
                finished_batch |= serve_link(ctx, lane, link)?;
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

/// Under the lock: the run's stop or shutdown (false: the lane ends), the
/// batch epoch, dropped links, new links (their ports opened), jobs for idle
/// links (into `idle_cmds`, sent after the lock is released).
fn sync_links(
    ctx: &PolicyCtx<'_>,
    node: &RunNode,
    lane: usize,
    stop: &AtomicBool,
    links: &mut Vec<LaneLink>,
    idle_cmds: &mut Vec<(u64, ActHeader, Vec<Option<usize>>)>,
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
                ..act_header(l.seat, l.step + 1, l.runs.len(), ctx.act_len)
            })?;
        }
        return Ok(false);
    }
    for l in links.iter_mut() {
        l.jobs.follow(sched.epoch());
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
        idle_cmds.push((nonce, h, jobs.to_vec()))
    });
    Ok(true)
}

/// Handles the observation batches waiting on `link`: computes the actions,
/// records finished episodes, sends the next commands. True when the link
/// was found broken or the batch is complete (the control thread acts).
fn serve_link(ctx: &PolicyCtx<'_>, lane: usize, link: &mut LaneLink) -> Result<bool, RoleError> {
    let (obs_len, act_len) = (ctx.obs_len, ctx.act_len);
    let nonce = link.nonce;
    let lost = |reason: String| {
        ctx.lock().sched.link_lost(nonce, reason);
        Ok(true)
    };
    if link.ready && !link.obs_rx.connected() {
        return lost("it left the run".into());
    }
    let mut finished_batch = false;
    while let Some(sample) = link.obs_rx.try_receive()? {
        let recv_ns = now_ns();
        let h = *sample.user_header();
        let n = link.runs.len();
        if let Err(e) = check_peer(link.obs_rx.channel(), h.version, h.fingerprint) {
            return lost(e);
        }
        if h.num_slots as usize != n || h.obs_len as usize != obs_len {
            return lost(format!(
                "it sent {} slots × {} observations, expected {n} × {obs_len}",
                h.num_slots, h.obs_len
            ));
        }
        // The batch state, under the lock: is there work, is this link still ours.
        let (header, params) = {
            let mut sh = ctx.lock();
            link.jobs.follow(sh.sched.epoch());
            match sh.sched.obs_arrived(nonce) {
                Arrival::Gone => return Ok(finished_batch),
                Arrival::Ready => {
                    link.ready = true;
                    continue;
                }
                Arrival::NoWork => continue,
                Arrival::Work { header, params } => (header, params),
            }
        };
        let (generation, seat) = (header.generation, link.seat);
        ctx.record_lane(
            lane,
            Hop::SimToPolicy,
            h.sim_sent_ns,
            recv_ns,
            seat,
            generation,
        );
        let mut reports = h.slots;
        if let Err(e) = link.jobs.screen(&mut reports[..n]) {
            return lost(e);
        }
        // Non-finite values are a protocol error of this simulator, never
        // data: the session is dropped, its episodes run again.
        if let Some(bad) = first_non_finite(&reports[..n], sample.payload(), obs_len, ctx.obs_dim) {
            let job = link.jobs.slots[bad.slot].job;
            ctx.lock()
                .sched
                .link_non_finite(nonce, bad.to_string(), job);
            return Ok(true);
        }
        let mut cmds = ActHeader {
            obs_sent_ns: h.sim_sent_ns,
            policy_recv_ns: recv_ns,
            ..act_header(seat, link.step + 1, n, act_len)
        };
        link.acts.fill(0.0);
        let obs = sample.payload();
        for (k, ((run, a), next)) in link
            .runs
            .iter_mut()
            .zip(link.acts.chunks_mut(act_len))
            .zip(link.nexts.iter_mut())
            .enumerate()
        {
            let slot = link.jobs.slots[k];
            let p = slot
                .job
                .map_or([&[][..]; MAX_LEVELS], |j| params_in(&header, &params, j));
            *next = advance(
                run,
                ctx.policy,
                &ctx.config.reward,
                &reports[k],
                slot.tag,
                obs_of(obs, k, obs_len),
                a,
                &p[..ctx.levels],
            );
        }
        // Record finished episodes, hand out the next jobs (in slot order).
        let epoch = link.jobs.epoch;
        let done = ctx.lock().sched.batch_done(
            nonce,
            &header,
            epoch,
            &link.nexts,
            &mut link.jobs.slots,
            &mut cmds.slots[..n],
            ctx.now(),
        );
        let done_ns = now_ns();
        ctx.record_lane(lane, Hop::PolicyCompute, recv_ns, done_ns, seat, generation);
        if done.continuing {
            link.step += 1;
            cmds.policy_done_ns = done_ns;
            if ctx.continuous {
                bound_actions(&mut link.acts);
            }
            let acts = &link.acts;
            link.act_tx.send(n * act_len, |out| {
                out.copy_from_slice(acts);
                cmds
            })?;
        }
        finished_batch |= done.done;
    }
    Ok(finished_batch)
}
