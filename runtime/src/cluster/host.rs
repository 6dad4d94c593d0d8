//! The worker host of `fgrl cluster`: `fgrl host` and its serving process.
//!
//! `fgrl host --connect tcp/TRAINER:PORT` asks the trainer whether it would
//! be admitted ([`probe`]: token, protocol version, run id) and for the
//! run's config, then starts the policy process and the simulators exactly
//! as `fgrl launch` does, under a run id of its own (its own iceoryx2
//! resources), with one difference: in the trainer's seat runs
//! `fgrl host-worker` ([`serve`]). The worker joins the trainer over zenoh
//! and runs the parts of batches it is sent through the host's policy,
//! rebuilding the candidates from the generation's [`SamplingRecipe`] when it
//! gets one, and sends the per-episode, per-level returns back.
//!
//! The worker re-joins a trainer that went away (a restarted trainer of the
//! same run admits it again) and ends, with the host's processes, when the
//! trainer says the run is over. It must not decide anything about the run:
//! which part it runs and what is kept is the trainer's
//! ([`super::dispatch`]).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

use fgrl_ipc::protocol::{random_id, ParamsHeader, Phase};
use fgrl_ipc::{RunNode, Wakeup};
use fgrl_trainer::CandidateRebuild;
use iceoryx2_bb_posix::signal::SignalHandler;
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;
use zenoh::{Session, Wait};

use super::wire::{
    self, Hello, JoinReply, PartMsg, PartOutcome, PartParams, ReturnsMsg, WireReturn,
};
use super::{net, ClusterConfig, ClusterError};
use crate::config::RunConfig;
use crate::processes::ProcessGraph;
use crate::roles::IpcRunner;

/// Who a host is, as it presents itself to the trainer.
#[derive(Clone, Debug)]
pub struct HostIdentity {
    /// Random per `fgrl host` process (its worker keeps it across restarts).
    pub host: u64,
    /// For the trainer's log.
    pub name: String,
    /// The token it presents.
    pub token: String,
    /// The run it wants (`None`: the trainer's, whichever it is).
    pub run_id: Option<String>,
    /// Environment slots it offers.
    pub slots: usize,
}

impl HostIdentity {
    fn hello(&self, ready: bool) -> Hello {
        Hello {
            protocol: wire::CLUSTER_PROTOCOL,
            fingerprint: fgrl_ipc::protocol::LAYOUT_FINGERPRINT,
            token: self.token.clone(),
            run_id: self.run_id.clone(),
            host: self.host,
            slots: self.slots as u32,
            name: self.name.clone(),
            ready,
        }
    }
}

/// What the trainer answered.
#[derive(Clone, Debug)]
pub struct Welcome {
    /// The run's id.
    pub run_id: String,
    /// The trainer process's session.
    pub trainer_session: u64,
    /// The run's resolved config.
    pub config_toml: String,
}

/// One join request: the trainer's welcome, `None` when no trainer
/// answered within [`net::JOIN_QUERY_TIMEOUT`] (none is there, or the link
/// is still being set up), or the refusal, naming what differed.
fn ask_once(
    session: &Session,
    me: &HostIdentity,
    ready: bool,
) -> Result<Option<Welcome>, ClusterError> {
    let replies = session
        .get(wire::JOIN_KEY)
        .payload(wire::encode(&me.hello(ready)))
        .timeout(net::JOIN_QUERY_TIMEOUT)
        .wait()
        .map_err(|e| ClusterError::Net(format!("join request: {e}")))?;
    while let Ok(reply) = replies.recv() {
        let Ok(sample) = reply.result() else { continue };
        return match wire::decode::<JoinReply>(&sample.payload().to_bytes()) {
            Ok(JoinReply::Welcome {
                run_id,
                trainer_session,
                config_toml,
            }) => Ok(Some(Welcome {
                run_id,
                trainer_session,
                config_toml,
            })),
            Ok(JoinReply::Refused { reason }) => Err(ClusterError::Refused(reason)),
            Err(e) => Err(ClusterError::Protocol(e)),
        };
    }
    Ok(None)
}

/// Asks until a trainer answers or `wait` has passed.
fn ask_to_join(
    session: &Session,
    me: &HostIdentity,
    ready: bool,
    wait: Duration,
) -> Result<Welcome, ClusterError> {
    let t0 = Instant::now();
    let mut said = Instant::now();
    loop {
        let asked = Instant::now();
        if let Some(w) = ask_once(session, me, ready)? {
            return Ok(w);
        }
        if t0.elapsed() > wait {
            return Err(ClusterError::NoTrainer(format!(
                "no trainer answered within {:.0} s",
                wait.as_secs_f64()
            )));
        }
        if said.elapsed() > Duration::from_secs(10) {
            eprintln!("fgrl host: waiting for the trainer to answer");
            said = Instant::now();
        }
        std::thread::sleep(Duration::from_millis(200).saturating_sub(asked.elapsed()));
    }
}

