//! The simulator side of the protocol, for any process that hosts
//! environments: `fgrl sim` (started by `fgrl launch`) and simulators started
//! by hand, in Rust, that implement [`fgrl_sim::Env`] (see
//! `examples/external_sim`, which depends on this crate and `fgrl-sim` only). `docs/protocol.md` describes the same exchange
//! for other languages.
//!
//! [`serve`] joins a run by its id (declaring the agent), then answers every
//! action batch of the policy with one observation batch for all its slots,
//! until the run is over. When the policy process goes away (it crashed and
//! is being restarted), the simulator joins again, so a policy restart costs
//! it nothing.

use std::time::{Duration, Instant};

use fgrl_sim::{Env, EpisodeStats, StepOutcome};

use crate::agent::AgentDecl;
use crate::channels::{self, JOIN_CHANNEL_PORTS, JOIN_RESEND, REPLY_CHANNEL_PORTS};
use crate::plane::{IpcError, Receiver, RunNode, Sender, Waiter, Wake, LIVENESS_TICK};
use crate::profiler::{Hop, Profiler};
use crate::protocol::{
    check_peer, control, flags, get_name, join_flags, join_status, now_ns, random_id, slot_kind,
    ActHeader, JoinReply, JoinRequest, ObsHeader, SlotReport, ANY_SEAT, MAX_SLOTS,
    PROTOCOL_VERSION,
};

/// How a simulator joins.
#[derive(Clone, Debug)]
pub struct ClientOptions {
    /// The seat to take (`fgrl launch` gives its simulators theirs); `None`
    /// for any free external seat.
    pub seat: Option<usize>,
    /// Started by `fgrl launch`, which restarts it when it dies.
    pub managed: bool,
    /// How long to wait for the run's policy to answer the first request.
    pub join_timeout: Duration,
    /// How long to wait for a restarted policy after the policy went away.
    pub rejoin_timeout: Duration,
    /// The protocol version announced; anything but [`PROTOCOL_VERSION`]
    /// is refused (only useful to test that refusal).
    pub protocol_version: u32,
    /// Write the latency counters every this many generations.
    pub profile_every: u64,
}

impl Default for ClientOptions {
    fn default() -> Self {
        ClientOptions {
            seat: None,
            managed: false,
            join_timeout: Duration::from_secs(30),
            rejoin_timeout: Duration::from_secs(120),
            protocol_version: PROTOCOL_VERSION,
            profile_every: 5,
        }
    }
}

impl ClientOptions {
    /// Options for a simulator `fgrl launch` started: the launcher passes
    /// `FGRL_SEAT` and `FGRL_MANAGED=1` in the environment (with `FGRL_RUN_ID`).
    pub fn from_env() -> Self {
        let mut o = ClientOptions::default();
        if let Some(seat) = std::env::var("FGRL_SEAT").ok().and_then(|s| s.parse().ok()) {
            o.seat = Some(seat);
        }
        o.managed = std::env::var("FGRL_MANAGED").is_ok_and(|v| v == "1");
        o
    }
}

/// Why a simulator stopped serving.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// No policy answered.
    #[error("no fgrl run {run_id:?} answered within {secs:.0} s: is it running (`fgrl launch` prints its run id), and is the id right?")]
    NoRun {
        /// The run id tried.
        run_id: String,
        /// Seconds waited.
        secs: f64,
    },
    /// The policy went away and did not come back.
    #[error(
        "the policy process of run {run_id:?} went away and no new one answered within {secs:.0} s"
    )]
    PolicyGone {
        /// The run id.
        run_id: String,
        /// Seconds waited.
        secs: f64,
    },
    /// The run does not take this simulator.
    #[error("run {run_id:?} refused this simulator: {message}")]
    Refused {
        /// The run id.
        run_id: String,
        /// Why, in the policy's words.
        message: String,
    },
    /// The environments do not fit the protocol.
    #[error("{0}")]
    Invalid(String),
    /// The data plane failed (or a signal stopped the process: [`IpcError::Stopped`]).
    #[error(transparent)]
    Ipc(#[from] IpcError),
}

impl ClientError {
    /// True when SIGINT/SIGTERM stopped the simulator.
    pub fn is_stop(&self) -> bool {
        matches!(self, ClientError::Ipc(IpcError::Stopped))
    }
}

struct Session {
    seat: u32,
    session: u64,
}

/// Joins run `run_id` and serves `envs` (one per slot, all of the agent
/// `agent`) until the run is over (`Ok`), the run refuses the simulator, or a
/// signal stops it. Latency counters go to `prof`.
pub fn serve(
    run_id: &str,
    envs: &mut [Box<dyn Env>],
    agent: &AgentDecl,
    opts: &ClientOptions,
    prof: &mut Profiler,
) -> Result<(), ClientError> {
    let r = serve_in(run_id, envs, agent, opts, prof);
    // A simulator started by hand can outlive the run (it waits to join
    // again after the policy went away): when it is the last process of the
    // run, it removes the run's files, iceoryx2's global management file of
    // the prefix included (files younger than 2 s are kept for a process of
    // the run that is starting right now; nothing happens while one is alive).
    crate::remove_run_files(run_id, std::time::Duration::from_secs(2)).ok();
    r
}

