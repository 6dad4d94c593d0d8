//! The policy's control thread: a driver of the [`Scheduler`] for joins,
//! parameter batches, liveness and returns.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use fgrl_ipc::channels::{self, JOIN_CHANNEL_PORTS, REPLY_CHANNEL_PORTS};
use fgrl_ipc::profiler::Hop;
use fgrl_ipc::protocol::{
    check_peer, get_name, join_status, now_ns, random_id, returns_kind, EpisodeReturn, JoinReply,
    JoinRequest, ParamsHeader, Phase, ReturnsHeader,
};
use fgrl_ipc::{self as ipc, IpcError, Receiver, RunNode, Sender, Waiter, LIVENESS_TICK};

#[cfg(doc)]
use super::scheduler::Scheduler;
use super::scheduler::{Join, Params};
use super::{report_lost, PolicyCtx};
use crate::roles::{protocol, RoleError};

/// The control thread's ports.
struct Ports<'a> {
    node: &'a RunNode,
    params_rx: Receiver<f32, ParamsHeader>,
    returns_tx: Sender<EpisodeReturn, ReturnsHeader>,
    join_rx: Receiver<u32, JoinRequest>,
    reply_tx: Sender<u8, JoinReply>,
    lane_tx: Vec<Sender<u8, u64>>,
}

impl Ports<'_> {
    fn wake_lane(&self, k: usize) -> Result<(), IpcError> {
        self.lane_tx[k].send(0, |_| 0)
    }
    fn wake_all(&self) -> Result<(), IpcError> {
        (0..self.lane_tx.len()).try_for_each(|k| self.wake_lane(k))
    }
    /// A hello to the trainer, naming the batch in hand if any.
    fn hello(&self, ctx: &PolicyCtx<'_>, batch: Option<ParamsHeader>) -> Result<(), IpcError> {
        self.returns_tx.send(0, |_| {
            let mut r = ReturnsHeader {
                kind: returns_kind::HELLO,
                policy_session: ctx.session,
                num_levels: ctx.levels as u32,
                sent_ns: now_ns(),
                ..ReturnsHeader::default()
            };
            if let Some(h) = batch {
                r.has_batch = 1;
                r.trainer_session = h.trainer_session;
                r.generation = h.generation;
                r.phase = h.phase;
            }
            r
        })
    }
}

/// The control thread: joins, parameter batches, liveness, returns.
pub(super) fn control_loop(
    ctx: &PolicyCtx<'_>,
    node: &RunNode,
    control_rx: &Receiver<u8, u64>,
    stop: &AtomicBool,
) -> Result<(), RoleError> {
    let ports = Ports {
        node,
        params_rx: node.receiver_with::<f32, ParamsHeader>(
            channels::PARAMS,
            channels::params_ports(ctx.graph.batch_queue),
        )?,
        returns_tx: node.sender_with::<EpisodeReturn, ReturnsHeader>(
            channels::RETURNS,
            1024,
            channels::returns_ports(ctx.graph.batch_queue),
        )?,
        join_rx: node.receiver_with::<u32, JoinRequest>(channels::JOIN, JOIN_CHANNEL_PORTS)?,
        reply_tx: node.sender_with::<u8, JoinReply>(channels::REPLY, 256, REPLY_CHANNEL_PORTS)?,
        lane_tx: (0..ctx.lanes)
            .map(|k| node.sender::<u8, u64>(&ctx.lane_channel(k), 1))
            .collect::<Result<Vec<_>, _>>()?,
    };
    let waiter = Waiter::new()?;
    // The last generation whose profile was written.
    let mut profiled: Option<u64> = None;
    ports.hello(ctx, None)?;
    // Which channels to look at: bit 0 params, bit 1 join, bit 2 the lanes.
    let mut woken: u128 = u128::MAX;
    loop {
        if stop.load(Ordering::SeqCst) {
            return Ok(());
        }
        if ipc::woken(woken, 1) {
            joins(ctx, &ports, stop)?;
        }
        if ipc::woken(woken, 0) && params(ctx, &ports, &mut profiled)? {
            return Ok(());
        }
        if ipc::woken(woken, 2) {
            while control_rx.try_receive()?.is_some() {}
        }
        liveness(ctx, &ports)?;
        // A finished batch goes back to the trainer, in job order (each
        // batch in hand that is done: a worker host queues several).
        let finished = ctx.lock().sched.take_finished();
        if let Some(f) = finished {
            let n = f.results.len();
            ports.returns_tx.send(n, |out| {
                out.copy_from_slice(&f.results);
                ReturnsHeader {
                    generation: f.header.generation,
                    phase: f.header.phase,
                    num_levels: ctx.levels as u32,
                    num_episodes: n as u32,
                    sent_ns: now_ns(),
                    policy_session: ctx.session,
                    trainer_session: f.header.trainer_session,
                    ..ReturnsHeader::default()
                }
            })?;
            woken = u128::MAX;
            continue; // a sample may be waiting already
        }
        let listeners = [
            ports.params_rx.listener(),
            ports.join_rx.listener(),
            control_rx.listener(),
        ];
        woken = match waiter.wait_which(listeners, LIVENESS_TICK)? {
            0 => u128::MAX, // the tick: look at everything
            w => w,
        };
    }
}