/// `fgrl host`'s first step: is this host admitted, and what does the run
/// run? Waits up to `wait` for a trainer to answer.
pub fn probe(
    cfg: &ClusterConfig,
    me: &HostIdentity,
    wait: Duration,
) -> Result<Welcome, ClusterError> {
    let session = net::host_session(cfg)?;
    let r = ask_to_join(&session, me, false, wait);
    session.close().wait().ok();
    r
}

/// What the serving process was told by `fgrl host`.
pub struct WorkerPlan {
    /// The host's own run id (its iceoryx2 resources).
    pub local_run_id: String,
    /// The run's config, as the trainer sent it (with the host's overrides).
    pub config: RunConfig,
    /// Where to connect, TLS, timeouts.
    pub cluster: ClusterConfig,
    /// Who this host is (`run_id` set: the run it was admitted to).
    pub me: HostIdentity,
    /// Where the host's profile goes.
    pub profile_dir: Option<std::path::PathBuf>,
    /// How long a trainer that went away may stay away before the worker
    /// gives up (with [`ClusterError::NoTrainer`]).
    pub rejoin_wait: Duration,
}

enum Incoming {
    /// A part, and when it arrived (wall clock, ns: the hop's end).
    Part(Box<PartMsg>, u64),
    TrainerGone,
    Bye,
}

/// Serves parts until the trainer says the run is over (Ok) or a signal
/// stops it ([`ClusterError::Stopped`]).
pub fn serve(plan: WorkerPlan) -> Result<(), ClusterError> {
    let (_, policy) =
        crate::train::build_parts(&plan.config).map_err(|e| ClusterError::Host(e.to_string()))?;
    let graph =
        ProcessGraph::from_config(&plan.config).map_err(|e| ClusterError::Host(e.to_string()))?;
    let node = RunNode::open(&plan.local_run_id, "trainer")?;
    let mut runner = IpcRunner::connect(
        node,
        policy.param_counts(),
        plan.profile_dir.clone(),
        plan.config.run.checkpoint_every,
        &graph,
    )?;
    let run = plan.me.run_id.clone().expect("admitted to a run");
    let session = net::host_session(&plan.cluster)?;
    // What the zenoh callbacks receive goes into `rx`, and the wakeup ends
    // the worker's wait for the policy's returns at once.
    let wakeup = Arc::new(Wakeup::new()?);
    runner.set_wakeup(wakeup.clone());
    let (tx, rx) = mpsc::channel();
    let waker = wakeup.clone();
    let post = move |m: Incoming| {
        tx.send(m).ok();
        waker.wake();
    };
    let net_err = |what: &str, e: zenoh::Error| ClusterError::Net(format!("{what}: {e}"));
    let post_part = post.clone();
    let _parts = session
        .declare_subscriber(wire::part_key(&run, plan.me.host))
        .callback(
            move |s| match wire::decode::<PartMsg>(&s.payload().to_bytes()) {
                Ok(m) => post_part(Incoming::Part(Box::new(m), wire::unix_ns())),
                Err(e) => tracing::warn!(error = %e, "undecodable part"),
            },
        )
        .wait()
        .map_err(|e| net_err("parts", e))?;
    let post_gone = post.clone();
    let _trainer = session
        .liveliness()
        .declare_subscriber(wire::trainer_key(&run))
        .callback(move |s| {
            if s.kind() == SampleKind::Delete {
                post_gone(Incoming::TrainerGone);
            }
        })
        .wait()
        .map_err(|e| net_err("trainer presence", e))?;
    let _bye = session
        .declare_subscriber(wire::bye_key(&run))
        .callback(move |_| post(Incoming::Bye))
        .wait()
        .map_err(|e| net_err("bye", e))?;
    let _alive = session
        .liveliness()
        .declare_token(wire::alive_key(&run, plan.me.host))
        .wait()
        .map_err(|e| net_err("host presence", e))?;
    let beating = Arc::new(AtomicBool::new(true));
    let beat = beat_thread(session.clone(), run.clone(), plan.me.host, beating.clone());
    let r = serve_loop(&session, &plan, &run, (&rx, &wakeup), &mut runner);
    beating.store(false, Ordering::SeqCst);
    beat.join().ok();
    if r.is_ok() {
        runner.shutdown()?;
    }
    session.close().wait().ok();
    r
}