fn serve_in(
    run_id: &str,
    envs: &mut [Box<dyn Env>],
    agent: &AgentDecl,
    opts: &ClientOptions,
    prof: &mut Profiler,
) -> Result<(), ClientError> {
    if envs.is_empty() || envs.len() > MAX_SLOTS {
        return Err(ClientError::Invalid(format!(
            "a simulator hosts 1 to {MAX_SLOTS} environment slots, not {}",
            envs.len()
        )));
    }
    let spec = envs[0].spec().clone();
    let (obs_len, act_len) = (spec.obs_len(), spec.action_len());
    let nonce = random_id();
    let node_name = match opts.seat {
        Some(s) if opts.managed => format!("sim{s}-{nonce:016x}"),
        _ => format!("ext-{nonce:016x}"),
    };
    let node = RunNode::open(run_id, &node_name)?;
    let join_tx = node.sender_with::<u32, JoinRequest>(channels::JOIN, 256, JOIN_CHANNEL_PORTS)?;
    let reply_rx = node.receiver_with::<u8, JoinReply>(channels::REPLY, REPLY_CHANNEL_PORTS)?;
    let waiter = Waiter::new()?;
    let mut request = JoinRequest {
        version: opts.protocol_version,
        flags: if opts.managed { join_flags::MANAGED } else { 0 },
        nonce,
        pid: std::process::id(),
        seat: opts.seat.map_or(ANY_SEAT, |s| s as u32),
        num_slots: envs.len() as u32,
        ..JoinRequest::default()
    };
    let edges = agent.write(&mut request);
    let mut first = true;
    let mut last_gen = 0u64;
    loop {
        let timeout = if first {
            opts.join_timeout
        } else {
            opts.rejoin_timeout
        };
        let s = join(
            &node, &join_tx, &reply_rx, &waiter, &request, &edges, timeout, first, run_id,
        )?;
        first = false;
        // Counters are filed under the seat (several simulators started by
        // hand would otherwise share one file name).
        prof.set_id(s.seat as usize);
        let act_rx =
            node.receiver::<f32, ActHeader>(&channels::session(s.seat, s.session, "act"))?;
        let obs_tx = node.sender::<f32, ObsHeader>(
            &channels::session(s.seat, s.session, "obs"),
            envs.len() * obs_len,
        )?;
        match obs_tx.wait_connected(&node, Duration::from_secs(10)) {
            Ok(()) => {}
            // The policy died between its reply and now: join the next one.
            Err(IpcError::Timeout { .. }) => continue,
            Err(e) => return Err(e.into()),
        }
        // Ready: an all-idle batch tells the policy the session is open.
        obs_tx.send(envs.len() * obs_len, |_| ObsHeader {
            sim_id: s.seat,
            num_slots: envs.len() as u32,
            obs_len: obs_len as u32,
            sim_sent_ns: now_ns(),
            ..ObsHeader::default()
        })?;
        let end = serve_session(
            &node,
            &act_rx,
            &obs_tx,
            &waiter,
            envs,
            &s,
            obs_len,
            act_len,
            opts,
            prof,
            &mut last_gen,
        )?;
        match end {
            SessionEnd::Shutdown => return Ok(()),
            SessionEnd::PolicyGone => {
                tracing::warn!(
                    event = "policy_gone",
                    simulator = %agent.name,
                    "fgrl simulator {}: the policy of run {run_id} went away; joining again",
                    agent.name
                );
            }
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn join(
    node: &RunNode,
    join_tx: &Sender<u32, JoinRequest>,
    reply_rx: &Receiver<u8, JoinReply>,
    waiter: &Waiter,
    request: &JoinRequest,
    edges: &[u32],
    timeout: Duration,
    first: bool,
    run_id: &str,
) -> Result<Session, ClientError> {
    let t0 = Instant::now();
    let mut last_sent: Option<Instant> = None;
    loop {
        while let Some(sample) = reply_rx.try_receive()? {
            let r = *sample.user_header();
            if r.nonce != request.nonce {
                continue;
            }
            let message = String::from_utf8_lossy(sample.payload()).into_owned();
            if r.status != join_status::ACCEPTED {
                return Err(ClientError::Refused {
                    run_id: run_id.to_string(),
                    message,
                });
            }
            check_peer(channels::REPLY, r.version, r.fingerprint).map_err(IpcError::Protocol)?;
            if r.max_steps != 0 && request.max_steps != 0 && r.max_steps != request.max_steps {
                tracing::warn!(
                    "fgrl simulator {}: run {run_id} limits episodes to {} steps, this simulator to {}; the run's limit is what its figures assume",
                    get_name(&request.name),
                    r.max_steps,
                    request.max_steps
                );
            }
            return Ok(Session {
                seat: r.seat,
                session: r.session,
            });
        }
        if t0.elapsed() > timeout {
            let secs = timeout.as_secs_f64();
            let run_id = run_id.to_string();
            return Err(if first {
                ClientError::NoRun { run_id, secs }
            } else {
                ClientError::PolicyGone { run_id, secs }
            });
        }
        if last_sent.is_none_or(|t| t.elapsed() >= JOIN_RESEND) && join_tx.connected() {
            join_tx.send(edges.len(), |payload| {
                payload.copy_from_slice(edges);
                *request
            })?;
            last_sent = Some(Instant::now());
        }
        if let Wake::Tick = waiter.wait(&[reply_rx.listener()], JOIN_RESEND)? {
            // A dead policy's ports hold the channels until someone removes them.
            node.reap_dead()?;
        }
    }
}

enum SessionEnd {
    Shutdown,
    PolicyGone,
}

#[allow(clippy::too_many_arguments)]
fn serve_session(
    node: &RunNode,
    act_rx: &Receiver<f32, ActHeader>,
    obs_tx: &Sender<f32, ObsHeader>,
    waiter: &Waiter,
    envs: &mut [Box<dyn Env>],
    s: &Session,
    obs_len: usize,
    act_len: usize,
    opts: &ClientOptions,
    prof: &mut Profiler,
    last_gen: &mut u64,
) -> Result<SessionEnd, ClientError> {
    let slots = envs.len();
    let every = opts.profile_every.max(1);
    loop {
        while let Some(sample) = act_rx.try_receive()? {
            let recv_ns = now_ns();
            let h = *sample.user_header();
            check_peer(act_rx.channel(), h.version, h.fingerprint).map_err(IpcError::Protocol)?;
            if h.control == control::SHUTDOWN {
                return Ok(SessionEnd::Shutdown);
            }
            if h.num_slots as usize != slots || h.action_len as usize != act_len {
                return Err(IpcError::Protocol(format!(
                    "{}: {} slots × {} actions, this simulator has {slots} × {act_len}",
                    act_rx.channel(),
                    h.num_slots,
                    h.action_len,
                ))
                .into());
            }
            let generation = h.slots[..slots]
                .iter()
                .filter(|c| c.kind != slot_kind::IDLE)
                .map(|c| c.tag.generation)
                .max()
                .unwrap_or(*last_gen);
            if generation != *last_gen {
                *last_gen = generation;
                if generation.is_multiple_of(every) {
                    prof.write();
                }
            }
            prof.record(Hop::PolicyToSim, h.policy_done_ns, recv_ns, 0, generation);
            prof.record(Hop::RoundTrip, h.obs_sent_ns, recv_ns, 0, generation);
            if h.obs_sent_ns != 0 && h.policy_done_ns >= h.policy_recv_ns {
                let compute = h.policy_done_ns - h.policy_recv_ns;
                let round_trip = recv_ns.saturating_sub(h.obs_sent_ns);
                prof.record_duration(Hop::Transport, round_trip.saturating_sub(compute));
            }
            let actions = sample.payload();
            obs_tx.send(slots * obs_len, |obs| {
                let mut out = ObsHeader {
                    sim_id: s.seat,
                    step: h.step,
                    num_slots: slots as u32,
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
        if let Wake::Tick = waiter.wait(&[act_rx.listener()], LIVENESS_TICK)? {
            // Idle: is the policy still there? (A killed one's ports linger
            // until its node is removed.)
            node.reap_dead()?;
            if !act_rx.connected() || !obs_tx.connected() {
                return Ok(SessionEnd::PolicyGone);
            }
        }
    }
}

/// Wire flags of a step outcome.
pub fn outcome_flags(o: StepOutcome) -> u32 {
    (if o.terminated { flags::TERMINATED } else { 0 })
        | (if o.truncated { flags::TRUNCATED } else { 0 })
}

/// Wire form of an episode's figures: flags, success, NMI.
pub fn stats_wire(s: EpisodeStats) -> (u32, f32, f32) {
    let mut f = 0;
    if s.success.is_some() {
        f |= flags::HAS_SUCCESS;
    }
    if s.nmi.is_some() {
        f |= flags::HAS_NMI;
    }
    (f, s.success.unwrap_or(f32::NAN), s.nmi.unwrap_or(f32::NAN))
}

/// An episode's figures from their wire form.
pub fn stats_from_wire(f: u32, success: f32, nmi: f32) -> EpisodeStats {
    EpisodeStats {
        success: (f & flags::HAS_SUCCESS != 0).then_some(success),
        nmi: (f & flags::HAS_NMI != 0).then_some(nmi),
    }
}