/// Simulators asking to join: the scheduler's answer goes out; an accepted
/// simulator's lane opens the session's ports before the reply does, so the
/// simulator never races it creating them.
fn joins(ctx: &PolicyCtx<'_>, ports: &Ports<'_>, stop: &AtomicBool) -> Result<(), RoleError> {
    while let Some(sample) = ports.join_rx.try_receive()? {
        let req = *sample.user_header();
        let name = get_name(&req.name);
        let answer = ctx
            .lock()
            .sched
            .join(&req, sample.payload(), random_id(), ctx.now());
        match answer {
            Join::Repeat(r) => ports.reply_tx.send(0, |_| r)?,
            Join::Refused(message) => {
                tracing::warn!(
                    event = "refused",
                    simulator = %name,
                    pid = req.pid,
                    reason = %message,
                    "fgrl policy: refused simulator {name:?} (pid {}): {message}",
                    req.pid
                );
                ports.reply_tx.send(message.len(), |p| {
                    p.copy_from_slice(message.as_bytes());
                    JoinReply {
                        status: join_status::REFUSED,
                        nonce: req.nonce,
                        ..JoinReply::default()
                    }
                })?;
            }
            Join::Accepted {
                reply,
                link,
                replaced,
            } => {
                if let Some(old) = &replaced {
                    report_lost(old);
                    ports.wake_lane(old.lane)?;
                }
                ports.wake_lane(link.lane)?;
                let waiting = |sh: &mut super::Shared| {
                    !stop.load(Ordering::SeqCst) && sh.sched.awaiting_open(req.nonce)
                };
                drop(
                    ctx.opened
                        .wait_timeout_while(ctx.lock(), Duration::from_secs(5), waiting)
                        .unwrap_or_else(|e| e.into_inner()),
                );
                ports.reply_tx.send(0, |_| reply)?;
                tracing::info!(
                    event = "joined",
                    simulator = %name,
                    pid = req.pid,
                    slots = link.num_slots,
                    seat = link.seat,
                    "fgrl policy: simulator {name:?} (pid {}, {} slots) joined as seat {}",
                    req.pid,
                    link.num_slots,
                    link.seat
                );
            }
        }
    }
    Ok(())
}

/// Parameter batches from the trainer; true when the run is over. The
/// profile is written at the first batch of every checkpoint generation
/// (`profiled`: the last generation written).
fn params(
    ctx: &PolicyCtx<'_>,
    ports: &Ports<'_>,
    profiled: &mut Option<u64>,
) -> Result<bool, RoleError> {
    let every = ctx.config.run.checkpoint_every.max(1);
    while let Some(sample) = ports.params_rx.try_receive()? {
        let recv_ns = now_ns();
        let h = *sample.user_header();
        check_peer(ports.params_rx.channel(), h.version, h.fingerprint).map_err(protocol)?;
        ctx.record(Hop::ParamsToPolicy, h.sent_ns, recv_ns, 0, h.generation);
        let mut sh = ctx.lock();
        match sh.sched.params(&h, sample.payload()).map_err(protocol)? {
            Params::Shutdown => {
                drop(sh);
                ports.wake_all()?;
                return Ok(true);
            }
            Params::Duplicate => continue,
            Params::Accepted { replaced } => {
                // Once a generation: a worker host's parts of one
                // generation are many batches.
                if h.phase == Phase::Train as u32
                    && h.generation.is_multiple_of(every)
                    && *profiled != Some(h.generation)
                {
                    ctx.prof.write();
                    *profiled = Some(h.generation);
                }
                if let Some(old) = replaced {
                    tracing::warn!(
                        event = "batch_replaced",
                        generation = h.generation,
                        replaced = old,
                        "fgrl policy: generation {} from a new trainer session replaces generation {old}",
                        h.generation
                    );
                }
                ports.hello(ctx, sh.sched.batch().copied())?;
                drop(sh);
                ports.wake_all()?;
            }
        }
    }
    Ok(false)
}

/// Liveness, at most every tick: dead processes, silent or hung simulators,
/// links a lane found broken.
fn liveness(ctx: &PolicyCtx<'_>, ports: &Ports<'_>) -> Result<(), RoleError> {
    let reaped = ctx.lock().sched.reap_due(ctx.now());
    let dead = if reaped {
        ports.node.reap_dead()?
    } else {
        Vec::new()
    };
    let live = ctx
        .lock()
        .sched
        .liveness(ctx.now(), reaped, &dead)
        .map_err(RoleError::NoSimulator)?;
    for l in &live.lost {
        report_lost(l);
    }
    if let Some(why) = live.non_finite {
        return Err(RoleError::NonFinite(why));
    }
    if live.idle {
        ports.hello(ctx, None)?;
    }
    if !live.lost.is_empty() {
        // Dropped links' ports go, and their jobs may go to any lane.
        ports.wake_all()?;
    }
    Ok(())
}