fn beat_thread(
    session: Session,
    run: String,
    host: u64,
    on: Arc<AtomicBool>,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let key = wire::beat_key(&run);
        let msg = wire::encode(&wire::Beat { host });
        while on.load(Ordering::SeqCst) {
            if let Err(e) = session.put(&key, msg.clone()).wait() {
                tracing::debug!(error = %e, "heartbeat");
            }
            for _ in 0..10 {
                if !on.load(Ordering::SeqCst) {
                    break;
                }
                std::thread::sleep(Duration::from_millis(100));
            }
        }
    })
}

/// Which part of which batch a message was, and when it came: what its
/// returns message repeats.
#[derive(Clone, Copy, PartialEq, Eq)]
struct PartOf {
    trainer_session: u64,
    batch: u64,
    part: u32,
    part_sent_unix_ns: u64,
    recv_unix_ns: u64,
}

impl PartOf {
    fn new(m: &PartMsg, recv_unix_ns: u64) -> Self {
        PartOf {
            trainer_session: m.trainer_session,
            batch: m.batch,
            part: m.part,
            part_sent_unix_ns: m.sent_unix_ns,
            recv_unix_ns,
        }
    }

    /// The same part of the same batch (whenever it was sent).
    fn same_part(&self, other: &PartOf) -> bool {
        (self.trainer_session, self.batch, self.part)
            == (other.trainer_session, other.batch, other.part)
    }

    /// Its returns message from `host`, sent now.
    fn reply(&self, host: u64, outcome: PartOutcome) -> ReturnsMsg {
        ReturnsMsg {
            host,
            trainer_session: self.trainer_session,
            batch: self.batch,
            part: self.part,
            outcome,
            part_sent_unix_ns: self.part_sent_unix_ns,
            recv_unix_ns: self.recv_unix_ns,
            sent_unix_ns: wire::unix_ns(),
        }
    }
}

/// A part handed to the host's policy, waiting for its returns.
struct Running {
    ticket: u64,
    of: PartOf,
}

/// How long the worker waits at most for the policy's returns or a message
/// from the trainer (either ends the wait at once): how often it looks at
/// signals and at whether its trainer is still there.
const WAIT_TICK: Duration = Duration::from_millis(250);

fn serve_loop(
    session: &Session,
    plan: &WorkerPlan,
    run: &str,
    (rx, wakeup): (&mpsc::Receiver<Incoming>, &Wakeup),
    runner: &mut IpcRunner,
) -> Result<(), ClusterError> {
    let me = &plan.me;
    // The trainer process this host is joined to (none: joining), and since
    // when it has none.
    let mut trainer: Option<u64> = None;
    let mut alone_since = Some(Instant::now());
    // The last recipe received. It rebuilds the candidates of this host's
    // parts only: rebuilding all λ of every generation cost each host more
    // CPU than its zenoh traffic.
    let mut cache: Option<CandidateRebuild> = None;
    // The session the host's policy sees: one per join, so that the parts
    // of one trainer queue behind each other there and a new join's parts
    // replace whatever an earlier one left.
    let mut local_session = random_id();
    let mut joined_once = false;
    let mut running: Vec<Running> = Vec::new();
    let levels = runner.batch_header(Phase::Train).num_levels as usize;
    let send_back = |back: ReturnsMsg| {
        session
            .put(wire::returns_key(run), wire::encode(&back))
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(|e| ClusterError::Net(format!("sending returns: {e}")))
    };
    loop {
        if SignalHandler::termination_requested() {
            return Err(ClusterError::Stopped);
        }
        if trainer.is_none() {
            if let Some(w) = ask_once(session, me, true)? {
                eprintln!(
                    "fgrl host: {} joined run {run}{}",
                    me.name,
                    if joined_once { " again" } else { "" }
                );
                trainer = Some(w.trainer_session);
                local_session = random_id();
                joined_once = true;
                alone_since = None;
            } else if let Some(since) = alone_since.filter(|s| s.elapsed() > plan.rejoin_wait) {
                return Err(ClusterError::NoTrainer(format!(
                    "the trainer of run {run} went away {:.0} s ago and did not come back (fgrl host --rejoin-wait {})",
                    since.elapsed().as_secs_f64(),
                    plan.rejoin_wait.as_secs_f64()
                )));
            }
        }
        // Cleared before looking: whatever comes after sets it again, and
        // the wait below returns at once.
        wakeup.clear();
        let mut came: Vec<Incoming> = rx.try_iter().collect();
        if came.is_empty() && running.is_empty() {
            match rx.recv_timeout(WAIT_TICK) {
                Ok(m) => came.push(m),
                Err(mpsc::RecvTimeoutError::Timeout) => {}
                Err(mpsc::RecvTimeoutError::Disconnected) => {
                    return Err(ClusterError::Net("the zenoh session closed".into()))
                }
            }
        }
        // New parts go to the policy at once, queued behind the running ones.
        for m in came {
            match m {
                Incoming::Bye => {
                    eprintln!("fgrl host: the run is over");
                    return Ok(());
                }
                Incoming::TrainerGone => {
                    if trainer.take().is_some() {
                        eprintln!(
                            "fgrl host: the trainer went away; joining it again when it is back"
                        );
                        alone_since = Some(Instant::now());
                    }
                    cache = None;
                    running.clear();
                    runner.abandon();
                }
                Incoming::Part(m, recv) if Some(m.trainer_session) == trainer => {
                    let of = PartOf::new(&m, recv);
                    if !running.iter().any(|r| r.of.same_part(&of)) {
                        match start_part(&m, &mut cache, runner, local_session)? {
                            Started::Running(ticket) => running.push(Running { ticket, of }),
                            Started::Refused(outcome) => send_back(of.reply(me.host, outcome))?,
                        }
                    }
                }
                Incoming::Part(..) => {} // of an earlier trainer process
            }
        }
        if running.is_empty() {
            continue;
        }
        // Until returns come, the trainer sends something, or the tick.
        for (ticket, returns) in runner.poll(WAIT_TICK)? {
            let Some(k) = running.iter().position(|r| r.ticket == ticket) else {
                continue;
            };
            let done = returns
                .iter()
                .map(|e| WireReturn {
                    returns: e.returns[..levels].to_vec(),
                    steps: e.steps,
                    flags: e.flags,
                    success: e.success,
                    nmi: e.nmi,
                })
                .collect();
            send_back(running.remove(k).of.reply(me.host, PartOutcome::Done(done)))?;
        }
    }
}

/// The part's parameter sets (the leading evaluation's means first), from
/// the message or rebuilt from the recipe; `Err` with the outcome to send
/// when they cannot be had.
fn part_sets(
    m: &PartMsg,
    cache: &mut Option<CandidateRebuild>,
) -> Result<Vec<Vec<Vec<f32>>>, PartOutcome> {
    let (first, n) = (m.first_set as usize, m.num_sets as usize);
    match &m.params {
        PartParams::Explicit { sets } => Ok(sets.clone()),
        PartParams::Recipe { recipe, hash } => {
            if let Some(r) = recipe {
                *cache = Some(CandidateRebuild::new((**r).clone()));
            }
            let Some(c) = cache.as_mut().filter(|c| c.generation() == m.generation) else {
                return Err(PartOutcome::Failed(format!(
                    "no recipe of generation {} on this host",
                    m.generation
                )));
            };
            let Some(candidates) = c.take(first..first + n) else {
                return Err(PartOutcome::Failed(format!(
                    "sets {first}..{} of a generation of {}",
                    first + n,
                    c.population()
                )));
            };
            let sets: Vec<Vec<Vec<f32>>> = (m.lead_eval > 0)
                .then(|| c.means())
                .into_iter()
                .chain(candidates)
                .collect();
            if wire::hash_sets(&sets) != *hash {
                return Err(PartOutcome::RecipeMismatch);
            }
            Ok(sets)
        }
    }
}

/// What became of a part given to the host's policy.
enum Started {
    /// Queued there under this ticket.
    Running(u64),
    /// Its parameter sets could not be had: this outcome goes back at once.
    Refused(PartOutcome),
}

/// Hands one part to the host's policy (every part is a batch of its own
/// there, queued behind the parts it runs). Errors of the local processes
/// that a restart of theirs fixes are the IPC runner's to ride out; one it
/// gives up on ends the worker (its supervisor starts it again).
fn start_part(
    m: &PartMsg,
    cache: &mut Option<CandidateRebuild>,
    runner: &mut IpcRunner,
    local_session: u64,
) -> Result<Started, ClusterError> {
    let sets = match part_sets(m, cache) {
        Ok(s) => s,
        Err(outcome) => return Ok(Started::Refused(outcome)),
    };
    let mut h: ParamsHeader = runner.batch_header(if m.eval { Phase::Eval } else { Phase::Train });
    h.generation = m.generation;
    h.run_seed = m.run_seed;
    h.common_seeds = m.common_seeds as u32;
    h.num_sets = m.num_sets;
    h.episodes_per_set = m.episodes_per_set;
    h.lead_eval_episodes = m.lead_eval;
    h.reserved = m.first_set;
    h.trainer_session = local_session;
    if h.payload_sets() != sets.len() {
        return Ok(Started::Refused(PartOutcome::Failed(format!(
            "{} parameter sets for a part of {}",
            sets.len(),
            h.payload_sets()
        ))));
    }
    Ok(Started::Running(runner.submit(&mut h, sets)?))
}
